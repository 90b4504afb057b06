"""Scenario files: load, validate and write experiment descriptions.

A scenario (``scenarios/*.toml``) holds everything one experiment of the paper's
section V needs: sampling time, horizon of the episode, initial pose, the task
(reference trajectory or goal), the real obstacles and the radii the controller
*believes*, the disturbance levels of eq. (37), the controller's settings and the
learner's. Loading checks every field; a bad file raises :class:`ScenarioError`
with one message naming the file, the field and what is wrong.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    from importlib.resources.abc import Traversable

    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    from importlib.abc import Traversable

    import tomli as tomllib

BACKOFF_KINDS = ("cantelli", "gaussian", "conformal")   # eq. (13), eq. (19), a quantile measured in MuJoCo
VARIANCES = ("paper", "one_step")   # of the condition (7a): (18b) as in the paper, or of (7a) itself (cbf.py)
# What bounds a solve: "iterations" (each solver's max_iter: the same work on every machine, so the
# same numbers), "cpu" (the solvers' CPU time) or "wall" (real time, what a robot needs).
BUDGETS = ("iterations", "cpu", "wall")
# The obstacle radii the controller is told: the believed ones (the paper's setting), or the true
# ones (the benchmark's oracle: the best the controller family does with perfect knowledge).
RADII = ("believed", "true")
TASK_KINDS = ("tracking", "goal")
GRADIENTS = ("dpg", "spsa")     # the learner's estimate of grad J: (29), or learning/spsa.py
THETA_SHARING = ("per_obstacle", "shared")   # theta per obstacle of a fixed layout, or one set for all
PHYSICS_MARGIN_MS = 10.0   # of each control period, kept for the physics step and the rest of the loop
# Sizes that set how much work a solve, a step, an episode or a learning run is. A file past one
# is refused naming the key (a typo such as count = [0, 1000000] is an error, not a hang or an
# out-of-memory); every shipped scenario is far inside (horizon 20, 6 slots, 50 sub-steps, ...).
LIMITS = {
    "horizon": 200,              # stages of the NLP (21)
    "max_obstacles": 16,         # obstacle slots of the NLP: each adds a CBF row to every stage
    "kappa": 8,                  # coefficients of the class-K polynomial (8)
    "layout_obstacles": 100,     # static and moving obstacles a generated layout may draw, each
    "max_tries": 100_000,        # rejection-sampling draws of one layout attempt
    "substeps": 1_000,           # physics steps per control step (Ts / physics.timestep)
    "episode_steps": 10_000_000,
    "rl_steps": 10_000,
    "spsa_directions": 100,      # SPSA directions of an RL step: two batches of episodes each
    "episodes_per_step": 1_000,
    "max_iter": 10_000,          # a solver's iteration budget
    "net_ms": 60_000.0,          # the CPU-time net of a solve: past it a looping solver is cut
}
DERIVED_BATCH_MAX = 60           # the batch derived from a small eps stops growing at eps = 0.01


class ScenarioError(ValueError):
    """A scenario file or name that cannot be used; the message says where and why."""


@dataclass(frozen=True)
class Obstacle:
    """A cylinder: true radius (the physics), the radius the controller believes, and a constant
    velocity (m/s; zero for a static one) known to the controller as from a tracker. ``center`` is
    its position at t = 0."""

    center: tuple[float, float]
    radius: float
    believed_radius: float
    height: float = 0.3
    velocity: tuple[float, float] = (0.0, 0.0)

    @property
    def moving(self) -> bool:
        return self.velocity != (0.0, 0.0)

    def center_at(self, t: float) -> tuple[float, float]:
        return (self.center[0] + self.velocity[0] * t, self.center[1] + self.velocity[1] * t)


@dataclass(frozen=True)
class LayoutConfig:
    """A generator of obstacle layouts, one per episode seed (:mod:`scbf_mujoco.problem.layouts`).

    Static obstacles: ``count`` in [lo, hi], radii in ``radius``, centres uniform in ``region``
    ([[x_min, y_min], [x_max, y_max]]), at least ``min_gap`` m apart (surface to surface) and
    ``keep_out`` m (plus the radius) from the start and from the goal / the reference's end.
    ``reference_offset`` (tracking): each centre's distance to the reference path is in this
    range, so the reference is blocked but a gap remains. Moving obstacles: ``moving`` in
    [lo, hi], speed in ``speed``, each crossing the straight start-goal line (or the reference)
    at a point between ``crossing_fraction`` of the way, at a time in ``crossing_time``.
    The controller believes ``believed_radius_scale * r + N(0, believed_radius_noise^2)``."""

    count: tuple[int, int] = (2, 4)
    radius: tuple[float, float] = (0.2, 0.4)
    region: tuple[tuple[float, float], tuple[float, float]] = ((1.0, -1.0), (4.0, 1.0))
    min_gap: float = 0.4
    keep_out: float = 0.5
    reference_offset: tuple[float, float] = (0.0, 0.0)
    moving: tuple[int, int] = (0, 0)
    speed: tuple[float, float] = (0.2, 0.4)
    crossing_fraction: tuple[float, float] = (0.3, 0.7)
    crossing_time: tuple[float, float] = (3.0, 8.0)
    moving_radius: tuple[float, float] = (0.2, 0.3)
    believed_radius_scale: float = 1.0
    believed_radius_noise: float = 0.0
    max_tries: int = 2000


@dataclass(frozen=True)
class Noise:
    """Disturbance levels of eq. (37): d1 ~ N(0, sigma1^2), d2 ~ N(0, sigma2^2)."""

    sigma1: float = 0.3
    sigma2: float = 0.4
    enabled: bool = True


@dataclass(frozen=True)
class Physics:
    """MuJoCo settings that change the real robot's behaviour."""

    friction: float = 1.0
    timestep: float = 0.002
    wheel_accel: float = 5.0


@dataclass(frozen=True)
class InputBounds:
    """Box bounds of u = [v, omega] (m/s, rad/s), eq. (21e)."""

    v: tuple[float, float] = (0.0, 1.0)
    omega: tuple[float, float] = (-1.5, 1.5)

    @property
    def low(self) -> tuple[float, float]:
        return (self.v[0], self.omega[0])

    @property
    def high(self) -> tuple[float, float]:
        return (self.v[1], self.omega[1])


@dataclass(frozen=True)
class Task:
    """Trajectory tracking along waypoints at constant speed, or reaching a goal."""

    kind: str
    waypoints: tuple[tuple[float, float], ...] = ()
    speed: float = 0.0
    goal: tuple[float, float] = (0.0, 0.0)
    goal_tolerance: float = 0.1


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of the stochastic CBF-MPC (21) and the initial values of theta."""

    horizon: int = 20
    gamma: float = 1.0
    backoff: str = "cantelli"
    variance: str = "paper"       # VARIANCES; a conformal back-off always uses "one_step"
    calibration: str = ""         # conformal: the fitted beta's file (python -m scbf_mujoco.calibration fit)
    kappa: tuple[float, ...] = (0.3, 0.01)
    slack_penalty: float = 1000.0
    Q: tuple[float, float, float] = (10.0, 10.0, 1.0)
    R: tuple[float, float] = (1.0, 0.5)
    P: tuple[float, float, float] = (10.0, 10.0, 1.0)
    lqr_Q: tuple[float, float, float] = (1.0, 1.0, 0.5)
    lqr_R: tuple[float, float] = (1.0, 1.0)
    lqr_speed: float = 0.5
    sigma_hat: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise_speed_floor: float = 0.05   # m/s: the covariance model's noise never below this speed's (dynamics.noise_gain)
    max_obstacles: int = 0        # obstacle slots of the NLP; the nearest obstacles fill them (0: none)
    theta_sharing: str = "per_obstacle"
    deadline_ms: float = 90.0     # per control step; default 1000 Ts - PHYSICS_MARGIN_MS
    budget: str = "iterations"    # BUDGETS: what cuts a solve short (control/mpc.py)
    fatrop_max_iter: int = 200    # the iteration budget of the first-choice solver
    ipopt_max_iter: int = 300     # and of the fallback
    net_ms: float = 3000.0        # "iterations": CPU time after which a solve is cut anyway (FATROP can loop)
    radii: str = "believed"       # RADII: the radii the controller is told (the env's info["obstacles"])


@dataclass(frozen=True)
class BaselinesConfig:
    """Settings of the benchmark's baseline controllers (:mod:`scbf_mujoco.benchmark`). Both
    default to the linear coefficient kappa[0] of the scenario's class-K polynomial (8), so a
    baseline differs from the paper's controller by its safety mechanism only."""

    cbf_gamma: float = 0.3     # "cbf": h(x+) - h(x) + gamma h(x) >= 0 at every stage
    qp_gamma: float = 0.3      # "cbf-qp": the same decay in the one-step safety filter


@dataclass(frozen=True)
class LearningConfig:
    """Settings of the DPG learner (section IV) and its RL cost L(x, u) of eq. (27)."""

    rl_steps: int = 20
    episodes_per_step: int = 4
    learning_rate: float = 0.02
    discount: float = 0.97
    exploration_std: tuple[float, float] = (0.05, 0.15)
    exploration_decay: float = 0.97
    tracking_weight: float = 1.0
    input_weight: float = 0.01
    collision_penalty: float = 50.0
    violation_penalty: float = 50.0
    proximity_margin: float = 0.0      # m of clearance below which the gap costs (see problem/rl_cost.py)
    proximity_penalty: float = 0.0     # per m of that margin lost
    critic_ridge: float = 1e-6
    critic_lambda: float = 0.0
    guard_failures: bool = True        # keep no step with more failed episodes on its common random numbers
    guard_risk: float = 0.0            # > 0: nor one whose contact risk exceeds this and theta's (optimiser.py)
    gradient: str = "dpg"              # "dpg": the paper's estimate (29); "spsa": learning/spsa.py
    spsa_directions: int = 1           # "spsa": random directions per RL step (two batches each)
    spsa_size: float = 0.05            # "spsa": the perturbation c, in the update's scaled coordinates
    learn: tuple[str, ...] = ("all",)

    def __post_init__(self) -> None:
        # The TOML reader checks every field; these are the ones a Python caller's typo would
        # otherwise turn into another learner without a word.
        if self.gradient not in GRADIENTS:
            raise ValueError(f"learning.gradient must be one of {', '.join(GRADIENTS)}, got {self.gradient!r}")
        if not 1 <= self.spsa_directions <= LIMITS["spsa_directions"]:
            raise ValueError(f"learning.spsa_directions must be in [1, {LIMITS['spsa_directions']}], "
                             f"got {self.spsa_directions!r}")
        if not 0 < self.spsa_size <= 1:
            raise ValueError(f"learning.spsa_size must be in (0, 1], got {self.spsa_size!r}")


@dataclass(frozen=True)
class Scenario:
    """One experiment of the paper's section V, as loaded from a file."""

    name: str
    description: str
    Ts: float
    episode_steps: int
    x0: tuple[float, float, float]
    epsilon: float
    task: Task
    obstacles: tuple[Obstacle, ...]
    robot_radius: float | None = None
    layout: LayoutConfig | None = None      # generated obstacles per episode, besides the fixed ones
    noise: Noise = field(default_factory=Noise)
    physics: Physics = field(default_factory=Physics)
    inputs: InputBounds = field(default_factory=InputBounds)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    baselines: BaselinesConfig = field(default_factory=BaselinesConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)
    tags: tuple[str, ...] = ()              # groups it belongs to ("paper", "layouts"): see ``group``
    source: str = "<memory>"

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- parsing


class _Reader:
    """Typed access to one TOML table, with messages that name the field."""

    def __init__(self, table: Mapping[str, Any], path: str, source: str):
        if not isinstance(table, Mapping):
            raise ScenarioError(f"{source}: {path or 'top level'}: must be a table, got {type(table).__name__}")
        self.table = table
        self.path = path
        self.source = source
        self.used: set[str] = set()

    def where(self, key: str) -> str:
        key = key if str(key).isidentifier() else repr(key)      # a key of any text prints on one line
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {self.where(key)}: {problem}")

    def has(self, key: str) -> bool:
        return key in self.table

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise self.fail(key, "is required but missing")
            return default
        return self.table[key]

    def number(self, key: str, default: Any = ..., *, gt: float | None = None, ge: float | None = None,
               lt: float | None = None, le: float | None = None) -> float:
        value = self.raw(key, default)
        return self._check_number(key, value, gt, ge, lt, le)

    def _check_number(self, key: str, value: Any, gt, ge, lt, le) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(key, f"must be finite, got {value!r}")
        if gt is not None and not value > gt:
            raise self.fail(key, f"must be > {gt:g}, got {value:g}")
        if ge is not None and not value >= ge:
            raise self.fail(key, f"must be >= {ge:g}, got {value:g}")
        if lt is not None and not value < lt:
            raise self.fail(key, f"must be < {lt:g}, got {value:g}")
        if le is not None and not value <= le:
            raise self.fail(key, f"must be <= {le:g}, got {value:g}")
        return value

    def integer(self, key: str, default: Any = ..., *, ge: int | None = None, le: int | None = None) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"must be an integer, got {value!r}")
        if ge is not None and value < ge:
            raise self.fail(key, f"must be >= {ge}, got {value}")
        if le is not None and value > le:
            raise self.fail(key, f"must be <= {le}, got {value}")
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.fail(key, f"must be true or false, got {value!r}")
        return value

    def string(self, key: str, default: Any = ..., *, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise self.fail(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(key, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def vector(self, key: str, length: int | None, default: Any = ..., **bounds: float | None) -> tuple[float, ...]:
        value = self.raw(key, default)
        if not isinstance(value, (list, tuple)) or (length is not None and len(value) != length):
            size = f"{length} numbers" if length is not None else "a list of numbers"
            raise self.fail(key, f"must be {size}, got {value!r}")
        return tuple(self._check_number(key, v, bounds.get("gt"), bounds.get("ge"), bounds.get("lt"),
                                        bounds.get("le")) for v in value)

    def interval(self, key: str, default: Any = ...) -> tuple[float, float]:
        lo, hi = self.vector(key, 2, default)
        if not lo < hi:
            raise self.fail(key, f"must be [low, high] with low < high, got {[lo, hi]}")
        return (lo, hi)

    def sub(self, key: str, required: bool = False) -> _Reader:
        value = self.raw(key, ... if required else {})
        return _Reader(value, self.where(key), self.source)

    def finish(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise self.fail(unknown[0], "unknown key (check the spelling; see scenarios/tracking.toml for all keys)")


def _parse_obstacle(r: _Reader) -> Obstacle:
    center = r.vector("center", 2)
    radius = r.number("radius", gt=0.0)
    believed = r.number("believed_radius", radius, gt=0.0)
    height = r.number("height", Obstacle.height, gt=0.0)
    velocity = r.vector("velocity", 2, list(Obstacle.velocity))
    r.finish()
    return Obstacle(center=(center[0], center[1]), radius=radius, believed_radius=believed, height=height,
                    velocity=(velocity[0], velocity[1]))


def _count_range(r: _Reader, key: str, default: tuple[int, int], ge: int, le: int) -> tuple[int, int]:
    value = r.raw(key, list(default))
    if (not isinstance(value, list) or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) for v in value)):
        raise r.fail(key, f"must be [low, high], two integers, got {value!r}")
    if not ge <= value[0] <= value[1] <= le:
        raise r.fail(key, f"must be [low, high] with {ge} <= low <= high <= {le}, got {value!r}")
    return (value[0], value[1])


def _closed_interval(r: _Reader, key: str, default: tuple[float, float], **bounds: float) -> tuple[float, float]:
    lo, hi = r.vector(key, 2, list(default), **bounds)
    if not lo <= hi:
        raise r.fail(key, f"must be [low, high] with low <= high, got {[lo, hi]}")
    return (lo, hi)


def _parse_layout(r: _Reader) -> LayoutConfig:
    d = LayoutConfig()
    region = r.raw("region", [list(p) for p in d.region])
    if (not isinstance(region, list) or len(region) != 2 or not all(isinstance(p, list) and len(p) == 2
                                                                    for p in region)
            or any(isinstance(c, bool) or not isinstance(c, (int, float)) for p in region for c in p)):
        raise r.fail("region", f"must be [[x_min, y_min], [x_max, y_max]], got {region!r}")
    (x0, y0), (x1, y1) = region
    if not (x0 < x1 and y0 < y1):
        raise r.fail("region", f"must have x_min < x_max and y_min < y_max, got {region!r}")
    cfg = LayoutConfig(
        count=_count_range(r, "count", d.count, ge=0, le=LIMITS["layout_obstacles"]),
        radius=_closed_interval(r, "radius", d.radius, gt=0.0),
        region=((float(x0), float(y0)), (float(x1), float(y1))),
        min_gap=r.number("min_gap", d.min_gap, ge=0.0),
        keep_out=r.number("keep_out", d.keep_out, ge=0.0),
        reference_offset=_closed_interval(r, "reference_offset", d.reference_offset, ge=0.0),
        moving=_count_range(r, "moving", d.moving, ge=0, le=LIMITS["layout_obstacles"]),
        speed=_closed_interval(r, "speed", d.speed, gt=0.0),
        crossing_fraction=_closed_interval(r, "crossing_fraction", d.crossing_fraction, ge=0.0, le=1.0),
        crossing_time=_closed_interval(r, "crossing_time", d.crossing_time, ge=0.0),
        moving_radius=_closed_interval(r, "moving_radius", d.moving_radius, gt=0.0),
        believed_radius_scale=r.number("believed_radius_scale", d.believed_radius_scale, gt=0.0),
        believed_radius_noise=r.number("believed_radius_noise", d.believed_radius_noise, ge=0.0),
        max_tries=r.integer("max_tries", d.max_tries, ge=1, le=LIMITS["max_tries"]),
    )
    r.finish()
    if cfg.count[1] + cfg.moving[1] == 0:
        raise r.fail("count", "a layout needs at least one obstacle (count or moving high > 0)")
    return cfg


def _parse_task(r: _Reader) -> Task:
    kind = r.string("kind", choices=TASK_KINDS)
    if kind == "tracking":
        points = r.raw("waypoints")
        if not isinstance(points, list) or len(points) < 2:
            raise r.fail("waypoints", "must be a list of at least two [x, y] points")
        waypoints = []
        for i, point in enumerate(points):
            if (not isinstance(point, list) or len(point) != 2
                    or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in point)):
                raise r.fail(f"waypoints[{i}]", f"must be an [x, y] pair of numbers, got {point!r}")
            waypoints.append((float(point[0]), float(point[1])))
        if any(math.dist(a, b) == 0.0 for a, b in zip(waypoints, waypoints[1:])):
            raise r.fail("waypoints", "consecutive waypoints must differ")
        speed = r.number("speed", gt=0.0)
        r.finish()
        return Task(kind=kind, waypoints=tuple(waypoints), speed=speed)
    goal = r.vector("goal", 2)
    tol = r.number("goal_tolerance", Task.goal_tolerance, gt=0.0)
    r.finish()
    return Task(kind=kind, goal=(goal[0], goal[1]), goal_tolerance=tol)


def default_deadline_ms(Ts: float) -> float:
    """The controller's time per step when the scenario names none: Ts less the physics' margin."""
    return max(1000.0 * Ts - PHYSICS_MARGIN_MS, 0.5 * 1000.0 * Ts)


def _parse_controller(r: _Reader, Ts: float, fixed: int, layout: LayoutConfig | None) -> ControllerConfig:
    """Defaults: one obstacle slot per obstacle there can be, theta per obstacle of a fixed layout
    and shared by all the obstacles of a generated one."""
    d = ControllerConfig()
    slots = fixed + (layout.count[1] + layout.moving[1] if layout is not None else 0)
    sharing = "per_obstacle" if layout is None else "shared"
    c = ControllerConfig(
        horizon=r.integer("horizon", d.horizon, ge=2, le=LIMITS["horizon"]),
        gamma=r.number("gamma", d.gamma, gt=0.0, le=1.0),
        backoff=r.string("backoff", d.backoff, choices=BACKOFF_KINDS),
        variance=r.string("variance", d.variance, choices=VARIANCES),
        calibration=r.string("calibration", d.calibration),
        kappa=r.vector("kappa", None, d.kappa, gt=0.0, le=1.0),
        slack_penalty=r.number("slack_penalty", d.slack_penalty, gt=0.0),
        Q=r.vector("Q", 3, d.Q, ge=0.0),
        R=r.vector("R", 2, d.R, gt=0.0),
        P=r.vector("P", 3, d.P, ge=0.0),
        lqr_Q=r.vector("lqr_Q", 3, d.lqr_Q, gt=0.0),
        lqr_R=r.vector("lqr_R", 2, d.lqr_R, gt=0.0),
        lqr_speed=r.number("lqr_speed", d.lqr_speed, gt=0.0),
        sigma_hat=r.vector("sigma_hat", 3, d.sigma_hat, ge=0.0),
        noise_speed_floor=r.number("noise_speed_floor", d.noise_speed_floor, ge=0.0, le=1.0),
        max_obstacles=r.integer("max_obstacles", min(slots, LIMITS["max_obstacles"]), ge=0,
                                le=LIMITS["max_obstacles"]),
        theta_sharing=r.string("theta_sharing", sharing, choices=THETA_SHARING),
        deadline_ms=r.number("deadline_ms", default_deadline_ms(Ts), gt=0.0, le=1000.0 * Ts),
        budget=r.string("budget", d.budget, choices=BUDGETS),
        fatrop_max_iter=r.integer("fatrop_max_iter", d.fatrop_max_iter, ge=1, le=LIMITS["max_iter"]),
        ipopt_max_iter=r.integer("ipopt_max_iter", d.ipopt_max_iter, ge=1, le=LIMITS["max_iter"]),
        net_ms=r.number("net_ms", d.net_ms, gt=0.0, le=LIMITS["net_ms"]),
        radii=r.string("radii", d.radii, choices=RADII),
    )
    if not c.kappa:
        raise r.fail("kappa", "needs at least one coefficient (p >= 1 in eq. 8)")
    if len(c.kappa) > LIMITS["kappa"]:
        raise r.fail("kappa", f"has {len(c.kappa)} coefficients; at most {LIMITS['kappa']} (eq. 8)")
    if c.theta_sharing == "per_obstacle" and (layout is not None or c.max_obstacles != fixed):
        raise r.fail("theta_sharing", "per_obstacle needs a fixed layout ([[obstacles]], no [layout]) and "
                                      f"max_obstacles equal to its {fixed} obstacles; use \"shared\"")
    if c.max_obstacles == 0 and (fixed or layout is not None):
        raise r.fail("max_obstacles", "must be >= 1 when there are obstacles")
    r.finish()
    return c


RARE_EPS = 0.1            # below this eps, contacts are rare enough to need a larger batch
DERIVED_GUARD_RISK = 0.01  # a tracking learner's bound on the estimated episode contact risk


def derived_learning(task: Task, obstacles: tuple[Obstacle, ...], layout: LayoutConfig | None,
                     epsilon: float) -> LearningConfig:
    """The learner's settings where a scenario file says nothing: those tuned on the shipped
    scenarios of the same task, in the scale of this scenario's obstacles and eps.

    Tracking (``tracking``, ``sidewalk``): the tracking error dominates the RL cost and contacts
    last many steps, so Monte Carlo advantage targets (``critic_lambda = 1``), wide exploration of
    the heading rate, 6 episodes a step. Goal tasks (``path_planning``, the forests, ``crossing``):
    rare grazes are invisible to a small batch unless the RL cost sees the clearance, so a
    proximity term with a margin of 15% of the obstacles' median radius (0.05 m on the shipped
    ones), a low tracking weight, 4 episodes a step. Tracking has no such term (a reference that
    passes an obstacle closely is tracked best at the smallest gap), so its learner sees rare
    contacts through the guard instead: while no episode of the batch fails, no step whose
    estimated contact risk exceeds 1% and the current theta's (``guard_risk``,
    learning/optimiser.py: contact_risk). Both: 30 RL steps at a learning rate of 0.05.
    Where eps < RARE_EPS the batch grows as RARE_EPS / eps (rarer violations need more episodes
    to be seen at all), up to DERIVED_BATCH_MAX episodes."""
    d = LearningConfig()
    radii = [o.radius for o in obstacles] or ([sum(layout.radius) / 2] if layout is not None else [0.3])
    radius = sorted(radii)[len(radii) // 2]
    batch = 6 if task.kind == "tracking" else 4
    batch = min(int(math.ceil(batch * max(1.0, RARE_EPS / epsilon))), DERIVED_BATCH_MAX)
    common = dict(rl_steps=30, episodes_per_step=batch, learning_rate=0.05, discount=0.97, exploration_decay=0.97,
                  input_weight=0.01, collision_penalty=50.0, violation_penalty=50.0)
    if task.kind == "tracking":
        return dataclasses.replace(d, **common, tracking_weight=1.0, exploration_std=(0.05, 0.3), critic_lambda=1.0,
                                   guard_risk=DERIVED_GUARD_RISK)
    return dataclasses.replace(d, **common, tracking_weight=0.1, exploration_std=(0.05, 0.15),
                   proximity_margin=round(0.15 * radius, 3), proximity_penalty=200.0)


def _parse_learning(r: _Reader, d: LearningConfig | None = None) -> LearningConfig:
    """The [learning] table; a key it does not name takes ``d`` (default :class:`LearningConfig`)."""
    d = LearningConfig() if d is None else d
    learn = r.raw("learn", list(d.learn))
    if not isinstance(learn, list) or not learn or not all(isinstance(s, str) for s in learn):
        raise r.fail("learn", f"must be a non-empty list of parameter groups, got {learn!r}")
    cfg = LearningConfig(
        rl_steps=r.integer("rl_steps", d.rl_steps, ge=0, le=LIMITS["rl_steps"]),
        episodes_per_step=r.integer("episodes_per_step", d.episodes_per_step, ge=1, le=LIMITS["episodes_per_step"]),
        learning_rate=r.number("learning_rate", d.learning_rate, gt=0.0),
        discount=r.number("discount", d.discount, gt=0.0, le=1.0),
        exploration_std=r.vector("exploration_std", 2, d.exploration_std, ge=0.0),
        exploration_decay=r.number("exploration_decay", d.exploration_decay, gt=0.0, le=1.0),
        tracking_weight=r.number("tracking_weight", d.tracking_weight, ge=0.0),
        input_weight=r.number("input_weight", d.input_weight, ge=0.0),
        collision_penalty=r.number("collision_penalty", d.collision_penalty, ge=0.0),
        violation_penalty=r.number("violation_penalty", d.violation_penalty, ge=0.0),
        proximity_margin=r.number("proximity_margin", d.proximity_margin, ge=0.0),
        proximity_penalty=r.number("proximity_penalty", d.proximity_penalty, ge=0.0),
        critic_ridge=r.number("critic_ridge", d.critic_ridge, ge=0.0),
        critic_lambda=r.number("critic_lambda", d.critic_lambda, ge=0.0, le=1.0),
        guard_failures=r.boolean("guard_failures", d.guard_failures),
        guard_risk=r.number("guard_risk", d.guard_risk, ge=0.0, le=1.0),
        gradient=r.string("gradient", d.gradient, choices=GRADIENTS),
        spsa_directions=r.integer("spsa_directions", d.spsa_directions, ge=1, le=LIMITS["spsa_directions"]),
        spsa_size=r.number("spsa_size", d.spsa_size, gt=0.0, le=1.0),
        learn=tuple(learn),
    )
    r.finish()
    return cfg


def parse(data: Mapping[str, Any], source: str = "<memory>") -> Scenario:
    """Validate a scenario given as nested dicts (a parsed TOML document)."""
    top = _Reader(data, "", source)
    name = top.string("name")
    description = top.string("description", "")
    tags = top.raw("tags", [])
    if not isinstance(tags, list) or not all(isinstance(t, str) and t.isidentifier() for t in tags):
        raise top.fail("tags", f"must be a list of words, e.g. [\"paper\"], got {tags!r}")
    Ts = top.number("Ts", gt=0.0, le=1.0)
    episode_steps = top.integer("episode_steps", ge=1, le=LIMITS["episode_steps"])
    x0 = top.vector("x0", 3)
    epsilon = top.number("epsilon", gt=0.0, lt=1.0)
    task = _parse_task(top.sub("task", required=True))

    obstacles_raw = top.raw("obstacles", [])
    if not isinstance(obstacles_raw, list):
        raise top.fail("obstacles", "must be an array of tables ([[obstacles]])")
    obstacles = tuple(_parse_obstacle(_Reader(o, f"obstacles[{i}]", source)) for i, o in enumerate(obstacles_raw))

    robot = top.sub("robot")
    robot_radius = robot.number("radius", None, gt=0.0) if robot.has("radius") else None
    robot.finish()

    nr = top.sub("noise")
    noise = Noise(sigma1=nr.number("sigma1", Noise.sigma1, ge=0.0), sigma2=nr.number("sigma2", Noise.sigma2, ge=0.0),
                  enabled=nr.boolean("enabled", Noise.enabled))
    nr.finish()
    pr = top.sub("physics")
    physics = Physics(friction=pr.number("friction", Physics.friction, gt=0.0),
                      timestep=pr.number("timestep", Physics.timestep, gt=0.0, le=0.01),
                      wheel_accel=pr.number("wheel_accel", Physics.wheel_accel, gt=0.0))
    pr.finish()
    if abs(Ts / physics.timestep - round(Ts / physics.timestep)) > 1e-9:
        raise top.fail("Ts", f"must be a whole multiple of physics.timestep ({physics.timestep:g}), got {Ts:g}")
    if round(Ts / physics.timestep) > LIMITS["substeps"]:
        raise pr.fail("timestep", f"gives {round(Ts / physics.timestep)} physics steps per control step (Ts "
                                  f"{Ts:g} s); at most {LIMITS['substeps']}: use a timestep >= "
                                  f"{Ts / LIMITS['substeps']:g} s")
    ir = top.sub("inputs")
    inputs = InputBounds(v=ir.interval("v", list(InputBounds.v)), omega=ir.interval("omega", list(InputBounds.omega)))
    ir.finish()
    layout = _parse_layout(top.sub("layout")) if top.has("layout") else None
    controller = _parse_controller(top.sub("controller"), Ts, len(obstacles), layout)
    learning = _parse_learning(top.sub("learning"), derived_learning(task, obstacles, layout, epsilon))
    br = top.sub("baselines")
    baselines = BaselinesConfig(cbf_gamma=br.number("cbf_gamma", controller.kappa[0], gt=0.0, le=1.0),
                                qp_gamma=br.number("qp_gamma", controller.kappa[0], gt=0.0, le=1.0))
    br.finish()
    top.finish()

    scenario = Scenario(name=name, description=description, tags=tuple(tags), Ts=Ts, episode_steps=episode_steps,
                        x0=(x0[0], x0[1], x0[2]), epsilon=epsilon, task=task, obstacles=obstacles,
                        robot_radius=robot_radius, layout=layout, noise=noise, physics=physics, inputs=inputs,
                        controller=controller, baselines=baselines, learning=learning, source=source)
    check_geometry(scenario, footprint=robot_radius or 0.0)
    return scenario


def check_geometry(scenario: Scenario, footprint: float, obstacles: tuple[Obstacle, ...] | None = None) -> None:
    """Reject a start pose inside (or touching) an obstacle (default: the fixed ones), given the
    robot's footprint radius."""
    for i, obs in enumerate(scenario.obstacles if obstacles is None else obstacles):
        gap = math.dist(scenario.x0[:2], obs.center) - obs.radius - footprint
        if gap <= 0.0:
            raise ScenarioError(f"{scenario.source}: x0: the start pose is inside obstacles[{i}] "
                                f"(centre {list(obs.center)}, radius {obs.radius:g} + robot {footprint:g})")


def scenario_dir() -> Traversable:
    """The scenarios shipped with the package (the checkout's ``scenarios/``, see pyproject.toml)."""
    return resources.files("scbf_mujoco.scenarios")


def available() -> list[str]:
    """Names of the scenarios shipped in ``scenarios/``."""
    return sorted(p.name.removesuffix(".toml") for p in scenario_dir().iterdir() if p.name.endswith(".toml"))


def suite(name_or_path: str | Path) -> list[str]:
    """The scenario files of a suite folder, sorted: a folder shipped in ``scenarios/`` by name
    (``heldout``: the learner's held-out suite) or a folder of the user's; [] when it is neither."""
    shipped = scenario_dir() / str(name_or_path)
    folder = shipped if shipped.is_dir() else Path(name_or_path)
    if not folder.is_dir():
        return []
    return sorted(str(p) for p in folder.iterdir() if p.name.endswith(".toml"))


def group(tag: str) -> list[str]:
    """The shipped scenarios tagged ``tag`` (``tags = [...]`` in their files), e.g. "paper"."""
    return [name for name in available() if tag in load(name).tags]


def resolve(name_or_path: str | Path) -> Path | Traversable:
    """A scenario name from ``scenarios/`` or a path to a file of the user's."""
    text = str(name_or_path)
    path = Path(text)
    if path.suffix == ".toml" or path.parent != Path(".") or path.exists():
        if not path.is_file():
            raise ScenarioError(f"{text}: no such scenario file")
        return path
    candidate = scenario_dir() / f"{text}.toml"
    if not candidate.is_file():
        raise ScenarioError(f"unknown scenario {text!r}: choose one of {', '.join(available())} "
                            "or give the path to a .toml file")
    return candidate


def load(name_or_path: str | Path | Scenario) -> Scenario:
    """Load and validate a scenario by name (``tracking``) or by path."""
    if isinstance(name_or_path, Scenario):
        return name_or_path
    path = resolve(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read: {err}") from None
    return parse(data, source=str(path))


# --------------------------------------------------------------------------- writing


def to_dict(scenario: Scenario) -> dict[str, Any]:
    """The scenario as nested plain data, in the layout of a scenario file."""
    d = dataclasses.asdict(scenario)
    d.pop("source")
    robot_radius = d.pop("robot_radius")
    d["robot"] = {} if robot_radius is None else {"radius": robot_radius}
    if d["layout"] is None:
        d.pop("layout")
    task = d["task"]
    if task["kind"] == "tracking":
        d["task"] = {"kind": "tracking", "waypoints": task["waypoints"], "speed": task["speed"]}
    else:
        d["task"] = {"kind": "goal", "goal": task["goal"], "goal_tolerance": task["goal_tolerance"]}
    return _plain(d)


# what a scenario file may change without changing a number
UNSCORED_KEYS = ("description", "tags")


def differences(theirs: Scenario, mine: Scenario) -> list[tuple[str, Any, Any]]:
    """The keys (dotted, as in a scenario file) in which two scenarios differ, with both values:
    what makes results of one not results of the other (:data:`UNSCORED_KEYS` left out)."""
    def flat(data: dict, prefix: str = "") -> dict:
        out = {}
        for key, value in data.items():
            if isinstance(value, dict):
                out.update(flat(value, f"{prefix}{key}."))
            elif f"{prefix}{key}" not in UNSCORED_KEYS:
                out[f"{prefix}{key}"] = value
        return out

    a, b = flat(to_dict(theirs)), flat(to_dict(mine))
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def describe_differences(found: list[tuple[str, Any, Any]], shown: int = 4) -> str:
    """``key X there, Y here; ...`` for the first ``shown`` of :func:`differences`."""
    text = "; ".join(f"{k} {there} there, {here} here" for k, there, here in found[:shown])
    return text + (f" and {len(found) - shown} more" if len(found) > shown else "")


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def dumps_toml(data: Mapping[str, Any]) -> str:
    """Nested plain data (tables, arrays of tables, scalars, lists) as TOML (tomli-w)."""
    import tomli_w

    return tomli_w.dumps(data)


def to_toml(scenario: Scenario) -> str:
    """The scenario as a scenario file that :func:`load` reads back to an equal scenario."""
    return dumps_toml(to_dict(scenario))
