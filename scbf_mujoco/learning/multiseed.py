"""The multi-seed protocol: learn from each of several seeds, evaluate every learned theta
on the same held-out episodes, and report each seed and the spread across them.

    python -m scbf_mujoco.run tracking --seeds 1-5

A learned result holds only across learning seeds: ``metrics.json`` holds every seed's
figures (never only the best), their mean, standard deviation, minimum and maximum,
and the collision rate of all seeds' episodes pooled with its Wilson 95% interval.
Each seed learns in its own folder ``seed-<s>/`` with its own checkpoint, so an
interrupted protocol resumes where it stopped (same command, same ``--out``).
Seeds learn in parallel worker processes (``--workers``); the seeds of the last round (the
fifth of five on two workers, the only one of one) play their episodes on the workers the
others leave idle (:func:`episode_workers`). Each seed's evaluation is queued as its learning
ends, cut into one part per worker, so that the last seed's evaluation does not run on one core
while the others wait. The numbers depend on neither.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..problem.scenario import Scenario
from ..problem.versions import software_versions
from .checkpoint import CHECKPOINT

AGGREGATED = ("failure_rate", "unsafe_step_rate", "closed_loop_cost", "min_clearance", "solve_ms_median", "fallbacks")
TASK_KEYS = ("tracking_rmse", "tracking_error_cvar10", "success_rate", "time_to_goal", "final_distance")


def parse_seeds(text: str) -> list[int]:
    """``"1-5"`` -> [1, 2, 3, 4, 5]; ``"1,4,9"`` -> [1, 4, 9]; ranges and lists mix."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", part)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise ValueError(f"seed range {part!r} runs backwards")
            seeds.extend(range(lo, hi + 1))
        elif re.fullmatch(r"\d+", part):
            seeds.append(int(part))
        else:
            raise ValueError(f"cannot read seeds {text!r}: use a range like 1-5 or a list like 1,4,9")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {text!r} repeat a seed")
    return seeds


def _controller(scenario: Scenario, name: str | None, options: dict, learned: bool = False):
    """The controller learned: the scenario's own stochastic CBF-MPC (``learned``: its derivative's
    library compiled beside the NLP's), or a learnable registered one."""
    if name is None:
        from ..control.mpc import StochasticCbfMpc
        return StochasticCbfMpc(scenario, differentiable=learned, **options)
    from ..controllers import entry, make
    if not entry(name).learnable:
        raise ValueError(f"controller {name!r} cannot be learned (not a DifferentiableController)")
    return make(name, scenario, **options)


def episode_workers(n_seeds: int, workers: int) -> list[int]:
    """The episode workers of each seed's learning: one (its own process) for the seeds that learn
    while every worker is taken, and for the seeds of the last, short round (``n_seeds % workers``
    of them, or all when fewer than the workers) a share of the workers the others leave idle."""
    last = n_seeds % workers if n_seeds >= workers else n_seeds
    share = workers // last if last else 1
    return [1] * (n_seeds - last) + [share] * last


def learn_seed(scenario: Scenario, seed: int, rl_steps: int, out_dir: str, controller_name: str | None = None,
               options: dict | None = None, workers: int = 1) -> dict:
    """One seed's learning (runs in a worker), resuming its checkpoint; ``theta.json`` and
    ``history.csv`` written into ``out_dir``; its episodes played here, or on ``workers``
    processes of its own (the same numbers). Its evaluation is a task of its own
    (:func:`evaluate_episodes`)."""
    from ..control.theta import save_json
    from ..episodes.runner import make_runner
    from ..problem.files import write_atomic
    from . import CHECKPOINT, LearningRun, learn
    from .checkpoint import history_csv

    out = Path(out_dir)
    controller = _controller(scenario, controller_name, options or {}, learned=True)
    runner = None
    try:
        if workers > 1:      # its processes start at the first batch, after learn() has compiled the derivative
            runner = make_runner(controller, workers=workers)
        run = LearningRun(rl_steps=rl_steps, seed=seed, out_dir=out, resume=(out / CHECKPOINT).is_file())
        result = learn(scenario, run, controller, runner=runner, progress=False)
        save_json(out / "theta.json", controller.theta_layout, result.theta,
                  extra={"scenario": scenario.name, "seed": seed, "rl_steps": rl_steps})
        write_atomic(out / "history.csv", history_csv(result))
    finally:
        if runner is not None:
            runner.close()
        controller.close()
    return {"seed": seed, "theta": result.theta.tolist(), "J": result.J,
            "accepted_steps": int(sum(d.get("accepted", True) for d in result.diagnostics)),
            "learning_wall_s": result.wall_s}


def evaluate_episodes(scenario: Scenario, theta: list[float] | None, eval_seeds: list[int],
                      controller_name: str | None = None, options: dict | None = None) -> list:
    """The held-out episodes of ``theta`` (None: the nominal theta0) on ``eval_seeds`` (runs in a
    worker; a seed's evaluation is cut into parts so that the last ones fill every worker)."""
    from ..episodes.evaluation import evaluate
    from ..episodes.runner import SerialRunner
    from ..sim.env import ScbfEnv
    controller = _controller(scenario, controller_name, options or {})
    try:
        _, episodes = evaluate(SerialRunner(ScbfEnv(scenario), controller),
                               controller.theta0 if theta is None else np.array(theta, dtype=float), eval_seeds)
    finally:
        controller.close()
    return episodes


def aggregate(per_seed: list[dict], nominal: dict) -> dict:
    """Mean, spread and pooled interval across seeds, beside the nominal controller's figures."""
    from ..episodes.metrics import spread, wilson_interval
    out: dict = {}
    for key in AGGREGATED + tuple(k for k in TASK_KEYS if k in per_seed[0]["learned"]):
        values = np.array([r["learned"][key] for r in per_seed], dtype=float)
        out[key] = {"mean": float(values.mean()), "std": spread(values),
                    "min": float(values.min()), "max": float(values.max()), "per_seed": values.tolist()}
    episodes = sum(r["learned"]["episodes"] for r in per_seed)
    failed = sum(round(r["learned"]["failure_rate"] * r["learned"]["episodes"]) for r in per_seed)
    out["pooled_failure_rate"] = failed / episodes
    out["pooled_failure_rate_ci95"] = list(wilson_interval(failed, episodes))
    out["J_first_last"] = [[r["J"][0], r["J"][-1]] if r["J"] else [] for r in per_seed]
    out["seeds_at_most_5pct_failures"] = int(sum(r["learned"]["failure_rate"] <= 0.05 for r in per_seed))
    task = "tracking_rmse" if "tracking_rmse" in nominal else "final_distance"
    out[f"{task}_ratio_to_nominal"] = [r["learned"][task] / nominal[task] for r in per_seed]
    return out


PROGRESS_EVERY_S = 60.0     # a line on the seeds' learning this often while no seed ends


class LearningProgress:
    """Where the seeds' learning stands, from their checkpoints (the seeds learn in other
    processes): RL steps done of all, and the time left at the pace since the start."""

    def __init__(self, out: Path, seeds: list[int], rl_steps: int, clock: Callable[[], float] = time.monotonic):
        self.out, self.seeds, self.rl_steps, self.clock = out, seeds, rl_steps, clock
        self.started = clock()
        self.first = self.done()                       # a resumed protocol's steps are not its pace

    def steps(self, seed: int) -> int:
        try:
            state = json.loads((self.out / f"seed-{seed}" / CHECKPOINT).read_text())
            return min(int(state["next_step"]), self.rl_steps)
        except (OSError, ValueError, KeyError, TypeError):      # not written yet, or being replaced
            return 0

    def done(self) -> int:
        return sum(self.steps(s) for s in self.seeds)

    def line(self) -> str:
        steps = {s: self.steps(s) for s in self.seeds}           # each checkpoint read once
        done, total = sum(steps.values()), len(self.seeds) * self.rl_steps
        by_seed = ", ".join(f"{s}: {n}" for s, n in steps.items())
        elapsed = self.clock() - self.started
        pace = (done - self.first) / elapsed if elapsed > 0 else 0.0
        left = f", about {(total - done) / pace / 60:.0f} min of learning left" if pace > 0 and done < total else ""
        return f"  learning: {done}/{total} RL steps (by seed {by_seed}){left}"


def run_protocol(scenario: Scenario, seeds: list[int], rl_steps: int, eval_seeds: list[int], out: Path,
                 workers: int, log: Callable[[str], None], controller: str | None = None,
                 options: dict | None = None) -> dict:
    """Learn from every seed and evaluate; returns the metrics written to ``out/metrics.json``.

    ``controller``: a learnable registered controller (default the scenario's own stochastic
    CBF-MPC), built with ``options``."""
    from ..episodes.metrics import summarise
    from ..episodes.runner import run_tasks
    from ..problem.files import write_json

    options = dict(options or {})
    # Learning first, a seed in a process of its own (also with one worker: a seed's learning
    # shares nothing); each seed's evaluation queued as its learning ends, in as many parts as
    # there are workers, so that the last seed's fills them all instead of one.
    n_parts = max(1, min(workers, len(eval_seeds)))
    size = -(-len(eval_seeds) // n_parts)
    parts = [eval_seeds[i:i + size] for i in range(0, len(eval_seeds), size)]
    shares = episode_workers(len(seeds), workers)
    tasks = [(("learn", s), learn_seed, (scenario, s, rl_steps, str(out / f"seed-{s}"), controller, options, n))
             for s, n in zip(seeds, shares)]
    tasks += [(("evaluate", -1, i), evaluate_episodes, (scenario, None, part, controller, options))
              for i, part in enumerate(parts)]
    learned: dict[int, dict] = {}
    episodes: dict[int, dict[int, list]] = {}
    done: dict[int, dict] = {}

    def follow(key, r):
        if key[0] != "learn":
            return []
        learned[key[1]] = r
        return [(("evaluate", key[1], i), evaluate_episodes, (scenario, r["theta"], part, controller, options))
                for i, part in enumerate(parts)]

    def report(key, r) -> None:
        if key[0] != "evaluate":
            return
        seed = key[1]
        episodes.setdefault(seed, {})[key[2]] = r
        if len(episodes[seed]) < len(parts):
            return
        in_parts = episodes.pop(seed)
        summary = summarise([ep for i in range(len(parts)) for ep in in_parts[i]])
        if seed == -1:
            done[seed] = summary
            log(f"  nominal: failure rate {summary['failure_rate']:.3f}")
            return
        record = {"seed": seed, "learned": summary,
                  **{k: learned[seed][k] for k in ("J", "accepted_steps", "learning_wall_s")}}
        write_json(out / f"seed-{seed}" / "metrics.json", record)
        done[seed] = record
        first_last = f"J {record['J'][0]:.2f} -> {record['J'][-1]:.2f}, " if record["J"] else ""
        log(f"  seed {seed}: {first_last}failure rate {summary['failure_rate']:.3f}, "
            + ", ".join(f"{k.replace('_', ' ')} {summary[k]:.3f}" for k in TASK_KEYS[:1] + TASK_KEYS[-1:]
                        if k in summary))

    progress = LearningProgress(out, seeds, rl_steps)
    run_tasks(tasks, workers, on_done=report, follow=follow, in_process=False,
              on_wait=lambda: log(progress.line()), wait_s=PROGRESS_EVERY_S)
    per_seed = [done[s] for s in seeds]
    nominal = done[-1]
    return {"scenario": scenario.name, "learning_seeds": seeds, "rl_steps": rl_steps,
            "evaluation_seeds": [eval_seeds[0], eval_seeds[-1]], "episodes_per_seed": len(eval_seeds),
            "nominal": nominal, "per_seed": per_seed, "aggregate": aggregate(per_seed, nominal),
            "versions": software_versions()}
