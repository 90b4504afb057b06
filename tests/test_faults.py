"""Faults anywhere: a command killed with SIGKILL at a random moment, then run again, leaves the
same files as a run that was never interrupted (apart from the timing fields), the killed one with
compiled callbacks and the uninterrupted one with interpreted ones (the same arithmetic, about 2x
slower, as a slower machine would be: a benchmark and a run over seeds give the same numbers on
either); a full disk or a read-only output folder stops a run with one line, and loses nothing."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from scbf_mujoco.episodes.timing import run_results
from scbf_mujoco.problem.files import EXIT_IO_ERROR

RNG = np.random.default_rng(20261215)          # the moments of the kills, fixed so a failure repeats


def start(args: list[str], compiled: bool = False) -> subprocess.Popen:
    env = {**os.environ, "SCBF_MUJOCO_COMPILE": "1" if compiled else "0"}
    return subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True, env=env)    # its own process group: the kill takes its workers too


def finish(args: list[str], compiled: bool = False) -> None:
    proc = start(args, compiled)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err.decode()[-2000:]


def killed_and_rerun(args: list[str], out: Path, marker: str, compiled: bool) -> None:
    """SIGKILL the command and all its processes at a random moment after its first piece of
    work is on disk (``marker``, a glob under ``out``), then run it again to the end."""
    proc = start(args, compiled)
    deadline = time.monotonic() + 600
    while not any(out.glob(marker)) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(RNG.uniform(0.0, 0.4))
    assert proc.poll() is None, "the command ended before it could be killed: nothing was tested"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    finish(args, compiled)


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
    killed_and_rerun([*command, "--out", str(resumed)], resumed, marker, compiled=True)
    finish([*command, "--out", str(whole)], compiled=False)
    expected = run_results(whole)
    assert expected, "the command wrote no results"
    assert run_results(resumed) == expected


def _mount_tmpfs(where: Path, size: str) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True).returncode == 0


def _fill(disk: Path) -> None:
    """Write to ``disk`` until it has no byte left."""
    with open(disk / "filler", "wb", buffering=0) as f:
        for chunk in (1 << 20, 1 << 12, 1):
            try:
                while True:
                    f.write(b"\0" * chunk)
            except OSError as err:
                assert err.errno == errno.ENOSPC, err


RUN = ["scbf_mujoco.run", "tracking", "--rl-steps", "3", "--episode-steps", "10", "--eval-episodes", "2", "-q"]


def _stopped_by(proc: subprocess.Popen, out: Path, fault: str, disk: Path) -> None:
    """Wait until ``proc`` has written a checkpoint newer than the one it started from, put the
    fault on its disk, and check that it stops with one line and loses nothing."""
    checkpoint = out / "checkpoint.json"
    before = checkpoint.read_text() if checkpoint.is_file() else None
    deadline = time.monotonic() + 600
    while proc.poll() is None and time.monotonic() < deadline and (
            not checkpoint.is_file() or checkpoint.read_text() == before):
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before the fault: nothing was tested"
    if fault == "full disk":
        _fill(disk)
    else:
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
    _, err = proc.communicate(timeout=600)
    # one line, besides the notices of a first compile (an empty cache) that came before the fault
    message = [line for line in err.decode().strip().splitlines() if not line.startswith("scbf_mujoco: compiling ")]
    assert proc.returncode == EXIT_IO_ERROR, err.decode()[-2000:]
    assert len(message) == 1 and "Traceback" not in message[0], message
    assert str(out) in message[0] and "--resume" in message[0], message[0]
    assert json.loads(checkpoint.read_text())["next_step"] >= 1          # the last checkpoint is whole
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
    if fault == "full disk":
        (disk / "filler").unlink()
    else:
        subprocess.run(["mount", "-o", "remount,rw", str(disk)], check=True)


@pytest.mark.slow
def test_a_full_disk_or_a_read_only_folder_stops_a_run_with_one_line_and_loses_nothing(tmp_path):
    """In the middle of learning the output folder's disk fills up; after --resume it becomes
    read-only: each time the run stops with one line naming the file, the last checkpoint is
    complete and no partial file is left; with the fault gone, --resume finishes with the files
    of an uninterrupted run."""
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "16m"):
        pytest.skip("mounting a small tmpfs needs root (CI runs as root)")
    try:
        out = disk / "run"
        # compiled callbacks: half the time of interpreted ones, and the same files (the kill test)
        _stopped_by(start([*RUN, "--out", str(out)], compiled=True), out, "full disk", disk)
        _stopped_by(start([*RUN, "--resume", str(out)], compiled=True), out, "read-only folder", disk)
        finish([*RUN, "--resume", str(out)], compiled=True)
        whole = tmp_path / "whole"
        finish([*RUN, "--out", str(whole)], compiled=True)
        assert run_results(out) == run_results(whole)
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)
