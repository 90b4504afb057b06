"""The command line, in-process and as a subprocess, on a short scenario."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from scbf_mujoco import run
from scbf_mujoco.learning import dpg
from scbf_mujoco.problem.scenario import scenario_dir
from scbf_mujoco.reporting.video import video_frame_count

SHORT = ["--rl-steps", "1", "--episode-steps", "25", "--eval-episodes", "2"]
METRIC_KEYS = {"episodes", "failure_rate", "failure_rate_ci95", "unsafe_step_rate", "min_clearance",
               "final_distance", "success_rate", "closed_loop_cost", "solve_ms_median", "solve_ms_p95", "fallbacks"}


def short_scenario(tmp_path: Path) -> Path:
    text = (scenario_dir() / "path_planning.toml").read_text()
    text = text.replace("episodes_per_step = 3", "episodes_per_step = 2")
    path = tmp_path / "short.toml"
    path.write_text(text.replace('name = "path_planning"', 'name = "short"'))
    return path


def test_full_run_in_process_writes_every_output(tmp_path, capsys):
    out = tmp_path / "run"
    code = run.main([str(short_scenario(tmp_path)), *SHORT, "--render", "--out", str(out),
                     "--json", str(tmp_path / "m.json")])
    assert code == 0
    assert capsys.readouterr().out.strip().endswith(str(out))
    for name in ("config.toml", "theta.json", "history.csv", "metrics.json", "checkpoint.json",
                 "figures/trajectories.png", "figures/performance.png", "figures/inputs.png", "compare.mp4"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert json.loads((tmp_path / "m.json").read_text()) == metrics
    assert {"scenario", "seed", "backoff", "epsilon", "controllers", "learning"} <= set(metrics)
    assert metrics["scenario"] == "short" and metrics["epsilon"] == 0.3 and metrics["backoff"] == "cantelli"
    for name in ("nominal", "learned"):
        m = metrics["controllers"][name]
        assert METRIC_KEYS <= set(m) and m["episodes"] == 2
        lo, hi = m["failure_rate_ci95"]
        assert 0 <= lo <= m["failure_rate"] <= hi <= 1
    assert metrics["learning"]["rl_steps"] == 1 and len(metrics["learning"]["J"]) == 1
    assert metrics["learning"]["wall_s"] > 0
    theta = json.loads((out / "theta.json").read_text())
    assert set(theta["theta"]) == set(theta["initial"])
    assert len((out / "history.csv").read_text().strip().splitlines()) == 2
    # the video: both panels side by side, one frame per control step
    import imageio_ffmpeg
    reader = imageio_ffmpeg.read_frames(str(out / "compare.mp4"))
    meta = next(reader)
    reader.close()
    assert meta["size"][0] == 2 * 400 + 6 and meta["size"][1] == 300
    assert video_frame_count(out / "compare.mp4") == 25
    # a saved theta is accepted back, and skips learning
    code = run.main([str(short_scenario(tmp_path)), "--theta", str(out / "theta.json"), "--episode-steps", "10",
                     "--eval-episodes", "1", "--out", str(tmp_path / "again"), "-q"])
    assert code == 0
    again = json.loads((tmp_path / "again" / "metrics.json").read_text())
    assert again["learning"]["rl_steps"] == 0 and "learned" in again["controllers"]


def test_subprocess_nominal_only(tmp_path):
    out = tmp_path / "nominal"
    proc = subprocess.run([sys.executable, "-m", "scbf_mujoco.run", "path_planning", "--rl-steps", "0",
                           "--episode-steps", "15", "--eval-episodes", "2", "--out", str(out), "--json",
                           str(tmp_path / "m.json")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(out)
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert set(metrics["controllers"]) == {"nominal"}
    assert "Traceback" not in proc.stderr


def bad_theta(tmp_path: Path, change) -> Path:
    from scbf_mujoco.control.theta import save_json, theta_layout
    from scbf_mujoco.problem.scenario import load
    lay = theta_layout(load("path_planning"))
    path = save_json(tmp_path / "theta.json", lay, lay.initial)
    data = json.loads(path.read_text())
    change(data["theta"])
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("case", ["unknown", "invalid", "theta_missing", "theta_extra", "theta_bounds",
                                  "unwritable", "not_empty", "conformal_unfitted"])
def test_bad_input_exits_2_with_one_line_and_leaves_nothing(tmp_path, case):
    out = tmp_path / "out"
    scenario = "path_planning"
    extra = []
    expect = ""
    if case == "unknown":
        scenario, expect = "trackng", "unknown scenario 'trackng'"
    elif case == "conformal_unfitted":
        extra, expect = ["--backoff", "conformal"], "needs a fitted beta"
    elif case == "invalid":
        bad = tmp_path / "bad.toml"
        bad.write_text((scenario_dir() / "tracking.toml").read_text().replace("epsilon = 0.1", "epsilon = 2"))
        scenario, expect = str(bad), "epsilon: must be < 1"
    elif case == "theta_missing":
        extra, expect = ["--theta", str(bad_theta(tmp_path, lambda t: t.pop("radius_1")))], "missing entries radius_1"
    elif case == "theta_extra":
        extra, expect = ["--theta", str(bad_theta(tmp_path, lambda t: t.update(colour=1.0)))], "unknown entries colour"
    elif case == "theta_bounds":
        extra, expect = ["--theta", str(bad_theta(tmp_path, lambda t: t.update(kappa_0_1=1.5)))], "outside its bounds"
    elif case == "unwritable":
        blocker = tmp_path / "file"
        blocker.write_text("x")
        out, expect = blocker / "sub", "cannot write to output folder"
    elif case == "not_empty":
        out.mkdir()
        (out / "metrics.json").write_text("{}")
        expect = "is not empty"
    proc = subprocess.run([sys.executable, "-m", "scbf_mujoco.run", scenario, "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    if case == "not_empty":
        assert sorted(p.name for p in out.iterdir()) == ["metrics.json"]
    elif case != "unwritable":
        assert not out.exists()


def test_interrupted_learning_resumes(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    original = dpg.rl_step
    calls = {"n": 0}

    def interrupt_second(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(dpg, "rl_step", interrupt_second)
    args = [str(short_scenario(tmp_path)), "--rl-steps", "2", "--episode-steps", "15", "--eval-episodes", "1"]
    assert run.main([*args, "--out", str(out)]) == run.EXIT_INTERRUPTED
    assert "--resume" in capsys.readouterr().err
    checkpoint = json.loads((out / "checkpoint.json").read_text())
    assert checkpoint["next_step"] == 1 and not (out / "metrics.json").exists()
    monkeypatch.setattr(dpg, "rl_step", original)
    assert run.main([*args, "--resume", str(out), "-q"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["learning"]["J"]) == 2


def test_seed_specs_are_parsed_and_bad_ones_rejected():
    from scbf_mujoco.learning.multiseed import parse_seeds
    assert parse_seeds("1-5") == [1, 2, 3, 4, 5]
    assert parse_seeds("1,4, 9") == [1, 4, 9]
    assert parse_seeds("0-1,7") == [0, 1, 7]
    for bad in ("5-1", "a", "1,1", "1-3,2", ""):
        with pytest.raises(ValueError):
            parse_seeds(bad)


@pytest.mark.parametrize("extra", [["--seeds", "3-1"], ["--seeds", "1-2", "--theta", "x.json"],
                                   ["--seeds", "1-2", "--rl-steps", "0"], ["--workers", "0"]])
def test_bad_protocol_options_exit_2(tmp_path, extra):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "scbf_mujoco.run", "path_planning", "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert not out.exists()


def test_seeds_protocol_writes_per_seed_and_aggregate_metrics(tmp_path, capsys):
    out = tmp_path / "seeds"
    assert run.main(["path_planning", "--seeds", "1-2", "--rl-steps", "1", "--episode-steps", "6",
                     "--eval-episodes", "2", "--workers", "2", "--out", str(out), "-q"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert [r["seed"] for r in metrics["per_seed"]] == [1, 2]
    assert metrics["aggregate"]["failure_rate"]["per_seed"] == [r["learned"]["failure_rate"]
                                                                 for r in metrics["per_seed"]]
    for s in (1, 2):
        assert (out / f"seed-{s}" / "theta.json").is_file() and (out / f"seed-{s}" / "history.csv").is_file()
    # the same command again resumes: nothing is learned twice, and the numbers are the same
    assert run.main(["path_planning", "--seeds", "1-2", "--rl-steps", "1", "--episode-steps", "6",
                     "--eval-episodes", "2", "--workers", "2", "--out", str(out), "-q"]) == 0
    again = json.loads((out / "metrics.json").read_text())
    for a, b in zip(again["per_seed"], metrics["per_seed"]):       # timings aside, the same run
        assert a["J"] == b["J"]
        assert a["learned"]["closed_loop_cost"] == b["learned"]["closed_loop_cost"]
    # another scenario or size in its folder would mix its seeds with these: refused, saying why
    for other, said in ((["--episode-steps", "7", "--rl-steps", "1"], "episode_steps 6 there, 7 here"),
                        (["--episode-steps", "6", "--rl-steps", "2"], "--rl-steps 1 there, 2 here")):
        assert run.main(["path_planning", "--seeds", "1-2", *other, "--eval-episodes", "2", "--workers", "2",
                         "--out", str(out), "-q"]) == 2
        assert said in capsys.readouterr().err
    assert json.loads((out / "metrics.json").read_text()) == again


@pytest.mark.parametrize("command", ["benchmark", "soak", "calibration", "solverbench", "gradcheck"])
def test_scbf_mujoco_runs_every_command_as_a_subcommand(command, capsys):
    from scbf_mujoco.run import cli
    with pytest.raises(SystemExit) as done:
        cli([command, "--help"])
    assert done.value.code == 0
    assert f"python -m scbf_mujoco.{command}" in capsys.readouterr().out


def test_seeds_with_the_ray_backend_is_refused_not_run_locally(tmp_path, capsys):
    from scbf_mujoco.run import cli
    with pytest.raises(SystemExit) as done:
        cli(["tracking", "--seeds", "1-2", "--backend", "ray", "--out", str(tmp_path / "o")])
    assert done.value.code == 2 and "--backend ray" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_the_solver_bench_answers_to_its_former_name_too():
    from scbf_mujoco import bench, solverbench
    from scbf_mujoco.run import SUBCOMMANDS
    assert bench.main is solverbench.main and {"bench", "solverbench"} <= set(SUBCOMMANDS)


def test_episode_workers_give_the_last_round_the_idle_workers():
    from scbf_mujoco.learning.multiseed import episode_workers
    assert episode_workers(5, 2) == [1, 1, 1, 1, 2]
    assert episode_workers(4, 2) == [1, 1, 1, 1]
    assert episode_workers(1, 2) == [2]
    assert episode_workers(3, 1) == [1, 1, 1]
    assert episode_workers(1, 4) == [4]
    assert episode_workers(2, 4) == [2, 2]
    assert episode_workers(7, 4) == [1, 1, 1, 1, 1, 1, 1]   # 3 left for 4 workers: one each


def test_a_seed_learned_on_episode_workers_of_its_own_learns_the_same(tmp_path):
    """The last seed learns on the idle workers (episode_workers); its theta, history and held-out
    figures are those of the same seed learned in one process."""
    from scbf_mujoco.episodes.timing import csv_without_timing, without_timing
    args = ["path_planning", "--seeds", "1", "--rl-steps", "2", "--episode-steps", "10", "--eval-episodes", "2", "-q"]
    for workers in (1, 2):
        assert run.main(args + ["--workers", str(workers), "--out", str(tmp_path / f"w{workers}")]) == 0
    one, two = tmp_path / "w1", tmp_path / "w2"
    assert (one / "seed-1" / "theta.json").read_text() == (two / "seed-1" / "theta.json").read_text()
    assert (csv_without_timing((one / "seed-1" / "history.csv").read_text())
            == csv_without_timing((two / "seed-1" / "history.csv").read_text()))
    a, b = (without_timing(json.loads((d / "metrics.json").read_text())) for d in (one, two))
    a.pop("versions"), b.pop("versions")
    assert a == b
