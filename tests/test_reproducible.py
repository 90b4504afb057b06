"""Same command, same numbers: with the "iterations" budget a run's files do not depend on the
machine's speed (compiled against interpreted callbacks: the same arithmetic, about 2x slower,
as a slower machine would be) nor on its load (two busy processes beside it), apart from the
documented timing fields (:data:`scbf_mujoco.episodes.timing.TIMING_FIELDS`). A benchmark and a run
over seeds, compiled against interpreted: ``tests/test_faults.py`` (killed and run again compiled,
against an uninterrupted interpreted run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from scbf_mujoco.episodes.timing import TIMING_FIELDS, run_results, without_timing

SHORT = ["--rl-steps", "1", "--episode-steps", "15", "--eval-episodes", "2", "-q"]
BURN = "import time\nend = time.time() + 600\nwhile time.time() < end: pass\n"


def command(args: list[str], compiled: bool) -> None:
    env = {**os.environ, "SCBF_MUJOCO_COMPILE": "1" if compiled else "0"}
    done = subprocess.run([sys.executable, "-m", *args], env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]


def busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(n)]


def test_timing_fields_are_dropped_at_any_depth_and_only_they():
    row = {"a": 1, "wall_s": 3.0, "b": {"solve_ms_median": 2.0, "deadline_misses": 1, "net_cuts": 0},
           "c": [{"wall_s": 1}]}
    assert without_timing(row) == {"a": 1, "b": {"net_cuts": 0}, "c": [{}]}
    assert "net_cuts" not in TIMING_FIELDS and "closed_loop_cost" not in TIMING_FIELDS
    assert without_timing({"learning_wall_s_std": 1.0, "failure_rate_std": 0.1}) == {"failure_rate_std": 0.1}


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["tracking", "path_planning"])
def test_the_main_command_gives_the_same_files_on_a_slow_and_a_busy_machine(tmp_path, scenario):
    runs = {"compiled": True, "interpreted": False}
    if scenario == "tracking":
        runs["busy"] = True
    files = {}
    for name, compiled in runs.items():
        burners = busy(2) if name == "busy" else []
        try:
            command(["scbf_mujoco.run", scenario, *SHORT, "--out", str(tmp_path / name)], compiled)
        finally:
            for b in burners:
                b.kill()
        files[name] = run_results(tmp_path / name)
    assert {"metrics.json", "theta.json", "history.csv"} <= set(files["compiled"])
    for name in runs:
        assert files[name] == files["compiled"], name
    metrics = files["compiled"]["metrics.json"]
    assert metrics["controllers"]["nominal"]["solver_health"]["net_cuts"] == 0


@pytest.mark.slow
def test_compiled_and_interpreted_solves_and_derivatives_agree_to_the_last_bit():
    """An exploring tracking episode into contact, the same poses fed to both: the same inputs and
    the same d pi / d theta at every step (a near-singular KKT system once made them differ)."""
    import numpy as np

    from scbf_mujoco.control.mpc import StochasticCbfMpc
    from scbf_mujoco.sim.env import ScbfEnv

    compiled = StochasticCbfMpc("tracking", compiled=True, isolate=False)
    interpreted = StochasticCbfMpc("tracking", compiled=False, isolate=False)
    env = ScbfEnv("tracking")
    pose, info = env.reset(seed=12345)
    rng = np.random.default_rng(0)
    for k in range(90):
        u = compiled.act(pose, k * 0.1, None, info["obstacles"])
        np.testing.assert_array_equal(interpreted.act(pose, k * 0.1, None, info["obstacles"]), u)
        (jc, ok_c), (ji, ok_i) = compiled.last_policy_jacobian(), interpreted.last_policy_jacobian()
        assert ok_c == ok_i, k
        np.testing.assert_array_equal(jc, ji)
        pose, _, _, _, info = env.step(u + rng.normal(0, [0.05, 0.15]))


def test_run_results_reads_every_kind_of_result_file_without_timing(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "m.json").write_text(json.dumps({"x": 1, "wall_s": 2.0}))
    (tmp_path / "checkpoint.json").write_text("{}")
    (tmp_path / "h.csv").write_text("rl_step,J,solve_ms_mean\n1,2.5,3.1\n")
    (tmp_path / "e.jsonl").write_text('{"index": 1, "solve_ms": [1.0]}\n{"index": 0, "ok": true}\n')
    (tmp_path / "stalls.jsonl").write_text('{"cpu": 0, "start": 1.0, "end": 1.2}\n')     # the machine's, not the run's
    assert run_results(tmp_path) == {"a/m.json": {"x": 1}, "e.jsonl": [{"index": 0, "ok": True}, {"index": 1}],
                                     "h.csv": [{"rl_step": "1", "J": "2.5"}]}
