"""Command line: run one experiment of the paper on MuJoCo.

    python -m scbf_mujoco.run SCENARIO [options]

learns theta for the scenario's RL steps (unless ``--theta`` gives one), then
evaluates the nominal and the learned controller on the same held-out noise seeds,
and writes everything into an output folder whose path it prints at the end.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from .episodes.runner import BACKENDS, RAY_ADDRESS_ENV, import_ray, usable_cores
from .problem.files import EXIT_INTERRUPTED, reports_os_errors
from .problem.scenario import BACKOFF_KINDS

if TYPE_CHECKING:
    import numpy as np

    from .problem.scenario import Scenario

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input: one line for the user, exit status 2."""


@dataclass(frozen=True)
class Options:
    scenario: str
    render: bool
    rl_steps: int | None
    theta: str | None
    eval_episodes: int
    seed: int
    backoff: str | None
    out: str | None
    resume: str | None
    json: str | None
    quiet: bool
    episode_steps: int | None
    seeds: tuple[int, ...] = ()
    workers: int = 1
    backend: str | None = None
    ray_address: str | None = None


def parse_args(argv: Sequence[str] | None) -> Options:
    parser = argparse.ArgumentParser(
        prog="python -m scbf_mujoco.run",
        description="Learning-based stochastic CBF-MPC on MuJoCo: learn theta, then evaluate the nominal and "
                    "the learned controller on the same held-out noise seeds.")
    parser.add_argument("scenario", nargs="?",
                        help="scenario name in scenarios/ (see --list) or a .toml path")
    parser.add_argument("--list", action="store_true", help="print the shipped scenarios with a line each, and exit")
    parser.add_argument("--render", action="store_true", help="also write figures/ and the comparison video")
    parser.add_argument("--rl-steps", type=int, metavar="N",
                        help="RL steps to learn for (default: the scenario's; 0 evaluates the nominal controller only)")
    parser.add_argument("--theta", metavar="FILE", help="use this saved theta.json and skip learning")
    parser.add_argument("--eval-episodes", type=int, default=50, metavar="K",
                        help="held-out evaluation episodes per controller (default 50)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of learning and evaluation (default 0)")
    parser.add_argument("--backoff", choices=BACKOFF_KINDS,
                        help="back-off of the stochastic CBF (default: the scenario's)")
    parser.add_argument("--out", metavar="DIR", help="output folder (default runs/<scenario>-<timestamp>/)")
    parser.add_argument("--resume", metavar="DIR", help="continue an interrupted learning run from its checkpoint")
    parser.add_argument("--json", metavar="FILE", help="also write the metrics to this file")
    parser.add_argument("--episode-steps", type=int, metavar="T", help="override the scenario's episode length")
    parser.add_argument("--seeds", metavar="SPEC",
                        help="learn from each of these seeds (e.g. 1-5 or 1,4,9) and evaluate every learned theta "
                             "on the same held-out episodes (those of --seed); writes per-seed and aggregate metrics")
    parser.add_argument("--workers", type=int, default=usable_cores(), metavar="N",
                        help="episodes played in parallel (with --seeds: seeds learned in parallel); "
                             "default: the usable cores; 1 runs everything in this process")
    parser.add_argument("--backend", choices=BACKENDS,
                        help="where episodes run: serial, process (default with --workers > 1) or ray")
    parser.add_argument("--ray-address", metavar="ADDR",
                        help=f"a Ray cluster to run on (--backend ray; default ${RAY_ADDRESS_ENV} or a local Ray)")
    parser.add_argument("-q", "--quiet", action="store_true", help="print only the output folder and errors")
    a = parser.parse_args(argv)
    if a.list:
        print(scenario_list())
        parser.exit(0)
    if a.scenario is None:
        parser.error("give a scenario (see --list)")
    seeds: tuple[int, ...] = ()
    if a.seeds is not None:
        from .learning.multiseed import parse_seeds
        try:
            seeds = tuple(parse_seeds(a.seeds))
        except ValueError as err:
            parser.error(f"--seeds: {err}")
        if a.theta or a.resume:
            parser.error("--seeds learns from each seed: it excludes --theta and --resume (rerun with the same "
                         "--out to resume)")
        if a.rl_steps == 0:
            parser.error("--seeds needs --rl-steps >= 1")
        if a.backend == "ray" or a.ray_address:
            parser.error("--seeds learns its seeds in local processes (--workers); --backend ray is for "
                         "one learning run's episodes")
    if a.workers < 1:
        parser.error("--workers must be >= 1")
    _check_seeds(parser, a, seeds)
    if a.ray_address and a.backend not in (None, "ray"):
        parser.error("--ray-address goes with --backend ray")
    backend = "ray" if a.ray_address else a.backend
    if backend == "ray":
        try:
            import_ray()
        except ImportError as err:
            parser.error(str(err))
    if a.rl_steps is not None and a.rl_steps < 0:
        parser.error("--rl-steps must be >= 0")
    if a.eval_episodes < 1:
        parser.error("--eval-episodes must be >= 1")
    if a.episode_steps is not None and a.episode_steps < 1:
        parser.error("--episode-steps must be >= 1")
    if a.theta and a.resume:
        parser.error("--theta and --resume exclude each other")
    return Options(scenario=a.scenario, render=a.render, rl_steps=a.rl_steps, theta=a.theta,
                   eval_episodes=a.eval_episodes, seed=a.seed, backoff=a.backoff, out=a.out, resume=a.resume,
                   json=a.json, quiet=a.quiet, episode_steps=a.episode_steps, seeds=seeds, workers=a.workers,
                   backend=backend, ray_address=a.ray_address)


def scenario_list() -> str:
    """The shipped scenarios, a line each: name, whether layouts are generated, description."""
    from .problem.scenario import available, load

    lines = []
    for name in available():
        sc = load(name)
        kind = "generated layouts" if sc.layout is not None else f"{len(sc.obstacles)} fixed obstacles"
        lines.append(f"{name:15} {sc.task.kind:8} {kind:19} {sc.description}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- setup


def _writable_folder(path: Path, fresh: bool) -> Path:
    """Create the output folder and prove it writable (a probe file, removed again)."""
    path = path.expanduser()
    if path.exists() and not path.is_dir():
        raise UsageError(f"output folder {path} is a file; give another --out")
    if fresh and path.is_dir() and any(path.iterdir()):
        raise UsageError(f"output folder {path} is not empty; give another --out, or --resume {path}")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-probe"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise UsageError(f"cannot write to output folder {path} ({err.strerror or err}); give another --out") from None
    return path


@dataclass(frozen=True)
class RunSetup:
    """Everything a run needs, validated before anything is written."""

    scenario: Scenario
    seed: int
    rl_steps: int
    theta_file: np.ndarray | None     # a theta given with --theta (then no learning)
    out: Path


def _load_setup(opts: Options) -> RunSetup:
    """Scenario, run options and output folder, all validated before anything is written."""
    from .control.theta import ThetaError, load_json, theta_layout
    from .problem.scenario import ScenarioError, load, tomllib

    run_table: dict = {}
    try:
        if opts.resume:
            folder = Path(opts.resume)
            config = folder / "config.toml"
            if not (folder / "checkpoint.json").is_file() or not config.is_file():
                raise UsageError(f"{folder} has no checkpoint.json and config.toml to resume from")
            scenario, run_table = _read_run_config(config)
        else:
            scenario = load(opts.scenario)
    except ScenarioError as err:
        raise UsageError(str(err)) from None
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise UsageError(f"cannot read the run to resume: {err}") from None
    if opts.episode_steps:
        scenario = scenario.replace(episode_steps=opts.episode_steps)
    if opts.backoff or run_table.get("backoff"):
        scenario = scenario.replace(controller=replace(scenario.controller,
                                                       backoff=opts.backoff or run_table["backoff"]))
    if scenario.controller.backoff == "conformal":
        from .control.mpc import fitted_beta

        try:
            fitted_beta(scenario)
        except ValueError as err:
            raise UsageError(str(err)) from None
    seed = int(run_table.get("seed", opts.seed)) if opts.resume else opts.seed
    rl_steps = opts.rl_steps if opts.rl_steps is not None else int(run_table.get("rl_steps",
                                                                                 scenario.learning.rl_steps))
    theta_file = None
    if opts.theta:
        try:
            theta_file = load_json(opts.theta, theta_layout(scenario))
        except ThetaError as err:
            raise UsageError(f"{err}; write it with this scenario's run (theta.json)") from None
        rl_steps = 0
    if opts.resume:
        out = Path(opts.resume)
    elif opts.out:
        out = Path(opts.out)
    else:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{scenario.name}-{stamp}"
    if opts.json:
        target = Path(opts.json).expanduser()
        parent = target.parent if str(target.parent) else Path(".")
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise UsageError(f"cannot write --json {target}: {parent} is not a writable folder")
    # last: nothing is created for bad input; a --seeds protocol may continue in its own folder
    continues = bool(opts.seeds) and (out / "config.toml").is_file()
    if continues:
        _check_continued_protocol(out, scenario, rl_steps, opts)
    out = _writable_folder(out, fresh=not (opts.resume or continues))
    return RunSetup(scenario, seed, rl_steps, theta_file, out)


def _read_run_config(config: Path) -> tuple[Scenario, dict]:
    """The scenario and the ``[run]`` table of a run's ``config.toml`` (OSError, a TOML error or
    ScenarioError where it cannot be read)."""
    from .problem.scenario import parse, tomllib

    data = tomllib.loads(config.read_text())
    run_table = data.pop("run", {})
    return parse(data, source=str(config)), run_table


def _check_continued_protocol(out: Path, scenario: Scenario, rl_steps: int, opts: Options) -> None:
    """A ``--seeds`` rerun into a protocol's folder continues it: the learned seeds there are kept,
    so the scenario and the protocol's sizes must be those that learned them."""
    from .problem.scenario import ScenarioError, describe_differences, differences, tomllib

    try:
        theirs, run_table = _read_run_config(out / "config.toml")
    except (OSError, tomllib.TOMLDecodeError, ScenarioError) as err:
        raise UsageError(f"{out} holds a run this command cannot continue ({err}); give another --out") from None
    found = differences(theirs, scenario)
    for key, option, mine in (("rl_steps", "--rl-steps", rl_steps),
                              ("eval_episodes", "--eval-episodes", opts.eval_episodes),
                              ("evaluation_seed", "--seed", opts.seed)):
        if key in run_table and run_table[key] != mine:
            found.append((option, run_table[key], mine))
    if found:
        raise UsageError(f"{out} holds a protocol of another scenario or size ({describe_differences(found)}); "
                         "give another --out")


class Log:
    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.tty = sys.stderr.isatty()

    def __call__(self, message: str) -> None:
        if not self.quiet:
            print(message, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- the experiment


def run(opts: Options) -> Path:
    """One experiment: learn (or read theta), evaluate nominal and learned, write the folder.

    Returns:
        The output folder (also printed).

    Raises:
        UsageError: bad input, before anything is written.
    """
    setup = _load_setup(opts)
    log = Log(opts.quiet)
    if opts.seeds:
        return run_seeds(opts, setup, log)

    from .control.mpc import StochasticCbfMpc
    from .episodes.runner import make_runner
    from .sim.env import ScbfEnv

    scenario, out = setup.scenario, setup.out
    _write_config(out, scenario, {"seed": setup.seed, "rl_steps": setup.rl_steps, "eval_episodes": opts.eval_episodes,
                                  "backoff": scenario.controller.backoff, "render": opts.render,
                                  "theta_file": str(opts.theta or ""), "episode_steps": scenario.episode_steps,
                                  "workers": opts.workers, "backend": opts.backend or ""})
    log(f"scbf_mujoco: {scenario.name} ({scenario.description}); output in {out}")
    started = time.perf_counter()
    controller = StochasticCbfMpc(scenario, differentiable=setup.rl_steps > 0)
    env = ScbfEnv(scenario)
    runner = make_runner(controller, env, backend=opts.backend, workers=opts.workers, ray_address=opts.ray_address)
    if runner.workers > 1:
        log(f"episodes in parallel: {runner.workers} {runner.backend} workers")
    with runner:
        return _run_with(opts, setup, controller, env, runner, log, started)


def _run_with(opts: Options, setup: RunSetup, controller, env, runner, log: Log, started: float) -> Path:
    """Learning (unless a theta is given), evaluation, metrics, figures: the body of :func:`run`."""
    from .control.theta import save_json
    from .episodes.seeds import evaluation_seeds
    from .problem.versions import software_versions

    scenario, out = setup.scenario, setup.out
    result = _learn(opts, setup, controller, runner, log) if setup.rl_steps > 0 else None
    learned_theta = result.theta if result is not None else setup.theta_file
    if learned_theta is not None:
        extra = {"scenario": scenario.name, "rl_steps": setup.rl_steps, "seed": setup.seed}
        save_json(out / "theta.json", controller.theta_layout, learned_theta, extra=extra)

    seeds = evaluation_seeds(setup.seed, opts.eval_episodes)
    thetas = {"nominal": controller.theta0}
    if learned_theta is not None:
        thetas["learned"] = learned_theta
    summaries, episodes = _evaluate_all(runner, thetas, seeds, log)
    metrics = {
        "scenario": scenario.name, "seed": setup.seed, "backoff": scenario.controller.backoff,
        "epsilon": scenario.epsilon, "controllers": summaries,
        "learning": {"rl_steps": setup.rl_steps, "J": [] if result is None else result.J,
                     "collisions": [] if result is None else result.collisions,
                     "wall_s": 0.0 if result is None else result.wall_s},
        "evaluation_seeds": [seeds[0], seeds[-1]],
        # a generated layout is drawn from its episode's seed (problem.layouts): these are the held-out layouts
        "layout_seeds": [seeds[0], seeds[-1]] if scenario.layout is not None else None,
        "wall_s": time.perf_counter() - started,
        "versions": software_versions(),
    }
    _write_metrics(opts, out, metrics)
    if opts.render:
        _render(out, scenario, controller, env, thetas, episodes, result, seeds, log)
    if not opts.quiet:
        _print_summary(summaries)
    print(out)
    return out


def _write_config(out: Path, scenario: Scenario, run_table: dict) -> None:
    """config.toml: the scenario as run, plus a [run] table of the command's options."""
    from .problem.files import write_atomic
    from .problem.scenario import dumps_toml, to_dict

    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "config.toml", dumps_toml({**to_dict(scenario), "run": run_table}))


def _write_metrics(opts: Options, out: Path, metrics: dict) -> None:
    from .problem.files import write_json

    write_json(out / "metrics.json", metrics)
    if opts.json:
        write_json(Path(opts.json), metrics)


def _learn(opts: Options, setup: RunSetup, controller, runner, log: Log):
    """Learning with progress (a bar on a terminal, one line per RL step otherwise); on Ctrl-C
    says how to resume. Writes history.csv; returns the LearningResult."""
    from .learning import LearningResult, LearningRun, learn, read_checkpoint
    from .learning.checkpoint import history_csv
    from .problem.files import write_atomic

    scenario, rl_steps, out = setup.scenario, setup.rl_steps, setup.out
    log(f"learning: {rl_steps} RL steps of {scenario.learning.episodes_per_step} episodes")

    def on_step(step: int, res: LearningResult) -> None:
        if not log.tty and not log.quiet:
            d = res.diagnostics[-1]
            refused, risky = d.get("refused_for_failures", 0), d.get("refused_for_risk", 0)
            kept = (f"step kept (J -> {d['J_after']:.2f} on the same seeds)" if d["accepted"]
                    else "step rejected (J rose on the same seeds)" if not refused and not risky
                    else f"step rejected (J rose, or fell with more failed episodes ({refused}) or a contact risk "
                         f"past the bound ({risky}), of {d['tries']} tries)")
            log(f"  RL step {step + 1}/{rl_steps}: J = {d['J']:.2f}, collisions "
                f"{d['collisions']}/{scenario.learning.episodes_per_step}, {kept}, {d['wall_s']:.1f} s")

    try:
        result = learn(scenario, LearningRun(rl_steps=rl_steps, seed=setup.seed, out_dir=out, resume=bool(opts.resume)),
                       controller, runner, on_step=on_step, progress=log.tty and not log.quiet)
    except KeyboardInterrupt:
        done = 0
        try:
            done = int(read_checkpoint(out)["next_step"])
        except Exception:
            pass
        print(f"\ninterrupted after {done} RL steps; the checkpoint in {out} is intact. Resume with:\n"
              f"  python -m scbf_mujoco.run {opts.scenario} --resume {out}", file=sys.stderr)
        raise
    write_atomic(out / "history.csv", history_csv(result))
    return result


def _evaluate_all(runner, thetas: dict, seeds: list[int], log: Log) -> tuple[dict, dict]:
    """Every theta on the same held-out seeds, with progress; summaries and episodes by name."""
    from .episodes.evaluation import evaluate

    summaries, episodes = {}, {}
    for name, theta in thetas.items():
        bar = None
        if log.tty and not log.quiet:
            from tqdm.auto import tqdm
            bar = tqdm(total=len(seeds), desc=f"evaluating {name}", unit="episode", dynamic_ncols=True)

        def on_episode(i, ep, name=name, bar=bar):
            if bar is not None:
                bar.update(1)
            elif (i + 1) % 10 == 0 or i + 1 == len(seeds):
                log(f"  evaluated {name}: {i + 1}/{len(seeds)} episodes")

        summaries[name], episodes[name] = evaluate(runner, theta, seeds, on_episode=on_episode)
        if bar is not None:
            bar.close()
    return summaries, episodes


def run_seeds(opts: Options, setup: RunSetup, log: Log) -> Path:
    """The multi-seed protocol (:mod:`scbf_mujoco.learning.multiseed`)."""
    from .episodes.seeds import evaluation_seeds
    from .learning.multiseed import run_protocol
    from .reporting.figures import seeds_figure
    from .reporting.tables import seeds_table

    scenario, out = setup.scenario, setup.out
    _write_config(out, scenario, {"seeds": list(opts.seeds), "rl_steps": setup.rl_steps,
                                  "eval_episodes": opts.eval_episodes, "evaluation_seed": opts.seed,
                                  "backoff": scenario.controller.backoff, "episode_steps": scenario.episode_steps})
    log(f"scbf_mujoco: {scenario.name}, learning seeds {', '.join(map(str, opts.seeds))}, {setup.rl_steps} RL steps "
        f"each, {opts.workers} workers; output in {out}")
    started = time.perf_counter()
    metrics = run_protocol(scenario, list(opts.seeds), setup.rl_steps, evaluation_seeds(opts.seed, opts.eval_episodes),
                           out, opts.workers, log)
    metrics["wall_s"] = time.perf_counter() - started
    _write_metrics(opts, out, metrics)
    if opts.render:
        (out / "figures").mkdir(exist_ok=True)
        seeds_figure(out / "figures" / "J_seeds.png", metrics)
    if not opts.quiet:
        print(seeds_table(metrics), file=sys.stderr)
    print(out)
    return out


def _render(out, scenario, controller, env, controllers, episodes, result, seeds, log) -> None:
    from .episodes.rollout import run_episode
    from .reporting import figures
    from .reporting.video import side_by_side, write_video

    log("rendering figures and video")
    folder = out / "figures"
    folder.mkdir(exist_ok=True)
    footprint = controller.footprint
    learned = episodes.get("learned")
    shown = slice(0, min(10, len(seeds)))
    if scenario.layout is not None:
        figures.layouts_figure(folder / "layouts.png", scenario, footprint, episodes["nominal"], learned)
    figures.trajectories_figure(folder / "trajectories.png", scenario, footprint, episodes["nominal"][shown],
                               None if learned is None else learned[shown],
                               controller.believed_circles(controllers["nominal"]),
                               controller.believed_circles(controllers.get("learned", controllers["nominal"])),
                               result.paths if result is not None else ())
    if result is not None and result.J:
        figures.performance_figure(folder / "performance.png", result.J, result.collisions,
                                  scenario.learning.episodes_per_step)
    figures.inputs_figure(folder / "inputs.png", scenario, episodes["nominal"][0],
                          None if learned is None else learned[0])
    render_env = type(env)(scenario, render_mode="rgb_array", width=400, height=300)
    panels = []
    for name, theta in controllers.items():
        ep = run_episode(render_env, controller, theta, seed=seeds[0], render=True,
                         title=f"{'learned' if name == 'learned' else 'nominal (no learning)'}")
        panels.append(ep.frames)
    render_env.close()
    frames = side_by_side(panels[0], panels[1]) if len(panels) == 2 else panels[0]
    write_video(out / ("compare.mp4" if len(panels) == 2 else "nominal.mp4"), frames, fps=1 / scenario.Ts)


def _print_summary(summaries: dict) -> None:
    task = ([("tracking_rmse", "tracking RMSE (m)", "{:.3f}")] if "tracking_rmse" in next(iter(summaries.values()))
            else [("success_rate", "success rate", "{:.3f}"), ("final_distance", "final distance (m)", "{:.3f}")])
    keys = [("failure_rate", "failure rate", "{:.3f}"), ("failure_rate_ci95", "  95% CI", "[{:.3f}, {:.3f}]"),
            ("unsafe_step_rate", "unsafe steps", "{:.4f}"), ("min_clearance", "min clearance (m)", "{:.3f}"),
            *task,
            ("closed_loop_cost", "closed-loop cost", "{:.2f}"), ("solve_ms_median", "solve ms median", "{:.2f}"),
            ("solve_ms_p95", "solve ms p95", "{:.2f}"), ("solve_ms_p99", "solve ms p99", "{:.2f}"),
            ("solve_ms_max", "solve ms max", "{:.2f}"), ("fallbacks", "fallbacks", "{}"),
            ("solver_health.timeouts", "solver timeouts", "{}"),
            ("solver_health.deadline_misses", "deadline misses", "{}")]

    def value(summary: dict, key: str):
        for part in key.split("."):
            summary = summary[part]
        return summary

    names = list(summaries)
    print(f"{'':32}" + "".join(f"{n:>18}" for n in names), file=sys.stderr)
    for key, label, fmt in keys:
        cells = [fmt.format(*value(summaries[n], key)) if isinstance(value(summaries[n], key), list)
                 else fmt.format(value(summaries[n], key)) for n in names]
        print(f"{label:32}" + "".join(f"{c:>18}" for c in cells), file=sys.stderr)


def _check_seeds(parser: argparse.ArgumentParser, a: argparse.Namespace, seeds: tuple[int, ...]) -> None:
    """Seeds and counts inside the bounds that keep every seed stream apart (episodes.seeds)."""
    from .episodes import seeds as streams
    try:
        streams.evaluation_seeds(a.seed, a.eval_episodes)
        for s in seeds or (a.seed,):
            streams.learning_seed(s, max((a.rl_steps or 1) - 1, 0), 0)
    except ValueError as err:
        parser.error(f"{err} (--seed, --seeds, --rl-steps, --eval-episodes: see scbf_mujoco/episodes/seeds.py)")


SUBCOMMANDS = ("benchmark", "calibration", "soak", "solverbench", "bench", "gradcheck", "solvercheck")


def cli(argv: Sequence[str] | None = None) -> int:
    """``scbf-mujoco [COMMAND] ...``: the experiment (``run``, the default), or another command
    by name, with the same arguments as ``python -m scbf_mujoco.COMMAND``."""
    import importlib

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SUBCOMMANDS:
        return importlib.import_module(f"scbf_mujoco.{argv[0]}").main(argv[1:])
    if argv and argv[0] == "run":
        argv = argv[1:]
    return main(argv)


@reports_os_errors("python -m scbf_mujoco.run",
                   resume="to continue, run it again with --resume OUT, or with --seeds the same command")
def main(argv: Sequence[str] | None = None) -> int:
    opts = parse_args(argv)
    try:
        run(opts)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
