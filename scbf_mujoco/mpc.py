"""The controller: the stochastic CBF-MPC (21) solved in closed loop.

FATROP (structure-exploiting interior point) solves the NLP of :mod:`scbf_mujoco.ocp`,
warm-started from the previous solution shifted by one step. When FATROP fails,
IPOPT solves the same NLP from the same guess; when both fail the controller
applies the next input of its previous plan (the shifted previous plan) or,
with no plan, the pre-stabilising feedback, and says so in its stats.

The controller sees only the measured pose ``x = [x, y, psi]`` and the time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from . import codegen
from . import ocp as ocp_mod
from .dynamics import NU, NX
from .params import ThetaLayout
from .reference import reference
from .scenario import Scenario, load
from .sensitivity import PolicySensitivity, SensitivityStats
from .world import robot_geometry

SOLVERS = ("fatrop", "ipopt")


@dataclass(frozen=True)
class SolveStats:
    """What one call of :meth:`StochasticCbfMpc.act` did."""

    solve_ms: float
    iterations: int
    status: str
    solver: str              # "fatrop", "ipopt" or "previous_plan"
    fallback: bool           # True unless the first-choice solver succeeded
    success: bool            # an NLP solver converged
    max_slack: float


@dataclass(frozen=True)
class Solution:
    """The solved plan: predicted poses (N+1, 3), applied inputs (N, 2), covariances (N+1, 3, 3)."""

    poses: np.ndarray
    inputs: np.ndarray
    covariances: np.ndarray
    slacks: np.ndarray
    stats: SolveStats
    w: np.ndarray = field(repr=False)
    lam_g: np.ndarray = field(repr=False)
    p: np.ndarray = field(repr=False)
    g: np.ndarray = field(repr=False)          # constraint values at w


def _solver_options(name: str, tol: float, equality: list[bool]) -> dict:
    common = {"expand": True, "print_time": False, "error_on_fail": False}
    if name == "fatrop":
        return {**common, "structure_detection": "auto", "equality": equality,
                "fatrop": {"print_level": 0, "tol": tol, "max_iter": 200, "mu_init": 1e-4,
                           "bound_push": 1e-4, "bound_frac": 1e-4}}
    return {**common, "ipopt": {"print_level": 0, "sb": "yes", "tol": tol, "max_iter": 500,
                                "warm_start_init_point": "no"}}


class StochasticCbfMpc:
    """Stochastic parameterized CBF-MPC (21) for the unicycle (35) of a scenario.

    ``act(x, t, theta)`` returns the first applied input of the plan, ``u_0 = u_bar_0 + K_theta e_0``.
    ``compiled`` (default: when a C compiler is there) solves with compiled NLP callbacks
    (:mod:`scbf_mujoco.codegen`); ``tol`` is the solvers' convergence tolerance.
    """

    def __init__(self, scenario: str | Scenario, backoff: str | None = None, horizon: int | None = None,
                 solver: str = "fatrop", tol: float = 1e-6, compiled: bool | None = None):
        self.scenario = load(scenario)
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.backoff = backoff or self.scenario.controller.backoff
        self.horizon = int(horizon or self.scenario.controller.horizon)
        self.footprint = robot_geometry(self.scenario).footprint_radius
        self.ocp = ocp_mod.build(self.scenario, self.horizon, self.backoff, self.footprint)
        nlp = {"x": self.ocp.w, "p": self.ocp.p, "f": self.ocp.f, "g": self.ocp.g}
        order = [solver] + [s for s in SOLVERS if s != solver]
        self.compiled = codegen.enabled() if compiled is None else bool(compiled)
        equality = self.ocp.equality.tolist()
        self._solvers = {name: ca.nlpsol(f"scbf_{name}", name, nlp, _solver_options(name, tol, equality))
                         for name in order}
        if self.compiled:
            # The first-choice solver gets compiled callbacks (IPOPT asks for other signatures,
            # so as the fallback it keeps the interpreted ones).
            first = order[0]
            library = str(codegen.compiled_library(self._solvers[first]))
            opts = _solver_options(first, tol, equality)
            opts.pop("expand")
            self._solvers[first] = ca.nlpsol(f"scbf_{first}", first, library, opts)
        self._order = order
        self.layout: ThetaLayout = self.ocp.layout
        self.last_solution: Solution | None = None
        self.history: list[SolveStats] = []
        self.fail_solvers: set[str] = set()   # for tests: solvers made to fail on purpose
        self._sensitivity: PolicySensitivity | None = None
        self.last_sensitivity: SensitivityStats | None = None

    # ------------------------------------------------------------------ parameters
    @property
    def theta0(self) -> np.ndarray:
        return self.layout.initial.copy()

    @property
    def theta_names(self) -> list[str]:
        return list(self.layout.names)

    @property
    def theta_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.layout.lower.copy(), self.layout.upper.copy()

    def reset(self) -> None:
        """Forget the previous plan (a new episode)."""
        self.last_solution = None
        self.history = []

    # ------------------------------------------------------------------ solving
    def parameters(self, x: np.ndarray, t: float, theta: np.ndarray) -> np.ndarray:
        """The NLP parameter vector for pose x at time t (heading unwrapped to the reference)."""
        N, Ts = self.horizon, self.scenario.Ts
        times = t + Ts * np.arange(N + 1)
        x_ref, u_ref = reference(self.scenario, times)
        x = np.asarray(x, dtype=float).reshape(NX).copy()
        x[2] += 2 * np.pi * np.round((x_ref[0, 2] - x[2]) / (2 * np.pi))
        return self.ocp.pack_parameters(x, x_ref, u_ref[:N], theta)

    def _warm_start(self, p: np.ndarray) -> np.ndarray:
        """The previous solution shifted by one stage, or a rollout of the nominal model."""
        prev = self.last_solution
        if prev is None or not prev.stats.success:
            return np.asarray(self.ocp.initial_guess(p)).ravel()
        w = prev.w.copy()
        si, ci = self.ocp.state_index, self.ocp.control_index
        shifted = w.copy()
        shifted[si[:-1].ravel()] = w[si[1:].ravel()]
        shifted[ci[:-1].ravel()] = w[ci[1:].ravel()]
        shifted[si[0]] = np.asarray(self.ocp.initial_guess(p)).ravel()[si[0]]   # x_0 and Sigma_hat
        return shifted

    def solve(self, x: np.ndarray, t: float, theta: np.ndarray | None = None,
              warm_start: np.ndarray | None = None) -> Solution:
        """Solve (21) at pose x, time t; never raises on solver failure (see ``stats``)."""
        theta = self.theta0 if theta is None else self.layout.check(theta)
        p = self.parameters(x, t, theta)
        guess = self._warm_start(p) if warm_start is None else warm_start
        start = time.perf_counter()
        iterations, status, result, used = 0, "not solved", None, None
        for name in self._order:
            solver = self._solvers[name]
            if name in self.fail_solvers:
                status = f"{name}: made to fail"
                continue
            out = solver(x0=guess, p=p, lbg=self.ocp.lbg, ubg=self.ocp.ubg)
            st = solver.stats()
            iterations += int(st.get("iter_count", 0))
            status = str(st.get("return_status", st.get("success")))
            w = np.asarray(out["x"]).ravel()
            if st.get("success", False) and np.all(np.isfinite(w)):
                result, used = out, name
                break
        solve_ms = 1000 * (time.perf_counter() - start)
        if result is None:
            return self._fallback(p, solve_ms, iterations, status)
        w = np.asarray(result["x"]).ravel()
        poses, inputs, sigmas, slacks = (np.asarray(a) for a in self.ocp.outputs(w, p))
        slacks = slacks.reshape(self.horizon, self.ocp.n_obs)
        stats = SolveStats(solve_ms=solve_ms, iterations=iterations, status=status, solver=used,
                           fallback=used != self._order[0], success=True,
                           max_slack=float(slacks.max()) if slacks.size else 0.0)
        return Solution(poses=poses, inputs=inputs, covariances=ocp_mod.vech_to_matrix(sigmas), slacks=slacks,
                        stats=stats, w=w, lam_g=np.asarray(result["lam_g"]).ravel(), p=p,
                        g=np.asarray(result["g"]).ravel())

    def _fallback(self, p: np.ndarray, solve_ms: float, iterations: int, status: str) -> Solution:
        """Both solvers failed: the previous plan shifted by one step, else the feedback law."""
        prev = self.last_solution
        low, high = np.array(self.scenario.inputs.low), np.array(self.scenario.inputs.high)
        if prev is not None and len(prev.inputs) > 1:
            inputs = np.vstack([prev.inputs[1:], prev.inputs[-1:]])
            poses = np.vstack([prev.poses[1:], prev.poses[-1:]])
            covariances, slacks, w = prev.covariances, prev.slacks, prev.w
        else:
            w = np.asarray(self.ocp.initial_guess(p)).ravel()
            poses, inputs, sigmas, slacks = (np.asarray(a) for a in self.ocp.outputs(w, p))
            covariances = ocp_mod.vech_to_matrix(sigmas)
            slacks = slacks.reshape(self.horizon, self.ocp.n_obs)
        inputs = np.clip(inputs, low, high)
        stats = SolveStats(solve_ms=solve_ms, iterations=iterations, status=status, solver="previous_plan",
                           fallback=True, success=False, max_slack=float("nan"))
        return Solution(poses=poses, inputs=inputs, covariances=covariances, slacks=slacks, stats=stats,
                        w=w, lam_g=np.zeros(self.ocp.g.numel()), p=p, g=np.full(self.ocp.g.numel(), np.nan))

    def act(self, x: np.ndarray, t: float, theta: np.ndarray | None = None) -> np.ndarray:
        """pi_theta(x): the first applied input of the plan at pose x, time t. Shape (2,)."""
        solution = self.solve(x, t, theta)
        self.last_solution = solution
        self.history.append(solution.stats)
        return solution.inputs[0].copy()

    # ------------------------------------------------------------------ sensitivities
    def policy_jacobian_of(self, solution: Solution) -> tuple[np.ndarray, bool]:
        """d pi / d theta (2, n_theta) at a solution, and whether it is defined there (eq. 34)."""
        if self._sensitivity is None:
            self._sensitivity = PolicySensitivity(self.ocp, compiled=self.compiled)
        if not solution.stats.success:
            self.last_sensitivity = SensitivityStats(False, "the NLP was not solved", 0, 0, 0.0)
            return np.zeros((NU, self.layout.size)), False
        jac, stats = self._sensitivity.jacobian(solution.w, solution.lam_g, solution.p, solution.g)
        self.last_sensitivity = stats
        if not stats.ok:
            return np.zeros_like(jac), False
        return jac, True

    def policy_jacobian(self, x: np.ndarray, t: float, theta: np.ndarray | None = None) -> np.ndarray:
        """d pi_theta(x) / d theta, shape (2, n_theta), consistent with :meth:`act`.

        Solves the NLP at (x, t, theta) like ``act`` (warm-started, without changing the
        controller's plan). Where the derivative is undefined (failed solve, weakly active
        constraint) ``last_sensitivity.ok`` is False and the entries are NaN."""
        solution = self.solve(x, t, theta)
        jac, ok = self.policy_jacobian_of(solution)
        return jac if ok else np.full_like(jac, np.nan)

    def believed_circles(self, theta: np.ndarray | None = None) -> tuple[tuple[float, float, float], ...]:
        """(cx, cy, believed radius + footprint) per obstacle, for drawing."""
        theta = self.theta0 if theta is None else theta
        radii = theta[self.layout.index("radius")]
        return tuple((o.center[0], o.center[1], float(r) + self.footprint)
                     for o, r in zip(self.scenario.obstacles, radii))
