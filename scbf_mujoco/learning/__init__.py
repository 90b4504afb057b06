"""Learning theta by deterministic policy gradient with a compatible critic (section IV).

Rooms: :mod:`.exploration` (perturbations and the episodes of an RL step),
:mod:`.critic` (LSTD value, compatible advantage, gradient (29)-(32)),
:mod:`.optimiser` (the update (28) with a trust region kept by a test on J),
:mod:`.checkpoint` (results and resumable checkpoints), :mod:`.dpg` (the loop).
"""

from .checkpoint import CHECKPOINT, LearningResult, read_checkpoint
from .critic import (
                     Batch,
                     advantage_targets,
                     batch_from_episodes,
                     compatible_weights,
                     dpg_gradient,
                     lstd_value,
                     policy_gradient,
                     value_features,
)
from .dpg import LearningRun, learn, rl_step
from .errors import LearningError
from .exploration import CentredExploration, exploration_std, exploring_episodes, exploring_jobs
from .optimiser import (
                     LineSearchResult,
                     TrustRegion,
                     batch_J,
                     discounted_cost,
                     failed_episodes,
                     line_search,
                     parameter_scale,
)

__all__ = [
    "CHECKPOINT", "Batch", "CentredExploration", "LearningError", "LearningResult", "LearningRun", "LineSearchResult",
    "TrustRegion", "advantage_targets", "batch_J", "batch_from_episodes", "compatible_weights", "failed_episodes",
    "discounted_cost", "dpg_gradient", "exploration_std", "exploring_episodes", "exploring_jobs", "learn",
    "line_search", "lstd_value", "parameter_scale", "policy_gradient", "read_checkpoint", "rl_step", "value_features",
]
