"""The leaderboard, written from ``benchmark.json`` alone: the document (``benchmark.md``, and
``docs/leaderboard.md`` with ``--docs``), the README's headline table, the Pareto figure and a
sentence per scenario comparing the learned controller with the best non-learned one and with
the oracle. Never edited by hand: the benchmark command writes them, with the command, the code
version and the wall time at the top."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

LEARNED_SUFFIX = "@learned"
LEARNED_ALIASES = ("scbf-learned",)          # the paper's controller, learned (its row's old name)
ORACLE = "oracle"
TASK_SLACK = 1.10        # "without losing more than 10% on the task metric"
FAR_FROM_ORACLE = 1.20   # a task metric this much worse than the oracle's is called out
SAFE_RATE = 0.05         # a failure rate called safe (as the paper's "after learning it is safe")


def is_learned(row_name: str) -> bool:
    return row_name.endswith(LEARNED_SUFFIX) or row_name in LEARNED_ALIASES


def task_key(goal: bool) -> str:
    """The task metric of a scenario: time to goal (goal tasks) or tracking RMSE; lower is better."""
    return "time_to_goal" if goal else "tracking_rmse"


# ----------------------------------------------------------------------------- numbers as text


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%" if x < 0.1 and x > 0 else f"{100 * x:.0f}%"


def _fmt_rate(row: dict, key: str) -> str:
    """A rate with its Wilson interval, or for a learned row the mean ± std over seeds and the
    pooled rate with its interval."""
    if f"{key}_std" in row:
        text = f"{100 * row[key]:.0f}% ± {100 * row[f'{key}_std']:.0f}%"
        if f"{key}_pooled_ci95" in row:
            lo, hi = row[f"{key}_pooled_ci95"]
            text += f"; pooled {_pct(row[f'{key}_pooled'])} ({100 * lo:.0f}-{100 * hi:.0f}%)"
        return text
    text = f"{100 * row[key]:.0f}%"
    if f"{key}_ci95" in row:
        lo, hi = row[f"{key}_ci95"]
        text += f" ({100 * lo:.0f}-{100 * hi:.0f}%)"
    return text


def _fmt(row: dict, key: str, digits: int = 3) -> str:
    value = row.get(key, float("nan"))
    text = "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"
    if f"{key}_std" in row and text != "-":
        text += f" ± {row[f'{key}_std']:.{digits}f}"
    return text


# the kinds of work a benchmark's parts record their wall time for (benchmark._recorded_wall)
RECORDED_PARTS = {"learning": "learning", "fits": "conformal fits", "grid": "grid cells",
                  "calibration": "calibration cells"}


def _duration(seconds: float) -> str:
    minutes = seconds / 60
    return f"{seconds:.0f} s" if minutes < 2 else (f"{minutes:.0f} min" if minutes < 120 else f"{minutes / 60:.1f} h")


# ----------------------------------------------------------------------------- tables


def leaderboard(results: dict, scenarios: dict) -> str:
    """A table per scenario, controllers as rows."""
    lines = ["Failure: episodes with any contact or h_true < 0 (Wilson 95% interval; for a learned row the mean "
             "± std over learning seeds and the pooled rate with its interval). CVaR: mean of the worst 10% of "
             "per-step tracking errors. Solve ms: per control step. Fallbacks: steps where the first-choice solver "
             "failed; failed: steps where no solver converged (the shifted previous plan was applied). `oracle`: "
             "the paper's controller told the true radii.", ""]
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
        for controller, row in cells.items():
            if row.get("per_seed"):
                lines += _per_seed_table(controller, row["per_seed"], cells.get(ORACLE), goal)
    return "\n".join(lines)


def _per_seed_table(controller: str, seeds: list[dict], oracle: dict | None, goal: bool) -> list[str]:
    """A learned row seed by seed (a learned result holds only across its seeds): the failure rate
    with its Wilson interval, the task metric and its ratio to the oracle's."""
    key = task_key(goal)
    head = ["learning seed", "failure", "time to goal (s)" if goal else "tracking RMSE (m)"]
    if oracle is not None:
        head.append("/ oracle")
    lines = [f"`{controller}`, every learning seed:", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in seeds:
        text = [str(row.get("learning_seed", "?")), _fmt_rate(row, "failure_rate"), _fmt(row, key, 2 if goal else 3)]
        if oracle is not None:
            ratio = _ratio(row.get(key, float("nan")), oracle.get(key, float("nan")))
            text.append(f"{ratio:.2f}x" if np.isfinite(ratio) else "-")
        lines.append("| " + " | ".join(text) + " |")
    return lines + [""]


def _ratio(value: float, reference: float) -> float:
    """value / reference, NaN where either is missing or the reference is not positive."""
    ok = value is not None and reference is not None and np.isfinite(value) and np.isfinite(reference)
    return value / reference if ok and reference > 0 else float("nan")


def _failure_interval(row: dict) -> tuple[float, float, float]:
    """(rate, low, high): pooled over seeds for a learned row."""
    if "failure_rate_pooled" in row:
        return (row["failure_rate_pooled"], *row["failure_rate_pooled_ci95"])
    return (row["failure_rate"], *row["failure_rate_ci95"])


def best_non_learned(cells: dict, key: str) -> str | None:
    """The row neither learned nor the oracle with the fewest failures, a tie going to the better
    (lower) task metric ``key``; None where there is none. The sentence and the README's table
    name the same one."""
    others = {c: r for c, r in cells.items() if not is_learned(c) and c != ORACLE}

    def rank(name: str) -> tuple[float, float]:
        task = others[name].get(key, float("nan"))
        return (others[name]["failure_rate"], task if np.isfinite(task) else math.inf)

    return min(others, key=rank) if others else None


def comparison(name: str, cells: dict, goal: bool) -> str | None:
    """Whether the learned controller beats the best non-learned one on failures without losing
    more than 10% on the task metric, and how far it is from the oracle: one sentence, or None
    without a learned row."""
    learned = [c for c in cells if is_learned(c)]
    if not learned:
        return None
    key = task_key(goal)
    what = "time to goal" if goal else "tracking RMSE"
    row_name = learned[0]
    row = cells[row_name]
    best_name = best_non_learned(cells, key)
    if best_name is None:
        return None
    best = cells[best_name]
    rate, lo, hi = _failure_interval(row)
    b_rate, b_lo, b_hi = _failure_interval(best)
    task, b_task = row.get(key, float("nan")), best.get(key, float("nan"))
    ratio = _ratio(task, b_task)
    safer = rate < b_rate
    kept = np.isfinite(ratio) and ratio <= TASK_SLACK
    verdict = "beats" if safer and kept else "does not beat"
    why = []
    if not safer:
        why.append("no fewer failures")
    if not kept:
        why.append(f"its {what} is {ratio:.2f}x" if np.isfinite(ratio) else f"no {what} to compare")
    significance = "; the intervals do not overlap" if hi < b_lo else ("; the intervals overlap" if safer else "")
    text = (f"**{name}**: `{row_name}` {verdict} the best non-learned controller, `{best_name}`"
            f"{' (' + ', '.join(why) + ')' if why else ''}: failures {_pct(rate)} ({100 * lo:.0f}-{100 * hi:.0f}%) "
            f"against {_pct(b_rate)} ({100 * b_lo:.0f}-{100 * b_hi:.0f}%){significance}; {what} "
            f"{_fmt(row, key, 2)} against {_fmt(best, key, 2)}"
            f"{f' ({ratio:.2f}x)' if np.isfinite(ratio) else ''}.")
    oracle = cells.get(ORACLE)
    if oracle is not None:
        o_rate, o_lo, o_hi = _failure_interval(oracle)
        o_task = oracle.get(key, float("nan"))
        o_ratio = _ratio(task, o_task)
        text += (f" The oracle: failures {_pct(o_rate)} ({100 * o_lo:.0f}-{100 * o_hi:.0f}%), {what} "
                 f"{_fmt(oracle, key, 2)}; learned/oracle {what} {o_ratio:.2f}x")
        if np.isfinite(o_ratio) and o_ratio > FAR_FROM_ORACLE:
            text += f", more than {FAR_FROM_ORACLE:.1f}x"
            if rate < o_rate:
                # Not like for like: a margin that buys safety costs time, the oracle's too
                # (docs/learning.md, "Safe but slow on the sidewalk").
                text += f", with fewer failures than the oracle's ({_pct(rate)} against {_pct(o_rate)})"
            elif rate <= SAFE_RATE:
                text += ": safe, but far from the best this controller can do"
        text += "."
    return text


def headline_table(report: dict) -> str:
    """The README's table: per scenario, the paper's controller without and with learning, the
    oracle and the best non-learned baseline."""
    lines = ["| scenario | paper's controller: failures | learned: failures per seed | learned, pooled | oracle | "
             "best non-learned | task: nominal -> learned (oracle) |", "|" + " --- |" * 7]
    goals = report.get("goal_tasks", {})
    for name, cells in report["cells"].items():
        goal = goals.get(name, "time_to_goal" in next(iter(cells.values()), {}))
        key = task_key(goal)
        nominal = cells.get("scbf-cantelli")
        learned_name = next((c for c in cells if is_learned(c)), None)
        learned = cells.get(learned_name) if learned_name else None
        oracle = cells.get(ORACLE)
        best_name = best_non_learned(cells, key)

        def rate(row):
            return "-" if row is None else _fmt_rate({k: v for k, v in row.items() if not k.endswith("_std")},
                                                      "failure_rate")

        per_seed = ("-" if learned is None else
                    ", ".join(_pct(r["failure_rate"]) for r in learned.get("per_seed", [])))
        pooled = "-" if learned is None or "failure_rate_pooled" not in learned else (
            f"{_pct(learned['failure_rate_pooled'])} ({100 * learned['failure_rate_pooled_ci95'][0]:.0f}-"
            f"{100 * learned['failure_rate_pooled_ci95'][1]:.0f}%)")
        task = (f"{_fmt(nominal or {}, key, 2)} -> {_fmt(learned or {}, key, 2)} "
                f"({_fmt(oracle or {}, key, 2)})")
        best = "-" if best_name is None else f"`{best_name}` {rate(cells[best_name])}"
        lines.append(f"| {name} | {rate(nominal)} | {per_seed} | {pooled} | {rate(oracle)} | {best} | {task} |")
    return "\n".join(lines) + "\n"


def document(report: dict, scenarios: dict, calibration_text: str = "", title: str | None = None) -> str:
    """The whole leaderboard: what made it (command, code version, wall time), the sentence per
    scenario, the tables, the calibration study (``title``: another first heading than the
    leaderboard's or the calibration study's)."""
    versions = ", ".join(f"{k} {v}" for k, v in report.get("versions", {}).items())
    made = (f"Made by `{report.get('command', 'python -m scbf_mujoco.benchmark')}` at code version "
            f"`{report.get('code_version', 'unknown')}`: {_duration(report['wall_s'])} on "
            f"{report.get('cores', '?')} cores; {versions}.")
    computed, total = report.get("computed_cells"), report.get("total_cells")
    if computed is not None and total is not None and computed < total:
        made += (f" This invocation ran {computed} of the {total} cells; the others were on disk from earlier "
                 "invocations of the command (it resumes), and their time is not in this figure.")
        recorded = report.get("recorded_wall_s") or {}
        if recorded:
            by_part = ", ".join(f"{name} {_duration(recorded[k])}" for k, name in RECORDED_PARTS.items()
                                if k in recorded)
            made += (f" The wall times that the learned seeds, fits and cells on disk record add up to "
                     f"{_duration(sum(recorded.values()))} ({by_part}; a learned seed at its share of the "
                     "cores, as the protocol learns seeds side by side).")
    cell_versions = report.get("cell_code_versions", {})
    if len(cell_versions) > 1:
        made += " The cells come from several code versions: " + ", ".join(
            f"`{v}` ({n} cells)" for v, n in cell_versions.items()) + "."
    elif cell_versions and set(cell_versions) != {report.get("code_version")}:
        made += f" Every cell was made at code version `{next(iter(cell_versions))}`."
    grid = any(report["cells"].values())
    header = [f"# {title}" if title else "# Leaderboard" if grid else "# The calibration of epsilon", "",
              "<!-- generated from benchmark.json by the benchmark command; do not edit -->", "",
              made, ""]
    if any(report["cells"].values()):          # a calibration-only report has no grid to describe
        header += [f"Every cell: {report['episodes']} held-out episodes (evaluation seeds "
                   f"{report['evaluation_seeds'][0]}-{report['evaluation_seeds'][1]}, never used in learning); "
                   f"learned rows: learning seeds {', '.join(map(str, report['learning_seeds']))}.", ""]
    sentences = [comparison(name, cells, scenarios[name].task.kind == "goal")
                 for name, cells in report["cells"].items()]
    sentences = [s for s in sentences if s]
    body = ["## Learning against the best non-learned controller and the oracle", "", "\n\n".join(sentences), ""] \
        if sentences else []
    figures = ["![failure rate against the task metric](figures/pareto.png)", "", ""]
    text = "\n".join(header + body + (figures if grid else []))
    if grid:
        text += leaderboard(report["cells"], scenarios)
    if calibration_text:
        text += "\n" + calibration_text + "\n![calibration of the chance constraint](figures/calibration.png)\n"
    return text


BLOCK = re.compile(r"(<!-- begin generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end generated: (?P=name) -->)",
                   re.DOTALL)


def replace_block(text: str, name: str, content: str) -> str:
    """``text`` with the block between ``<!-- begin generated: name -->`` and ``<!-- end generated:
    name -->`` replaced by ``content``; ValueError when the markers are not there."""
    found = [m for m in BLOCK.finditer(text) if m.group("name") == name]
    if len(found) != 1:
        raise ValueError(f"expected one '<!-- begin generated: {name} -->' ... '<!-- end generated: {name} -->' "
                         f"block, found {len(found)}")
    m = found[0]
    return text[:m.start("body")] + content + text[m.end("body"):]


def pareto_figure(path: Path, results: dict, scenarios: dict) -> Path:
    """Failure rate against tracking RMSE (time to goal for goal tasks), a point per controller."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(4.8 * n, 3.8), squeeze=False)
    names = list(dict.fromkeys(c for cells in results.values() for c in cells))
    markers = dict(zip(names, "osD^vPX*<>hp" * 4))
    for ax, (name, cells) in zip(axes[0], results.items()):
        goal = scenarios[name].task.kind == "goal"
        key = task_key(goal)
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
