"""Every seed stream in one place, disjoint by construction.

An episode is fixed by its seed: the noise of (36)-(37) and, for a ``[layout]`` scenario, the
obstacles drawn for it. So an evaluation episode that is also a learning episode is a
held-out result learned on; the streams below never meet. Each is an affine map of its
indices into its own half-open range, and each index is checked against the bound that keeps
the map one-to-one and inside its range (a ``ValueError`` names the index otherwise):

============================  ==========================================  =====================
stream                        seed                                        range
============================  ==========================================  =====================
learning (seed s, RL step i,  ``s * 1_000_003 + 1000 i + b``              [0, 10**9)
episode b; line search too)
evaluation (seed s, ep. i)    ``10**9 + 10_000 s + i``                    [10**9, 2 * 10**9)
calibration (s, round r, i)   ``3 * 10**9 + 100_000 s + 1000 r + i``      [3e9, 4e9)
finite differences (s, i)     ``4 * 10**9 + 1000 s + i``                  [4e9, 4.1e9)
soak (s, episode i)           ``5 * 10**9 + 10**6 s + i``                 [5e9, 6e9)
recorded states (scenario j,  ``6 * 10**9 + 10**5 j + i``                 [6e9, 6.01e9)
episode i; solvercheck)
============================  ==========================================  =====================

The learning formula is the one every shipped result was made with (learning seeds 0..998);
it used to be unbounded, so that learning seed 1010 trained at RL step 97 on held-out episode
30 of evaluation seed 1010 (``tests/test_seeds.py`` keeps that case). The line search replays
its step's learning seeds (common random numbers); the gradient check's DPG batches are
learning episodes of learning seeds ``GRADCHECK_LEARNING_SEED + ...``; exploration draws
(:class:`~scbf_mujoco.learning.exploration.CentredExploration`) are a generator of another
kind, seeded ``EXPLORATION_OFFSET`` above their episode's seed.
"""

from __future__ import annotations

LEARNING_SEEDS = 999            # learning seeds 0..998
RL_STEPS = 1000                 # RL steps 0..999 of one learning run
EPISODES_PER_STEP = 500         # episodes 0..499 of one RL step (exploration seeds sit 500 above)
EXPLORATION_OFFSET = 500
EVALUATION_BASE, EVALUATION_SEEDS, EVALUATION_EPISODES = 10 ** 9, 100_000, 10_000
# 100 rounds: a curve fit (one v(beta) for every eps of a scenario) plays more rounds than a per-eps fit's 6-10
CALIBRATION_BASE, CALIBRATION_SEEDS, CALIBRATION_ROUNDS, CALIBRATION_EPISODES = 3 * 10 ** 9, 10_000, 100, 1000
FD_BASE, FD_SEEDS, FD_EPISODES = 4 * 10 ** 9, 100_000, 1000
SOAK_BASE, SOAK_SEEDS, SOAK_EPISODES = 5 * 10 ** 9, 1000, 10 ** 6
RECORDING_BASE, RECORDING_SCENARIOS, RECORDING_EPISODES = 6 * 10 ** 9, 100, 10 ** 5
GRADCHECK_LEARNING_SEED = 900   # the gradient check's DPG batches: learning seeds 900 + 10 seed + b


def _index(name: str, value: int, bound: int) -> int:
    if isinstance(value, bool) or int(value) != value or not 0 <= value < bound:
        raise ValueError(f"{name} must be an integer in 0..{bound - 1}, got {value!r}")
    return int(value)


def learning_seed(seed: int, step: int, episode: int) -> int:
    """The noise seed of episode ``episode`` of RL step ``step`` of learning seed ``seed``."""
    return (_index("learning seed", seed, LEARNING_SEEDS) * 1_000_003 + 1000 * _index("RL step", step, RL_STEPS)
            + _index("episode of an RL step", episode, EPISODES_PER_STEP))


def evaluation_seeds(seed: int, episodes: int) -> list[int]:
    """The held-out episodes of evaluation seed ``seed`` (the same for every controller)."""
    _index("evaluation seed", seed, EVALUATION_SEEDS)
    _index("evaluation episodes", episodes, EVALUATION_EPISODES + 1)
    return [EVALUATION_BASE + 10_000 * seed + i for i in range(episodes)]


def calibration_seeds(seed: int, round_: int, episodes: int) -> list[int]:
    """The episodes of calibration round ``round_`` of calibration seed ``seed``."""
    _index("calibration seed", seed, CALIBRATION_SEEDS)
    _index("calibration round", round_, CALIBRATION_ROUNDS)
    _index("calibration episodes", episodes, CALIBRATION_EPISODES + 1)
    return [CALIBRATION_BASE + 100_000 * seed + 1000 * round_ + i for i in range(episodes)]


def finite_difference_seeds(seed: int, episodes: int) -> list[int]:
    """The episodes on which the gradient check takes its finite differences."""
    _index("gradient-check seed", seed, FD_SEEDS)
    _index("finite-difference episodes", episodes, FD_EPISODES + 1)
    return [FD_BASE + 1000 * seed + i for i in range(episodes)]


def soak_seed(seed: int, episode: int) -> int:
    """The noise seed of soak episode ``episode`` of soak seed ``seed``."""
    return SOAK_BASE + 10 ** 6 * _index("soak seed", seed, SOAK_SEEDS) + _index("soak episode", episode, SOAK_EPISODES)


def gradcheck_learning_seed(seed: int, batch: int) -> int:
    """The learning seed of the gradient check's DPG batch ``batch`` (a learning stream)."""
    return GRADCHECK_LEARNING_SEED + 10 * _index("gradient-check seed", seed, 9) + _index("DPG batch", batch, 10)


def recording_seed(scenario: int, episode: int) -> int:
    """The noise seed of episode ``episode`` of the ``scenario``-th scenario of a solver check's
    recording (:mod:`scbf_mujoco.solvercheck`)."""
    return (RECORDING_BASE + RECORDING_EPISODES * _index("recorded scenario", scenario, RECORDING_SCENARIOS)
            + _index("recorded episode", episode, RECORDING_EPISODES))


STREAMS = {   # name -> (first value, end of range): the ranges do not overlap
    "learning": (0, EVALUATION_BASE),
    "evaluation": (EVALUATION_BASE, 2 * EVALUATION_BASE),
    "calibration": (CALIBRATION_BASE, CALIBRATION_BASE + 10 ** 9),
    "finite differences": (FD_BASE, FD_BASE + FD_SEEDS * 1000),
    "soak": (SOAK_BASE, SOAK_BASE + SOAK_SEEDS * 10 ** 6),
    "recording": (RECORDING_BASE, RECORDING_BASE + RECORDING_SCENARIOS * RECORDING_EPISODES),
}
