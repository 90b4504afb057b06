"""Tests solve with interpreted NLP callbacks unless they ask for compiled ones (compiling takes ~20 s).
The compiled ones are compiled without optimisation (7 s instead of 18 s for the tracking NLP; the
same numbers to the last bit: no optimisation level changes IEEE arithmetic, and FMA contraction is
off), except where a test asks for the shipped flags (``test_compiled_callbacks_give_the_same_solution``).

The suite runs on two processes (pytest-xdist, ``-n 2`` in pyproject.toml, a file per process at a
time). A module marked ``wall_clock`` (its tests measure wall-clock time against a deadline) runs
alone: it holds an exclusive lock that every other test shares, so no other test loads the
machine meanwhile."""

import fcntl
import os

import pytest

os.environ.setdefault("SCBF_MUJOCO_COMPILE", "0")
os.environ.setdefault("SCBF_MUJOCO_CFLAGS", "-O0 -ffp-contract=off")

WALL_CLOCK = "wall_clock"


def _parallel() -> bool:
    return bool(os.environ.get("PYTEST_XDIST_WORKER"))


def _lock_file(tmp_path_factory):
    """One file for every worker of this run (their base temporary folders share a parent)."""
    return open(tmp_path_factory.getbasetemp().parent / "wall-clock.lock", "a")


@pytest.fixture(scope="module", autouse=True)
def _wall_clock_module_runs_alone(request, tmp_path_factory):
    if not _parallel() or request.node.get_closest_marker(WALL_CLOCK) is None:
        yield
        return
    with _lock_file(tmp_path_factory) as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)       # waits for the other worker's current test to end
        yield


@pytest.fixture(autouse=True)
def _other_tests_share_the_machine(request, tmp_path_factory):
    if not _parallel() or request.node.get_closest_marker(WALL_CLOCK) is not None:
        yield
        return
    with _lock_file(tmp_path_factory) as handle:
        fcntl.flock(handle, fcntl.LOCK_SH)       # waits while a wall-clock module runs
        yield
