"""Evaluate a controller on held-out noise seeds and summarise the episodes.

Evaluation seeds are ``EVAL_SEED_BASE + seed * 10_000 + i``; learning never uses
seeds that large (see :func:`scbf_mujoco.learning.training_seed`).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .env import ScbfEnv
from .mpc import StochasticCbfMpc, solver_health
from .rollout import Episode, run_episode

EVAL_SEED_BASE = 10 ** 9


def evaluation_seeds(seed: int, episodes: int) -> list[int]:
    return [EVAL_SEED_BASE + seed * 10_000 + i for i in range(episodes)]


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(episodes: list[Episode]) -> dict:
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


def evaluate(env: ScbfEnv, controller: StochasticCbfMpc, theta: np.ndarray, seeds: list[int],
             on_episode: Callable[[int, Episode], None] | None = None) -> tuple[dict, list[Episode]]:
    """Run one episode per seed without exploration; returns the summary and the episodes."""
    episodes = []
    for i, seed in enumerate(seeds):
        ep = run_episode(env, controller, theta, seed=seed)
        episodes.append(ep)
        if on_episode is not None:
            on_episode(i, ep)
    return summarise(episodes), episodes
