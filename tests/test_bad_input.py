"""Generated bad input (Hypothesis): scenario files with any key set to anything, theta files,
the env's actions, and the controller's arguments. Each case is either accepted or rejected
with the package's own error naming the problem; never a traceback from deep inside, never
a hang, never a file left behind."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.control.theta import ThetaError, load_json, theta_layout
from scbf_mujoco.problem.layouts import episode_obstacles
from scbf_mujoco.problem.scenario import LIMITS, ScenarioError, load, parse, to_dict
from scbf_mujoco.sim.env import ScbfEnv

CASES = 500
BASES = {name: to_dict(load(name)) for name in ("tracking", "path_planning", "forest_sparse", "crossing")}

junk = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8), st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=6),
    st.lists(st.integers(-5, 10**9), max_size=4), st.dictionaries(st.text(max_size=4), st.integers(), max_size=2))


def leaves(data: dict, prefix: tuple = ()) -> list[tuple]:
    """The paths of every key of a scenario dict (tables included), for mutation."""
    out = []
    for key, value in data.items():
        out.append(prefix + (key,))
        if isinstance(value, dict):
            out += leaves(value, prefix + (key,))
    return out


PATHS = {name: leaves(data) for name, data in BASES.items()}


@st.composite
def mutated_scenarios(draw):
    name = draw(st.sampled_from(sorted(BASES)))
    data = json.loads(json.dumps(BASES[name]))             # a deep copy
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS[name]))
        table = data
        for key in path[:-1]:
            table = table.get(key) if isinstance(table, dict) else None
        if not isinstance(table, dict):
            continue
        if draw(st.booleans()) and len(path) == 1:
            table.pop(path[-1], None)                       # a missing table or key
        else:
            table[path[-1]] = draw(junk)
    return data


@settings(max_examples=CASES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_scenarios())
def test_any_scenario_is_accepted_or_rejected_with_a_scenario_error(data):
    """Accepted, a scenario's sizes are bounded (no hang building or running it) and its layout is
    placed or refused with a ScenarioError; rejected, one line naming the file."""
    try:
        scenario = parse(data, source="generated.toml")
        if scenario.layout is not None:
            for seed in (0, 1):
                obstacles = episode_obstacles(scenario, seed)
                assert len(obstacles) <= len(scenario.obstacles) + 2 * LIMITS["layout_obstacles"]
    except ScenarioError as err:
        message = str(err)
        assert message.startswith("generated.toml") and "\n" not in message
        return
    assert math.isfinite(scenario.Ts) and scenario.Ts > 0 and 0 < scenario.epsilon < 1
    c = scenario.controller
    assert c.horizon <= LIMITS["horizon"] and 1 <= len(c.kappa) <= LIMITS["kappa"]
    assert c.max_obstacles <= LIMITS["max_obstacles"] and c.net_ms <= LIMITS["net_ms"]
    assert round(scenario.Ts / scenario.physics.timestep) <= LIMITS["substeps"]
    assert scenario.episode_steps <= LIMITS["episode_steps"]
    assert scenario.learning.episodes_per_step <= LIMITS["episodes_per_step"]


@pytest.mark.parametrize("table, key, value, named", [
    ("layout", "count", [0, 10**9], "layout.count"),
    ("layout", "moving", [5, 10**6], "layout.moving"),
    ("layout", "max_tries", 10**12, "layout.max_tries"),
    ("controller", "horizon", 10**7, "controller.horizon"),
    ("controller", "max_obstacles", 500, "controller.max_obstacles"),
    ("controller", "kappa", [0.5] * 40, "controller.kappa"),
    ("controller", "net_ms", 1e15, "controller.net_ms"),
    ("physics", "timestep", 1e-5, "physics.timestep"),
    (None, "episode_steps", 10**10, "episode_steps"),
    ("learning", "episodes_per_step", 10**8, "learning.episodes_per_step"),
])
def test_a_huge_size_is_refused_by_name_not_run(table, key, value, named):
    data = json.loads(json.dumps(BASES["forest_sparse"]))
    (data if table is None else data.setdefault(table, {}))[key] = value
    with pytest.raises(ScenarioError, match=named.replace(".", r"\.")):
        parse(data, source="huge.toml")


@pytest.mark.parametrize("value", [-0.01, 1.5, "high", True])
def test_a_contact_risk_bound_outside_0_1_is_refused_by_name(value):
    data = json.loads(json.dumps(BASES["forest_sparse"]))
    data.setdefault("learning", {})["guard_risk"] = value
    with pytest.raises(ScenarioError, match=r"learning\.guard_risk"):
        parse(data, source="risk.toml")


def test_a_layout_that_cannot_be_placed_is_a_scenario_error_naming_the_layout():
    data = json.loads(json.dumps(BASES["forest_sparse"]))
    data["layout"].update(count=[40, 40], region=[[1.0, -0.5], [2.0, 0.5]], max_tries=500)
    scenario = parse(data, source="crowded.toml")
    with pytest.raises(ScenarioError, match="crowded.toml: layout: cannot place static obstacle"):
        episode_obstacles(scenario, 0)


def test_a_tiny_eps_does_not_derive_an_endless_batch():
    data = json.loads(json.dumps(BASES["path_planning"]))
    data.pop("learning", None)
    data["epsilon"] = 1e-9
    assert parse(data).learning.episodes_per_step <= 60


@pytest.fixture(scope="module")
def tracking_layout():
    return theta_layout(load("tracking"))


@settings(max_examples=CASES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(junk, st.dictionaries(st.sampled_from(["Q_x", "radius_0", "kappa_0_1", "nope", "theta"]),
                                       junk, max_size=4)))
def test_any_theta_file_is_loaded_or_rejected_with_a_theta_error(tmp_path_factory, tracking_layout, content):
    path = tmp_path_factory.mktemp("theta") / "theta.json"
    path.write_text(json.dumps(content))
    try:
        theta = load_json(path, tracking_layout)
    except ThetaError as err:
        assert str(path) in str(err)
        return
    assert theta.shape == (tracking_layout.size,) and np.all(np.isfinite(theta))
    assert np.all(theta >= tracking_layout.lower) and np.all(theta <= tracking_layout.upper)


@pytest.fixture(scope="module")
def env():
    e = ScbfEnv("path_planning")
    e.reset(seed=0)
    return e


actions = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0, max_size=4).map(np.array),
    st.floats(allow_nan=True, allow_infinity=True), st.none(), st.text(max_size=3))


@settings(max_examples=CASES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(actions)
def test_any_action_is_applied_clipped_or_rejected_by_name(env, action):
    try:
        pose, reward, terminated, truncated, info = env.step(action)
    except ValueError as err:
        assert "action" in str(err)
        env.reset(seed=0)
        return
    assert np.all(np.isfinite(pose)) and np.all(np.isfinite(info["applied_input"]))
    if terminated or truncated:
        env.reset(seed=0)


@pytest.fixture(scope="module")
def planner():
    ctrl = StochasticCbfMpc("path_planning", compiled=False, deadline_ms=5000.0, isolate=False)
    yield ctrl
    ctrl.close()


coordinates = st.one_of(st.floats(-20, 20), st.sampled_from([math.nan, math.inf, -math.inf]))
poses = st.one_of(st.lists(coordinates, min_size=0, max_size=4).map(np.array), st.none(), st.text(max_size=2))
times = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 50), st.booleans(), st.none())
obstacle_rows = st.one_of(st.none(), st.lists(st.lists(st.floats(-5, 5, allow_nan=False), min_size=5, max_size=5),
                                              min_size=2, max_size=2).map(np.array),
                          st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=7).map(np.array))


@settings(max_examples=CASES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(poses, times, obstacle_rows)
def test_act_answers_or_rejects_its_arguments_by_name(planner, pose, t, obstacles):
    planner.reset()                         # each case from a cold start: the same case, the same answer
    try:
        u = planner.act(pose, t, None, obstacles)
    except ValueError as err:
        assert any(word in str(err) for word in ("pose", "time", "obstacle", "radius"))
        return
    low, high = planner.scenario.inputs.low, planner.scenario.inputs.high
    tol = 1e-6                              # the solvers' tolerance on the input bounds (21e)
    assert np.all(np.isfinite(u)) and np.all(u >= np.subtract(low, tol)) and np.all(u <= np.add(high, tol))


ENV_KWARGS = ("render_mode", "noise", "friction", "episode_steps", "width", "height")


@settings(max_examples=CASES, deadline=None)
@given(st.dictionaries(st.sampled_from(ENV_KWARGS), junk, max_size=3), st.sampled_from(["tracking", "path_planning"]))
def test_any_env_keyword_is_accepted_or_rejected_by_name(kwargs, scenario):
    """The env's keyword arguments: built, or a ScenarioError/ValueError/TypeError naming the keyword."""
    try:
        env = ScbfEnv(scenario, **kwargs)
    except (ScenarioError, ValueError, TypeError) as err:
        named = {"friction": "friction", "episode_steps": "episode_steps", "noise": "noise",
                 "render_mode": "render_mode", "width": "width", "height": "height"}
        assert any(named[k] in str(err) for k in kwargs), f"{kwargs}: {err}"
        return
    # built: every keyword given was a valid one
    assert kwargs.get("render_mode") in (None, "rgb_array") and kwargs.get("noise") in (None, True, False, 0, 1)
    assert all(isinstance(kwargs[k], int) and 16 <= kwargs[k] <= 8192 for k in ("width", "height") if k in kwargs)
    if kwargs.get("episode_steps") is not None:
        assert env.scenario.episode_steps == kwargs["episode_steps"] >= 1
    if kwargs.get("friction") is not None:
        assert env.scenario.physics.friction == kwargs["friction"] > 0
    pose, _ = env.reset(seed=0)
    assert pose.shape == (3,) and np.all(np.isfinite(pose))
    env.close()
