"""What the controller does, against a recording (``tests/data/closed_loop_sensitivity_eps0.npz``),
first made with the code before the speed work and made again when the interpreted sensitivity
stopped declaring near-singular KKT systems undefined (as the compiled one never did): the
poses, inputs and solvers were the same to the last bit, and the derivative changed at the
one step of the tracking episode where the KKT matrix is near singular.

Faster solves and sensitivities must not change the closed loop: exploring episodes of both
paper scenarios, with d pi / d theta at every step, are played again and compared with the
recording. The deadline is one that no solve reaches, so that the comparison is of the
numerics and not of which solves a slower or faster solver finishes in time.

Two recordings: ``closed_loop_sensitivity_eps0.npz`` of the paper's covariance model
(``[controller] noise_speed_floor = 0``: the noise of (37) vanishes at rest), made before the
floor existed, so that the paper's controller is still the one it was; and
``closed_loop_floor_0.05.npz`` of the default (the noise held at 0.05 m/s or above,
``control/dynamics.noise_gain``), recorded when the floor was introduced.

The closed loop is compared on whatever machine the suite runs on, so the recordings are of the
arithmetic that does not depend on the processor: the controller (CasADi, FATROP) gives the same
bits on an AVX-512 machine and on one without it (tested below: fed a recording's poses, it
gives that recording's inputs and derivatives to the last bit on both), and the pose and the
reference are computed with the C library's scalar functions, not NumPy's (which picks its own
vector routines on AVX-512; sim/geometry.py). The floor's recording was made again on
2026-12-16 on a machine without AVX-512 once that was so: the first one, made with NumPy's
arctan2 on an AVX-512 machine, had a heading 3-4 ulp away at step 60 of the tracking case, which
the closed loop grew into a 1e-5 input at step 64 (a near tie of two solutions) and 0.46 m.

Record again (only on purpose, from the code to be trusted):
``SCBF_MUJOCO_COMPILE=0 python tests/test_regression.py FLOOR OUT.npz``.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.episodes.rollout import run_episode
from scbf_mujoco.problem.scenario import load
from scbf_mujoco.sim.env import ScbfEnv

RECORDINGS = {0.0: Path(__file__).parent / "data" / "closed_loop_sensitivity_eps0.npz",
              0.05: Path(__file__).parent / "data" / "closed_loop_floor_0.05.npz"}   # noise_speed_floor -> file
CASES = (("tracking", 0, 150), ("path_planning", 1, 80))     # scenario, noise seed, steps
NO_DEADLINE_MS = 5000.0


def play_cases(floor: float) -> dict[str, np.ndarray]:
    """Poses, policy inputs and d pi / d theta (0 where undefined) of each case's episode, with the
    covariance model's noise held at speed ``floor`` or above."""
    out = {}
    for name, seed, steps in CASES:
        sc = load(name)
        sc = sc.replace(controller=dataclasses.replace(sc.controller, noise_speed_floor=floor))
        controller = StochasticCbfMpc(sc, compiled=False, deadline_ms=NO_DEADLINE_MS)
        noise = np.random.default_rng(seed).normal(0.0, [0.05, 0.3], size=(steps, 2))
        episode = run_episode(ScbfEnv(sc), controller, seed=seed, sensitivities=True, steps=steps,
                              explore=lambda u, k: u + noise[k])
        controller.close()
        out[f"{name}_poses"] = episode.poses
        out[f"{name}_inputs"] = episode.policy_inputs
        out[f"{name}_jacobians"] = np.where(episode.jacobian_ok[:, None, None], episode.jacobians, 0.0)
        out[f"{name}_solvers"] = np.array([s.solver for s in episode.stats])
    return out


def fed_the_recorded_poses(floor: float, recorded) -> None:
    """The controller alone, step by step on the recording's poses (its own warm starts, the
    exploration and the physics left out): the recorded inputs, solvers and d pi / d theta."""
    for name, seed, _ in CASES:
        sc = load(name)
        sc = sc.replace(controller=dataclasses.replace(sc.controller, noise_speed_floor=floor))
        controller = StochasticCbfMpc(sc, compiled=False, deadline_ms=NO_DEADLINE_MS)
        _, info = ScbfEnv(sc).reset(seed=seed)            # the obstacles (fixed in both scenarios)
        poses, inputs, ref = recorded[f"{name}_poses"], recorded[f"{name}_inputs"], recorded[f"{name}_jacobians"]
        for k in range(len(inputs)):
            u = controller.act(poses[k], k * sc.Ts, controller.theta0, info["obstacles"])
            jac, ok = controller.last_policy_jacobian()
            assert controller.last_stats.solver == recorded[f"{name}_solvers"][k], (name, k)
            np.testing.assert_allclose(u, inputs[k], rtol=0, atol=1e-6, err_msg=f"{name} step {k}")
            scale = max(np.abs(ref[k]).max(), 1.0)
            assert np.all(np.abs(np.where(ok, jac, 0.0) - ref[k]) <= 1e-6 * scale), (name, k)
        controller.close()


def pose_gap(played: np.ndarray, recorded: np.ndarray) -> float:
    """The largest difference of two pose sequences; infinite where their lengths differ (an
    episode that ended at another step)."""
    return float(np.max(np.abs(played - recorded))) if played.shape == recorded.shape else float("inf")


@pytest.mark.parametrize("floor", sorted(RECORDINGS))
def test_closed_loop_and_sensitivities_match_the_recording(floor):
    """The closed loop against the recording; and the controller fed the recorded poses, which
    separates the controller from the physics. Where the closed loop's poses are the recorded ones
    to the last bit, the controller was fed exactly those poses in that order, so its inputs,
    solvers and derivatives, compared below, are the fed controller's; only where they differ is
    the controller fed the recording separately (first, so that a failure names its part)."""
    recorded = np.load(RECORDINGS[floor])
    played = play_cases(floor)
    apart = {name: pose_gap(played[f"{name}_poses"], recorded[f"{name}_poses"]) for name, _, _ in CASES}
    print("closed-loop poses, largest difference from the recording:", apart)
    if any(apart.values()):
        fed_the_recorded_poses(floor, recorded)
    for name, _, _ in CASES:
        np.testing.assert_array_equal(played[f"{name}_solvers"], recorded[f"{name}_solvers"])
        np.testing.assert_allclose(played[f"{name}_poses"], recorded[f"{name}_poses"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(played[f"{name}_inputs"], recorded[f"{name}_inputs"], rtol=0, atol=1e-6)
        jac, ref = played[f"{name}_jacobians"], recorded[f"{name}_jacobians"]
        scale = np.maximum(np.abs(ref).max(axis=(1, 2), keepdims=True), 1.0)     # each step's largest entry
        assert np.all(np.abs(jac - ref) <= 1e-6 * scale), np.max(np.abs(jac - ref) / scale)


if __name__ == "__main__":
    np.savez_compressed(sys.argv[2], **play_cases(float(sys.argv[1])))
