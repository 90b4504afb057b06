"""The simultaneous-perturbation estimate of grad J (learning/spsa.py), against exact gradients
of known functions and against coordinate-wise differences of J on MuJoCo episodes."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import tomllib

from scbf_mujoco import learning
from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.episodes.runner import SerialRunner
from scbf_mujoco.learning.spsa import rademacher_directions, spsa_estimate, spsa_gradient
from scbf_mujoco.problem.scenario import ScenarioError, load, parse
from scbf_mujoco.sim.env import ScbfEnv


def test_the_mean_over_directions_is_the_gradient_of_a_quadratic():
    """For J = theta^T A theta / 2 + b^T theta the central difference along a direction is exact,
    so the estimate's mean over Rademacher directions is grad J (E[Delta Delta^T] = I), and its
    spread shrinks as 1 / sqrt(directions)."""
    rng = np.random.default_rng(0)
    p = 12
    M = rng.normal(size=(p, p))
    A, b = M @ M.T, rng.normal(size=p)
    theta, scale, c = rng.normal(size=p), rng.uniform(0.1, 2.0, size=p), 0.05
    truth = A @ theta + b
    mask = np.ones(p, dtype=bool)

    def J(t):
        return 0.5 * t @ A @ t + b @ t

    errors = []
    for count in (100, 10_000):
        deltas = rademacher_directions(3, 0, count, mask)
        plus, minus = theta + c * scale * deltas, theta - c * scale * deltas
        estimate = spsa_estimate([J(t) for t in plus], [J(t) for t in minus], 2 * c * deltas, scale)
        errors.append(np.linalg.norm(estimate - truth) / np.linalg.norm(truth))
    assert errors[1] < 0.05 and errors[1] < errors[0] / 5, errors


def test_a_linear_function_is_measured_exactly_along_each_direction():
    """One direction: its estimate's projection on the direction is the directional derivative."""
    g, scale = np.array([1.0, -2.0, 0.5, 3.0]), np.array([1.0, 0.5, 2.0, 0.1])
    mask = np.array([True, True, False, True])
    delta = rademacher_directions(0, 4, 1, mask)
    assert np.all(delta[0, ~mask] == 0) and np.all(np.abs(delta[0, mask]) == 1)
    theta = np.zeros(4)
    plus, minus = theta + 0.1 * scale * delta[0], theta - 0.1 * scale * delta[0]
    estimate = spsa_estimate([g @ plus], [g @ minus], (plus - minus)[None] / scale, scale)
    assert estimate[2] == 0.0                                  # not perturbed, not estimated
    # in the scaled coordinates every perturbed entry gets (d J / d eta) . Delta times Delta
    np.testing.assert_allclose((estimate * scale)[mask], ((g * scale) @ delta[0]) * delta[0, mask], rtol=1e-12)


def test_directions_are_reproducible_per_step_and_seed():
    mask = np.ones(30, dtype=bool)
    a, b = rademacher_directions(5, 2, 3, mask), rademacher_directions(5, 2, 3, mask)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, rademacher_directions(5, 3, 3, mask))
    assert not np.array_equal(a, rademacher_directions(6, 2, 3, mask))


def crawling_toy(**learning_changes):
    """Path planning cut down, the input weight R_v far too high: the robot crawls to its goal."""
    sc = load("path_planning")
    lc = dataclasses.replace(sc.learning, episodes_per_step=2, learn=("R",), tracking_weight=1.0, **learning_changes)
    sc = sc.replace(episode_steps=30, learning=lc)
    return sc.replace(controller=dataclasses.replace(sc.controller, R=(20.0, 0.5), horizon=10))


def test_spsa_points_like_common_random_number_differences():
    """On MuJoCo episodes: every SPSA estimate against central differences of J coordinate by
    coordinate (the gradient check), on the crawling toy where lowering R_v lowers J."""
    from scbf_mujoco import gradcheck
    sc = crawling_toy(spsa_directions=2, spsa_size=0.1)
    result = gradcheck.check(sc, fd_episodes=2, batches=1, rel_h=0.1, workers=1, progress=False, spsa_batches=2)
    print("SPSA cosines", result["spsa_cosine_per_batch"], "FD", result["fd_gradient"])
    assert result["fd_gradient"]["R_v"] > 0
    assert all(c > 0.5 for c in result["spsa_cosine_per_batch"])
    assert result["spsa_steps_rejected"] == 0 and all(c > 0 for c in result["spsa_step_cosine_per_batch"])


def test_an_spsa_step_replays_the_batch_on_common_random_numbers():
    """The RL step's SPSA estimate is the difference of J on its own batch's seeds at theta +-
    c scale Delta: replayed in another runner, the perturbed batches give the same J to the bit;
    no policy sensitivity is computed."""
    sc = crawling_toy(gradient="spsa", spsa_directions=1, spsa_size=0.1)
    ctrl = StochasticCbfMpc(sc, compiled=False)
    runner = SerialRunner(ScbfEnv(sc), ctrl)
    lay = ctrl.theta_layout
    mask = lay.mask(sc.learning.learn)
    theta = ctrl.theta0.copy()
    scale = learning.parameter_scale(ctrl.theta0)
    grad, info = spsa_gradient(runner, sc, lay, theta, mask, scale, 0, 4)
    delta = rademacher_directions(4, 0, 1, mask)[0]
    replay = SerialRunner(ScbfEnv(sc), StochasticCbfMpc(sc, compiled=False))
    J = [learning.batch_J(learning.exploring_episodes(replay, sc, lay.project(theta + s * 0.1 * scale * delta), 0, 4,
                                                      sensitivities=False), sc.learning.discount) for s in (1, -1)]
    assert info["spsa_J_plus"] == [J[0]] and info["spsa_J_minus"] == [J[1]]
    np.testing.assert_allclose((grad * scale)[mask], (J[0] - J[1]) / 0.2 * delta[mask], rtol=1e-12)
    new_theta, diag, episodes = learning.rl_step(runner, ctrl, theta, learning.TrustRegion(0.1, 0.01, 1.0), mask,
                                                 0, 4, sc)
    assert diag["spsa_J_plus"] == [J[0]] and all(ep.jacobians is None for ep in episodes)


@pytest.mark.parametrize(("table", "message"), [
    ('gradient = "adam"', "gradient"),
    ("spsa_directions = 0", "spsa_directions"),
    ("spsa_size = 0.0", "spsa_size"),
])
def test_bad_spsa_settings_are_refused_naming_the_key(table, message):
    data = tomllib.loads(Path(load("path_planning").source).read_text())
    data["learning"] = {**data.get("learning", {}), **tomllib.loads(table)}
    with pytest.raises(ScenarioError, match=message):
        parse(data, "test.toml")


@pytest.mark.parametrize(("fields", "message"), [
    ({"gradient": "sspa"}, "learning.gradient must be one of dpg, spsa"),
    ({"spsa_directions": 0}, "spsa_directions"),
    ({"spsa_size": 1.5}, "spsa_size"),
])
def test_bad_settings_from_python_are_refused_too(fields, message):
    """A LearningConfig built in Python, not read from TOML: a misspelt estimate was DPG without a
    word; now the config, and learn() with it as an override, refuse it."""
    sc = load("path_planning")
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(sc.learning, **fields)
    with pytest.raises(learning.LearningError, match=message):
        learning.learn(sc, learning.LearningRun.of(rl_steps=1, overrides=fields), progress=False)


def test_the_gradient_check_takes_the_learners_own_step():
    """gradcheck.batch_gradient is the RL step's estimate and kept step, guards included, on the
    same seeds (one function for both, learning/dpg.py: estimate_and_search)."""
    from scbf_mujoco import gradcheck
    sc = crawling_toy(gradient="spsa", spsa_directions=1, spsa_size=0.1)
    ctrl = StochasticCbfMpc(sc, compiled=False)
    grad, step = gradcheck.batch_gradient(sc, ctrl.theta0, 4, 0, "spsa")
    mask = ctrl.theta_layout.mask(sc.learning.learn)
    new_theta, diag, _ = learning.rl_step(SerialRunner(ScbfEnv(sc), ctrl), ctrl, ctrl.theta0,
                                          learning.TrustRegion.for_scenario(sc), mask, 0, 4, sc)
    assert np.linalg.norm(step) > 0                    # a step taken, not two rejections
    np.testing.assert_array_equal(step, new_theta - ctrl.theta0)
    assert np.linalg.norm(grad) == diag["grad_norm"]
