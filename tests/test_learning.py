"""The learner: sensitivities against finite differences, the critic against known answers,
bounds, checkpoints, and a short run that must improve the policy."""

import contextlib
import dataclasses

import numpy as np
import pytest
import scipy.optimize
from helpers import failing

from scbf_mujoco import learning
from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.episodes.evaluation import evaluate
from scbf_mujoco.episodes.metrics import wilson_interval
from scbf_mujoco.episodes.runner import SerialRunner
from scbf_mujoco.episodes.seeds import evaluation_seeds
from scbf_mujoco.learning import (
    CentredExploration,
    LearningError,
    LearningRun,
    compatible_weights,
    critic,
    learn,
    lstd_value,
    policy_gradient,
)
from scbf_mujoco.problem.scenario import load
from scbf_mujoco.sim.env import ScbfEnv


def toy_scenario(**learning_changes):
    """Path planning cut down: short episodes, two episodes per RL step."""
    sc = load("path_planning")
    lc = dataclasses.replace(sc.learning, episodes_per_step=2, **learning_changes)
    return sc.replace(episode_steps=30, learning=lc)


def test_policy_jacobian_matches_central_differences():
    ctrl = StochasticCbfMpc("tracking", tol=1e-10, compiled=False, deadline_ms=5000.0)   # derivatives, not timing
    env = ScbfEnv("tracking")
    rng = np.random.default_rng(0)
    pose, _ = env.reset(seed=4)
    checked = 0
    for k in range(36):
        pose, *_ = env.step(ctrl.act(pose, k * 0.1))
        if k % 5 != 4:
            continue
        theta = ctrl.theta_layout.project(ctrl.theta0 + rng.normal(scale=0.02, size=ctrl.theta_layout.size))
        t = (k + 1) * 0.1
        jac = ctrl.policy_jacobian(pose, t, theta)
        if not ctrl.last_sensitivity.ok:
            assert np.all(np.isnan(jac)), "an undefined derivative must not be returned as numbers"
            continue
        base_active = ctrl.last_sensitivity.active
        fd = np.zeros_like(jac)
        h = 1e-5
        lo, hi = ctrl.theta_layout.lower, ctrl.theta_layout.upper
        for i in range(theta.size):
            up, dn = theta.copy(), theta.copy()
            up[i] = min(theta[i] + h, hi[i])
            dn[i] = max(theta[i] - h, lo[i])
            fd[:, i] = (ctrl.solve(pose, t, up).inputs[0] - ctrl.solve(pose, t, dn).inputs[0]) / (up[i] - dn[i])
        rel = np.linalg.norm(jac - fd) / max(np.linalg.norm(fd), 1e-9)
        print(f"step {k}: relative error {rel:.2e}, {base_active} active inequalities")
        assert rel <= 1e-3
        checked += 1
    assert checked >= 4


def test_undefined_derivative_is_reported():
    ctrl = StochasticCbfMpc("path_planning", compiled=False)
    with failing(ctrl, "fatrop", "ipopt"):
        jac = ctrl.policy_jacobian(np.zeros(3), 0.0)
    assert not ctrl.last_sensitivity.ok and "not solved" in ctrl.last_sensitivity.reason
    assert np.all(np.isnan(jac))


def test_lstd_recovers_the_value_of_a_known_markov_chain():
    # deterministic cycle 0 -> 1 -> 2 -> 0 with costs 1, 2, 3; tabular features
    gamma = 0.9
    P = np.roll(np.eye(3), 1, axis=1)
    r = np.array([1.0, 2.0, 3.0])
    v_true = np.linalg.solve(np.eye(3) - gamma * P, r)
    states = np.arange(30) % 3
    features = np.eye(3)[states]
    next_features = np.eye(3)[(states + 1) % 3]
    nu = lstd_value(features, next_features, r[states], gamma)
    np.testing.assert_allclose(nu, v_true, rtol=1e-10)


def test_compatible_weights_recover_a_known_advantage():
    rng = np.random.default_rng(1)
    psi = rng.normal(size=(500, 6))
    w_true = np.array([0.5, -1.0, 0.0, 2.0, 0.3, -0.7])
    td = psi @ w_true + rng.normal(scale=1e-3, size=500)
    np.testing.assert_allclose(compatible_weights(psi, td), w_true, atol=1e-3)
    # the gradient (29) with the compatible critic is sum J^T J w / n
    jac = rng.normal(size=(7, 2, 6))
    expected = sum(j.T @ j @ w_true for j in jac) / 7
    np.testing.assert_allclose(policy_gradient(jac, w_true), expected)


def test_projection_keeps_theta_in_bounds_and_is_the_nearest_point():
    lay = StochasticCbfMpc("tracking", compiled=False).theta_layout
    rng = np.random.default_rng(2)
    for _ in range(5):
        y = lay.initial + rng.normal(scale=5.0, size=lay.size)
        projected = lay.project(y)
        assert np.all(projected >= lay.lower) and np.all(projected <= lay.upper)
        nearest = scipy.optimize.lsq_linear(np.eye(lay.size), y, bounds=(lay.lower, lay.upper), method="bvls").x
        np.testing.assert_allclose(projected, nearest, atol=1e-8)
    kappa = lay.index("kappa")
    assert np.all(lay.project(np.full(lay.size, -10.0))[kappa] > 0)


def test_exploration_is_centred_and_inside_the_bounds():
    low, high = np.array([0.0, -1.5]), np.array([1.0, 1.5])
    explore = CentredExploration([0.2, 0.5], low, high, seed=3)
    u = np.array([0.05, 1.3])                 # near a bound in both components
    samples = np.array([explore(u) for _ in range(20000)])
    assert np.all(samples >= low) and np.all(samples <= high)
    # a clipped Gaussian would be biased by ~+0.06 and ~-0.1 here
    standard_error = samples.std(axis=0) / np.sqrt(len(samples))
    assert np.all(np.abs(samples.mean(axis=0) - u) <= 4 * standard_error)
    assert explore(np.array([0.0, 0.0]))[0] == 0.0   # at a bound: no perturbation


def test_wilson_interval_matches_scipy():
    from scipy.stats import binomtest
    for k, n in [(0, 50), (10, 20), (3, 60), (50, 50)]:
        ci = binomtest(k, n).proportion_ci(method="wilson")
        lo, hi = wilson_interval(k, n)
        assert lo == pytest.approx(ci.low, abs=1e-12) and hi == pytest.approx(ci.high, abs=1e-12)


def test_checkpoint_resume_gives_identical_theta(tmp_path):
    sc = toy_scenario()
    ctrl = StochasticCbfMpc(sc, horizon=10, compiled=False)
    straight = learn(sc, LearningRun(rl_steps=2, seed=3, out_dir=tmp_path / "a"), ctrl, progress=False)
    learn(sc, LearningRun(rl_steps=1, seed=3, out_dir=tmp_path / "b"), ctrl, progress=False)
    resumed = learn(sc, LearningRun(rl_steps=2, seed=3, out_dir=tmp_path / "b", resume=True), ctrl, progress=False)
    assert len(resumed.thetas) == 3
    np.testing.assert_array_equal(resumed.theta, straight.theta)
    assert resumed.J == straight.J
    assert not np.array_equal(straight.thetas[0], straight.theta)
    with pytest.raises(LearningError, match="seed"):
        learn(sc, LearningRun(rl_steps=3, seed=4, out_dir=tmp_path / "b", resume=True), ctrl, progress=False)


def test_nan_stops_the_step_without_touching_theta(tmp_path, monkeypatch):
    sc = toy_scenario()
    ctrl = StochasticCbfMpc(sc, horizon=10, compiled=False)
    learn(sc, LearningRun(rl_steps=1, seed=0, out_dir=tmp_path), ctrl, progress=False)
    saved = (tmp_path / "checkpoint.json").read_text()
    monkeypatch.setattr(critic, "lstd_value", lambda *a, **k: np.full(a[0].shape[1], np.nan))
    with pytest.raises(LearningError, match="NaN"):
        learn(sc, LearningRun(rl_steps=2, seed=0, out_dir=tmp_path, resume=True), ctrl, progress=False)
    assert (tmp_path / "checkpoint.json").read_text() == saved


def test_failed_transitions_are_dropped():
    sc = toy_scenario()
    ctrl = StochasticCbfMpc(sc, horizon=10, compiled=False)
    env = ScbfEnv(sc)
    from scbf_mujoco.episodes.rollout import run_episode
    ep = run_episode(env, ctrl, seed=0, sensitivities=True, steps=12)
    ep.stats[4] = dataclasses.replace(ep.stats[4], success=False)
    ep.jacobian_ok[7] = False
    batch = learning.batch_from_episodes(sc, [ep], np.array([0.05, 0.15]))
    assert batch.dropped == 2 and len(batch.costs) == 10
    np.testing.assert_allclose(batch.costs, np.delete(ep.costs, [4, 7]))


def test_short_learning_run_moves_theta_and_lowers_cost(tmp_path):
    """A toy whose input weight R_v starts far too high (the robot crawls): DPG must lower it,
    and the learned theta must reach a lower closed-loop cost on held-out seeds."""
    sc = toy_scenario(learn=("R",), learning_rate=0.1, tracking_weight=1.0)
    sc = sc.replace(controller=dataclasses.replace(sc.controller, R=(20.0, 0.5)))
    ctrl = StochasticCbfMpc(sc, horizon=10, compiled=False)
    result = learn(sc, LearningRun(rl_steps=4, seed=1, out_dir=tmp_path), ctrl, progress=False)
    lay = ctrl.theta_layout
    r_v = lay.names.index("R_v")
    assert result.theta[r_v] < result.thetas[0][r_v]
    others = np.ones(lay.size, bool)
    others[lay.index("R")] = False
    np.testing.assert_array_equal(result.theta[others], result.thetas[0][others])
    env = ScbfEnv(sc)
    seeds = evaluation_seeds(0, 3)
    before, _ = evaluate(SerialRunner(env, ctrl), result.thetas[0], seeds)
    after, _ = evaluate(SerialRunner(env, ctrl), result.theta, seeds)
    print("closed-loop cost", before["closed_loop_cost"], "->", after["closed_loop_cost"])
    assert after["closed_loop_cost"] < before["closed_loop_cost"]


def test_whitened_compatible_critic_recovers_the_true_gradient_with_anisotropic_exploration():
    """E[J^T grad_u Q] from exploration data: exact with whitened actions, biased without."""
    rng = np.random.default_rng(5)
    n, n_theta = 20000, 4
    std = np.array([0.05, 0.3])                          # the scenarios' anisotropic exploration
    J = np.array([[1.0, -0.5, 0.2, 0.0], [0.3, 0.8, -1.0, 0.5]]) + 0.3 * rng.normal(size=(n, 2, n_theta))
    g = rng.normal(size=(n, 2)) + np.array([3.0, -0.5])  # grad_u Q per state
    du = rng.normal(size=(n, 2)) * std
    advantage = np.einsum("ku,ku->k", du, g)             # first-order A(x, u)
    true_gradient = np.einsum("kui,ku->i", J, g) / n
    Jw = J / std[None, :, None]
    psi = np.einsum("kui,ku->ki", Jw, du / std)
    estimate = policy_gradient(Jw, compatible_weights(psi, advantage))
    error = np.linalg.norm(estimate - true_gradient) / np.linalg.norm(true_gradient)
    naive = policy_gradient(J, compatible_weights(np.einsum("kui,ku->ki", J, du), advantage))
    naive_error = np.linalg.norm(naive - true_gradient) / np.linalg.norm(true_gradient)
    print(f"relative error: whitened {error:.3f}, unwhitened {naive_error:.3f}")
    assert error < 0.05
    assert naive_error > 0.3


def crawling_toy(**learning_changes):
    """The toy with the input weight R_v far too high: the robot crawls towards its goal."""
    sc = toy_scenario(learn=("R",), tracking_weight=1.0, **learning_changes)
    return sc.replace(controller=dataclasses.replace(sc.controller, R=(20.0, 0.5), horizon=10))


def test_dpg_gradient_points_like_common_random_number_differences():
    """The learner's DPG estimate against central differences of J with common random numbers."""
    from scbf_mujoco import gradcheck
    sc = crawling_toy()
    result = gradcheck.check(sc, fd_episodes=2, batches=2, rel_h=0.1, workers=1, progress=False)
    print("cosines per batch", result["cosine_per_batch"], "FD", result["fd_gradient"])
    assert result["fd_gradient"]["R_v"] > 0                 # crawling costs: lowering R_v lowers J
    assert result["cosine_of_mean"] > 0 and all(c > 0 for c in result["cosine_per_batch"])


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_short_learning_run_lowers_J_from_several_seeds(tmp_path, seed):
    sc = crawling_toy(learning_rate=0.1)
    ctrl = StochasticCbfMpc(sc, compiled=False)
    result = learn(sc, LearningRun(rl_steps=3, seed=seed, out_dir=tmp_path), ctrl, progress=False)
    kept = [d for d in result.diagnostics if d["accepted"]]
    assert kept and all(d["J_after"] <= d["J"] for d in kept)
    env = ScbfEnv(sc)
    seeds = evaluation_seeds(seed, 3)
    before, _ = evaluate(SerialRunner(env, ctrl), result.thetas[0], seeds)
    after, _ = evaluate(SerialRunner(env, ctrl), result.theta, seeds)
    print(f"seed {seed}: held-out closed-loop cost {before['closed_loop_cost']:.3f} -> {after['closed_loop_cost']:.3f}")
    assert after["closed_loop_cost"] < before["closed_loop_cost"]


@contextlib.contextmanager
def shrinking_radii(**learning_fields):
    """Tracking without contact penalties, 80-step episodes, believed radii 0.40 m (true 0.35),
    where shrinking them shortens the detour: the scenario, controller, runner, the radii's mask,
    theta and the batch of RL step 0 (learning seed 7)."""
    sc = load("tracking")
    sc = sc.replace(episode_steps=80, learning=dataclasses.replace(
        sc.learning, collision_penalty=0.0, violation_penalty=0.0, **learning_fields))
    ctrl = StochasticCbfMpc(sc, isolate=False)
    try:
        runner = SerialRunner(ScbfEnv(sc), ctrl)
        mask = ctrl.theta_layout.mask(["radius"])
        theta = ctrl.theta0.copy()
        theta[mask] = 0.40
        yield sc, ctrl, runner, mask, theta, learning.exploring_episodes(runner, sc, theta, 0, 7, sensitivities=False)
    finally:
        ctrl.close()


def test_a_step_that_buys_a_lower_J_with_contact_is_not_kept():
    """Shrinking the radii (shrinking_radii) lowers J and brings the robot into contact.
    Unguarded, the line search keeps that step; guarded (the default), it refuses it on the same
    episode."""
    with shrinking_radii(episodes_per_step=1) as (sc, ctrl, runner, mask, theta, batch):
        assert sc.learning.guard_failures
        J, failures = learning.batch_J(batch, sc.learning.discount), learning.failed_episodes(batch)
        assert failures == 0
        grad = mask.astype(float)                  # descent shrinks both radii
        free = learning.line_search(runner, ctrl, theta, grad, J, learning.TrustRegion(0.6, 0.01, 1.0), mask, 0, 7, sc)
        assert free.accepted and free.J < J and np.all(free.theta[mask] < 0.40) and free.failures is None
        guarded = learning.line_search(runner, ctrl, theta, grad, J, learning.TrustRegion(0.6, 0.01, 1.0), mask, 0,
                                       7, sc, failures=failures)
        assert not guarded.accepted and guarded.refused_for_failures >= 1      # it lowered J, and failed
        np.testing.assert_array_equal(guarded.theta, theta)
        assert guarded.J == J and guarded.failures == failures


def test_contact_risk_is_the_normal_tail_of_the_episodes_smallest_clearances():
    """contact_risk against scipy's normal distribution, and its floor on the spread."""
    import types

    import scipy.stats

    from scbf_mujoco.learning.optimiser import RISK_SD_FLOOR, contact_risk

    def batch(minima):
        return [types.SimpleNamespace(metrics={"min_clearance": m}) for m in minima]
    minima = np.array([0.021, 0.012, 0.030, 0.007, 0.018, 0.025])
    expected = scipy.stats.norm.cdf(0.0, loc=minima.mean(), scale=minima.std(ddof=1))
    assert contact_risk(batch(minima)) == pytest.approx(expected, rel=1e-12)
    same = [0.004] * 5                                   # no spread: the floor's
    assert contact_risk(batch(same)) == pytest.approx(scipy.stats.norm.cdf(0, 0.004, RISK_SD_FLOOR), rel=1e-12)
    assert contact_risk(batch([0.0, -0.002, 0.001])) > 0.5          # mean below zero: more likely than not
    assert contact_risk(batch([0.05])) == 0.0 and contact_risk(batch([-0.01])) == 1.0


def test_the_risk_guard_works_only_where_the_batch_shows_no_contact():
    """Tracking files without [learning] get the guard; it bounds the risk only while no episode
    of the batch fails (there the failure count already sees contacts), and never where the
    scenario sets guard_risk = 0 (the shipped sidewalk file)."""
    from scbf_mujoco.learning.optimiser import guards_risk
    from scbf_mujoco.problem.scenario import parse, to_dict
    unguarded = load("sidewalk")
    raw = to_dict(unguarded)
    del raw["learning"]
    derived = parse(raw, source="bare.toml")
    assert derived.learning.guard_risk == 0.01 and unguarded.learning.guard_risk == 0.0
    assert guards_risk(derived, 0) and not guards_risk(derived, 1) and not guards_risk(derived, 6)
    assert not guards_risk(unguarded, 0)
    assert guards_risk(load("tracking"), 0)


def test_a_step_that_brings_the_robot_close_enough_for_rare_contacts_is_not_kept():
    """Shrinking the radii (shrinking_radii) to 0.35 m lowers J without a contact on three
    episodes, so the failure guard keeps it; its episodes pass 5-13 mm from the obstacle, a
    contact risk of about 2%, past the bound of 1%: the risk guard refuses it and keeps the half
    step (0.375 m) instead."""
    from scbf_mujoco.learning.optimiser import contact_risk, parameter_scale
    with shrinking_radii(episodes_per_step=3, guard_risk=0.01) as (sc, ctrl, runner, mask, theta, batch):
        J, failures, risk = learning.batch_J(batch, sc.learning.discount), learning.failed_episodes(batch), \
            contact_risk(batch)
        assert failures == 0 and risk < 1e-6
        grad = mask.astype(float)                        # descent shrinks both radii
        t = 0.05 / (parameter_scale(ctrl.theta0)[mask][0] / np.sqrt(2.0))      # the first try: 0.35 m
        unguarded = learning.line_search(runner, ctrl, theta, grad, J, learning.TrustRegion(t, 0.01, 1.0), mask,
                                         0, 7, sc, failures=failures)
        np.testing.assert_allclose(unguarded.theta[mask], 0.35, atol=1e-9)
        assert unguarded.tries == 1 and unguarded.failures == 0 and unguarded.refused_for_risk == 0
        guarded = learning.line_search(runner, ctrl, theta, grad, J, learning.TrustRegion(t, 0.01, 1.0), mask,
                                       0, 7, sc, failures=failures, risk=risk)
        assert guarded.refused_for_risk == 1 and guarded.accepted and guarded.J < J
        np.testing.assert_allclose(guarded.theta[mask], 0.375, atol=1e-9)
        assert guarded.risk <= 0.01
