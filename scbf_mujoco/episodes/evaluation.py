"""Evaluate a controller on held-out noise seeds (:func:`evaluate`).

Evaluation seeds come from :func:`scbf_mujoco.episodes.seeds.evaluation_seeds` (a stream
of their own, disjoint from every other).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .metrics import summarise
from .rollout import Episode
from .runner import EpisodeJob, EpisodeRunner


def evaluate(runner: EpisodeRunner, theta: np.ndarray, seeds: list[int],
             on_episode: Callable[[int, Episode], None] | None = None,
             steps: int | None = None) -> tuple[dict, list[Episode]]:
    """Evaluate a controller without exploration, one episode per held-out seed.

    Args:
        runner: plays the episodes (:func:`~scbf_mujoco.episodes.runner.make_runner`; for one
            controller in this process ``SerialRunner(env, controller)``).
        theta: the controller's parameters.
        seeds: the episodes' noise seeds (:func:`~scbf_mujoco.episodes.seeds.evaluation_seeds`).
        on_episode: ``on_episode(i, episode)`` as each episode ends (progress; any order).
        steps: episode length (default the scenario's).

    Returns:
        Their figures (:func:`~scbf_mujoco.episodes.metrics.summarise`) and the episodes in the order of ``seeds``.
    """
    jobs = [EpisodeJob(seed=seed, theta=np.array(theta, dtype=float), steps=steps) for seed in seeds]
    episodes = runner.run(jobs, on_done=on_episode)
    return summarise(episodes), episodes
