"""Parallel episodes: the same jobs give the same episodes on every backend and worker count,
and a worker killed mid-episode costs only that episode (replayed, same result)."""

import dataclasses
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.episodes.evaluation import evaluate
from scbf_mujoco.episodes.runner import EpisodeJob, ProcessRunner, RunnerError, SerialRunner, make_runner, worker_cores
from scbf_mujoco.learning import LearningRun, exploring_jobs, learn
from scbf_mujoco.problem.scenario import load
from scbf_mujoco.sim.env import ScbfEnv


def short_tracking():
    sc = load("tracking")
    return sc.replace(episode_steps=20, learning=dataclasses.replace(sc.learning, episodes_per_step=4))


@pytest.fixture(scope="module")
def controller():
    ctrl = StochasticCbfMpc(short_tracking(), deadline_ms=2000.0)    # solutions, not timing
    yield ctrl
    ctrl.close()


def same_episodes(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.poses, y.poses)
        np.testing.assert_array_equal(x.inputs, y.inputs)
        np.testing.assert_array_equal(x.costs, y.costs)
        if x.jacobians is not None:
            np.testing.assert_array_equal(x.jacobians, y.jacobians)
            np.testing.assert_array_equal(x.jacobian_ok, y.jacobian_ok)
        assert [s.solver for s in x.stats] == [s.solver for s in y.stats]


def test_backends_and_worker_counts_give_the_same_episodes(controller):
    sc = controller.scenario
    jobs = exploring_jobs(sc, controller.theta0 + 0.0, step=3, seed=7)          # exploration + d pi / d theta
    serial = SerialRunner(ScbfEnv(sc), controller).run(jobs)
    for workers in (1, 2):
        with ProcessRunner(controller.spec, workers) as runner:
            same_episodes(serial, runner.run(jobs))
    assert all(ep.jacobians is not None for ep in serial)


def test_evaluation_does_not_depend_on_the_backend(controller):
    seeds = [10**9 + i for i in range(3)]
    serial, _ = evaluate(SerialRunner(ScbfEnv(controller.scenario), controller), controller.theta0, seeds)
    with make_runner(controller, backend="process", workers=2) as runner:
        parallel, _ = evaluate(runner, controller.theta0, seeds)
    timing = {k for k in serial if k.startswith("solve_ms")} | {"solver_health"}
    def deterministic(summary):
        return {k: v for k, v in summary.items() if k not in timing}

    assert deterministic(serial) == deterministic(parallel)


def _wait_until_ready(runner: ProcessRunner, seconds: float = 120.0) -> None:
    """Start the runner's workers and wait until each has built its controller."""
    import time

    runner.run([])
    end = time.monotonic() + seconds
    while not all(w.ready for w in runner._pool):
        assert time.monotonic() < end, "the workers did not start"
        for worker in runner._pool:
            if not worker.ready:
                runner._receive(worker, {}, None)
        time.sleep(0.05)


def test_a_killed_worker_costs_only_its_episode(controller):
    sc = controller.scenario
    jobs = [EpisodeJob(seed=100 + i, theta=controller.theta0) for i in range(6)]
    expected = SerialRunner(ScbfEnv(sc), controller).run(jobs)
    runner = ProcessRunner(controller.spec, 2)
    killed = []

    def kill_a_busy_worker(index, episode):
        if not killed:
            busy = [w for w in runner._pool if w.job is not None and w.process.is_alive()]
            if busy:
                os.kill(busy[0].process.pid, signal.SIGKILL)
                killed.append(busy[0].job)

    with runner:
        _wait_until_ready(runner)       # else one worker may play every episode while the other starts
        episodes = runner.run(jobs, on_done=kill_a_busy_worker)
        assert killed and runner.restarts == 1
        same_episodes(expected, episodes)
        same_episodes(expected[:2], runner.run(jobs[:2]))        # the pool works on after the restart
        if hasattr(os, "sched_getaffinity") and None not in worker_cores(2):
            # each worker on a core of its own, the replaced one on the core of the one it replaced
            assert [os.sched_getaffinity(pid) for pid in runner.worker_pids] == [{c} for c in worker_cores(2)]


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="needs sched_getaffinity")
def test_workers_get_a_core_each_unless_there_are_too_many():
    usable = sorted(os.sched_getaffinity(0))
    assert worker_cores(len(usable)) == usable
    assert worker_cores(1) == usable[:1]
    assert worker_cores(len(usable) + 1) == [None] * (len(usable) + 1)


def test_an_episode_that_raises_is_reported_not_retried(controller):
    bad = EpisodeJob(seed=1, theta=np.full(controller.theta_layout.size, np.nan))
    with ProcessRunner(controller.spec, 1) as runner, pytest.raises(RunnerError, match="theta entry"):
        runner.run([bad])


def test_learning_in_parallel_equals_learning_in_series(tmp_path, controller):
    sc = controller.scenario
    serial = learn(sc, LearningRun(rl_steps=2, seed=2), controller, progress=False)
    with make_runner(controller, workers=2, backend="process") as runner:
        parallel = learn(sc, LearningRun(rl_steps=2, seed=2), controller, runner, progress=False)
    assert serial.J == parallel.J
    np.testing.assert_array_equal(serial.theta, parallel.theta)


def test_bad_runner_settings_are_clear_errors(controller):
    with pytest.raises(ValueError, match="workers"):
        make_runner(controller, workers=0)
    with pytest.raises(ValueError, match="backend"):
        make_runner(controller, backend="threads", workers=2)


def test_ray_backend_without_ray_is_a_one_line_error(tmp_path):
    pytest.importorskip("scbf_mujoco")
    try:
        import ray  # noqa: F401
        pytest.skip("ray is installed (the ray backend is tested against the process backend)")
    except ImportError:
        pass
    done = subprocess.run([sys.executable, "-m", "scbf_mujoco.run", "tracking", "--backend", "ray", "--out",
                           str(tmp_path / "r")], capture_output=True, text=True)
    assert done.returncode == 2
    assert "pip install -e '.[ray]'" in done.stderr and "Traceback" not in done.stderr


def test_ray_backend_equals_the_process_backend(controller):
    ray = pytest.importorskip("ray")
    jobs = exploring_jobs(controller.scenario, controller.theta0, step=0, seed=5)
    with ProcessRunner(controller.spec, 2) as runner:
        expected = runner.run(jobs)
    try:
        with make_runner(controller, backend="ray", workers=2) as runner:
            same_episodes(expected, runner.run(jobs))
    finally:
        ray.shutdown()


def _square_plus(x: int, y: int) -> int:
    if x < 0:
        raise ValueError(f"negative {x}")
    return x * x + y


def test_the_task_pool_gives_the_same_results_here_and_in_processes():
    """run_tasks: one pool for the protocol, the gradient check and the soak."""
    from scbf_mujoco.episodes.runner import run_tasks

    tasks = [((i, "k"), _square_plus, (i, 1)) for i in range(5)]
    seen: list = []
    here = run_tasks(tasks, 1, on_done=lambda k, v: seen.append(k))
    assert here == {(i, "k"): i * i + 1 for i in range(5)} and seen == [t[0] for t in tasks]
    assert run_tasks(tasks, 2) == here == run_tasks(tasks, 1, in_process=False)
    with pytest.raises(ValueError, match="negative -1"):
        run_tasks([("bad", _square_plus, (-1, 0))], 2)


def test_the_task_pool_runs_the_tasks_a_result_makes_possible():
    """follow(key, result): tasks queued once a result is in (the protocol's evaluation of a learned
    seed), here and in processes, with their results returned beside the others."""
    from scbf_mujoco.episodes.runner import run_tasks

    def follow(key, value):
        return [((key, "then"), _square_plus, (value, 0))] if not isinstance(key[0], tuple) else []

    tasks = [((i, "k"), _square_plus, (i, 1)) for i in range(3)]
    seen: list = []
    here = run_tasks(tasks, 1, on_done=lambda k, v: seen.append(k), follow=follow)
    expected = {**{(i, "k"): i * i + 1 for i in range(3)}, **{((i, "k"), "then"): (i * i + 1) ** 2 for i in range(3)}}
    assert here == expected and len(seen) == 6
    assert seen.index(((0, "k"), "then")) > seen.index((0, "k"))
    assert run_tasks(tasks, 2, follow=follow) == expected


def _sleep_then(seconds: float, value: int) -> int:
    import time
    time.sleep(seconds)
    return value


def test_the_task_pool_reports_while_its_processes_work():
    """on_wait is called every wait_s while no task ends (the multi-seed protocol's progress),
    and not at all when tasks end sooner; the results are the same."""
    from scbf_mujoco.episodes.runner import run_tasks

    waits: list = []
    slow = run_tasks([("a", _sleep_then, (1.5, 7))], 2, on_wait=lambda: waits.append(1), wait_s=0.2)
    assert slow == {"a": 7} and len(waits) >= 3
    waits.clear()
    assert run_tasks([("b", _square_plus, (2, 1))], 1, in_process=False, on_wait=lambda: waits.append(1),
                     wait_s=60.0) == {"b": 5} and waits == []


def test_the_learning_progress_is_read_from_the_seeds_checkpoints(tmp_path):
    """The protocol's progress line: RL steps done by seed from each checkpoint (missing or
    half-written ones count 0), and the time left at the pace since the protocol started, a
    resumed protocol's earlier steps not counted as pace."""
    import json

    from scbf_mujoco.learning.multiseed import LearningProgress

    now = [0.0]
    (tmp_path / "seed-1").mkdir()
    (tmp_path / "seed-1" / "checkpoint.json").write_text(json.dumps({"next_step": 4}))
    progress = LearningProgress(tmp_path, [1, 2], 10, clock=lambda: now[0])
    assert progress.first == 4 and "left" not in progress.line()
    (tmp_path / "seed-2").mkdir()
    (tmp_path / "seed-2" / "checkpoint.json").write_text("{\"next_st")          # being replaced
    now[0] = 60.0
    (tmp_path / "seed-1" / "checkpoint.json").write_text(json.dumps({"next_step": 6}))
    assert progress.line() == "  learning: 6/20 RL steps (by seed 1: 6, 2: 0), about 7 min of learning left"
    (tmp_path / "seed-2" / "checkpoint.json").write_text(json.dumps({"next_step": 10}))
    (tmp_path / "seed-1" / "checkpoint.json").write_text(json.dumps({"next_step": 10}))
    assert progress.line() == "  learning: 20/20 RL steps (by seed 1: 10, 2: 10)"


def _spawned_children(pid: int) -> list[int]:
    """The spawned worker processes whose parent is ``pid`` (Linux /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmdline = f.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid and b"spawn_main" in cmdline:
            found.append(int(entry))
    return found


def _alive(pid: int) -> bool:
    """Running (a zombie no one reaps counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _gone_within(pids: list[int], seconds: float) -> list[int]:
    """The pids still running after ``seconds``; those are killed (a failed test leaves no orphans)."""
    import time
    end = time.monotonic() + seconds
    while time.monotonic() < end and any(_alive(p) for p in pids):
        time.sleep(0.1)
    left = [p for p in pids if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    return left


def _start_and_find_workers(script: str, count: int, ready_line: str | None = None) -> tuple[subprocess.Popen, list]:
    import time
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    if ready_line is not None:
        assert proc.stdout.readline().strip() == ready_line
    end = time.monotonic() + 120
    workers = []
    while time.monotonic() < end and len(workers) < count:
        time.sleep(0.2)
        workers = _spawned_children(proc.pid)
    assert len(workers) == count, "the workers did not start"
    return proc, workers


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_caller_takes_its_task_pool_workers_with_it():
    """A benchmark killed in the middle of its seeds: the pool's workers end with it, instead of
    running their (here two-minute) tasks to the end as orphans."""
    script = ("import time\nfrom scbf_mujoco.episodes.runner import run_tasks\n"
              "run_tasks([(i, time.sleep, (120,)) for i in range(2)], 2)\n")
    proc, workers = _start_and_find_workers(script, 2)
    proc.kill()
    proc.wait()
    assert _gone_within(workers, 10.0) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_caller_takes_its_episode_workers_with_it_mid_episode():
    """An episode runner's worker killed with its caller in the middle of a long episode, not at
    its end: a worker only notices a closed pipe between episodes."""
    script = ("import dataclasses\n"
              "from scbf_mujoco.control.mpc import StochasticCbfMpc\n"
              "from scbf_mujoco.episodes.runner import EpisodeJob, ProcessRunner\n"
              "from scbf_mujoco.problem.scenario import load\n"
              "ctrl = StochasticCbfMpc(load('tracking'), deadline_ms=2000.0)\n"
              "runner = ProcessRunner(ctrl.spec, 1)\n"
              "runner.run([EpisodeJob(seed=1, theta=ctrl.theta0, steps=2)])\n"
              "print('go', flush=True)\n"
              "runner.run([EpisodeJob(seed=2, theta=ctrl.theta0, steps=100000)])\n")
    proc, workers = _start_and_find_workers(script, 1, ready_line="go")
    proc.kill()
    proc.wait()
    assert _gone_within(workers, 10.0) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="process groups and /proc are Linux's here")
def test_ctrl_c_ends_a_command_and_its_task_pool_at_once():
    """Ctrl-C (SIGINT to the terminal's process group) in the middle of a pool's tasks: the command
    ends within seconds, with one line and exit status 130, and its workers with it, instead of
    running every queued task to the end with its result thrown away (an interrupted
    10,000-episode soak did, for its remaining episodes)."""
    import time

    from scbf_mujoco.problem.files import EXIT_INTERRUPTED

    script = ("import signal, time\n"
              "signal.signal(signal.SIGINT, signal.default_int_handler)\n"     # as started from a terminal
              "from scbf_mujoco.episodes.runner import run_tasks\n"
              "from scbf_mujoco.problem.files import reports_os_errors\n"
              "@reports_os_errors('pool', resume='the same command resumes from them')\n"
              "def main(argv=None):\n"
              "    run_tasks([(i, time.sleep, (0.5,)) for i in range(200)], 2,\n"
              "              on_done=lambda key, value: print(key, flush=True))\n"
              "    return 0\n"
              "raise SystemExit(main())\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        for _ in range(2):                          # the pool is at work
            assert proc.stdout.readline().strip().isdigit()
        workers = _spawned_children(proc.pid)
        assert len(workers) == 2
        os.killpg(proc.pid, signal.SIGINT)
        sent = time.monotonic()
        _, err = proc.communicate(timeout=60)      # the queued tasks alone would take 49 s more
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert took < 10.0, f"{took:.1f} s after Ctrl-C"
    assert proc.returncode == EXIT_INTERRUPTED, err[-2000:]
    assert "Traceback" not in err and "pool: interrupted" in err and "the same command resumes" in err, err[-2000:]
    assert _gone_within(workers, 5.0) == []
