"""A straightforward formulation of the same scheme (21), the way a careful first implementation
writes it: ``casadi.Opti``, the covariance eliminated (Sigma_k an expression of all earlier
states and inputs), the graph expanded to SX (``expand=True``), IPOPT in-process. The benchmark's reference for what
the structured controller (:mod:`scbf_mujoco.control.mpc`) gains; a
:class:`~scbf_mujoco.control.controller.Controller` like every other."""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from ..sim.geometry import reference_error, reference_rotation
from . import cbf
from .controller import SolveStats
from .dynamics import disturbed_step, noise_gain
from .mpc import StochasticCbfMpc
from .ocp import split_theta


class StraightforwardMpc:
    """Scheme (21) with the covariance eliminated, in Opti expanded to SX, solved by IPOPT (the baseline)."""

    def __init__(self, reference_controller: StochasticCbfMpc):
        ref = reference_controller
        self.ref = ref
        sc, N, ocp = ref.scenario, ref.horizon, ref.ocp
        n_obs = ocp.n_obs
        opti = ca.Opti()
        X, U, D = opti.variable(3, N + 1), opti.variable(2, N), opti.variable(ocp.n_slack, N)
        P = opti.parameter(ocp.p.numel())
        x0, x_ref, u_ref, obstacles, beta_p, theta_p = ocp.unpack_parameters(P)
        th = split_theta(theta_p, ocp.theta_layout, n_obs)
        K_theta = ca.DM(ocp.K) + th.K_hat
        # Jacobians (22) of one step, as a function of its own symbols (Opti's variables are slices).
        xs, us, ds = ca.MX.sym("x", 3), ca.MX.sym("u", 2), ca.MX.sym("d", 3)
        step = disturbed_step(xs, us, ds, sc.Ts)
        jac_x, jac_u = (ca.Function(n, [xs, us, ds], [ca.jacobian(step, v)]) for n, v in (("A", xs), ("B", us)))
        xr_s = ca.MX.sym("xr", 3)
        err_jac = ca.Function("E", [xs, xr_s], [ca.jacobian(reference_error(xs, xr_s), xs)])
        Sigma = ca.MX.zeros(3, 3)
        cost = 0
        opti.subject_to(X[:, 0] == x0)
        for k in range(N):
            xk = X[:, k]
            err = reference_error(xk, x_ref[:, k])
            uk = U[:, k] + K_theta @ err
            xn = disturbed_step(xk, uk, th.d_bar, sc.Ts)
            opti.subject_to(X[:, k + 1] == xn)
            A = jac_x(xk, uk, th.d_bar) + jac_u(xk, uk, th.d_bar) @ K_theta @ err_jac(xk, x_ref[:, k])   # closed loop
            G = noise_gain(xk, uk, th.d_bar, sc.Ts, sc.controller.noise_speed_floor)
            for i in range(n_obs):
                slot = obstacles[:, i]                              # [cx, cy, vx, vy, r, active], ocp.py
                c_k, c_next = slot[0:2] + k * sc.Ts * slot[2:4], slot[0:2] + (k + 1) * sc.Ts * slot[2:4]
                r = th.believed_radius(i, slot[4]) + ref.footprint
                value = cbf.cbf(xk, xn, c_k, r, th.kappa[i], c_next)
                if k == 0:
                    margin = 0
                else:
                    margin = cbf.stochastic_margin(cbf.cbf_gradient(xk, xn, c_k, r, th.kappa[i], c_next), Sigma,
                                                   beta_p)
                slack = D[0, k] if ocp.theta_layout.shared else D[i, k]
                opti.subject_to(slot[5] * (value + slack - margin) + (1 - slot[5]) >= 0)
            opti.subject_to(opti.bounded(np.array(sc.inputs.low), uk, np.array(sc.inputs.high)))
            du = uk - u_ref[:, k]
            T = reference_rotation(x_ref[2, k])
            phi = ca.trace(2 * ca.diag(th.Q) @ ca.diag(th.M) @ T @ Sigma @ T.T)
            cost += sc.controller.gamma ** k * (err.T @ ca.diag(th.Q) @ err + du.T @ ca.diag(th.R) @ du + phi
                                                 + sc.controller.slack_penalty * ca.sum1(D[:, k]))
            Sigma = A @ Sigma @ A.T + G @ ca.diag(th.Lambda) @ G.T            # eliminated: (21c)
        eN = reference_error(X[:, N], x_ref[:, N])
        cost += sc.controller.gamma ** N * (eN.T @ ca.diag(th.P) @ eN)
        opti.subject_to(ca.vec(D) >= 0)
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False, "expand": True},
                    {"print_level": 0, "sb": "yes", "tol": 1e-6, "max_iter": 500})
        self.opti, self.X, self.U, self.D, self.P = opti, X, U, D, P
        self.K_theta = K_theta
        self.previous = None
        self.failures = 0
        self._last_stats: SolveStats | None = None
        self._last_plan: np.ndarray | None = None

    # the Controller protocol
    @property
    def theta0(self) -> np.ndarray:
        return self.ref.theta0

    @property
    def last_stats(self) -> SolveStats | None:
        return self._last_stats

    @property
    def last_plan(self) -> np.ndarray | None:
        return self._last_plan

    def reset(self) -> None:
        self.previous = None
        self._last_stats = self._last_plan = None

    def believed_circles(self, theta: np.ndarray | None = None,
                         obstacles: np.ndarray | None = None) -> tuple[tuple[float, float, float], ...]:
        return self.ref.believed_circles(theta, obstacles)

    def close(self) -> None:
        self.ref.close()

    def act(self, x: np.ndarray, t: float, theta: np.ndarray | None = None,
            obstacles: np.ndarray | None = None) -> np.ndarray:
        """u_0 of (21) solved by IPOPT; ``last_stats`` says whether it converged and how long it took."""
        theta = self.theta0 if theta is None else np.asarray(theta, dtype=float)
        p = self.ref.parameters(x, t, theta, self.ref._checked_obstacles(obstacles, t))
        self.opti.set_value(self.P, p)
        if self.previous is not None:
            X, U, D = self.previous
            self.opti.set_initial(self.X, np.hstack([X[:, 1:], X[:, -1:]]))
            self.opti.set_initial(self.U, np.hstack([U[:, 1:], U[:, -1:]]))
            self.opti.set_initial(self.D, np.hstack([D[:, 1:], D[:, -1:]]))
        start = time.perf_counter()
        try:
            sol = self.opti.solve()
            ok = True
        except RuntimeError:
            sol = self.opti.debug
            ok = False
            self.failures += 1
        ms = 1000 * (time.perf_counter() - start)
        X, U, D = (np.atleast_2d(sol.value(v)) for v in (self.X, self.U, self.D))
        self.previous = (X.reshape(3, -1), U.reshape(2, -1), D.reshape(self.D.shape))
        x_ref0 = self.ref.ocp.unpack_parameters(p)[1][0]
        err = reference_error(X[:, 0], x_ref0)
        K = self.ref.ocp.K + theta[self.ref.theta_layout.index("K_hat")].reshape(2, 3)
        self._last_plan = X.reshape(3, -1).T
        self._last_stats = SolveStats(solve_ms=ms, iterations=int(self.opti.stats().get("iter_count", 0)),
                                      status=str(self.opti.stats().get("return_status", "")), solver="ipopt",
                                      fallback=False, success=ok, max_slack=float(np.max(D)) if D.size else 0.0)
        return U[:, 0] + K @ err
