"""The benchmark's baselines against the paper's controller where they must agree, the CBF-QP
filter against the physics, the calibration's bookkeeping, and a CI-sized benchmark run."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from scbf_mujoco import benchmark
from scbf_mujoco.control import cbf
from scbf_mujoco.control.cbf_qp import CbfQp
from scbf_mujoco.control.controller import Controller
from scbf_mujoco.control.mpc import StochasticCbfMpc
from scbf_mujoco.control.theta import save_json, theta_layout
from scbf_mujoco.episodes.metrics import clustered_interval, wilson_interval
from scbf_mujoco.episodes.rollout import run_episode
from scbf_mujoco.learning.calibration import fit_path
from scbf_mujoco.problem.scenario import dumps_toml, load, parse, to_dict
from scbf_mujoco.sim.env import ScbfEnv

SLOW_OK = {"compiled": False, "deadline_ms": 5000.0, "isolate": False}   # solutions, not timing


def linear_kappa_scenario(gamma: float = 0.6):
    """Path planning with a linear class-K function kappa(h) = gamma h (p = 1 in eq. 8)."""
    data = to_dict(load("path_planning"))
    data["controller"]["kappa"] = [gamma]
    data["baselines"] = {"cbf_gamma": gamma, "qp_gamma": gamma}
    return parse(data, source="path_planning (linear kappa)")


@pytest.mark.parametrize("name", ["distance", "cbf", "cbf-qp"])
def test_each_baseline_runs_a_closed_loop_episode(name):
    sc = load("path_planning")
    controller = benchmark.build_controller(name, sc) if name == "cbf-qp" else StochasticCbfMpc(
        sc, safety=name, **SLOW_OK)
    assert isinstance(controller, Controller)
    ep = run_episode(ScbfEnv(sc), controller, seed=5, steps=40)
    assert np.all(np.isfinite(ep.poses)) and np.all(np.isfinite(ep.inputs))
    assert all(s.success for s in ep.stats)
    low, high = np.array(sc.inputs.low), np.array(sc.inputs.high)
    assert np.all(ep.policy_inputs >= low - 1e-6) and np.all(ep.policy_inputs <= high + 1e-6)   # solver tol


def test_scbf_without_noise_and_with_linear_kappa_plans_as_cbf(monkeypatch):
    """Zero process noise (Lambda = 0, Sigma_hat = 0: Sigma stays 0, so the back-off is only the
    square root's floor) and kappa(h) = gamma h: the stochastic CBF-MPC is the deterministic one.
    The floor (1e-10 m^4, a 1.5e-5 m^2 tightening) moves the plan by up to 3e-3 near an
    obstacle; it is lowered to 1e-18 here, which leaves 2e-5 (the solvers' tolerance, 1e-6, amplified)."""
    monkeypatch.setattr(cbf, "variance_floor", lambda: 1e-18)
    sc = linear_kappa_scenario(0.6)
    scbf = StochasticCbfMpc(sc, **SLOW_OK)
    det = StochasticCbfMpc(sc, safety="cbf", **SLOW_OK)
    lam = scbf.theta_layout.index("Lambda")
    lower = scbf.theta_layout.lower.copy()
    lower[lam] = 0.0
    scbf.theta_layout = dataclasses.replace(scbf.theta_layout, lower=lower)       # allow Lambda = 0 for this check
    theta = scbf.theta0
    theta[lam] = 0.0
    floor_margin = scbf.ocp.beta * np.sqrt(cbf.variance_floor())
    assert floor_margin < 2e-9
    env = ScbfEnv(sc)
    pose, _ = env.reset(seed=1)
    for k in range(40):
        u = det.act(pose, k * sc.Ts)
        u_scbf = scbf.act(pose, k * sc.Ts, theta)
        np.testing.assert_allclose(u_scbf, u, atol=1e-4)     # both solved to tol 1e-6
        np.testing.assert_allclose(scbf.last_plan, det.last_plan, atol=1e-4)
        assert np.abs(scbf.last_solution.covariances).max() < 1e-12
        pose, *_ = env.step(u)


def test_cbf_with_gamma_one_is_the_distance_constraint():
    """h(x+) - h(x) + 1 h(x) = h(x+): the CBF-MPC with gamma = 1 is MPC-DC."""
    sc = linear_kappa_scenario(1.0)
    det = StochasticCbfMpc(sc, safety="cbf", **SLOW_OK)
    dist = StochasticCbfMpc(sc, safety="distance", **SLOW_OK)
    env = ScbfEnv(sc)
    pose, _ = env.reset(seed=2)
    for k in range(30):
        u = dist.act(pose, k * sc.Ts)
        np.testing.assert_allclose(det.act(pose, k * sc.Ts), u, atol=1e-6)
        pose, *_ = env.step(u)


def test_cbf_qp_keeps_h_nonnegative_on_a_noise_free_approach():
    # the obstacle sits on the straight line to the goal: the filter must brake in front of it
    data = to_dict(load("path_planning"))
    data["obstacles"] = [{"center": [2.0, 0.0], "radius": 0.4, "believed_radius": 0.4, "height": 0.3,
                          "velocity": [0.0, 0.0]}]
    data["controller"]["max_obstacles"] = 1
    data["noise"]["enabled"] = False
    sc = parse(data, source="head-on")
    qp = CbfQp(sc)
    ep = run_episode(ScbfEnv(sc), qp, seed=0, steps=80)
    h = np.array([info["h_true"][0] for info in ep.infos])
    assert h.min() >= 0.0, "the CBF-QP filter let the robot into the safe set's complement"
    assert np.linalg.norm(ep.poses[-1, :2] - (2.0, 0.0)) < 0.4 + 0.15 + 0.1, "it got close (it is not idle)"
    assert all(s.success for s in ep.stats)
    nominal = qp.nominal_input(np.array([0.0, 0.0, 0.0]), 0.0)
    assert nominal[0] > 0.5                                            # the LQR law alone would drive on


def test_ci_sized_benchmark_writes_a_leaderboard_and_resumes(tmp_path):
    lay = theta_layout(load("tracking"))
    theta = lay.initial.copy()
    theta[lay.index("radius")] = 0.36                        # a "learned" theta: radii nearer the truth
    (tmp_path / "learned" / "seed-1").mkdir(parents=True)
    save_json(tmp_path / "learned" / "seed-1" / "theta.json", lay, theta)
    out = tmp_path / "bench"
    fit_path(out, "tracking", 0.1).parent.mkdir(parents=True)
    fit_path(out, "tracking", 0.1).write_text(json.dumps({"eps": 0.1, "beta": 1.0, "method": "monotone",
                                                          "bound": "episodes"}))   # a cached fit of the default
    args = ["--episodes", "2", "--episode-steps", "60", "--scenarios", "tracking", "--out", str(out), "--workers",
            "1", "-q", "--learned", f"tracking={tmp_path / 'learned'}", "--learning-seeds", "1"]
    assert benchmark.main(args) == 0
    report = json.loads((out / "benchmark.json").read_text())
    cells = report["cells"]["tracking"]
    assert list(cells) == benchmark.controller_names()
    assert {"scbf-onestep", "scbf-conformal"} <= set(cells)
    for name, row in cells.items():
        assert row["episodes"] == 2 and 0.0 <= row["failure_rate"] <= 1.0, name
        assert np.isfinite(row["tracking_rmse"]) and np.isfinite(row["solve_ms_median"]), name
    assert cells["scbf-learned"]["learning_seeds"] == [1]
    assert cells["cbf-qp"]["solve_ms_median"] < cells["scbf-cantelli"]["solve_ms_median"]
    text = (out / "benchmark.md").read_text()
    assert "## tracking" in text and all(f"| {name} |" in text for name in cells)
    assert (out / "figures" / "pareto.png").stat().st_size > 10_000
    stamp = (out / "cells" / "tracking" / "distance.json").stat().st_mtime_ns
    assert benchmark.main(args) == 0                       # everything done: nothing is run again
    assert (out / "cells" / "tracking" / "distance.json").stat().st_mtime_ns == stamp


def test_benchmark_rejects_unknown_names(capsys):
    with pytest.raises(SystemExit):
        benchmark.main(["--controllers", "mpc-magic"])
    assert "unknown controller 'mpc-magic'" in capsys.readouterr().err


def test_a_cached_fit_of_another_method_is_a_one_line_error(tmp_path, capsys):
    """A fit copied into a folder whose run asks for another method: exit 2, one line naming the
    file and both methods, no cell made."""
    out = tmp_path / "bench"
    fit = out / "calibration" / "fits" / "path_planning-eps-0.3.json"
    fit.parent.mkdir(parents=True)
    fit.write_text(json.dumps({"scenario": "path_planning", "eps": 0.3, "beta": 1.4, "method": "frequency",
                               "bound": "pairs"}))
    code = benchmark.main(["--calibration-only", "--scenarios", "path_planning", "--controllers", "scbf-conformal",
                           "--epsilons", "0.3", "--calibration-episodes", "1", "--out", str(out), "--workers", "1",
                           "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "is a fit by method frequency, bound pairs; this run asks for monotone, episodes" in err[0]
    assert not list((out / "calibration").glob("path_planning/*.json"))


def test_a_folder_of_another_version_of_a_scenario_is_refused_before_any_cell(tmp_path, capsys):
    """Cells, learned seeds and fits are found by scenario name: a run whose scenario of that name
    was edited since the folder was written must not mix the old results in. The first run
    records each scenario under ``out/scenarios/``; a later one with other weights exits naming
    the key, before any cell or learning; the description alone changes no number and passes."""
    out = tmp_path / "bench"
    data = to_dict(load("path_planning"))
    data["controller"]["Q"] = [10.0, 10.0, 0.3]
    edited = tmp_path / "path_planning.toml"
    edited.write_text(dumps_toml(data))
    args = ["--scenarios", str(edited), "--controllers", "distance", "--episodes", "1", "--episode-steps", "5",
            "--out", str(out), "--workers", "1", "-q"]
    assert benchmark.main(args) == 0
    assert load(out / "scenarios" / "path_planning.toml").controller.Q == (10.0, 10.0, 0.3)
    data["description"] = "the same weights, said otherwise"
    edited.write_text(dumps_toml(data))
    assert benchmark.main(args) == 0
    (out / "cells" / "path_planning" / "distance.json").unlink()
    data["controller"]["Q"] = [10.0, 10.0, 1.0]
    edited.write_text(dumps_toml(data))
    with pytest.raises(SystemExit) as refused:
        benchmark.main(args)
    assert "another version of scenario 'path_planning' (controller.Q [10.0, 10.0, 0.3] there, " \
           "[10.0, 10.0, 1.0] here" in str(refused.value)
    assert not (out / "cells" / "path_planning" / "distance.json").exists()


def test_learned_is_a_source_of_theta_for_a_learnable_controller():
    assert benchmark.row_controller("scbf-onestep@learned") == ("scbf-onestep", True)
    assert benchmark.row_controller("scbf-learned") == ("scbf-cantelli", True)        # the paper's, by its old name
    assert benchmark.row_controller("cbf") == ("cbf", False)
    names = benchmark.parse_names("scbf-onestep@learned,cbf", benchmark.controller_names(), "controller")
    assert names == ["scbf-onestep@learned", "cbf"]
    with pytest.raises(ValueError, match="cannot be learned"):
        benchmark.parse_names("cbf-qp@learned", benchmark.controller_names(), "controller")
    with pytest.raises(ValueError, match="unknown controller"):
        benchmark.parse_names("magic@learned", benchmark.controller_names(), "controller")


def test_the_protocol_learns_the_named_controller(tmp_path):
    """run_protocol with a registered controller learns and evaluates that controller."""
    from scbf_mujoco.episodes.seeds import evaluation_seeds
    from scbf_mujoco.learning.multiseed import run_protocol

    sc = load("tracking").replace(episode_steps=8)
    metrics = run_protocol(sc, [1], 1, evaluation_seeds(0, 1), tmp_path, 1, print, controller="scbf-onestep")
    assert [r["seed"] for r in metrics["per_seed"]] == [1]
    saved = json.loads((tmp_path / "seed-1" / "theta.json").read_text())
    assert set(saved["theta"]) == set(theta_layout(sc).names)
    with pytest.raises(ValueError, match="cannot be learned"):
        from scbf_mujoco.learning.multiseed import learn_seed
        learn_seed(sc, 1, 1, str(tmp_path / "x"), controller_name="cbf-qp")


def test_a_preset_writes_the_docs_and_the_readme_block_and_a_rerun_does_nothing(tmp_path, capsys):
    """--preset quick (cut down further here) runs grid and calibration, writes the leaderboard
    document with the command that made it, replaces the README's generated block; the same
    command again runs nothing and says so; a deleted cell is run again, and only it."""
    out, docs, readme = tmp_path / "bench", tmp_path / "docs", tmp_path / "README.md"
    readme.write_text("# x\n\n<!-- begin generated: headline -->\nold\n<!-- end generated: headline -->\nend\n")
    args = ["--preset", "quick", "--scenarios", "tracking", "--controllers", "distance,scbf-cantelli,oracle",
            "--calibration-controllers", "scbf-cantelli", "--epsilons", "0.3", "--episodes", "1",
            "--episode-steps", "5", "--calibration-episodes", "1", "--out", str(out), "--workers", "1",
            "--docs", str(docs), "--readme", str(readme), "-q"]
    assert benchmark.main(args) == 0
    report = json.loads((out / "benchmark.json").read_text())
    assert report["plan"]["episode_steps"] == 5 and report["plan"]["calibration"]["epsilons"] == [0.3]
    assert report["command"] == "python -m scbf_mujoco.benchmark " + " ".join(args)
    assert all(row["episodes"] == 1 for row in report["cells"]["tracking"].values())
    assert [r["controller"] for r in report["calibration"]] == ["scbf-cantelli"]
    assert report["cell_code_versions"] == {report["code_version"]: 4}
    text = (docs / "leaderboard.md").read_text()
    assert f"Made by `{report['command']}` at code version `{report['code_version']}`" in text
    assert "| oracle |" in text and "## Calibration of epsilon" in text
    verdicts = text.split("Every cell's verdict")[1].split("### tracking")[0]
    assert "| tracking | paper, Cantelli back-off (13) |" in verdicts and "Cells by verdict" in verdicts
    assert (docs / "leaderboard" / "pareto.png").stat().st_size > 10_000
    assert (docs / "leaderboard" / "calibration.png").stat().st_size > 10_000
    block = readme.read_text()
    assert block.startswith("# x\n\n<!-- begin generated: headline -->\n| scenario |") and block.endswith(
        "<!-- end generated: headline -->\nend\n")
    assert "| tracking |" in block and "old" not in block

    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.json")}
    capsys.readouterr()
    assert benchmark.main(args[:-1]) == 0                                   # without -q: it says so
    assert "nothing to do: every cell of this plan is in" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.json")} == stamps

    (out / "cells" / "tracking" / "distance.json").unlink()
    capsys.readouterr()
    assert benchmark.main(args[:-1]) == 0
    # the bar counts closed-loop episodes (here one a cell), and the work on disk is its start, so
    # its rate, and the time left, is of this run's work alone
    bar = capsys.readouterr().err
    assert "1 of 4 cells to run" in bar and "3/4 episodes [00:00<?, 3/4 cells" in bar
    assert "4/4 episodes [" in bar and ", 4/4 cells" in bar
    assert "0/4 episodes" not in bar and "1/4 episodes" not in bar and "2/4 episodes" not in bar
    rerun = {p: p.stat().st_mtime_ns for p in out.rglob("*.json")}
    assert rerun[out / "cells" / "tracking" / "oracle.json"] == stamps[out / "cells" / "tracking" / "oracle.json"]
    assert rerun[out / "calibration" / "tracking" / "scbf-cantelli-eps-0.3.json"] == \
        stamps[out / "calibration" / "tracking" / "scbf-cantelli-eps-0.3.json"]
    assert json.loads((out / "benchmark.json").read_text())["computed_cells"] == 1
    # the header gives what the cells of every invocation recorded, not this invocation's time alone
    recorded = sum(json.loads(p.read_text())["wall_s"] for p in [*(out / "cells").rglob("*.json"),
                                                                   *(out / "calibration" / "tracking").glob("*.json")])
    header = (f"This invocation ran 1 of the 4 cells; the others were on disk from earlier invocations of the "
              f"command (it resumes), and their time is not in this figure. The wall times that the learned "
              f"seeds, fits and cells on disk record add up to {recorded:.0f} s (grid cells ")
    assert header in (docs / "leaderboard.md").read_text()

    with pytest.raises(SystemExit, match="holds a benchmark of another plan .*episodes 1 there, 2 here"):
        benchmark.main([*args, "--episodes", "2"])
    with pytest.raises(SystemExit, match="another plan .*fit monotone/episodes there, frequency/pairs here"):
        benchmark.main([*args, "--fit-method", "frequency", "--fit-bound", "pairs"])


def test_the_report_says_whether_learning_beats_the_best_baseline_and_how_far_the_oracle_is():
    from scbf_mujoco.reporting.leaderboard import comparison, headline_table, replace_block

    def row(rate, n, rmse):
        failures = round(rate * n)
        return {"failure_rate": rate, "failure_rate_ci95": list(wilson_interval(failures, n)), "tracking_rmse": rmse,
                "episodes": n}

    learned = {**row(0.02, 100, 0.50), "failure_rate_std": 0.01, "failure_rate_pooled": 0.02,
               "failure_rate_pooled_ci95": list(wilson_interval(2, 100))}
    cells = {"cbf": row(0.30, 100, 0.48), "distance": row(0.50, 100, 0.40), "scbf-learned": learned,
             "oracle": row(0.0, 100, 0.30)}
    text = comparison("sidewalk", cells, goal=False)
    assert "`scbf-learned` beats the best non-learned controller, `cbf`" in text
    assert "the intervals do not overlap" in text and "(1.04x)" in text
    assert "learned/oracle tracking RMSE 1.67x, more than 1.2x: safe, but far from the best" in text
    unsafe_oracle = {**cells, "oracle": row(0.12, 100, 0.30)}   # the sidewalk's: slower, but safer than it
    assert "1.67x, more than 1.2x, with fewer failures than the oracle's (2.0% against 12%)" in \
        comparison("sidewalk", unsafe_oracle, goal=False)
    slower = {**cells, "scbf-learned": {**learned, "tracking_rmse": 0.60}}
    assert "does not beat the best non-learned controller, `cbf` (its tracking RMSE is 1.25x)" in \
        comparison("sidewalk", slower, goal=False)
    assert comparison("sidewalk", {"cbf": cells["cbf"]}, goal=False) is None        # no learned row
    tied = {**cells, "cbf": row(0.50, 100, 0.48)}          # a tie on failures: the better tracking wins
    assert "the best non-learned controller, `distance`" in comparison("sidewalk", tied, goal=False)
    report = {"cells": {"sidewalk": {"scbf-cantelli": row(0.5, 100, 0.9), **tied}}, "goal_tasks": {"sidewalk": False}}
    assert "| `distance` 50% (" in headline_table(report)                # the table names the same one
    with pytest.raises(ValueError, match="found 0"):
        replace_block("no markers", "headline", "x")


def test_a_learned_row_is_calibrated_at_its_scenario_eps_per_seed_and_pooled(tmp_path):
    """``--calibration-controllers scbf-cantelli@learned``: a cell per learning seed at the
    scenario's own eps (the eps its theta was learned for), the seeds' pairs counted together;
    a seed whose theta is the nominal one gives the nominal cell's counts."""
    sc = load("path_planning")
    lay = theta_layout(sc)
    learned = tmp_path / "learned"
    for seed in (1, 2):
        (learned / f"seed-{seed}").mkdir(parents=True)
    save_json(learned / "seed-1" / "theta.json", lay, lay.initial)
    save_json(learned / "seed-2" / "theta.json", lay, lay.project(lay.initial * 1.05))
    out = tmp_path / "bench"
    args = ["--calibration-only", "--scenarios", "path_planning",
            "--controllers", "scbf-cantelli,scbf-cantelli@learned",
            "--learned", f"path_planning={learned}", "--learning-seeds", "1,2", "--epsilons", "0.1",
            "--episode-steps", "25", "--calibration-episodes", "2", "--out", str(out), "--workers", "1", "-q"]
    assert benchmark.main(args) == 0
    rows = {(r["controller"], r["eps"]): r for r in json.loads((out / "benchmark.json").read_text())["calibration"]}
    assert set(rows) == {("scbf-cantelli", 0.1), ("scbf-cantelli@learned", sc.epsilon)}
    pooled = rows["scbf-cantelli@learned", sc.epsilon]
    per_seed = pooled["per_seed"]
    assert [r["learning_seed"] for r in per_seed] == [1, 2] == pooled["learning_seeds"]
    for key in ("pairs", "active_pairs", "violations_active", "violations_all", "episodes"):
        assert pooled[key] == sum(r[key] for r in per_seed), key
    assert pooled["active_pairs"] > 0
    assert pooled["violation_active_ci95"] == list(wilson_interval(pooled["violations_active"],
                                                                   pooled["active_pairs"]))
    for row in per_seed + [pooled]:          # the per-episode counts behind the clustered interval
        assert len(row["active_pairs_by_episode"]) == row["episodes"]
        assert sum(row["active_pairs_by_episode"]) == row["active_pairs"]
        assert sum(row["violations_active_by_episode"]) == row["violations_active"]
        assert row["violation_active_ci95_episodes"] == list(clustered_interval(row["violations_active_by_episode"],
                                                                                row["active_pairs_by_episode"]))
    assert "clustered by episode" in (out / "benchmark.md").read_text()
    assert benchmark.main(["--calibration-only", "--scenarios", "path_planning", "--controllers", "scbf-cantelli",
                           "--epsilons", f"{sc.epsilon:g}", "--episode-steps", "25", "--calibration-episodes", "2",
                           "--out", str(tmp_path / "nominal"), "--workers", "1", "-q"]) == 0
    nominal = json.loads((tmp_path / "nominal" / "benchmark.json").read_text())["calibration"][0]
    assert {k: per_seed[0][k] for k in ("pairs", "active_pairs", "violations_active", "failure_rate")} == \
        {k: nominal[k] for k in ("pairs", "active_pairs", "violations_active", "failure_rate")}
    assert (out / "calibration" / "path_planning" / f"scbf-cantelli@learned-eps-{sc.epsilon:g}-seed-2.json").is_file()


def test_the_promise_table_gives_each_cell_its_verdict():
    """The README's calibration table: a cell above eps (its interval's lower end over eps) and one
    far below (its upper end under eps / 2) are marked; one whose interval holds eps is not; a
    learned row stands at its eps only."""
    from scbf_mujoco.reporting.calibration import promise_table, promise_verdict

    def row(controller, eps, violated, active, **extra):
        return {"controller": controller, "scenario": "path_planning", "eps": eps, "active_pairs": active,
                "violation_active": violated / active, "violation_active_ci95": list(wilson_interval(violated, active)),
                "failure_rate": 0.02, "success_rate": 0.8, **extra}

    assert promise_verdict(0.1, 0.11, 0.3) == "above"
    assert promise_verdict(0.1, 0.0, 0.049) == "far below"
    assert promise_verdict(0.1, 0.0, 0.051) == promise_verdict(0.1, 0.05, 0.2) == "on the diagonal"
    rows = [row("scbf-cantelli", 0.1, 60, 100), row("scbf-cantelli", 0.3, 30, 100),
            row("scbf-conformal", 0.1, 1, 300), row("scbf-conformal", 0.3, 28, 100),
            row("scbf-conformal@learned", 0.3, 130, 500, learning_seeds=[1, 2, 3, 4, 5])]
    lines = promise_table(rows).splitlines()
    assert lines[0] == ("| scenario | controller | eps = 0.1 | eps = 0.3 | failures at 0.1 / 0.3 | success |")
    cantelli, conformal, learned = lines[2:5]
    assert cantelli.startswith("| path_planning | paper, Cantelli back-off (13) | **60.0% (50.2-69.1) of 100: above** "
                               "| 30.0% (21.9-39.6) of 100 |")
    assert conformal.startswith("|  | `scbf-conformal` |")
    assert "| **0.3% (0.1-1.9) of 300: far below** | 28.0%" in conformal
    assert learned == ("|  | `scbf-conformal`, learned from 5 seeds (pooled) | - | 26.0% (22.3-30.0) of 500 "
                       "| - / 2% | 80% |")  # a range whose ends agree is written once
    assert cantelli.endswith("| 2% / 2% | 80% |")
    assert "paper, Cantelli back-off (13): 1 above, 1 on the diagonal" in lines[-1]

    # a cell whose violations come from a few episodes: Wilson's interval lies above eps, the one
    # clustered by episode (the one recorded beside it) holds eps, and it is the one that judges
    trapped = row("scbf-conformal", 0.05, 14, 142, violation_active_ci95_episodes=[0.018, 0.39])
    assert trapped["violation_active_ci95"][0] > 0.05
    table = promise_table([trapped])
    assert "| 9.9% (1.8-39.0) of 142 |" in table and "above" not in table
    assert "`scbf-conformal`: 1 on the diagonal" in table
    assert "Kept, and unsafe" not in promise_table(rows) + table

    # a scenario whose cells all keep the promise far below eps and fail in most episodes (the
    # radii it believes are wrong) is named; one safe cell among them, or one on the diagonal, is not
    def wrong_radii(controller, eps, violated, failure_rate):
        return {**row(controller, eps, violated, 5000), "scenario": "sidewalk", "failure_rate": failure_rate}
    unsafe = [wrong_radii("scbf-cantelli", 0.1, 40, 1.0), wrong_radii("scbf-conformal", 0.1, 90, 1.0)]
    assert "**Kept, and unsafe:** on sidewalk every cell is far below eps" in promise_table(rows + unsafe)
    assert "Kept, and unsafe" not in promise_table(unsafe[:1] + [wrong_radii("scbf-conformal", 0.1, 90, 0.0)])
    assert "Kept, and unsafe" not in promise_table(unsafe[:1] + [wrong_radii("scbf-conformal", 0.1, 400, 1.0)])


def test_the_calibration_study_alone_writes_its_own_docs_and_readme_block(tmp_path):
    """--calibration-only with --docs and --readme: DIR/calibration.md and its figure (not the
    leaderboard's files), the README's calibration block replaced and its headline block left as
    it was; --calibration-learned-on keeps a learned row off the other scenarios."""
    docs, readme, out = tmp_path / "docs", tmp_path / "README.md", tmp_path / "bench"
    readme.write_text("<!-- begin generated: headline -->\nkept\n<!-- end generated: headline -->\n"
                      "<!-- begin generated: calibration -->\nold\n<!-- end generated: calibration -->\n")
    args = ["--calibration-only", "--scenarios", "tracking,path_planning",
            "--controllers", "scbf-cantelli,scbf-cantelli@learned", "--calibration-learned-on", "path_planning",
            "--learning-seeds", "1", "--rl-steps", "1", "--epsilons", "0.1", "--episode-steps", "6",
            "--calibration-episodes", "1", "--out", str(out), "--workers", "1", "--docs", str(docs),
            "--readme", str(readme), "-q"]
    assert benchmark.main(args) == 0
    rows = json.loads((out / "benchmark.json").read_text())["calibration"]
    assert sorted((r["scenario"], r["controller"]) for r in rows) == [
        ("path_planning", "scbf-cantelli"), ("path_planning", "scbf-cantelli@learned"), ("tracking", "scbf-cantelli")]
    assert not (out / "learned" / "tracking").exists() and (out / "learned" / "path_planning").is_dir()
    assert (docs / "calibration.md").read_text().startswith("# The calibration of epsilon")
    assert (docs / "calibration" / "calibration.png").stat().st_size > 10_000
    assert not (docs / "leaderboard.md").exists()
    text = readme.read_text()
    assert "kept" in text and "old" not in text and "| tracking | paper, Cantelli back-off (13) |" in text
    assert "| path_planning | paper, Cantelli back-off (13) |" in text
    assert "`scbf-cantelli`, learned from 1 seed (pooled)" in text
    with pytest.raises(SystemExit, match="--calibration-learned-on sidewalk: not among the scenarios"):
        benchmark.main([*args[:5], "--calibration-learned-on", "sidewalk", *args[7:]])


def test_each_preset_has_a_folder_of_its_own_by_default():
    """Two presets' plans differ in what a cell is, so one folder would refuse the second run."""
    assert benchmark.default_out(None) == Path("runs/benchmark")
    outs = {benchmark.default_out(name) for name in benchmark.PRESETS}
    assert len(outs) == len(benchmark.PRESETS) and Path("runs/benchmark") not in outs
    assert benchmark.default_out("calibration") == Path("runs/benchmark-calibration")


def test_the_heldout_preset_writes_its_own_document_and_leaves_the_leaderboard(tmp_path, capsys):
    """--preset heldout --docs DIR writes DIR/heldout.md (not DIR/leaderboard.md, which is the
    full benchmark's); --readme with it is refused, the README's blocks being the leaderboard's
    and the calibration study's."""
    out, docs = tmp_path / "bench", tmp_path / "docs"
    docs.mkdir()
    (docs / "leaderboard.md").write_text("the full leaderboard\n")
    single_over = Path(benchmark.__file__).parents[1] / "scenarios" / "heldout" / "single_over.toml"
    args = ["--preset", "heldout", "--scenarios", str(single_over),
            "--controllers", "scbf-cantelli,oracle", "--episodes", "1", "--episode-steps", "5",
            "--out", str(out), "--workers", "1", "--docs", str(docs), "-q"]
    assert benchmark.main(args) == 0
    assert (docs / "leaderboard.md").read_text() == "the full leaderboard\n"
    text = (docs / "heldout.md").read_text()
    assert text.startswith("# The learner on the held-out suite (scenarios/heldout/)\n")
    assert "Made by `python -m scbf_mujoco.benchmark --preset heldout " in text
    assert "## single_over" in text and "| oracle |" in text
    assert (docs / "heldout" / "pareto.png").stat().st_size > 10_000
    with pytest.raises(SystemExit):
        benchmark.main([*args, "--readme", str(tmp_path / "README.md")])
    assert "--preset heldout writes its own document (--docs DIR: DIR/heldout.md)" in capsys.readouterr().err


def test_a_learned_row_is_shown_seed_by_seed_beside_the_oracle():
    """Below a scenario's table, every learning seed of a learned row: its failure rate with the
    Wilson interval of its own episodes and its task metric against the oracle's."""
    from types import SimpleNamespace

    from scbf_mujoco.reporting.leaderboard import leaderboard

    def seed(n, failed, rmse):
        return {"learning_seed": n, "episodes": 30, "failure_rate": failed / 30,
                "failure_rate_ci95": list(wilson_interval(failed, 30)), "tracking_rmse": rmse}

    cells = {"scbf-cantelli": {"episodes": 30, "failure_rate": 0.0, "failure_rate_ci95": [0.0, 0.1135],
                               "tracking_rmse": 0.064},
             "scbf-learned": {"episodes": 90, "failure_rate": 4 / 90, "failure_rate_std": 0.063,
                              "tracking_rmse": 0.034, "per_seed": [seed(1, 4, 0.033), seed(2, 0, 0.0345)]},
             "oracle": {"episodes": 30, "failure_rate": 0.0, "failure_rate_ci95": [0.0, 0.1135],
                        "tracking_rmse": 0.036}}
    scenario = SimpleNamespace(task=SimpleNamespace(kind="tracking"), description="one obstacle")
    lines = leaderboard({"single_over": cells}, {"single_over": scenario}).splitlines()
    at = lines.index("`scbf-learned`, every learning seed:")
    assert lines[at + 2] == "| learning seed | failure | tracking RMSE (m) | / oracle |"
    assert lines[at + 4] == "| 1 | 13% (5-30%) | 0.033 | 0.92x |"
    assert lines[at + 5] == "| 2 | 0% (0-11%) | 0.035 | 0.96x |"
    assert sum(line.startswith("| 1 |") for line in lines) == 1      # no seed table for a row without seeds


def test_the_time_left_weighs_each_cell_by_the_fits_and_learning_behind_it(tmp_path):
    """The bar's work, counted by hand for one scenario: the cells' episodes, each learned seed's
    RL steps at their weight, each conformal fit's rounds; what is on disk (a cell, a learned
    theta, some rounds of a fit stopped midway) is taken off what is left, and nothing else is."""
    sc = load("crossing")
    cal = benchmark.Calibration(epsilons=(0.1,), episodes=100, fit_episodes=100, fit_rounds=6)
    plan = benchmark.Plan(scenarios=("crossing",), controllers=("scbf-cantelli", "scbf-conformal", "scbf-learned"),
                          out=tmp_path, episodes=50, learning_seeds=(1, 2, 3, 4, 5), calibration=cal,
                          calibration_controllers=("scbf-conformal",))
    learning = sc.learning.rl_steps * sc.learning.episodes_per_step * benchmark.LEARNING_STEP_COST
    fit = 6 * 100
    expected = 50 + 50 + 5 * 50 + 5 * learning + fit + 100 + fit      # the fits at 0.3 (the grid's) and 0.1
    scenarios = {"crossing": sc}
    assert benchmark._work_left(plan, scenarios) == (expected, expected)

    (tmp_path / "cells" / "crossing").mkdir(parents=True)
    (tmp_path / "cells" / "crossing" / "scbf-cantelli.json").write_text("{}")
    (tmp_path / "cells" / "crossing" / "scbf-learned-seed-2.json").write_text("{}")
    (tmp_path / "learned" / "crossing" / "seed-4").mkdir(parents=True)
    (tmp_path / "learned" / "crossing" / "seed-4" / "theta.json").write_text("{}")
    rounds = fit_path(tmp_path, "crossing", 0.3).with_name("crossing-eps-0.3.rounds.json")
    rounds.parent.mkdir(parents=True)
    rounds.write_text(json.dumps({"identity": {}, "rounds": [{}, {}]}))
    assert benchmark._work_left(plan, scenarios) == (expected, expected - 50 - 50 - learning - 2 * 100)

    fit_path(tmp_path, "crossing", 0.1).write_text("{}")                # a whole fit: all its rounds done
    (tmp_path / "calibration" / "crossing").mkdir(parents=True)
    (tmp_path / "calibration" / "crossing" / "scbf-conformal-eps-0.1.json").write_text("{}")
    assert benchmark._work_left(plan, scenarios)[1] == expected - 50 - 50 - learning - 2 * 100 - fit - 100


def test_a_resumed_run_adds_up_the_wall_times_its_parts_record(tmp_path):
    """What a run resumed over several invocations cost, from the files of its parts, counted by
    hand: each cell's and fit's wall time, a learned seed's at its share of the cores (on 2
    workers, seeds 1-4 learn side by side on one process each, seed 5 alone on both), nothing for
    a part not on disk or one whose file predates the record."""
    sc = load("crossing")
    cal = benchmark.Calibration(epsilons=(0.3,), episodes=100, fit_episodes=100, fit_rounds=6)
    plan = benchmark.Plan(scenarios=("crossing",), controllers=("scbf-cantelli", "scbf-conformal", "scbf-learned"),
                          out=tmp_path, episodes=50, learning_seeds=(1, 2, 3, 4, 5), calibration=cal,
                          calibration_controllers=("scbf-conformal",), workers=2)
    scenarios = {"crossing": sc}
    assert benchmark._recorded_wall(plan, scenarios) == {}

    def write(path, record):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record))

    cells = tmp_path / "cells" / "crossing"
    write(cells / "scbf-cantelli.json", {"wall_s": 30.0})
    write(cells / "scbf-conformal.json", {})                              # made before wall times were kept
    for s in (1, 2, 5):
        write(cells / f"scbf-learned-seed-{s}.json", {"wall_s": 10.0 * s})
    write(cells / "scbf-learned.json", {"wall_s": 999.0})                 # the average of the seeds' rows
    for s, wall in ((1, 400.0), (2, 600.0), (5, 300.0)):
        write(tmp_path / "learned" / "crossing" / f"seed-{s}" / "theta.json", {})
        write(tmp_path / "learned" / "crossing" / f"seed-{s}" / "metrics.json", {"learning_wall_s": wall})
    write(tmp_path / "learned" / "crossing" / "seed-3" / "metrics.json", {"learning_wall_s": 1e6})  # no theta
    write(fit_path(tmp_path, "crossing", 0.3), {"wall_s": 200.0})         # the grid's fit, the study's too
    write(tmp_path / "calibration" / "crossing" / "scbf-conformal-eps-0.3.json", {"wall_s": 40.0})
    assert benchmark._recorded_wall(plan, scenarios) == pytest.approx(
        {"grid": 30 + 10 + 20 + 50, "learning": 400 / 2 + 600 / 2 + 300, "fits": 200, "calibration": 40})


def test_a_document_of_cells_made_at_another_code_version_says_so():
    from scbf_mujoco.reporting.leaderboard import document

    row = {"failure_rate": 0.0, "failure_rate_ci95": [0.0, 0.07], "tracking_rmse": 0.1, "episodes": 50}
    report = {"cells": {"tracking": {"distance": row}}, "goal_tasks": {"tracking": False}, "episodes": 50,
              "evaluation_seeds": [0, 49], "learning_seeds": [1], "wall_s": 5.0, "code_version": "bbbbbbbbbbbb",
              "cell_code_versions": {"aaaaaaaaaaaa": 1}, "computed_cells": 0, "total_cells": 1,
              "recorded_wall_s": {"grid": 7200.0, "learning": 3600.0}}
    text = document(report, {"tracking": load("tracking")})
    assert "Every cell was made at code version `aaaaaaaaaaaa`." in text
    assert "This invocation ran 0 of the 1 cells" in text
    assert "record add up to 3.0 h (learning 60 min, grid cells 2.0 h;" in text
    same = {**report, "cell_code_versions": {"bbbbbbbbbbbb": 1}}
    assert "Every cell was made" not in document(same, {"tracking": load("tracking")})
