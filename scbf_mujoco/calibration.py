"""The calibration of epsilon: does the chance constraint (12) deliver its probability in MuJoCo?

(12) promises ``P[CBF_i(x_{k+1}, x_k) >= 0] >= 1 - eps`` at every step. On the path-planning
family (exact radii), for each eps of :data:`EPSILONS` and both back-offs, the controller
(nominal theta) runs ``episodes`` held-out episodes; at every closed-loop step k and for every
obstacle i the realised value of the stage-0 CBF condition is recorded,

    CBF_i(x_{k+1}, x_k) = h_i(x_{k+1}) - h_i(x_k) + kappa(h_i(x_k))       (7a)

with the controller's own h (believed radius + footprint) and kappa, at the realised MuJoCo
poses x_k and x_{k+1}. Reported per cell, with Wilson 95% intervals:

- the violation frequency over all (step, obstacle) pairs;
- the violation frequency over the pairs where the stage-0 constraint is active (the tight
  test): the plan's own stage-0 value, CBF_i(x_1|k, x_k) with x_1|k the predicted next pose,
  is within ``ACTIVE_TOL`` of zero;
- the episode failure rate (any contact or h_true < 0).

Seeds: the evaluation seeds of ``seed`` (never used in learning).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

EPSILONS = (0.05, 0.1, 0.2, 0.3, 0.4)
BACKOFFS = ("cantelli", "gaussian")
ACTIVE_TOL = 1e-3       # m^2: |predicted stage-0 CBF| below this counts as active
SCENARIO = "path_planning"


def stage0_values(controller, episode) -> tuple[np.ndarray, np.ndarray]:
    """Realised and predicted stage-0 CBF values, each (T, n_obs) (module doc)."""
    from .control import cbf

    theta = controller.theta0
    lay = controller.layout
    kappa = theta[lay.index("kappa")].reshape(len(controller.scenario.obstacles), -1)
    radii = theta[lay.index("radius")] + controller.footprint
    poses, predicted = episode.poses, episode.predicted_next
    realised = np.zeros((len(poses) - 1, len(radii)))
    planned = np.zeros_like(realised)
    for i, o in enumerate(controller.scenario.obstacles):
        for k in range(len(poses) - 1):
            realised[k, i] = float(cbf.cbf(poses[k], poses[k + 1], o.center, radii[i], kappa[i]))
            planned[k, i] = float(cbf.cbf(poses[k], predicted[k], o.center, radii[i], kappa[i]))
    return realised, planned


def calibration_cell(eps: float, backoff: str, seeds: list[int], workers: int) -> dict:
    """One (eps, back-off) cell of the calibration."""
    from .control.mpc import StochasticCbfMpc
    from .evaluation import evaluate, wilson_interval
    from .runner import make_runner
    from .scenario import load
    from .sim.env import ScbfEnv

    started = time.perf_counter()
    base = load(SCENARIO)
    sc = base.replace(epsilon=eps, controller=dataclasses.replace(base.controller, backoff=backoff))
    controller = StochasticCbfMpc(sc)
    try:
        with make_runner(controller, ScbfEnv(sc), workers=workers) as runner:
            _, episodes = evaluate(runner, controller.theta0, seeds)
        values = [stage0_values(controller, ep) for ep in episodes]
    finally:
        controller.close()
    realised = np.concatenate([r for r, _ in values])
    planned = np.concatenate([p for _, p in values])
    solved = np.concatenate([[s.success for s in ep.stats] for ep in episodes])[:, None] & np.isfinite(planned)
    active = solved & (np.abs(planned) <= ACTIVE_TOL)
    violated = realised < 0
    n_all, v_all = violated.size, int(violated.sum())
    n_act, v_act = int(active.sum()), int((violated & active).sum())
    failed = sum(ep.metrics["collided"] for ep in episodes)
    return {"eps": eps, "backoff": backoff, "episodes": len(episodes), "pairs": n_all,
            "violation_all": v_all / n_all, "violation_all_ci95": list(wilson_interval(v_all, n_all)),
            "active_pairs": n_act, "violation_active": v_act / n_act if n_act else float("nan"),
            "violation_active_ci95": list(wilson_interval(v_act, n_act)),
            "failure_rate": failed / len(episodes), "failure_rate_ci95": list(wilson_interval(failed, len(episodes))),
            "wall_s": time.perf_counter() - started}


def calibrate(out: Path, episodes: int, seed: int, workers: int, log: Callable[[str], None] = print) -> list[dict]:
    """Every (eps, back-off) cell, one atomic file each under ``out/calibration/`` (resumable)."""
    import json

    from .evaluation import evaluation_seeds
    from .files import write_json

    folder = out / "calibration"
    folder.mkdir(parents=True, exist_ok=True)
    seeds = evaluation_seeds(seed, episodes)
    rows = []
    for backoff in BACKOFFS:
        for eps in EPSILONS:
            path = folder / f"{backoff}-eps-{eps:g}.json"
            if path.is_file():
                rows.append(json.loads(path.read_text()))
                continue
            row = calibration_cell(eps, backoff, seeds, workers)
            write_json(path, row)
            log(f"calibration {backoff} eps = {eps:g}: violations {100 * row['violation_all']:.2f}% of all pairs, "
                f"{100 * row['violation_active']:.1f}% of {row['active_pairs']} active ones, "
                f"failures {100 * row['failure_rate']:.0f}%")
            rows.append(row)
    return rows


def calibration_table(rows: list[dict]) -> str:
    lines = ["## Calibration of epsilon (path planning, exact radii)", "",
             "Violation: realised stage-0 CBF condition (7a) < 0 at the MuJoCo poses, per (step, obstacle); "
             "active: the plan's own stage-0 value within 1e-3 of zero. Wilson 95% intervals.", "",
             "| back-off | eps | violations, all steps | violations, active steps | active pairs | episode failures |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lo, hi = r["violation_all_ci95"]
        alo, ahi = r["violation_active_ci95"]
        flo, fhi = r["failure_rate_ci95"]
        lines.append(f"| {r['backoff']} | {r['eps']:g} | {100 * r['violation_all']:.2f}% ({100 * lo:.2f}-"
                     f"{100 * hi:.2f}%) | {100 * r['violation_active']:.1f}% ({100 * alo:.1f}-{100 * ahi:.1f}%) | "
                     f"{r['active_pairs']} | {100 * r['failure_rate']:.0f}% ({100 * flo:.0f}-{100 * fhi:.0f}%) |")
    return "\n".join(lines) + "\n"


def calibration_figure(path: Path, rows: list[dict]) -> Path:
    """Nominal eps against the empirical violation frequency (all and active steps), the diagonal."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    colours = {"cantelli": "tab:blue", "gaussian": "tab:orange"}
    for backoff in BACKOFFS:
        cell = [r for r in rows if r["backoff"] == backoff]
        if not cell:
            continue
        eps = np.array([r["eps"] for r in cell])
        for key, style, label in (("violation_active", "-o", "active steps"), ("violation_all", "--s", "all steps")):
            y = np.array([r[key] for r in cell])
            ci = np.array([r[f"{key}_ci95"] for r in cell])
            ax.errorbar(eps, y, yerr=[y - ci[:, 0], ci[:, 1] - y], fmt=style, color=colours[backoff], capsize=3,
                        label=f"{backoff}, {label}")
    ax.plot([0, 0.5], [0, 0.5], "k:", label="promised: eps")
    ax.set_xlabel("nominal eps")
    ax.set_ylabel("empirical violation frequency")
    ax.set_title("calibration of the chance constraint (12)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
