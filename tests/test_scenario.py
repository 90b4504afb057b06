"""Scenario files: every kind of bad input is rejected with a message naming the field."""

import re
from pathlib import Path

import pytest

from scbf_mujoco.problem.scenario import ScenarioError, available, load, scenario_dir, to_toml

TRACKING = (scenario_dir() / "tracking.toml").read_text()


def test_shipped_scenarios_load_and_round_trip(tmp_path):
    assert {"tracking", "path_planning"} <= set(available())
    for name in available():
        scenario = load(name)
        path = tmp_path / f"{name}.toml"
        path.write_text(to_toml(scenario))
        again = load(path)
        assert again.replace(source="x") == scenario.replace(source="x")


def test_paper_values():
    tracking, planning = load("tracking"), load("path_planning")
    assert tracking.x0 == (0.5, 0.0, 0.0) and tracking.epsilon == 0.1
    assert planning.epsilon == 0.3
    assert all(o.believed_radius < o.radius for o in tracking.obstacles)
    assert all(o.believed_radius == o.radius for o in planning.obstacles)
    assert tracking.noise.sigma1 == 0.3 and tracking.noise.sigma2 == 0.4


def edit(pattern: str, replacement: str) -> str:
    text, n = re.subn(pattern, replacement, TRACKING, count=1, flags=re.M)
    assert n == 1, pattern
    return text


BAD = [
    (edit(r"^epsilon = .*$", "epsilon = 1.5"), "epsilon", "< 1"),
    (edit(r"^epsilon = .*$", "epsilon = 0"), "epsilon", "> 0"),
    (edit(r"^epsilon = .*$", 'epsilon = "small"'), "epsilon", "number"),
    (edit(r"^radius = 0.35", "radius = -0.2"), "obstacles[0].radius", "> 0"),
    (edit(r"^believed_radius = 0.28", "believed_radius = 0"), "obstacles[0].believed_radius", "> 0"),
    (edit(r"^x0 = .*$", "x0 = [2.5, 0.1, 0.0]"), "x0", "inside obstacles[0]"),
    (edit(r"^x0 = .*$", "x0 = [0.5, 0.0]"), "x0", "3 numbers"),
    (edit(r"^Ts = .*$", "Ts = 0.1\ncolour = 'red'"), "colour", "unknown key"),
    (edit(r"^sigma1 = .*$", "sigma1 = 0.3\nsigma3 = 1"), "noise.sigma3", "unknown key"),
    (edit(r"^kind = .*$", 'kind = "dance"'), "task.kind", "one of"),
    (edit(r"^speed = .*$", "speed = -1"), "task.speed", "> 0"),
    (edit(r"^v = .*$", "v = [1.0, 0.0]"), "inputs.v", "low < high"),
    (edit(r"^backoff = .*$", 'backoff = "chebyshev"'), "controller.backoff", "one of"),
    (edit(r"^kappa = .*$", "kappa = [1.5]"), "controller.kappa", "<= 1"),
    (edit(r"^horizon = .*$", "horizon = 2.5"), "controller.horizon", "integer"),
    (edit(r"^episode_steps = .*$", "episode_steps = 0"), "episode_steps", ">= 1"),
    (edit(r"^friction = .*$", "friction = 0"), "physics.friction", "> 0"),
    (edit(r"^rl_steps = .*$", "rl_steps = -3"), "learning.rl_steps", ">= 0"),
    (TRACKING.replace('name = "tracking"\n', ""), "name", "required"),
    ("this is = = not toml", "", "not valid TOML"),
]


@pytest.mark.parametrize("text,field,problem", BAD, ids=[f"{b[1] or 'syntax'}-{i}" for i, b in enumerate(BAD)])
def test_bad_file_names_file_field_and_problem(tmp_path, text, field, problem):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load(path)
    message = str(err.value)
    assert message.startswith(str(path)), message
    assert f": {field}:" in message or not field, message
    assert problem in message, message
    assert "\n" not in message


def test_unknown_name_and_missing_file():
    with pytest.raises(ScenarioError, match="unknown scenario 'trackin'.*tracking"):
        load("trackin")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load(Path("/nonexistent/x.toml"))


def test_groups_come_from_the_scenario_files_tags():
    from scbf_mujoco.problem.scenario import group

    assert group("paper") == ["path_planning", "tracking"]
    assert set(group("layouts")) == {"forest_sparse", "forest_dense", "sidewalk", "crossing"}
    assert group("no_such_tag") == []
    with pytest.raises(ScenarioError, match="tags: must be a list of words"):
        load_text(TRACKING.replace('tags = ["paper"]', 'tags = "paper"'))


def load_text(text: str):
    from scbf_mujoco.problem.scenario import parse, tomllib

    return parse(tomllib.loads(text), source="t.toml")


def test_the_held_out_suite_is_shipped_with_the_defaults_and_is_runnable(tmp_path):
    """Six fixed layouts, both tasks, 1-5 obstacles, radii under-, over- and exactly told, eps
    0.05-0.3, and no [controller] or [learning] table (the learner runs with its defaults); each
    builds the nominal controller, which plans around its obstacles."""
    from scbf_mujoco.benchmark import scenario_sources
    from scbf_mujoco.control.mpc import StochasticCbfMpc
    from scbf_mujoco.problem.scenario import suite, tomllib

    files = suite("heldout")
    assert len(files) == 6 and set(available()).isdisjoint(Path(f).stem for f in files)
    assert scenario_sources("heldout") == files
    scenarios = [load(f) for f in files]
    kinds = {s.task.kind for s in scenarios}
    told = {("under" if o.believed_radius < o.radius else "over" if o.believed_radius > o.radius else "exact")
            for s in scenarios for o in s.obstacles}
    assert kinds == {"tracking", "goal"} and told == {"under", "over", "exact"}
    assert {len(s.obstacles) for s in scenarios} == {1, 2, 3, 4, 5}
    assert min(s.epsilon for s in scenarios) == 0.05 and max(s.epsilon for s in scenarios) == 0.3
    for path, sc in zip(files, scenarios):
        table = tomllib.loads(Path(path).read_text())
        assert "controller" not in table and "learning" not in table, path
        assert sc.tags == ("heldout",)
        controller = StochasticCbfMpc(sc, compiled=False, isolate=False)
        try:
            u = controller.act(sc.x0, 0.0)
            assert controller.last_stats.success and u[0] >= 0.0, (sc.name, controller.last_stats)
        finally:
            controller.close()


def test_where_a_file_says_nothing_the_learner_takes_the_shipped_scenarios_settings():
    """The derived defaults are the settings tuned on the shipped scenarios of the same task: equal
    to tracking's table, to sidewalk's but for the contact-risk guard (its results were learned
    without it) and its proximity term, and to the goal tasks' but for the proximity margin (sized from the obstacles)
    and path planning's smaller batch; a file without [learning] gets them, a file with part of
    one gets them for the rest; small eps grows the batch."""
    import dataclasses

    from scbf_mujoco.problem.scenario import derived_learning, parse, to_dict, tomllib

    tracking = load("tracking")
    assert derived_learning(tracking.task, tracking.obstacles, tracking.layout, tracking.epsilon) == tracking.learning
    sidewalk = load("sidewalk")
    derived = derived_learning(sidewalk.task, sidewalk.obstacles, sidewalk.layout, sidewalk.epsilon)
    assert sidewalk.learning.guard_risk == 0.0 and derived.guard_risk == 0.01
    assert (derived.proximity_margin, derived.proximity_penalty) == (0.0, 0.0)
    assert dataclasses.replace(derived, guard_risk=0.0, proximity_margin=0.05, proximity_penalty=50.0) \
        == sidewalk.learning
    for name in ("path_planning", "forest_sparse", "forest_dense", "crossing"):
        sc = load(name)
        derived = dataclasses.asdict(derived_learning(sc.task, sc.obstacles, sc.layout, sc.epsilon))
        shipped = dataclasses.asdict(sc.learning)
        differ = {k for k in derived if derived[k] != shipped[k]}
        assert differ <= {"proximity_margin", "episodes_per_step", "learn", "rl_steps"}, (name, differ)
        assert abs(derived["proximity_margin"] - shipped["proximity_margin"]) <= 0.011, name
    data = to_dict(load("path_planning"))
    del data["learning"]
    bare = parse(data, source="bare.toml")
    assert bare.learning == derived_learning(bare.task, bare.obstacles, bare.layout, bare.epsilon)
    assert bare.learning.proximity_penalty == 200.0 and bare.learning.tracking_weight == 0.1
    data["learning"] = {"rl_steps": 7}
    part = parse(data, source="part.toml")
    assert part.learning == dataclasses.replace(bare.learning, rl_steps=7)
    data["epsilon"] = 0.05
    del data["learning"]
    assert parse(data, source="rare.toml").learning.episodes_per_step == 2 * bare.learning.episodes_per_step
    assert "learning" not in tomllib.loads((scenario_dir() / "heldout" / "goal4_exact.toml").read_text())


def test_the_reference_follows_the_waypoints_at_the_tasks_speed_and_one_time_is_the_vector_to_the_bit():
    """Tracking references against np.interp of the waypoints over their arrival times (held at
    the last one, the heading of the segment, the task's speed until arrival); the path for one
    time, asked for at every control step, gives the vector path's values to the last bit."""
    import math

    import numpy as np

    from scbf_mujoco.problem.reference import reference

    for name in ("tracking", "sidewalk"):
        sc = load(name)
        points = np.asarray(sc.task.waypoints, dtype=float)
        lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
        arrival = np.concatenate([[0.0], np.cumsum(lengths)]) / sc.task.speed
        times = np.concatenate([np.linspace(-1.0, arrival[-1] + 5.0, 2001), arrival])
        x_ref, u_ref = reference(sc, times)
        for axis in (0, 1):
            np.testing.assert_allclose(x_ref[:, axis], np.interp(times, arrival, points[:, axis]), atol=1e-12)
        inside = (times > 0) & (times < arrival[-1])
        segment = np.searchsorted(arrival, times[inside], side="right") - 1
        d = np.diff(points, axis=0)[segment]
        heading = np.array([math.atan2(dy, dx) for dx, dy in d])
        np.testing.assert_allclose(np.cos(x_ref[inside, 2]), np.cos(heading), atol=1e-12)
        np.testing.assert_allclose(np.sin(x_ref[inside, 2]), np.sin(heading), atol=1e-12)
        np.testing.assert_array_equal(u_ref[:, 0], np.where(times < arrival[-1], sc.task.speed, 0.0))
        for k, t in enumerate(times):
            one_x, one_u = reference(sc, np.array([t]))
            assert np.array_equal(one_x[0], x_ref[k]) and np.array_equal(one_u[0], u_ref[k]), (name, t)
