"""The soak at CI size: episodes on the task pool, records appended, a rerun resumes."""

from __future__ import annotations

import json

from scbf_mujoco import soak


def test_a_small_soak_runs_on_two_workers_and_resumes(tmp_path, capsys):
    args = ["--episodes", "4", "--episode-steps", "4", "--workers", "2", "--out", str(tmp_path), "--budget",
            "iterations"]
    assert soak.main(args) == 0
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["index"] for r in records) == [0, 1, 2, 3]
    assert all(r["ok"] and not r["nan"] and r["steps"] == 4 for r in records)
    summary = json.loads((tmp_path / "soak.json").read_text())
    assert summary["exceptions"] == 0 and summary["solver_health"]["solves"] == 16
    stalls = summary["stalls"]                               # the machine measured beside it
    assert stalls["late_steps"] == sum(len(r["misses"]) for r in records)
    assert stalls["late_steps_in_machine_stalls"] + len(stalls["late_steps_unexplained"]) == stalls["late_steps"]
    assert (tmp_path / "stalls.jsonl").is_file() and stalls["machine"]["count"] >= 0
    assert sorted({r["scenario"] for r in records}) == ["path_planning", "tracking"]
    first = (tmp_path / "episodes.jsonl").read_text()
    assert soak.main(args) == 0                               # all recorded: nothing runs again
    assert (tmp_path / "episodes.jsonl").read_text() == first
    capsys.readouterr()


def test_soak_thetas_are_drawn_near_theta0_or_anywhere_and_every_scenario_is_in_the_all_suite():
    import numpy as np

    from scbf_mujoco.control.theta import theta_layout
    from scbf_mujoco.learning.optimiser import parameter_scale
    from scbf_mujoco.problem.scenario import available, load

    layout = theta_layout(load("tracking"))
    rng = np.random.default_rng(0)
    near = np.array([soak.draw_theta(layout, rng, "near") for _ in range(200)])
    anywhere = np.array([soak.draw_theta(layout, rng, "anywhere") for _ in range(200)])
    for draws in (near, anywhere):
        assert np.all(draws >= layout.lower) and np.all(draws <= layout.upper)
    spread = np.abs(near - layout.initial) / parameter_scale(layout.initial)
    # |N(0, 1)| has median 0.674: the typical entry moves by about 0.13 of its scale (less where clipped)
    assert np.all(spread <= 5 * soak.NEAR_SCALE) and 0.3 * soak.NEAR_SCALE < np.median(spread) < soak.NEAR_SCALE
    assert np.median(np.abs(anywhere - layout.initial)) > np.median(np.abs(near - layout.initial))
    cases = soak.cases(36, 0, "all")
    assert sorted({c.scenario for c in cases}) == sorted(available())
    assert sorted({c.noise_scale for c in cases}) == [1.0, 2.0, 3.0]


def test_a_soak_folder_is_resumed_only_with_its_own_settings(tmp_path, capsys):
    import pytest

    (tmp_path / "plan.json").write_text(json.dumps({"seed": 0, "suite": "paper", "theta": "anywhere",
                                                    "episode_steps": 4, "clock": "iterations"}))
    with pytest.raises(SystemExit) as stop:
        soak.main(["--episodes", "2", "--episode-steps", "4", "--out", str(tmp_path), "--budget", "iterations",
                   "--theta", "near"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "theta 'anywhere' there, 'near' now" in err
    assert not (tmp_path / "episodes.jsonl").exists()
