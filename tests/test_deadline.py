"""A controller that always answers in time, and bad input that fails fast (issue: bounded solves).

Every call that could hang runs under :func:`within`, so that a hang fails the test
instead of stalling the suite."""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from scbf_mujoco.control import bounded
from scbf_mujoco.control.controller import solver_health
from scbf_mujoco.control.mpc import StochasticCbfMpc, fixed_obstacles, obstacle_slots
from scbf_mujoco.problem.scenario import ScenarioError, load
from scbf_mujoco.sim.env import ScbfEnv

pytestmark = pytest.mark.wall_clock     # measures wall-clock time: runs alone under pytest-xdist (conftest)

HANG = Path(__file__).resolve().parent / "data" / "fatrop-hang" / "solve_inputs.npz"   # a solve that never returns


def within(seconds: float, fn, *args, **kwargs):
    """fn(*args, **kwargs), or a test failure if it has not returned after ``seconds``."""
    box: dict = {}

    def target():
        try:
            box["value"] = fn(*args, **kwargs)
        except BaseException as err:      # re-raised in the test's thread
            box["error"] = err

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        pytest.fail(f"{getattr(fn, '__name__', fn)} gave no answer in {seconds} s")
    if "error" in box:
        raise box["error"]
    return box["value"]


def captured(**controller):
    """path_planning with the controller the hang was captured with: the paper's covariance model
    (with the noise floor at rest, ``noise_speed_floor = 0.05``, the captured solve converges)."""
    sc = load("path_planning")
    return sc.replace(controller=dataclasses.replace(sc.controller, noise_speed_floor=0.0, **controller))


@pytest.fixture(scope="module")
def planner():
    ctrl = StochasticCbfMpc(captured(), compiled=False, budget="wall")   # the real-time guarantee
    yield ctrl
    ctrl.close()


@pytest.fixture(scope="module")
def hang_inputs(planner):
    """The captured solve, its parameter vector brought to today's layout: it was captured when
    the obstacles were constants of the NLP, so their slots (path planning's two fixed obstacles,
    which do not move) go in between u_ref and theta."""
    if not HANG.is_file():
        pytest.skip(f"{HANG} is missing")
    d = dict(np.load(HANG))
    ocp, n_theta = planner.ocp, planner.theta_layout.size
    old = d["p"]
    if old.size != ocp.p.numel():
        N = planner.horizon
        x0, x_ref = old[:3], old[3:3 + 3 * (N + 1)].reshape(N + 1, 3)
        u_ref = old[3 + 3 * (N + 1):old.size - n_theta].reshape(N, 2)
        slots = obstacle_slots(fixed_obstacles(planner.scenario, float(d["t"])), x0, ocp.n_obs, keep_order=True)
        d["p"] = ocp.pack_parameters(x0, x_ref, u_ref, slots, old[old.size - n_theta:])
    return d


def test_a_solve_that_never_returns_is_cut_off(planner, hang_inputs):
    d = hang_inputs
    fatrop = planner.solvers["fatrop"]
    assert fatrop.bounded
    attempt = within(10, fatrop.solve, d["guess"], d["p"], 0.2)
    assert attempt.outcome == "timeout" and 200 <= attempt.ms < 260
    # the child was replaced: the same solver answers an ordinary request afterwards
    p = planner.parameters(np.zeros(3), 0.0, planner.theta0)
    again = within(10, fatrop.solve, np.asarray(planner.ocp.initial_guess(p)).ravel(), p, 5.0)
    assert again.success and fatrop.restarts >= 1


def test_act_answers_the_captured_hang_within_its_deadline(planner, hang_inputs):
    d = hang_inputs
    x, t, theta = d["x"], float(d["t"]), d["theta"]
    planner.reset()
    started = time.perf_counter()
    solution = within(10, planner.solve, x, t, theta, warm_start=d["guess"])
    wall_ms = 1000 * (time.perf_counter() - started)
    st = solution.stats
    print(f"captured hang: {st.attempts}, {st.solve_ms:.1f} ms of a {st.deadline_ms:.0f} ms deadline, "
          f"status {st.status!r}")
    np.testing.assert_allclose(solution.p, d["p"])           # it is the captured solve
    assert st.attempts[0] == "fatrop:timeout" and st.timeouts >= 1
    assert st.solver in ("ipopt", "previous_plan")
    assert wall_ms <= planner.deadline_ms and not st.deadline_missed
    assert np.all(np.isfinite(solution.inputs[0]))
    low, high = planner.scenario.inputs.low, planner.scenario.inputs.high
    assert np.all(solution.inputs[0] >= low) and np.all(solution.inputs[0] <= high)
    health = solver_health([st])
    assert health["timeouts"] == st.timeouts and health["first_choice_failed"] == 1


def test_cpu_clock_cuts_off_the_captured_hang_too(hang_inputs):
    d = hang_inputs
    ctrl = StochasticCbfMpc(captured(), compiled=False, budget="cpu")
    try:
        started = time.perf_counter()
        attempt = within(10, ctrl.solvers["fatrop"].solve, d["guess"], d["p"], 0.1, clock="cpu")
        assert attempt.outcome == "timeout" and 100 <= attempt.cpu_ms < 130
        assert time.perf_counter() - started < 1.0
    finally:
        ctrl.close()


def test_the_iteration_budget_nets_the_captured_hang_and_counts_it(hang_inputs):
    """Under the "iterations" budget the only time limit is the net (``net_ms`` of CPU time): it
    ends FATROP's endless loop, IPOPT then solves within its iteration limit, and the cut is
    counted as a net cut (the one thing that can make two runs differ)."""
    d = hang_inputs
    sc = captured(net_ms=400.0)
    ctrl = StochasticCbfMpc(sc, compiled=False, budget="iterations")
    try:
        started = time.perf_counter()
        solution = within(20, ctrl.solve, d["x"], float(d["t"]), d["theta"], warm_start=d["guess"])
        wall_s = time.perf_counter() - started
        st = solution.stats
        assert st.attempts == ("fatrop:timeout", "ipopt:success") and st.solver == "ipopt"
        assert st.net_cuts == 1 and solver_health([st])["net_cuts"] == 1
        assert st.attempt_iterations[1] <= sc.controller.ipopt_max_iter
        assert 0.4 <= wall_s < 4.0          # the net (CPU time), then IPOPT's iterations
    finally:
        ctrl.close()


def core_share(probe_s: float = 0.2) -> float:
    """The share of a core this process gets now (at most 1): a busy loop's CPU time over its
    wall time."""
    wall, cpu = time.perf_counter(), time.process_time()
    while time.process_time() - cpu < probe_s:
        pass
    return min(1.0, (time.process_time() - cpu) / (time.perf_counter() - wall))


def test_given_more_time_ipopt_rescues_the_captured_hang(hang_inputs):
    d = hang_inputs
    # 3 s of a whole core, IPOPT's share 0.9 s; on the wall clock 3 s over the core's share this
    # process gets now: a fixed deadline ran out at 600 ms on a machine whose two cores four other
    # processes shared (2026-12-16), at 1.5 s beside a 5-seed protocol (2026-12-23), at 3 s beside
    # a benchmark and a README run (2026-12-25). What is tested is the rescue, not the speed.
    deadline_ms = 3000.0 / core_share()
    ctrl = StochasticCbfMpc(captured(), compiled=False, deadline_ms=deadline_ms, budget="wall")
    try:
        solution = within(10 + deadline_ms / 1000, ctrl.solve, d["x"], float(d["t"]), d["theta"],
                          warm_start=d["guess"])
        st = solution.stats
        assert st.attempts == ("fatrop:timeout", "ipopt:success") and st.success and st.solver == "ipopt"
        assert st.solve_ms <= deadline_ms
    finally:
        ctrl.close()


def test_a_crashed_solver_process_is_a_failed_solve_and_is_replaced():
    import os
    import signal
    planner = StochasticCbfMpc("path_planning", compiled=False, deadline_ms=2000.0)   # a cold start: time it
    fatrop = planner.solvers["fatrop"]
    fatrop.warm_up()
    os.kill(fatrop._process.pid, signal.SIGKILL)
    fatrop._process.join(timeout=5)                  # dead between two requests
    planner.reset()
    solution = within(10, planner.solve, np.array([0.0, 0.0, 0.0]), 0.0)
    assert solution.stats.success                    # the dead child was replaced before the request
    assert np.all(np.isfinite(solution.inputs))
    planner.close()


@pytest.mark.parametrize("pose, entry", [([np.nan, 0.0, 0.0], "x"), ([0.0, np.inf, 0.0], "y"),
                                         ([0.0, 0.0, -np.inf], "psi")])
def test_non_finite_pose_is_rejected_before_any_solve(planner, pose, entry):
    with pytest.raises(ValueError, match=f"pose entry {entry} "):
        within(5, planner.act, np.array(pose), 0.0)


@pytest.mark.parametrize("t", [np.nan, np.inf, "1.0", None])
def test_non_finite_time_is_rejected(planner, t):
    with pytest.raises(ValueError, match="time t"):
        within(5, planner.act, np.zeros(3), t)


def test_non_finite_theta_names_the_entry(planner):
    theta = planner.theta0
    i = planner.theta_names.index("radius_1")
    theta[i] = np.nan
    with pytest.raises(ValueError, match="radius_1"):
        within(5, planner.act, np.zeros(3), 0.0, theta)


def test_wrong_pose_shape_names_the_expected_shape(planner):
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        within(5, planner.act, np.zeros(4), 0.0)


def test_bad_deadline_is_rejected():
    with pytest.raises(ValueError, match="deadline_ms"):
        StochasticCbfMpc("path_planning", compiled=False, deadline_ms=float("nan"))


def test_env_rejects_non_finite_and_misshaped_actions():
    env = ScbfEnv("tracking", episode_steps=5)
    env.reset(seed=0)
    for bad in ([np.nan, 0.0], [0.2, np.inf]):
        with pytest.raises(ValueError, match="finite"):
            within(5, env.step, np.array(bad))
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        within(5, env.step, np.zeros(3))
    pose, *_ = env.step(np.array([0.2, 0.0]))          # the state was not corrupted
    assert np.all(np.isfinite(pose))


def test_env_clips_a_finite_action_outside_the_box():
    env = ScbfEnv("tracking", episode_steps=5, noise=False)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([5.0, -9.0]))
    np.testing.assert_allclose(info["applied_input"], [env.action_space.high[0], env.action_space.low[1]])


@pytest.mark.parametrize("kwargs, field", [({"friction": -1.0}, "physics.friction"),
                                           ({"episode_steps": 0}, "episode_steps"),
                                           ({"friction": "grippy"}, "physics.friction")])
def test_env_overrides_are_validated_like_scenario_files(kwargs, field):
    with pytest.raises(ScenarioError, match=field):
        ScbfEnv("tracking", **kwargs)


@pytest.fixture(scope="module")
def realtime_planner():
    """The configuration a robot runs: compiled callbacks, the wall clock. (The interpreted
    ``planner`` is the debugging mode: on this machine its solves take most of the deadline,
    so nearly every step ends in the fallback, which the hang tests want.)"""
    ctrl = StochasticCbfMpc("path_planning", budget="wall")
    yield ctrl
    ctrl.close()


REALTIME_EPISODE = """
import json
from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.episodes.rollout import run_episode
from scbf_mujoco.sim.env import ScbfEnv
planner = StochasticCbfMpc("path_planning", budget="wall")
ep = run_episode(ScbfEnv("path_planning", episode_steps=15), planner, seed=3)
print(json.dumps({"health": ep.metrics["solver_health"], "deadline_ms": planner.deadline_ms,
                  "steps": [(round(s.solve_ms, 1), s.attempts) for s in ep.stats]}))
planner.close()
"""


def test_episode_counts_solver_health():
    """The real-time configuration in a process of its own, as a robot's controller runs: every
    step within its deadline, and the solver health counts every solve. (Not in the test
    process: after a hundred tests it holds gigabytes, and forking a solver process from it, or
    a killed one's exit, costs tens of milliseconds; see the replacement test below.)"""
    import json
    import subprocess
    import sys

    done = within(300, subprocess.run, [sys.executable, "-c", REALTIME_EPISODE], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    h, steps = result["health"], result["steps"]
    assert h["solves"] == 15
    assert h["first_choice_ok"] + h["first_choice_failed"] == 15
    assert h["deadline_misses"] == 0, steps
    assert all(ms <= result["deadline_ms"] for ms, _ in steps), steps


def test_unbounded_mode_still_solves():
    ctrl = StochasticCbfMpc("path_planning", compiled=False, isolate=False)
    assert not ctrl.bounded
    assert ctrl.solve(np.zeros(3), 0.0).stats.success


def test_bounded_solver_reports_a_failed_solve_of_nan_parameters(planner):
    fatrop = planner.solvers["fatrop"]
    p = planner.parameters(np.zeros(3), 0.0, planner.theta0)
    guess = np.asarray(planner.ocp.initial_guess(p)).ravel()
    p[0] = np.nan                                   # below the controller's checks: straight to the solver
    attempt = within(10, fatrop.solve, guess, p, 1.0)
    assert not attempt.success and attempt.outcome in ("failed", "timeout")


def test_cpu_clock_an_answer_past_the_limit_is_a_timeout(monkeypatch):
    """On the CPU clock the outcome depends on the solver's CPU time only, not on when the check
    ran: a solver that answers after its limit (the check came late) is a timeout, and the
    solver process is kept (it answered)."""
    ctrl = StochasticCbfMpc("tracking", compiled=False, budget="cpu")
    fatrop = ctrl.solvers["fatrop"]
    p = ctrl.parameters(np.array([0.5, 0.0, 0.0]), 0.0, ctrl.theta0)
    guess = np.asarray(ctrl.ocp.initial_guess(p)).ravel()
    on_time = within(10, fatrop.solve, guess, p, 1.0, clock="cpu")
    assert on_time.success and on_time.cpu_ms > 0
    restarts = fatrop.restarts
    # a check that comes late: wait for the answer however long it takes
    monkeypatch.setattr(type(fatrop), "_wait_reply", lambda self, limit, start, clock, cpu0: self._conn.poll(10.0))
    late = within(10, fatrop.solve, guess, p, 0.2 * on_time.cpu_ms / 1000, clock="cpu")
    assert late.outcome == "timeout" and "past its" in late.status
    assert late.cpu_ms > 0.2 * on_time.cpu_ms
    assert fatrop.restarts == restarts                     # not killed: it had answered
    monkeypatch.undo()
    assert within(10, fatrop.solve, guess, p, 1.0, clock="cpu").success
    ctrl.close()


class _LateTimeout:
    """Stands in for a solver that is cut off, measured a few ms past its limit (a late kill)."""

    bounded = True

    def __init__(self, name: str, overshoot_ms: float):
        self.name, self.overshoot_ms, self.limits = name, overshoot_ms, []

    def solve(self, x0, p, time_limit_s, clock="wall"):
        from scbf_mujoco.control.bounded import Attempt
        self.limits.append(time_limit_s)
        return Attempt(self.name, "timeout", "cut off", 0, 1000 * time_limit_s + self.overshoot_ms,
                       cpu_ms=1000 * time_limit_s + self.overshoot_ms)

    def close(self):
        pass


@pytest.mark.parametrize("overshoot_ms", [0.3, 4.0])
def test_cpu_clock_charges_a_cut_off_solver_its_limit_not_its_overshoot(overshoot_ms):
    """The second solver's limit must not depend on how late the first was stopped."""
    from scbf_mujoco.control.mpc import FIRST_CHOICE_SHARE, RESERVE_MS
    ctrl = StochasticCbfMpc("tracking", compiled=False, budget="cpu")
    saved = dict(ctrl.solvers)
    try:
        ctrl.solvers = {n: _LateTimeout(n, overshoot_ms) for n in saved}
        ctrl.solve(np.array([0.5, 0.0, 0.0]), 0.0)
        budget = (ctrl.deadline_ms - RESERVE_MS) / 1000
        assert ctrl.solvers["fatrop"].limits == [pytest.approx(FIRST_CHOICE_SHARE * budget, abs=0)]
        assert ctrl.solvers["ipopt"].limits == [budget - FIRST_CHOICE_SHARE * budget]
    finally:
        ctrl.solvers = saved
        ctrl.close()


def test_a_failed_solve_does_not_spoil_the_next_one():
    """A failed solve (here: NaN parameters) replaces the solver process, so the next ordinary
    solve starts clean (with the failed process kept, FATROP's next solve never returned)."""
    ctrl = StochasticCbfMpc(captured(), compiled=False, budget="cpu")
    fatrop = ctrl.solvers["fatrop"]
    p = ctrl.parameters(np.array([0.5, -0.2, 0.1]), 0.0, ctrl.theta0)
    guess = np.asarray(ctrl.ocp.initial_guess(p)).ravel()
    bad = p.copy()
    bad[0] = np.nan
    assert within(10, fatrop.solve, guess, bad, 1.0).outcome == "failed"
    after = within(10, fatrop.solve, guess, p, 1.0, clock="cpu")
    assert after.success, after.status
    ctrl.close()


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="needs sched_getaffinity")
def test_a_bounded_solve_gives_back_the_cores_it_pinned_to(planner):
    from scbf_mujoco.control.bounded import _stay_on

    before = os.sched_getaffinity(0)
    cpu = sorted(before)[0]
    release = _stay_on(cpu)
    assert os.sched_getaffinity(0) == {cpu}
    release()
    assert os.sched_getaffinity(0) == before
    planner.reset()
    within(30, planner.act, np.array([0.5, 0.0, 0.0]), 0.0)
    assert planner.last_stats.attempts                 # a solver was asked (answered or cut off)
    assert os.sched_getaffinity(0) == before           # the solve pinned the parent and let it go


def test_a_replacement_solver_process_is_warmed_and_kept_while_it_warms(realtime_planner, monkeypatch):
    """A killed child's replacement first solves the warm-up request; an attempt that runs out
    of time meanwhile is a timeout that keeps it (killing it would fork another as cold), and the
    next attempt is answered by that same, now warm, process."""
    fatrop = realtime_planner.solvers["fatrop"]
    p = realtime_planner.parameters(np.zeros(3), 0.0, realtime_planner.theta0)
    guess = np.asarray(realtime_planner.ocp.initial_guess(p)).ravel()
    fatrop.close()                  # the serving child and any spare: the next request must fork
    monkeypatch.setattr(bounded, "MIN_FORK_S", 0.0)     # fork even in a 0.1 ms attempt (next test)
    early = fatrop.solve(guess, p, 1e-4)
    assert early.outcome == "timeout" and "warm-up" in early.status, early
    warming = fatrop._process.pid
    later = within(30, fatrop.solve, guess, p, 5.0)
    assert later.success and fatrop._process.pid == warming


def test_an_attempt_with_too_little_time_forks_no_solver_process(realtime_planner):
    """Under the wall clock, a solver with no child and no spare, asked with less than MIN_FORK_S
    of its limit left, answers a timeout at once instead of forking past the limit (late steps of
    the full soak); the replacement is forked after the step and then serves without a fork."""
    fatrop = realtime_planner.solvers["fatrop"]
    p = realtime_planner.parameters(np.zeros(3), 0.0, realtime_planner.theta0)
    guess = np.asarray(realtime_planner.ocp.initial_guess(p)).ravel()
    fatrop.close()
    short = fatrop.solve(guess, p, 0.5 * bounded.MIN_FORK_S)
    assert short.outcome == "timeout" and "too little time" in short.status and not short.forked, short
    assert fatrop._process is None and short.ms < 1000 * bounded.MIN_FORK_S
    assert fatrop.keep_spare()                                   # after the step: the replacement
    served = within(30, fatrop.solve, guess, p, 5.0)
    assert served.success and not served.forked and not served.spare
    cpu = fatrop.solve(guess, p, 0.5 * bounded.MIN_FORK_S, clock="cpu")   # only the wall clock waits
    assert cpu.outcome != "timeout" or "too little time" not in cpu.status


def test_a_spare_solver_process_takes_over_without_a_fork_with_the_same_answer(realtime_planner):
    """Under the wall clock a step with time left gives each solver a warmed spare; when the
    serving child is killed (as after a timeout or a failed solve), the next request is answered
    by the spare, with no fork inside it, and with the numbers a freshly forked child gives."""
    fatrop = realtime_planner.solvers["fatrop"]
    fatrop.close()
    fatrop.warm_up()
    restarts, fatrop.restarts = fatrop.restarts, 0
    assert not fatrop.keep_spare(once_replaced=True)          # never replaced: the controller forks no spare
    fatrop.restarts = restarts + 1
    assert realtime_planner._keep_spares(time.perf_counter()) >= 1
    assert fatrop._spare is not None and fatrop._spare.process.is_alive()
    p = realtime_planner.parameters(np.array([0.5, 0.0, 0.0]), 0.0, realtime_planner.theta0)
    guess = np.asarray(realtime_planner.ocp.initial_guess(p)).ravel()

    fatrop.close()
    fresh = within(30, fatrop.solve, guess, p, 5.0)
    assert fresh.success and fresh.forked and not fresh.spare
    assert fatrop.keep_spare() and not fatrop.keep_spare()         # one spare at a time
    spare_pid = fatrop._spare.process.pid
    fatrop._kill(wait=False)
    used = fatrop.spares_used
    taken = within(30, fatrop.solve, guess, p, 5.0)
    assert taken.success and taken.spare and not taken.forked
    assert fatrop._process.pid == spare_pid and fatrop.spares_used == used + 1
    assert np.array_equal(taken.x, fresh.x) and np.array_equal(taken.lam_g, fresh.lam_g)


def test_a_dead_spare_is_not_taken_and_close_ends_it(realtime_planner):
    import signal

    fatrop = realtime_planner.solvers["fatrop"]
    p = realtime_planner.parameters(np.zeros(3), 0.0, realtime_planner.theta0)
    guess = np.asarray(realtime_planner.ocp.initial_guess(p)).ravel()
    within(30, fatrop.solve, guess, p, 5.0)
    fatrop.keep_spare()
    spare = fatrop._spare.process
    os.kill(spare.pid, signal.SIGKILL)
    spare.join(timeout=5)
    fatrop._kill(wait=False)
    replaced = within(30, fatrop.solve, guess, p, 5.0)
    assert replaced.success and replaced.forked and not replaced.spare
    fatrop.keep_spare()
    spare = fatrop._spare.process
    fatrop.close()
    spare.join(timeout=5)
    assert not spare.is_alive() and fatrop._spare is None


def test_a_child_past_its_wall_limit_finishes_late_and_serves_again(realtime_planner):
    """Under the wall clock a solve past its limit is a timeout, but its child is kept: it
    finishes the request, its converged answer is collected (the controller's next warm start),
    equal to the same request solved in time, and the same child serves the next request."""
    fatrop = realtime_planner.solvers["fatrop"]
    p = realtime_planner.parameters(np.array([0.3, 0.1, 0.0]), 0.0, realtime_planner.theta0)
    guess = np.asarray(realtime_planner.ocp.initial_guess(p)).ravel()
    within(30, fatrop.solve, guess, p, 5.0)                   # a warm child
    in_time = within(30, fatrop.solve, guess, p, 5.0)
    pid = fatrop._process.pid
    cut = fatrop.solve(guess, p, 1e-4)
    assert cut.outcome == "timeout" and "late" in cut.status and fatrop.late
    deadline = time.monotonic() + 5.0
    late_x = None
    while late_x is None and time.monotonic() < deadline:
        time.sleep(0.01)
        late_x = fatrop.collect_late()
    assert late_x is not None and not fatrop.late and fatrop._process.pid == pid
    assert np.array_equal(late_x, in_time.x)
    again = within(30, fatrop.solve, guess, p, 5.0)
    assert again.success and fatrop._process.pid == pid and np.array_equal(again.x, in_time.x)
