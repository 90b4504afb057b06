"""The calibration of epsilon: does the chance constraint (12) deliver its probability in MuJoCo?

(12) promises ``P[CBF_i(x_{k+1}, x_k) >= 0] >= 1 - eps`` at every step. A controller that
keeps the promise violates the realised condition (7a),

    c_0 = h_i(x_{k+1}) - h_i(x_k) + kappa(h_i(x_k)),

with its own h (believed radius + footprint) and kappa at the realised MuJoCo poses, at most
an eps share of the steps where the stage-0 constraint (21d) is *active* (at its bound: its
residual within ``ACTIVE_RESIDUAL``, or its multiplier positive; the same test for every
variant, :meth:`~scbf_mujoco.control.mpc.StochasticCbfMpc.chance_record`). Where it is not
active the promise holds with room to spare, so the active steps are the tight test.

The conformal back-off (``backoff = "conformal"``): on calibration episodes, on active
stage-0 pairs, the score ``s = (planned c_0 - realised c_0) / sigma_0`` (sigma_0 the one-step
standard deviation, :func:`~scbf_mujoco.control.cbf.condition_std`); beta(eps) is the
``ceil((n + 1)(1 - eps))``-th smallest of the n scores (split conformal: coverage between
``1 - eps`` and ``1 - eps + 1/(n + 1)`` for exchangeable scores). The closed loop changes with
beta, so the fit is repeated under the fitted controller for a few rounds, each on fresh
episodes: measured in MuJoCo, the scores move with beta (a larger margin slows the robot where
the constraint is active, and the model's error there is not Gaussian noise), so a round's
quantile is taken only where it lies between the betas already seen to be too small (below the
quantile of their own scores) and too large, and their midpoint otherwise (a bracketed fixed
point); a round with too few active
pairs for a quantile at its eps is played again at the same beta, its scores pooled. The
fitted beta is the smallest that a round played and found at or above its own scores' quantile
(for that closed loop the split-conformal guarantee holds); every round's beta, coverage and
quantile is kept in the fit's file.

Commands::

    python -m scbf_mujoco.calibration fit SCENARIO --eps E [--episodes K] [--rounds R] [--out FILE]

writes the fit (name it in the scenario as ``[controller] calibration = "FILE"``); the study
over controllers, scenarios and eps is ``python -m scbf_mujoco.benchmark --calibration``.

Seeds: calibration episodes use their own stream (``CALIBRATION_SEED_BASE``), disjoint from
every learning and evaluation seed; a study cell plays the evaluation seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

EPSILONS = (0.05, 0.1, 0.2, 0.3, 0.4)
ROUNDS = 4
FIT_EPISODES = 40
CALIBRATION_SEED_BASE = 3 * 10 ** 9     # + 10_000 seed + 1000 round + i: no learning or evaluation seed


def calibration_seeds(seed: int, round_: int, episodes: int) -> list[int]:
    """The episodes of round ``round_`` of a fit with ``seed`` (at most 1000 per round)."""
    if not 0 < episodes <= 1000:
        raise ValueError(f"a calibration round has 1 to 1000 episodes, got {episodes}")
    return [CALIBRATION_SEED_BASE + 10_000 * seed + 1000 * round_ + i for i in range(episodes)]


def chance_pairs(episodes: Sequence) -> dict[str, np.ndarray]:
    """Every (step, used obstacle slot) pair with a solved plan, over the episodes: the planned and
    realised (7a), its standard deviation and whether (21d) was active (flat arrays)."""
    records = [ep.chance.transpose(0, 2, 1).reshape(-1, 5) for ep in episodes if ep.chance is not None]
    if not records or not sum(len(r) for r in records):
        raise ValueError("these episodes carry no chance records (a controller without the chance constraint?)")
    rows = np.concatenate(records)
    rows = rows[np.isfinite(rows[:, 0]) & (rows[:, 4] > 0)]
    return {"planned": rows[:, 0], "realised": rows[:, 1], "std": rows[:, 2], "active": rows[:, 3] > 0}


def scores(pairs: dict[str, np.ndarray]) -> np.ndarray:
    """The conformal scores (planned c_0 - realised c_0) / sigma_0 of the active pairs."""
    act = pairs["active"]
    return (pairs["planned"][act] - pairs["realised"][act]) / pairs["std"][act]


def conformal_quantile(values: np.ndarray, eps: float) -> float:
    """The ceil((n + 1)(1 - eps))-th smallest of n scores (split conformal)."""
    n = len(values)
    k = math.ceil((n + 1) * (1 - eps))
    if k > n:
        raise ValueError(f"{n} active pairs are too few for eps = {eps:g} (need at least {math.ceil(1 / eps - 1)})")
    return float(np.sort(values)[k - 1])


def play(scenario, controller: str, seeds: list[int], workers: int, theta: np.ndarray | None = None,
         **options) -> list:
    """The episodes of ``controller`` (a registry name) on ``seeds``."""
    from .controllers import make
    from .runner import EpisodeJob, make_runner
    from .sim.env import ScbfEnv

    ctrl = make(controller, scenario, **options)
    try:
        theta = ctrl.theta0 if theta is None else theta
        with make_runner(ctrl, ScbfEnv(scenario), workers=workers) as runner:
            return runner.run([EpisodeJob(seed=s, theta=theta) for s in seeds])
    finally:
        ctrl.close()


def fit(scenario, eps: float, episodes: int = FIT_EPISODES, rounds: int = ROUNDS, seed: int = 0, workers: int = 1,
        theta: np.ndarray | None = None, log: Callable[[str], None] = print) -> dict:
    """Fit the conformal beta of ``scenario`` at ``eps`` (module doc); the fit's record."""
    from .control import cbf
    from .evaluation import wilson_interval
    from .scenario import load

    started = time.perf_counter()
    sc = load(scenario).replace(epsilon=eps)
    beta = cbf.backoff(eps, "gaussian")     # round 0: the quantile a calibrated Gaussian model would have
    low, high = 0.0, math.inf               # betas seen to be below / above their own scores' quantile
    pooled, pooled_violated = np.zeros(0), 0     # the scores of the rounds played at the current beta
    history = []
    for r in range(rounds):
        pairs = chance_pairs(play(sc, "scbf-conformal", calibration_seeds(seed, r, episodes), workers, theta,
                                  beta=beta))
        s = scores(pairs)
        violated = int(np.sum(pairs["realised"][pairs["active"]] < 0))
        pooled, pooled_violated = np.concatenate([pooled, s]), pooled_violated + violated
        n = len(pooled)
        try:
            quantile = conformal_quantile(pooled, eps)
        except ValueError:
            quantile = math.nan
        if math.isnan(quantile):
            proposal = beta          # too few active pairs to say anything at this eps: play again
        else:
            if quantile > beta:          # more than eps of the scores lie above beta: beta is too small
                low = max(low, beta)
            else:
                high = min(high, beta)
            # The scores move with beta (a larger margin makes the robot slower where it is active),
            # so the next beta is the quantile where it lies between the betas seen to be too small
            # and too large, and their midpoint (or twice the too-small one) where it does not.
            if low < quantile < high:
                proposal = quantile
            elif math.isinf(high):
                proposal = 2 * max(low, beta)
            else:
                proposal = (low + high) / 2
        history.append({"round": r, "beta": beta, "active_pairs": len(s), "pooled_pairs": n,
                        "violation_active": pooled_violated / max(n, 1),
                        "violation_active_ci95": list(wilson_interval(pooled_violated, n)), "quantile": quantile,
                        "next_beta": proposal})
        log(f"fit {sc.name} eps = {eps:g}, round {r}: beta {beta:.3f}: {100 * pooled_violated / max(n, 1):.1f}% "
            f"of {n} active pairs violated; quantile {quantile:.3f} -> next beta {proposal:.3f}")
        if proposal != beta:
            pooled, pooled_violated = np.zeros(0), 0
        beta = proposal
    fitted = validated_beta(history)
    return {"scenario": sc.name, "eps": eps, "beta": fitted, "last_proposal": beta, "variance": "one_step",
            "episodes_per_round": episodes,
            "rounds": history, "seed": seed, "theta": None if theta is None else [float(v) for v in theta],
            "wall_s": time.perf_counter() - started}


def validated_beta(history: list[dict]) -> float:
    """The fitted beta of a fit's rounds: the smallest beta that a round played and found at or above
    the conformal quantile of its own scores (the guarantee then holds for the closed loop that
    produced them: P[s <= beta] >= P[s <= quantile] >= 1 - eps); the last proposal, unvalidated,
    only where no round was."""
    validated = [r["beta"] for r in history if np.isfinite(r["quantile"]) and r["quantile"] <= r["beta"]]
    return min(validated) if validated else history[-1]["next_beta"]


def study_cell(scenario, controller: str, eps: float, seeds: list[int], workers: int, beta: float | None = None,
               theta: np.ndarray | None = None) -> dict:
    """One row of the calibration study: ``controller`` on ``scenario`` at ``eps`` (module doc)."""
    from .benchmark import cell_metrics
    from .evaluation import wilson_interval
    from .scenario import load

    started = time.perf_counter()
    sc = load(scenario).replace(epsilon=eps)
    options = {} if beta is None else {"beta": beta}
    episodes = play(sc, controller, seeds, workers, theta, **options)
    pairs = chance_pairs(episodes)
    violated = pairs["realised"] < 0
    n_all, v_all = violated.size, int(violated.sum())
    n_act, v_act = int(pairs["active"].sum()), int((violated & pairs["active"]).sum())
    metrics = cell_metrics(sc, episodes)
    row = {"controller": controller, "scenario": sc.name, "eps": eps, "beta": beta, "episodes": len(episodes),
           "pairs": n_all, "violation_all": v_all / n_all, "violation_all_ci95": list(wilson_interval(v_all, n_all)),
           "active_pairs": n_act, "violation_active": v_act / n_act if n_act else float("nan"),
           "violation_active_ci95": list(wilson_interval(v_act, n_act))}
    keep = ("failure_rate", "failure_rate_ci95", "success_rate", "success_rate_ci95", "time_to_goal",
            "final_distance", "tracking_rmse", "solver_health")
    row.update({k: metrics[k] for k in keep if k in metrics})
    row["wall_s"] = time.perf_counter() - started
    return row


def fit_path(out: Path, scenario: str, eps: float) -> Path:
    return out / "calibration" / "fits" / f"{scenario}-eps-{eps:g}.json"


def cached_fit(out: Path, scenario, eps: float, episodes: int, workers: int, log: Callable[[str], None]) -> dict:
    """The conformal fit of (scenario, eps) under ``out``, fitted now when there is none."""
    from .files import write_json
    from .scenario import load

    sc = load(scenario)
    path = fit_path(out, sc.name, eps)
    if path.is_file():
        return json.loads(path.read_text())
    record = fit(sc, eps, episodes=episodes, workers=workers, log=log)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, record)
    return record


def study(out: Path, scenarios: Sequence[str], controllers: Sequence[str], epsilons: Sequence[float], episodes: int,
          seed: int, workers: int, fit_episodes: int = FIT_EPISODES, log: Callable[[str], None] = print,
          on_cell: Callable[[], None] | None = None) -> list[dict]:
    """Every (controller, scenario, eps) cell, one atomic file each under ``out/calibration/``
    (resumable); the conformal controller's fits are cached beside them."""
    from .evaluation import evaluation_seeds
    from .files import write_json

    folder = out / "calibration"
    folder.mkdir(parents=True, exist_ok=True)
    seeds = evaluation_seeds(seed, episodes)
    rows = []
    for scenario in scenarios:
        for controller in controllers:
            for eps in epsilons:
                path = folder / scenario / f"{controller}-eps-{eps:g}.json"
                if path.is_file():
                    rows.append(json.loads(path.read_text()))
                else:
                    beta = None
                    if controller == "scbf-conformal":
                        beta = cached_fit(out, scenario, eps, fit_episodes, workers, log)["beta"]
                    row = study_cell(scenario, controller, eps, seeds, workers, beta)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    write_json(path, row)
                    log(f"calibration {scenario} / {controller} eps = {eps:g}: {100 * row['violation_active']:.1f}% "
                        f"of {row['active_pairs']} active pairs violated "
                        f"({100 * row['violation_active_ci95'][0]:.1f}-{100 * row['violation_active_ci95'][1]:.1f}%), "
                        f"failures {100 * row['failure_rate']:.0f}%")
                    rows.append(row)
                if on_cell is not None:
                    on_cell()
    return rows


def calibration_table(rows: list[dict]) -> str:
    """The study as markdown, a table per scenario."""
    lines = ["## Calibration of epsilon", "",
             "Violation: the realised stage-0 condition (7a) < 0 at the MuJoCo poses, per (step, obstacle) with a "
             "solved plan; active: the stage-0 row of (21d) at its bound. Wilson 95% intervals. Promised: at most "
             "eps on the active pairs.", ""]
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        goal = any("success_rate" in r for r in rows if r["scenario"] == scenario)
        task = "success | time to goal (s)" if goal else "tracking RMSE (m)"
        lines += [f"### {scenario}", "",
                  f"| controller | eps | beta | violations, active pairs | active pairs | violations, all pairs | "
                  f"episode failures | {task} |",
                  "| --- | --- | --- | --- | --- | --- | --- |" + (" --- | --- |" if goal else " --- |")]
        for r in (r for r in rows if r["scenario"] == scenario):
            alo, ahi = r["violation_active_ci95"]
            lo, hi = r["violation_all_ci95"]
            flo, fhi = r["failure_rate_ci95"]
            beta = "-" if r.get("beta") is None else f"{r['beta']:.2f}"
            if goal:
                slo, shi = r["success_rate_ci95"]
                task_text = (f"{100 * r['success_rate']:.0f}% ({100 * slo:.0f}-{100 * shi:.0f}%) | "
                             f"{r['time_to_goal']:.1f}")
            else:
                task_text = f"{r['tracking_rmse']:.3f}"
            lines.append(f"| {r['controller']} | {r['eps']:g} | {beta} | {100 * r['violation_active']:.1f}% "
                         f"({100 * alo:.1f}-{100 * ahi:.1f}%) | {r['active_pairs']} | {100 * r['violation_all']:.2f}% "
                         f"({100 * lo:.2f}-{100 * hi:.2f}%) | {100 * r['failure_rate']:.0f}% ({100 * flo:.0f}-"
                         f"{100 * fhi:.0f}%) | {task_text} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def calibration_figure(path: Path, rows: list[dict]) -> Path:
    """One panel per scenario: promised eps against the violation frequency on active pairs (Wilson
    95% intervals), every controller, and the diagonal."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.6 * len(scenarios), 4.2), squeeze=False)
    top = max([0.5] + [r["violation_active_ci95"][1] for r in rows if np.isfinite(r["violation_active"])])
    for ax, scenario in zip(axes[0], scenarios):
        for n, controller in enumerate(controllers):
            cell = sorted((r for r in rows if r["scenario"] == scenario and r["controller"] == controller),
                          key=lambda r: r["eps"])
            if not cell:
                continue
            eps = np.array([r["eps"] for r in cell]) * (1 + 0.03 * (n - len(controllers) / 2))   # side by side
            y = np.array([r["violation_active"] for r in cell])
            ci = np.array([r["violation_active_ci95"] for r in cell])
            yerr = np.maximum([y - ci[:, 0], ci[:, 1] - y], 0.0)     # Wilson's lower end at 0 is 0 up to rounding
            # the same colour in every panel
            ax.errorbar(eps, y, yerr=yerr, fmt="-o", ms=4, capsize=3, color=f"C{n}", label=controller)
        ax.plot([0, 0.5], [0, 0.5], "k:", label="promised: eps")
        ax.set_xlim(0, 0.45)
        ax.set_ylim(0, min(1.0, top * 1.05))
        ax.set_xlabel("eps")
        ax.set_ylabel("violations on active steps")
        ax.set_title(scenario)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("calibration of the chance constraint (12)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    from .files import write_json
    from .runner import usable_cores
    from .scenario import ScenarioError, load

    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.calibration", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="fit the conformal back-off of a scenario at an eps")
    f.add_argument("scenario", help="a shipped scenario's name or a .toml path")
    f.add_argument("--eps", type=float, help="the probability level (default: the scenario's)")
    f.add_argument("--episodes", type=int, default=FIT_EPISODES, help=f"episodes per round (default {FIT_EPISODES})")
    f.add_argument("--rounds", type=int, default=ROUNDS, help=f"fits under the fitted controller (default {ROUNDS})")
    f.add_argument("--seed", type=int, default=0, help="seed of the calibration episodes (default 0)")
    f.add_argument("--workers", type=int, default=usable_cores(), help="episodes in parallel (default: cores)")
    f.add_argument("--out", help="the fit's file (default calibration-<scenario>-eps-<eps>.json)")
    a = parser.parse_args(argv)
    try:
        sc = load(a.scenario)
    except ScenarioError as err:
        parser.error(str(err))
    eps = sc.epsilon if a.eps is None else a.eps
    if not 0 < eps < 1:
        parser.error(f"--eps must be in (0, 1), got {eps:g}")
    if not 0 < a.episodes <= 1000 or a.rounds < 1 or a.workers < 1:
        parser.error("--episodes must be in 1..1000, --rounds and --workers >= 1")
    out = Path(a.out or f"calibration-{sc.name}-eps-{eps:g}.json")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        record = fit(sc, eps, a.episodes, a.rounds, a.seed, a.workers, log=lambda m: print(m, file=sys.stderr))
    except ValueError as err:
        print(f"python -m scbf_mujoco.calibration: {err}", file=sys.stderr)
        return 2
    write_json(out, record)
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
