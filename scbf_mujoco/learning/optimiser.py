"""The update (28): a step along the estimated gradient in scaled coordinates, kept only
where J, re-measured on common random numbers, falls, no more episodes fail and, where the
scenario asks (``[learning] guard_risk``), the estimated contact risk does not rise past a
bound (a trust region with a line search)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..control.mpc import StochasticCbfMpc
from ..episodes.rollout import Episode
from ..episodes.runner import EpisodeRunner
from ..problem.scenario import Scenario
from .exploration import exploring_episodes


@dataclass
class TrustRegion:
    """The step length of the update, in coordinates scaled per parameter, kept by a test on J.

    A step goes a distance t along the steepest descent of the scaled gradient
    (``theta = theta0 + scale * eta``, so ``dJ/d eta = scale * grad``):
    ``theta' = Proj(theta - t * scale * g_eta / ||g_eta||)``, eq. (28), and is taken only if
    J, re-measured on the same noise and exploration seeds (common random numbers), falls.
    The line search tries t = radius, then -radius, radius / 2 and -radius / 2, and keeps
    the first that lowers J; when none does, the step is rejected. Why both signs: on the
    tracking task the sign of the estimate is a coin flip from one batch to the next
    while its axis carries the information (see ``python -m scbf_mujoco.gradcheck``), and
    the measurement on common random numbers tells the sign reliably. The radius grows
    after the first try succeeds and halves after a rejection, between ``min_radius`` and
    ``max_radius``."""

    radius: float
    min_radius: float
    max_radius: float
    grow: float = 1.5

    def line(self) -> tuple[float, ...]:
        """The step lengths the line search tries, in order."""
        return (self.radius, -self.radius, self.radius / 2, -self.radius / 2)

    def direction(self, grad: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """The unit step of the scaled gradient, mapped back to theta's coordinates."""
        g_eta = scale * grad
        norm = np.linalg.norm(g_eta)
        return scale * g_eta / norm if norm > 0 else np.zeros_like(grad)

    def accepted(self, first_try: bool) -> None:
        if first_try:
            self.radius = min(self.radius * self.grow, self.max_radius)

    def rejected(self) -> None:
        self.radius = max(self.radius / 2, self.min_radius)

    def state(self) -> dict:
        return {"radius": self.radius}

    def load(self, state: dict) -> None:
        self.radius = float(state["radius"])

    @classmethod
    def for_scenario(cls, scenario: Scenario) -> TrustRegion:
        lr = scenario.learning.learning_rate
        return cls(radius=lr, min_radius=lr / 16, max_radius=8 * lr)


def parameter_scale(theta0: np.ndarray) -> np.ndarray:
    """Per-parameter step scale: relative for sizeable entries, 0.1 for those that start near 0."""
    return np.maximum(np.abs(theta0), 0.1)


def discounted_cost(costs: np.ndarray, gamma: float) -> float:
    """sum_k gamma^k L_k of one episode: its sample of J (27)."""
    return float(np.sum(gamma ** np.arange(len(costs)) * np.asarray(costs)))


def batch_J(episodes: list[Episode], gamma: float) -> float:
    """The mean discounted RL cost of a batch of episodes."""
    return float(np.mean([discounted_cost(ep.costs, gamma) for ep in episodes]))


def failed_episodes(episodes: list[Episode]) -> int:
    """Episodes of a batch that failed: a contact in MuJoCo or a true clearance of zero."""
    return int(sum(ep.metrics["failed"] for ep in episodes))


RISK_SD_FLOOR = 1e-3   # m: the spread of a batch whose episodes pass at the same clearance


def contact_risk(episodes: list[Episode]) -> float:
    """P[an episode's smallest true clearance < 0], from a normal fit to the batch's per-episode
    minima (their sample standard deviation floored at RISK_SD_FLOOR). A batch of a dozen
    episodes shows a contact of 5% per episode about half the time, but the clearances it does
    show (a gap of 2 cm, spread 1 cm) already say that the robot passes that close: the estimate
    rises smoothly as a step brings the robot nearer, where the count of failed episodes jumps.
    A failed episode counts at its clearance (about zero: MuJoCo's obstacles are solid)."""
    minima = np.array([ep.metrics["min_clearance"] for ep in episodes], dtype=float)
    if minima.size < 2:
        return float(minima.size == 1 and minima[0] <= 0.0)
    sd = max(float(np.std(minima, ddof=1)), RISK_SD_FLOOR)
    return 0.5 * math.erfc(float(minima.mean()) / (sd * math.sqrt(2.0)))


def guards_risk(scenario: Scenario, failures: int) -> bool:
    """Whether the line search bounds the contact risk: where the scenario asks
    (``guard_risk > 0``) and no episode of the batch at theta failed (contacts too rare to count)."""
    return scenario.learning.guard_risk > 0 and failures == 0


@dataclass(frozen=True)
class LineSearchResult:
    """What the line search kept: theta (the old one when rejected), its J, the tries, the step
    length (0 when rejected), the kept theta's failed episodes on the common random numbers (None
    unguarded), how many tries lowered J but were refused for more failed episodes, the kept
    theta's contact risk (:func:`contact_risk`; None unguarded) and how many tries were refused
    for it."""

    theta: np.ndarray
    J: float
    tries: int
    length: float
    failures: int | None
    refused_for_failures: int
    risk: float | None = None
    refused_for_risk: int = 0

    @property
    def accepted(self) -> bool:
        return self.length != 0.0


def line_search(runner: EpisodeRunner, controller: StochasticCbfMpc, theta: np.ndarray, grad: np.ndarray, J: float,
                region: TrustRegion, mask: np.ndarray, step: int, seed: int,
                scenario: Scenario | None = None, failures: int | None = None,
                risk: float | None = None) -> LineSearchResult:
    """The update (28) along the scaled gradient, kept only where J, re-measured on RL step
    ``step``'s noise and exploration seeds (common random numbers), falls below the batch's J,
    and, given ``failures`` (the batch's failed episodes at theta), where no more of those
    episodes fail: a lower J bought with contact (a cheaper path that grazes) is not a step a
    safety-critical learner keeps. Fewer contact steps in episodes that fail anyway are not
    asked for: in a batch that touches in every episode, J (its contact and depth costs) is the
    better guide. Given ``risk`` (the batch's :func:`contact_risk` at theta), a candidate whose
    risk on the same episodes exceeds both it and ``[learning] guard_risk`` is refused too: the
    contacts too rare for the batch to show (a radius learned past the true one a millimetre at a
    time). An RL step asks for it only where no episode of the batch failed (:func:`guards_risk`): where contacts
    are common the failure count sees them, and a risk near 1 is too noisy to judge a step by
    (on bend3_under it refused every step that would have made the robot safe). Updates the
    trust region."""
    scenario = scenario or controller.scenario
    gamma = scenario.learning.discount
    direction = region.direction(grad, parameter_scale(controller.theta0))
    direction[~mask] = 0.0
    tries = refused = refused_risk = 0
    risk_bound = None if risk is None else max(risk, scenario.learning.guard_risk)
    for tries, t in enumerate(region.line(), start=1):
        candidate = controller.theta_layout.project(theta - t * direction)
        episodes = exploring_episodes(runner, scenario, candidate, step, seed, sensitivities=False)
        J_candidate = batch_J(episodes, gamma)
        if J_candidate >= J:
            continue
        candidate_failures = failed_episodes(episodes)
        if failures is not None and candidate_failures > failures:
            refused += 1
            continue
        candidate_risk = None if risk_bound is None else contact_risk(episodes)
        if candidate_risk is not None and candidate_risk > risk_bound:
            refused_risk += 1
            continue
        region.accepted(first_try=tries == 1)
        return LineSearchResult(candidate, J_candidate, tries, t, None if failures is None else candidate_failures,
                                refused, candidate_risk, refused_risk)
    region.rejected()
    return LineSearchResult(theta, J, tries, 0.0, failures, refused, risk, refused_risk)
