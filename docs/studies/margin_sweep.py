"""The radius margin's price: failures, tracking RMSE and time at rest against one entry of theta.

    python docs/studies/margin_sweep.py sidewalk --values 1.0,1.05,1.1,1.15 --oracle --set Q_psi=1,P_psi=1
    python docs/studies/margin_sweep.py sidewalk --theta runs/benchmark/learned/sidewalk/seed-5/theta.json \
        --values 1.2,1.25,1.3,1.4
    python docs/studies/margin_sweep.py sidewalk --parameter radius_margin --values 0,0.03,0.05,0.07 \
        --set radius_scale=1.25 --evaluation-seed 1
    python docs/studies/margin_sweep.py sidewalk --theta runs/benchmark/learned/sidewalk/seed-2/theta.json \
        --average 10-30 --evaluation-seed 1

``--parameter`` (default ``radius_scale``) takes each of ``--values``; ``--set`` fixes other
entries; the rest of theta stays as given (default the nominal theta0). ``--average FIRST-LAST``
replaces the given theta by the mean of the iterates of RL steps FIRST..LAST in the
``history.csv`` beside it (an average of the learner's walk, where the learner returns its last
iterate); without ``--values`` the study then evaluates that theta alone. ``--oracle`` tells the
controller the true radii. The episodes are the held-out ones of ``--evaluation-seed``: 0, the
benchmark's, so that a scale of 1 reproduces its ``oracle`` or ``scbf-cantelli`` cell; 1, layouts
no table reports, on which the sidewalk's weights were chosen. Study of docs/learning.md, "The
sidewalk".
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
from pathlib import Path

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


def averaged_iterates(theta_file: str, steps: str) -> dict[str, float]:
    """The mean of theta over RL steps FIRST..LAST (1-based, both included) of the history.csv beside
    ``theta_file``: its rows are the iterates after each RL step, named as in theta.json."""
    try:
        first, last = (int(v) for v in steps.split("-"))
    except ValueError:
        raise SystemExit(f"--average takes FIRST-LAST, two RL steps, e.g. 10-30; got {steps!r}") from None
    data = json.loads(Path(theta_file).read_text())
    names = list(data.get("theta", data))
    with open(Path(theta_file).parent / "history.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if first <= int(r["rl_step"]) <= last]
    if not rows:
        raise SystemExit(f"--average {steps}: no RL step of that range in the history beside {theta_file}")
    return {n: float(np.mean([float(r[n]) for r in rows])) for n in names}


def one_value(scenario_name: str, theta_file: str | None, oracle: bool, fixed: dict[str, float], parameter: str,
              value: float | None, episodes: int, evaluation_seed: int) -> dict:
    """Every held-out episode at one value of ``parameter`` (None: theta as given, with ``fixed``):
    the means the study prints."""
    scenario = load(scenario_name)
    if oracle:
        scenario = scenario.replace(controller=dataclasses.replace(scenario.controller, radii="true"))
    controller, env = StochasticCbfMpc(scenario), ScbfEnv(scenario)
    theta = controller.theta0.copy() if theta_file is None else load_json(theta_file, controller.theta_layout)
    settings = dict(fixed) if value is None else {**fixed, parameter: value}
    for name, fixed_value in settings.items():
        theta[controller.theta_names.index(name)] = fixed_value
    rmse, failed, rest = [], [], []
    for seed in evaluation_seeds(evaluation_seed, episodes):
        ep = run_episode(env, controller, theta, seed=seed)
        speed = np.linalg.norm(np.diff(ep.poses[:, :2], axis=0), axis=1) / scenario.Ts
        rmse.append(ep.metrics["tracking_rmse"])
        failed.append(ep.metrics["failed"])
        rest.append(float((speed < AT_REST).sum() * scenario.Ts))
    return {"value": value, "failure": float(np.mean(failed)), "rmse": float(np.mean(rmse)),
            "rmse_median": float(np.median(rmse)), "at_rest_s": float(np.mean(rest)),
            "worst_rmse": sorted(rmse)[-5:]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenario")
    p.add_argument("--values", help="comma list of the values of --parameter (default: theta as given)")
    p.add_argument("--parameter", default="radius_scale", help="the entry of theta swept (default radius_scale)")
    p.add_argument("--set", default="", metavar="NAME=V,...", help="entries of theta fixed for every value")
    p.add_argument("--evaluation-seed", type=int, default=0, help="held-out episodes of this seed (default 0)")
    p.add_argument("--theta", help="theta.json whose other entries to keep (default theta0)")
    p.add_argument("--average", metavar="FIRST-LAST",
                   help="the mean of --theta's iterates over these RL steps (its history.csv) instead of it")
    p.add_argument("--oracle", action="store_true", help="tell the controller the true radii")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args()
    values = [float(v) for v in a.values.split(",")] if a.values else [None]
    fixed = {k: float(v) for k, v in (item.split("=") for item in a.set.split(",") if item)}
    if a.average:
        if not a.theta:
            raise SystemExit("--average needs --theta (the theta.json whose history.csv to average)")
        fixed = {**averaged_iterates(a.theta, a.average), **fixed}
    # the package's task pool: its workers end with this command if it is killed
    results = run_tasks([(v, one_value, (a.scenario, a.theta, a.oracle, fixed, a.parameter, v, a.episodes,
                                         a.evaluation_seed)) for v in values], a.workers)
    rows = [results[v] for v in values]
    print(f"| {a.parameter} | failure | tracking RMSE (m) | median | at rest (s) | worst five RMSE |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        value = "as given" if r["value"] is None else f"{r['value']:g}"
        print(f"| {value} | {r['failure']:.0%} | {r['rmse']:.3f} | {r['rmse_median']:.3f} | "
              f"{r['at_rest_s']:.2f} | {', '.join(f'{v:.2f}' for v in r['worst_rmse'])} |")


if __name__ == "__main__":
    main()
