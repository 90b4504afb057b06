"""Faults anywhere: a command killed with SIGKILL at a random moment, then run again, leaves the
same files as a run that was never interrupted (apart from the timing fields)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from scbf_mujoco.episodes.timing import run_results

RNG = np.random.default_rng(20261215)          # the moments of the kills, fixed so a failure repeats


def start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)      # its own process group: the kill takes its workers too


def finish(args: list[str]) -> None:
    proc = start(args)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err.decode()[-2000:]


def killed_and_rerun(args: list[str], out: Path, marker: str) -> None:
    """SIGKILL the command and all its processes at a random moment after its first piece of
    work is on disk (``marker``, a glob under ``out``), then run it again to the end."""
    proc = start(args)
    deadline = time.monotonic() + 600
    while not any(out.glob(marker)) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(RNG.uniform(0.0, 0.4))
    assert proc.poll() is None, "the command ended before it could be killed: nothing was tested"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    finish(args)


@pytest.mark.slow
@pytest.mark.parametrize("command, marker", [
    (["scbf_mujoco.run", "path_planning", "--seeds", "1-2", "--rl-steps", "3", "--episode-steps", "10",
      "--eval-episodes", "2", "--workers", "2", "-q"], "seed-*/checkpoint.json"),
    (["scbf_mujoco.benchmark", "--scenarios", "tracking", "--controllers", "cbf,scbf-cantelli,cbf-qp,distance",
      "--episodes", "2", "--workers", "2", "-q"], "cells/tracking/*.json"),
    (["scbf_mujoco.soak", "--episodes", "10", "--episode-steps", "6", "--workers", "2", "--budget", "iterations"],
     "episodes.jsonl"),
], ids=["run-seeds", "benchmark", "soak"])
def test_a_command_killed_at_a_random_moment_finishes_with_the_same_files(tmp_path, command, marker):
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    killed_and_rerun([*command, "--out", str(resumed)], resumed, marker)
    finish([*command, "--out", str(whole)])
    expected = run_results(whole)
    assert expected, "the command wrote no results"
    assert run_results(resumed) == expected
