"""Obstacle layouts as run-time parameters: generated layouts and their rules, the env's worlds
and mocap obstacles (against the physics), padded NLP slots, moving obstacles in the plan, and
the sensitivities there against central finite differences."""

import math

import numpy as np
import pytest

from scbf_mujoco.control.mpc import StochasticCbfMpc, obstacle_slots
from scbf_mujoco.episodes.rollout import run_episode
from scbf_mujoco.problem.layouts import episode_obstacles
from scbf_mujoco.problem.scenario import ScenarioError, load, parse, to_dict, to_toml, tomllib
from scbf_mujoco.sim.env import ScbfEnv

SUITE = ("forest_sparse", "forest_dense", "sidewalk", "crossing")


def with_changes(name: str, **tables) -> "object":
    """A shipped scenario with some tables changed, validated like a file."""
    data = to_dict(load(name))
    for key, value in tables.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return parse(data, source=f"{name} (test)")


def crossing_in_front(velocity=(0.0, 0.4), center=(1.5, -1.2), slots: int = 4):
    """Path planning without its obstacles: one obstacle crosses the way 1.5 m ahead at t = 3 s
    (or, static, stands next to it); shared theta with padded slots."""
    obstacle = {"center": list(center), "radius": 0.3, "believed_radius": 0.3, "height": 0.3,
                "velocity": list(velocity)}
    return with_changes("path_planning", obstacles=[obstacle],
                        controller={"max_obstacles": slots, "theta_sharing": "shared"}, episode_steps=60)


@pytest.mark.parametrize("name", SUITE)
def test_generated_layouts_are_reproducible_and_keep_their_rules(name):
    sc = load(name)
    cfg = sc.layout
    end = sc.task.goal if sc.task.kind == "goal" else sc.task.waypoints[-1]
    seen = set()
    for seed in range(60):
        obstacles = episode_obstacles(sc, seed)
        assert obstacles == episode_obstacles(sc, seed), "one seed, one layout"
        seen.add(obstacles)
        static = [o for o in obstacles if not o.moving]
        moving = [o for o in obstacles if o.moving]
        assert cfg.count[0] <= len(static) <= cfg.count[1]
        assert cfg.moving[0] <= len(moving) <= cfg.moving[1]
        (x_lo, y_lo), (x_hi, y_hi) = cfg.region
        for i, o in enumerate(static):
            assert x_lo <= o.center[0] <= x_hi and y_lo <= o.center[1] <= y_hi
            assert cfg.radius[0] <= o.radius <= cfg.radius[1]
            for p in (sc.x0[:2], end):
                assert math.dist(o.center, p) - o.radius >= cfg.keep_out - 1e-12
            for other in static[:i]:
                assert math.dist(o.center, other.center) - o.radius - other.radius >= cfg.min_gap - 1e-12
            if cfg.reference_offset[1] > 0:              # the straight reference y = 0: blocked but passable
                assert cfg.reference_offset[0] - 1e-9 <= abs(o.center[1]) <= cfg.reference_offset[1] + 1e-9
            if cfg.believed_radius_noise == 0:
                assert o.believed_radius == pytest.approx(cfg.believed_radius_scale * o.radius)
        for o in moving:
            speed = math.hypot(*o.velocity)
            assert cfg.speed[0] - 1e-9 <= speed <= cfg.speed[1] + 1e-9
            t_cross = -o.center[1] / o.velocity[1]          # crosses the start-goal line y = 0 ...
            assert cfg.crossing_time[0] - 1e-9 <= t_cross <= cfg.crossing_time[1] + 1e-9
            x_cross = o.center_at(t_cross)[0] / end[0]      # ... within the given part of the way
            assert cfg.crossing_fraction[0] - 1e-6 <= x_cross <= cfg.crossing_fraction[1] + 1e-6
    assert len(seen) >= 55, "different seeds give different layouts"


def test_sidewalk_beliefs_underestimate_by_the_scale_with_noise():
    sc = load("sidewalk")
    ratios = np.array([o.believed_radius / o.radius for s in range(300) for o in episode_obstacles(sc, s)])
    assert ratios.mean() == pytest.approx(0.8, abs=0.01)
    assert 0.02 < ratios.std() < 0.1            # 2 cm of noise on radii of 0.25-0.35 m


def test_a_layout_that_cannot_be_generated_is_a_clear_error():
    sc = with_changes("forest_sparse", layout={"count": [40, 40]})
    with pytest.raises(ScenarioError, match=r"layout: cannot place static obstacle \d+ in 2000 tries"):
        episode_obstacles(sc, 0)
    with pytest.raises(ValueError, match="needs the episode's seed"):
        episode_obstacles(sc, None)


@pytest.mark.parametrize("change, field, problem", [
    ({"count": [3, 1]}, "layout.count", "low <= high"),
    ({"count": [1.5, 2]}, "layout.count", "two integers"),
    ({"radius": [0.0, 0.3]}, "layout.radius", "> 0"),
    ({"region": [[4, 0], [1, 1]]}, "layout.region", "x_min < x_max"),
    ({"speed": [0.4, 0.2]}, "layout.speed", "low <= high"),
    ({"crossing_fraction": [0.2, 1.5]}, "layout.crossing_fraction", "<= 1"),
    ({"believed_radius_scale": 0}, "layout.believed_radius_scale", "> 0"),
    ({"spacing": 1.0}, "layout.spacing", "unknown key"),
])
def test_layout_fields_are_validated(change, field, problem):
    with pytest.raises(ScenarioError, match=rf"{field}: .*{problem}"):
        with_changes("forest_sparse", layout=change)


def test_theta_sharing_is_validated():
    with pytest.raises(ScenarioError, match="controller.theta_sharing: per_obstacle needs a fixed layout"):
        with_changes("forest_sparse", controller={"theta_sharing": "per_obstacle"})
    with pytest.raises(ScenarioError, match="controller.theta_sharing"):
        with_changes("tracking", controller={"max_obstacles": 4})


@pytest.mark.parametrize("name", SUITE)
def test_suite_scenarios_round_trip_through_toml(name):
    sc = load(name)
    again = parse(tomllib.loads(to_toml(sc)), source=sc.source)
    assert again == sc


def test_env_builds_the_layout_of_each_seed_and_drives_moving_obstacles():
    sc = load("crossing")
    env = ScbfEnv(sc)
    _, info = env.reset(seed=11)
    layout = episode_obstacles(sc, 11)
    assert env.obstacles == layout and info["layout_seed"] == 11
    np.testing.assert_allclose(info["obstacles"][:, :2], [o.center for o in layout])
    np.testing.assert_allclose(info["obstacles"][:, 4], [o.believed_radius for o in layout])
    geoms = env.world.obstacle_geoms
    for k in range(1, 21):
        _, _, _, _, info = env.step(np.zeros(2))
        t = k * sc.Ts
        for o, g in zip(layout, geoms):
            np.testing.assert_allclose(env.data.geom_xpos[g][:2], o.center_at(t), atol=1e-9)   # the physics' geoms
        np.testing.assert_allclose(info["obstacles"][:, :2], [o.center_at(t) for o in layout], atol=1e-12)
    env.reset(seed=12)
    assert env.obstacles != layout
    env.reset(seed=11)
    assert env.obstacles == layout
    assert max(env.rebuild_ms) < 200.0


def test_a_moving_obstacle_that_runs_into_a_standing_robot_is_a_collision():
    # straight at the start pose: surfaces meet at (2 - 0.3 - footprint) / 0.5 s
    sc = with_changes("path_planning", obstacles=[{"center": [0.0, 2.0], "radius": 0.3, "believed_radius": 0.3,
                                                   "height": 0.3, "velocity": [0.0, -0.5]}],
                      controller={"max_obstacles": 1}, noise={"enabled": False}, episode_steps=60)
    env = ScbfEnv(sc)
    env.reset(seed=0)
    contact_time = (2.0 - 0.3 - env.footprint) / 0.5
    first = None
    for k in range(1, 50):
        _, _, _, _, info = env.step(np.zeros(2))
        if info["unsafe"] and first is None:
            first = k * sc.Ts
            assert info["collision"] and info["min_clearance"] <= 0.0
    assert first is not None and abs(first - contact_time) <= 0.15


def test_the_nearest_obstacles_fill_the_slots_and_unused_ones_are_inactive():
    pose = np.array([0.0, 0.0, 0.0])
    rows = np.array([[d, 0.0, 0.0, 0.0, 0.2] for d in (5.0, 1.0, 3.0, 2.0, 8.0, 4.0, 6.0, 7.0)])
    rows[6, 4] = 2.5                                  # far, but large: gap 6 - 2.5 = 3.5
    slots = obstacle_slots(rows, pose, 6)
    chosen = [0, 1, 2, 3, 5, 6]                        # gaps 4.8, 0.8, 2.8, 1.8, 3.8, 3.5 (not 7.8, 6.8)
    np.testing.assert_array_equal(slots[:, :5], rows[chosen])
    assert np.all(slots[:, 5] == 1.0)
    few = obstacle_slots(rows[:2], pose, 6)
    assert list(few[:, 5]) == [1, 1, 0, 0, 0, 0]
    assert np.all(few[2:, 0] == pose[0] + 10.0)


@pytest.fixture(scope="module")
def fixed_and_padded():
    # these tests check solutions, not timing: a deadline that a loaded machine cannot miss
    # and both solved tightly, so that what is compared is the NLP and not the solvers' paths to it
    # (at tolerance 1e-6 they differ by up to 2.4e-5 in omega)
    fixed = StochasticCbfMpc("tracking", tol=1e-10, compiled=False, deadline_ms=5000.0, isolate=False)
    from scbf_mujoco.solverbench import with_slots
    padded = StochasticCbfMpc(with_slots("tracking", 6), tol=1e-10, compiled=False, deadline_ms=5000.0,
                              isolate=False)
    return fixed, padded


def test_padded_slots_plan_as_the_fixed_controller(fixed_and_padded):
    """2 obstacles in 6 slots with shared nominal theta (scale 1, margin 0, the same kappa) is the
    same NLP as the paper's 2-obstacle one wherever no slack is needed."""
    fixed, padded = fixed_and_padded
    assert padded.ocp.n_obs == 6 and padded.ocp.n_slack == 1 and padded.theta_layout.shared
    env = ScbfEnv("tracking")
    pose, _ = env.reset(seed=3)
    compared = 0
    for k in range(40):
        u = fixed.act(pose, k * 0.1)
        u_padded = padded.act(pose, k * 0.1)
        if fixed.last_solution.slacks.max() < 1e-6 and padded.last_solution.slacks.max() < 1e-6:
            np.testing.assert_allclose(u_padded, u, atol=1e-5)
            np.testing.assert_allclose(padded.last_plan, fixed.last_plan, atol=1e-4)
            compared += 1
        pose, *_ = env.step(u)
    assert compared >= 30


def test_moving_obstacle_plan_keeps_clear_of_the_predicted_centres():
    sc = crossing_in_front()
    ctrl = StochasticCbfMpc(sc, compiled=False, deadline_ms=5000.0, isolate=False)
    obstacle = sc.obstacles[0]
    safe = obstacle.believed_radius + ctrl.footprint
    pose = np.array([0.9, 0.0, 0.0])
    t = 2.0                                               # the obstacle is 0.4 m below the path, coming up
    here = np.array([[*obstacle.center_at(t), *obstacle.velocity, obstacle.believed_radius]])
    ctrl.act(pose, t, obstacles=here)
    solution = ctrl.last_solution
    assert solution.stats.success and solution.slacks.max() < 1e-6
    stage_times = t + sc.Ts * np.arange(ctrl.horizon + 1)
    h = [math.dist(p[:2], obstacle.center_at(tk)) ** 2 - safe ** 2 for p, tk in zip(solution.poses, stage_times)]
    assert min(h) >= -1e-6, "every predicted pose clear of the obstacle where it will be then"
    static = here.copy()
    static[0, 2:4] = 0.0                                  # the same obstacle believed to stand still
    ctrl.reset()
    ctrl.act(pose, t, obstacles=static)
    assert np.max(np.abs(ctrl.last_solution.poses - solution.poses)) > 0.05, "the prediction changes the plan"


@pytest.mark.parametrize("velocity, center", [((0.0, 0.4), (1.5, -1.2)), ((0.0, 0.0), (1.5, -0.3))])
def test_sensitivities_with_padded_slots_match_central_differences(velocity, center):
    """d pi / d theta (34) with 1 obstacle (moving or not) in 4 slots against central differences;
    where a difference of step h changes the active set (the one-sided differences disagree: an
    input at its bound, a constraint becoming active), the derivative is the one-sided one of
    the side that keeps the solution's active set, so there each column is compared with the
    nearer one-sided difference."""
    sc = crossing_in_front(velocity, center)
    ctrl = StochasticCbfMpc(sc, tol=1e-10, compiled=False, deadline_ms=5000.0, isolate=False)
    env = ScbfEnv(sc)
    pose, info = env.reset(seed=2)
    rng = np.random.default_rng(1)
    checked, cbf_mattered = 0, False
    margin = ctrl.theta_layout.names.index("radius_margin")
    for k in range(32):
        pose, *_, info = env.step(ctrl.act(pose, k * sc.Ts, obstacles=info["obstacles"]))
        if k % 4 != 3:
            continue
        t = (k + 1) * sc.Ts
        here = info["obstacles"]
        theta = ctrl.theta_layout.project(ctrl.theta0 + rng.normal(scale=0.02, size=ctrl.theta_layout.size))
        jac = ctrl.policy_jacobian(pose, t, theta, obstacles=here)
        if not ctrl.last_sensitivity.ok:
            continue
        fd = np.zeros_like(jac)
        h = 1e-5
        u0 = ctrl.solve(pose, t, theta, obstacles=here).inputs[0]
        kinks = 0
        for i in range(theta.size):
            up, dn = theta.copy(), theta.copy()
            up[i] = min(theta[i] + h, ctrl.theta_layout.upper[i])
            dn[i] = max(theta[i] - h, ctrl.theta_layout.lower[i])
            u_up, u_dn = (ctrl.solve(pose, t, v, obstacles=here).inputs[0] for v in (up, dn))
            fd[:, i] = (u_up - u_dn) / (up[i] - dn[i])
            if up[i] > theta[i] and dn[i] < theta[i]:
                forward, backward = (u_up - u0) / (up[i] - theta[i]), (u0 - u_dn) / (theta[i] - dn[i])
                if np.abs(forward - backward).max() > 1e-2 * max(np.abs(fd[:, i]).max(), 1.0):
                    kinks += 1
                    fd[:, i] = min((forward, backward), key=lambda d: np.abs(d - jac[:, i]).max())
        rel = np.linalg.norm(jac - fd) / max(np.linalg.norm(fd), 1e-9)
        print(f"step {k}: relative error {rel:.2e} ({kinks} columns one-sided), "
              f"d u / d radius_margin {jac[:, margin]}")
        assert rel <= 1e-3
        cbf_mattered |= bool(np.abs(fd[:, margin]).max() > 1e-3)
        checked += 1
    assert checked >= 5
    assert cbf_mattered, "the obstacle's CBF must shape the policy at some checked step"


def test_run_lists_the_scenarios(capsys):
    from scbf_mujoco.run import main
    with pytest.raises(SystemExit) as stop:
        main(["--list"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    for name in ("tracking", "path_planning", *SUITE):
        assert name in out
    assert "generated layouts" in out


def test_a_suite_episode_records_its_layout():
    sc = load("forest_dense")
    ctrl = StochasticCbfMpc(sc, compiled=False, deadline_ms=5000.0, isolate=False)
    ep = run_episode(ScbfEnv(sc), ctrl, seed=7, steps=15)
    assert ep.layout_seed == 7 and ep.obstacles == episode_obstacles(sc, 7)
    assert len(ep.obstacles) > ctrl.ocp.n_obs                # more trees than slots: the nearest are used
    assert all(s.success for s in ep.stats)
    assert np.all(np.isfinite(ep.poses))


def test_shared_theta_has_one_set_for_all_obstacles_and_round_trips_through_json(tmp_path):
    from scbf_mujoco.control.theta import load_json, save_json, theta_layout

    sc = load("forest_dense")
    lay = theta_layout(sc)
    assert lay.shared and lay.names[-4:] == ("kappa_1", "kappa_3", "radius_scale", "radius_margin")
    assert lay.size == theta_layout(load("crossing")).size, "the layout of theta does not depend on the obstacles"
    theta = lay.project(lay.initial + 0.01)
    save_json(tmp_path / "theta.json", lay, theta)
    np.testing.assert_array_equal(load_json(tmp_path / "theta.json", lay), theta)


def test_bad_obstacle_input_fails_fast_with_a_message(fixed_and_padded):
    fixed, padded = fixed_and_padded
    pose = np.array([0.5, 0.0, 0.0])
    good = np.array([[2.5, 0.35, 0.0, 0.0, 0.28], [4.7, -0.35, 0.0, 0.0, 0.28]])
    for bad, message in ((good[:, :4], r"shape \(n, 5\)"), (np.where(good == 0.28, np.nan, good), "finite"),
                         (np.where(good == 0.28, 0.0, good), "believed radius must be > 0")):
        with pytest.raises(ValueError, match=message):
            padded.act(pose, 0.0, obstacles=bad)
    with pytest.raises(ValueError, match="per obstacle of a fixed layout of 2 obstacles, got 1"):
        fixed.act(pose, 0.0, obstacles=good[:1])
    np.testing.assert_allclose(padded.act(pose, 0.0, obstacles=good), fixed.act(pose, 0.0), atol=1e-5)


def test_an_unlucky_seed_is_drawn_again_instead_of_failing():
    """Sidewalk's training seed 4024012 (learning seed 4, RL step 24) boxed its third obstacle in
    on the first attempt and stopped a learning run; the layout is now drawn again."""
    sc = load("sidewalk")
    obstacles = episode_obstacles(sc, 4024012)
    assert sc.layout.count[0] <= len(obstacles) <= sc.layout.count[1]
