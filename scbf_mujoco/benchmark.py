"""The benchmark: ``python -m scbf_mujoco.benchmark``.

Runs a grid of (scenario, controller) cells on the same held-out seeds and writes, into
``--out``:

- ``cells/<scenario>/<controller>.json``: one file per cell, written atomically when the cell
  is done; a rerun with the same ``--out`` skips the cells already there (an interrupted
  benchmark resumes);
- ``benchmark.json``: every number; ``benchmark.md``: a leaderboard per scenario;
- ``figures/pareto.png``: failure rate against tracking error (time to goal for goal tasks);
- with ``--calibration``: the calibration of epsilon (:mod:`scbf_mujoco.calibration`) for every
  chance-constrained controller of ``--controllers`` on every scenario of ``--scenarios`` at
  ``--epsilons``, ``figures/calibration.png`` and its tables in ``benchmark.md``, and the
  ``calibration`` rows of ``benchmark.json``.

Controllers: the registry's (:mod:`scbf_mujoco.controllers`; a ``module:function`` factory of
your own works too), all built from the same scenario (horizon, cost weights, input bounds,
pre-stabilising gain), so that only the safety mechanism differs, and ``scbf-learned`` (the
paper's controller with theta learned from each of the learning seeds; the row is the mean
and spread over seeds). ``scbf-conformal`` is fitted at the scenario's eps where no fit exists
under ``--out`` (cached in ``calibration/fits/``).

Seeds: cell episodes use the evaluation seeds of ``--seed`` (``10**9 + 10_000 seed + i``,
:mod:`scbf_mujoco.episodes.seeds`), never used in learning; a generated layout comes from its
episode's seed, so every controller meets the same layouts.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .episodes.metrics import over_seeds
from .learning.calibration import EPSILONS, FIT_EPISODES
from .problem.files import reports_os_errors

SCBF = ("scbf-cantelli", "scbf-gaussian")      # the paper's back-offs
LEARNED_SUFFIX = "@learned"                     # a row: a learnable controller with theta learned per seed
ALIASES = {"scbf-learned": "scbf-cantelli@learned"}   # the paper's controller, learned (the row's old name)


def row_controller(row: str) -> tuple[str, bool]:
    """A row's controller and whether its theta is learned: ``"scbf-onestep@learned"`` ->
    ``("scbf-onestep", True)``. Learning is a source of theta, not a controller of its own."""
    row = ALIASES.get(row, row)
    if row.endswith(LEARNED_SUFFIX):
        return row[:-len(LEARNED_SUFFIX)], True
    return row, False


def controller_names() -> list[str]:
    """Every row the benchmark offers by name: the registry's controllers, the paper's learned."""
    from .controllers import names

    built = names()
    return [*built[:built.index("scbf-gaussian") + 1], "scbf-learned", *built[built.index("scbf-gaussian") + 1:]]


def build_controller(name: str, scenario, **options):
    """The controller of a benchmark row, built from ``scenario`` (a learned row: its controller,
    to be given each learned theta)."""
    from .controllers import make

    return make(row_controller(name)[0], scenario, **options)


def parse_names(text: str, choices: Sequence[str], what: str) -> list[str]:
    """A comma list of names (``all`` for every choice; ``scbf`` for both paper back-offs;
    a controller may also be a ``module:function`` factory)."""
    if text == "all":
        return list(choices)
    names: list[str] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        expanded = list(SCBF) if part == "scbf" and what == "controller" else [part]
        for name in expanded:
            if what == "controller" and name not in choices:
                _check_controller_row(name, choices)
            elif name not in choices:
                raise ValueError(f"unknown {what} {name!r}; choose from {', '.join(choices)} or all")
            if name not in names:
                names.append(name)
    if not names:
        raise ValueError(f"no {what} given")
    return names


def _check_controller_row(name: str, choices: Sequence[str]) -> None:
    """A row outside ``choices``: ``module:function``, or ``NAME@learned`` of a learnable NAME."""
    from .controllers import entry

    base, learned = row_controller(name)
    if ":" in base and not learned:
        return
    try:
        known = entry(base)
    except ValueError:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(choices)}, "
                         f"NAME{LEARNED_SUFFIX}, module:function or all") from None
    if learned and not known.learnable:
        raise ValueError(f"{name!r}: {base} cannot be learned (not a DifferentiableController)")
    if not learned:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(choices)} or all")



# ----------------------------------------------------------------------------- cells


def cell_path(out: Path, scenario: str, controller: str) -> Path:
    return out / "cells" / scenario / f"{controller}.json"


def run_cell(scenario, controller_name: str, seeds: list[int], workers: int, theta: np.ndarray | None = None,
             backend: str | None = None, **options) -> dict:
    """One cell: the controller on every seed; its metrics."""
    from .episodes.evaluation import evaluate
    from .episodes.runner import make_runner
    from .sim.env import ScbfEnv

    started = time.perf_counter()
    controller = build_controller(controller_name, scenario, **options)
    env = ScbfEnv(controller.scenario)       # the oracle's scenario tells the true radii
    try:
        with make_runner(controller, env, backend=backend, workers=workers) as runner:
            row, _ = evaluate(runner, controller.theta0 if theta is None else theta, seeds)
    finally:
        controller.close()
    row["wall_s"] = time.perf_counter() - started
    return row


def learned_thetas(scenario, controller: str, learned_dir: Path | None, seeds: list[int], out: Path, workers: int,
                   log, options: dict | None = None) -> dict:
    """theta per learning seed of ``controller``: read from a ``run --seeds`` folder
    (``seed-<s>/theta.json``), or learned now by the same protocol into
    ``out/learned/<scenario>/`` (the paper's controller) or ``out/learned/<scenario>-<controller>/``
    (resumable)."""
    from .control.theta import load_json, theta_layout

    name = scenario.name if controller == "scbf-cantelli" else f"{scenario.name}-{controller}"
    folder = learned_dir if learned_dir is not None else out / "learned" / name
    missing = [s for s in seeds if not (folder / f"seed-{s}" / "theta.json").is_file()]
    if missing:
        if learned_dir is not None:
            raise FileNotFoundError(f"{learned_dir}: no seed-{missing[0]}/theta.json (learning seeds {seeds})")
        from .episodes.seeds import evaluation_seeds
        from .learning.multiseed import run_protocol

        log(f"learning {scenario.name} from seeds {', '.join(map(str, seeds))} (the 5-seed protocol) into {folder}")
        run_protocol(scenario, seeds, scenario.learning.rl_steps, evaluation_seeds(0, 1), folder, workers, log,
                     controller=controller, options=options or {})
    lay = theta_layout(scenario)
    return {s: load_json(folder / f"seed-{s}" / "theta.json", lay) for s in seeds}


# ----------------------------------------------------------------------------- report


def _fmt_rate(row: dict, key: str) -> str:
    lo, hi = row[f"{key}_ci95"] if f"{key}_ci95" in row else (None, None)
    text = f"{100 * row[key]:.0f}%"
    if f"{key}_std" in row:
        text += f" ± {100 * row[f'{key}_std']:.0f}%"
    elif lo is not None:
        text += f" ({100 * lo:.0f}-{100 * hi:.0f}%)"
    return text


def _fmt(row: dict, key: str, digits: int = 3) -> str:
    value = row.get(key, float("nan"))
    text = "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"
    if f"{key}_std" in row and text != "-":
        text += f" ± {row[f'{key}_std']:.{digits}f}"
    return text


def leaderboard(results: dict, scenarios: dict) -> str:
    """benchmark.md: a table per scenario, controllers as rows."""
    lines = ["# Leaderboard", "",
             "Failure: episodes with any contact or h_true < 0 (Wilson 95% interval; for `scbf-learned` the mean "
             "± std over learning seeds). CVaR: mean of the worst 10% of per-step tracking errors. Solve ms: "
             "per control step. Fallbacks: steps where the first-choice solver failed; failed: steps where no "
             "solver converged (the shifted previous plan was applied).", ""]
    for name, cells in results.items():
        sc = scenarios[name]
        goal = sc.task.kind == "goal"
        lines += [f"## {name}", "", sc.description, ""]
        task_cols = ["success", "time to goal (s)"] if goal else ["tracking RMSE (m)", "CVaR10 error (m)"]
        header = ["controller", "failure", "unsafe steps/ep", *task_cols, "RL cost", "solve ms median", "p95",
                  "fallbacks", "failed", "episodes"]
        lines += ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
        for controller, row in cells.items():
            task = ([_fmt_rate(row, "success_rate"), _fmt(row, "time_to_goal", 1)] if goal
                    else [_fmt(row, "tracking_rmse"), _fmt(row, "tracking_error_cvar10")])
            cells_text = [controller, _fmt_rate(row, "failure_rate"), _fmt(row, "unsafe_steps_per_episode", 1),
                          *task, _fmt(row, "closed_loop_cost", 1), _fmt(row, "solve_ms_median", 2),
                          _fmt(row, "solve_ms_p95", 2), _fmt(row, "fallbacks", 0), _fmt(row, "failed_solves", 0),
                          str(row["episodes"])]
            lines.append("| " + " | ".join(cells_text) + " |")
        lines.append("")
    return "\n".join(lines)


def pareto_figure(path: Path, results: dict, scenarios: dict) -> Path:
    """Failure rate against tracking RMSE (time to goal for goal tasks), a point per controller."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(4.8 * n, 3.8), squeeze=False)
    markers = dict(zip(controller_names(), "osD^vPX*"))
    for ax, (name, cells) in zip(axes[0], results.items()):
        goal = scenarios[name].task.kind == "goal"
        key = "time_to_goal" if goal else "tracking_rmse"
        unplotted = [c for c, row in cells.items() if not np.isfinite(row.get(key, float("nan")))]
        if unplotted:
            ax.text(0.02, 0.02, f"not shown (never reached the goal): {', '.join(unplotted)}", transform=ax.transAxes,
                    fontsize=7)
        for controller, row in cells.items():
            x = row.get(key, float("nan"))
            y = 100 * row["failure_rate"]
            xerr = row.get(f"{key}_std")
            yerr = 100 * row["failure_rate_std"] if "failure_rate_std" in row else None
            ax.errorbar([x], [y], xerr=None if xerr is None else [xerr], yerr=None if yerr is None else [yerr],
                        marker=markers.get(controller, "o"), ls="none", ms=8, capsize=3, label=controller)
        ax.set_xlabel("time to goal (s, successful episodes)" if goal else "tracking RMSE (m)")
        ax.set_ylabel("failure rate (%)")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- command


@reports_os_errors("python -m scbf_mujoco.benchmark",
                   resume="the same command resumes from them")
def main(argv: Sequence[str] | None = None) -> int:
    from .episodes.runner import BACKENDS, usable_cores
    from .problem.scenario import available, group

    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.benchmark", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", default="paper",
                        help="comma list of scenario names or tags (paper, layouts), or all (default: paper)")
    parser.add_argument("--controllers", default="all",
                        help=f"comma list of {', '.join(controller_names())}, module:function, or all")
    parser.add_argument("--episodes", type=int, default=50, help="held-out episodes per cell (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed (default 0)")
    parser.add_argument("--out", default="runs/benchmark", help="output folder (default runs/benchmark)")
    parser.add_argument("--workers", type=int, default=usable_cores(), help="episodes in parallel (default: cores)")
    parser.add_argument("--backend", choices=BACKENDS, help="where the grid's episodes run (default: process with "
                        "more than one worker)")
    parser.add_argument("--learned", action="append", default=[], metavar="SCENARIO=DIR",
                        help="scbf-learned: a `run --seeds` folder of that scenario (default: learn now)")
    parser.add_argument("--learning-seeds", default="1-5", help="learning seeds of scbf-learned (default 1-5)")
    parser.add_argument("--calibration", action="store_true", help="also calibrate epsilon (calibration.py)")
    parser.add_argument("--calibration-only", action="store_true", help="the calibration study alone (no grid)")
    parser.add_argument("--epsilons", default=",".join(f"{e:g}" for e in EPSILONS),
                        help="eps of the calibration study (comma list)")
    parser.add_argument("--calibration-episodes", type=int, default=100,
                        help="episodes per calibration cell (default 100)")
    parser.add_argument("--fit-episodes", type=int, default=FIT_EPISODES,
                        help=f"episodes per round of a conformal fit (default {FIT_EPISODES})")
    parser.add_argument("-q", "--quiet", action="store_true")
    a = parser.parse_args(argv)
    from .learning.multiseed import parse_seeds

    try:
        expanded = [n for p in a.scenarios.split(",") for n in (group(p.strip()) or [p.strip()])]   # tags -> names
        scenario_names = parse_names("all" if a.scenarios == "all" else ",".join(expanded), available(), "scenario")
        controllers = parse_names(a.controllers, controller_names(), "controller")
        learning_seeds = parse_seeds(a.learning_seeds)
        epsilons = [float(e) for e in a.epsilons.split(",") if e.strip()]
        if not epsilons or not all(0 < e < 1 for e in epsilons):
            raise ValueError(f"--epsilons must be numbers in (0, 1), got {a.epsilons!r}")
        learned_dirs = {}
        for item in a.learned:
            name, sep, folder = item.partition("=")
            if not sep or not Path(folder).is_dir():
                raise ValueError(f"--learned {item!r}: give SCENARIO=DIR with an existing folder")
            learned_dirs[name] = Path(folder)
    except ValueError as err:
        parser.error(str(err))
    if a.episodes < 1 or a.workers < 1 or a.calibration_episodes < 1 or a.fit_episodes < 1:
        parser.error("--episodes, --workers, --calibration-episodes and --fit-episodes must be >= 1")
    calibration = Calibration(epsilons, a.calibration_episodes, a.fit_episodes) \
        if a.calibration or a.calibration_only else None
    plan = Plan(scenarios=tuple(scenario_names), controllers=() if a.calibration_only else tuple(controllers),
                out=Path(a.out), episodes=a.episodes, seed=a.seed, workers=a.workers, backend=a.backend,
                learning_seeds=tuple(learning_seeds), learned_dirs=tuple(sorted(learned_dirs.items())),
                calibration=calibration, calibration_controllers=tuple(controllers))
    return run(plan, quiet=a.quiet)


@dataclass(frozen=True)
class Calibration:
    """What the calibration study of a benchmark covers (:mod:`scbf_mujoco.calibration`)."""

    epsilons: tuple[float, ...] | list[float] = EPSILONS
    episodes: int = 100
    fit_episodes: int = FIT_EPISODES


@dataclass(frozen=True)
class Plan:
    """What a benchmark run covers: the grid (scenarios x controllers, ``episodes`` held-out
    episodes of evaluation seed ``seed`` per cell), where it writes, how it runs the episodes,
    where learned rows take theta from (``learned_dirs``: scenario -> a ``run --seeds`` folder;
    otherwise the protocol learns from ``learning_seeds``), and the calibration study."""

    scenarios: tuple[str, ...]
    controllers: tuple[str, ...]
    out: Path
    episodes: int = 100
    seed: int = 0
    workers: int = 1
    backend: str | None = None
    learning_seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    learned_dirs: tuple[tuple[str, Path], ...] = ()
    calibration: Calibration | None = None
    calibration_controllers: tuple[str, ...] = ()


def run(plan: Plan, quiet: bool = False) -> int:
    """Every cell of the plan (each written as it ends, so a rerun resumes), then the report."""
    from tqdm.auto import tqdm

    from .episodes.seeds import evaluation_seeds
    from .problem.files import write_atomic, write_json
    from .problem.scenario import load
    from .problem.versions import software_versions

    def log(message: str) -> None:
        if not quiet:
            tqdm.write(message, file=sys.stderr)

    scenario_names, controller_names = list(plan.scenarios), list(plan.controllers)
    out, workers, backend, calibration = plan.out, plan.workers, plan.backend, plan.calibration
    learning_seeds, learned_dirs = list(plan.learning_seeds), dict(plan.learned_dirs)
    calibration_controllers = list(plan.calibration_controllers)
    episodes, seed = plan.episodes, plan.seed
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    seeds = evaluation_seeds(seed, episodes)
    scenarios = {name: load(name) for name in scenario_names}
    grid = [(s, c) for s in scenario_names for c in controller_names]
    results: dict = {s: {} for s in scenario_names}
    with tqdm(total=len(grid), desc="benchmark", unit="cell", disable=quiet or not grid) as bar:
        for scenario_name, controller in grid:
            sc = scenarios[scenario_name]
            path = cell_path(out, scenario_name, controller)
            if path.is_file():
                results[scenario_name][controller] = json.loads(path.read_text())
                bar.update(1)
                continue
            bar.set_postfix_str(f"{scenario_name} / {controller}")
            path.parent.mkdir(parents=True, exist_ok=True)
            options = {}
            base, learned = row_controller(controller)
            if base == "scbf-conformal":
                from .learning.calibration import cached_fit

                options["beta"] = cached_fit(out, sc, sc.epsilon, calibration.fit_episodes if calibration else
                                             FIT_EPISODES, workers, log)["beta"]
            if learned:
                thetas = learned_thetas(sc, base, learned_dirs.get(scenario_name), learning_seeds, out, workers, log,
                                        options)
                rows = []
                for s, theta in thetas.items():
                    seed_path = path.with_name(f"{controller}-seed-{s}.json")
                    if seed_path.is_file():
                        row = json.loads(seed_path.read_text())
                    else:
                        row = run_cell(sc, controller, seeds, workers, theta, backend, **options)
                        row["learning_seed"] = s
                        write_json(seed_path, row)
                    rows.append(row)
                row = over_seeds(rows)
            else:
                row = run_cell(sc, controller, seeds, workers, backend=backend, **options)
            write_json(path, row)
            results[scenario_name][controller] = row
            log(f"{scenario_name} / {controller}: failure {100 * row['failure_rate']:.0f}%, "
                f"solve median {row['solve_ms_median']:.2f} ms, {row.get('wall_s', 0):.0f} s")
            bar.update(1)
    report: dict = {"scenarios": scenario_names, "controllers": controller_names, "episodes": episodes,
                    "evaluation_seeds": [seeds[0], seeds[-1]], "learning_seeds": learning_seeds, "cells": results}
    markdown = leaderboard(results, scenarios) if grid else ""
    (out / "figures").mkdir(exist_ok=True)
    if grid:
        pareto_figure(out / "figures" / "pareto.png", results, scenarios)
    if calibration is not None:
        from .controllers import entry
        from .learning.calibration import study
        from .reporting.calibration import calibration_figure, calibration_table

        chance = [c for c in (calibration_controllers or controller_names) if not row_controller(c)[1]
                  and entry(c).chance_constrained]
        if not chance:
            raise SystemExit("--calibration: none of --controllers promises the chance constraint (12)")
        total = len(scenario_names) * len(chance) * len(calibration.epsilons)
        with tqdm(total=total, desc="calibration", unit="cell", disable=quiet) as bar:
            table = study(out, scenario_names, chance, calibration.epsilons, calibration.episodes, seed, workers,
                          calibration.fit_episodes, log, on_cell=lambda: bar.update(1))
        report["calibration"] = table
        calibration_figure(out / "figures" / "calibration.png", table)
        markdown += "\n" + calibration_table(table)
    report["wall_s"] = time.perf_counter() - started
    report["versions"] = software_versions()
    write_json(out / "benchmark.json", report)
    write_atomic(out / "benchmark.md", markdown)
    if not quiet:
        print(markdown, file=sys.stderr)
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
