"""Obstacle layouts of an episode: the scenario's fixed ``[[obstacles]]`` plus, with a
``[layout]`` table, obstacles generated from the episode's seed.

The layout of seed ``s`` comes from its own random stream (``default_rng([LAYOUT_STREAM, s])``),
not the env's noise stream, so one seed names one layout everywhere: in the env, in the
learner's and the evaluation's records (``metrics.json`` lists the seeds), and in figures.
Learning seeds and evaluation seeds are disjoint (:mod:`scbf_mujoco.episodes.evaluation`), hence so are
training and held-out layouts.

Placement is rejection sampling: a candidate that breaks a rule (outside the region, too close
to the start, the goal or another obstacle) is drawn again, at most ``max_tries`` times in all.
Obstacles placed early can leave no room for a later one; then the whole layout is drawn again
(the same stream, continued), up to LAYOUT_RESTARTS times, so a feasible layout rule fails only
when it is (nearly) infeasible: then a :class:`~scbf_mujoco.problem.scenario.ScenarioError`. The first
attempt is what a seed gave before restarts existed, so every layout that was placed then is
unchanged.
"""

from __future__ import annotations

import math

import numpy as np

from .reference import path_points
from .scenario import LayoutConfig, Obstacle, Scenario, ScenarioError

LAYOUT_STREAM = 0x1A7017
BELIEVED_RADIUS_FLOOR = 0.01   # m: a noisy belief never becomes a point or negative
LAYOUT_RESTARTS = 10          # further attempts at a whole layout after one runs out of tries


PERCEIVED_FIELDS = ("cx", "cy", "vx", "vy", "believed_radius")   # an obstacle as the controller is told it


def perceived_obstacles(obstacles: tuple[Obstacle, ...], t: float, radii: str = "believed") -> np.ndarray:
    """What the controller is told of obstacles at time t: rows [cx, cy, vx, vy, radius] (n, 5),
    the radius the believed one, or with ``radii="true"`` the true one (the oracle's)."""
    return np.array([(*o.center_at(t), *o.velocity, o.radius if radii == "true" else o.believed_radius)
                     for o in obstacles], dtype=float).reshape(-1, len(PERCEIVED_FIELDS))


def episode_obstacles(scenario: Scenario, seed: int | None) -> tuple[Obstacle, ...]:
    """The obstacles of the episode with noise seed ``seed``: the fixed ones, then the generated."""
    if scenario.layout is None:
        return scenario.obstacles
    if seed is None:
        raise ValueError(f"{scenario.name}: a generated layout needs the episode's seed (reset(seed=...))")
    return scenario.obstacles + generate(scenario.layout, scenario, int(seed))


def _path(scenario: Scenario) -> np.ndarray:
    """Points along the task's path: the reference (tracking) or the start-goal segment."""
    if scenario.task.kind == "tracking":
        return path_points(scenario, 400)
    return np.linspace(scenario.x0[:2], scenario.task.goal, 400)


def _endpoints(scenario: Scenario) -> list[tuple[float, float]]:
    end = scenario.task.goal if scenario.task.kind == "goal" else scenario.task.waypoints[-1]
    return [tuple(scenario.x0[:2]), tuple(end)]


def _point_at(path: np.ndarray, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """The point at ``fraction`` of the path's arc length and the path's unit direction there."""
    seg = np.diff(path, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    s = fraction * lengths.sum()
    i = int(np.clip(np.searchsorted(np.cumsum(lengths), s), 0, len(seg) - 1))
    before = lengths[:i].sum()
    direction = seg[i] / max(lengths[i], 1e-12)
    return path[i] + direction * (s - before), direction


def generate(cfg: LayoutConfig, scenario: Scenario, seed: int) -> tuple[Obstacle, ...]:
    """The generated obstacles of ``seed`` (static first, then moving), as the module doc says."""
    rng = np.random.default_rng([LAYOUT_STREAM, seed])
    for attempt in range(LAYOUT_RESTARTS + 1):
        try:
            return _attempt(cfg, scenario, seed, rng)
        except ScenarioError:
            if attempt == LAYOUT_RESTARTS:
                raise
    raise AssertionError("unreachable")


def _attempt(cfg: LayoutConfig, scenario: Scenario, seed: int, rng: np.random.Generator) -> tuple[Obstacle, ...]:
    """One attempt at a whole layout, drawing from ``rng``; ScenarioError when it runs out of tries."""
    path = _path(scenario)
    ends = _endpoints(scenario)
    (x_lo, y_lo), (x_hi, y_hi) = cfg.region
    placed: list[Obstacle] = list(scenario.obstacles)
    tries = 0

    def believed(radius: float) -> float:
        noise = rng.normal(0.0, cfg.believed_radius_noise) if cfg.believed_radius_noise > 0 else 0.0
        return max(cfg.believed_radius_scale * radius + noise, BELIEVED_RADIUS_FLOOR)

    def fail(what: str) -> ScenarioError:
        return ScenarioError(f"{scenario.source}: layout: cannot place {what} in {cfg.max_tries} tries "
                             f"({LAYOUT_RESTARTS + 1} attempts at the layout, seed {seed}); "
                             "widen the region, or lower count, radius, min_gap or keep_out")

    def clear_of_ends(center, radius: float) -> bool:
        return all(math.dist(center, e) - radius >= cfg.keep_out for e in ends)

    def place(what: str, candidate) -> Obstacle:
        """Draw ``candidate()`` (an obstacle, or None for a rejected draw) until one is accepted."""
        nonlocal tries
        while True:
            tries += 1
            if tries > cfg.max_tries:
                raise fail(what)
            obstacle = candidate()
            if obstacle is not None:
                return obstacle

    def static_candidate() -> Obstacle | None:
        radius = float(rng.uniform(*cfg.radius))
        if cfg.reference_offset[1] > 0:
            point, direction = _point_at(path, float(rng.uniform(0.0, 1.0)))
            side = 1.0 if rng.uniform() < 0.5 else -1.0
            offset = float(rng.uniform(*cfg.reference_offset))
            center = point + side * offset * np.array([-direction[1], direction[0]])
        else:
            center = np.array([rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi)])
        inside = x_lo <= center[0] <= x_hi and y_lo <= center[1] <= y_hi
        if (not inside or not clear_of_ends(center, radius)
                or any(math.dist(center, o.center) - radius - o.radius < cfg.min_gap for o in placed)):
            return None
        return Obstacle(center=(float(center[0]), float(center[1])), radius=radius, believed_radius=believed(radius))

    def moving_candidate() -> Obstacle | None:
        radius = float(rng.uniform(*cfg.moving_radius))
        speed = float(rng.uniform(*cfg.speed))
        crossing, direction = _point_at(path, float(rng.uniform(*cfg.crossing_fraction)))
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        heading = side * np.array([-direction[1], direction[0]])       # across the path
        start = crossing - heading * speed * float(rng.uniform(*cfg.crossing_time))
        if not clear_of_ends(start, radius):
            return None
        return Obstacle(center=(float(start[0]), float(start[1])), radius=radius, believed_radius=believed(radius),
                        velocity=(float(heading[0] * speed), float(heading[1] * speed)))

    generated: list[Obstacle] = []
    for n in range(int(rng.integers(cfg.count[0], cfg.count[1] + 1))):
        obstacle = place(f"static obstacle {n + 1}", static_candidate)
        placed.append(obstacle)
        generated.append(obstacle)
    for n in range(int(rng.integers(cfg.moving[0], cfg.moving[1] + 1))):
        generated.append(place(f"moving obstacle {n + 1}", moving_candidate))
    return tuple(generated)
