"""The figures of a set of episodes (one leaderboard or calibration cell) and their aggregation
over learning seeds: one name per quantity, one definition of the spread (ddof, said once)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

CVAR_TAIL = 0.1     # the worst 10% of the tracking error
SPREAD_DDOF = 1     # "± std" over learning seeds is the sample standard deviation, everywhere


def spread(values) -> float:
    """The standard deviation over seeds (ddof SPREAD_DDOF; 0.0 for a single seed)."""
    values = np.asarray(values, dtype=float)
    return float(np.std(values, ddof=SPREAD_DDOF)) if values.size > SPREAD_DDOF else 0.0


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def clustered_interval(successes: Sequence[int], trials: Sequence[int],
                       z: float = 1.959963984540054) -> tuple[float, float]:
    """95% interval of a proportion pooled over clusters (episodes) whose trials are not
    independent: Wilson's interval at the effective sample size ``N / deff``, with the design
    effect ``deff`` the ratio estimator's cluster-robust variance over the binomial one (Kish),
    never below 1, so never narrower than Wilson's. Where every trial failed or none did the
    clusters carry no variance to measure and it is Wilson's."""
    v, n = np.asarray(successes, dtype=float), np.asarray(trials, dtype=float)
    total, hits, m = float(n.sum()), float(v.sum()), len(n)
    if total == 0:
        return (0.0, 1.0)
    p = hits / total
    if m < 2 or p in (0.0, 1.0):
        return wilson_interval(int(round(hits)), int(round(total)), z)
    clustered = m / (m - 1) * float(np.sum((v - p * n) ** 2)) / total ** 2
    deff = max(1.0, clustered / (p * (1 - p) / total))
    n_eff = total / deff
    denom = 1 + z * z / n_eff
    centre = (p + z * z / (2 * n_eff)) / denom
    half = z * math.sqrt(p * (1 - p) / n_eff + z * z / (4 * n_eff * n_eff)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(episodes: Sequence) -> dict:
    """The figures of a set of episodes, the same in ``metrics.json``, the leaderboard and the
    calibration study.

    failure_rate: episodes with any contact or ``h_true < 0`` (Wilson 95% interval beside it);
    unsafe_step_rate: unsafe steps over all steps; min_clearance: the smallest (m);
    closed_loop_cost: mean discounted RL cost (a sample of J, (27)); fallbacks: steps answered
    by another than the first-choice solver; failed_solves: steps with no converged solve.
    Tracking tasks: tracking_rmse (mean over episodes of the RMS error to the reference) and
    tracking_error_cvar10 (the mean of the worst CVAR_TAIL of all steps' errors). Goal tasks:
    success_rate (reached the goal tolerance; Wilson), time_to_goal (s, over those that did)
    and final_distance (m).
    """
    from ..control.controller import solver_health

    n = len(episodes)
    if n == 0:
        raise ValueError("no episodes to summarise")
    failed = sum(ep.metrics["failed"] for ep in episodes)
    steps = sum(ep.metrics["steps"] for ep in episodes)
    unsafe = sum(ep.metrics["unsafe_steps"] for ep in episodes)
    solve_ms = np.array([s.solve_ms for ep in episodes for s in ep.stats])
    row: dict = {
        "episodes": n,
        "failure_rate": failed / n, "failure_rate_ci95": list(wilson_interval(failed, n)),
        "unsafe_step_rate": unsafe / steps if steps else float("nan"),
        "unsafe_steps_per_episode": float(np.mean([ep.metrics["unsafe_steps"] for ep in episodes])),
        "collision_steps_per_episode": float(np.mean([ep.metrics["collision_steps"] for ep in episodes])),
        "min_clearance": float(min(ep.metrics["min_clearance"] for ep in episodes)),
        "closed_loop_cost": float(np.mean([ep.metrics["closed_loop_cost"] for ep in episodes])),
        "solve_ms_median": float(np.median(solve_ms)), "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "solve_ms_p99": float(np.percentile(solve_ms, 99)), "solve_ms_max": float(np.max(solve_ms)),
        "fallbacks": int(sum(ep.metrics["fallbacks"] for ep in episodes)),
        "failed_solves": int(sum(ep.metrics["failed_solves"] for ep in episodes)),
        "solver_health": solver_health(s for ep in episodes for s in ep.stats),
        "layout_seeds": [ep.layout_seed for ep in episodes] if episodes[0].layout_seed is not None else None,
    }
    if "final_distance" in episodes[0].metrics:
        successes = sum(ep.metrics["reached_goal"] for ep in episodes)
        times = [ep.metrics["time_to_goal"] for ep in episodes if ep.metrics["reached_goal"]]
        row.update(success_rate=successes / n, success_rate_ci95=list(wilson_interval(successes, n)),
                   time_to_goal=float(np.mean(times)) if times else float("nan"),
                   final_distance=float(np.mean([ep.metrics["final_distance"] for ep in episodes])))
    else:
        errors = np.concatenate([ep.tracking_errors for ep in episodes])
        tail = np.sort(errors)[-max(1, int(math.ceil(CVAR_TAIL * errors.size))):]
        row.update(tracking_rmse=float(np.mean([ep.metrics["tracking_rmse"] for ep in episodes])),
                   tracking_error_cvar10=float(tail.mean()))
    return row


def over_seeds(rows: list[dict]) -> dict:
    """A learned controller's row: the mean of every figure over its learning seeds, the
    standard deviation next to it (``<key>_std``), the per-seed rows, and the failure rate of
    all seeds' episodes pooled (``failure_rate_pooled`` and its Wilson interval)."""
    out: dict = {"learning_seeds": [r["learning_seed"] for r in rows], "per_seed": rows}
    for key, value in rows[0].items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key != "learning_seed":
            values = np.array([r[key] for r in rows], dtype=float)
            out[key] = float(np.mean(values))
            out[f"{key}_std"] = spread(values)
    out["episodes"] = int(sum(r["episodes"] for r in rows))
    if all("failure_rate" in r for r in rows):      # every seed's episodes together, with its interval
        failures = int(sum(round(r["failure_rate"] * r["episodes"]) for r in rows))
        out["failure_rate_pooled"] = failures / out["episodes"]
        out["failure_rate_pooled_ci95"] = list(wilson_interval(failures, out["episodes"]))
    return out
