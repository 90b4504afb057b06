"""Closed-loop episodes of a controller in the MuJoCo env, and their metrics."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np

from ..control.controller import (
    ChanceConstrainedController,
    Controller,
    DifferentiableController,
    SolveStats,
    solver_health,
)
from ..problem.reference import reference
from ..problem.rl_cost import rl_stage_cost
from ..problem.scenario import Obstacle
from ..sim.env import ScbfEnv
from ..sim.render import Overlay, label


class EpisodeMetrics(TypedDict, total=False):
    """Per-episode figures (:func:`episode_metrics`); the task decides which of the last ones."""

    steps: int
    collision_steps: int        # steps with a MuJoCo contact
    unsafe_steps: int           # steps with info["unsafe"] (a contact, or h_true < 0)
    failed: bool                # any unsafe step
    min_clearance: float        # m
    closed_loop_cost: float     # discounted RL cost of the episode, a sample of J (27)
    solve_ms_median: float
    solve_ms_p95: float
    solve_ms_max: float
    fallbacks: int              # steps answered by another than the first-choice solver
    failed_solves: int          # steps where no NLP solver converged (the previous plan)
    solver_health: dict[str, int]
    tracking_rmse: float        # tracking tasks: RMS position error to the reference (m)
    final_distance: float       # goal tasks: distance to the goal at the end (m)
    reached_goal: bool          # goal tasks: within the goal tolerance at some step
    time_to_goal: float         # goal tasks: s until then (NaN: never)


@dataclass
class Episode:
    """One closed-loop episode: poses (T+1, 3), applied inputs (T, 2), policy inputs (T, 2), ..."""

    poses: np.ndarray
    inputs: np.ndarray
    policy_inputs: np.ndarray
    costs: np.ndarray
    infos: list[dict]
    stats: list[SolveStats]
    metrics: EpisodeMetrics
    jacobians: np.ndarray | None = None          # (T, 2, n_theta) d pi / d theta, when asked for
    jacobian_ok: np.ndarray | None = None        # (T,) whether each derivative is defined
    frames: list[np.ndarray] = field(default_factory=list)
    obstacles: tuple[Obstacle, ...] = ()          # the true layout of the episode (centres at t = 0)
    predicted_next: np.ndarray | None = None      # (T, 3) the plan's x_1 at each step (NaN: no plan)
    layout_seed: int | None = None                # the seed it was generated from (None: fixed layout)
    # (T, 7, M) per step, the stage-0 chance constraint (12): planned (7a), realised (7a), its standard
    # deviation, active, used slot, slack used, realised speed (ChanceConstrainedController.last_chance_record;
    # NaN: nothing promised)
    chance: np.ndarray | None = None
    # per transition, ms: act (the solve), d pi / d theta, env.step (physics), the whole transition
    timings_ms: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    tracking_errors: np.ndarray | None = None     # (T,) m to the reference, tracking tasks (its tail is a metric)


def tracking_errors(scenario, poses: np.ndarray) -> np.ndarray:
    """Per-step position error to the reference (m), steps 1..T."""
    times = scenario.Ts * np.arange(1, len(poses))
    x_ref = reference(scenario, times)[0]
    return np.linalg.norm(poses[1:, :2] - x_ref[:, :2], axis=1)


def episode_metrics(env: ScbfEnv, poses: np.ndarray, costs: np.ndarray, infos: list[dict],
                    stats: list[SolveStats], discount: float) -> EpisodeMetrics:
    """Failure, clearance, J, solve times, and the task's figure: tracking RMSE, or the final
    distance, whether and when the goal was reached."""
    scenario = env.scenario
    solve_ms = np.array([s.solve_ms for s in stats])
    metrics: EpisodeMetrics = {
        "steps": len(infos),
        "collision_steps": int(sum(i["collision"] for i in infos)),
        "unsafe_steps": int(sum(i["unsafe"] > 0 for i in infos)),
        "failed": bool(any(i["unsafe"] > 0 for i in infos)),
        "min_clearance": float(min(i["min_clearance"] for i in infos)),
        "closed_loop_cost": float(np.sum(discount ** np.arange(len(costs)) * costs)),
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "solve_ms_max": float(np.max(solve_ms)),
        "fallbacks": int(sum(s.fallback for s in stats)),
        "failed_solves": int(sum(not s.success for s in stats)),
        "solver_health": solver_health(stats),
    }
    if scenario.task.kind == "goal":
        distance = np.linalg.norm(poses[1:, :2] - np.asarray(scenario.task.goal), axis=1)
        reached = np.flatnonzero(distance <= scenario.task.goal_tolerance)
        metrics.update(final_distance=float(np.linalg.norm(poses[-1, :2] - np.asarray(scenario.task.goal))),
                       reached_goal=bool(reached.size),
                       time_to_goal=float((reached[0] + 1) * scenario.Ts) if reached.size else float("nan"))
    else:
        x_ref = reference(scenario, scenario.Ts * np.arange(1, len(poses)))[0]
        metrics["tracking_rmse"] = float(np.sqrt(np.mean(np.sum((poses[1:, :2] - x_ref[:, :2]) ** 2, axis=1))))
    return metrics


def run_episode(env: ScbfEnv, controller: Controller | DifferentiableController, theta: np.ndarray | None = None,
                seed: int | None = None, explore: Callable[[np.ndarray, int], np.ndarray] | None = None,
                sensitivities: bool = False, render: bool = False, title: str = "",
                steps: int | None = None) -> Episode:
    """Run one closed-loop episode of ``controller`` in ``env``.

    Args:
        env: the MuJoCo env; reset with ``seed`` (its noise stream).
        controller: any :class:`~scbf_mujoco.control.controller.Controller`; reset first.
        theta: its parameters (default its theta0).
        seed: the episode's noise seed.
        explore: ``explore(u, k)`` perturbs the policy's input before it is applied.
        sensitivities: also record d pi / d theta per step (needs a
            :class:`~scbf_mujoco.control.controller.DifferentiableController`).
        render: also record labelled frames (the env needs ``render_mode="rgb_array"``).
        title: first line of each frame's label.
        steps: episode length (default the scenario's).

    Returns:
        The :class:`Episode`: poses, inputs, RL stage costs L (27), env infos, solve stats
        per step, and its metrics (:func:`episode_metrics`).
    """
    if sensitivities and not isinstance(controller, DifferentiableController):
        raise TypeError(f"{type(controller).__name__} has no derivative in theta (last_policy_jacobian): "
                        "sensitivities need a DifferentiableController")
    theta = controller.theta0 if theta is None else theta
    controller.reset()
    pose, reset_info = env.reset(seed=seed)
    perceived = reset_info["obstacles"]
    scenario = env.scenario
    n = steps or scenario.episode_steps
    poses, inputs, policy_inputs, costs, infos, stats, jacs, jac_ok, frames = [pose], [], [], [], [], [], [], [], []
    predicted_next = []
    timings = []
    chance = [] if isinstance(controller, ChanceConstrainedController) else None
    for k in range(n):
        started = time.perf_counter()
        t = k * scenario.Ts
        u_policy = controller.act(pose, t, theta, perceived)
        solved = time.perf_counter()
        plan = controller.last_plan
        predicted_next.append(plan[1] if plan is not None and len(plan) > 1 else np.full(3, np.nan))
        if sensitivities:
            jac, ok = controller.last_policy_jacobian()
            jacs.append(jac)
            jac_ok.append(ok)
        differentiated = time.perf_counter()
        u = explore(u_policy, k) if explore is not None else u_policy
        if render:
            predicted = np.empty((0, 2)) if plan is None else plan[:, :2]
            env.set_overlay(Overlay(believed=controller.believed_circles(theta, perceived), predicted=predicted,
                                    trail=np.asarray(poses)[:, :2]))
            collisions = sum(i["collision"] for i in infos)
            frames.append(label(env.render(), [title, f"t = {t:5.1f} s", f"steps in collision: {collisions}"]))
        stepping = time.perf_counter()
        pose, _, terminated, truncated, info = env.step(u)
        stepped = time.perf_counter()
        if chance is not None:
            chance.append(controller.last_chance_record(pose))
        _, u_ref = reference(scenario, np.array([t]))
        costs.append(rl_stage_cost(scenario, pose, u, info["x_ref"], u_ref[0], info))
        poses.append(pose)
        inputs.append(np.clip(u, env.action_space.low, env.action_space.high))
        policy_inputs.append(u_policy)
        infos.append(info)
        perceived = info["obstacles"]
        stats.append(controller.last_stats)
        timings.append((solved - started, differentiated - solved, stepped - stepping, time.perf_counter() - started))
        if terminated:
            break
    poses = np.array(poses)
    costs = np.array(costs)
    width = next((c.shape[1] for c in chance or () if c is not None), 0)
    rows = next((c.shape[0] for c in chance or () if c is not None), 7)
    if width:
        chance = np.array([np.full((rows, width), np.nan) if c is None else c for c in chance])
    else:
        chance = None                             # nothing was promised at any step
    metrics = episode_metrics(env, poses, costs, infos, stats, scenario.learning.discount)
    return Episode(poses=poses, inputs=np.array(inputs), policy_inputs=np.array(policy_inputs), costs=costs,
                   infos=infos, stats=stats, metrics=metrics,
                   jacobians=np.array(jacs) if sensitivities else None,
                   jacobian_ok=np.array(jac_ok) if sensitivities else None, frames=frames,
                   obstacles=env.obstacles, layout_seed=reset_info.get("layout_seed"),
                   predicted_next=np.array(predicted_next).reshape(-1, 3), chance=chance,
                   timings_ms=1000 * np.array(timings).reshape(-1, 4),
                   tracking_errors=None if scenario.task.kind == "goal" else tracking_errors(scenario, poses))
