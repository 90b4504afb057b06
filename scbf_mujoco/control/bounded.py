"""Solves that always end: an NLP solver run in a child process that is killed at its time limit.

Why a process: FATROP's inertia correction (``IpSearchDirImpl::compute_search_dir``,
casadi 3.8's FATROP 1.1.8) loops ``while (!solved)`` without a bound: when the
linear solver keeps reporting a rank-deficient constraint Jacobian, the dual
regularisation it retries with never grows, so the loop never ends. ``max_iter``
counts outer iterations and never gets a say, CasADi's ``iteration_callback`` is
not reached from inside the loop, and no option bounds it. Neither can a thread
be stopped from outside. A process can: the solver lives in a forked child that
serves solve requests through shared memory; the parent waits at most the time
limit and, past it, kills the child (SIGKILL) and forks a fresh one from its own
untouched copy of the solver. A crash of the solver (a segfault) is caught the
same way.

Under the wall clock a child that runs past its limit is not killed: it finishes the request
late (its answer is dropped) and serves the next one, unless it is still busy LATE_LIMIT_S after
the request (FATROP's endless loop) or its late answer is a failure. Killed at once, as before,
its replacement's warm-up solve fell inside the next step's limit, which left too little for the
solve: the next attempt timed out too, its child was killed, and so on; measured on
``forest_dense`` (one controller, idle machine): after one timeout at step 34, every step to the
end of the episode fell back to the previous plan, and the next episodes of that controller with it.

A replacement forked inside a step costs that step the fork (6-14 ms for the controller's
process) and the new child's warm-up solve (15-20 ms), measured in the soak. So a solver can keep
a spare: a child forked and warmed ahead of need (:meth:`BoundedSolver.keep_spare`, which the
controller calls at the end of a step that has time left), taken over at once when the serving
child is killed. The spare is forked from the same untouched solver and warmed with the same
request as any replacement, so which of the two serves gives the same numbers.

Overhead per solve: two pipe messages, with both processes kept on one core during the
solve (two same-core wake-ups), and copies of a few thousand doubles; the solver reads and
writes the shared memory directly (CasADi's buffer interface). Where ``fork`` does not
exist (Windows) the solver runs in-process and cannot be bounded; :attr:`BoundedSolver.bounded`
says which.
"""

from __future__ import annotations

import mmap
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .inplace import InPlace

CAN_FORK = "fork" in mp.get_all_start_methods()
CLOCKS = ("cpu", "wall")        # what a limit limits: the solver's CPU time or real time
WALL_BACKSTOP = (10.0, 1.0)   # a CPU-time limit also ends after max(10 x limit, 1 s) of wall time
WARM_UP_LIMIT_S = 30.0
MIN_FORK_S = 0.03           # wall clock: an attempt with less time left forks no solver process (6-22 ms)
LATE_LIMIT_S = 0.5          # wall clock: a child still on a timed-out request after this is hung, and killed
CHILD_NICENESS = 5


@dataclass(frozen=True)
class Attempt:
    """What one solver did with one solve request."""

    solver: str
    outcome: str         # "success", "failed", "timeout" or "crashed"
    status: str          # the solver's return status (or why it has none)
    iterations: int
    ms: float                        # wall time of the attempt, as the caller saw it
    x: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    g: np.ndarray | None = None
    cpu_ms: float = float("nan")     # CPU time the solver used (its process's clock)
    forked: bool = False             # a new solver process was started within this attempt
    spare: bool = False              # a spare child took over within this attempt (no fork)

    @property
    def success(self) -> bool:
        return self.outcome == "success"


def _cpu_getter():
    """sched_getcpu() where the C library has it (Linux), else a function returning -1."""
    try:
        import ctypes
        getcpu = ctypes.CDLL(None).sched_getcpu
        getcpu.restype = ctypes.c_int
        if hasattr(os, "sched_setaffinity") and getcpu() >= 0:
            return getcpu
    except (OSError, AttributeError):
        pass
    return lambda: -1


_current_cpu = _cpu_getter()


def _stay_on(cpu: int):
    """Keep this process on ``cpu`` (where its solver child runs) until the returned function
    is called, which gives back the cores it had. Both wake-ups of a solve then stay on one
    core: measured 0.3 ms a solve less, since a wake-up across cores costs ~80 us in this VM
    against ~14 us on the same core, and the parent otherwise drifts to the other core."""
    if cpu < 0:
        return lambda: None
    try:
        allowed = os.sched_getaffinity(0)
        if allowed == {cpu}:
            return lambda: None
        os.sched_setaffinity(0, {cpu})
    except OSError:
        return lambda: None

    def release() -> None:
        try:
            os.sched_setaffinity(0, allowed)
        except OSError:
            pass
    return release


def _cpu_clock_of(pid: int) -> int | None:
    """The id of another process's CPU-time clock, for ``time.clock_gettime`` (POSIX), or None."""
    try:
        import ctypes
        clock = ctypes.c_int()
        if ctypes.CDLL(None).clock_getcpuclockid(pid, ctypes.byref(clock)) == 0:
            time.clock_gettime(clock.value)
            return clock.value
    except (OSError, AttributeError):
        pass
    return None


def die_with_parent(parent_pid: int | None = None) -> None:
    """Linux: this process gets SIGKILL when its parent dies, even while it hangs in C.

    The kernel sends it when the *thread* that started the process ends, so it is asked for
    only by processes started from the main thread; the others end when their pipe closes.
    With ``parent_pid``, a parent already gone before the request (the kernel would never
    send the signal then) ends this process at once."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            ctypes.CDLL(None).prctl(1, signal.SIGKILL)          # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            return
        if parent_pid is not None and os.getppid() != parent_pid:
            os._exit(1)


class _Buffers:
    """Anonymous shared memory (inherited by a forked child): inputs x0, p; outputs x, lam_g, g."""

    def __init__(self, n_w: int, n_p: int, n_g: int):
        sizes = {"x0": n_w, "p": n_p, "x": n_w, "lam_g": n_g, "g": n_g}
        self._map = mmap.mmap(-1, 8 * max(sum(sizes.values()), 1))
        view = np.frombuffer(self._map, dtype=float)
        self.arrays: dict[str, np.ndarray] = {}
        offset = 0
        for name, n in sizes.items():
            self.arrays[name] = view[offset:offset + n]
            offset += n


class _DirectCall:
    """An nlpsol evaluated in place (:class:`~scbf_mujoco.control.inplace.InPlace`): it reads x0
    and p from, and writes x, lam_g and g into, the given arrays (measured: 0.35 ms a solve less
    than a keyword call; the same numbers to the last bit)."""

    def __init__(self, solver: ca.Function, arrays: dict[str, np.ndarray], lbg: np.ndarray, ubg: np.ndarray):
        # nlpsol's defaults for the inputs not given, spelled out: an unset buffer entry reads as 0.
        self._call = InPlace(solver, {name: arrays[name] for name in ("x0", "p", "x", "lam_g", "g")},
                             defaults={"lbx": -np.inf, "ubx": np.inf})
        self._call.inputs["lbg"][:] = lbg
        self._call.inputs["ubg"][:] = ubg

    def __call__(self) -> tuple[bool, str, int]:
        """Solve; (success, return status, iterations)."""
        self._call()
        st = self._call.stats()
        return bool(st.get("success", False)), str(st.get("return_status", "")), int(st.get("iter_count", 0))


def _serve(conn, solver: ca.Function, buffers: _Buffers, lbg: np.ndarray, ubg: np.ndarray,
           warm_up: tuple[np.ndarray, np.ndarray] | None, parent_pid: int | None) -> None:
    """The child's loop: one message in, one solve, one message out, until the pipe closes.

    With ``warm_up = (x0, p)`` it first solves that request, then says it is ready. With
    ``parent_pid`` (forked from the parent's main thread) it dies with that parent.
    """
    if parent_pid is not None:
        die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C is the parent's to handle
    try:
        os.nice(CHILD_NICENESS)      # a hung solver must not delay its parent's wake-up at the limit
    except OSError:
        pass
    a = buffers.arrays
    solve = _DirectCall(solver, a, lbg, ubg)
    on_cpu = -1
    if warm_up is not None:
        a["x0"][:], a["p"][:] = warm_up
        solve()
        conn.send_bytes(b"ready")
    while True:
        try:
            cpu = int.from_bytes(conn.recv_bytes(), "little", signed=True)
        except (EOFError, OSError):
            os._exit(0)
        if cpu >= 0 and cpu != on_cpu:
            # run where the (now waiting) parent just ran: its caches are warm there, and
            # the scheduler would otherwise wake the child on any core (~1 ms per solve here)
            try:
                os.sched_setaffinity(0, {cpu})
                on_cpu = cpu
            except OSError:
                pass
        started = time.perf_counter()
        success, status, iterations = solve()
        conn.send((success, status, iterations, 1000 * (time.perf_counter() - started)))


class BoundedSolver:
    """One CasADi nlpsol whose every call ends within a time limit.

    Args:
        name: the solver's name in attempts and stats ("fatrop", "ipopt").
        solver: the nlpsol Function (its options bound the iterations).
        lbg, ubg: the constraint bounds (fixed for this NLP).
        isolate: run it in a child process (default: where ``fork`` exists).
        warm_up: a typical request (x0, p) that the first child solves before serving
            (:meth:`warm_up`): a forked child's first solve costs 5-10 ms more than later
            ones (its workspace is set up and its memory copied on first write).
    """

    def __init__(self, name: str, solver: ca.Function, lbg: np.ndarray, ubg: np.ndarray,
                 isolate: bool | None = None, warm_up: tuple[np.ndarray, np.ndarray] | None = None):
        self.name = name
        self.solver = solver
        self.lbg, self.ubg = np.asarray(lbg, float), np.asarray(ubg, float)
        self.bounded = CAN_FORK if isolate is None else bool(isolate and CAN_FORK)
        self.restarts = 0
        self.last_solver_ms = float("nan")   # the solve alone, timed inside the child
        self._n_w = solver.size1_in("x0")
        self._n_p = solver.size1_in("p")
        self._n_g = self.lbg.size
        self._buffers: _Buffers | None = None
        self._direct: _DirectCall | None = None     # the in-process call (not bounded)
        self._process = None
        self._conn = None
        self._finalizer = None
        self._ready = False
        self._cpu_clock = None
        self._warm_up = warm_up
        self._dead: list = []            # killed children, reaped when the next one starts
        self._started = 0.0              # when the current child was forked
        self._spare: _Child | None = None     # forked and warmed ahead of need (keep_spare)
        self._late_since: float | None = None  # when the request the child is still on was sent
        self.late_x: np.ndarray | None = None   # the solution of a late answer that converged
        self.spares_used = 0

    # ------------------------------------------------------------------ the child
    def _fork(self, warm: bool) -> _Child:
        """Fork a child; with ``warm`` it first solves the warm-up request. Replacements are
        warmed too: a fresh child's first solve pays for copying the parent's memory on write
        (measured: more than the first-choice limit with a 3 GB parent), and a cold replacement
        cut off in that first solve was killed and replaced by another as cold, so one late
        step became many. A warming child that runs out of an attempt's time is kept."""
        # Each child its own shared memory: a spare's warm-up solve writes its buffers while the
        # serving child may be solving the parent's request in its own.
        buffers = _Buffers(self._n_w, self._n_p, self._n_g)
        for process in self._dead:
            process.join(timeout=0.0)                     # reap the ones already gone; never wait
        self._dead = [p for p in self._dead if p.exitcode is None]
        parent, child = mp.get_context("fork").Pipe()
        process = mp.get_context("fork").Process(
            target=_serve, args=(child, self.solver, buffers, self.lbg, self.ubg, self._warm_up if warm else None,
                  os.getpid() if threading.current_thread() is threading.main_thread() else None),
            name=f"scbf-{self.name}-solver", daemon=True)
        process.start()
        child.close()
        return _Child(process, parent, buffers, not (warm and self._warm_up is not None), time.perf_counter(),
                      _cpu_clock_of(process.pid), weakref.finalize(self, _kill, process, parent))

    def _serve_with(self, child: _Child) -> None:
        self._process, self._conn, self._ready = child.process, child.conn, child.ready
        self._buffers = child.buffers
        self._started, self._cpu_clock, self._finalizer = child.started, child.cpu_clock, child.finalizer

    def _start(self, warm: bool = False) -> None:
        self._serve_with(self._fork(warm))

    def _kill(self, wait: bool = True) -> None:
        if self._finalizer is not None:
            self._finalizer.detach()
            _kill(self._process, self._conn, wait)
            if not wait:
                self._dead.append(self._process)
        self._process = self._conn = self._finalizer = None
        self._ready = False
        self._late_since = None

    def _take_spare(self) -> bool:
        """Serve with the spare, if there is one alive; whether it took over."""
        spare, self._spare = self._spare, None
        if spare is None:
            return False
        if not spare.process.is_alive():
            spare.finalizer()
            return False
        self._serve_with(spare)
        self.spares_used += 1
        return True

    def _spare_alive(self) -> bool:
        return self._spare is not None and self._spare.process.is_alive()

    def keep_spare(self, once_replaced: bool = False) -> bool:
        """Fork a spare child now, warmed, if this solver serves from a child and has none alive,
        or the replacement of a child killed at the end of an attempt (with ``once_replaced``:
        only if a child of it has been replaced before); whether one was forked. Costs the
        caller the fork (a few ms), so the controller calls it where a step has time left, and a
        replacement then costs no fork inside a step."""
        if not self.bounded or (once_replaced and not self.restarts):
            return False
        if self._process is None:              # killed at the end of an attempt: its replacement now
            if self._take_spare():
                return False
            self._start(warm=True)
            return True
        if self._spare_alive():
            return False
        if self._spare is not None:                 # dead: reaped before its replacement
            self._spare.finalizer()
        self._spare = self._fork(warm=True)
        return True

    def _wait_ready(self, limit_s: float) -> bool:
        """Wait (at most ``limit_s``) for a new child to finish its warm-up solve."""
        if not self._ready:
            try:
                self._ready = self._conn.poll(max(limit_s, 0.0)) and self._conn.recv_bytes() == b"ready"
            except (EOFError, OSError):
                self._ready = False
        return self._ready

    def close(self) -> None:
        """End the child processes, the spare too (a later solve starts a new one)."""
        self._kill()
        spare, self._spare = self._spare, None
        if spare is not None:
            spare.finalizer()

    def _finish_late(self, limit_s: float) -> bool:
        """Wait (at most ``limit_s``) for the child to finish the request an earlier attempt
        stopped waiting for; True when it is free (or was killed: hung past LATE_LIMIT_S, died, or
        its late answer a failure, so the caller replaces it)."""
        if self._late_since is None:
            return True
        hung_in = self._late_since + LATE_LIMIT_S - time.perf_counter()
        try:
            if self._conn.poll(max(min(limit_s, hung_in), 0.0)):
                success = self._conn.recv()[0]
                self._late_since = None
                x = self._buffers.arrays["x"]
                if success and np.all(np.isfinite(x)):
                    self.late_x = x.copy()
                else:
                    self.restarts += 1
                    self._kill(wait=False)      # a failed solve may spoil the next (see solve)
                return True
        except (EOFError, OSError):
            self.restarts += 1
            self._kill(wait=False)
            return True
        if time.perf_counter() - self._late_since > LATE_LIMIT_S:
            self.restarts += 1
            self._kill(wait=False)
            return True
        return False

    @property
    def late(self) -> bool:
        """The child is still on a request an attempt stopped waiting for (wall clock)."""
        return self._late_since is not None

    def collect_late(self) -> np.ndarray | None:
        """Without waiting: the solution of the late answer to a request an attempt stopped
        waiting for, once it has come and where the solve converged (each one once)."""
        if self._late_since is not None:
            self._finish_late(0.0)
        x, self.late_x = self.late_x, None
        return x

    def warm_up(self, limit_s: float = WARM_UP_LIMIT_S) -> bool:
        """Start the child now and wait for its warm-up solve; returns whether it is ready."""
        if not self.bounded:
            return True
        if self._process is None:
            self._start(warm=True)
        return self._wait_ready(limit_s)

    # ------------------------------------------------------------------ solving
    def _child_cpu_s(self) -> float:
        """CPU time (s) the child has used so far; NaN where the platform cannot tell."""
        try:
            return time.clock_gettime(self._cpu_clock)
        except (OSError, TypeError):
            return float("nan")

    def _wait_reply(self, time_limit_s: float, start: float, clock: str, cpu0: float) -> bool:
        """Wait for the child's answer until the limit on the chosen clock; True if it answered.

        On the CPU clock the limit is on the solver's own CPU time, so a machine busy with
        other work does not cut off a solve that would finish (and results do not depend
        on the load); a child starved of CPU is still cut off after WALL_BACKSTOP."""
        if clock == "wall" or not np.isfinite(cpu0):
            remaining = time_limit_s - (time.perf_counter() - start)
            return remaining > 0 and self._conn.poll(remaining)
        backstop = start + max(WALL_BACKSTOP[0] * time_limit_s, WALL_BACKSTOP[1])
        while True:
            cpu_left = time_limit_s - (self._child_cpu_s() - cpu0)
            wall_left = backstop - time.perf_counter()
            if not cpu_left > 0 or wall_left <= 0:     # NaN: the child is gone
                return self._conn.poll(0)
            if self._conn.poll(min(cpu_left, wall_left)):   # its CPU time cannot outrun the wall clock
                return True

    def solve(self, x0: np.ndarray, p: np.ndarray, time_limit_s: float, clock: str = "wall") -> Attempt:
        """One solve from guess ``x0`` with parameters ``p``, cut off after ``time_limit_s`` on
        ``clock``: "wall" (real time) or "cpu" (the solver's CPU time, see :meth:`_wait_reply`).

        A child cut off on the CPU clock, dead, or failed is killed at once and replaced at the
        next request (by the spare, or a fork: ~3 ms, and both processes then pay for copying
        memory on write); one cut off on the wall clock finishes late (module doc)."""
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        start = time.perf_counter()
        if not self.bounded:
            return self._solve_here(x0, p, start)
        forked = spare = False
        if not self._finish_late(time_limit_s):
            return Attempt(self.name, "timeout", f"no answer within {1000 * time_limit_s:.1f} ms: the solver "
                           "process is still on an earlier request", 0, 1000 * (time.perf_counter() - start))
        left_s = time_limit_s - (time.perf_counter() - start)
        if (clock == "wall" and self._process is None and not self._spare_alive()
                and left_s < MIN_FORK_S):
            # no child to serve (a hung one killed at the end of this attempt's time, or one killed
            # after a failure) and too little time to fork one: forking now would run past the limit
            # (measured: 93-104 ms attempts of a 70 ms limit; IPOPT replacements forked with 2-22 ms
            # left, late steps of the full soak); it is forked after the step (keep_spare)
            return Attempt(self.name, "timeout", f"no answer within {1000 * time_limit_s:.1f} ms: no solver "
                           "process, and too little time to fork one; replaced after this step", 0,
                           1000 * (time.perf_counter() - start))
        if self._process is not None and not self._process.is_alive():     # died between requests
            self.restarts += 1
            self._kill(wait=False)
        if self._process is None:
            spare = self._take_spare()
            if not spare:
                self._start(warm=True)
                forked = True
        reply, ready = None, self._wait_ready(time_limit_s - (time.perf_counter() - start))
        if not ready and self._process.is_alive() and time.perf_counter() - self._started < WARM_UP_LIMIT_S:
            # still in its warm-up solve: out of time for this attempt, but kept, warm for the next
            return Attempt(self.name, "timeout", f"no answer within {1000 * time_limit_s:.1f} ms: the new solver "
                           "process is still in its warm-up solve", 0, 1000 * (time.perf_counter() - start),
                           forked=forked, spare=spare)
        cpu0 = cpu1 = float("nan")
        if ready:
            a = self._buffers.arrays
            a["x0"][:] = x0
            a["p"][:] = p
            cpu = _current_cpu()
            released = _stay_on(cpu)
            try:
                cpu0 = self._child_cpu_s()
                self._conn.send_bytes(cpu.to_bytes(4, "little", signed=True))
                ready = self._wait_reply(time_limit_s, start, clock, cpu0)
                cpu1 = self._child_cpu_s()
                reply = self._conn.recv() if ready else None
            except (EOFError, OSError):
                reply, ready = None, True                 # the child died under the solve
            finally:
                released()
        ms = 1000 * (time.perf_counter() - start)
        cpu_ms = 1000 * (cpu1 - cpu0)
        if reply is None:
            outcome = "crashed" if ready or not self._process.is_alive() else "timeout"
            if outcome == "timeout" and clock == "wall":
                self._late_since = start        # kept: it finishes late and serves again (module doc)
                status = f"no answer within {1000 * time_limit_s:.1f} ms (wall time); the solver finishes it late"
            else:
                self.restarts += 1
                self._kill(wait=False)     # replaced at the next request: forking now would slow this step
                status = ("the solver process died" if outcome == "crashed" else
                          f"no answer within {1000 * time_limit_s:.1f} ms ({clock} time); solver process killed")
            return Attempt(self.name, outcome, status, 0, ms, cpu_ms=cpu_ms, forked=forked, spare=spare)
        success, status, iterations, self.last_solver_ms = reply
        if clock == "cpu" and cpu_ms > 1000 * time_limit_s:
            # Answered past its limit because the check came late (a busy machine): the outcome
            # must not depend on when the check ran, so it is a timeout like any other.
            return Attempt(self.name, "timeout", f"answered after {cpu_ms:.1f} ms of CPU time, past its "
                           f"{1000 * time_limit_s:.1f} ms limit", iterations, ms, cpu_ms=cpu_ms, forked=forked,
                           spare=spare)
        a = self._buffers.arrays
        x = a["x"].copy()
        finite = bool(np.all(np.isfinite(x)))
        if not (success and finite):
            # A solver that failed may keep state that spoils its next solve (measured: after a
            # failed solve with NaN parameters FATROP's next, ordinary solve never returned), so
            # the next request gets a fresh process, as after a timeout.
            self.restarts += 1
            self._kill(wait=False)
        return Attempt(self.name, "success" if success and finite else "failed", status, iterations, ms,
                       x=x, lam_g=a["lam_g"].copy(), g=a["g"].copy(), cpu_ms=cpu_ms, forked=forked, spare=spare)

    def _solve_here(self, x0: np.ndarray, p: np.ndarray, start: float) -> Attempt:
        if self._direct is None:
            self._buffers = self._buffers or _Buffers(self._n_w, self._n_p, self._n_g)
            self._direct = _DirectCall(self.solver, self._buffers.arrays, self.lbg, self.ubg)
        a = self._buffers.arrays
        a["x0"][:] = x0
        a["p"][:] = p
        success, status, iterations = self._direct()
        x = a["x"].copy()
        success = success and bool(np.all(np.isfinite(x)))
        ms = 1000 * (time.perf_counter() - start)
        return Attempt(self.name, "success" if success else "failed", status, iterations, ms,
                       x=x, lam_g=a["lam_g"].copy(), g=a["g"].copy(), cpu_ms=ms)


@dataclass
class _Child:
    """A solver process and its handles."""

    process: object
    conn: object
    buffers: _Buffers
    ready: bool               # its warm-up solve is done (or it had none)
    started: float            # when it was forked (perf_counter)
    cpu_clock: object
    finalizer: weakref.finalize


def _kill(process, conn, wait: bool = True) -> None:
    """Close the pipe and SIGKILL the child (it may be stuck in C, where nothing else reaches it);
    ``wait`` for it to be gone (a few ms for a large process) or leave it to be reaped later."""
    try:
        conn.close()
    except OSError:
        pass
    if process.is_alive():
        try:
            os.kill(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    if wait:
        process.join(timeout=5.0)
