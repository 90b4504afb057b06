"""Work in parallel: one runner for learning, evaluation and the benchmark (episodes), and
one task pool (:func:`run_tasks`) for the work that is not an episode of one controller: the
seeds of the multi-seed protocol, the gradient check's measurements, the soak's cases.

A job is one closed-loop episode (:class:`EpisodeJob`: noise seed, theta, the exploration
that perturbs the input, whether to record d pi / d theta). A runner plays a list of jobs
and returns their :class:`~scbf_mujoco.episodes.rollout.Episode` objects in the order of the jobs.
Backends:

- ``serial``: in this process, with the caller's controller and env;
- ``process`` (default when there is more than one usable core): a pool of worker
  processes, each holding one controller and one env built from the controller's
  :class:`~scbf_mujoco.control.controller.ControllerSpec` (compiled solvers come from the
  cache, never rebuilt per episode);
- ``ray``: the same as Ray actors, on a local Ray or an existing cluster
  (``pip install -e '.[ray]'``; ``ray_address`` or ``SCBF_MUJOCO_RAY_ADDRESS``).

Results do not depend on the backend or the number of workers: an episode depends only
on its job (the controller forgets everything at ``reset``, the env reseeds), so the same
jobs give the same episodes bit for bit. A worker process that dies (killed, out of
memory) costs at most the episode it was running: it is replaced and that job runs again
from the start, on the same seed. An exception raised by an episode is not retried; it is
raised in the caller, with the worker's traceback.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import signal
import threading
import traceback
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

import numpy as np

from ..control.bounded import die_with_parent
from ..control.controller import Controller, ControllerSpec
from ..sim.env import ScbfEnv
from .rollout import Episode, run_episode

BACKENDS = ("serial", "process", "ray")
_LIVE: weakref.WeakSet = weakref.WeakSet()       # process runners to stop at exit


def _stop_live_runners() -> None:
    # before multiprocessing's own exit handler joins (non-daemon) workers still waiting for jobs
    for runner in list(_LIVE):
        runner.close()
RAY_ADDRESS_ENV = "SCBF_MUJOCO_RAY_ADDRESS"


class RunnerError(RuntimeError):
    """An episode raised in a worker (the message carries the worker's traceback)."""


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to play: everything it depends on.

    ``explore`` is a callable ``explore(u, k)`` in its initial state (e.g. a fresh
    :class:`~scbf_mujoco.learning.exploration.CentredExploration`); each play works on a
    copy of it, so a job plays the same however often it runs."""

    seed: int
    theta: np.ndarray
    explore: Callable[[np.ndarray, int], np.ndarray] | None = None
    sensitivities: bool = False
    steps: int | None = None


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def worker_cores(workers: int) -> list[int | None]:
    """The core of each of ``workers`` worker processes: one usable core each, when there are
    enough of them; else None for all (the scheduler spreads an oversubscribed pool better).

    Why: the bounded solver keeps a process on its solver child's core during each solve
    (same-core wake-ups, 0.6 ms a serial transition less); workers free to move could then
    put two solves on one core. Measured (200-episode wall-clock soak, 2 workers, solves that
    FATROP finished in time): per-solve pinning with free workers 1,820 and 1,840; workers on
    a core each 1,833-1,943 (4 runs); no pinning at all 1,817-1,977 (4 runs)."""
    try:
        cores = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return [None] * workers
    if workers > len(cores):
        return [None] * workers
    return cores[:workers]


def stay_on_core(core: int | None) -> None:
    """Keep this process (and the processes it forks later) on ``core``; None: leave it free."""
    if core is not None:
        try:
            os.sched_setaffinity(0, {core})
        except (AttributeError, OSError):
            pass


def play(env: ScbfEnv, controller: Controller, job: EpisodeJob) -> Episode:
    """Run ``job`` with this env and controller."""
    import copy

    explore = copy.deepcopy(job.explore)
    return run_episode(env, controller, job.theta, seed=job.seed, explore=explore,
                       sensitivities=job.sensitivities, steps=job.steps)


OnDone = Callable[[int, Episode], None]


class EpisodeRunner:
    """Plays jobs; ``run(jobs, on_done)`` returns the episodes in the order of the jobs and
    calls ``on_done(index, episode)`` as each finishes (in any order)."""

    backend = "serial"
    workers = 1

    def run(self, jobs: Sequence[EpisodeJob], on_done: OnDone | None = None) -> list[Episode]:
        raise NotImplementedError

    def close(self) -> None:
        """Stop the workers (a later ``run`` starts them again)."""

    def __enter__(self) -> EpisodeRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialRunner(EpisodeRunner):
    """Jobs one after another, in this process, with the given env and controller."""

    def __init__(self, env: ScbfEnv, controller: Controller):
        self.env, self.controller = env, controller

    def run(self, jobs: Sequence[EpisodeJob], on_done: OnDone | None = None) -> list[Episode]:
        episodes = []
        for i, job in enumerate(jobs):
            episodes.append(play(self.env, self.controller, job))
            if on_done is not None:
                on_done(i, episodes[-1])
        return episodes


# ----------------------------------------------------------------------------- processes


def _starter_pid() -> int | None:
    """This process's pid where the caller is its main thread, else None: a process started
    here is asked to die with it (:func:`~scbf_mujoco.control.bounded.die_with_parent`) only
    then, since the kernel's signal follows the starting thread, not the process."""
    return os.getpid() if threading.current_thread() is threading.main_thread() else None


def _worker_main(spec: ControllerSpec, conn: Connection, core: int | None = None,
                 parent_pid: int | None = None) -> None:
    """A worker process: build the controller and env once, then play the jobs it is sent.

    With ``core`` it stays on that core, and so do its solver processes (forked from it). With
    ``parent_pid`` it dies with that parent, even in the middle of an episode."""
    if parent_pid is not None:
        die_with_parent(parent_pid)
    stay_on_core(core)
    try:
        controller = spec.build()
        env = ScbfEnv(controller.scenario)
    except Exception:
        conn.send(("error", None, traceback.format_exc()))
        return
    conn.send(("ready", os.getpid()))
    try:
        while True:
            message = conn.recv()
            if message is None:
                break
            index, job = message
            try:
                conn.send(("done", index, play(env, controller, job)))
            except Exception:
                conn.send(("error", index, traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        controller.close()


class _Worker:
    def __init__(self, ctx: Any, spec: ControllerSpec, core: int | None = None):
        self.core = core
        self.conn, child = ctx.Pipe()
        # not a daemon: its controller runs its solvers in child processes of its own
        self.process = ctx.Process(target=_worker_main, args=(spec, child, core, _starter_pid()), daemon=False)
        self.process.start()
        child.close()
        self.job: int | None = None          # index of the job it is playing
        self.ready = False

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


class ProcessRunner(EpisodeRunner):
    """A pool of ``workers`` processes, each with its own controller built from ``spec``.

    Workers are spawned (not forked: a fork would copy the caller's solver processes and
    threads) when first needed and live until :meth:`close`. A worker that dies is
    replaced and its job played again; ``restarts`` counts the replacements.

    With no more workers than usable cores, each worker and its solver processes stay on a
    core of their own (:func:`worker_cores`): a solve then never shares a core with another
    worker's, and its two wake-ups stay on one core."""

    backend = "process"

    def __init__(self, spec: ControllerSpec, workers: int):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.spec, self.workers = spec, int(workers)
        self._ctx = mp.get_context("spawn")
        self._pool: list[_Worker] = []
        self.restarts = 0
        if not _LIVE:
            atexit.unregister(_stop_live_runners)
            atexit.register(_stop_live_runners)    # runs before multiprocessing's handler (LIFO)
        _LIVE.add(self)

    def _start(self) -> None:
        cores = worker_cores(self.workers)
        while len(self._pool) < self.workers:
            self._pool.append(_Worker(self._ctx, self.spec, cores[len(self._pool)]))

    @property
    def worker_pids(self) -> list[int]:
        return [w.process.pid for w in self._pool]

    def run(self, jobs: Sequence[EpisodeJob], on_done: OnDone | None = None) -> list[Episode]:
        self._start()
        results: dict[int, Episode] = {}
        queue = list(range(len(jobs)))
        queue.reverse()                                    # pop() from the end: job 0 first
        while len(results) < len(jobs):
            for worker in self._pool:
                if worker.ready and worker.job is None and queue:
                    worker.job = queue.pop()
                    try:
                        worker.conn.send((worker.job, jobs[worker.job]))
                    except (BrokenPipeError, OSError):
                        pass                               # it died: its sentinel fires below
            sources = {w.conn: w for w in self._pool} | {w.process.sentinel: w for w in self._pool}
            for source in wait(list(sources)):
                worker = sources[source]
                if source is worker.process.sentinel or not self._receive(worker, results, on_done):
                    self._replace(worker, queue)
        return [results[i] for i in range(len(jobs))]

    def _receive(self, worker: _Worker, results: dict[int, Episode], on_done: OnDone | None) -> bool:
        """Take one message from a worker; False when the worker is gone."""
        try:
            if not worker.conn.poll():
                return worker.process.is_alive()
            message = worker.conn.recv()
        except (EOFError, OSError):
            return False
        if message[0] == "ready":
            worker.ready = True
        elif message[0] == "done":
            _, index, episode = message
            results[index] = episode
            worker.job = None
            if on_done is not None:
                on_done(index, episode)
        else:
            _, index, trace = message
            worker.job = None
            what = "a worker could not start" if index is None else f"episode {index} raised"
            raise RunnerError(f"{what} (worker {worker.process.pid}):\n{trace}")
        return True

    def _replace(self, worker: _Worker, queue: list[int]) -> None:
        """A dead worker: its job goes back to the front of the queue, a new worker takes its place."""
        if worker not in self._pool:
            return
        if not worker.ready:
            code = worker.process.exitcode
            self.close()
            raise RunnerError(f"a worker process died before it was ready (exit code {code})")
        if worker.job is not None:
            queue.append(worker.job)
        worker.process.join(timeout=1)
        worker.conn.close()
        self._pool[self._pool.index(worker)] = _Worker(self._ctx, self.spec, worker.core)
        self.restarts += 1

    def close(self) -> None:
        for worker in self._pool:
            worker.stop()
        self._pool = []


# ----------------------------------------------------------------------------- ray


class RayRunner(EpisodeRunner):
    """``workers`` Ray actors, each with its own controller built from ``spec``.

    Connects to ``address`` (or ``$SCBF_MUJOCO_RAY_ADDRESS``; none: a local Ray with
    ``workers`` CPUs). An actor that dies is restarted by Ray and its task retried."""

    backend = "ray"

    def __init__(self, spec: ControllerSpec, workers: int, address: str | None = None):
        ray = import_ray()
        address = address or os.environ.get(RAY_ADDRESS_ENV) or None
        if not ray.is_initialized():
            if address:
                ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
            else:
                ray.init(num_cpus=workers, ignore_reinit_error=True, log_to_driver=False, include_dashboard=False)
        self.spec, self.workers, self.address = spec, int(workers), address
        actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=-1)(_RayEpisodeActor)
        self._ray = ray
        # On the local Ray started here every actor is on this machine: a core each, as the
        # process backend's workers (worker_cores); on a cluster the cores are the nodes'.
        cores = [None] * self.workers if address else worker_cores(self.workers)
        self._actors = [actor.remote(spec, core) for core in cores]

    def run(self, jobs: Sequence[EpisodeJob], on_done: OnDone | None = None) -> list[Episode]:
        ray = self._ray
        pending = {}
        results: dict[int, Episode] = {}
        queue = list(range(len(jobs)))[::-1]
        idle = list(self._actors)
        while len(results) < len(jobs):
            while idle and queue:
                index = queue.pop()
                actor = idle.pop()
                pending[actor.play.remote(jobs[index])] = (index, actor)
            done, _ = ray.wait(list(pending), num_returns=1)
            index, actor = pending.pop(done[0])
            try:
                results[index] = ray.get(done[0])
            except ray.exceptions.RayTaskError as err:
                raise RunnerError(f"episode {index} raised in a Ray actor:\n{err}") from None
            idle.append(actor)
            if on_done is not None:
                on_done(index, results[index])
        return [results[i] for i in range(len(jobs))]

    def close(self) -> None:
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []


class _RayEpisodeActor:
    def __init__(self, spec: ControllerSpec, core: int | None = None):
        stay_on_core(core)
        self.controller = spec.build()
        self.env = ScbfEnv(self.controller.scenario)

    def play(self, job: EpisodeJob) -> Episode:
        return play(self.env, self.controller, job)


def import_ray():
    """Ray, or a one-line ImportError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ImportError("the ray backend needs Ray: pip install -e '.[ray]' (or pip install 'ray>=2.9')") from None
    return ray


# ----------------------------------------------------------------------------- choosing


def make_runner(controller: Controller, env: ScbfEnv | None = None, backend: str | None = None,
                workers: int | None = None, ray_address: str | None = None) -> EpisodeRunner:
    """The runner for a controller.

    Args:
        controller: plays the episodes itself (serial) or is rebuilt in each worker from
            its ``spec``.
        env: the env of the serial backend (default one for the controller's scenario).
        backend: "serial", "process" or "ray" (default: "process" with more than one worker,
            else "serial").
        workers: worker count (default the usable cores; 1 means serial unless the
            backend is named).
        ray_address: a Ray cluster's address (ray backend).

    Returns:
        An :class:`EpisodeRunner`; close it (or use it as a context manager) when done.
    """
    workers = usable_cores() if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if backend is None:
        backend = "process" if workers > 1 else "serial"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "serial":
        return SerialRunner(env or ScbfEnv(controller.scenario), controller)
    spec = getattr(controller, "spec", None)
    if spec is None:
        raise ValueError(f"{type(controller).__name__} has no spec to rebuild it in workers; use backend='serial'")
    if backend == "process":
        return ProcessRunner(spec, workers)
    return RayRunner(spec, workers, ray_address)


def _start_pool_worker(cores, parent_pid: int | None) -> None:
    """Task-pool initializer: this worker dies with the caller (a killed benchmark's workers
    otherwise ran their task to its end, minutes later) and, given a queue of ``cores``, stays
    on the next core of it. It ignores Ctrl-C, which reaches the terminal's whole process group:
    the caller ends its workers then (:func:`_stop_pool`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid is not None:
        die_with_parent(parent_pid)
    if cores is not None:
        stay_on_core(cores.get())


def run_tasks(tasks: Sequence[tuple[Any, Callable[..., Any], tuple]], workers: int,
              on_done: Callable[[Any, Any], None] | None = None, in_process: bool = True,
              pin_cores: bool = False, on_wait: Callable[[], None] | None = None,
              wait_s: float = 60.0,
              follow: Callable[[Any, Any], Sequence[tuple[Any, Callable[..., Any], tuple]]] | None = None) -> dict:
    """``fn(*args)`` for every ``(key, fn, args)`` of ``tasks``; the results by key.

    ``workers`` spawned processes (``fn`` and ``args`` must pickle), each taking the next task in
    order as it is free; with one worker and ``in_process``, here, in order. ``on_done(key,
    result)`` as each task ends; ``follow(key, result)``: the tasks that a task's result makes
    possible, queued behind those waiting (their results are returned too); ``on_wait()`` every
    ``wait_s`` seconds while processes work and none ends (a progress report). ``pin_cores``: a core
    each, as the episode runner's workers. A task's exception is raised here."""
    results: dict = {}
    queue = list(tasks)
    if workers <= 1 and in_process:
        while queue:
            key, fn, args = queue.pop(0)
            results[key] = fn(*args)
            if on_done is not None:
                on_done(key, results[key])
            if follow is not None:
                queue.extend(follow(key, results[key]))
        return results
    import concurrent.futures as cf

    ctx = mp.get_context("spawn")
    cores = None
    if pin_cores:
        cores = ctx.Queue()
        for core in worker_cores(max(1, workers)):
            cores.put(core)
    # the pool starts its workers from the thread that submits, this one
    with cf.ProcessPoolExecutor(max(1, workers), mp_context=ctx, initializer=_start_pool_worker,
                                initargs=(cores, _starter_pid())) as pool:
        futures: dict = {}

        def submit(more) -> set:
            new = {pool.submit(fn, *args): key for key, fn, args in more}
            futures.update(new)
            return set(new)
        try:
            pending = submit(queue)
            while pending:
                finished, pending = cf.wait(pending, timeout=wait_s if on_wait is not None else None,
                                            return_when=cf.FIRST_COMPLETED)
                if not finished:
                    on_wait()
                for future in finished:
                    key = futures[future]
                    results[key] = future.result()
                    if on_done is not None:
                        on_done(key, results[key])
                    if follow is not None:
                        pending |= submit(follow(key, results[key]))
        except BaseException:
            _stop_pool(pool)
            raise
    return results


def _stop_pool(pool) -> None:
    """Drop the tasks not started and end the workers now. Leaving the pool's ``with`` block on
    an exception (Ctrl-C, a task's error) otherwise waits for every queued task to run, its
    result thrown away: an interrupted 10,000-episode soak ran on, unrecorded, for its remaining
    episodes. The executor has no way to end its workers but their processes."""
    workers = list((getattr(pool, "_processes", None) or {}).values())     # shutdown forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        try:
            process.kill()      # their solver processes die with them (die_with_parent)
        except (OSError, ValueError):
            pass
