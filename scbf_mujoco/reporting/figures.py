"""The figures of a run: trajectories (paper Fig. 1-4), J per RL step, inputs, J over learning seeds."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..episodes.rollout import Episode
from ..problem.reference import path_points
from ..problem.scenario import Obstacle, Scenario

NOMINAL_COLOUR, LEARNED_COLOUR = "tab:blue", "c"


def _axes_equal(ax, scenario: Scenario) -> None:
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)


def _draw_world(ax, scenario: Scenario, footprint: float, believed: dict[str, tuple],
                obstacles: Sequence[Obstacle] | None = None, duration: float = 0.0) -> None:
    """Obstacles (default the scenario's fixed ones; a moving one at t = 0, faded, with its track
    over ``duration`` s), believed circles, the goal or the reference."""
    import matplotlib.patches as patches

    for i, o in enumerate(scenario.obstacles if obstacles is None else obstacles):
        ax.add_patch(patches.Circle(o.center, o.radius, color="tab:orange" if o.moving else "tab:red",
                                    alpha=0.2 if o.moving else 0.35, label="true obstacle" if i == 0 else None))
        ax.add_patch(patches.Circle(o.center, o.radius + footprint, fill=False, color="tab:red", ls="-", lw=1,
                                    label="true safe boundary" if i == 0 else None))
        if o.moving:
            end = o.center_at(duration)
            ax.annotate("", xy=end, xytext=o.center, arrowprops={"arrowstyle": "->", "color": "tab:orange"})
    for label, (circles, style) in believed.items():
        for i, (cx, cy, r) in enumerate(circles):
            ax.add_patch(patches.Circle((cx, cy), r, fill=False, color="tab:green", ls=style, lw=1.5,
                                        label=label if i == 0 else None))
    if scenario.task.kind == "goal":
        ax.plot(*scenario.task.goal, marker="*", ms=14, color="tab:green", ls="none", label="goal")
    else:
        ref = path_points(scenario)
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")


def trajectories_figure(path: Path, scenario: Scenario, footprint: float, nominal: Sequence[Episode],
                        learned: Sequence[Episode] | None, circles_initial, circles_learned,
                        learning_paths: Sequence[Sequence[Sequence[float]]] = ()) -> Path:
    """Paper Fig. 1-2 (and Fig. 3a for goal tasks: the paths over the RL steps)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    evolution = scenario.task.kind == "goal" and len(learning_paths) > 0
    fig, axes = plt.subplots(1, 2 if evolution else 1, figsize=(13 if evolution else 8, 4.2), squeeze=False)
    ax = axes[0, 0]
    believed = {"believed (initial)": (circles_initial, "--")}
    if learned is not None:
        believed["believed (learned)"] = (circles_learned, "-")
    _draw_world(ax, scenario, footprint, believed)
    for i, ep in enumerate(nominal):
        ax.plot(ep.poses[:, 0], ep.poses[:, 1], color=NOMINAL_COLOUR, lw=1, alpha=0.6,
                label="without learning" if i == 0 else None)
    for i, ep in enumerate(learned or []):
        ax.plot(ep.poses[:, 0], ep.poses[:, 1], color=LEARNED_COLOUR, lw=1.2, alpha=0.8,
                label="learned" if i == 0 else None)
    ax.plot(*scenario.x0[:2], "ko", ms=4)
    _axes_equal(ax, scenario)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.24), ncol=4, frameon=False)
    ax.set_title(f"{scenario.name}: closed-loop paths ({len(nominal)} held-out seeds)")
    if evolution:
        ax2 = axes[0, 1]
        _draw_world(ax2, scenario, footprint, {})
        cmap = plt.get_cmap("viridis")
        n = len(learning_paths)
        for i, p in enumerate(learning_paths):
            p = np.asarray(p)
            ax2.plot(p[:, 0], p[:, 1], color=cmap(i / max(n - 1, 1)), lw=0.8)
        ax2.plot(*np.asarray(learning_paths[-1]).T, color=LEARNED_COLOUR, lw=2, label=f"after {n} RL steps")
        _axes_equal(ax2, scenario)
        ax2.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.24), ncol=3, frameon=False)
        ax2.set_title("paths over the RL steps (dark: early, yellow: late)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def performance_figure(path: Path, J: Sequence[float], collisions: Sequence[int], episodes_per_step: int) -> Path:
    """Paper Fig. 3b: J(pi_theta) per RL step."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    steps = np.arange(1, len(J) + 1)
    ax.plot(steps, J, "o-", ms=3, color="tab:purple", label="J (batch mean)")
    if len(J) >= 5:
        k = 5
        smooth = np.convolve(J, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], smooth, color="k", lw=1.5, label=f"{k}-step mean")
    ax.set_xlabel("RL step")
    ax.set_ylabel(r"$J(\pi_\theta)$")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.bar(steps, np.asarray(collisions) / episodes_per_step, alpha=0.15, color="tab:red", width=0.8)
    ax2.set_ylabel("share of episodes with a collision", color="tab:red")
    ax2.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.set_title("closed-loop performance during learning")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def inputs_figure(path: Path, scenario: Scenario, nominal: Episode, learned: Episode | None) -> Path:
    """Paper Fig. 4: v and omega over time, nominal vs learned, with the bounds."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(7, 4.8), sharex=True)
    bounds = (scenario.inputs.v, scenario.inputs.omega)
    for j, (ax, name, unit) in enumerate(zip(axes, ("v", r"$\omega$"), ("m/s", "rad/s"))):
        t = scenario.Ts * np.arange(len(nominal.policy_inputs))
        ax.step(t, nominal.policy_inputs[:, j], where="post", color=NOMINAL_COLOUR, label="without learning")
        if learned is not None:
            t2 = scenario.Ts * np.arange(len(learned.policy_inputs))
            ax.step(t2, learned.policy_inputs[:, j], where="post", color=LEARNED_COLOUR, label="learned")
        for b in bounds[j]:
            ax.axhline(b, color="k", ls=":", lw=1)
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def seeds_figure(path: Path, metrics: dict) -> Path:
    """J(pi_theta) per RL step for every learning seed of a protocol run (log scale)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for record in metrics["per_seed"]:
        ax.plot(np.arange(1, len(record["J"]) + 1), record["J"], lw=1.2, label=f"seed {record['seed']}")
    ax.set_yscale("log")
    ax.set_xlabel("RL step")
    ax.set_ylabel(r"$J(\pi_\theta)$ (batch mean)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"{metrics['scenario']}: learning from {len(metrics['per_seed'])} seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def layouts_figure(path: Path, scenario: Scenario, footprint: float, nominal: Sequence[Episode],
                   learned: Sequence[Episode] | None, panels: int = 6) -> Path:
    """A grid of held-out generated layouts, each with its nominal and learned closed-loop path
    (episode i of both on the same seed, hence the same layout), on common axes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(panels, len(nominal))
    cols = min(2, n)
    rows = -(-n // cols)
    points = [scenario.x0[:2], *path_points(scenario, 50)]
    if scenario.layout is not None:
        points += [np.asarray(c) for c in scenario.layout.region]
    points = np.asarray(points)
    lo, hi = points.min(axis=0) - 0.6, points.max(axis=0) + 0.6
    width = 6.5
    height = width * (hi[1] - lo[1]) / (hi[0] - lo[0]) + 0.5
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows + 0.8), squeeze=False)
    duration = scenario.Ts * scenario.episode_steps
    for i in range(rows * cols):
        ax = axes[i // cols, i % cols]
        if i >= n:
            ax.axis("off")
            continue
        ep = nominal[i]
        _draw_world(ax, scenario, footprint, {}, obstacles=ep.obstacles, duration=duration)
        ax.plot(ep.poses[:, 0], ep.poses[:, 1], color=NOMINAL_COLOUR, lw=1.2, label="nominal")
        verdict = f"nominal {'unsafe' if ep.metrics['failed'] else 'safe'}"
        if learned is not None:
            lp = learned[i].poses
            ax.plot(lp[:, 0], lp[:, 1], color=LEARNED_COLOUR, lw=1.6, label="learned")
            verdict += f", learned {'unsafe' if learned[i].metrics['failed'] else 'safe'}"
        ax.plot(*scenario.x0[:2], "ko", ms=3)
        _axes_equal(ax, scenario)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_title(f"layout seed {ep.layout_seed}: {verdict}", fontsize=9)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.suptitle(f"{scenario.name}: held-out layouts, never seen while learning")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
