"""Exploration of an RL step: centred Gaussian perturbations of the policy's input and the
episodes they drive, on seeds that a second call replays (common random numbers).

Seeds: RL step i, episode b of learning seed s uses noise seed
:func:`~scbf_mujoco.episodes.seeds.learning_seed` ``(s, i, b)`` and exploration seed
``+ EXPLORATION_OFFSET``; no other stream meets them (:mod:`scbf_mujoco.episodes.seeds`).
"""

from __future__ import annotations

import numpy as np

from ..episodes.rollout import Episode
from ..episodes.runner import EpisodeJob, EpisodeRunner
from ..episodes.seeds import EXPLORATION_OFFSET, learning_seed
from ..problem.scenario import Scenario


class CentredExploration:
    """Gaussian perturbation of u kept inside the input bounds without bias.

    Each component is drawn from N(0, std^2) truncated to [-m, m], m the distance of
    u to the nearer bound: a symmetric truncation, so the perturbation has mean zero
    (clipping to the bounds would not) and the applied input never leaves the box."""

    def __init__(self, std: np.ndarray, low: np.ndarray, high: np.ndarray, seed: int):
        self.std = np.asarray(std, dtype=float)
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self.rng = np.random.default_rng(seed)

    def __call__(self, u: np.ndarray, k: int = 0) -> np.ndarray:
        margin = np.maximum(np.minimum(u - self.low, self.high - u), 0.0)
        z = np.zeros_like(u)
        for i in range(u.size):
            if self.std[i] <= 0 or margin[i] <= 1e-9:
                continue
            for _ in range(50):
                candidate = self.rng.normal(0.0, self.std[i])
                if abs(candidate) <= margin[i]:
                    z[i] = candidate
                    break
        return u + z


def exploration_std(scenario: Scenario, step: int) -> np.ndarray:
    """The exploration std of RL step ``step`` (decaying geometrically)."""
    lc = scenario.learning
    return np.asarray(lc.exploration_std) * lc.exploration_decay ** step


def exploring_jobs(scenario: Scenario, theta: np.ndarray, step: int, seed: int,
                   sensitivities: bool = True) -> list[EpisodeJob]:
    """The episodes of RL step ``step``, with exploration (seeds: module doc), as jobs."""
    std = exploration_std(scenario, step)
    low, high = np.array(scenario.inputs.low, dtype=float), np.array(scenario.inputs.high, dtype=float)
    jobs = []
    for b in range(scenario.learning.episodes_per_step):
        s = learning_seed(seed, step, b)
        jobs.append(EpisodeJob(seed=s, theta=np.array(theta, dtype=float),
                               explore=CentredExploration(std, low, high, seed=s + EXPLORATION_OFFSET),
                               sensitivities=sensitivities))
    return jobs


def exploring_episodes(runner: EpisodeRunner, scenario: Scenario, theta: np.ndarray, step: int, seed: int,
                       sensitivities: bool = True) -> list[Episode]:
    """The episodes of RL step ``step``, played by ``runner``. The same call with another theta
    replays the same noise and exploration draws (common random numbers)."""
    return runner.run(exploring_jobs(scenario, theta, step, seed, sensitivities))
