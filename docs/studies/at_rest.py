"""Solver iterations per control step with the robot at rest and moving: forest_sparse, 20 held-out
episodes of evaluation seed 9, each scbf variant (``scbf-conformal`` at the beta fitted for eps 0.3
by ``--preset calibration``, read from its folder).

    python docs/studies/at_rest.py runs/at-rest.json

At rest: the applied speed below 0.02 m/s (the robot at the goal, or held by a constraint).
Iterations are those of every solver a step tried (FATROP, and IPOPT where it rescued), and do not
depend on the machine's speed (the default "iterations" budget). Study of docs/speed.md.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from scbf_mujoco.controllers import make
from scbf_mujoco.episodes.rollout import run_episode
from scbf_mujoco.episodes.seeds import evaluation_seeds
from scbf_mujoco.sim.env import ScbfEnv

FIT = Path("runs/benchmark-calibration/calibration/fits/forest_sparse-eps-0.3.json")
REST_SPEED = 0.02     # m/s


def summary(iterations: list[int]) -> dict:
    values = np.array(iterations)
    return {"steps": int(values.size), "median": float(np.median(values)), "mean": float(values.mean()),
            "p95": float(np.percentile(values, 95)), "max": int(values.max())}


def main() -> None:
    beta = json.loads(FIT.read_text())["beta"]
    variants = [("scbf-cantelli", {}), ("scbf-gaussian", {}), ("scbf-onestep", {}), ("scbf-conformal", {"beta": beta})]
    out = {}
    for name, options in variants:
        controller = make(name, "forest_sparse", **options)
        env = ScbfEnv(controller.scenario)
        rest, moving, solvers = [], [], {}
        for seed in evaluation_seeds(9, 20):
            episode = run_episode(env, controller, seed=seed)
            for u, stats in zip(episode.inputs, episode.stats):
                (rest if abs(u[0]) < REST_SPEED else moving).append(stats.iterations)
                solvers[stats.solver] = solvers.get(stats.solver, 0) + 1
        controller.close()
        out[name] = {"at_rest": summary(rest), "moving": summary(moving), "steps_by_solver": solvers}
        print(name, out[name], flush=True)
    Path(sys.argv[1]).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
