"""The RL stage cost L(x, u) whose discounted sum is J(pi_theta), eq. (27).

    L = tracking_weight ||p - p_ref||^2 + input_weight ||u - u_ref||^2
        + collision_penalty [the robot touches an obstacle]
        + violation_penalty sum_i max(0, -h_true^i)
        + proximity_penalty max(0, proximity_margin - clearance)

The safety terms come from the environment's ``info`` (contacts, h_true and the
clearance, the smallest gap between the robot's footprint and an obstacle over the
step); the learner never reads the true radii, only this cost. Why a proximity term:
MuJoCo's obstacles are solid, so the robot cannot enter them and h_true stays ~0 in
contact; the contact flag is a step function of the state, whose derivative is zero
wherever it is defined. A gap that costs continuously as it closes gives the policy
gradient (29) something to see before and during contact (off with margin 0).
"""

from __future__ import annotations

import numpy as np

from .scenario import Scenario


def rl_stage_cost(scenario: Scenario, pose: np.ndarray, u: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray,
               info: dict) -> float:
    """L(x_k, u_k) of eq. (27) for the transition that ended with ``info``."""
    lc = scenario.learning
    err = np.asarray(pose[:2]) - np.asarray(x_ref[:2])
    du = np.asarray(u) - np.asarray(u_ref)
    violation = float(np.sum(np.maximum(0.0, -np.asarray(info["h_true"]))))
    proximity = max(0.0, lc.proximity_margin - float(info["min_clearance"]))
    return float(lc.tracking_weight * err @ err + lc.input_weight * du @ du
                 + lc.collision_penalty * float(info["unsafe"]) + lc.violation_penalty * violation
                 + lc.proximity_penalty * proximity)
