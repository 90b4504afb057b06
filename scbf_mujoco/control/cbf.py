"""Safety functions, the parameterized discrete CBF (7)-(8) and its stochastic
back-off (13), (19), (20). Everything works on CasADi symbols and numbers alike."""

from __future__ import annotations

import math
from collections.abc import Sequence

import casadi as ca
from scipy.special import erfinv

from ..problem.scenario import BACKOFF_KINDS as BACKOFFS


def backoff(eps: float, kind: str = "cantelli") -> float:
    """Back-off coefficient beta_i: Cantelli sqrt((1-eps)/eps) (Prop. 1), or Gaussian
    sqrt(2) erfinv(1 - 2 eps), eq. (19). A "conformal" beta is measured, not computed
    (:mod:`scbf_mujoco.calibration`)."""
    if kind not in BACKOFFS:
        raise ValueError(f"back-off kind must be one of {', '.join(BACKOFFS)}, got {kind!r}")
    if kind == "conformal":
        raise ValueError("a conformal beta is fitted in MuJoCo (python -m scbf_mujoco.calibration fit), not computed")
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0.0 < eps < 1.0:
        raise ValueError(f"probability level eps must be in (0, 1), got {eps!r}")
    if kind == "cantelli":
        return math.sqrt((1.0 - eps) / eps)
    return math.sqrt(2.0) * float(erfinv(1.0 - 2.0 * eps))


def safety(x, center: Sequence, radius):
    """h_a(x) = (x - cx)^2 + (y - cy)^2 - r^2: the (approximate) circle safety function."""
    return (x[0] - center[0]) ** 2 + (x[1] - center[1]) ** 2 - radius ** 2


def safety_gradient(x, center: Sequence):
    """dh_a/dx as a row [2(x - cx), 2(y - cy), 0]."""
    return ca.horzcat(2 * (x[0] - center[0]), 2 * (x[1] - center[1]), 0)


def _count(coeffs) -> int:
    return coeffs.numel() if hasattr(coeffs, "numel") else len(coeffs)


def kappa(h, coeffs):
    """Polynomial class-K function of eq. (7b)-(8): sum_j theta_j h^(2j-1)."""
    return sum(coeffs[j] * h ** (2 * j + 1) for j in range(_count(coeffs)))


def kappa_prime(h, coeffs):
    """d kappa / d h."""
    return sum((2 * j + 1) * coeffs[j] * h ** (2 * j) for j in range(_count(coeffs)))


def cbf(x_k, x_next, center: Sequence, radius, coeffs, center_next: Sequence | None = None):
    """CBF^theta(h_a(x_k)) = h_a(x_{k+1}) - h_a(x_k) + kappa_theta(h_a(x_k)), eq. (7a); a moving
    obstacle is at ``center`` at step k and at ``center_next`` at k+1 (default: static)."""
    center_next = center if center_next is None else center_next
    h_k = safety(x_k, center, radius)
    return safety(x_next, center_next, radius) - h_k + kappa(h_k, coeffs)


def cbf_gradient(x_k, x_next, center: Sequence, radius, coeffs, center_next: Sequence | None = None):
    """C_i of eq. (20): dh/dx at x_{k+1} - dh/dx at x_k + kappa'(h(x_k)) dh/dx at x_k."""
    center_next = center if center_next is None else center_next
    h_k = safety(x_k, center, radius)
    grad_k = safety_gradient(x_k, center)
    return safety_gradient(x_next, center_next) - grad_k + kappa_prime(h_k, coeffs) * grad_k


def variance_floor() -> float:
    """Floor under C Sigma C^T inside the square root: iterates of the NLP may have an
    indefinite Sigma, where sqrt would give NaN; 1e-10 m^4 changes no converged back-off."""
    return 1e-10


def stochastic_margin(C, Sigma, beta: float):
    """Right-hand side of (13)/(21d): beta sqrt(C Sigma C^T), guarded against indefinite Sigma."""
    return beta * paper_std(C, Sigma)


CONDITION_STD_FLOOR = 1e-3   # m^2: floor of the one-step standard deviation (the robot at rest has none)


def condition_std(x_k, x_next, center: Sequence, radius, coeffs, A_cl, Sigma, G, Lambda,
                  center_next: Sequence | None = None):
    """Standard deviation of the condition (7a) itself, c_k = h(x_{k+1}) - h(x_k) + kappa(h(x_k)),
    linearised about the plan, with x_{k+1} = f(x_k, u_k + K e_k) + G d random given x_k:

        Var[c_k] ~= g_k Sigma_k g_k^T + C_{k+1} G Lambda G^T C_{k+1}^T,
        g_k = grad h(x_{k+1}) A_k - grad h(x_k) + kappa'(h(x_k)) grad h(x_k),  C_{k+1} = grad h(x_{k+1})

    (A_k the closed-loop Jacobian of (22), feedback included). It replaces (18b), which takes
    C Sigma_k C^T with C of (20) and so has no variance at all at stage 0 (Sigma_0 = 0),
    although (7a) involves the random x_{k+1}. The noise of (37) is multiplicative in v, so
    a robot at rest has Var = 0: the result is sqrt(Var + CONDITION_STD_FLOOR^2), which keeps
    the square root smooth and a score divided by it finite."""
    center_next = center if center_next is None else center_next
    h_k = safety(x_k, center, radius)
    grad_k, grad_next = safety_gradient(x_k, center), safety_gradient(x_next, center_next)
    g = grad_next @ A_cl - grad_k + kappa_prime(h_k, coeffs) * grad_k
    variance = ca.mtimes([g, Sigma, g.T]) + ca.mtimes([grad_next, G, Lambda, G.T, grad_next.T])
    return ca.sqrt(ca.fmax(variance, 0.0) + CONDITION_STD_FLOOR ** 2)


def paper_std(C, Sigma):
    """sqrt(C Sigma C^T) of (13)/(18b), guarded against an indefinite Sigma of an NLP iterate."""
    return ca.sqrt(ca.fmax(ca.mtimes([C, Sigma, C.T]), 0.0) + variance_floor())
