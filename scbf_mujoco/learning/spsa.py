"""A simultaneous-perturbation estimate of grad J (27) from the RL step's own episodes, the
alternative to the DPG estimate (29) that ``[learning] gradient = "spsa"`` selects.

Why it is here: measured with ``python -m scbf_mujoco.gradcheck``, one batch's DPG estimate
points along an axis whose sign is a coin flip (docs/learning.md), and the line search of the
update (28) spends its tries finding the sign. A finite difference on common random numbers
measures the sign directly, at the price of more episodes. SPSA (Spall 1992) takes that
difference along random directions of all learned entries at once: for a Rademacher direction
``Delta`` in the update's scaled coordinates (``theta = theta0 + scale * eta``), the RL step's
batch is replayed at ``theta +- c * scale * Delta`` (the same noise and exploration seeds), and

    g_eta = (J(+) - J(-)) / (2 c) * Delta,     grad J = g_eta / scale,

unbiased to first order in ``c`` for E[Delta Delta^T] = I. Averaged over ``spsa_directions``
directions; each costs two batches and no policy sensitivity (34).

Seeds: the directions of RL step i of learning seed s come from
``numpy.random.default_rng((SPSA_STREAM, s, i))``, a stream no episode's seed meets.
"""

from __future__ import annotations

import numpy as np

from ..control.theta import ThetaLayout
from ..episodes.runner import EpisodeJob, EpisodeRunner
from ..problem.scenario import Scenario
from .errors import LearningError
from .exploration import exploring_jobs
from .optimiser import batch_J

SPSA_STREAM = 7_001    # the first word of the directions' seed sequence (module doc)


def rademacher_directions(seed: int, step: int, count: int, mask: np.ndarray) -> np.ndarray:
    """``count`` directions of +-1 on the learned entries (``mask``), 0 elsewhere: RL step
    ``step`` of learning seed ``seed`` always draws the same ones."""
    rng = np.random.default_rng((SPSA_STREAM, int(seed), int(step)))
    directions = np.zeros((count, mask.size))
    directions[:, mask] = rng.choice((-1.0, 1.0), size=(count, int(mask.sum())))
    return directions


def spsa_estimate(J_plus: np.ndarray, J_minus: np.ndarray, widths: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """grad J in theta's coordinates from paired measurements: ``widths[d]`` is the difference
    ``eta(+) - eta(-)`` of direction d (``2 c Delta`` where no bound cut it, less where the
    projection did; 0 on entries not perturbed), in the scaled coordinates."""
    J_plus, J_minus = np.asarray(J_plus, float), np.asarray(J_minus, float)
    widths = np.atleast_2d(np.asarray(widths, float))
    with np.errstate(divide="ignore", invalid="ignore"):
        g_eta = np.where(widths != 0, (J_plus - J_minus)[:, None] / widths, 0.0)
    return g_eta.mean(axis=0) / scale


def spsa_gradient(runner: EpisodeRunner, scenario: Scenario, layout: ThetaLayout, theta: np.ndarray,
                  mask: np.ndarray, scale: np.ndarray, step: int, seed: int) -> tuple[np.ndarray, dict]:
    """The SPSA estimate of grad J at ``theta`` (module doc) on RL step ``step``'s episodes
    (common random numbers with its batch), every perturbed batch played in one call of the
    runner. Returns the gradient and what it measured (``spsa_J_plus``, ``spsa_J_minus``)."""
    lc = scenario.learning
    directions = rademacher_directions(seed, step, lc.spsa_directions, mask)
    jobs: list[EpisodeJob] = []
    widths = np.zeros_like(directions)
    for d, delta in enumerate(directions):
        plus = layout.project(theta + lc.spsa_size * scale * delta)
        minus = layout.project(theta - lc.spsa_size * scale * delta)
        widths[d] = (plus - minus) / scale
        for point in (plus, minus):
            jobs.extend(exploring_jobs(scenario, point, step, seed, sensitivities=False))
    episodes = runner.run(jobs)
    batch = lc.episodes_per_step
    J = [batch_J(episodes[i * batch:(i + 1) * batch], lc.discount) for i in range(2 * len(directions))]
    J_plus, J_minus = np.array(J[0::2]), np.array(J[1::2])
    if not (np.all(np.isfinite(J_plus)) and np.all(np.isfinite(J_minus))):
        raise LearningError("NaN or inf in a perturbed batch's J; theta left unchanged")
    grad = spsa_estimate(J_plus, J_minus, widths, scale)
    grad[~mask] = 0.0
    return grad, {"spsa_J_plus": J_plus.tolist(), "spsa_J_minus": J_minus.tolist()}
