"""The calibrated chance constraint: the one-step variance of (7a) against Monte Carlo of the
nominal model, the conformal quantile against its coverage guarantee, the chance records against
the condition recomputed by hand, and a fit that the controller then reads from its scenario."""

import json

import casadi as ca
import numpy as np
import pytest

from scbf_mujoco.control.dynamics import disturbed_step
from scbf_mujoco.control.mpc import ACTIVE_RESIDUAL, StochasticCbfMpc, fitted_beta
from scbf_mujoco.control.ocp import split_theta
from scbf_mujoco.episodes.rollout import run_episode
from scbf_mujoco.learning import calibration
from scbf_mujoco.problem.scenario import load, parse, to_dict
from scbf_mujoco.reporting.calibration import calibration_figure
from scbf_mujoco.sim.env import ScbfEnv
from scbf_mujoco.sim.geometry import reference_error

SLOW_OK = {"compiled": False, "deadline_ms": 5000.0, "isolate": False}   # solutions, not timing
DRAWS = 10_000
# path planning as far as past both obstacles (x = 1.8 and 3.5 m, passed by steps 20 and 40; the
# goal is at 5 m): the chance constraint is active between them
PASSING = load("path_planning").replace(episode_steps=45)


def closed_loop_step(ctrl: StochasticCbfMpc) -> ca.Function:
    """x+ = f(x, u_bar + K_theta e(x, x_ref), d) of the nominal model (21b), mapped over DRAWS columns."""
    x, ubar, xr, d = ca.SX.sym("x", 3), ca.SX.sym("ubar", 2), ca.SX.sym("xr", 3), ca.SX.sym("d", 3)
    theta = ca.SX.sym("theta", ctrl.theta_layout.size)
    K_theta = ca.DM(ctrl.ocp.K) + split_theta(theta, ctrl.theta_layout, ctrl.ocp.n_obs).K_hat
    step = disturbed_step(x, ubar + K_theta @ reference_error(x, xr), d, ctrl.scenario.Ts)
    return ca.Function("step", [x, ubar, xr, d, theta], [step]).map(DRAWS)


def condition_samples(ctrl, solution, k: int, rng) -> np.ndarray:
    """Monte Carlo of (7a) at stage k of a plan, per slot (DRAWS, M): the nominal model from x_0 with
    d ~ N(d_bar, Lambda) at every step and the plan's feedforward, feedback on the sampled error."""
    p = solution.p
    _, x_ref, _, obstacles, _, theta = ctrl.ocp.unpack_parameters(p)
    lay = ctrl.theta_layout
    d_bar, lam = theta[lay.index("d_bar")], theta[lay.index("Lambda")]
    step = closed_loop_step(ctrl)
    ubar = solution.w[ctrl.ocp.control_index[:, :2]]
    x = np.repeat(p[:3, None], DRAWS, axis=1)
    for j in range(k + 1):
        if j == k:
            x_k = x.copy()
        d = d_bar[:, None] + np.sqrt(lam)[:, None] * rng.standard_normal((3, DRAWS))
        x = np.asarray(step(x, ubar[j], x_ref[j], d, theta))
    kappa = theta[lay.index("kappa")].reshape(ctrl.ocp.n_obs, -1)
    radius = theta[lay.index("radius")] + ctrl.footprint
    Ts = ctrl.scenario.Ts
    out = []
    for i, slot in enumerate(obstacles):
        c_k, c_next = slot[:2] + k * Ts * slot[2:4], slot[:2] + (k + 1) * Ts * slot[2:4]
        h_k = (x_k[0] - c_k[0]) ** 2 + (x_k[1] - c_k[1]) ** 2 - radius[i] ** 2
        h_next = (x[0] - c_next[0]) ** 2 + (x[1] - c_next[1]) ** 2 - radius[i] ** 2
        out.append(h_next - h_k + kappa[i, 0] * h_k + kappa[i, 1] * h_k ** 3)
    return np.array(out).T


def test_one_step_std_of_the_condition_matches_monte_carlo_near_an_obstacle():
    """At 5 states of a closed loop near an obstacle, moving: the predicted standard deviation of
    (7a) within 10% of 10,000 draws at stage 0 and within 20% at stage 5."""
    ctrl = StochasticCbfMpc("path_planning", variance="one_step", backoff="gaussian", **SLOW_OK)
    env = ScbfEnv(ctrl.scenario)
    pose, info = env.reset(seed=11)
    states, clearance = [], np.inf
    for k in range(60):
        u = ctrl.act(pose, k * ctrl.scenario.Ts, None, info["obstacles"])
        if u[0] > 0.2 and clearance < 1.0 and k % 3 == 0:
            states.append((pose.copy(), k * ctrl.scenario.Ts))
        pose, _, _, _, info = env.step(u)
        clearance = info["min_clearance"]
    assert len(states) >= 5, "the episode never came near an obstacle"
    rng = np.random.default_rng(0)
    for pose, t in states[:5]:
        solution = ctrl.solve(pose, t)
        _, stds = (np.asarray(v) for v in ctrl.ocp.chance(solution.w, solution.p))
        nearest = int(np.argmin(np.asarray(ctrl.ocp.chance(solution.w, solution.p)[0])[0]))
        for k, tolerance in ((0, 0.10), (5, 0.20)):
            sample_std = condition_samples(ctrl, solution, k, rng)[:, nearest].std(ddof=1)
            assert stds[k, nearest] == pytest.approx(sample_std, rel=tolerance), (pose, k)
        assert stds[0, nearest] > 3e-3                 # moving: well above the floor (1e-3)
    ctrl.close()


def test_at_rest_the_standard_deviation_is_that_of_the_noise_at_the_speed_floor():
    """The noise of (37) is multiplicative in v. With the paper's model (noise_speed_floor = 0) a
    robot at rest has no variance and its one-step standard deviation is CONDITION_STD_FLOOR; with
    the default floor f it is that of the model whose noise scales with sqrt(v^2 + f^2): against
    10,000 draws of that model at the goal, within 10% (the std floor taken out in quadrature)."""
    import dataclasses

    from scbf_mujoco.control.cbf import CONDITION_STD_FLOOR
    from scbf_mujoco.control.dynamics import rk4_unicycle

    sc = load("path_planning")
    goal = np.array([*sc.task.goal, 0.0])
    paper = sc.replace(controller=dataclasses.replace(sc.controller, noise_speed_floor=0.0))
    for scenario in (paper, sc):
        ctrl = StochasticCbfMpc(scenario, variance="one_step", backoff="gaussian", **SLOW_OK)
        solution = ctrl.solve(goal, 30.0)                  # long past the reference's end: it stays put
        values, stds = (np.asarray(v) for v in ctrl.ocp.chance(solution.w, solution.p))
        u0 = solution.inputs[0]
        assert abs(u0[0]) < 1e-3
        floor = scenario.controller.noise_speed_floor
        if floor == 0.0:
            assert stds[0].min() == pytest.approx(CONDITION_STD_FLOOR, rel=1e-3)
            continue
        _, _, _, obstacles, _, theta = ctrl.ocp.unpack_parameters(solution.p)
        lay = ctrl.theta_layout
        d_bar, lam = theta[lay.index("d_bar")], theta[lay.index("Lambda")]
        kappa = theta[lay.index("kappa")].reshape(ctrl.ocp.n_obs, -1)
        radius = theta[lay.index("radius")] + ctrl.footprint
        rng = np.random.default_rng(3)
        d = d_bar[:, None] + np.sqrt(lam)[:, None] * rng.standard_normal((3, DRAWS))
        gain, Ts = np.hypot(u0[0], floor), scenario.Ts
        x1 = np.column_stack([np.asarray(rk4_unicycle(goal, u0 + u0[0] * d_bar[:2] + gain * (d[:2, j] - d_bar[:2]),
                                                      Ts)).ravel() for j in range(DRAWS)])
        x1[2] += Ts * gain * d[2]
        for i, slot in enumerate(obstacles):
            h0 = (goal[0] - slot[0]) ** 2 + (goal[1] - slot[1]) ** 2 - radius[i] ** 2
            h1 = (x1[0] - slot[0]) ** 2 + (x1[1] - slot[1]) ** 2 - radius[i] ** 2
            c0 = h1 - h0 + kappa[i, 0] * h0 + kappa[i, 1] * h0 ** 3
            predicted = np.sqrt(stds[0, i] ** 2 - CONDITION_STD_FLOOR ** 2)
            assert predicted > 1e-3 and predicted == pytest.approx(c0.std(ddof=1), rel=0.10), i
        ctrl.close()


@pytest.mark.parametrize("eps", [0.05, 0.1, 0.3])
def test_conformal_quantile_covers_between_one_minus_eps_and_that_plus_one_over_n_plus_one(eps):
    """Split conformal's guarantee, checked by Monte Carlo with exchangeable (i.i.d.) scores."""
    rng = np.random.default_rng(1)
    n, trials = 60, 4000
    covered = []
    for _ in range(trials):
        s = rng.standard_t(4, size=n + 1)
        covered.append(s[-1] <= calibration.conformal_quantile(s[:-1], eps))
    coverage, mc = np.mean(covered), 3 * np.sqrt(eps * (1 - eps) / trials)
    assert 1 - eps - mc <= coverage <= 1 - eps + 1 / (n + 1) + mc


def test_too_few_scores_for_an_eps_is_a_clear_error():
    with pytest.raises(ValueError, match="too few for eps = 0.05"):
        calibration.conformal_quantile(np.zeros(10), 0.05)


def test_chance_records_are_the_condition_at_the_realised_poses():
    ctrl = StochasticCbfMpc("path_planning", variance="one_step", backoff="gaussian", **SLOW_OK)
    ep = run_episode(ScbfEnv(ctrl.scenario), ctrl, seed=3, steps=30)
    assert ep.chance.shape == (30, 7, 2)
    theta = ctrl.theta0
    k1, k3 = theta[ctrl.theta_layout.index("kappa")][:2]
    o = ctrl.scenario.obstacles[0]
    r = theta[ctrl.theta_layout.index("radius")][0] + ctrl.footprint

    def h(p):
        return (p[0] - o.center[0]) ** 2 + (p[1] - o.center[1]) ** 2 - r ** 2

    for k in (0, 10, 29):
        hk = h(ep.poses[k])
        planned, realised, std, active, used, slack_used, speed = ep.chance[k, :, 0]
        assert speed == pytest.approx(np.hypot(*(ep.poses[k + 1][:2] - ep.poses[k][:2])) / ctrl.scenario.Ts,
                                      rel=1e-9)
        assert realised == pytest.approx(h(ep.poses[k + 1]) - hk + k1 * hk + k3 * hk ** 3, rel=1e-9)
        assert planned == pytest.approx(h(ep.predicted_next[k]) - hk + k1 * hk + k3 * hk ** 3, rel=1e-9)
        assert used == 1.0 and std > 0
        if active:                                      # at its bound: planned = beta sigma (no slack)
            assert planned <= ctrl.beta * std + ACTIVE_RESIDUAL + 1e-9
    planned, std, slack_used = ep.chance[:, 0, 0], ep.chance[:, 2, 0], ep.chance[:, 5, 0]
    assert np.array_equal(slack_used > 0, planned - ctrl.beta * std < -ACTIVE_RESIDUAL)
    # inside the safe set's boundary, facing the obstacle: no input meets (21d), the NLP's own
    # stage-0 slack is positive, and the record says the slack was used; far away neither
    inside = np.array([o.center[0] - 0.8 * r, o.center[1], 0.0])
    ctrl.reset()
    solution = ctrl.solve(inside, 0.0)
    record = ctrl.chance_record(solution, solution.poses[1])
    assert solution.stats.success and solution.slacks[0].max() > 1e-3 and record[5, 0] == 1.0
    ctrl.reset()
    far = ctrl.solve(np.array([o.center[0] - 3 * r, o.center[1], 0.0]), 0.0)
    assert ctrl.chance_record(far, far.poses[1])[5, 0] == 0.0
    ctrl.close()


def test_a_cell_splits_its_active_pairs_by_slack_and_by_whether_the_robot_moved():
    """A study cell's counts recomputed from the episodes' raw records and poses: active pairs
    met without slack plus those with it are all of them, and the moving ones are those whose
    robot covered at least MOVING_SPEED x Ts over the step."""
    seeds = [1, 2, 3]                                           # 4 active pairs, 3 of them violated
    episodes = calibration.play(PASSING.replace(epsilon=0.3), "scbf-onestep", seeds, workers=1)
    row = calibration.cell_row(PASSING.replace(epsilon=0.3), "scbf-onestep", None, episodes)
    active = violated = moving = moving_violated = 0
    for ep in episodes:
        speed = np.hypot(*(np.diff(ep.poses[:, :2], axis=0).T)) / PASSING.Ts
        for k in range(len(ep.chance)):
            for slot in range(ep.chance.shape[2]):
                planned, realised, _, is_active, used = ep.chance[k, :5, slot]
                if not (np.isfinite(planned) and used > 0 and is_active > 0):
                    continue
                active += 1
                violated += realised < 0
                if speed[k] >= calibration.MOVING_SPEED:
                    moving += 1
                    moving_violated += realised < 0
    assert active > 0 and violated > 0
    assert (row["active_pairs"], row["violations_active"]) == (active, violated)
    assert (row["active_pairs_moving"], row["violations_active_moving"]) == (moving, moving_violated)
    assert row["active_pairs_met"] + row["active_pairs_slack"] == active


def test_a_fit_is_written_and_the_scenario_names_it(tmp_path):
    """A small fit end to end; the conformal controller reads its beta from the scenario's file,
    and refuses a file fitted at another eps or none at all."""
    record = calibration.fit(PASSING, 0.3, episodes=8, rounds=2, workers=1, log=print, method="quantile")
    assert record["eps"] == 0.3 and len(record["rounds"]) == 2 and record["method"] == "quantile"
    assert record["rounds"][1]["beta"] == record["rounds"][0]["next_beta"]
    assert record["last_proposal"] == record["rounds"][1]["next_beta"] and np.isfinite(record["beta"])
    assert record["beta"] == calibration.validated_beta(record["rounds"])
    first = record["rounds"][0]                  # the bracket: a beta seen to violate too often is a lower bound
    if first["violation_active"] > 0.3:
        assert record["rounds"][1]["beta"] > first["beta"]
    assert all(r["active_pairs"] >= 3 for r in record["rounds"])
    (tmp_path / "fit.json").write_text(json.dumps(record))
    data = to_dict(load("path_planning"))
    data["controller"].update(backoff="conformal", calibration="fit.json")
    scenario_file = tmp_path / "mine.toml"
    sc = parse(data, source=str(scenario_file))
    scenario_file.write_text("")                        # the calibration file is found beside it
    assert fitted_beta(sc) == record["beta"]
    with pytest.raises(ValueError, match="fitted for eps = 0.3"):
        fitted_beta(sc.replace(epsilon=0.1))
    data["controller"]["calibration"] = ""
    with pytest.raises(ValueError, match="calibration fit path_planning"):
        StochasticCbfMpc(parse(data, source="x"), **SLOW_OK)


def test_the_logistic_model_matches_scipy_and_finds_a_known_root():
    """Newton's method against scipy's optimiser on the same penalised likelihood, and the root
    v(beta) = eps recovered from Bernoulli draws of a known model (Monte Carlo)."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(0)
    a_true, b_true = 1.0, -2.0                              # v(beta) = 0.1 at beta = (logit(0.1) - 1) / -2
    betas = np.repeat([0.5, 1.0, 1.5, 2.0], 2000)
    violated = (rng.random(betas.size) < 1 / (1 + np.exp(-(a_true + b_true * betas)))).astype(float)
    a, b = calibration.logistic_fit(betas, violated)

    def nll(w):
        z = w[0] + w[1] * betas
        return np.sum(np.logaddexp(0, z) - violated * z) + 0.5e-2 * (w @ w)
    ref = minimize(nll, np.zeros(2), method="BFGS", options={"gtol": 1e-8}).x
    np.testing.assert_allclose([a, b], ref, atol=1e-4)
    root = (np.log(0.1 / 0.9) - a) / b
    assert abs(root - (np.log(0.1 / 0.9) - a_true) / b_true) < 0.05
    a0, b0 = calibration.logistic_fit(np.full(50, 2.0), np.zeros(50))    # no violation at all: finite
    assert np.isfinite(a0) and np.isfinite(b0)
    # the promise is held at the model's upper bound: a larger beta than the estimate's root, where
    # the bound meets logit(eps); and the bound's standard error is the one scipy's Hessian gives
    a, b, cov = calibration.logistic_fit(betas, violated, covariance=True)
    confident = calibration.confident_root(a, b, cov, 0.1)
    x = np.array([1.0, confident])
    assert confident > root
    assert a + b * confident + np.sqrt(x @ cov @ x) == pytest.approx(np.log(0.1 / 0.9), abs=1e-6)
    z = a + b * betas
    weights = np.exp(-np.logaddexp(0, -z)) * np.exp(-np.logaddexp(0, z))        # p (1 - p)
    information = np.array([[weights.sum(), (weights * betas).sum()],
                            [(weights * betas).sum(), (weights * betas ** 2).sum()]]) + 1e-2 * np.eye(2)
    np.testing.assert_allclose(cov, np.linalg.inv(information), rtol=1e-8)


@pytest.mark.parametrize("method", [None, "frequency"])
def test_a_fit_moves_beta_towards_the_root_and_resumes_from_its_rounds(tmp_path, method):
    """Two small rounds of the default method (monotone, bound clustered by episode) and of the
    logistic one: each round's beta is the previous proposal, within the step bounds; the fitted
    beta is finite and in [0, BETA_MAX]. A fit stopped after its first round and started again
    plays only the second, and ends with the same record. The monotone fit keeps every round's
    bound and plays its model's root; with no active pair it takes less margin; the benchmark's
    cache hands its record back and refuses another method's. A round's line is logged once the
    round is on disk (the benchmark's progress bar counts the rounds on disk at each line)."""
    progress = tmp_path / "fit.rounds.json"
    how = {} if method is None else {"method": method, "bound": "pairs"}
    on_disk: list[int] = []
    record = calibration.fit(PASSING, 0.2, episodes=6, rounds=2, workers=1, progress=progress, **how,
                             log=lambda line: on_disk.append(len(json.loads(progress.read_text())["rounds"])))
    assert on_disk == [1, 2]
    recorded = json.loads(progress.read_text())
    assert len(recorded["rounds"]) == 2
    recorded["rounds"] = recorded["rounds"][:1]                 # as if killed during round 1
    progress.write_text(json.dumps(recorded))
    lines: list[str] = []
    resumed = calibration.fit(PASSING, 0.2, episodes=6, rounds=2, workers=1, log=lines.append, progress=progress,
                              **how)
    assert ["recorded before" in line for line in lines] == [True, False]
    assert {k: v for k, v in resumed.items() if k != "wall_s"} == {k: v for k, v in record.items() if k != "wall_s"}
    other = calibration.fit(PASSING, 0.3, episodes=1, rounds=1, workers=1, log=lines.append, progress=progress,
                            **how)
    assert other["eps"] == 0.3 and "recorded before" not in lines[-1]      # another fit's rounds are not reused
    expected = ("monotone", "episodes") if method is None else (method, "pairs")
    assert (record["method"], record["bound"]) == expected and len(record["rounds"]) == 2
    with pytest.raises(ValueError, match="bound must be one of episodes, pairs"):
        calibration.fit(PASSING, 0.2, episodes=1, rounds=1, bound="layouts")
    first, second = record["rounds"]
    assert second["beta"] == first["next_beta"]
    assert first["beta"] / 2 <= first["next_beta"] <= 2 * first["beta"] + 0.5
    assert 0.0 <= record["beta"] <= calibration.BETA_MAX
    if np.isfinite(second["root"]):
        assert record["beta"] == pytest.approx(min(max(second["root"], 0.0), calibration.BETA_MAX))
    from scbf_mujoco.reporting.calibration import fits_table

    table = fits_table([record]).splitlines()                   # the document's table of the fit: a line a round
    rows = [line for line in table if line.startswith("| 0.2 |")]
    assert [row.split(" | ")[1] for row in rows] == ["0", "1", "fitted"]
    assert f"| {first['beta']:.3f} | {first['violations']} / {first['active_pairs']} (" in rows[0]
    assert f"**{record['beta']:.3f}**" in rows[2]
    if method is None:
        monotone_fit_checks(record, tmp_path)


def monotone_fit_checks(record: dict, tmp_path) -> None:
    first, second = record["rounds"]
    for r in record["rounds"]:
        bound = np.array(r["upper"])
        assert bound.ndim == 2 and np.all(np.diff(bound[:, 1]) <= 1e-12)
    grid, upper = np.array(second["upper"]).T
    if np.isfinite(second["root"]):
        assert record["beta"] == pytest.approx(second["root"])
        assert calibration.monotone_root(grid, upper, 0.2)[0] == pytest.approx(second["root"])
    start = PASSING.replace(episode_steps=3)            # three steps from the start: no active pair yet
    empty = calibration.fit(start, 0.2, episodes=1, rounds=2, workers=1, log=print, method="monotone")
    assert [r["active_pairs"] for r in empty["rounds"]] == [0, 0] and empty["rounds"][0]["upper"] == []
    assert empty["rounds"][1]["beta"] == pytest.approx(empty["rounds"][0]["beta"] / 2)   # less margin
    from scbf_mujoco.problem.files import write_json

    cache = tmp_path / "cache"
    calibration.fit_path(cache, PASSING.name, 0.2).parent.mkdir(parents=True)
    write_json(calibration.fit_path(cache, PASSING.name, 0.2), record)
    found = calibration.cached_fit(cache, PASSING, 0.2, 6, 1, print, 2, method="monotone", bound="episodes")
    assert json.dumps(found) == json.dumps(record)          # NaN roots compare as text
    assert json.dumps(calibration.cached_fit(cache, PASSING, 0.2, 6, 1, print, 2)) == json.dumps(record)  # default
    with pytest.raises(ValueError, match="by method monotone, bound episodes; this run asks for frequency, pairs"):
        calibration.cached_fit(cache, PASSING, 0.2, 6, 1, print, 2, method="frequency", bound="pairs")


def test_the_monotone_model_is_scipys_isotonic_regression_and_its_bound_finds_a_known_root():
    """At z = 0 the bound is the weighted isotonic (non-increasing) regression of the frequencies
    (scipy's, an independent implementation); at z = 1 it lies above it, is non-increasing, and
    is wider clustered by episode when the episodes differ. Its root, from Bernoulli draws of a
    known step-shaped v (where a logistic model is misspecified), lies between the true root and
    the next played beta (Monte Carlo)."""
    from scipy.optimize import isotonic_regression

    rng = np.random.default_rng(1)
    for _ in range(100):
        grid = np.sort(rng.uniform(0, 4, rng.integers(1, 7)))
        counts = rng.integers(1, 60, grid.size)
        betas = np.repeat(grid, counts)
        violated = (rng.random(betas.size) < 0.4 * np.exp(-betas)).astype(float)
        got, estimate = calibration.monotone_upper(betas, violated, z=0.0)
        hits = np.array([violated[betas == b].sum() for b in grid])
        np.testing.assert_allclose(got, grid)
        np.testing.assert_allclose(estimate, isotonic_regression(hits / counts, weights=counts, increasing=False).x,
                                   atol=1e-12)
        _, upper = calibration.monotone_upper(betas, violated)
        assert np.all(upper >= estimate - 1e-12) and np.all(np.diff(upper) <= 1e-12)
    # a step: v = 0.25 up to beta 1.7, 0.02 beyond; the root of v = eps = 0.1 is the step itself
    grid = np.array([1.0, 1.5, 1.6, 1.8, 2.5, 3.0])
    betas = np.repeat(grid, 400)
    truth = np.where(betas < 1.7, 0.25, 0.02)
    violated = (rng.random(betas.size) < truth).astype(float)
    root, side = calibration.monotone_root(*calibration.monotone_upper(betas, violated), 0.1)
    assert side == "bracketed" and 1.6 < root <= 1.8
    a, b = calibration.logistic_fit(betas, violated)                    # the logistic root is elsewhere
    assert not 1.6 < (np.log(0.1 / 0.9) - a) / b <= 1.8
    clustered = np.repeat(np.arange(betas.size // 20), 20)              # 20 pairs an episode
    episodic = violated.copy()
    episodic[betas == 1.6] = np.repeat(rng.random(20) < 0.25, 20)       # at 1.6 a whole episode violates or not
    _, independent = calibration.monotone_upper(betas, episodic)
    _, by_episode = calibration.monotone_upper(betas, episodic, clusters=clustered)
    assert by_episode[2] > independent[2]
    assert calibration.monotone_root(np.array([2.0, 3.0]), np.array([0.05, 0.01]), 0.1) == (2.0, "below")
    nan_root, above = calibration.monotone_root(np.array([2.0]), np.array([0.3]), 0.1)
    assert np.isnan(nan_root) and above == "above"


def test_fit_command_rejects_bad_input_with_one_line(capsys):
    from scbf_mujoco import calibration as command
    with pytest.raises(SystemExit):
        command.main(["fit", "path_planning", "--eps", "1.5"])
    assert "--eps must be in (0, 1)" in capsys.readouterr().err


def test_the_fitted_beta_is_the_smallest_one_its_own_round_validated():
    nan = float("nan")
    rounds = [{"beta": 1.6, "quantile": nan, "next_beta": 1.6}, {"beta": 1.6, "quantile": 3.3, "next_beta": 3.3},
              {"beta": 3.3, "quantile": 0.2, "next_beta": 2.5}, {"beta": 2.5, "quantile": 1.8, "next_beta": 1.8}]
    assert calibration.validated_beta(rounds) == 2.5          # not 1.8: no round played at 1.8
    assert calibration.validated_beta(rounds[:2]) == 3.3      # none validated: the last proposal


def test_the_calibration_figure_draws_cells_with_no_violation(tmp_path):
    """Wilson's interval at 0 of n has a lower end of 0 up to rounding: the figure must still draw."""
    from scbf_mujoco.episodes.metrics import wilson_interval

    rows = [{"scenario": "path_planning", "controller": c, "eps": e, "violation_active": v / 100,
             "violation_active_ci95": list(wilson_interval(v, 100))} for c, v in (("a", 0), ("b", 7))
            for e in (0.05, 0.1)]
    path = calibration_figure(tmp_path / "c.png", rows)
    assert path.stat().st_size > 10_000


def test_the_clustered_interval_covers_a_pooled_rate_that_comes_in_episodes():
    """Monte Carlo of a generated scenario's cell: 100 episodes, most without an active pair, the
    others with a few to twenty, each episode with its own violation probability (a layout that
    is hard or easy; Beta with mean 0.2). Wilson's interval, which treats the pairs as
    independent, misses the pooled rate far more often than 5%; the clustered one keeps close to
    95%, and is near an episode bootstrap's percentile interval. With one pair per episode there
    is nothing to cluster, and it is Wilson's."""
    from scbf_mujoco.episodes.metrics import clustered_interval, wilson_interval

    rng = np.random.default_rng(7)
    true_rate, episodes, draws = 0.2, 100, 1000
    covered_wilson = covered_clustered = 0
    for _ in range(draws):
        trials = np.where(rng.random(episodes) < 0.35, rng.integers(1, 21, episodes), 0)
        q = rng.beta(0.5, 2.0, episodes)                     # mean 0.2, strongly dispersed
        hits = rng.binomial(trials, q)
        w_lo, w_hi = wilson_interval(int(hits.sum()), int(trials.sum()))
        c_lo, c_hi = clustered_interval(hits, trials)
        assert c_lo <= w_lo + 1e-12 and c_hi >= w_hi - 1e-12        # never narrower than Wilson's
        covered_wilson += w_lo <= true_rate <= w_hi
        covered_clustered += c_lo <= true_rate <= c_hi
    assert covered_wilson / draws < 0.85
    assert 0.90 <= covered_clustered / draws <= 0.99
    trials = np.where(rng.random(episodes) < 0.35, rng.integers(1, 21, episodes), 0)
    hits = rng.binomial(trials, rng.beta(0.5, 2.0, episodes))
    boot = []
    for _ in range(4000):
        i = rng.integers(0, episodes, episodes)
        boot.append(hits[i].sum() / trials[i].sum())
    b_lo, b_hi = np.percentile(boot, [2.5, 97.5])
    c_lo, c_hi = clustered_interval(hits, trials)
    assert abs(c_lo - b_lo) < 0.03 and abs(c_hi - b_hi) < 0.03
    single = rng.binomial(1, 0.2, 400)
    lo, hi = clustered_interval(single, np.ones(400, dtype=int))
    assert (lo, hi) == pytest.approx(wilson_interval(int(single.sum()), 400), abs=2e-3)
    assert clustered_interval([0, 0, 0], [5, 0, 7]) == wilson_interval(0, 12)
    assert clustered_interval([0, 0], [0, 0]) == (0.0, 1.0)


def test_the_clustered_standard_error_of_the_fit_matches_a_bootstrap_over_episodes():
    """Pairs of one episode share its layout: simulated rounds at four betas, each episode with its
    own shift of the logit. The sandwich standard error of (a, b) clustered by episode is within
    25% of an episode bootstrap's, and larger than the one that treats the pairs as independent;
    with one pair per episode the two agree within 15%."""
    rng = np.random.default_rng(11)
    betas, violated, clusters = [], [], []
    for r, beta in enumerate((0.5, 1.0, 1.5, 2.0)):
        for e in range(40):
            n = rng.integers(0, 12)
            shift = rng.normal(0, 1.2)
            p = 1 / (1 + np.exp(-(0.5 - 1.5 * beta + shift)))
            betas += [beta] * n
            violated += list(rng.random(n) < p)
            clusters += [1000 * r + e] * n
    betas, violated, clusters = np.array(betas), np.array(violated, dtype=float), np.array(clusters)
    _, _, independent = calibration.logistic_fit(betas, violated, covariance=True)
    _, _, clustered = calibration.logistic_fit(betas, violated, covariance=True, clusters=clusters)
    boot = []
    ids = np.unique(clusters)
    members = {c: np.flatnonzero(clusters == c) for c in ids}
    for _ in range(1500):
        pick = np.concatenate([members[c] for c in rng.choice(ids, ids.size)])
        boot.append(calibration.logistic_fit(betas[pick], violated[pick]))
    boot_se = np.std(np.array(boot), axis=0, ddof=1)
    clustered_se = np.sqrt(np.diag(clustered))
    assert np.all(np.abs(clustered_se / boot_se - 1) < 0.25), (clustered_se, boot_se)
    assert np.all(clustered_se > 1.2 * np.sqrt(np.diag(independent)))
    one = np.arange(betas.size)
    _, _, per_pair = calibration.logistic_fit(betas, violated, covariance=True, clusters=one)
    assert np.allclose(np.sqrt(np.diag(per_pair)), np.sqrt(np.diag(independent)), rtol=0.15)


def known_curve_rounds(seed: int):
    """v(beta) = 0.6 exp(-1.6 (beta - 0.3)) and rounds of 100 episodes drawn from it, each episode's
    rate a gamma draw around v (violations come an episode at a time)."""
    rng = np.random.default_rng(seed)

    def v_true(beta):
        return 0.6 * np.exp(-1.6 * max(beta - 0.3, 0.0))

    def measure(beta, r):
        pairs = rng.poisson(1.5, 100)
        rate = np.clip(v_true(beta) * rng.gamma(2.0, 0.5, 100), 0, 1)
        violated = np.concatenate([rng.random(k) < p for k, p in zip(pairs, rate)])
        return violated.astype(float), np.repeat(np.arange(100), pairs)

    return v_true, measure


def test_a_per_eps_monotone_fit_finds_the_root_of_a_known_curve():
    """Monte Carlo of the default fit's six rounds on the known curve at eps 0.1: the true v at
    the fitted beta lies between eps / 3 and 1.5 eps, every round plays the previous proposal."""
    v_true, measure = known_curve_rounds(1)
    record = calibration.fit_frequency("path_planning", 0.1, log=print, measure=measure)
    assert record["method"] == "monotone" and len(record["rounds"]) == calibration.ROUNDS
    assert all(b["beta"] == a["next_beta"] for a, b in zip(record["rounds"], record["rounds"][1:]))
    assert 0.1 / 3 <= v_true(record["beta"]) <= 0.15, record["beta"]


def test_a_curve_fit_finds_every_eps_root_of_a_known_curve():
    """Monte Carlo of the curve fit's schedule on a known v(beta) = 0.6 exp(-1.6 (beta - 0.3)),
    with violations that come an episode at a time (each episode's rate a gamma draw around v):
    12 rounds of 100 episodes put every eps's beta where the true v lies between eps / 3 and
    1.5 eps (measured over 20 such fits: 0.34-1.35 eps), the betas fall as eps grows, and the
    rounds cycle through the eps."""
    v_true, measure = known_curve_rounds(0)
    record = calibration.fit_curve("path_planning", log=print, measure=measure)
    assert record["method"] == "curve" and record["epsilons"] == [0.05, 0.1, 0.2, 0.3]
    assert [r["eps"] for r in record["rounds"]] == [0.05, 0.1, 0.2, 0.3] * 3
    assert all(b["beta"] == a["next_beta"] for a, b in zip(record["rounds"], record["rounds"][1:]))
    betas = [record["betas"][f"{e:g}"] for e in record["epsilons"]]
    assert betas == sorted(betas, reverse=True) and set(record["sides"].values()) == {"bracketed"}
    for eps, beta in zip(record["epsilons"], betas):
        assert eps / 3 <= v_true(beta) <= 1.5 * eps, (eps, beta, v_true(beta))
        assert calibration.curve_beta(record, eps) == beta
    from scbf_mujoco.reporting.calibration import fits_table

    table = fits_table([record]).splitlines()                   # the document's table: a line a round, then the fit
    first = record["rounds"][0]
    assert sum(line.startswith("| ") and line.split(" | ")[0][2:].isdigit() for line in table) == 12
    assert f"| 0 | 0.05 | {first['beta']:.3f} | {first['violations']} / {first['active_pairs']} (" in table[
        table.index("| --- | --- | --- | --- | --- |") + 1]
    assert f"eps 0.05: **{betas[0]:.3f}**" in "\n".join(table)
    between = calibration.curve_beta(record, 0.15)            # an eps it was not fitted for: the same model's root
    assert betas[2] <= between <= betas[1]
    with pytest.raises(ValueError, match="played no beta that meets eps = 0.001"):
        calibration.curve_beta(record, 0.001)


def test_a_curve_fit_in_mujoco_resumes_and_the_scenario_reads_its_eps(tmp_path):
    """Three small rounds of the curve fit in MuJoCo over two eps: each round plays the previous
    one's proposal; a fit killed after its first round plays only the others and ends with the
    same record; the benchmark's cache gives each eps its beta; a scenario naming the file
    reads the beta of its own eps and refuses another."""
    progress = tmp_path / "curve.rounds.json"
    on_disk: list[int] = []                    # a round's line is logged once the round is on disk
    record = calibration.fit_curve(PASSING, (0.3, 0.1), episodes=3, rounds=3, progress=progress,
                                   log=lambda line: on_disk.append(len(json.loads(progress.read_text())["rounds"])))
    assert on_disk == [1, 2, 3]
    assert [r["eps"] for r in record["rounds"]] == [0.1, 0.3, 0.1]
    assert all(b["beta"] == a["next_beta"] for a, b in zip(record["rounds"], record["rounds"][1:]))
    assert record["rounds"][0]["beta"] == pytest.approx(1.2816, abs=1e-4)      # the Gaussian quantile of 0.1
    assert record["betas"]["0.1"] >= record["betas"]["0.3"]
    recorded = json.loads(progress.read_text())
    recorded["rounds"] = recorded["rounds"][:1]
    progress.write_text(json.dumps(recorded))
    lines: list[str] = []
    resumed = calibration.fit_curve(PASSING, (0.1, 0.3), episodes=3, rounds=3, log=lines.append, progress=progress)
    assert ["recorded before" in line for line in lines] == [True, False, False]
    assert json.dumps({k: v for k, v in resumed.items() if k != "wall_s"}) == \
        json.dumps({k: v for k, v in record.items() if k != "wall_s"})
    from scbf_mujoco.problem.files import write_json

    path = calibration.curve_path(tmp_path, PASSING.name)
    path.parent.mkdir(parents=True)
    write_json(path, record)
    for eps in (0.1, 0.3):
        found = calibration.cached_fit(tmp_path, PASSING, eps, 3, 1, print, method="curve", epsilons=(0.1, 0.3))
        assert found["beta"] == record["betas"][f"{eps:g}"]
    with pytest.raises(ValueError, match="by method curve, bound episodes; this run asks for curve, pairs"):
        calibration.cached_fit(tmp_path, PASSING, 0.1, 3, 1, print, method="curve", bound="pairs", epsilons=(0.1, 0.3))
    (tmp_path / "curve.json").write_text(json.dumps(record))
    data = to_dict(load("path_planning"))
    data["controller"].update(backoff="conformal", calibration="curve.json")
    scenario_file = tmp_path / "mine.toml"
    scenario_file.write_text("")
    sc = parse(data, source=str(scenario_file))
    assert fitted_beta(sc) == record["betas"]["0.3"]
    with pytest.raises(ValueError, match="fitted for eps = 0.1, 0.3, the scenario has eps = 0.2"):
        fitted_beta(sc.replace(epsilon=0.2))
    with pytest.raises(ValueError, match="a curve fit covers every eps"):
        calibration.fit(PASSING, 0.1, method="curve")


def test_curve_command_rejects_bad_input_with_one_line(capsys):
    from scbf_mujoco import calibration as command
    for bad, message in ((["--epsilons", "0.1,x"], "comma list of numbers"), (["--epsilons", "0.1,1.2"], "in (0, 1)"),
                         (["--rounds", "0"], "--rounds and --workers >= 1")):
        with pytest.raises(SystemExit):
            command.main(["curve", "path_planning", *bad])
        assert message in capsys.readouterr().err


def test_the_calibration_figure_of_six_scenarios_is_two_rows_of_three_with_every_controller_in_its_legend(
        tmp_path, monkeypatch):
    """The full preset's six scenarios: a panel each, three to a row; a controller drawn on a later
    panel only (a learned row) is still in the legend."""
    import matplotlib.image
    import matplotlib.pyplot as plt

    from scbf_mujoco.episodes.metrics import wilson_interval

    closed = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig: (closed.append(fig), close(fig)))

    rows = [{"scenario": f"s{i}", "controller": "a", "eps": 0.1, "violation_active": 0.1,
             "violation_active_ci95": list(wilson_interval(10, 100))} for i in range(6)]
    rows.append({**rows[-1], "controller": "a@learned"})
    one_row = calibration_figure(tmp_path / "three.png", rows[:3])
    two_rows = calibration_figure(tmp_path / "six.png", rows)
    height3, width3 = matplotlib.image.imread(one_row).shape[:2]
    height6, width6 = matplotlib.image.imread(two_rows).shape[:2]
    assert width6 == width3 and height6 == pytest.approx(2 * height3, rel=0.02)
    legend = [t.get_text() for t in closed[-1].axes[0].get_legend().get_texts()]
    assert set(legend) == {"a", "a@learned", "promised: eps"}
    assert sum(ax.get_visible() for ax in closed[-1].axes) == 6 and not plt.get_fignums()
