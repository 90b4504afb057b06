"""What every controller of the benchmark offers its callers (rollouts, learning, reports).

A controller maps the measured pose, the time and the obstacles of the step to an input,
``act(x, t, theta, obstacles)``, and
says how it got it (:class:`SolveStats` of the last call). The stochastic CBF-MPC, the
straightforward reference formulation and the baselines all satisfy :class:`Controller`;
callers never ask which one they hold. A controller whose policy can be differentiated
in theta (eq. 34) also satisfies :class:`DifferentiableController`, which learning needs.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class SolveStats:
    """What one call of :meth:`StochasticCbfMpc.act` did.

    ``attempts`` lists each solver tried and how it ended, e.g.
    ``("fatrop:timeout", "ipopt:success")``, with the iterations of each in
    ``attempt_iterations``; ``timeouts`` counts the ones cut off at their time limit, and
    ``net_cuts`` those of them cut by the CPU-time net of the "iterations" budget (the one
    thing that can still make two runs of a seed differ). ``solve_ms`` is the whole call,
    parameters to plan; ``deadline_missed`` says whether it took longer than ``deadline_ms``;
    ``started`` is when the call began on ``time.perf_counter`` (CLOCK_MONOTONIC on Linux, one
    clock for every process, so a soak can set a late step beside what the machine did then).
    All three are timing fields: they differ from run to run."""

    solve_ms: float
    iterations: int
    status: str
    solver: str              # "fatrop", "ipopt" or "previous_plan"
    fallback: bool           # True unless the first-choice solver succeeded
    success: bool            # an NLP solver converged
    max_slack: float
    attempts: tuple[str, ...] = ()
    timeouts: int = 0
    attempt_iterations: tuple[int, ...] = ()
    net_cuts: int = 0
    deadline_ms: float = float("inf")
    deadline_missed: bool = False
    started: float = float("nan")
    attempt_ms: tuple[float, ...] = ()       # each attempt's wall time (a timing field)
    attempt_forked: tuple[bool, ...] = ()    # whether it started a new solver process
    attempt_spare: tuple[bool, ...] = ()     # whether a spare solver process took over (no fork)
    spares_forked: int = 0                   # spare solver processes forked at the end of the call


HEALTH_KEYS = ("solves", "first_choice_ok", "first_choice_failed", "rescued", "timeouts", "net_cuts", "previous_plan",
               "deadline_misses")


def solver_health(stats: Iterable[SolveStats]) -> dict[str, int]:
    """Counts over steps: solves; first-choice solver succeeded / failed (its timeouts included);
    rescued by the second solver; attempts cut off at their time limit, and those of them cut by
    the net of the "iterations" budget; steps that applied the shifted previous plan (both
    failed); steps past their deadline on the wall clock (a timing field)."""
    counts = dict.fromkeys(HEALTH_KEYS, 0)
    for s in stats:
        counts["solves"] += 1
        counts["first_choice_ok"] += int(not s.fallback)
        counts["first_choice_failed"] += int(s.fallback)
        counts["rescued"] += int(s.fallback and s.success)
        counts["timeouts"] += s.timeouts
        counts["net_cuts"] += s.net_cuts
        counts["previous_plan"] += int(not s.success)
        counts["deadline_misses"] += int(s.deadline_missed)
    return counts


@dataclass(frozen=True)
class ControllerSpec:
    """How to build a controller again in another process (a worker, a Ray actor):
    ``factory(scenario, **options)`` gives a controller that acts exactly like the original."""

    factory: Any                                  # a class (pickled by its qualified name)
    scenario: Any                                 # the Scenario
    options: tuple[tuple[str, Any], ...] = ()

    def build(self) -> Controller:
        return self.factory(self.scenario, **dict(self.options))


@runtime_checkable
class Controller(Protocol):
    """A feedback law of the measured pose and time, parameterised by theta."""

    @property
    def theta0(self) -> np.ndarray:
        """The parameters it starts from (its nominal theta)."""

    @property
    def last_stats(self) -> SolveStats | None:
        """How the last :meth:`act` obtained its input (None before the first call)."""

    @property
    def last_plan(self) -> np.ndarray | None:
        """The poses it predicted at the last call, (N+1, 3), or None (a non-predictive law)."""

    def reset(self) -> None:
        """Forget everything of the previous episode."""

    def act(self, x: np.ndarray, t: float, theta: np.ndarray | None = None,
            obstacles: np.ndarray | None = None) -> np.ndarray:
        """The input u (2,) at pose x (3,) and time t (s), inside the input bounds, among the obstacles
        of the step, (n, 5) rows [cx, cy, vx, vy, believed radius] (default: the scenario's fixed ones)."""

    def believed_circles(self, theta: np.ndarray | None = None,
                         obstacles: np.ndarray | None = None) -> tuple[tuple[float, float, float], ...]:
        """(cx, cy, radius the controller keeps clear of, footprint included) per obstacle, for drawing."""

    def close(self) -> None:
        """Release processes or solvers it holds."""


@runtime_checkable
class DifferentiableController(Controller, Protocol):
    """A controller whose policy has a derivative in theta (learning needs it)."""

    def last_policy_jacobian(self) -> tuple[np.ndarray, bool]:
        """d pi / d theta (2, n_theta) at the last :meth:`act`, and whether it is defined there."""

    def prepare_sensitivity(self) -> None:
        """Get the derivative's machinery ready now (e.g. compile it) rather than at its first use."""


@runtime_checkable
class ChanceConstrainedController(Controller, Protocol):
    """A controller that promises the chance constraint (12) at stage 0 and can say, after the
    step, what it promised and what happened (the calibration study needs it)."""

    def last_chance_record(self, x_next: np.ndarray) -> np.ndarray | None:
        """(7, M): planned (7a), realised (7a) at ``x_next``, its standard deviation, active,
        used slot, slack used, realised speed; one column per obstacle slot (None where nothing
        was promised; :meth:`~scbf_mujoco.control.mpc.StochasticCbfMpc.chance_record`)."""
