"""The stochastic CBF-MPC against independent references: scipy, Monte Carlo, finite differences."""

import os

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import scipy.stats
from helpers import failing

from scbf_mujoco.control import cbf
from scbf_mujoco.control.dynamics import (
    disturbed_step,
    lqr_gain,
    noise_gain,
    reference_frame_linearisation,
    rk4,
    rk4_unicycle,
)
from scbf_mujoco.control.inplace import InPlace
from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.control.theta import ThetaError, load_json, save_json, theta_layout
from scbf_mujoco.episodes.rollout import run_episode
from scbf_mujoco.problem.scenario import load
from scbf_mujoco.sim.env import ScbfEnv
from scbf_mujoco.sim.geometry import reference_error


@pytest.fixture(scope="module")
def planner():
    # these tests check solutions, not timing: a deadline that a loaded machine cannot miss
    return StochasticCbfMpc("path_planning", compiled=False, deadline_ms=2000.0)


@pytest.mark.parametrize("eps", [0.01, 0.05, 0.1, 0.3, 0.5, 0.9])
def test_backoffs_match_scipy(eps):
    gaussian = scipy.stats.norm.ppf(1 - eps)                      # P(N(0,1) > beta) = eps
    cantelli = scipy.optimize.brentq(lambda b: 1 / (1 + b * b) - eps, 0.0, 1e3)   # Cantelli bound = eps
    assert cbf.backoff(eps, "gaussian") == pytest.approx(gaussian, rel=1e-10, abs=1e-12)
    assert cbf.backoff(eps, "cantelli") == pytest.approx(cantelli, rel=1e-10)


@pytest.mark.parametrize("eps", [0.0, 1.0, -0.1, 1.5, float("nan"), "0.1"])
def test_backoff_rejects_bad_eps(eps):
    with pytest.raises(ValueError):
        cbf.backoff(eps, "cantelli")
    with pytest.raises(ValueError):
        cbf.backoff(0.1, "chebyshev")


def test_closed_form_rk4_is_rk4():
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    f = ca.Function("f", [x, u], [rk4(x, u, 0.1) - rk4_unicycle(x, u, 0.1)])
    rng = np.random.default_rng(0)
    for _ in range(20):
        assert np.max(np.abs(np.array(f(rng.normal(size=3), rng.normal(size=2))))) < 1e-14


@pytest.mark.parametrize("speed", [0.0, 0.01, 0.4, -0.3])
def test_noise_gain_is_the_jacobian_of_the_floored_model(speed):
    """G of (21c) against central differences: with floor 0 of (36)-(37) itself; with floor f of the
    model whose noise (37) scales with sqrt(v^2 + f^2) instead of |v|, so G Lambda G^T is the
    paper's times (v^2 + f^2) / v^2, and not zero at rest."""
    Ts, floor = 0.1, 0.05
    x, u, d_bar = np.array([0.3, -0.2, 0.7]), np.array([speed, 0.4]), np.array([0.01, -0.02, 0.03])
    Lambda = np.diag([0.04, 0.01, 0.01])

    def floored(d):
        gain = np.hypot(speed, floor)
        moved = u + speed * d_bar[:2] + gain * (d[:2] - d_bar[:2])
        return np.array(rk4_unicycle(x, moved, Ts)).ravel() + np.array([0.0, 0.0, Ts * gain * d[2]])

    def paper(d):
        return np.array(disturbed_step(x, u, d, Ts)).ravel()

    def central(fun, h=1e-6):
        return np.column_stack([(fun(d_bar + h * e) - fun(d_bar - h * e)) / (2 * h) for e in np.eye(3)])

    xs, us = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    G = {f: np.array(ca.Function("G", [xs, us], [noise_gain(xs, us, ca.DM(d_bar), Ts, f)])(x, u)) for f in (0.0, floor)}
    np.testing.assert_allclose(G[0.0], central(paper), atol=1e-9)
    np.testing.assert_allclose(G[floor], central(floored), atol=1e-9)
    spread = G[floor] @ Lambda @ G[floor].T
    if speed:
        np.testing.assert_allclose(spread, G[0.0] @ Lambda @ G[0.0].T * (speed ** 2 + floor ** 2) / speed ** 2,
                                   rtol=1e-9, atol=1e-15)
    else:
        assert np.all(G[0.0] == 0)
        assert spread[2, 2] >= (Ts * floor) ** 2 * Lambda[2, 2] * (1 - 1e-9)     # heading noise of (37) at speed f


def test_lqr_gain_matches_scipy_dare():
    A, B = reference_frame_linearisation(0.1, 0.4)
    Q, R = np.diag([1.0, 1.0, 0.5]), np.diag([1.0, 1.0])
    K, X = lqr_gain(A, B, Q, R)
    X_scipy = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_scipy = -np.linalg.solve(R + B.T @ X_scipy @ B, B.T @ X_scipy @ A)
    np.testing.assert_allclose(X, X_scipy, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(K, K_scipy, rtol=1e-8, atol=1e-12)
    assert np.all(np.abs(np.linalg.eigvals(A + B @ K)) < 1)


def test_cbf_gradient_and_kappa_prime_match_finite_differences():
    rng = np.random.default_rng(1)
    center, radius, coeffs = (1.0, -0.5), 0.45, [0.4, 0.02]
    xk, xn = ca.SX.sym("xk", 3), ca.SX.sym("xn", 3)
    value = ca.Function("v", [xk, xn], [cbf.cbf(xk, xn, center, radius, coeffs)])
    grad = ca.Function("C", [xk, xn], [cbf.cbf_gradient(xk, xn, center, radius, coeffs)])
    h = ca.SX.sym("h")
    kappa = ca.Function("k", [h], [cbf.kappa(h, coeffs)])
    kappa_prime = ca.Function("kp", [h], [cbf.kappa_prime(h, coeffs)])
    step = 1e-6
    for _ in range(10):
        a = rng.normal(size=3)
        b = a + rng.normal(scale=0.1, size=3)
        # C_i of eq. (20): the CBF's change when both x_k and x_{k+1} move by the same deviation
        fd = np.array([(float(value(a + step * e, b + step * e)) - float(value(a - step * e, b - step * e)))
                       / (2 * step) for e in np.eye(3)])
        np.testing.assert_allclose(np.array(grad(a, b)).ravel(), fd, rtol=1e-6, atol=1e-8)
        hv = rng.uniform(-2, 2)
        fd_k = (float(kappa(hv + step)) - float(kappa(hv - step))) / (2 * step)
        assert float(kappa_prime(hv)) == pytest.approx(fd_k, rel=1e-6)
        # eq. (7a) by hand
        def ha(x):
            return (x[0] - center[0]) ** 2 + (x[1] - center[1]) ** 2 - radius ** 2

        by_hand = ha(b) - ha(a) + coeffs[0] * ha(a) + coeffs[1] * ha(a) ** 3
        assert float(value(a, b)) == pytest.approx(by_hand, rel=1e-12)


def test_square_root_guard_is_finite_for_indefinite_covariance():
    C = ca.DM([[1.0, -2.0, 0.5]])
    indefinite = ca.DM(np.diag([-1.0, -0.5, 0.1]))
    margin = float(cbf.stochastic_margin(C, indefinite, 2.0))
    assert np.isfinite(margin) and margin >= 0
    S = ca.SX.sym("S", 3, 3)
    g = ca.Function("g", [S], [ca.jacobian(cbf.stochastic_margin(C, S, 2.0), ca.vec(S))])
    assert np.all(np.isfinite(np.array(g(indefinite))))


def test_covariance_propagation_matches_monte_carlo_of_linearised_model(planner):
    """Sigma_k of the solved NLP (21c) against deviations sampled through the linearised closed loop."""
    ctrl = planner
    ctrl.reset()
    solution = ctrl.solve(np.array([0.3, -0.2, 0.2]), 0.0)
    assert solution.stats.success
    theta = ctrl.theta0
    lay = ctrl.theta_layout
    Lambda = np.diag(theta[lay.index("Lambda")])
    d_bar = theta[lay.index("d_bar")]
    K = ctrl.ocp.K + theta[lay.index("K_hat")].reshape(2, 3)
    p = solution.p
    N = ctrl.horizon
    x_ref = ctrl.ocp.unpack_parameters(p)[1]
    x, d = ca.SX.sym("x", 3), ca.SX.sym("d", 3)
    ubar = ca.SX.sym("ubar", 2)
    xr = ca.SX.sym("xr", 3)
    step = ca.Function("F", [x, ubar, d, xr],
                       [disturbed_step(x, ubar + K @ reference_error(x, xr), d, ctrl.scenario.Ts)])

    def numeric_jacobian(fun, z, eps=1e-6):
        return np.column_stack([(np.array(fun(z + eps * e)).ravel() - np.array(fun(z - eps * e)).ravel()) / (2 * eps)
                                for e in np.eye(z.size)])

    rng = np.random.default_rng(2)
    samples = 40000
    dev = np.zeros((samples, 3))
    poses = solution.poses
    ubars = solution.inputs - np.array([K @ np.array(reference_error(poses[k], x_ref[k])).ravel() for k in range(N)])
    for k in range(6):
        A = numeric_jacobian(lambda z: step(z, ubars[k], d_bar, x_ref[k]), poses[k])
        G = numeric_jacobian(lambda z: step(poses[k], ubars[k], z, x_ref[k]), d_bar)
        noise = rng.multivariate_normal(np.zeros(3), Lambda, size=samples)
        dev = dev @ A.T + noise @ G.T
        empirical = np.cov(dev.T)
        predicted = solution.covariances[k + 1]
        # sampling error of a covariance entry ~ sqrt((S_ii S_jj + S_ij^2) / n)
        tol = 5 * np.sqrt((np.outer(np.diag(predicted), np.diag(predicted)) + predicted ** 2) / samples)
        assert np.all(np.abs(empirical - predicted) <= tol + 1e-12), (k, empirical, predicted)


def test_fatrop_and_ipopt_agree(planner):
    x = np.array([0.8, 0.3, -0.1])
    ipopt = StochasticCbfMpc("path_planning", solver="ipopt", compiled=False, deadline_ms=2000.0)   # cold IPOPT: ~60 ms
    a = planner.solve(x, 1.0)
    b = ipopt.solve(x, 1.0)
    assert a.stats.solver == "fatrop" and b.stats.solver == "ipopt"
    np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-4)


def test_fallbacks_when_solvers_are_made_to_fail(planner):
    ctrl = planner
    ctrl.reset()
    x = np.array([0.0, 0.0, 0.0])
    u = ctrl.act(x, 0.0)
    assert ctrl.last_solution.stats.solver == "fatrop" and not ctrl.last_solution.stats.fallback
    plan = ctrl.last_solution.inputs.copy()
    with failing(ctrl, "fatrop"):
        u_ipopt = ctrl.act(x, 0.0)
        st = ctrl.last_solution.stats
        assert st.solver == "ipopt" and st.fallback and st.success
        assert st.attempts == ("fatrop:failed", "ipopt:success")
        np.testing.assert_allclose(u_ipopt, u, atol=1e-4)
    with failing(ctrl, "fatrop", "ipopt"):
        ctrl.act(x, 0.0)                                   # ipopt's plan becomes the previous plan
        u_last = ctrl.act(x, 0.1)
        st = ctrl.last_solution.stats
        assert st.solver == "previous_plan" and st.fallback and not st.success
        assert np.all(np.isfinite(u_last))
    ctrl.reset()
    with failing(ctrl, "fatrop", "ipopt"):
        u_first = ctrl.act(x, 0.0)                         # no plan yet: the pre-stabilising feedback
        assert ctrl.last_solution.stats.solver == "previous_plan"
        low, high = ctrl.scenario.inputs.low, ctrl.scenario.inputs.high
        assert np.all(u_first >= low) and np.all(u_first <= high)
    assert plan.shape == (ctrl.horizon, 2)


def test_closed_loop_episode_has_no_nan(planner):
    env = ScbfEnv("path_planning", episode_steps=60)
    episode = run_episode(env, planner, seed=5)
    assert episode.poses.shape == (61, 3) and episode.inputs.shape == (60, 2)
    assert np.all(np.isfinite(episode.poses)) and np.all(np.isfinite(episode.inputs))
    m = episode.metrics
    for key in ("collision_steps", "min_clearance", "final_distance", "closed_loop_cost", "solve_ms_median",
                "solve_ms_p95", "fallbacks"):
        assert np.isfinite(m[key])
    assert m["fallbacks"] <= 3
    low, high = planner.scenario.inputs.low, planner.scenario.inputs.high
    assert np.all(episode.policy_inputs >= np.array(low) - 1e-6)
    assert np.all(episode.policy_inputs <= np.array(high) + 1e-6)
    # the robot made progress towards the goal
    goal = np.array(planner.scenario.task.goal)
    assert np.linalg.norm(episode.poses[-1, :2] - goal) < np.linalg.norm(episode.poses[0, :2] - goal) - 1.0


def test_theta_layout_and_json_round_trip(tmp_path, planner):
    lay = theta_layout(load("tracking"))
    assert lay.size == len(set(lay.names))
    assert np.all(lay.lower <= lay.initial) and np.all(lay.initial <= lay.upper)
    assert np.all(lay.lower[lay.index("kappa")] > 0) and np.all(lay.upper[lay.index("kappa")] <= 1)
    assert np.all(lay.lower[lay.index("Lambda")] > 0) and np.all(lay.lower[lay.index("radius")] > 0)
    np.testing.assert_allclose(lay.initial[lay.index("Lambda")], [0.09, 0.16, 0.16])
    assert np.all(lay.initial[lay.index("d_bar")] == 0) and np.all(lay.initial[lay.index("M")] == 0)
    theta = lay.project(lay.initial + np.random.default_rng(0).normal(size=lay.size))
    path = save_json(tmp_path / "theta.json", lay, theta)
    np.testing.assert_array_equal(load_json(path, lay), theta)
    import json
    data = json.loads(path.read_text())
    del data["theta"]["radius_0"]
    (tmp_path / "missing.json").write_text(json.dumps(data))
    with pytest.raises(ThetaError, match="missing entries radius_0"):
        load_json(tmp_path / "missing.json", lay)
    data["theta"]["radius_0"] = 99.0
    (tmp_path / "bounds.json").write_text(json.dumps(data))
    with pytest.raises(ThetaError, match="radius_0 = 99 is outside its bounds"):
        load_json(tmp_path / "bounds.json", lay)
    data["theta"]["radius_0"] = 0.3
    data["theta"]["colour"] = 1.0
    (tmp_path / "extra.json").write_text(json.dumps(data))
    with pytest.raises(ThetaError, match="unknown entries colour"):
        load_json(tmp_path / "extra.json", lay)
    ctrl = planner
    assert ctrl.theta_names == list(theta_layout(ctrl.scenario).names)
    lo, hi = ctrl.theta_bounds
    assert lo.shape == hi.shape == ctrl.theta0.shape


def test_compiled_callbacks_give_the_same_solution(tmp_path, monkeypatch):
    from scbf_mujoco.control import codegen
    monkeypatch.setenv("SCBF_MUJOCO_CACHE", str(tmp_path))
    monkeypatch.setenv("SCBF_MUJOCO_CFLAGS", codegen.DEFAULT_CFLAGS)        # the shipped flags, not the suite's
    x = np.array([0.5, 0.1, 0.0])
    compiled = StochasticCbfMpc("path_planning", horizon=5, compiled=True)
    plain = StochasticCbfMpc("path_planning", horizon=5, compiled=False)
    assert list(tmp_path.glob("nlp_*.so"))
    # The compiled callbacks have their common subexpressions merged: the same operations on the
    # same numbers, so the solve is the interpreted one to the last bit.
    a, b = compiled.solve(x, 0.0), plain.solve(x, 0.0)
    assert a.stats.success and b.stats.success
    np.testing.assert_array_equal(a.w, b.w)
    np.testing.assert_array_equal(a.lam_g, b.lam_g)
    # A cached library is found from what determines it, without writing any C code again.
    def no_code_generation(*args):
        raise AssertionError("C code was generated for a library in the cache")
    compiled.act(x, 0.0)
    jacobian = compiled.last_policy_jacobian()[0]          # compiles the sensitivity into the cache
    from scbf_mujoco.control import sensitivity
    monkeypatch.setattr(codegen, "_merged", no_code_generation)
    monkeypatch.setattr(ca.CodeGenerator, "generate", no_code_generation)
    monkeypatch.setattr(sensitivity, "_kkt_functions", no_code_generation)    # nor the symbolic KKT system built
    again = StochasticCbfMpc("path_planning", horizon=5, compiled=True)
    np.testing.assert_array_equal(again.solve(x, 0.0).w, a.w)
    again.act(x, 0.0)
    np.testing.assert_array_equal(again.last_policy_jacobian()[0], jacobian)
    for ctrl in (compiled, plain, again):
        ctrl.close()


def test_native_code_is_cached_per_processor_and_portable_code_is_not(monkeypatch):
    from scbf_mujoco.control import codegen
    native, portable = codegen.DEFAULT_CFLAGS.split(), codegen.PORTABLE_CFLAGS.split()
    here = codegen.cache_key(b"int f;", native)
    assert here == codegen.cache_key(b"int f;", native) != codegen.cache_key(b"int g;", native)
    assert here != codegen.cache_key(b"int f;", portable)
    portable_here = codegen.cache_key(b"int f;", portable)
    monkeypatch.setattr(codegen, "processor_identity", lambda: "model name : another processor")
    assert codegen.cache_key(b"int f;", native) != here                  # another processor, another library
    assert codegen.cache_key(b"int f;", portable) == portable_here       # portable code is shared


def test_in_place_evaluation_equals_a_keyword_call():
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    f = ca.Function("f", [x, y], [ca.vertcat(ca.horzcat(x[0] * y[0], ca.sin(x[1])), ca.horzcat(x[2], y[1] ** 2)),
                                  ca.dot(x, x)], ["x", "y"], ["m", "s"])
    call = InPlace(f, defaults={"y": 2.0})
    rng = np.random.default_rng(0)
    for _ in range(3):
        xv = rng.normal(size=3)
        out = call(x=xv)
        m, s = f(xv, np.full(2, 2.0))
        np.testing.assert_array_equal(call.dense("m"), np.asarray(m))      # column-major nonzeros, reshaped
        assert out["s"][0] == float(s)
    with pytest.raises(ValueError, match="contiguous float64 vector of 3"):
        InPlace(f, arrays={"x": np.zeros(4)})
    # a failed evaluation raises as a keyword call does (the KKT solve of (34) relies on it)
    A, b = ca.MX.sym("A", 2, 2), ca.MX.sym("b", 2)
    solve = InPlace(ca.Function("solve", [A, b], [ca.solve(A, b, "qr")], ["A", "b"], ["x"]))
    np.testing.assert_array_equal(solve(A=np.eye(2).ravel(), b=np.ones(2))["x"], np.ones(2))
    with pytest.raises(RuntimeError, match="evaluation of solve failed"):
        solve(A=np.zeros(4), b=np.ones(2))


def test_nlp_solve_in_place_equals_a_keyword_call(planner):
    solver = planner.solvers["fatrop"]
    x = np.array([0.5, 0.1, 0.0])
    p = planner.parameters(x, 0.0, planner.theta0)
    guess = np.asarray(planner.ocp.initial_guess(p)).ravel()
    attempt = solver.solve(guess, p, 2.0, clock="cpu")
    out = solver.solver(x0=guess, p=p, lbg=planner.ocp.lbg, ubg=planner.ocp.ubg)
    assert attempt.success
    np.testing.assert_array_equal(attempt.x, np.asarray(out["x"]).ravel())
    np.testing.assert_array_equal(attempt.lam_g, np.asarray(out["lam_g"]).ravel())
    np.testing.assert_array_equal(attempt.g, np.asarray(out["g"]).ravel())


def test_structured_and_straightforward_formulations_agree():
    """Sigma as stage states (FATROP) and Sigma eliminated (Opti/IPOPT): the same scheme (21)."""
    from scbf_mujoco.control.straightforward import StraightforwardMpc
    ctrl = StochasticCbfMpc("tracking", horizon=10, compiled=False)
    naive = StraightforwardMpc(StochasticCbfMpc("tracking", horizon=10, compiled=False))
    theta = ctrl.theta_layout.project(ctrl.theta0 + 0.01)
    for x, t in [(np.array([1.6, 0.02, 0.1]), 2.7), (np.array([4.0, -0.1, -0.2]), 8.4)]:
        ctrl.reset()
        u_structured = ctrl.act(x, t, theta)
        naive.reset()
        u_naive = naive.act(x, t, theta)
        assert naive.last_stats.success and ctrl.last_stats.success
        np.testing.assert_allclose(u_structured, u_naive, atol=2e-4)


def test_initial_covariance_sigma_hat_enters_the_first_stage():
    """Sigma_0 = Sigma_hat (21c): a nonzero initial uncertainty propagates and raises the back-off."""
    import dataclasses
    sc = load("path_planning")
    hat = (0.01, 0.02, 0.005)
    uncertain = sc.replace(controller=dataclasses.replace(sc.controller, sigma_hat=hat))
    a = StochasticCbfMpc(sc, horizon=8, compiled=False).solve(np.array([1.0, -0.3, 0.0]), 0.0)
    b = StochasticCbfMpc(uncertain, horizon=8, compiled=False).solve(np.array([1.0, -0.3, 0.0]), 0.0)
    assert a.stats.success and b.stats.success
    np.testing.assert_allclose(np.diag(b.covariances[0]), hat, atol=1e-8)
    # the initial uncertainty adds Phi Sigma_hat Phi^T (PSD) along the horizon: more total variance
    assert np.all([np.trace(b.covariances[k]) > np.trace(a.covariances[k]) for k in range(1, 9)])


def test_every_controller_satisfies_the_protocol_and_runs_an_episode():
    """One interface (reset, act, last_stats, last_plan): the rollout never asks which controller it holds."""
    from scbf_mujoco.control.controller import Controller, DifferentiableController
    from scbf_mujoco.control.straightforward import StraightforwardMpc
    from scbf_mujoco.episodes.rollout import run_episode
    from scbf_mujoco.sim.env import ScbfEnv

    mpc = StochasticCbfMpc("tracking", horizon=10, compiled=False)
    naive = StraightforwardMpc(StochasticCbfMpc("tracking", horizon=10, compiled=False))
    assert isinstance(mpc, DifferentiableController) and isinstance(naive, Controller)
    assert not isinstance(naive, DifferentiableController)
    env = ScbfEnv("tracking")
    for controller in (mpc, naive):
        controller.reset()
        assert controller.last_stats is None and controller.last_plan is None
        episode = run_episode(env, controller, seed=3, steps=5)
        assert len(episode.stats) == 5 and all(s.success for s in episode.stats)
        assert controller.last_plan.shape == (11, 3)
    with pytest.raises(TypeError, match="derivative"):
        run_episode(env, naive, seed=3, steps=2, sensitivities=True)
    jac, ok = mpc.last_policy_jacobian()
    assert ok and jac.shape == (2, mpc.theta_layout.size)


def test_parameter_vector_packs_and_unpacks(planner):
    """p = [x0, x_ref, u_ref, obstacles, beta, theta]: unpacking inverts packing, for NumPy and CasADi symbols."""
    ocp = planner.ocp
    N = planner.horizon
    rng = np.random.default_rng(0)
    x0, x_ref, u_ref, theta = rng.normal(size=3), rng.normal(size=(N + 1, 3)), rng.normal(size=(N, 2)), planner.theta0
    obstacles = rng.normal(size=(ocp.n_obs, 6))
    beta = 0.75
    p = ocp.pack_parameters(x0, x_ref, u_ref, obstacles, theta, beta)
    assert p.size == ocp.p.numel()
    for packed, unpacked in zip((x0, x_ref, u_ref, obstacles, beta, theta), ocp.unpack_parameters(p), strict=True):
        np.testing.assert_array_equal(packed, unpacked)
    assert ocp.unpack_parameters(ocp.pack_parameters(x0, x_ref, u_ref, obstacles, theta))[4] == ocp.beta
    symbolic = ocp.unpack_parameters(ocp.p)
    f = ca.Function("unpack", [ocp.p], list(symbolic))
    x0_s, x_ref_s, u_ref_s, obstacles_s, beta_s, theta_s = (np.array(v) for v in f(p))
    np.testing.assert_array_equal(x_ref_s.T, x_ref)
    np.testing.assert_array_equal(u_ref_s.T, u_ref)
    np.testing.assert_array_equal(obstacles_s.T, obstacles)
    assert beta_s.item() == beta
    np.testing.assert_array_equal(theta_s.ravel(), theta)


def test_a_controller_about_to_learn_compiles_its_derivative_beside_its_nlp(tmp_path, monkeypatch):
    """``differentiable=True``: both libraries are started before either is waited for (two gcc
    processes at once), and the derivative is the one compiled after the NLP's, to the last bit."""
    from scbf_mujoco.control import codegen
    monkeypatch.setenv("SCBF_MUJOCO_CACHE", str(tmp_path / "after"))
    x = np.array([0.5, 0.1, 0.0])
    after = StochasticCbfMpc("path_planning", horizon=5, compiled=True)
    solution = after.solve(x, 0.0)
    expected = after.policy_jacobian_of(solution)[0]
    after.close()

    events = []
    start, wait = codegen.start_build, codegen.LibraryBuild.wait
    monkeypatch.setattr(codegen, "start_build",
                        lambda prefix, *a: events.append(("start", prefix)) or start(prefix, *a))
    monkeypatch.setattr(codegen.LibraryBuild, "wait",
                        lambda self: events.append(("wait", self.library.name.rsplit("_", 1)[0])) or wait(self))
    monkeypatch.setenv("SCBF_MUJOCO_CACHE", str(tmp_path / "beside"))
    beside = StochasticCbfMpc("path_planning", horizon=5, compiled=True, differentiable=True)
    assert events[:3] == [("start", "nlp"), ("start", "policy_jacobian"), ("wait", "nlp")], events
    again = beside.solve(x, 0.0)
    np.testing.assert_array_equal(again.w, solution.w)
    np.testing.assert_array_equal(beside.policy_jacobian_of(again)[0], expected)
    beside.close()
    assert [p.name for p in sorted((tmp_path / "beside").glob("*.so"))] == \
        [p.name for p in sorted((tmp_path / "after").glob("*.so"))]


def test_processes_that_need_one_library_at_once_compile_it_once(tmp_path):
    """Four processes ask for the same uncached library together (as the workers of one run do):
    one compiles it, the others wait for it, and all load it."""
    import subprocess
    import sys

    script = (
        "import casadi as ca\n"
        "from scbf_mujoco.control import codegen\n"
        "def build():\n"
        "    x = ca.SX.sym('x', 40)\n"
        "    y = x\n"
        "    for k in range(60):\n"
        "        y = ca.sin(y * 1.01 + k) + ca.cos(ca.mtimes(ca.DM.ones(40, 40), y) / 40)\n"
        "    return ca.Function('busy', [x], [ca.sum1(y), ca.jacobian(ca.sum1(y), x)])\n"
        "f = codegen.compiled_function_of('busy', b'one-library-test', build)\n"
        "print(float(f(ca.DM.ones(40))[0]))\n")
    env = {**os.environ, "SCBF_MUJOCO_CACHE": str(tmp_path), "SCBF_MUJOCO_COMPILE": "1"}
    procs = [subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(4)]
    results = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err[-1000:] for _, err in results]
    assert len({out for out, _ in results}) == 1 and np.isfinite(float(results[0][0]))
    assert sum("compiling busy once" in err for _, err in results) == 1
    assert len(list(tmp_path.glob("busy_*.so"))) == 1


def test_the_interpreted_policy_jacobian_is_built_once_and_loaded_from_the_cache(tmp_path, monkeypatch):
    """Built once, the interpreted KKT derivative (34) is kept in the cache serialized; the next
    controller loads it without building the KKT system and gets the same derivative to the last
    bit; a damaged file is built again, and a cache that cannot be written costs only the build."""
    from scbf_mujoco.control import sensitivity

    cache = tmp_path / "cache"
    monkeypatch.setenv("SCBF_MUJOCO_CACHE", str(cache))
    built = StochasticCbfMpc("tracking", compiled=False)
    solution = built.solve(np.array([0.3, 0.2, 0.1]), 0.0)
    built.prepare_sensitivity()
    stored = list(cache.glob("policy_jacobian_*.casadi"))
    assert len(stored) == 1
    expected = built.policy_jacobian_of(solution)[0]
    assert np.all(np.isfinite(expected)) and np.abs(expected).max() > 0

    def derivative(where, *, builds: bool) -> np.ndarray:
        controller = StochasticCbfMpc("tracking", compiled=False)
        with monkeypatch.context() as patch:
            patch.setenv("SCBF_MUJOCO_CACHE", str(where))
            if not builds:
                def no_build(ocp):
                    raise AssertionError("the KKT system was built, not loaded")
                patch.setattr(sensitivity, "_jacobian_function", no_build)
            controller.prepare_sensitivity()
        return controller.policy_jacobian_of(solution)[0]

    np.testing.assert_array_equal(derivative(cache, builds=False), expected)
    stored[0].write_bytes(stored[0].read_bytes()[:1000])            # damaged
    np.testing.assert_array_equal(derivative(cache, builds=True), expected)
    np.testing.assert_array_equal(derivative(cache, builds=False), expected)   # written whole again
    (tmp_path / "a-file").write_text("")
    unwritable = tmp_path / "a-file" / "cache"                      # no folder can be made there
    np.testing.assert_array_equal(derivative(unwritable, builds=True), expected)


def test_at_rest_at_the_goal_a_solve_needs_at_most_15_iterations():
    """The speed target at rest (docs/speed.md): once the robot stands at the goal of forest_sparse,
    v = 0 and, in the paper's model, the noise of (37) and with it every chance row's sqrt(C Sigma
    C^T) vanish, where the square root's slope is infinite. With the noise held at its speed floor
    the solves at rest take a median of at most 15 FATROP iterations and none needs IPOPT; the
    paper's model (floor 0) is the control that shows the check can fail (a median of 24-28, with
    IPOPT rescues, on the first three episodes of evaluation seed 9)."""
    import dataclasses

    from scbf_mujoco.episodes.seeds import evaluation_seeds

    def at_rest(floor: float) -> tuple[list[int], set[str]]:
        sc = load("forest_sparse")
        sc = sc.replace(controller=dataclasses.replace(sc.controller, noise_speed_floor=floor))
        controller = StochasticCbfMpc(sc, compiled=False)
        try:
            episode = run_episode(ScbfEnv(sc), controller, seed=evaluation_seeds(9, 1)[0])
        finally:
            controller.close()
        rest = [s.iterations for u, s in zip(episode.inputs, episode.stats) if abs(u[0]) < 0.02]
        return rest, {s.solver for s in episode.stats}

    rest, solvers = at_rest(load("forest_sparse").controller.noise_speed_floor)
    assert len(rest) >= 30                               # the robot stands at the goal for 3 s or more
    assert np.median(rest) <= 15 and solvers == {"fatrop"}
    paper_rest, paper_solvers = at_rest(0.0)
    assert np.median(paper_rest) > 15 and "ipopt" in paper_solvers
