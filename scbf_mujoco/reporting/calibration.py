"""The calibration study's table and figure: realised violation frequency on active steps
against the promised eps, with Wilson intervals and intervals clustered by episode
(:mod:`scbf_mujoco.learning.calibration`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def calibration_table(rows: list[dict]) -> str:
    """The study as markdown: every cell's verdict in one table (:func:`promise_table`), then a
    table per scenario."""
    lines = ["## Calibration of epsilon", "",
             "Violation: the realised stage-0 condition (7a) < 0 at the MuJoCo poses, per (step, obstacle) with a "
             "solved plan; active: the stage-0 row of (21d) at its bound. Wilson 95% intervals. Promised: at most "
             "eps on the active pairs. Episodes per cell: "
             + ", ".join(str(n) for n in sorted({int(r["episodes"]) for r in rows if "learning_seeds" not in r}))
             + " (a learned row: that many per learning seed, pooled).", ""]
    clustered = any("violation_active_ci95_episodes" in r for r in rows)
    if clustered:
        lines += ["Clustered by episode: the interval of the active-pair violations at the effective sample size "
                  "of pairs that come in episodes (a design effect from the per-episode counts, never narrower than "
                  "Wilson's; `episodes/metrics.py: clustered_interval`). It is the one that judges the promise: the "
                  "pairs of one episode share its layout and noise, and are not independent.", ""]
    lines += ["Every cell's verdict, by the interval of its active pairs' violations "
              + ("clustered by episode where recorded" if clustered else "(Wilson's)")
              + ": **above** when it lies above eps (the promise broken), **far below** when its upper end is "
              "under eps / 2 (kept with more margin than asked).", "",
              promise_table(rows), ""]
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        goal = any("success_rate" in r for r in rows if r["scenario"] == scenario)
        task = "success | time to goal (s)" if goal else "tracking RMSE (m)"
        lines += [f"### {scenario}", "",
                  "| controller | eps | beta | violations, active pairs | "
                  + ("clustered by episode | " if clustered else "")
                  + f"active pairs | violations, active pairs "
                  f"met without slack | active pairs with slack (violated) | violations, all pairs | "
                  f"episode failures | {task} |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if clustered else "")
                  + (" --- | --- |" if goal else " --- |")]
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
            active = (f"{100 * r['violation_active']:.1f}% ({100 * alo:.1f}-{100 * ahi:.1f}%)" if r["active_pairs"]
                      else "no active pair")
            name = r["controller"] + (f" ({len(r['learning_seeds'])} learning seeds pooled)" if "learning_seeds" in r
                                      else "")
            if "active_pairs_met" in r:
                mlo, mhi = r["violation_active_met_ci95"]
                met = (f"{100 * r['violation_active_met']:.1f}% ({100 * mlo:.1f}-{100 * mhi:.1f}%) of "
                       f"{r['active_pairs_met']}" if r["active_pairs_met"] else "no such pair")
                slack = f"{r['active_pairs_slack']} ({r['violations_active_slack']})"
            else:
                met = slack = "not recorded"
            if clustered:
                if "violation_active_ci95_episodes" in r and r["active_pairs"]:
                    clo, chi = r["violation_active_ci95_episodes"]
                    active += f" | {100 * clo:.1f}-{100 * chi:.1f}%"
                else:
                    active += " | not recorded" if r["active_pairs"] else " | -"
            lines.append(f"| {name} | {r['eps']:g} | {beta} | {active} | {r['active_pairs']} | {met} | {slack} | "
                         f"{100 * r['violation_all']:.2f}% "
                         f"({100 * lo:.2f}-{100 * hi:.2f}%) | {100 * r['failure_rate']:.0f}% ({100 * flo:.0f}-"
                         f"{100 * fhi:.0f}%) | {task_text} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def fits_table(fits: list[dict]) -> str:
    """The conformal fits (:func:`~scbf_mujoco.learning.calibration.fit_frequency` records) as
    markdown: every round's beta, its violated / active pairs and the beta it proposed next."""
    from ..episodes.metrics import wilson_interval
    from ..learning.calibration import LEGACY_FIT

    lines = ["### Fits of the calibrated back-off", "",
             "Each round plays its own calibration episodes (seeds disjoint from every evaluation and learning "
             "seed) under the beta of that round; the next beta is the smallest at which the one-sided upper bound "
             "(1 standard error) of the model of every round so far meets eps: a logistic model (method "
             "frequency; no such beta: the model's slope is not negative, and the next beta is a step up or down) "
             "or a non-increasing one (method monotone; no such beta: the largest beta played again or doubled; "
             "even the smallest beta meets eps: 0.75 of it).", ""]
    for fit in (f for f in fits if f.get("method") == "curve"):
        lines += curve_lines(fit)
    fits = [f for f in fits if f.get("method") != "curve"]
    for scenario in dict.fromkeys(f["scenario"] for f in fits):
        lines += [f"{scenario}:", "", "| eps | round | beta | violated / active pairs (Wilson 95%) | "
                  "model's bound meets eps at | next beta |", "| --- | --- | --- | --- | --- | --- |"]
        for fit in sorted((f for f in fits if f["scenario"] == scenario), key=lambda f: f["eps"]):
            for r in fit["rounds"]:
                lo, hi = wilson_interval(r["violations"], r["active_pairs"])
                root = "-" if not np.isfinite(r["root"]) else f"{r['root']:.3f}"
                lines.append(f"| {fit['eps']:g} | {r['round']} | {r['beta']:.3f} | {r['violations']} / "
                             f"{r['active_pairs']} ({100 * lo:.1f}-{100 * hi:.1f}%) | {root} | {r['next_beta']:.3f} |")
            how = f"{fit.get('method', LEGACY_FIT[0])}, bound by {fit.get('bound', LEGACY_FIT[1])}"
            lines.append(f"| {fit['eps']:g} | fitted | **{fit['beta']:.3f}** | | | ({how}; {fit['wall_s']:.0f} s) |")
        lines.append("")
    return "\n".join(lines) + "\n"


def curve_lines(fit: dict) -> list[str]:
    """A curve fit (:func:`~scbf_mujoco.learning.calibration.fit_curve`) as markdown lines: every
    round (the eps it played for, its beta, violated / active pairs, the next round's beta), then
    the fitted beta of every eps and the model's bound at the played betas."""
    from ..episodes.metrics import wilson_interval

    lines = [f"{fit['scenario']} (one curve for every eps: each round plays the next beta of the eps after it, "
             f"from the model of every round so far):", "",
             "| round | played for eps | beta | violated / active pairs (Wilson 95%) | next beta (for eps) |",
             "| --- | --- | --- | --- | --- |"]
    for r in fit["rounds"]:
        lo, hi = wilson_interval(r["violations"], r["active_pairs"])
        lines.append(f"| {r['round']} | {r['eps']:g} | {r['beta']:.3f} | {r['violations']} / {r['active_pairs']} "
                     f"({100 * lo:.1f}-{100 * hi:.1f}%) | {r['next_beta']:.3f} ({r['next_eps']:g}) |")
    fitted = ", ".join(f"eps {e}: **{b:.3f}**" + ("" if fit["sides"][e] == "bracketed" else f" ({fit['sides'][e]})")
                       for e, b in fit["betas"].items())
    bound = ", ".join(f"{g:.3f}: {100 * u:.1f}%" for g, u in fit["upper"])
    lines += ["", f"Fitted: {fitted} (bound by {fit['bound']}; {fit['wall_s']:.0f} s). The model's one-sided upper "
              f"bound of v at the played betas: {bound}.", ""]
    return lines


def promise_interval(row: dict) -> tuple[float, float]:
    """The 95% interval a cell's promise is judged by: its active pairs' violation frequency
    clustered by episode where the cell records the per-episode counts, else Wilson's. The pairs of
    one episode share its layout and its noise, so they are not independent: where a few
    episodes carry most violations Wilson's interval is too narrow (``tests/test_calibration.py``,
    the clustered interval's Monte Carlo: Wilson's covers the pooled rate in under 85% of draws)."""
    lo, hi = row.get("violation_active_ci95_episodes") or row["violation_active_ci95"]
    return float(lo), float(hi)


def calibration_figure(path: Path, rows: list[dict]) -> Path:
    """One panel per scenario: promised eps against the violation frequency on active pairs (95%
    intervals, clustered by episode: :func:`promise_interval`), every controller, and the diagonal."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    columns = min(3, len(scenarios))                 # six scenarios (the full preset): two rows of three
    rows_of_panels = -(-len(scenarios) // columns)
    fig, axes = plt.subplots(rows_of_panels, columns, figsize=(4.6 * columns, 4.2 * rows_of_panels), squeeze=False)
    for ax in axes.flat[len(scenarios):]:
        ax.set_visible(False)
    top = max([0.5] + [promise_interval(r)[1] for r in rows if np.isfinite(r["violation_active"])])
    for ax, scenario in zip(axes.flat, scenarios):
        for n, controller in enumerate(controllers):
            cell = sorted((r for r in rows if r["scenario"] == scenario and r["controller"] == controller),
                          key=lambda r: r["eps"])
            if not cell:
                continue
            eps = np.array([r["eps"] for r in cell]) * (1 + 0.03 * (n - len(controllers) / 2))   # side by side
            y = np.array([r["violation_active"] for r in cell])
            ci = np.array([promise_interval(r) for r in cell])
            yerr = np.maximum([y - ci[:, 0], ci[:, 1] - y], 0.0)     # a lower end at 0 is 0 up to rounding
            # the same colour in every panel
            ax.errorbar(eps, y, yerr=yerr, fmt="-o", ms=4, capsize=3, color=f"C{n}", label=controller)
        ax.plot([0, 0.5], [0, 0.5], "k:", label="promised: eps")
        ax.set_xlim(0, 0.45)
        ax.set_ylim(0, min(1.0, top * 1.05))
        ax.set_xlabel("eps")
        ax.set_ylabel("violations on active steps")
        ax.set_title(scenario)
        ax.grid(alpha=0.3)
    legend: dict = {}                                # every controller, though the first panel may lack one
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, handle)
    axes[0, 0].legend(list(legend.values()), list(legend), fontsize=7)
    fig.suptitle("calibration of the chance constraint (12)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path




# How a row of the study is named in the promise table: the paper's controller by its back-off.
PROMISE_LABELS = {"scbf-gaussian": "paper, Gaussian back-off (19)", "scbf-cantelli": "paper, Cantelli back-off (13)"}
PROMISE_ORDER = ("scbf-gaussian", "scbf-cantelli", "scbf-onestep", "scbf-conformal")


def promise_verdict(eps: float, lower: float, upper: float) -> str:
    """Whether a cell keeps the promise of (12), from the interval of its violation frequency on
    active pairs (:func:`promise_interval`): "above" (the interval lies above eps: the promise is
    broken), "far below" (kept, but its upper end is under eps / 2: more margin than asked for),
    else "on the diagonal"."""
    if lower > eps:
        return "above"
    if upper < eps / 2:
        return "far below"
    return "on the diagonal"


def promise_table(rows: list[dict]) -> str:
    """The study in one table (the README's): a line per scenario and controller, the violation
    frequency on active pairs at every eps with its interval (:func:`promise_interval`) and verdict
    (:func:`promise_verdict`, in bold where it is not on the diagonal), then the episode failures
    at every eps and the task metric's range; a learned row (pooled over its seeds) at its eps only."""
    epsilons = sorted({float(r["eps"]) for r in rows})
    goals = {"success_rate" in r for r in rows}
    task_head = {frozenset({True}): "success", frozenset({False}): "tracking RMSE (m)"}.get(
        frozenset(goals), "success or tracking RMSE (m)")
    lines = ["| scenario | controller | " + " | ".join(f"eps = {e:g}" for e in epsilons) + " | failures at "
             + " / ".join(f"{e:g}" for e in epsilons) + f" | {task_head} |",
             "|" + " --- |" * (len(epsilons) + 4)]
    counts: dict[str, dict[str, int]] = {}
    kept_and_unsafe = []                             # scenarios whose every cell is far below eps and fails often
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        mine = [r for r in rows if r["scenario"] == scenario]
        kept_unsafe_cells = []                       # per judged non-learned cell: far below and failing often
        names = list(dict.fromkeys(r["controller"] for r in mine))
        names.sort(key=lambda n: ("learning_seeds" in _first(mine, n),
                                  PROMISE_ORDER.index(n) if n in PROMISE_ORDER else len(PROMISE_ORDER)))
        for i, name in enumerate(names):
            by_eps = {float(r["eps"]): r for r in mine if r["controller"] == name}
            first = next(iter(by_eps.values()))
            goal = "success_rate" in first
            label = PROMISE_LABELS.get(name, f"`{name}`")
            if "learning_seeds" in first:
                n = len(first["learning_seeds"])
                label = f"`{name.removesuffix('@learned')}`, learned from {n} seed{'s' * (n != 1)} (pooled)"
            cells, failures, tasks = [], [], []
            for e in epsilons:
                r = by_eps.get(e)
                if r is None:
                    cells.append("-")
                    failures.append("-")
                    continue
                failures.append(f"{100 * r['failure_rate']:.0f}%")
                tasks.append(r["success_rate"] if goal else r["tracking_rmse"])
                if not r["active_pairs"]:
                    cells.append("no active pair")
                    continue
                lo, hi = promise_interval(r)
                verdict = promise_verdict(e, lo, hi)
                counts.setdefault(label, {}).setdefault(verdict, 0)
                counts[label][verdict] += 1
                if "learning_seeds" not in r:
                    kept_unsafe_cells.append(verdict == "far below" and r["failure_rate"] >= 0.5)
                text = f"{100 * r['violation_active']:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}) of {r['active_pairs']}"
                cells.append(text if verdict == "on the diagonal" else f"**{text}: {verdict}**")
            low, high = ((f"{100 * min(tasks):.0f}", f"{100 * max(tasks):.0f}") if goal
                         else (f"{min(tasks):.3f}", f"{max(tasks):.3f}"))
            task = (low if low == high else f"{low}-{high}") + ("%" if goal else "")
            lines.append(f"| {scenario if i == 0 else ''} | {label} | " + " | ".join(cells) + " | "
                         + " / ".join(failures) + f" | {task} |")
        if kept_unsafe_cells and all(kept_unsafe_cells):
            kept_and_unsafe.append(scenario)
    summary = "; ".join(f"{label}: " + ", ".join(f"{n} {verdict}" for verdict, n in sorted(c.items()))
                        for label, c in counts.items())
    text = "\n".join(lines) + f"\n\nCells by verdict: {summary}.\n"
    if kept_and_unsafe:
        text += (f"\n**Kept, and unsafe:** on {' and '.join(kept_and_unsafe)} every cell is far below eps and fails "
                 "in at least half of its episodes. (12) promises about h as the controller computes it, from the "
                 "obstacle radii it believes: an error in those radii is outside the promise, and no back-off on "
                 "the state's noise sees it.\n")
    return text


def _first(rows: list[dict], controller: str) -> dict:
    return next(r for r in rows if r["controller"] == controller)
