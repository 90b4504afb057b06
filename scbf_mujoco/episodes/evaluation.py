"""Evaluate a controller on held-out noise seeds and summarise the episodes.

Evaluation seeds come from :func:`scbf_mujoco.episodes.seeds.evaluation_seeds` (a stream
of their own, disjoint from every other).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypedDict

import numpy as np

from ..control.controller import solver_health
from .rollout import Episode
from .runner import EpisodeJob, EpisodeRunner


class Summary(TypedDict):
    """One controller's block of ``metrics.json``: over the evaluated episodes."""

    episodes: int
    collision_rate: float                 # episodes with any contact or h_true < 0
    collision_rate_ci95: list[float]      # Wilson 95% interval
    unsafe_step_rate: float               # unsafe steps / all steps
    min_clearance: float                  # m, smallest over all episodes
    tracking_rmse: float                  # m (goal tasks: final distance to the goal)
    closed_loop_cost: float               # mean discounted RL cost, a sample of J (27)
    solve_ms_median: float
    solve_ms_p95: float
    solve_ms_p99: float
    solve_ms_max: float
    fallbacks: int
    solver_health: dict[str, int]         # :func:`~scbf_mujoco.control.controller.solver_health`
    collision_steps_per_episode: float


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(episodes: list[Episode]) -> Summary:
    """The metrics block of ``metrics.json`` for one controller."""
    n = len(episodes)
    collided = sum(ep.metrics["collided"] for ep in episodes)
    steps = sum(ep.metrics["steps"] for ep in episodes)
    unsafe = sum(ep.metrics["unsafe_steps"] for ep in episodes)
    solve_ms = np.array([s.solve_ms for ep in episodes for s in ep.stats])
    lo, hi = wilson_interval(collided, n)
    return {
        "episodes": n,
        "collision_rate": collided / n if n else float("nan"),
        "collision_rate_ci95": [lo, hi],
        "unsafe_step_rate": unsafe / steps if steps else float("nan"),
        "min_clearance": float(min(ep.metrics["min_clearance"] for ep in episodes)),
        "tracking_rmse": float(np.mean([ep.metrics["tracking_rmse"] for ep in episodes])),
        "closed_loop_cost": float(np.mean([ep.metrics["closed_loop_cost"] for ep in episodes])),
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "solve_ms_p99": float(np.percentile(solve_ms, 99)),
        "solve_ms_max": float(np.max(solve_ms)),
        "fallbacks": int(sum(ep.metrics["fallbacks"] for ep in episodes)),
        "solver_health": solver_health(s for ep in episodes for s in ep.stats),
        "collision_steps_per_episode": float(np.mean([ep.metrics["collision_steps"] for ep in episodes])),
    }


def evaluate(runner: EpisodeRunner, theta: np.ndarray, seeds: list[int],
             on_episode: Callable[[int, Episode], None] | None = None,
             steps: int | None = None) -> tuple[Summary, list[Episode]]:
    """Evaluate a controller without exploration, one episode per held-out seed.

    Args:
        runner: plays the episodes (:func:`~scbf_mujoco.episodes.runner.make_runner`; for one
            controller in this process ``SerialRunner(env, controller)``).
        theta: the controller's parameters.
        seeds: the episodes' noise seeds (:func:`~scbf_mujoco.episodes.seeds.evaluation_seeds`).
        on_episode: ``on_episode(i, episode)`` as each episode ends (progress; any order).
        steps: episode length (default the scenario's).

    Returns:
        The :class:`Summary` over the episodes, and the episodes in the order of ``seeds``.
    """
    jobs = [EpisodeJob(seed=seed, theta=np.array(theta, dtype=float), steps=steps) for seed in seeds]
    episodes = runner.run(jobs, on_done=on_episode)
    return summarise(episodes), episodes
