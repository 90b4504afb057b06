"""Machine stalls: times when this machine ran none of a core's work, measured beside a soak.

A controller under the wall clock can only be as punctual as the machine lets it be. On this
project's 2-core VM, a soak on both cores saw a few steps per 10,000 take ~100 ms instead of
4-70 ms, and in those steps neither the controller's process nor its solver ran for 50-100 ms
(its CPU clock hardly advanced, it switched context once or twice). A probe that does nothing
but sleep 1 ms at a time, one per core at the controller's priority, saw the same ~100 ms gaps
at the same rate (10 in 120 s), while the kernel counted 60x more steal time than at rest; with
one soak worker (about one core busy), neither the probe nor the soak saw any gap over 10 ms.
The host takes the VM's cores away when both are busy. No controller can answer through that,
so the soak runs this probe and reports each late step beside the stalls that overlap it:
a late step that a stall explains is the machine's, one that none explains is the controller's.

Times are ``time.perf_counter()``, CLOCK_MONOTONIC on Linux: one clock for every process.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

SLEEP_S = 0.001
STALL_MS = 10.0       # a wake-up this much later than its 1 ms sleep explains is a stall
START_S = 30.0        # at most this long to wait for the probes to start (a spawned process imports)


def _probe(cpu: int, path: str, parent: int, started) -> None:
    """Sleep SLEEP_S at a time on ``cpu``; append every wake-up more than STALL_MS later than
    the sleep alone explains to ``path`` as ``{"cpu", "start", "end"}``; set ``started`` once
    measuring; end when the parent is gone. Ctrl-C is the parent's to handle (it ends the probes)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError):
        pass
    with open(path, "a", buffering=1) as sink:
        last = time.perf_counter()
        started.set()                            # after ``last``: from here on, any stall is measured
        while os.getppid() == parent:
            time.sleep(SLEEP_S)
            # from one wake-up to the next, not around the sleep alone: a stall that begins
            # while the probe is awake is measured too
            now = time.perf_counter()
            if 1000 * (now - last - SLEEP_S) > STALL_MS:
                sink.write(json.dumps({"cpu": cpu, "start": last, "end": now}) + "\n")
                now = time.perf_counter()        # the write is the probe's own time, not a stall
            last = now


class StallProbe:
    """One probe process per core this process may use, appending stalls to ``path``, while
    the ``with`` block runs (entered once every probe measures, or after ``START_S``)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._processes: list = []

    def __enter__(self) -> StallProbe:
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
        context = mp.get_context("spawn")
        events = []
        for cpu in cpus:
            started = context.Event()
            process = context.Process(target=_probe, args=(cpu, str(self.path), os.getpid(), started),
                                      name=f"scbf-stall-probe-{cpu}", daemon=True)
            process.start()
            self._processes.append(process)
            events.append(started)
        deadline = time.monotonic() + START_S
        for started in events:
            started.wait(max(deadline - time.monotonic(), 0.0))
        return self

    def __exit__(self, *exc) -> None:
        for process in self._processes:
            process.kill()
        for process in self._processes:
            process.join(timeout=5.0)
        self._processes = []


def read_stalls(path: str | Path) -> list[tuple[float, float]]:
    """The stalls recorded in ``path``, as (start, end) pairs (a line cut short is skipped)."""
    path = Path(path)
    if not path.is_file():
        return []
    stalls = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            stalls.append((float(row["start"]), float(row["end"])))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue
    return stalls


def merged(stalls: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The union of the stalls of every core, as disjoint intervals in time order."""
    union: list[list[float]] = []
    for a, b in sorted(stalls):
        if union and a <= union[-1][1]:
            union[-1][1] = max(union[-1][1], b)
        else:
            union.append([a, b])
    return [(a, b) for a, b in union]


def explained(started: float, solve_ms: float, deadline_ms: float, stalls: list[tuple[float, float]]) -> bool:
    """Whether a step that began at ``started`` and took ``solve_ms`` past its ``deadline_ms``
    overlapped stalls (of any core: which core the step ran on is not recorded) at least as
    long as its overrun, so that without them it would have been on time."""
    end = started + solve_ms / 1000
    overlap_ms = 1000 * sum(max(0.0, min(end, b) - max(started, a)) for a, b in merged(stalls))
    return overlap_ms >= solve_ms - deadline_ms


def stall_summary(stalls: list[tuple[float, float]]) -> dict:
    lengths = [1000 * (b - a) for a, b in stalls]
    return {"count": len(lengths), "total_ms": float(sum(lengths)), "max_ms": float(max(lengths, default=0.0))}
