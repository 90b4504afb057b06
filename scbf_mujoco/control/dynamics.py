"""The nominal model f_theta of the controller: the unicycle (35), RK4 at Ts,
with the disturbance d = [d1, d2, d3] entering as in (36)-(37), and the LQR
pre-stabilising gain (23)-(24)."""

from __future__ import annotations

import casadi as ca
import numpy as np

NX, NU, ND = 3, 2, 3


def unicycle(x, u):
    """Continuous-time WMR model, eq. (35): x = [x, y, psi], u = [v, omega]."""
    return ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])


def rk4(x, u, Ts: float):
    """One RK4 step of eq. (35) with the input held over Ts (f_d of eq. 36)."""
    k1 = unicycle(x, u)
    k2 = unicycle(x + Ts / 2 * k1, u)
    k3 = unicycle(x + Ts / 2 * k2, u)
    k4 = unicycle(x + Ts * k3, u)
    return x + Ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def rk4_unicycle(x, u, Ts: float):
    """:func:`rk4` of (35) in closed form. With the input held, the heading rate is constant, so
    RK4's second and third stages share the heading psi + Ts omega / 2 and the step is exactly
    x+ = x + Ts v / 6 [cos psi + 4 cos(psi + Ts omega / 2) + cos(psi + Ts omega)] (likewise y
    with sin), psi+ = psi + Ts omega. Same numbers, a much smaller expression graph."""
    v, omega = u[0], u[1]
    psi_mid, psi_end = x[2] + Ts * omega / 2, x[2] + Ts * omega
    return ca.vertcat(x[0] + Ts * v / 6 * (ca.cos(x[2]) + 4 * ca.cos(psi_mid) + ca.cos(psi_end)),
                      x[1] + Ts * v / 6 * (ca.sin(x[2]) + 4 * ca.sin(psi_mid) + ca.sin(psi_end)),
                      psi_end)


def disturbed_step(x, u, d, Ts: float):
    """Eq. (36)-(37): x+ = f_d(x, u + Gamma1) + Gamma2, Gamma1 = v [d1, d2], Gamma2 = Ts v [0, 0, d3].

    The paper uses the same d2 in Gamma1 and Gamma2; the model keeps them as two
    entries of d so that Lambda = diag(Sigma1^2, Sigma2^2, Sigma2^2) (section V)."""
    v = u[0]
    return rk4_unicycle(x, u + v * ca.vertcat(d[0], d[1]), Ts) + ca.vertcat(0, 0, Ts * v * d[2])


def noise_gain(x, u, d_bar, Ts: float, speed_floor: float = 0.0):
    """G = d x+ / d d of :func:`disturbed_step` at d = d_bar (the noise's gain in (21c)), with the
    speed that scales the noise of (37) held at ``speed_floor`` or above:
    ``sqrt(v^2 + speed_floor^2)`` in place of ``|v|`` (``speed_floor = 0``: the paper's G).

    With the paper's gain a robot at rest has no noise, Sigma_k = 0 at every stage and every
    obstacle row's square root sits at its floor, where the interior point needs 25-40
    iterations a solve instead of 8 (docs/speed.md). The floor keeps Sigma positive there; at
    speed v it raises the predicted standard deviation by the factor
    ``sqrt(1 + (speed_floor / v)^2)`` (at 0.05 m/s: 0.5% at v = 0.5 m/s). Only the controller's
    model changes; the noise of the simulated robot is that of (37)."""
    if speed_floor == 0.0:
        d = ca.SX.sym("d", ND) if isinstance(x, ca.SX) else ca.MX.sym("d", ND)
        return ca.substitute(ca.jacobian(disturbed_step(x, u, d, Ts), d), d, d_bar)
    w = ca.SX.sym("w", NU) if isinstance(x, ca.SX) else ca.MX.sym("w", NU)
    v = u[0]
    stepped = rk4_unicycle(x, u + v * ca.vertcat(d_bar[0], d_bar[1]) + w, Ts)
    input_jacobian = ca.substitute(ca.jacobian(stepped, w), w, ca.DM.zeros(NU))
    gain = ca.sqrt(v ** 2 + speed_floor ** 2)
    return ca.horzcat(input_jacobian * gain, ca.vertcat(0, 0, Ts * gain))


def step_function(Ts: float) -> ca.Function:
    """F(x, u, d) -> x+ and its Jacobians A = dF/dx, B = dF/du, G = dF/dd, eq. (11)."""
    x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
    xn = disturbed_step(x, u, d, Ts)
    return ca.Function("F", [x, u, d], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(xn, d)],
                       ["x", "u", "d"], ["xn", "A", "B", "G"])


def reference_frame_linearisation(Ts: float, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """A_r, B_r of eq. (24b) for the error in the reference's own frame at speed v_r, heading 0.

    In that frame the linearisation does not depend on the reference heading, so one
    time-invariant K (23) serves along a whole path."""
    F = step_function(Ts)
    _, A, B, _ = F(np.zeros(NX), np.array([speed, 0.0]), np.zeros(ND))
    return np.array(A), np.array(B)


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, tol: float = 1e-12,
             max_iter: int = 100000) -> tuple[np.ndarray, np.ndarray]:
    """K of eq. (23) and X of the Riccati equation (24a), by fixed-point iteration of (24a).

    u = K x is the stabilising feedback (note the sign: K = -(R + B'XB)^-1 B'XA)."""
    X = Q.copy()
    for _ in range(max_iter):
        BtX = B.T @ X
        X_next = A.T @ X @ A - A.T @ X @ B @ np.linalg.solve(R + BtX @ B, BtX @ A) + Q
        if np.max(np.abs(X_next - X)) <= tol * max(1.0, np.max(np.abs(X))):
            X = X_next
            break
        X = X_next
    else:
        raise RuntimeError("Riccati iteration (24a) did not converge: is (A, B) stabilisable?")
    K = -np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    return K, X
