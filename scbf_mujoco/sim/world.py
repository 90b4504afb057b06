"""Build the MuJoCo world of a scenario: the robot of ``models/diffdrive.xml`` (shipped as
``scbf_mujoco.models``) plus an episode's cylinder obstacles, friction and time step (via MjSpec).

A static obstacle is a world geom; a moving one a geom of a mocap body, which the env moves
along its constant velocity at every physics step (contacts follow it). Each obstacle has a
contact sensor against the robot (the chassis' subtree): how many contacts MuJoCo found between
them and the smallest distance among those, read at every physics step without leaving C (the
env's sub-steps run in ``mujoco.rollout``); sensors do not change the dynamics."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from ..problem.scenario import Obstacle, Scenario, ScenarioError, check_geometry
from .geometry import quat_of_yaw

ROBOT_MODEL = "diffdrive.xml"
OBSTACLE_PREFIX = "obstacle_"
WHEEL_NAMES = ("left_wheel", "right_wheel")
# A contact sensor's settings (MJCF: data="found dist" reduce="mindist" num="1"): its data fields
# are bits of intprm[0] (found 1, force 2, torque 4, dist 8, ...), its reduction intprm[1].
CONTACT_FOUND, CONTACT_DIST, CONTACT_REDUCE_MINDIST = 1, 8, 1


@dataclass(frozen=True)
class RobotGeometry:
    """Kinematic constants read from the model (not duplicated in code)."""

    wheel_radius: float
    track_width: float
    footprint_radius: float


@dataclass(frozen=True)
class World:
    """A compiled model and the indices the environment needs."""

    model: mujoco.MjModel
    geometry: RobotGeometry
    root_qpos: int
    chassis_body: int
    actuators: tuple[int, int]
    robot_geoms: np.ndarray
    obstacle_geoms: np.ndarray
    obstacles: tuple[Obstacle, ...]          # of this world, in the order of obstacle_geoms
    mocap_ids: tuple[int, ...]               # per obstacle: its mocap index, -1 for a static one
    contact_sensors: np.ndarray              # per obstacle: sensordata address of (found, min dist)


def _robot_geometry(spec: mujoco.MjSpec) -> RobotGeometry:
    left, right = (spec.body(name) for name in WHEEL_NAMES)
    wheel = spec.geom("left_wheel")
    chassis = spec.geom("chassis")
    return RobotGeometry(wheel_radius=float(wheel.size[0]),
                         track_width=float(np.linalg.norm(np.asarray(left.pos) - np.asarray(right.pos))),
                         footprint_radius=float(chassis.size[0]))


def robot_spec(model_path: str | Path | None = None) -> mujoco.MjSpec:
    """The robot's MjSpec: the packaged model (``models/diffdrive.xml``) or the file at ``model_path``."""
    if model_path is not None:
        return mujoco.MjSpec.from_file(str(model_path))
    return mujoco.MjSpec.from_string((resources.files("scbf_mujoco.models") / ROBOT_MODEL).read_text(encoding="utf-8"))


def robot_geometry(scenario: Scenario, model_path: str | Path | None = None) -> RobotGeometry:
    """The robot's kinematic constants for a scenario (footprint overridden by ``robot.radius``)."""
    geometry = _robot_geometry(robot_spec(model_path))
    if scenario.robot_radius is not None:
        geometry = RobotGeometry(geometry.wheel_radius, geometry.track_width, scenario.robot_radius)
    return geometry


def build_world(scenario: Scenario, model_path: str | Path | None = None,
                obstacles: tuple[Obstacle, ...] | None = None) -> World:
    """Compile the world of a scenario with ``obstacles`` (default: its fixed ones): cylinders with
    real collision geometry, static or mocap-driven."""
    obstacles = scenario.obstacles if obstacles is None else tuple(obstacles)
    spec = robot_spec(model_path)
    spec.option.timestep = scenario.physics.timestep
    if scenario.robot_radius is not None:
        geometry = _robot_geometry(spec)
        needed = geometry.track_width / 2 + spec.geom("left_tyre").size[1]
        if scenario.robot_radius < needed:
            raise ScenarioError(f"{scenario.source}: robot.radius: must enclose the wheels "
                                f"(>= {needed:g} m), got {scenario.robot_radius:g}")
        spec.geom("chassis").size[0] = scenario.robot_radius
    friction = scenario.physics.friction
    for name in WHEEL_NAMES:
        spec.geom(name).friction = [friction, 0.005, 0.0001]
    spec.geom("floor").friction = [friction, 0.005, 0.0001]
    geometry = _robot_geometry(spec)
    check_geometry(scenario, geometry.footprint_radius, obstacles)

    for i, obstacle in enumerate(obstacles):
        position = [obstacle.center[0], obstacle.center[1], obstacle.height / 2]
        if obstacle.moving:
            body = spec.worldbody.add_body()
            body.name = f"{OBSTACLE_PREFIX}body_{i}"
            body.mocap = True
            body.pos = position
            geom = body.add_geom()
        else:
            geom = spec.worldbody.add_geom()
            geom.pos = position
        geom.name = f"{OBSTACLE_PREFIX}{i}"
        geom.type = mujoco.mjtGeom.mjGEOM_CYLINDER
        geom.size = [obstacle.radius, obstacle.height / 2, 0.0]
        geom.rgba = [0.85, 0.45, 0.1, 1.0] if obstacle.moving else [0.85, 0.2, 0.15, 1.0]
        sensor = spec.add_sensor()
        sensor.name = f"{OBSTACLE_PREFIX}contact_{i}"
        sensor.type = mujoco.mjtSensor.mjSENS_CONTACT
        sensor.objtype, sensor.objname = mujoco.mjtObj.mjOBJ_GEOM, geom.name
        sensor.reftype, sensor.refname = mujoco.mjtObj.mjOBJ_XBODY, "chassis"     # the robot's subtree
        sensor.intprm[:3] = [CONTACT_FOUND | CONTACT_DIST, CONTACT_REDUCE_MINDIST, 1]

    model = spec.compile()
    x0, y0, psi0 = scenario.x0
    chassis_body = model.body("chassis").id
    joint = model.joint("root")
    model.qpos0[joint.qposadr[0]:joint.qposadr[0] + 7] = [x0, y0, model.body_pos[chassis_body][2],
                                                          *quat_of_yaw(psi0)]
    robot_bodies = {chassis_body, model.body("left_wheel").id, model.body("right_wheel").id}
    robot_geoms = np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in robot_bodies])
    obstacle_geoms = np.array([model.geom(f"{OBSTACLE_PREFIX}{i}").id for i in range(len(obstacles))], dtype=int)
    mocap_ids = tuple(int(model.body_mocapid[model.geom_bodyid[g]]) for g in obstacle_geoms)
    contact_sensors = np.array([model.sensor(f"{OBSTACLE_PREFIX}contact_{i}").adr[0] for i in range(len(obstacles))],
                               dtype=int)
    return World(model=model, geometry=geometry, root_qpos=int(joint.qposadr[0]),
                 chassis_body=chassis_body,
                 actuators=(model.actuator("left_wheel").id, model.actuator("right_wheel").id),
                 robot_geoms=robot_geoms, obstacle_geoms=obstacle_geoms, obstacles=obstacles, mocap_ids=mocap_ids,
                 contact_sensors=contact_sensors)
