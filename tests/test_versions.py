"""The environment is the one the tables were made with, and every result says which it was."""

from __future__ import annotations

import json
from importlib import metadata

from scbf_mujoco.problem.versions import mismatched_pins, pinned_versions, software_versions


def test_physics_and_solvers_are_pinned_and_installed_at_their_pins():
    pins = pinned_versions()
    assert {"mujoco", "casadi"} <= set(pins), pins
    assert mismatched_pins() == {}, ("installed versions differ from pyproject.toml's pins; "
                                     "the recorded closed loops and the tables are not theirs")


def test_versions_name_the_installed_packages():
    import casadi
    import mujoco
    import numpy

    versions = software_versions()
    assert versions["mujoco"] == mujoco.__version__
    assert versions["casadi"] == casadi.__version__
    assert versions["numpy"] == numpy.__version__


def test_metrics_json_lists_the_versions(tmp_path):
    from scbf_mujoco.run import main

    main(["tracking", "--rl-steps", "0", "--eval-episodes", "1", "--episode-steps", "3", "-q",
          "--out", str(tmp_path / "run")])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["versions"] == software_versions()


def test_the_code_version_moves_with_the_code_and_not_with_the_docs(tmp_path):
    """A checkout's code version is its last commit of the package, the model or the scenarios: a
    commit of docs alone keeps it, an uncommitted scenario edit marks it dirty, and committing that
    edit gives the new commit."""
    import subprocess

    from scbf_mujoco.problem.versions import code_version

    def git(*args):
        return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path,
                              check=True, capture_output=True, text=True).stdout.strip()

    for path in ("scbf_mujoco/a.py", "scenarios/s.toml", "docs/d.md"):
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text("1\n")
    git("init", "-q")
    git("add", "-A")
    git("commit", "-qm", "code")
    first = git("rev-parse", "HEAD")
    assert code_version(tmp_path) == first[:12]
    (tmp_path / "docs/d.md").write_text("2\n")
    git("commit", "-qam", "docs")
    assert code_version(tmp_path) == first[:12]
    (tmp_path / "scenarios/s.toml").write_text("2\n")
    assert code_version(tmp_path) == first[:12] + "-dirty"
    git("commit", "-qam", "scenario")
    assert code_version(tmp_path) == git("rev-parse", "HEAD")[:12] != first[:12]
    assert code_version(tmp_path / "docs") == metadata.version("scbf-mujoco")        # not a checkout's root
