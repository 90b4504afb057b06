"""The per-seed table of a multi-seed run (Markdown)."""

from __future__ import annotations


def _task(block: dict) -> tuple[str, str]:
    """The task's figure of a summary: its key and its column title."""
    if "tracking_rmse" in block:
        return "tracking_rmse", "tracking RMSE (m)"
    return "final_distance", "final distance (m)"


def seeds_table(metrics: dict) -> str:
    """The per-seed table of a multi-seed run, as Markdown (the README's format): failure rate
    with its Wilson 95% interval, the task's figure and the closed-loop cost, per seed and as
    mean ± std over seeds (ddof 1) beside the pooled failure rate."""
    nominal = metrics["nominal"]
    key, title = _task(nominal)
    lines = [f"| | J step 1 | J last | failure rate (95% CI) | {title} | closed-loop cost |",
             "| --- | --- | --- | --- | --- | --- |",
             f"| nominal | | | {nominal['failure_rate']:.0%} ({nominal['failure_rate_ci95'][0]:.0%}-"
             f"{nominal['failure_rate_ci95'][1]:.0%}) | {nominal[key]:.3f} | "
             f"{nominal['closed_loop_cost']:.2f} |"]
    for r in metrics["per_seed"]:
        m = r["learned"]
        lines.append(f"| seed {r['seed']} | {r['J'][0]:.2f} | {r['J'][-1]:.2f} | {m['failure_rate']:.0%} "
                     f"({m['failure_rate_ci95'][0]:.0%}-{m['failure_rate_ci95'][1]:.0%}) | "
                     f"{m[key]:.3f} | {m['closed_loop_cost']:.2f} |")
    agg = metrics["aggregate"]
    lines.append(f"| mean ± std | | | {agg['failure_rate']['mean']:.1%} ± {agg['failure_rate']['std']:.1%} "
                 f"(pooled {agg['pooled_failure_rate']:.1%}, {agg['pooled_failure_rate_ci95'][0]:.1%}-"
                 f"{agg['pooled_failure_rate_ci95'][1]:.1%}) | {agg[key]['mean']:.3f} ± "
                 f"{agg[key]['std']:.3f} | {agg['closed_loop_cost']['mean']:.2f} ± "
                 f"{agg['closed_loop_cost']['std']:.2f} |")
    return "\n".join(lines)
