"""Soak test of the controller: ``python -m scbf_mujoco.soak``.

Runs many closed-loop episodes that learning could produce and a robot could meet:
the shipped scenarios, the disturbances of eq. (37) at 1x-3x their standard deviations,
random noise seeds, and theta drawn near its initial values (``--theta near``: the
realistic case, each entry within about 20% of its scale of theta0, which covers what the
shipped scenarios learn) or uniformly anywhere in its bounds (``--theta anywhere``, the
default: the adversarial case, where the projected DPG step may put it). Expected: no exception, no NaN, no
step past its deadline that a stall of the machine does not explain. Every episode's outcome is appended to
``episodes.jsonl`` as it ends (an interrupted soak keeps what it did), with its late steps; one probe per core
appends the machine's stalls to ``stalls.jsonl`` meanwhile (:mod:`scbf_mujoco.episodes.stalls`); ``soak.json``
holds the counts of each solver outcome, the solve-time median, p99 and max, the late steps that stalls
explain and each one they do not, and the wall time.

Episode i of a suite with scenarios S and noise scales A uses scenario ``S[i % len(S)]``,
noise scale ``A[(i // len(S)) % len(A)]`` and seed
:func:`~scbf_mujoco.episodes.seeds.soak_seed` ``(--seed, i)`` for the noise,
theta and (generated layouts) the obstacles. Suites: ``paper`` (default: the two paper
scenarios at 1x, 2x, 3x), ``layouts`` (the four generated-layout scenarios at 1x and 3x,
a new layout every episode) and ``all`` (every shipped scenario at 1x, 2x, 3x).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .control.controller import HEALTH_KEYS
from .problem.files import reports_os_errors
from .problem.scenario import BUDGETS

SUITES = {"paper": (1.0, 2.0, 3.0), "layouts": (1.0, 3.0), "all": (1.0, 2.0, 3.0)}   # tag -> noise scales
THETA_DRAWS = ("anywhere", "near")
NEAR_SCALE = 0.2      # "near": theta0 + NEAR_SCALE * parameter_scale(theta0) * N(0, 1), projected


@dataclass(frozen=True)
class SoakCase:
    index: int
    scenario: str
    noise_scale: float
    seed: int


def cases(episodes: int, seed: int, suite: str = "paper") -> list[SoakCase]:
    from .episodes.seeds import soak_seed
    from .problem.scenario import available, group

    scenarios, scales = (available() if suite == "all" else group(suite)), SUITES[suite]
    return [SoakCase(i, scenarios[i % len(scenarios)], scales[(i // len(scenarios)) % len(scales)],
                     soak_seed(seed, i)) for i in range(episodes)]


_CONTROLLERS: dict = {}


def _controller(name: str, clock: str):
    """One controller per scenario and worker process (building one takes seconds)."""
    from .control.mpc import StochasticCbfMpc
    if (name, clock) not in _CONTROLLERS:
        _CONTROLLERS[name, clock] = StochasticCbfMpc(name, budget=clock)
    return _CONTROLLERS[name, clock]


def draw_theta(layout, rng: np.random.Generator, draw: str = "anywhere") -> np.ndarray:
    """A soak episode's theta: uniform in the bounds of ``layout`` (a ThetaLayout), or near its
    initial values (module doc)."""
    from .learning.optimiser import parameter_scale
    if draw not in THETA_DRAWS:
        raise ValueError(f"theta draw must be one of {', '.join(THETA_DRAWS)}, got {draw!r}")
    if draw == "anywhere":
        return rng.uniform(layout.lower, layout.upper)
    theta0 = layout.initial
    return layout.project(theta0 + NEAR_SCALE * parameter_scale(theta0) * rng.standard_normal(theta0.size))


def run_case(case: SoakCase, episode_steps: int | None = None, clock: str = "wall",
             theta_draw: str = "anywhere") -> dict:
    """One soak episode; never raises: an exception is part of the record."""
    from .episodes.rollout import run_episode
    from .sim.env import ScbfEnv

    started = time.perf_counter()
    record = {"index": case.index, "scenario": case.scenario, "noise_scale": case.noise_scale, "seed": case.seed}
    try:
        ctrl = _controller(case.scenario, clock)
        sc = ctrl.scenario
        noisy = sc.replace(noise=replace(sc.noise, sigma1=sc.noise.sigma1 * case.noise_scale,
                                         sigma2=sc.noise.sigma2 * case.noise_scale))
        if episode_steps:
            noisy = noisy.replace(episode_steps=episode_steps)
        rng = np.random.default_rng(case.seed)
        theta = draw_theta(ctrl.theta_layout, rng, theta_draw)
        ep = run_episode(ScbfEnv(noisy), ctrl, theta, seed=case.seed)
        if ep.layout_seed is not None:
            record["obstacles"] = len(ep.obstacles)
        solve_ms = [s.solve_ms for s in ep.stats]
        misses = [[k, s.started, s.solve_ms, s.deadline_ms, list(s.attempts), list(s.attempt_ms),
                   list(s.attempt_forked), list(s.attempt_spare), s.spares_forked]
                  for k, s in enumerate(ep.stats) if s.deadline_missed]
        finite = bool(np.all(np.isfinite(ep.poses)) and np.all(np.isfinite(ep.inputs)))
        record.update(ok=True, steps=len(ep.stats), nan=not finite, failed=ep.metrics["failed"],
                      health=ep.metrics["solver_health"], solve_ms=solve_ms, misses=misses,
                      forked_steps=sum(any(s.attempt_forked) for s in ep.stats),
                      spare_steps=sum(any(s.attempt_spare) for s in ep.stats),
                      spares_forked=sum(s.spares_forked for s in ep.stats))
    except Exception as err:           # a soak records what breaks instead of stopping
        record.update(ok=False, error=f"{type(err).__name__}: {err}", traceback=traceback.format_exc())
    record["wall_s"] = time.perf_counter() - started
    return record


def late_steps(records: list[dict], stalls: list[tuple[float, float]]) -> dict:
    """The late steps of ``records`` against the machine's stalls: how many a stall explains,
    and each one that none does (module doc of :mod:`scbf_mujoco.episodes.stalls`)."""
    from .episodes.stalls import explained, stall_summary
    late = [(r["index"], r["scenario"], m) for r in records if r.get("ok") for m in r.get("misses", [])]
    fields = ("step", "started", "solve_ms", "deadline_ms", "attempts", "attempt_ms", "attempt_forked",
              "attempt_spare", "spares_forked")
    unexplained = [{"episode": i, "scenario": name, **dict(zip(fields, m))}
                   for i, name, m in late if not explained(m[1], m[2], m[3], stalls)]
    return {"machine": stall_summary(stalls), "late_steps": len(late),
            "late_steps_in_machine_stalls": len(late) - len(unexplained), "late_steps_unexplained": unexplained}


def summarise(records: list[dict], wall_s: float) -> dict:
    ok = [r for r in records if r.get("ok")]
    solve_ms = np.array([t for r in ok for t in r["solve_ms"]]) if ok else np.zeros(0)
    health = {k: int(sum(r["health"][k] for r in ok)) for k in HEALTH_KEYS}
    by_case: dict[str, int] = {}
    for r in records:
        key = f"{r['scenario']} x{r['noise_scale']:g}"
        by_case[key] = by_case.get(key, 0) + 1
    return {
        "episodes": len(records), "exceptions": len(records) - len(ok),
        "episodes_with_nan": int(sum(r["nan"] for r in ok)), "steps": int(sum(r["steps"] for r in ok)),
        "failed_episodes": int(sum(r["failed"] for r in ok)),
        "solver_health": health,
        # steps that forked a solver process inside an attempt, that took over a spare instead, and
        # the spares forked at the end of a step (records of an older soak have none of these)
        "solver_processes": {k: int(sum(r.get(k, 0) for r in ok))
                             for k in ("forked_steps", "spare_steps", "spares_forked")},
        "solve_ms_median": float(np.median(solve_ms)) if solve_ms.size else float("nan"),
        "solve_ms_p99": float(np.percentile(solve_ms, 99)) if solve_ms.size else float("nan"),
        "solve_ms_max": float(np.max(solve_ms)) if solve_ms.size else float("nan"),
        "episodes_per_case": by_case, "wall_s": wall_s,
        "errors": sorted({r["error"] for r in records if not r.get("ok")})[:20],
    }


def recorded(log: Path) -> dict[int, dict]:
    """The episodes already in ``log``, by index. A run killed while appending leaves its last
    line cut short: that line is dropped (its episode runs again) and the file made whole."""
    done: dict[int, dict] = {}
    if not log.is_file():
        return done
    kept = []
    for line in log.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        done[record["index"]] = record
        kept.append(line)
    from .problem.files import write_atomic
    write_atomic(log, "".join(f"{line}\n" for line in kept))
    return done


@reports_os_errors("python -m scbf_mujoco.soak",
                   resume="the same command resumes from them")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.soak", description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=1000, help="episodes in all (default 1000)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--suite", choices=tuple(SUITES), default="paper",
                        help="paper: the two paper scenarios; layouts: the generated-layout scenarios; all: "
                             "every shipped scenario")
    parser.add_argument("--theta", choices=THETA_DRAWS, default="anywhere",
                        help="anywhere: uniform in theta's bounds (default, adversarial); near: near theta0")
    parser.add_argument("--episode-steps", type=int, help="shorten the episodes (default: the scenarios')")
    parser.add_argument("--out", default="runs/soak", help="output folder (default runs/soak)")
    parser.add_argument("--budget", "--clock", dest="clock", choices=BUDGETS, default="wall",
                        help="what bounds a solve (default wall: the real-time guarantee a robot needs)")
    a = parser.parse_args(argv)
    if a.episodes < 1 or a.workers < 1:
        parser.error("--episodes and --workers must be >= 1")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = {"seed": a.seed, "suite": a.suite, "theta": a.theta, "episode_steps": a.episode_steps, "clock": a.clock}
    plan_file = out / "plan.json"
    if plan_file.is_file():                # a rerun resumes (or extends --episodes) the same soak only
        before = json.loads(plan_file.read_text())
        other = {k: (before.get(k), v) for k, v in plan.items() if before.get(k) != v}
        if other:
            parser.error(f"{out} holds a soak with other settings ("
                         + ", ".join(f"{k} {was!r} there, {now!r} now" for k, (was, now) in other.items())
                         + "): give another --out")
    else:
        from .problem.files import write_json
        write_json(plan_file, plan)
    log = out / "episodes.jsonl"
    done = recorded(log)                            # resume: skip the episodes already recorded
    todo = [c for c in cases(a.episodes, a.seed, a.suite) if c.index not in done]
    from tqdm.auto import tqdm
    started = time.perf_counter()
    records = list(done.values())
    with log.open("a") as sink, tqdm(total=a.episodes, initial=len(done), desc="soak", unit="episode") as bar:
        def keep(record: dict) -> None:
            records.append(record)
            sink.write(json.dumps(record) + "\n")
            sink.flush()
            bar.update(1)
            if not record.get("ok"):
                tqdm.write(f"episode {record['index']}: {record['error']}", file=sys.stderr)

        from .episodes.runner import run_tasks
        from .episodes.stalls import StallProbe

        with StallProbe(out / "stalls.jsonl"):         # what the machine did meanwhile (appended on resume)
            run_tasks([(c.index, run_case, (c, a.episode_steps, a.clock, a.theta)) for c in todo], a.workers,
                      on_done=lambda index, record: keep(record), pin_cores=True)
    records.sort(key=lambda r: r["index"])
    summary = summarise(records, time.perf_counter() - started)
    from .episodes.stalls import read_stalls
    summary["stalls"] = late_steps(records, read_stalls(out / "stalls.jsonl"))
    summary.update(seed=a.seed, suite=a.suite, theta=a.theta, workers=a.workers, episode_steps=a.episode_steps,
                   clock=a.clock)
    from .problem.files import write_json
    from .problem.versions import software_versions
    write_json(out / "soak.json", {**summary, "versions": software_versions()})
    print(json.dumps({k: v for k, v in summary.items() if k != "errors"}, indent=2))
    for e in summary["errors"]:
        print("error:", e, file=sys.stderr)
    # A deadline binds only under the wall clock (under the other budgets a solve may take longer
    # by design), and only where the machine ran the controller: a late step inside a stall of
    # the machine is reported, not failed.
    late = summary["stalls"]
    if late["late_steps"]:
        from .episodes.stalls import STALL_MS
        print(f"late steps: {late['late_steps']}, {late['late_steps_in_machine_stalls']} of them inside stalls of "
              f"the machine ({late['machine']['count']} stalls of over {STALL_MS:g} ms, the longest "
              f"{late['machine']['max_ms']:.0f} ms); the others are in soak.json", file=sys.stderr)
    missed = len(late["late_steps_unexplained"]) if a.clock == "wall" else 0
    bad = summary["exceptions"] or summary["episodes_with_nan"] or missed
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
