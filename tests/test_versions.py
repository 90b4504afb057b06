"""The environment is the one the tables were made with, and every result says which it was."""

from __future__ import annotations

import json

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
