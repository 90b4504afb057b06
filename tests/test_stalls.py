"""Machine stalls: the probe records a stall it is made to have (its process stopped for a
known time), and a late step is put down to the machine only where stalls cover its overrun."""

from __future__ import annotations

import os
import signal
import time

import pytest

from scbf_mujoco.episodes.stalls import StallProbe, explained, merged, read_stalls


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="needs Linux")
def test_the_probe_records_the_time_its_process_was_stopped(tmp_path):
    path = tmp_path / "stalls.jsonl"
    with StallProbe(path) as probe:
        processes = list(probe._processes)
        victim = processes[0]
        stopped = time.perf_counter()
        os.kill(victim.pid, signal.SIGSTOP)
        time.sleep(0.15)
        os.kill(victim.pid, signal.SIGCONT)
        resumed = time.perf_counter()
        time.sleep(0.2)
    stalls = read_stalls(path)
    covering = [(a, b) for a, b in stalls if a <= stopped + 0.002 and b >= resumed - 0.002]
    assert covering, (stalls, stopped, resumed)
    # at least as long as it was stopped, and not absurdly longer (a loaded VM adds its own ~100 ms stalls)
    assert all(0.15 - 0.005 <= b - a < 1.0 for a, b in covering)
    assert processes and not any(p.is_alive() for p in processes)      # the probes end with the block


def test_a_late_step_is_the_machines_only_where_stalls_cover_its_overrun():
    start = 100.0
    assert explained(start, 120.0, 90.0, [(start + 0.010, start + 0.050)])          # 40 ms of 30 ms over
    assert not explained(start, 120.0, 90.0, [(start + 0.010, start + 0.030)])      # 20 ms of 30
    assert not explained(start, 120.0, 90.0, [(start + 0.200, start + 0.300)])      # after the step
    both_cores = [(start + 0.010, start + 0.030), (start + 0.015, start + 0.032)]   # one stall seen twice
    assert merged(both_cores) == [(start + 0.010, start + 0.032)]
    assert not explained(start, 120.0, 90.0, both_cores)                            # 22 ms, not 37
    assert explained(start, 120.0, 90.0, [(start + 0.0, start + 0.015), (start + 0.05, start + 0.07)])
