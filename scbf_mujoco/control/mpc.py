"""The controller: the stochastic CBF-MPC (21) solved in closed loop.

FATROP (structure-exploiting interior point) solves the NLP of :mod:`scbf_mujoco.control.ocp`,
warm-started from the previous solution shifted by one step. When FATROP fails,
IPOPT solves the same NLP from the same guess; when both fail the controller
applies the next input of its previous plan (the shifted previous plan) or,
with no plan, the pre-stabilising feedback, and says so in its stats.

The controller sees only the measured pose ``x = [x, y, psi]``, the time and, where the
layout is not fixed, the obstacles of the current step as a tracker reports them
(:func:`obstacle_slots`: the nearest ``max_obstacles`` fill the NLP's slots).
"""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..problem.layouts import PERCEIVED_FIELDS, perceived_obstacles
from ..problem.reference import reference
from ..problem.scenario import BUDGETS, Scenario, load
from ..sim.world import robot_geometry
from . import codegen
from .bounded import Attempt, BoundedSolver
from .controller import ControllerSpec, SolveStats
from .dynamics import NU, NX
from .inplace import InPlace
from .ocp import NO, build_ocp, vech_to_matrix
from .sensitivity import PolicySensitivity, SensitivityStats, start_compiled_jacobian
from .theta import ThetaLayout

SOLVERS = ("fatrop", "ipopt")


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


def _solver_options(name: str, tol: float, equality: list[bool], wall_s: float, max_iter: int) -> dict:
    """Iteration limits for both; IPOPT also stops itself at ``wall_s``. FATROP has no wall-time
    option and a restoration loop that no option bounds: :mod:`scbf_mujoco.control.bounded` cuts it off."""
    common = {"expand": True, "print_time": False, "error_on_fail": False}
    if name == "fatrop":
        return {**common, "structure_detection": "auto", "equality": equality,
                "fatrop": {"print_level": 0, "tol": tol, "max_iter": max_iter, "mu_init": 1e-4,
                           "bound_push": 1e-4, "bound_frac": 1e-4}}
    return {**common, "ipopt": {"print_level": 0, "sb": "yes", "tol": tol, "max_iter": max_iter,
                                "warm_start_init_point": "no", "max_wall_time": wall_s}}


FIRST_CHOICE_SHARE = 0.7     # of the deadline for the first solver; the second gets what is left
# A second solver given less than this is not tried after a first-choice timeout under the wall
# clock: in a soak of 2,938 episodes (90 ms deadline) IPOPT rescued none of 15,334 steps in its 21 ms.
SECOND_CHOICE_MIN_MS = 100.0
SPARE_FORK_MS = 50.0          # of a step's deadline left: enough to fork a spare solver process (6-14 ms, 30+ seen)
# Kept back for the fallback: after forking a new solver process the parent pays for copying memory on write.
RESERVE_MS = 20.0
NAMES = ("x", "y", "psi")
REFERENCE_CACHE = 4096  # horizons of reference remembered per controller (a few MB at most)
PAD_DISTANCE = 10.0     # m: where an unused slot's (inactive) obstacle is put, away from the robot


def fixed_obstacles(scenario: Scenario, t: float) -> np.ndarray:
    """The scenario's fixed obstacles at time t, as the controller is told them (n, 5)."""
    return perceived_obstacles(scenario.obstacles, t, scenario.controller.radii)


def obstacle_slots(perceived: np.ndarray, pose: np.ndarray, slots: int, keep_order: bool = False) -> np.ndarray:
    """The NLP's obstacle parameters (slots, 6) from the obstacles of the step (n, 5).

    With more obstacles than slots, the ``slots`` nearest ones are taken, nearest meaning the
    smallest ``||c - p|| - believed radius`` at the current pose (ties: the lower index); they
    keep their order in ``perceived``. Unused slots are inactive, centred PAD_DISTANCE m ahead
    in x of the robot. ``keep_order`` (per-obstacle theta) requires exactly ``slots`` obstacles."""
    perceived = np.asarray(perceived, dtype=float).reshape(-1, len(PERCEIVED_FIELDS))
    n = len(perceived)
    if keep_order and n != slots:
        raise ValueError(f"per-obstacle theta needs exactly {slots} obstacles, got {n}")
    if n > slots:
        gaps = np.hypot(perceived[:, 0] - pose[0], perceived[:, 1] - pose[1]) - perceived[:, 4]
        perceived = perceived[np.sort(np.argsort(gaps, kind="stable")[:slots])]
    out = np.zeros((slots, NO))
    out[:, 0], out[:, 1], out[:, 4] = pose[0] + PAD_DISTANCE, pose[1], 0.1
    out[:len(perceived), :5] = perceived
    out[:len(perceived), 5] = 1.0
    return out


class StochasticCbfMpc:
    """Stochastic parameterized CBF-MPC (21) for the unicycle (35) of a scenario.

    Every call of :meth:`act` returns within ``deadline_ms`` (default: the scenario's
    ``controller.deadline_ms``, Ts less a margin for the physics): the first-choice
    solver (FATROP) gets ``FIRST_CHOICE_SHARE`` of it, the other (IPOPT) what is left,
    each in a child process killed at its limit (:mod:`scbf_mujoco.control.bounded`); when
    both fail or run out of time, the shifted previous plan is applied.

    Args:
        scenario: a scenario name, path or :class:`~scbf_mujoco.problem.scenario.Scenario`.
        backoff: "cantelli" (13), "gaussian" (19) or "conformal" (a beta measured in MuJoCo,
            :mod:`scbf_mujoco.calibration`); default the scenario's.
        variance: what the back-off multiplies: "paper" (18b) or "one_step" (the variance of
            the condition (7a) itself, :func:`scbf_mujoco.control.cbf.condition_std`); default
            the scenario's; a conformal back-off always takes "one_step".
        beta: the back-off coefficient, overriding the one of ``backoff`` (a conformal back-off
            reads it from the scenario's ``controller.calibration`` file when not given).
        horizon: N; default the scenario's.
        solver: the first-choice solver, "fatrop" or "ipopt".
        tol: the solvers' convergence tolerance.
        compiled: compiled NLP callbacks (:mod:`scbf_mujoco.control.codegen`); default when a C
            compiler is there.
        deadline_ms: time per call of :meth:`act`, > RESERVE_MS.
        budget: what cuts a solve short (default: the scenario's ``controller.budget``).
            "iterations": each solver's iteration limit (``fatrop_max_iter``,
            ``ipopt_max_iter``) and nothing else, so that a seed gives the same numbers on
            a fast and a slow machine (learning, evaluation, benchmarks); a CPU-time net
            (``net_ms``) still ends a solver that loops inside an iteration, and every
            time it does so is counted (``SolveStats.net_cuts``). "cpu": the deadline limits
            the solvers' CPU time (independent of the load, not of the machine's speed).
            "wall": the deadline limits real time, as a robot needs (and the soak).
            ``deadline_missed`` always compares the call's wall time with the deadline.
        isolate: run the solvers in child processes, so that they can be cut off
            (default: where ``fork`` exists; otherwise the deadline cannot be enforced).
        safety: "scbf" (the paper's), or the deterministic baselines "cbf" and "distance"
            with everything else the same (:func:`scbf_mujoco.control.ocp.build_ocp`).
        differentiable: the controller is about to be learned: the first time on a machine, the
            library of its derivative (34) is compiled beside the NLP's, on another core, instead
            of after it (:meth:`prepare_sensitivity`); nothing else changes.
    """

    def __init__(self, scenario: str | Scenario, backoff: str | None = None, horizon: int | None = None,
                 solver: str = "fatrop", tol: float = 1e-6, compiled: bool | None = None,
                 deadline_ms: float | None = None, isolate: bool | None = None, budget: str | None = None,
                 safety: str = "scbf", variance: str | None = None, beta: float | None = None,
                 differentiable: bool = False):
        self.scenario = load(scenario)
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.deadline_ms = float(self.scenario.controller.deadline_ms if deadline_ms is None else deadline_ms)
        if not math.isfinite(self.deadline_ms) or self.deadline_ms <= RESERVE_MS:
            raise ValueError(f"deadline_ms must be a number > {RESERVE_MS:g}, got {deadline_ms!r}")
        self.budget = budget or self.scenario.controller.budget
        if self.budget not in BUDGETS:
            raise ValueError(f"budget must be one of {', '.join(BUDGETS)}, got {budget!r}")
        # the clock the bounded solvers' limits are read on (the net of "iterations" is CPU time)
        self._clock = "wall" if self.budget == "wall" else "cpu"
        self.backoff = backoff or self.scenario.controller.backoff
        self.variance = "one_step" if self.backoff == "conformal" else (variance or self.scenario.controller.variance)
        if beta is None and self.backoff == "conformal" and safety == "scbf":
            beta = fitted_beta(self.scenario)
        self.horizon = int(horizon or self.scenario.controller.horizon)
        self.spec = ControllerSpec(type(self), self.scenario, (
            ("backoff", self.backoff), ("horizon", self.horizon), ("solver", solver), ("tol", tol),
            ("compiled", compiled), ("deadline_ms", self.deadline_ms), ("isolate", isolate),
            ("budget", self.budget), ("safety", safety), ("variance", self.variance), ("beta", beta)))
        self.safety = safety
        self.footprint = robot_geometry(self.scenario).footprint_radius
        self.ocp = build_ocp(self.scenario, self.horizon, self.backoff, self.footprint, safety, self.variance, beta)
        self.beta = self.ocp.beta
        nlp = {"x": self.ocp.w, "p": self.ocp.p, "f": self.ocp.f, "g": self.ocp.g}
        order = [solver] + [s for s in SOLVERS if s != solver]
        self.compiled = codegen.enabled() if compiled is None else bool(compiled)
        equality = self.ocp.equality.tolist()
        cc = self.scenario.controller
        # IPOPT's own wall-time stop is the deadline only when real time is what is limited;
        # otherwise a busy or slow machine would cut IPOPT where the budget says it may go on.
        wall_s = self.deadline_ms / 1000 if self.budget == "wall" else 10 * max(cc.net_ms, self.deadline_ms) / 1000
        max_iter = {"fatrop": cc.fatrop_max_iter, "ipopt": cc.ipopt_max_iter}

        def options(name: str) -> dict:
            return _solver_options(name, tol, equality, wall_s, max_iter[name])

        nlpsols = {name: ca.nlpsol(f"scbf_{name}", name, nlp, options(name)) for name in order}
        self._nlp_identity: bytes | None = None
        self._jacobian_build: codegen.LibraryBuild | None = None
        if self.compiled:
            # The first-choice solver gets compiled callbacks (IPOPT asks for other signatures,
            # so as the fallback it keeps the interpreted ones).
            first = order[0]
            self._nlp_identity = codegen.nlp_identity(nlpsols[first])      # keys the sensitivity's library too
            nlp_build = codegen.start_compiled_library(nlpsols[first])
            try:
                if differentiable:        # its KKT system built while gcc compiles the NLP's callbacks
                    self._jacobian_build = start_compiled_jacobian(self.ocp, self._nlp_identity)
            finally:
                library = str(nlp_build.wait())
            opts = options(first)
            opts.pop("expand")
            nlpsols[first] = ca.nlpsol(f"scbf_{first}", first, library, opts)
        self.theta_layout: ThetaLayout = self.ocp.theta_layout
        self._references: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        p_start = self.parameters(np.array(self.scenario.x0), 0.0, self.theta0, self._default_obstacles(0.0))
        warm_up = (np.asarray(self.ocp.initial_guess(p_start)).ravel(), p_start)
        self._outputs = InPlace(self.ocp.outputs)
        # the chance record's two functions, called at every step on NumPy buffers
        self._chance = None if self.ocp.chance is None else (InPlace(self.ocp.chance), InPlace(self.ocp.condition0))
        self._plan(*warm_up)                       # first calls are slow; not inside a deadline
        self._sigma_hat = warm_up[0][self.ocp.state_index[0][NX:]]    # Sigma_0 = Sigma_hat of (21c)
        self.solvers: dict[str, BoundedSolver] = {
            name: BoundedSolver(name, nlpsols[name], self.ocp.lbg, self.ocp.ubg, isolate=isolate, warm_up=warm_up)
            for name in order}
        for s in self.solvers.values():
            s.warm_up()
        self._order = order
        self.last_solution: Solution | None = None
        self._converged: tuple[np.ndarray, int] | None = None   # the last converged plan, steps ago
        self._steps = 0                                          # calls of act since reset
        self._late_step: dict[str, int] = {}      # wall clock: the step of a request a solver answers late
        self.history: list[SolveStats] = []
        self._sensitivity: PolicySensitivity | None = None
        self.last_sensitivity: SensitivityStats | None = None

    # ------------------------------------------------------------------ parameters
    @property
    def theta0(self) -> np.ndarray:
        return self.theta_layout.initial.copy()

    @property
    def theta_names(self) -> list[str]:
        return list(self.theta_layout.names)

    @property
    def theta_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.theta_layout.lower.copy(), self.theta_layout.upper.copy()

    @property
    def last_stats(self) -> SolveStats | None:
        """How the last :meth:`act` obtained its input (None before the first call)."""
        return None if self.last_solution is None else self.last_solution.stats

    @property
    def last_plan(self) -> np.ndarray | None:
        """The poses (N+1, 3) the last :meth:`act` predicted."""
        return None if self.last_solution is None else self.last_solution.poses

    def last_policy_jacobian(self) -> tuple[np.ndarray, bool]:
        """d pi / d theta (2, n_theta) at the last :meth:`act` (eq. 34), and whether it is defined."""
        if self.last_solution is None:
            raise RuntimeError("last_policy_jacobian() needs an act() first")
        return self.policy_jacobian_of(self.last_solution)

    @property
    def bounded(self) -> bool:
        """Whether every solver can be cut off at its time limit (child processes)."""
        return all(s.bounded for s in self.solvers.values())

    def reset(self) -> None:
        """Forget the previous plan (a new episode)."""
        self.last_solution = None
        self._converged = None
        self._steps = 0
        self._late_step = {}
        self.history = []

    def close(self) -> None:
        """End the solvers' child processes (the next solve starts them again), after a compile of
        the derivative's library still under way (it is kept in the cache for the next run)."""
        for s in self.solvers.values():
            s.close()
        if self._jacobian_build is not None:
            self._jacobian_build.wait()

    # ------------------------------------------------------------------ solving
    def _default_obstacles(self, t: float) -> np.ndarray:
        return fixed_obstacles(self.scenario, t)

    def parameters(self, x: np.ndarray, t: float, theta: np.ndarray, obstacles: np.ndarray | None = None) -> np.ndarray:
        """The NLP parameter vector for pose x at time t (heading unwrapped to the reference) among
        the obstacles of the step (n, 5) (:func:`obstacle_slots`; default the fixed ones at t)."""
        obstacles = self._default_obstacles(t) if obstacles is None else obstacles
        x_ref, u_ref = self._reference(t)
        x = np.asarray(x, dtype=float).reshape(NX).copy()
        x[2] += 2 * np.pi * np.round((x_ref[0, 2] - x[2]) / (2 * np.pi))
        slots = obstacle_slots(obstacles, x, self.ocp.n_obs, keep_order=not self.theta_layout.shared)
        return self.ocp.pack_parameters(x, x_ref, u_ref[:self.horizon], slots, theta, self.beta)

    def _reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """x_ref (N+1, 3) and u_ref (N+1, 2) over the horizon from t, remembered per t: episodes
        visit the same times, and recomputing them was a sixth of a step's Python work."""
        cached = self._references.get(t)
        if cached is None:
            if len(self._references) >= REFERENCE_CACHE:
                self._references.clear()
            times = t + self.scenario.Ts * np.arange(self.horizon + 1)
            cached = self._references[t] = reference(self.scenario, times)
        return cached

    def _plan(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Predicted poses (N+1, 3), applied inputs (N, 2), vech Sigma (N+1, 6), slacks (N, n_slack)."""
        self._outputs(w=w, p=p)
        return tuple(self._outputs.dense(name) for name in ("poses", "inputs", "sigmas", "slacks"))

    def _warm_start(self, p: np.ndarray) -> np.ndarray:
        """The previous solution shifted by one stage, or a rollout of the nominal model.

        Under the wall clock, after steps that fell back to the previous plan, the last solution
        that converged shifted by the steps since: a rollout of the nominal model is a cold start,
        slower than the deadline allows where obstacles crowd the way (``forest_dense``: FATROP
        past its limit from a rollout, every step after a fallback falling back in turn, to the
        end of the episode). The other budgets keep the rollout: their numbers stay those of
        every run before."""
        prev = self.last_solution
        if prev is not None and prev.stats.success:
            return self._shifted(prev.w, 1, p)
        if self.budget == "wall" and self._converged is not None and self._converged[1] < self.horizon:
            w, steps_ago = self._converged
            return self._shifted(w, steps_ago + 1, p)
        return np.asarray(self.ocp.initial_guess(p)).ravel()

    def _collect_late_plans(self) -> None:
        """A plan that a solver finished after its step gave up on it, and that converged, is the
        newest converged plan if it is newer than the last (the warm start of :meth:`_warm_start`):
        where a state needs more iterations than the deadline allows (``forest_dense``: 104 from a
        shifted plan, 230 ms), the late answer is what lets the next steps start near a solution
        instead of from a plan older still."""
        for name, solver in self.solvers.items():
            x = solver.collect_late()
            if solver.late:                               # still on it: its step stays recorded
                continue
            step = self._late_step.pop(name, None)
            if x is None or step is None:
                continue
            steps_ago = self._steps - step - 1          # the plan of step `step`, shifted to this one
            if self._converged is None or steps_ago < self._converged[1]:
                self._converged = (x, steps_ago)

    def _shifted(self, w: np.ndarray, stages: int, p: np.ndarray) -> np.ndarray:
        """The plan ``w`` moved ``stages`` stages ahead (its last stage repeated), from the pose in p."""
        shifted = w.copy()
        for index in (self.ocp.state_index, self.ocp.control_index):
            source = np.minimum(np.arange(len(index)) + stages, len(index) - 1)
            shifted[np.asarray(index).ravel()] = w[np.asarray(index)[source].ravel()]
        shifted[self.ocp.state_index[0]] = np.concatenate([p[:NX], self._sigma_hat])   # x_0 and Sigma_hat
        return shifted

    def _checked_obstacles(self, obstacles: np.ndarray | None, t: float) -> np.ndarray:
        if obstacles is None:
            return self._default_obstacles(t)
        try:
            perceived = np.asarray(obstacles, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"obstacles must be an (n, {len(PERCEIVED_FIELDS)}) array of numbers") from None
        if perceived.ndim != 2 or perceived.shape[1] != len(PERCEIVED_FIELDS):
            raise ValueError(f"obstacles must have shape (n, {len(PERCEIVED_FIELDS)}) = "
                             f"[{', '.join(PERCEIVED_FIELDS)}] per row, got shape {perceived.shape}")
        if not np.all(np.isfinite(perceived)):
            raise ValueError("obstacles must be finite")
        if np.any(perceived[:, 4] <= 0):
            raise ValueError("every obstacle's believed radius must be > 0")
        if not self.theta_layout.shared and len(perceived) != self.ocp.n_obs:
            raise ValueError(f"this controller's theta is per obstacle of a fixed layout of {self.ocp.n_obs} "
                             f"obstacles, got {len(perceived)} (theta_sharing = \"shared\" takes any layout)")
        return perceived

    def _checked(self, x: np.ndarray, t: float, theta: np.ndarray | None) -> tuple[np.ndarray, float, np.ndarray]:
        """The inputs of a solve, or ValueError naming the bad entry (before any solver runs)."""
        try:
            pose = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"pose must be three numbers [x, y, psi], got {x!r}") from None
        if pose.shape not in ((NX,), (NX, 1), (1, NX)):
            raise ValueError(f"pose must have shape ({NX},) = [x, y, psi], got shape {pose.shape}")
        pose = pose.reshape(NX)
        bad = [NAMES[i] for i in range(NX) if not math.isfinite(pose[i])]
        if bad:
            raise ValueError(f"pose entry {bad[0]} is {pose[NAMES.index(bad[0])]}: the pose must be finite")
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
            raise ValueError(f"time t must be a finite number, got {t!r}")
        theta = self.theta0 if theta is None else self.theta_layout.check(theta)
        return pose, float(t), theta

    def solve(self, x: np.ndarray, t: float, theta: np.ndarray | None = None,
              warm_start: np.ndarray | None = None, obstacles: np.ndarray | None = None) -> Solution:
        """Solve (21) at pose x, time t within the deadline; never raises on solver failure.

        Args:
            x: measured pose [x, y, psi], shape (3,).
            t: time (s) since the episode's start (selects the reference).
            theta: the parameters (default theta0); checked against their bounds.
            warm_start: initial guess of the decision variables (default: the shifted
                previous solution, or a rollout of the nominal model).
            obstacles: the obstacles of this step, (n, 5) rows [cx, cy, vx, vy, believed
                radius] (centre now, m/s); default the scenario's fixed obstacles.

        Returns:
            The :class:`Solution`; ``stats`` says which solver gave it, or that the
            shifted previous plan was used.

        Raises:
            ValueError: a non-finite or misshaped pose, time or theta.
        """
        start = time.perf_counter()
        collecting = gc.isenabled()
        gc.disable()               # a collection inside the deadline cost a soak a 57 ms overrun
        try:
            return self._solve(start, x, t, theta, warm_start, obstacles)
        finally:
            if collecting:
                gc.enable()

    def _solve(self, start: float, x: np.ndarray, t: float, theta: np.ndarray | None,
               warm_start: np.ndarray | None, obstacles: np.ndarray | None) -> Solution:
        x, t, theta = self._checked(x, t, theta)
        p = self.parameters(x, t, theta, self._checked_obstacles(obstacles, t))
        if self.budget == "wall":
            self._collect_late_plans()
        guess = self._warm_start(p) if warm_start is None else np.asarray(warm_start, dtype=float).ravel()
        attempts = self._attempts(start, guess, p)
        result = next((a for a in attempts if a.success), None)
        iterations = sum(a.iterations for a in attempts)
        timeouts = sum(a.outcome == "timeout" for a in attempts)
        summary = dict(attempts=tuple(f"{a.solver}:{a.outcome}" for a in attempts),
                       attempt_iterations=tuple(a.iterations for a in attempts), timeouts=timeouts,
                       attempt_ms=tuple(a.ms for a in attempts), attempt_forked=tuple(a.forked for a in attempts),
                       attempt_spare=tuple(a.spare for a in attempts),
                       net_cuts=timeouts if self.budget == "iterations" else 0, deadline_ms=self.deadline_ms)
        summary["spares_forked"] = self._keep_spares(start)
        status = attempts[-1].status
        if result is None:
            return self._fallback(p, start, iterations, status, summary)
        w = result.x
        poses, inputs, sigmas, slacks = self._plan(w, p)
        solve_ms = 1000 * (time.perf_counter() - start)
        stats = SolveStats(solve_ms=solve_ms, iterations=iterations, status=status, solver=result.solver,
                           fallback=result.solver != self._order[0], success=True,
                           max_slack=float(slacks.max()) if slacks.size else 0.0,
                           deadline_missed=solve_ms > self.deadline_ms, started=start, **summary)
        return Solution(poses=poses, inputs=inputs, covariances=vech_to_matrix(sigmas), slacks=slacks,
                        stats=stats, w=w, lam_g=result.lam_g, p=p, g=result.g)

    def _keep_spares(self, start: float) -> int:
        """Under the wall clock, fork a spare for every solver whose child has been replaced
        before (one that failed or ran out of time once will again) and that has none, where this
        step has SPARE_FORK_MS of its deadline left (the fork counts in this step's time): the next
        replacement then costs a step no fork. A controller whose solves never fail forks none.
        The other budgets do not limit a step's time, so they fork where a replacement is needed.
        The number forked."""
        if self.budget != "wall":
            return 0
        forked = 0
        for solver in self.solvers.values():
            if self.deadline_ms - 1000 * (time.perf_counter() - start) < SPARE_FORK_MS:
                break
            forked += solver.keep_spare(once_replaced=True)
        return forked

    def _attempts(self, start: float, guess: np.ndarray, p: np.ndarray) -> list[Attempt]:
        """Each solver in turn until one succeeds, each within its share of the budget.

        "iterations": every solver runs to its own iteration limit, and only the net (``net_ms``
        of CPU time) can cut it, so the outcome is the same on any machine. "cpu" and "wall":
        the deadline less RESERVE_MS is shared, the first-choice solver getting
        FIRST_CHOICE_SHARE of it and the other what is left."""
        attempts: list[Attempt] = []
        if self.budget == "iterations":
            net_s = self.scenario.controller.net_ms / 1000
            for name in self._order:
                attempts.append(self.solvers[name].solve(guess, p, net_s, clock="cpu"))
                if attempts[-1].success:
                    break
            return attempts
        budget_s = (self.deadline_ms - RESERVE_MS) / 1000
        charged_s = 0.0           # CPU clock: what the attempts so far used of the budget
        for n, name in enumerate(self._order):
            if self.budget == "wall":
                left = budget_s - (time.perf_counter() - start)
            else:
                left = budget_s - charged_s
            # Under the wall clock a second solver whose share would be under SECOND_CHOICE_MIN_MS
            # gets none, and the first choice may use all that is left.
            share = FIRST_CHOICE_SHARE
            if self.budget == "wall" and (1 - FIRST_CHOICE_SHARE) * budget_s < SECOND_CHOICE_MIN_MS / 1000:
                share = 1.0
            limit = min(left, share * budget_s) if n < len(self._order) - 1 else left
            if limit <= 0:
                attempts.append(Attempt(name, "timeout", "no time left in this step's deadline", 0, 0.0))
                continue
            attempt = self.solvers[name].solve(guess, p, limit, clock=self._clock)
            attempts.append(attempt)
            if getattr(self.solvers[name], "late", False):        # a solver without child processes is never late
                self._late_step[name] = self._steps
            # A cut-off attempt is charged its limit, not the CPU time measured when it was stopped:
            # that measurement varies by milliseconds from run to run, and with it the next
            # solver's limit and, at the margin, the outcome.
            used_ms = attempt.cpu_ms if np.isfinite(attempt.cpu_ms) else attempt.ms
            charged_s += limit if attempt.outcome == "timeout" else used_ms / 1000
            if attempt.success:
                break
        return attempts

    def _fallback(self, p: np.ndarray, start: float, iterations: int, status: str, summary: dict) -> Solution:
        """Both solvers failed: the previous plan shifted by one step, else the feedback law."""
        prev = self.last_solution
        low, high = np.array(self.scenario.inputs.low), np.array(self.scenario.inputs.high)
        if prev is not None and len(prev.inputs) > 1:
            inputs = np.vstack([prev.inputs[1:], prev.inputs[-1:]])
            poses = np.vstack([prev.poses[1:], prev.poses[-1:]])
            covariances, slacks, w = prev.covariances, prev.slacks, prev.w
        else:
            w = np.asarray(self.ocp.initial_guess(p)).ravel()
            poses, inputs, sigmas, slacks = self._plan(w, p)
            covariances = vech_to_matrix(sigmas)
        inputs = np.clip(np.nan_to_num(inputs, nan=0.0), low, high)
        solve_ms = 1000 * (time.perf_counter() - start)
        stats = SolveStats(solve_ms=solve_ms, iterations=iterations, status=status, solver="previous_plan",
                           fallback=True, success=False, max_slack=float("nan"),
                           deadline_missed=solve_ms > self.deadline_ms, started=start, **summary)
        return Solution(poses=poses, inputs=inputs, covariances=covariances, slacks=slacks, stats=stats,
                        w=w, lam_g=np.zeros(self.ocp.g.numel()), p=p, g=np.full(self.ocp.g.numel(), np.nan))

    def act(self, x: np.ndarray, t: float, theta: np.ndarray | None = None,
            obstacles: np.ndarray | None = None) -> np.ndarray:
        """pi_theta(x): the first applied input of the plan at pose x, time t, within the deadline.

        Args:
            x: measured pose [x, y, psi], shape (3,).
            t: time (s) since the episode's start.
            theta: the parameters (default theta0).
            obstacles: the obstacles of this step (n, 5), see :meth:`solve`.

        Returns:
            u_0 = u_bar_0 + K_theta e_0 (eq. 21b), shape (2,), inside the input bounds.
            ``last_solution.stats`` says how it was obtained.

        Raises:
            ValueError: a non-finite or misshaped pose, time or theta.
        """
        solution = self.solve(x, t, theta, obstacles=obstacles)
        self.last_solution = solution
        if solution.stats.success:
            self._converged = (solution.w, 0)
        elif self._converged is not None:
            self._converged = (self._converged[0], self._converged[1] + 1)
        self._steps += 1
        self.history.append(solution.stats)
        return solution.inputs[0].copy()

    # ------------------------------------------------------------------ sensitivities
    def prepare_sensitivity(self) -> None:
        """Build (and compile, once per machine) the KKT derivative (34) now, not at its first use:
        learning calls it before it starts worker processes, which then load it from the cache
        instead of each compiling it at once."""
        if self._sensitivity is None:
            self._sensitivity = PolicySensitivity(self.ocp, compiled=self.compiled, identity=self._nlp_identity,
                                                  started=self._jacobian_build)
            self._jacobian_build = None

    def policy_jacobian_of(self, solution: Solution) -> tuple[np.ndarray, bool]:
        """d pi / d theta (2, n_theta) at a solution, and whether it is defined there (eq. 34)."""
        self.prepare_sensitivity()
        if not solution.stats.success:
            self.last_sensitivity = SensitivityStats(False, "the NLP was not solved", 0, 0, 0.0)
            return np.zeros((NU, self.theta_layout.size)), False
        jac, stats = self._sensitivity.jacobian(solution.w, solution.lam_g, solution.p, solution.g)
        self.last_sensitivity = stats
        if not stats.ok:
            return np.zeros_like(jac), False
        return jac, True

    def policy_jacobian(self, x: np.ndarray, t: float, theta: np.ndarray | None = None,
                        obstacles: np.ndarray | None = None) -> np.ndarray:
        """d pi_theta(x) / d theta by the implicit function theorem on the KKT conditions (34).

        Solves the NLP at (x, t, theta) like :meth:`act` (warm-started, without changing the
        controller's plan).

        Args:
            x: measured pose [x, y, psi], shape (3,).
            t: time (s) since the episode's start.
            theta: the parameters (default theta0).

        Returns:
            Shape (2, n_theta), consistent with :meth:`act`. Where the derivative is undefined
            (failed solve, weakly active constraint) ``last_sensitivity.ok`` is False and the
            entries are NaN.
        """
        solution = self.solve(x, t, theta, obstacles=obstacles)
        jac, ok = self.policy_jacobian_of(solution)
        return jac if ok else np.full_like(jac, np.nan)

    def believed_circles(self, theta: np.ndarray | None = None,
                         obstacles: np.ndarray | None = None) -> tuple[tuple[float, float, float], ...]:
        """(cx, cy, believed radius + footprint) per obstacle (default: the fixed ones at t = 0), for drawing."""
        theta = self.theta0 if theta is None else theta
        perceived = self._default_obstacles(0.0) if obstacles is None else np.asarray(obstacles, float).reshape(-1, 5)
        if not len(perceived):
            return ()
        radius = theta[self.theta_layout.index("radius")]
        radii = radius[0] * perceived[:, 4] + radius[1] if self.theta_layout.shared else radius
        return tuple((float(c[0]), float(c[1]), float(r) + self.footprint) for c, r in zip(perceived, radii))

    # ------------------------------------------------------------------ the chance constraint
    def last_chance_record(self, x_next: np.ndarray) -> np.ndarray | None:
        """:meth:`chance_record` of the last :meth:`act`, with the pose that followed it."""
        return None if self.last_solution is None else self.chance_record(self.last_solution, x_next)

    def chance_record(self, solution: Solution, x_next: np.ndarray) -> np.ndarray | None:
        """What the stage-0 chance constraint (12) promised at a solution and what happened:
        rows [planned (7a), realised (7a) at the next pose ``x_next``, its standard deviation
        (the one the back-off multiplies), active (1: (21d) at its bound), used slot (1/0),
        slack used (1: the plan met (21d) only with its slack), the robot's realised speed over
        the step (m/s, from the two poses: the noise of (37) scales with v, so a robot held at
        rest by its constraint meets it almost surely)], one column per obstacle slot, shape
        (7, M). None without obstacles or a solved plan.

        Active means the stage-0 row of (21d) at its bound: its value within ACTIVE_RESIDUAL
        of zero, or its multiplier above ACTIVE_MULTIPLIER (the same test for every variant).
        Slack used means planned (7a) below its back-off ``beta sigma`` by more than
        ACTIVE_RESIDUAL: there the plan itself gave the promise up (no input met (21d))."""
        if self.ocp.chance is None or not solution.stats.success:
            return None
        chance, condition0 = self._chance
        chance(w=solution.w, p=solution.p)
        planned, std = chance.dense("values")[0], chance.dense("stds")[0]
        x_next = np.asarray(x_next, dtype=float).reshape(NX).copy()
        x0 = solution.p[:NX]
        x_next[2] += 2 * np.pi * np.round((x0[2] - x_next[2]) / (2 * np.pi))        # same branch as the plan
        realised = condition0(x0=x0, x1=x_next, p=solution.p)["values"].copy()
        rows = self.ocp.cbf_index[0]
        _, _, _, slots, beta, _ = self.ocp.unpack_parameters(solution.p)
        used = slots[:, 5]
        active = (solution.g[rows] <= ACTIVE_RESIDUAL) | (solution.lam_g[rows] < -ACTIVE_MULTIPLIER)
        slack_used = planned - beta * std < -ACTIVE_RESIDUAL
        speed = np.full(planned.shape, np.hypot(*(x_next[:2] - x0[:2])) / self.scenario.Ts)
        return np.vstack([planned, realised, std, active & (used > 0), used, slack_used & (used > 0), speed])


ACTIVE_RESIDUAL = 1e-4      # m^2: a row of (21d) this close to its bound is active
ACTIVE_MULTIPLIER = 1e-2    # or one whose multiplier is above this (CasADi: lam_g < 0 at a lower bound)


def fitted_beta(scenario: Scenario) -> float:
    """The conformal beta of a scenario: ``controller.calibration``, a file written by
    ``python -m scbf_mujoco.calibration fit`` (relative to the scenario file), for its eps."""
    import json
    from pathlib import Path

    name = scenario.controller.calibration
    if not name:
        raise ValueError(f"{scenario.name}: backoff = \"conformal\" needs a fitted beta: run "
                         f"python -m scbf_mujoco.calibration fit {scenario.name} --eps {scenario.epsilon:g} and name "
                         "its file as [controller] calibration, or pass beta=")
    path = Path(name)
    if not path.is_absolute() and Path(scenario.source).is_file():
        path = Path(scenario.source).parent / path
    try:
        fit = json.loads(path.read_text())
        # a curve fit (python -m scbf_mujoco.calibration curve) holds the beta of several eps
        fitted = {float(k): float(v) for k, v in fit["betas"].items()} if "betas" in fit \
            else {float(fit["eps"]): float(fit["beta"])}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{scenario.name}: controller.calibration {name!r}: not a calibration file ({err})") from None
    beta = next((b for e, b in fitted.items() if math.isclose(e, scenario.epsilon)), math.nan)
    if not math.isfinite(beta):
        raise ValueError(f"{scenario.name}: controller.calibration {name!r} was fitted for eps = "
                         f"{', '.join(f'{e:g}' for e in fitted)}, the scenario has eps = {scenario.epsilon:g}")
    return beta
