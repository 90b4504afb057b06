"""The controller registry: the built-ins, bad names, and a controller defined outside the
package benchmarked on the process backend (its workers rebuild it from the same reference)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from scbf_mujoco import controllers
from scbf_mujoco.control.controller import Controller

OUTSIDE = textwrap.dedent('''
    """A controller of a third party: drive straight on at a fixed speed."""
    import numpy as np

    from scbf_mujoco.control.controller import SolveStats


    class Straight:
        def __init__(self, scenario, speed=0.4):
            self.scenario, self.speed = scenario, speed
            self.theta0, self.last_stats, self.last_plan = np.zeros(1), None, None

        def reset(self):
            self.last_stats = None

        def act(self, x, t, theta=None, obstacles=None):
            self.last_stats = SolveStats(solve_ms=0.01, iterations=0, status="ok", solver="none", fallback=False,
                                         success=True, max_slack=0.0)
            return np.array([self.speed, 0.0])

        def believed_circles(self, theta=None, obstacles=None):
            return ()

        def close(self):
            pass


    def make(scenario, **options):
        return Straight(scenario, **options)
''')


def test_builtins_are_registered_with_what_they_promise():
    names = controllers.names()
    assert names[:2] == ["distance", "cbf"] and {"scbf-onestep", "scbf-conformal", "cbf-qp"} <= set(names)
    assert all(controllers.entry(n).chance_constrained for n in names if n.startswith("scbf"))
    assert not controllers.entry("cbf-qp").chance_constrained


def test_unknown_and_unimportable_names_are_clear_errors():
    with pytest.raises(ValueError, match="unknown controller 'magic'"):
        controllers.entry("magic")
    with pytest.raises(ValueError, match="cannot import make from no_such_module"):
        controllers.entry("no_such_module:make")
    with pytest.raises(ValueError, match="registered already"):
        controllers.register("cbf", lambda sc: None)


@pytest.mark.parametrize("backend", ["process", "ray"])
def test_an_outside_controller_is_benchmarked_on_worker_processes(tmp_path, backend):
    if backend == "ray":
        pytest.importorskip("ray")
    (tmp_path / "mymod.py").write_text(OUTSIDE)
    sys.path.insert(0, str(tmp_path))
    try:
        made = controllers.make("mymod:make", "tracking", speed=0.3)
        assert isinstance(made, Controller) and made.spec.build().speed == 0.3
    finally:
        sys.path.remove(str(tmp_path))
    env = {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = tmp_path / "bench"
    done = subprocess.run([sys.executable, "-m", "scbf_mujoco.benchmark", "--controllers", "mymod:make",
                           "--scenarios", "tracking", "--episodes", "2", "--workers", "2", "--backend", backend, "-q",
                           "--out", str(out)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    row = json.loads((out / "cells" / "tracking" / "mymod:make.json").read_text())
    assert row["episodes"] == 2 and row["failure_rate"] == 1.0      # straight on into the obstacles
    assert "| mymod:make |" in (out / "benchmark.md").read_text()


def test_an_installed_package_registers_its_controller_through_the_entry_point_group(tmp_path):
    """An installed distribution (here: its metadata on the path) names its factory in the
    entry-point group ``scbf_mujoco.controllers``; the registry lists and builds it by name."""
    (tmp_path / "mymod.py").write_text(OUTSIDE)
    info = tmp_path / "mymod-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mymod\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{controllers.ENTRY_POINT_GROUP}]\nstraight = mymod:make\n")
    script = ("from scbf_mujoco import controllers, benchmark\n"
              "assert controllers.names()[-1] == 'straight', controllers.names()\n"
              "c = controllers.make('straight', 'tracking', speed=0.2)\n"
              "print(type(c).__name__, c.act(None, 0.0)[0])\n"
              "print(benchmark.parse_names('straight', benchmark.controller_names(), 'controller'))\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["Straight", "0.2", "['straight']"]


@pytest.mark.parametrize("scenario", ["tracking", "sidewalk"])
def test_the_oracle_is_told_the_true_radii_of_the_same_layouts(scenario):
    """The oracle meets the layouts every other controller meets (drawn from the same seeds), is
    told their true radii where the others are told the believed ones, and plans with them."""
    from scbf_mujoco.problem.scenario import load
    from scbf_mujoco.sim.env import ScbfEnv

    oracle = controllers.make("oracle", scenario)
    try:
        assert oracle.scenario == controllers.told_true_radii(scenario)
        for seed in (3, 4):
            told, truth = ScbfEnv(load(scenario)), ScbfEnv(oracle.scenario)
            _, believed_info = told.reset(seed=seed)
            _, oracle_info = truth.reset(seed=seed)
            layout = [[(o.center, o.radius, o.velocity) for o in env.obstacles] for env in (told, truth)]
            assert layout[0] == layout[1] and layout[0]
            true_radii = [o.radius for o in told.obstacles]
            assert oracle_info["obstacles"][:, 4].tolist() == true_radii
            assert believed_info["obstacles"][:, 4].tolist() == [o.believed_radius for o in told.obstacles]
            assert believed_info["obstacles"][:, 4].tolist() != true_radii       # the others are told wrong
            circles = oracle.believed_circles(oracle.theta0, oracle_info["obstacles"])
            assert [r - oracle.footprint for *_, r in circles] == pytest.approx(true_radii)
    finally:
        oracle.close()
