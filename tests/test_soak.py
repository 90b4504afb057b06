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
    assert sorted({r["scenario"] for r in records}) == ["path_planning", "tracking"]
    first = (tmp_path / "episodes.jsonl").read_text()
    assert soak.main(args) == 0                               # all recorded: nothing runs again
    assert (tmp_path / "episodes.jsonl").read_text() == first
    capsys.readouterr()
