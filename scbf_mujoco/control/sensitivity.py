"""d pi_theta / d theta by the implicit function theorem on the KKT conditions, eq. (33)-(34).

Why an explicit KKT system and not CasADi's differentiable ``nlpsol``: FATROP and
IPOPT stop at an interior point, where the multipliers of inactive constraints
are small but nonzero; CasADi's parametric derivative then depends on a
``min_lam`` threshold and cannot be computed from a compiled FATROP solver at all.
Here the active set is decided explicitly from the solution, and the
derivative is the one of the active-set KKT system

    [ H    J_A^T ] [ dw/dtheta   ]     [ d(grad_w L)/dtheta ]
    [ J_A  0     ] [ dlam/dtheta ] = - [ d g_A / dtheta     ]          (34)

with L = f + lam^T g (33), J_A the Jacobian of the equalities and the active
inequalities. A constraint counts as active when its multiplier exceeds its
slack (at an interior-point solution one of the two is ~0); when both are tiny
(< ``degenerate_tol``) it is weakly active, the active set can change under any
perturbation and the derivative is undefined: the result says so.

Only d u_0 / d theta is needed, so the system is solved once in adjoint form
with two right-hand sides instead of n_theta times, by a sparse QR inside one
CasADi function (compiled like the NLP when compilation is on). The adjoint y
then meets the right-hand side only as ``y^T [d(grad_w L)/dtheta; D dg/dtheta]``,
the theta-gradient of the scalar ``y_w^T grad_w L + (D y_g)^T g``: two
reverse sweeps instead of the (n_w + n_g) x n_theta matrices, which halves the
work and the generated code.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import codegen
from .dynamics import NU
from .inplace import InPlace
from .ocp import Ocp


@dataclass(frozen=True)
class SensitivityStats:
    """Whether d pi / d theta is defined at a solution, and how it was obtained."""

    ok: bool
    reason: str          # "" when ok; else what made the derivative undefined
    active: int          # active inequality constraints
    weakly_active: int
    ms: float


def _material(ocp: Ocp, identity: bytes | None) -> bytes:
    """What determines the KKT function of ``ocp`` (``identity``: the NLP's serialized oracle)."""
    if identity is None:
        identity = ca.Function("nlp", [ocp.w, ocp.p], [ocp.f, ocp.g]).serialize().encode()
    return (SENSITIVITY_RECIPE + identity + ocp.outputs.serialize().encode()
            + repr((ocp.theta_offset, ocp.theta_layout.size, NU)).encode())


def start_compiled_jacobian(ocp: Ocp, identity: bytes | None = None) -> codegen.LibraryBuild:
    """The compiled library of :class:`PolicySensitivity`, found in the cache or its compile started
    in the background (:class:`~scbf_mujoco.control.codegen.LibraryBuild`)."""
    return codegen.start_compiled_function("policy_jacobian", _material(ocp, identity),
                                           lambda: _jacobian_function(ocp))


class PolicySensitivity:
    """The KKT system (34) of an :class:`~scbf_mujoco.control.ocp.Ocp` as one CasADi function.

    The active set enters as a 0/1 mask ``m`` over the rows of g, so the matrix has a fixed
    sparsity and the function can be compiled: an inactive row j reads ``-dlam_j = 0``,

        [ H       J^T D ]            D = diag(m),
        [ D J     D - I ]

    and the adjoint solve with the two rows of d u_0 / d w gives d u_0 / d theta.
    """

    def __init__(self, ocp: Ocp, degenerate_tol: float = 1e-5, compiled: bool = False,
                 identity: bytes | None = None, started: codegen.LibraryBuild | None = None):
        """``identity``: what determines the NLP (its serialized oracle; default: serialized here
        from the OCP). It finds the function in the cache without building the symbolic KKT system
        (seconds of common-subexpression merging): with ``compiled`` a library, without it the
        function serialized. ``started``: the compiled library's build begun earlier
        (:func:`start_compiled_jacobian`)."""
        self.ocp = ocp
        self.degenerate_tol = degenerate_tol
        material = _material(ocp, identity)
        if compiled:
            self._jacobian = codegen.compiled_function_of("policy_jacobian", material, lambda: _jacobian_function(ocp),
                                                          started=started)
        else:
            self._jacobian = codegen.stored_function_of("policy_jacobian", material, lambda: _jacobian_function(ocp))
        self._call = InPlace(self._jacobian)
        self.n_theta = ocp.theta_layout.size

    def jacobian(self, w: np.ndarray, lam_g: np.ndarray, p: np.ndarray,
                 g: np.ndarray) -> tuple[np.ndarray, SensitivityStats]:
        """d u_0 / d theta (2, n_theta) at the solution (w, lam_g; constraint values g) for parameters p."""
        start = time.perf_counter()
        lbg, ubg, eq = self.ocp.lbg, self.ocp.ubg, self.ocp.equality
        lam = np.asarray(lam_g).ravel()
        g = np.asarray(g).ravel()
        slack = np.minimum(np.where(np.isfinite(lbg), g - lbg, np.inf), np.where(np.isfinite(ubg), ubg - g, np.inf))
        inequality = ~eq
        active = inequality & (np.abs(lam) > slack)
        weak = inequality & (np.maximum(np.abs(lam), np.abs(slack)) < self.degenerate_tol)
        mask = (eq | active).astype(float)
        reason = ""
        try:
            self._call(w=w, lam=lam, p=p, mask=mask)
            jac = self._call.dense("jacobian")
        except RuntimeError:                    # the QR found the KKT matrix singular (LICQ fails)
            jac = np.full((NU, self.n_theta), np.nan)
            reason = "singular KKT matrix: the active constraints are linearly dependent"
        if not reason and weak.any():
            reason = f"{int(weak.sum())} weakly active constraint(s): the active set may change"
        if not reason and not np.all(np.isfinite(jac)):
            reason = "singular KKT matrix or non-finite derivative"
        stats = SensitivityStats(ok=not reason, reason=reason, active=int(active.sum()), weakly_active=int(weak.sum()),
                                 ms=1000 * (time.perf_counter() - start))
        return jac, stats


SENSITIVITY_RECIPE = b"policy-jacobian-1"   # bump when _jacobian_function changes: the cache is keyed by its inputs


def _jacobian_function(ocp: Ocp) -> ca.Function:
    """(w, lam, p, mask) -> d u_0 / d theta through the masked KKT system (class doc)."""
    matrices, theta_products = _kkt_functions(ocp)
    n_g = ocp.g.numel()
    w, lam, p, mask = (ca.MX.sym(n, k) for n, k in (("w", ocp.w.numel()), ("lam", n_g),
                                                     ("p", ocp.p.numel()), ("mask", n_g)))
    H, J, Uw, Up = matrices(w, lam, p)
    D = ca.diag(mask)
    kkt = ca.blockcat([[H, J.T @ D], [D @ J, D - ca.MX.eye(n_g)]])
    # eps = 0: the interpreted QR declares no numerical singularity of its own (by default it
    # raises below 1e-12 on R's diagonal, which the generated code does not), so that interpreted
    # and compiled callbacks give the same numbers to the last bit; an exactly singular system
    # still shows as a non-finite derivative.
    adjoint = ca.solve(kkt, ca.vertcat(Uw.T, ca.MX.zeros(n_g, NU)), "qr", {"eps": 0.0})   # kkt is symmetric
    n_w = ocp.w.numel()
    jac = Up - theta_products(w, lam, p, adjoint[:n_w, :], ca.repmat(mask, 1, NU) * adjoint[n_w:, :])
    return ca.Function("policy_jacobian", [w, lam, p, mask], [jac], ["w", "lam", "p", "mask"], ["jacobian"])


def _kkt_functions(ocp: Ocp) -> tuple[ca.Function, ca.Function]:
    """SX functions of the KKT system (34) (common subexpressions merged):

    ``matrices(w, lam, p) -> (H, J, d u_0/dw, d u_0/dtheta)``, H the Hessian of L = f + lam^T g (33),
    J = dg/dw; ``theta_products(w, lam, p, V_w, V_g)``, row i ``d(V_w[:, i]^T grad_w L + V_g[:, i]^T g)/dtheta``
    for the NU columns at once (they share one forward sweep).
    """
    u0 = ocp.outputs(ocp.w, ocp.p)[1][0, :].T                          # pi_theta = u_bar_0 + K_theta e_0
    nlp = ca.Function("nlp_fg", [ocp.w, ocp.p], [ocp.f, ocp.g, u0]).expand()
    n_w, n_g = ocp.w.numel(), ocp.g.numel()
    w, lam = ca.SX.sym("w", n_w), ca.SX.sym("lam", n_g)
    head, theta = ca.SX.sym("p", ocp.theta_offset), ca.SX.sym("theta", ocp.theta_layout.size)
    p = ca.vertcat(head, theta)
    f, g, u = nlp(w, p)
    lagrangian = f + ca.dot(lam, g)                                      # eq. (33)
    H, grad_w = ca.hessian(lagrangian, w)
    merged = {"cse": True}
    matrices = ca.Function("kkt_matrices", [w, lam, p], [H, ca.jacobian(g, w), ca.jacobian(u, w),
                                                         ca.jacobian(u, theta)], merged)
    v_w, v_g = ca.SX.sym("v_w", n_w, NU), ca.SX.sym("v_g", n_g, NU)
    products = ca.jacobian(ca.vertcat(*[ca.dot(v_w[:, i], grad_w) + ca.dot(v_g[:, i], g) for i in range(NU)]), theta)
    theta_products = ca.Function("kkt_theta_products", [w, lam, p, v_w, v_g], [products], merged)
    return matrices, theta_products
