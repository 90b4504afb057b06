"""Closed-loop episodes of a controller in the MuJoCo env, and their metrics."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .cost import stage_cost
from .env import ScbfEnv
from .mpc import SolveStats, StochasticCbfMpc, solver_health
from .reference import reference
from .render import Overlay, label


@dataclass
class Episode:
    """One closed-loop episode: poses (T+1, 3), applied inputs (T, 2), policy inputs (T, 2), ..."""

    poses: np.ndarray
    inputs: np.ndarray
    policy_inputs: np.ndarray
    costs: np.ndarray
    infos: list[dict]
    stats: list[SolveStats]
    metrics: dict
    jacobians: np.ndarray | None = None          # (T, 2, n_theta) d pi / d theta, when asked for
    jacobian_ok: np.ndarray | None = None        # (T,) whether each derivative is defined
    frames: list[np.ndarray] = field(default_factory=list)


def episode_metrics(env: ScbfEnv, poses: np.ndarray, costs: np.ndarray, infos: list[dict],
                    stats: list[SolveStats], discount: float) -> dict:
    """Collisions, clearance, tracking RMSE (final distance to the goal for goal tasks), J, solve times."""
    scenario = env.scenario
    times = scenario.Ts * np.arange(1, len(poses))
    x_ref = reference(scenario, times)[0]
    if scenario.task.kind == "goal":
        tracking = float(np.linalg.norm(poses[-1, :2] - np.asarray(scenario.task.goal)))
    else:
        tracking = float(np.sqrt(np.mean(np.sum((poses[1:, :2] - x_ref[:, :2]) ** 2, axis=1))))
    solve_ms = np.array([s.solve_ms for s in stats])
    return {
        "steps": len(infos),
        "collision_steps": int(sum(i["collision"] for i in infos)),
        "unsafe_steps": int(sum(i["cost"] > 0 for i in infos)),
        "collided": bool(any(i["cost"] > 0 for i in infos)),
        "min_clearance": float(min(i["min_clearance"] for i in infos)),
        "tracking_rmse": tracking,
        "closed_loop_cost": float(np.sum(discount ** np.arange(len(costs)) * costs)),
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p95": float(np.percentile(solve_ms, 95)),
        "solve_ms_max": float(np.max(solve_ms)),
        "fallbacks": int(sum(s.fallback for s in stats)),
        "failures": int(sum(not s.success for s in stats)),
        "solver_health": solver_health(stats),
    }


def run_episode(env: ScbfEnv, controller: StochasticCbfMpc, theta: np.ndarray | None = None,
                seed: int | None = None, explore: Callable[[np.ndarray, int], np.ndarray] | None = None,
                sensitivities: bool = False, render: bool = False, title: str = "",
                steps: int | None = None) -> Episode:
    """Run one episode; ``explore(u, k)`` perturbs the policy's input before it is applied."""
    theta = controller.theta0 if theta is None else theta
    controller.reset()
    pose, _ = env.reset(seed=seed)
    scenario = env.scenario
    n = steps or scenario.episode_steps
    poses, inputs, policy_inputs, costs, infos, stats, jacs, jac_ok, frames = [pose], [], [], [], [], [], [], [], []
    circles = controller.believed_circles(theta)
    for k in range(n):
        t = k * scenario.Ts
        u_policy = controller.act(pose, t, theta)
        solution = controller.last_solution
        if sensitivities:
            jac, ok = controller.policy_jacobian_of(solution)
            jacs.append(jac)
            jac_ok.append(ok)
        u = explore(u_policy, k) if explore is not None else u_policy
        if render:
            env.set_overlay(Overlay(believed=circles, predicted=solution.poses[:, :2], trail=np.asarray(poses)[:, :2]))
            collisions = sum(i["collision"] for i in infos)
            frames.append(label(env.render(), [title, f"t = {t:5.1f} s", f"steps in collision: {collisions}"]))
        pose, _, terminated, truncated, info = env.step(u)
        _, u_ref = reference(scenario, np.array([t]))
        costs.append(stage_cost(scenario, pose, u, info["x_ref"], u_ref[0], info))
        poses.append(pose)
        inputs.append(np.clip(u, env.action_space.low, env.action_space.high))
        policy_inputs.append(u_policy)
        infos.append(info)
        stats.append(solution.stats)
        if terminated:
            break
    poses = np.array(poses)
    costs = np.array(costs)
    metrics = episode_metrics(env, poses, costs, infos, stats, scenario.learning.discount)
    return Episode(poses=poses, inputs=np.array(inputs), policy_inputs=np.array(policy_inputs), costs=costs,
                   infos=infos, stats=stats, metrics=metrics,
                   jacobians=np.array(jacs) if sensitivities else None,
                   jacobian_ok=np.array(jac_ok) if sensitivities else None, frames=frames)
