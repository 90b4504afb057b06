"""The real environment: a MuJoCo differential-drive robot among cylinder obstacles.

Action ``u = [v, omega]`` (m/s, rad/s), observation the measured pose
``[x, y, psi]`` (psi wrapped to [-pi, pi)). Nothing else is observed: the
controller sees the pose, the learner sees the safety signals in ``info``
(:class:`StepInfo`). The reward is ``-info["unsafe"]``: -1 for a step in contact
with or inside an obstacle, 0 otherwise. The task's RL stage cost L (27), which the
learner minimises, is computed from ``info`` by :mod:`scbf_mujoco.problem.rl_cost`.

Disturbances, eq. (36)-(37). At each control step (Ts, physics sub-stepped) the
env draws ``d1 ~ N(0, sigma1^2)`` and ``d2 ~ N(0, sigma2^2)`` from its seeded
``np_random``. The input actually applied is ``u + Gamma1`` with
``Gamma1 = v [d1, d2]``. The paper then adds ``Gamma2 = Ts v [0, 0, d2]`` to the
heading after the step; here it is realised as an extra yaw rate
``Gamma2 / Ts = v d2`` held over the step, so the commanded wheel speeds carry
``v_a = v (1 + d1)`` and ``omega_a = omega + 2 v d2`` and the heading moves by
``2 Ts v d2`` beyond the command (to first order), through the wheels, the
contacts and the robot's inertia rather than by teleporting the pose. The wheel
speeds follow from differential-drive inverse kinematics with the wheel radius
and track width read from the model; the velocity servos' torque limits and the
wheel/floor friction (slip) decide what the robot really does.

Obstacles. A scenario with fixed ``[[obstacles]]`` keeps one world. One with a ``[layout]``
gets the layout of the episode's seed at every ``reset(seed=...)``
(:func:`scbf_mujoco.problem.layouts.episode_obstacles`): the world is compiled again from MjSpec
(a few milliseconds, see the README), and the renderer follows. A moving obstacle is a
mocap body set at every physics step to ``center + velocity t``. ``info["obstacles"]`` (reset
and step) is what the controller is told of them at that time, rows ``[cx, cy, vx, vy,
believed radius]`` (the true radius when the scenario's ``controller.radii`` is "true": the
benchmark's oracle); ``env.obstacles`` the true ones of the episode.
"""

from __future__ import annotations

import time
from typing import Any, TypedDict

import gymnasium as gym
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from ..problem.layouts import episode_obstacles, perceived_obstacles
from ..problem.reference import reference
from ..problem.scenario import Obstacle, Scenario, load, parse, to_dict
from .geometry import quat_of_yaw, wrap_angle, yaw_of
from .render import Overlay, SceneRenderer
from .world import World, build_world


def obstacle_arrays(obstacles: tuple[Obstacle, ...], footprint: float, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Centres at time t (n, 2) and true safety radii r_i + r_robot (n,) of obstacles."""
    centers = np.array([o.center_at(t) for o in obstacles], dtype=float).reshape(-1, 2)
    radii = np.array([o.radius for o in obstacles], dtype=float) + footprint
    return centers, radii



def true_safety(position: np.ndarray, centers: np.ndarray, safe_radii: np.ndarray) -> np.ndarray:
    """h_true^i = ||p - c_i||^2 - (r_i + r_robot)^2 for every obstacle (the real CBFs)."""
    return np.sum((position[None, :2] - centers) ** 2, axis=1) - safe_radii ** 2


def with_overrides(scenario: Scenario, noise: bool | None = None, friction: float | None = None,
                   episode_steps: int | None = None) -> Scenario:
    """The scenario with the env's keyword overrides, validated like a scenario file
    (``friction=-1.0`` raises :class:`~scbf_mujoco.problem.scenario.ScenarioError` naming the field)."""
    if noise is None and friction is None and episode_steps is None:
        return scenario
    data = to_dict(scenario)
    if noise is not None:
        data["noise"]["enabled"] = noise
    if friction is not None:
        data["physics"]["friction"] = friction
    if episode_steps is not None:
        data["episode_steps"] = episode_steps
    return parse(data, source=f"{scenario.source} (with env overrides)")


class StepInfo(TypedDict):
    """``info`` of :meth:`ScbfEnv.step`."""

    t: float                    # s, after the step
    unsafe: float               # 1.0 when the robot touched or entered an obstacle during the step
    collision: bool             # a robot-obstacle contact in MuJoCo's contact list
    h_true: np.ndarray          # the real CBFs ||p - c_i||^2 - (r_i + r_robot)^2, per obstacle
    obstacles: np.ndarray       # what the controller is told: [cx, cy, vx, vy, believed radius] at t
    min_clearance: float        # m, smallest gap over the step's physics sub-steps
    disturbance: np.ndarray     # [d1, d2] drawn, eq. (37)
    applied_input: np.ndarray   # [v_a, omega_a] commanded to the wheels
    x_ref: np.ndarray           # the reference pose at t


class ScbfEnv(gym.Env):
    """Gymnasium env of a scenario; ``render_mode="rgb_array"`` gives a top-down view.

    Args:
        scenario: a scenario name, path or :class:`~scbf_mujoco.problem.scenario.Scenario`.
        render_mode: None or "rgb_array".
        width, height: frame size of :meth:`render`.
        noise, friction, episode_steps: overrides of the scenario's settings, validated
            like the scenario file.

    ``step`` returns (pose, reward = -unsafe, terminated = False, truncated at the
    scenario's episode length, :class:`StepInfo`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenario: str | Scenario = "tracking", render_mode: str | None = None,
                 noise: bool | None = None, friction: float | None = None, episode_steps: int | None = None,
                 width: int = 480, height: int = 360):
        for name, size in (("width", width), ("height", height)):
            if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 16 <= size <= 8192:
                raise ValueError(f"{name} must be an integer number of pixels in 16..8192, got {size!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.scenario = with_overrides(load(scenario), noise=noise, friction=friction, episode_steps=episode_steps)
        self.render_mode = render_mode
        self._radii = self.scenario.controller.radii
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.scenario.Ts}
        self._renderer: SceneRenderer | None = None
        self._use_world(build_world(self.scenario))
        self.layout_seed: int | None = None     # the seed of the current generated layout
        self.rebuild_ms: list[float] = []       # MjSpec recompiles of generated layouts
        self.footprint = self.world.geometry.footprint_radius
        self._wheel_step = (self.scenario.physics.wheel_accel * self.model.opt.timestep
                            / self.world.geometry.wheel_radius)
        low, high = self.scenario.inputs.low, self.scenario.inputs.high
        self.action_space = gym.spaces.Box(np.array(low), np.array(high), dtype=np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self._width, self._height = width, height
        self.overlay: Overlay = Overlay()
        self.step_count = 0

    def _use_world(self, world: World) -> None:
        """Switch to a compiled world (a new layout); the renderer is rebuilt at the next frame."""
        self.world = world
        self.model = world.model
        self.data = mujoco.MjData(self.model)
        footprint = world.geometry.footprint_radius
        self._obstacle_circles = np.array([(o.center[0], o.center[1], o.velocity[0], o.velocity[1],
                                            o.radius + footprint) for o in world.obstacles]).reshape(-1, 5)
        self._moving = [(m, o) for m, o in zip(world.mocap_ids, world.obstacles) if m >= 0]
        self._actuator_ids = tuple(int(a) for a in world.actuators)
        self._root = world.root_qpos
        # The physics sub-steps of a control step run in C (mujoco.rollout, on this thread): the
        # same mj_step calls as a Python loop, the same numbers to the last bit (tested), without
        # 50 rounds of Python per control step.
        self._state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
        self._control_spec = mujoco.mjtState.mjSTATE_CTRL.value | (
            mujoco.mjtState.mjSTATE_MOCAP_POS.value if self._moving else 0)
        n_state = mujoco.mj_stateSize(self.model, self._state_spec)
        n_control = mujoco.mj_stateSize(self.model, self._control_spec)
        self.substeps = int(round(self.scenario.Ts / self.model.opt.timestep))
        self._state0 = np.empty((1, n_state))
        self._controls = np.empty((1, self.substeps, n_control))
        self._states = np.empty((1, self.substeps, n_state))
        self._sensed = np.empty((1, self.substeps, self.model.nsensordata))
        if not hasattr(self, "_rollout"):
            self._rollout = mj_rollout.Rollout(nthread=0)
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        """The true obstacles of the current episode (centres at t = 0)."""
        return self.world.obstacles

    # ------------------------------------------------------------------ state
    def pose(self) -> np.ndarray:
        """Measured pose [x, y, psi] of the chassis."""
        q = self.data.qpos[self.world.root_qpos:self.world.root_qpos + 7]
        return np.array([q[0], q[1], wrap_angle(yaw_of(q[3:7]))])

    @property
    def time(self) -> float:
        return self.step_count * self.scenario.Ts

    def touching(self, sensed: np.ndarray) -> np.ndarray:
        """Per physics sub-step (rows of sensor data): whether a robot geom penetrates an obstacle
        geom, i.e. MuJoCo found a contact between them at a distance <= 0 (each obstacle's contact
        sensor gives the contacts found and the smallest distance among them)."""
        adr = self.world.contact_sensors
        if adr.size == 0:
            return np.zeros(len(sensed), dtype=bool)
        return np.any((sensed[:, adr] > 0) & (sensed[:, adr + 1] <= 0.0), axis=1)

    def clearance(self, states: np.ndarray) -> np.ndarray:
        """Per physics sub-step (rows of full physics states): the smallest gap (m) between the
        robot's footprint and any obstacle at that pose and time (inf without obstacles)."""
        t = states[:, 0]                                   # mjSTATE_TIME, then mjSTATE_QPOS
        x, y = states[:, 1 + self._root], states[:, 2 + self._root]
        gap = np.full(len(states), np.inf)
        for cx, cy, vx, vy, r in self._obstacle_circles.tolist():
            dx, dy = x - cx - vx * t, y - cy - vy * t
            gap = np.minimum(gap, np.sqrt(dx * dx + dy * dy) - r)
        return gap

    def _place_moving(self) -> None:
        """Mocap obstacles to their positions at the current physics time."""
        t = self.data.time
        for m, o in self._moving:
            self.data.mocap_pos[m, :2] = o.center_at(t)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A new episode: noise stream (and, for a generated layout, the obstacles) from ``seed``;
        ``options={"x0": [x, y, psi]}`` moves the start. ``info``: ``t``, ``obstacles``
        (as :class:`StepInfo`) and ``layout_seed``."""
        super().reset(seed=seed)
        if self.scenario.layout is not None and (seed is not None or self.layout_seed is None):
            started = time.perf_counter()
            self._use_world(build_world(self.scenario, obstacles=episode_obstacles(self.scenario, seed)))
            self.rebuild_ms.append(1000 * (time.perf_counter() - started))
            self.layout_seed = seed
        mujoco.mj_resetData(self.model, self.data)
        if options and "x0" in options:
            x, y, psi = np.asarray(options["x0"], dtype=float)
            q = self.data.qpos[self.world.root_qpos:self.world.root_qpos + 7]
            q[:2] = x, y
            q[3:7] = quat_of_yaw(psi)
        self._place_moving()
        mujoco.mj_forward(self.model, self.data)
        self.step_count = 0
        self.overlay = Overlay()
        return self.pose(), {"t": 0.0, "obstacles": perceived_obstacles(self.obstacles, 0.0, self._radii),
                             "layout_seed": self.layout_seed}

    def wheel_speeds(self, v: float, omega: float) -> np.ndarray:
        """Differential-drive inverse kinematics: (v, omega) -> (left, right) wheel rad/s."""
        g = self.world.geometry
        half = g.track_width / 2
        return np.array([v - omega * half, v + omega * half]) / g.wheel_radius

    def substep_controls(self, target: np.ndarray) -> np.ndarray:
        """What is set before each physics sub-step of one control step, rows in the layout of
        ``mjSTATE_CTRL`` (and ``mjSTATE_MOCAP_POS`` with moving obstacles).

        The motor driver moves both wheel-speed set points toward the target together, at most
        ``physics.wheel_accel`` (m/s^2 at the rim) per wheel and sub-step, scaling both by the
        same fraction so the ratio of the wheels, i.e. the curvature, is kept while the tyres keep
        their grip. A moving obstacle's mocap body is placed where it is at the sub-step's start."""
        left, right = self._actuator_ids
        controls = self._controls[0]
        controls[:, :self.model.nu] = self.data.ctrl
        now_left, now_right = float(self.data.ctrl[left]), float(self.data.ctrl[right])
        target_left, target_right = float(target[0]), float(target[1])
        for row in controls:
            delta_left, delta_right = target_left - now_left, target_right - now_right
            largest = max(abs(delta_left), abs(delta_right))
            if largest > self._wheel_step:
                scale = self._wheel_step / largest
                delta_left, delta_right = delta_left * scale, delta_right * scale
            now_left, now_right = now_left + delta_left, now_right + delta_right
            row[left], row[right] = now_left, now_right
        if self._moving:
            mocap = self.data.mocap_pos.copy()
            t, dt = self.data.time, self.model.opt.timestep
            for row in controls:
                for m, o in self._moving:
                    mocap[m, :2] = o.center_at(t)
                row[self.model.nu:] = mocap.ravel()
                t = t + dt                                 # as mj_step advances data.time
        return controls

    def _substeps(self, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run one control step's physics sub-steps; the state after each, and its sensor data."""
        self.substep_controls(target)
        mujoco.mj_getState(self.model, self.data, self._state0[0], self._state_spec)
        # the solver's warm start is not part of the state: handed over so that the sub-steps go
        # on exactly as one mj_step after another would
        self._rollout.rollout([self.model], [self.data], self._state0, self._controls,
                              control_spec=self._control_spec, skip_checks=True, nstep=self.substeps,
                              initial_warmstart=self.data.qacc_warmstart[None].copy(),
                              state=self._states, sensordata=self._sensed)
        return self._states[0], self._sensed[0]

    def step(self, action):
        """Apply ``action = [v, omega]`` for one control period Ts.

        A finite action outside the action space is clipped to it (the motors' limits);
        a non-finite one raises ValueError (MuJoCo would reset its state and go on), and so
        does one of another shape than (2,)."""
        try:
            u = np.asarray(action, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"action must be two numbers [v, omega], got {action!r}") from None
        if u.shape not in ((2,), (2, 1), (1, 2)):
            raise ValueError(f"action must have shape (2,) = [v, omega], got shape {u.shape}")
        u = u.reshape(2)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"action must be finite, got [v, omega] = {u.tolist()}")
        u = np.clip(u, self.action_space.low, self.action_space.high)
        v, omega = u
        noise = self.scenario.noise
        if noise.enabled:
            d1 = self.np_random.normal(0.0, noise.sigma1)
            d2 = self.np_random.normal(0.0, noise.sigma2)
        else:
            d1 = d2 = 0.0
        gamma1 = v * np.array([d1, d2])                    # eq. (37)
        gamma2_rate = v * d2                               # Gamma2 / Ts, eq. (37)
        applied = np.array([v + gamma1[0], omega + gamma1[1] + gamma2_rate])
        target = self.wheel_speeds(*applied)

        states, sensed = self._substeps(target)
        collision = bool(np.any(self.touching(sensed)))
        min_gap = float(np.min(self.clearance(states)))
        self.step_count += 1

        pose = self.pose()
        if self._moving:
            self._place_moving()
            mujoco.mj_kinematics(self.model, self.data)    # the frame shows them where they are now
        centers, safe_radii = obstacle_arrays(self.obstacles, self.footprint, self.time)
        h_true = true_safety(pose, centers, safe_radii)
        unsafe = collision or min_gap <= 0.0
        info: StepInfo = {
            "t": self.time,
            "unsafe": 1.0 if unsafe else 0.0,
            "collision": collision,
            "h_true": h_true,
            "obstacles": perceived_obstacles(self.obstacles, self.time, self._radii),
            "min_clearance": float(min_gap),
            "disturbance": np.array([d1, d2]),
            "applied_input": applied,
            "x_ref": reference(self.scenario, np.array([self.time]))[0][0],
        }
        truncated = self.step_count >= self.scenario.episode_steps
        reward = -info["unsafe"]
        return pose, reward, False, truncated, info

    # ------------------------------------------------------------------ rendering
    def set_overlay(self, overlay: Overlay) -> None:
        """Controller-provided drawings (believed circles, predicted path) for the next frames."""
        self.overlay = overlay

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = SceneRenderer(self.world, self.scenario, self._width, self._height)
        return self._renderer.frame(self.data, self.overlay)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
