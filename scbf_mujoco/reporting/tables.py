"""The per-seed table of a multi-seed run (Markdown)."""

from __future__ import annotations


def seeds_table(metrics: dict) -> str:
    """The per-seed table of a protocol run, as Markdown (the README's format)."""
    nominal = metrics["nominal"]
    lines = ["| | J step 1 | J last | collision rate (95% CI) | tracking RMSE (m) | closed-loop cost |",
             "| --- | --- | --- | --- | --- | --- |",
             f"| nominal | | | {nominal['collision_rate']:.0%} ({nominal['collision_rate_ci95'][0]:.0%}-"
             f"{nominal['collision_rate_ci95'][1]:.0%}) | {nominal['tracking_rmse']:.3f} | "
             f"{nominal['closed_loop_cost']:.2f} |"]
    for r in metrics["per_seed"]:
        m = r["learned"]
        lines.append(f"| seed {r['seed']} | {r['J'][0]:.2f} | {r['J'][-1]:.2f} | {m['collision_rate']:.0%} "
                     f"({m['collision_rate_ci95'][0]:.0%}-{m['collision_rate_ci95'][1]:.0%}) | "
                     f"{m['tracking_rmse']:.3f} | {m['closed_loop_cost']:.2f} |")
    agg = metrics["aggregate"]
    lines.append(f"| mean ± std | | | {agg['collision_rate']['mean']:.1%} ± {agg['collision_rate']['std']:.1%} "
                 f"(pooled {agg['pooled_collision_rate']:.1%}, {agg['pooled_collision_rate_ci95'][0]:.1%}-"
                 f"{agg['pooled_collision_rate_ci95'][1]:.1%}) | {agg['tracking_rmse']['mean']:.3f} ± "
                 f"{agg['tracking_rmse']['std']:.3f} | {agg['closed_loop_cost']['mean']:.2f} ± "
                 f"{agg['closed_loop_cost']['std']:.2f} |")
    return "\n".join(lines)
