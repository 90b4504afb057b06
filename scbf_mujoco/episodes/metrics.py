"""The figures of a set of episodes (one leaderboard or calibration cell) and their aggregation
over learning seeds: one name per quantity, one definition of the spread (ddof, said once)."""

from __future__ import annotations

import math

import numpy as np

CVAR_TAIL = 0.1     # the worst 10% of the tracking error
SPREAD_DDOF = 1     # "± std" over learning seeds is the sample standard deviation, everywhere


def spread(values) -> float:
    """The standard deviation over seeds (ddof SPREAD_DDOF; 0.0 for a single seed)."""
    values = np.asarray(values, dtype=float)
    return float(np.std(values, ddof=SPREAD_DDOF)) if values.size > SPREAD_DDOF else 0.0


def goal_metrics(scenario, episode) -> tuple[bool, float]:
    """Whether the robot reached the goal (within its tolerance) and when (s; NaN if never)."""
    goal = np.asarray(scenario.task.goal)
    distance = np.linalg.norm(episode.poses[1:, :2] - goal, axis=1)
    reached = np.flatnonzero(distance <= scenario.task.goal_tolerance)
    return (reached.size > 0, float((reached[0] + 1) * scenario.Ts) if reached.size else float("nan"))


def tracking_errors(scenario, episode) -> np.ndarray:
    """Per-step position error to the reference (m)."""
    from ..problem.reference import reference

    times = scenario.Ts * np.arange(1, len(episode.poses))
    x_ref = reference(scenario, times)[0]
    return np.linalg.norm(episode.poses[1:, :2] - x_ref[:, :2], axis=1)


def cell_metrics(scenario, episodes: list) -> dict:
    """The leaderboard's figures over one cell's episodes (module doc of the benchmark)."""
    from ..control.controller import solver_health
    from .evaluation import wilson_interval

    n = len(episodes)
    failed = sum(ep.metrics["collided"] for ep in episodes)
    solve_ms = np.array([s.solve_ms for ep in episodes for s in ep.stats])
    health = solver_health(s for ep in episodes for s in ep.stats)
    row = {
        "episodes": n,
        "failure_rate": failed / n, "failure_rate_ci95": list(wilson_interval(failed, n)),
        "unsafe_steps_per_episode": float(np.mean([ep.metrics["unsafe_steps"] for ep in episodes])),
        "closed_loop_cost": float(np.mean([ep.metrics["closed_loop_cost"] for ep in episodes])),
        "solve_ms_median": float(np.median(solve_ms)), "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "fallbacks": health["first_choice_failed"], "failed_solves": health["previous_plan"],
        "solver_health": health,
        "layout_seeds": [ep.layout_seed for ep in episodes] if episodes and episodes[0].layout_seed is not None
        else None,
    }
    if scenario.task.kind == "goal":
        reached = [goal_metrics(scenario, ep) for ep in episodes]
        successes = sum(ok for ok, _ in reached)
        times = [t for ok, t in reached if ok]
        row.update(success_rate=successes / n, success_rate_ci95=list(wilson_interval(successes, n)),
                   time_to_goal=float(np.mean(times)) if times else float("nan"),
                   final_distance=float(np.mean([ep.metrics["tracking_rmse"] for ep in episodes])))
    else:
        errors = np.concatenate([tracking_errors(scenario, ep) for ep in episodes])
        tail = np.sort(errors)[-max(1, int(math.ceil(CVAR_TAIL * errors.size))):]
        row.update(tracking_rmse=float(np.mean([ep.metrics["tracking_rmse"] for ep in episodes])),
                   tracking_error_cvar10=float(tail.mean()))
    return row


def over_seeds(rows: list[dict]) -> dict:
    """A learned controller's row: the mean of every figure over its learning seeds, the
    standard deviation next to it (``<key>_std``), and the per-seed rows."""
    out: dict = {"learning_seeds": [r["learning_seed"] for r in rows], "per_seed": rows}
    for key, value in rows[0].items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key != "learning_seed":
            values = np.array([r[key] for r in rows], dtype=float)
            out[key] = float(np.mean(values))
            out[f"{key}_std"] = spread(values)
    out["episodes"] = int(sum(r["episodes"] for r in rows))
    return out
