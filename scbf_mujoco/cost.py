"""The RL stage cost L(x, u) whose discounted sum is J(pi_theta), eq. (27).

    L = tracking_weight ||p - p_ref||^2 + input_weight ||u - u_ref||^2
        + collision_penalty [the robot touches an obstacle]
        + violation_penalty sum_i max(0, -h_true^i)

The safety terms come from the environment's ``info`` (contacts and h_true); the
learner never reads the true radii, only this cost.
"""

from __future__ import annotations

import numpy as np

from .scenario import Scenario


def stage_cost(scenario: Scenario, pose: np.ndarray, u: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray,
               info: dict) -> float:
    """L(x_k, u_k) of eq. (27) for the transition that ended with ``info``."""
    lc = scenario.learning
    err = np.asarray(pose[:2]) - np.asarray(x_ref[:2])
    du = np.asarray(u) - np.asarray(u_ref)
    violation = float(np.sum(np.maximum(0.0, -np.asarray(info["h_true"]))))
    return float(lc.tracking_weight * err @ err + lc.input_weight * du @ du
                 + lc.collision_penalty * float(info["cost"]) + lc.violation_penalty * violation)
