"""The MuJoCo environment against the physics it claims: kinematics, noise, contacts, video."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import scbf_mujoco  # noqa: F401  (registers the ids)
from scbf_mujoco.problem.scenario import load
from scbf_mujoco.reporting.video import video_frame_count, write_video
from scbf_mujoco.sim.env import ScbfEnv
from scbf_mujoco.sim.geometry import wrap_angle

IDS = ["scbf_mujoco/Tracking-v0", "scbf_mujoco/PathPlanning-v0"]


def open_field(**kwargs) -> ScbfEnv:
    """The tracking world without obstacles, for measurements over long drives."""
    sc = load("tracking")
    no_obstacles = sc.replace(obstacles=(), controller=dataclasses.replace(sc.controller, max_obstacles=0))
    return ScbfEnv(no_obstacles, episode_steps=10**6, **kwargs)


def rk4_unicycle(x, u, duration, h=0.001):
    """Independent reference: eq. (35) integrated finely with RK4."""
    def f(s):
        return np.array([u[0] * np.cos(s[2]), u[0] * np.sin(s[2]), u[1]])
    x = np.array(x, float)
    for _ in range(int(round(duration / h))):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.metadata["render_fps"] == pytest.approx(1 / env.unwrapped.scenario.Ts)
    assert env.observation_space.shape == (3,)
    env.close()


@pytest.mark.parametrize("u", [(0.5, 0.5), (0.4, 0.0), (0.3, -0.8), (0.8, 1.2)])
def test_calibration_matches_rk4_unicycle_within_5_percent(u):
    env = open_field(noise=False)
    x0, _ = env.reset(seed=0)
    for _ in range(20):                      # 2 s at Ts = 0.1
        x, *_ = env.step(u)
    predicted = rk4_unicycle(x0, u, 2.0)
    travelled = u[0] * 2.0
    error = np.linalg.norm(x[:2] - predicted[:2]) / travelled
    print(f"u={u}: position error {100 * error:.2f}% of {travelled:.2f} m")
    assert error < 0.05


@pytest.mark.parametrize("u", [(-0.4, 0.0), (-0.3, 0.6)])
def test_a_robot_allowed_to_back_up_drives_backwards_as_the_unicycle_does(u):
    # crossing lets v go down to -0.5 m/s: the differential drive must follow (35) in reverse too
    crossing = load("crossing")
    assert crossing.inputs.v[0] < 0
    env = open_field(noise=False)
    env = ScbfEnv(env.scenario.replace(inputs=crossing.inputs), episode_steps=10**6, noise=False)
    x0, _ = env.reset(seed=0)
    for _ in range(20):
        x, *_ = env.step(u)
    predicted = rk4_unicycle(x0, u, 2.0)
    error = np.linalg.norm(x[:2] - predicted[:2]) / abs(u[0] * 2.0)
    assert x[0] < x0[0] - 0.4, "it did not move backwards"
    assert error < 0.05


def test_noise_statistics_match_paper_model():
    """Eq. (37) realised by the physics: std of forward-velocity and yaw-rate deviations."""
    v = 0.3
    sigma1, sigma2 = 0.3, 0.4
    env = open_field()
    env.reset(seed=7)
    Ts = env.scenario.Ts
    p0 = env.pose()
    dv, dw = [], []
    for k in range(2200):
        p1, *_ = env.step([v, 0.0])
        dpsi = wrap_angle(p1[2] - p0[2])
        heading = p0[2] + dpsi / 2
        if k >= 10:
            dv.append((p1[:2] - p0[:2]) @ [np.cos(heading), np.sin(heading)] / Ts - v)
            dw.append(dpsi / Ts)
        p0 = p1
    ratio_v = np.std(dv) / (sigma1 * v)
    ratio_w = np.std(dw) / (2 * sigma2 * v)  # the same d2 in Gamma1 and Gamma2
    print(f"realised/expected std: forward velocity {ratio_v:.3f}, yaw rate {ratio_w:.3f}")
    assert abs(ratio_v - 1) <= 0.15
    assert abs(ratio_w - 1) <= 0.15
    assert abs(np.mean(dv)) < 0.1 * sigma1 * v * 3


def test_driving_into_an_obstacle_is_a_collision():
    env = ScbfEnv("tracking", noise=False)
    env.reset(seed=0)
    infos = [env.step([0.5, 0.0])[-1] for _ in range(60)]
    hits = [i for i in infos if i["collision"]]
    assert hits, "no contact reported while driving into the obstacle"
    assert all(i["unsafe"] == 1.0 for i in hits)
    assert min(np.min(i["h_true"]) for i in hits) < 0.0
    assert min(i["min_clearance"] for i in hits) <= 0.0
    assert infos[0]["unsafe"] == 0.0 and not infos[0]["collision"]


def _contact_list_touches(env) -> bool:
    """Whether one of MuJoCo's contacts (read as structs: geom1 / geom2 / dist) pairs a robot geom
    with an obstacle geom at a penetration."""
    robot, obstacle = set(env.world.robot_geoms.tolist()), set(env.world.obstacle_geoms.tolist())
    contacts = (env.data.contact[i] for i in range(env.data.ncon))
    return any({c.geom1, c.geom2} & robot and {c.geom1, c.geom2} & obstacle and c.dist <= 0.0 for c in contacts)


def test_the_contact_sensors_are_mujocos_contact_list_read_one_contact_at_a_time():
    """At every physics sub-step of a drive into an obstacle and out of it again, the obstacles'
    contact sensors say the robot touches exactly when MuJoCo's contact list does."""
    import mujoco

    env = ScbfEnv("path_planning", noise=False)
    env.reset(seed=0)
    touching = []
    for v in [0.8] * 30 + [-0.5] * 10:
        for row in env.substep_controls(env.wheel_speeds(v, 0.0)).copy():
            env.data.ctrl[:] = row[:env.model.nu]
            mujoco.mj_step(env.model, env.data)
            touching.append(bool(env.touching(env.data.sensordata[None])[0]))
            assert touching[-1] == _contact_list_touches(env)
    assert any(touching) and not all(touching)


@pytest.mark.parametrize("scenario", ["tracking", "crossing"])      # static obstacles; moving ones
def test_a_step_is_mj_step_after_mj_step_to_the_last_bit(scenario):
    """A control step's sub-steps run in mujoco.rollout: against the plain loop (set the wheel
    set points and the moving obstacles, mj_step, read the contact list and the clearance, 50
    times), the same state, warm start, contact flag and clearance to the last bit, step by step
    through contact and out of it."""
    import math

    import mujoco

    actions = np.random.default_rng(0).uniform([0.0, -1.0], [1.0, 1.0], size=(120, 2))
    env, plain = ScbfEnv(scenario), ScbfEnv(scenario)
    env.reset(seed=3)
    plain.reset(seed=3)
    collisions = 0
    for u in actions:
        info = env.step(u)[-1]
        noise = plain.scenario.noise
        d1, d2 = plain.np_random.normal(0.0, noise.sigma1), plain.np_random.normal(0.0, noise.sigma2)
        controls = plain.substep_controls(plain.wheel_speeds(u[0] + u[0] * d1, u[1] + u[0] * d2 + u[0] * d2)).copy()
        touched, gap = False, math.inf
        for row in controls:
            plain.data.ctrl[:] = row[:plain.model.nu]
            for m, o in plain._moving:
                plain.data.mocap_pos[m, :2] = o.center_at(plain.data.time)
            mujoco.mj_step(plain.model, plain.data)
            touched = touched or _contact_list_touches(plain)
            x, y = plain.data.qpos[plain._root:plain._root + 2].tolist()
            t = plain.data.time
            for cx, cy, vx, vy, r in plain._obstacle_circles.tolist():
                dx, dy = x - cx - vx * t, y - cy - vy * t
                gap = min(gap, math.sqrt(dx * dx + dy * dy) - r)
        for m, o in plain._moving:                          # where the frame shows them after the step
            plain.data.mocap_pos[m, :2] = o.center_at(plain.data.time)
        for field in ("qpos", "qvel", "qacc_warmstart", "ctrl", "mocap_pos"):
            np.testing.assert_array_equal(getattr(env.data, field), getattr(plain.data, field), err_msg=field)
        assert info["collision"] == touched and info["min_clearance"] == gap
        collisions += touched
    assert 0 < collisions < len(actions)


def test_same_seed_same_actions_same_trajectory():
    actions = np.random.default_rng(3).uniform([0.0, -1.0], [1.0, 1.0], size=(40, 2))
    runs = []
    for _ in range(2):
        env = ScbfEnv("path_planning")
        env.reset(seed=11)
        runs.append(np.array([env.step(a)[0] for a in actions]))
    np.testing.assert_array_equal(runs[0], runs[1])
    env = ScbfEnv("path_planning")
    env.reset(seed=12)
    other = np.array([env.step(a)[0] for a in actions])
    assert not np.allclose(other, runs[0])


def test_frame_shows_robot_and_obstacles_and_video_has_expected_frames(tmp_path):
    env = ScbfEnv("tracking", render_mode="rgb_array", width=320, height=240)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    rgb = frame.astype(int)
    red = (rgb[..., 0] - rgb[..., 1] > 70) & (rgb[..., 0] - rgb[..., 2] > 70)
    blue = (rgb[..., 2] - rgb[..., 0] > 70) & (rgb[..., 2] - rgb[..., 1] > 30)
    assert red.sum() > 200, "obstacles not visible"
    assert blue.sum() > 20, "robot not visible"
    frames = [frame] + [env.step([0.4, 0.0]) and env.render() for _ in range(29)]
    path = write_video(tmp_path / "clip.mp4", frames, fps=env.metadata["render_fps"])
    assert path.stat().st_size > 1000
    assert video_frame_count(path) == 30


def test_record_video_wrapper(tmp_path):
    env = gym.make("scbf_mujoco/PathPlanning-v0", render_mode="rgb_array", episode_steps=12, width=160, height=120)
    env = gym.wrappers.RecordVideo(env, str(tmp_path), episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    assert list(tmp_path.glob("*.mp4"))


def test_missing_gl_backend_gives_a_clear_message():
    """With a GL backend that cannot start, rendering fails with one actionable message."""
    import subprocess
    import sys
    code = ("import scbf_mujoco\nfrom scbf_mujoco.sim.env import ScbfEnv\n"
            "from scbf_mujoco.sim.render import RenderError\n"
            "env = ScbfEnv('tracking', render_mode='rgb_array')\nenv.reset(seed=0)\n"
            "try:\n    frame = env.render()\n    print('rendered', frame.shape)\n"
            "except RenderError as err:\n    print('message:', err)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**__import__("os").environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"})
    out = proc.stdout.strip()
    if proc.returncode == 0 and out == "rendered (360, 480, 3)":
        return                           # OSMesa is installed here: then it really renders
    text = out + proc.stderr             # no OSMesa: the message (at import or at render) says what to do
    assert "libosmesa6" in text and "MUJOCO_GL" in text, text
    last = proc.stderr.strip().splitlines()[-1] if proc.returncode else out
    assert "libosmesa6" in last, last


def test_a_python_without_mujoco_is_told_to_install_it_not_to_fix_its_gl():
    import subprocess
    import sys
    code = "import sys\nsys.modules['mujoco'] = None\nimport scbf_mujoco\n"       # as if not installed
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode != 0 and "needs MuJoCo, which is not installed" in last, proc.stderr
    assert "GL backend" not in last
