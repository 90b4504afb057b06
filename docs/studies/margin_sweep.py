"""The radius margin's price: failures, tracking RMSE and time at rest against radius_scale.

    python docs/studies/margin_sweep.py sidewalk --scales 1.0,1.05,1.1,1.15 --oracle
    python docs/studies/margin_sweep.py sidewalk --theta runs/benchmark/learned/sidewalk/seed-5/theta.json \
        --scales 1.2,1.25,1.3,1.4

Every other entry of theta stays as given (default the nominal theta0); ``--oracle`` tells the
controller the true radii. The episodes are the benchmark's held-out ones (evaluation seed 0),
so a scale of 1 reproduces its ``oracle`` or ``scbf-cantelli`` cell. Study of docs/learning.md,
"Safe but slow on the sidewalk".
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import scbf_mujoco  # noqa: F401  (before mujoco: the package sets the renderer up)
from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.control.theta import load_json
from scbf_mujoco.episodes.rollout import run_episode
from scbf_mujoco.episodes.runner import run_tasks
from scbf_mujoco.episodes.seeds import evaluation_seeds
from scbf_mujoco.problem.scenario import load
from scbf_mujoco.sim.env import ScbfEnv

AT_REST = 0.05   # m/s: a step slower than this counts as standing


def one_scale(scenario_name: str, theta_file: str | None, oracle: bool, scale: float, episodes: int) -> dict:
    """Every held-out episode at one radius_scale: the means the study prints."""
    scenario = load(scenario_name)
    if oracle:
        scenario = scenario.replace(controller=dataclasses.replace(scenario.controller, radii="true"))
    controller, env = StochasticCbfMpc(scenario), ScbfEnv(scenario)
    theta = controller.theta0.copy() if theta_file is None else load_json(theta_file, controller.theta_layout)
    theta[controller.theta_names.index("radius_scale")] = scale
    rmse, failed, rest = [], [], []
    for seed in evaluation_seeds(0, episodes):
        ep = run_episode(env, controller, theta, seed=seed)
        speed = np.linalg.norm(np.diff(ep.poses[:, :2], axis=0), axis=1) / scenario.Ts
        rmse.append(ep.metrics["tracking_rmse"])
        failed.append(ep.metrics["failed"])
        rest.append(float((speed < AT_REST).sum() * scenario.Ts))
    return {"scale": scale, "failure": float(np.mean(failed)), "rmse": float(np.mean(rmse)),
            "rmse_median": float(np.median(rmse)), "at_rest_s": float(np.mean(rest)),
            "worst_rmse": sorted(rmse)[-5:]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenario")
    p.add_argument("--scales", required=True, help="comma list of radius_scale values")
    p.add_argument("--theta", help="theta.json whose other entries to keep (default theta0)")
    p.add_argument("--oracle", action="store_true", help="tell the controller the true radii")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args()
    scales = [float(s) for s in a.scales.split(",")]
    # the package's task pool: its workers end with this command if it is killed
    results = run_tasks([(s, one_scale, (a.scenario, a.theta, a.oracle, s, a.episodes)) for s in scales], a.workers)
    rows = [results[s] for s in scales]
    print("| radius_scale | failure | tracking RMSE (m) | median | at rest (s) | worst five RMSE |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['scale']:.2f} | {r['failure']:.0%} | {r['rmse']:.3f} | {r['rmse_median']:.3f} | "
              f"{r['at_rest_s']:.2f} | {', '.join(f'{v:.2f}' for v in r['worst_rmse'])} |")


if __name__ == "__main__":
    main()
