"""The benchmark: ``python -m scbf_mujoco.benchmark``.

Runs a grid of (scenario, controller) cells on the same held-out seeds and writes, into
``--out``:

- ``cells/<scenario>/<controller>.json``: one file per cell, written atomically when the cell
  is done; a rerun with the same ``--out`` skips the cells already there (an interrupted
  benchmark resumes);
- ``benchmark.json``: every number; ``benchmark.md``: a leaderboard per scenario;
- ``figures/pareto.png``: failure rate against tracking error (time to goal for goal tasks);
- with ``--calibration``: the calibration of epsilon (:mod:`scbf_mujoco.calibration`) for every
  chance-constrained controller of ``--controllers`` on every scenario of ``--scenarios`` at
  ``--epsilons``, ``figures/calibration.png`` and its tables in ``benchmark.md``, and the
  ``calibration`` rows of ``benchmark.json``.

Controllers: the registry's (:mod:`scbf_mujoco.controllers`; a ``module:function`` factory of
your own works too), all built from the same scenario (horizon, cost weights, input bounds,
pre-stabilising gain), so that only the safety mechanism differs, and ``scbf-learned`` (the
paper's controller with theta learned from each of the learning seeds; the row is the mean
and spread over seeds). ``scbf-conformal`` is fitted at the scenario's eps where no fit exists
under ``--out`` (cached in ``calibration/fits/``).

Seeds: cell episodes use the evaluation seeds of ``--seed`` (``10**9 + 10_000 seed + i``,
:mod:`scbf_mujoco.episodes.seeds`), never used in learning; a generated layout comes from its
episode's seed, so every controller meets the same layouts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .episodes.metrics import over_seeds
from .learning.calibration import BOUNDS, CURVE_ROUNDS_PER_EPS, EPSILONS, FIT_EPISODES, LEGACY_FIT, METHODS, ROUNDS
from .problem.files import reports_os_errors
from .reporting.leaderboard import LEARNED_SUFFIX  # a row: a learnable controller with theta learned per seed

SCBF = ("scbf-cantelli", "scbf-gaussian")      # the paper's back-offs
ALIASES = {"scbf-learned": "scbf-cantelli@learned"}   # the paper's controller, learned (the row's old name)


def row_controller(row: str) -> tuple[str, bool]:
    """A row's controller and whether its theta is learned: ``"scbf-onestep@learned"`` ->
    ``("scbf-onestep", True)``. Learning is a source of theta, not a controller of its own."""
    row = ALIASES.get(row, row)
    if row.endswith(LEARNED_SUFFIX):
        return row[:-len(LEARNED_SUFFIX)], True
    return row, False


def controller_names() -> list[str]:
    """Every row the benchmark offers by name: the registry's controllers, the paper's learned."""
    from .controllers import names

    built = names()
    return [*built[:built.index("scbf-gaussian") + 1], "scbf-learned", *built[built.index("scbf-gaussian") + 1:]]


def build_controller(name: str, scenario, **options):
    """The controller of a benchmark row, built from ``scenario`` (a learned row: its controller,
    to be given each learned theta)."""
    from .controllers import make

    return make(row_controller(name)[0], scenario, **options)


def parse_names(text: str, choices: Sequence[str], what: str) -> list[str]:
    """A comma list of names (``all`` for every choice; ``scbf`` for both paper back-offs;
    a controller may also be a ``module:function`` factory)."""
    if text == "all":
        return list(choices)
    names: list[str] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        expanded = list(SCBF) if part == "scbf" and what == "controller" else [part]
        for name in expanded:
            if what == "controller" and name not in choices:
                _check_controller_row(name, choices)
            elif name not in choices:
                raise ValueError(f"unknown {what} {name!r}; choose from {', '.join(choices)} or all")
            if name not in names:
                names.append(name)
    if not names:
        raise ValueError(f"no {what} given")
    return names


def scenario_sources(text: str) -> list[str]:
    """The scenarios of ``--scenarios``: shipped names, tags (their groups), ``.toml`` paths and
    suite folders (every ``.toml`` in them), or ``all`` (the shipped ones); each once, in order."""
    from .problem.scenario import available, group, suite

    names = available()
    if text == "all":
        return list(names)
    sources: list[str] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if part.endswith(".toml"):
            found = [part]
        else:
            found = group(part) or suite(part) or [part]
        for source in found:
            if source not in names and not source.endswith(".toml"):
                raise ValueError(f"unknown scenario {source!r}; choose from {', '.join(names)}, a tag, a .toml "
                                 "file, a folder of them, or all")
            if source not in sources:
                sources.append(source)
    return sources


def _check_controller_row(name: str, choices: Sequence[str]) -> None:
    """A row outside ``choices``: ``module:function``, or ``NAME@learned`` of a learnable NAME."""
    from .controllers import entry

    base, learned = row_controller(name)
    if ":" in base and not learned:
        return
    try:
        known = entry(base)
    except ValueError:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(choices)}, "
                         f"NAME{LEARNED_SUFFIX}, module:function or all") from None
    if learned and not known.learnable:
        raise ValueError(f"{name!r}: {base} cannot be learned (not a DifferentiableController)")
    if not learned:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(choices)} or all")



# ----------------------------------------------------------------------------- cells


def cell_path(out: Path, scenario: str, controller: str) -> Path:
    return out / "cells" / scenario / f"{controller}.json"


def run_cell(scenario, controller_name: str, seeds: list[int], workers: int, theta: np.ndarray | None = None,
             backend: str | None = None, **options) -> dict:
    """One cell: the controller on every seed; its metrics."""
    from .episodes.evaluation import evaluate
    from .episodes.runner import make_runner
    from .sim.env import ScbfEnv

    started = time.perf_counter()
    controller = build_controller(controller_name, scenario, **options)
    env = ScbfEnv(controller.scenario)       # the oracle's scenario tells the true radii
    try:
        with make_runner(controller, env, backend=backend, workers=workers) as runner:
            row, _ = evaluate(runner, controller.theta0 if theta is None else theta, seeds)
    finally:
        controller.close()
    row["wall_s"] = time.perf_counter() - started
    return row


def learned_folder(out: Path, scenario: str, controller: str, learned_dir: Path | None = None) -> Path:
    """Where the learned seeds of ``controller`` on ``scenario`` are: a given ``run --seeds`` folder,
    or ``out/learned/<scenario>/`` (the paper's controller) or ``out/learned/<scenario>-<controller>/``."""
    if learned_dir is not None:
        return learned_dir
    return out / "learned" / (scenario if controller == "scbf-cantelli" else f"{scenario}-{controller}")


def learned_thetas(scenario, controller: str, learned_dir: Path | None, seeds: list[int], out: Path, workers: int,
                   log, options: dict | None = None, rl_steps: int | None = None) -> dict:
    """theta per learning seed of ``controller``: read from a ``run --seeds`` folder
    (``seed-<s>/theta.json``), or learned now by the same protocol into
    ``out/learned/<scenario>/`` (the paper's controller) or ``out/learned/<scenario>-<controller>/``
    (resumable)."""
    from .control.theta import load_json, theta_layout

    folder = learned_folder(out, scenario.name, controller, learned_dir)
    missing = [s for s in seeds if not (folder / f"seed-{s}" / "theta.json").is_file()]
    if missing:
        if learned_dir is not None:
            raise FileNotFoundError(f"{learned_dir}: no seed-{missing[0]}/theta.json (learning seeds {seeds})")
        from .episodes.seeds import evaluation_seeds
        from .learning.multiseed import run_protocol

        log(f"learning {scenario.name} from seeds {', '.join(map(str, seeds))} (the 5-seed protocol) into {folder}")
        run_protocol(scenario, seeds, rl_steps or scenario.learning.rl_steps, evaluation_seeds(0, 1), folder, workers,
                     log, controller=controller, options=options or {})
    lay = theta_layout(scenario)
    return {s: load_json(folder / f"seed-{s}" / "theta.json", lay) for s in seeds}


# ----------------------------------------------------------------------------- command

# Named sizes of the whole benchmark. "full": every controller on every scenario, learned rows from
# 5 seeds, the calibration of every scbf variant (the leaderboard in docs/). "quick": the same
# tables (leaderboard with learned and oracle rows, calibration) on the paper's two scenarios at
# small size (2 learning seeds of 2 RL steps, 4 episodes a cell, two eps, 3 fit rounds), a first
# look in minutes, not results. "heldout": the learner on the suite no default was tuned on
# (scenarios/heldout/), nominal, learned from 3 seeds and oracle, 30 episodes a cell.
# "calibration": the README's study of eps (the calibration alone): the four scbf variants at four
# eps on path planning and two generated scenarios, 100 held-out episodes of evaluation seed 6 a
# cell, and scbf-conformal learned from 5 seeds on path planning. Options given on the command
# line override a preset's.
SCBF_VARIANTS = "scbf-cantelli,scbf-gaussian,scbf-onestep,scbf-conformal"
PRESETS: dict[str, dict] = {
    "full": dict(scenarios="all", controllers="all", episodes=50, learning_seeds="1-5", calibration=True,
                 calibration_controllers=SCBF_VARIANTS, calibration_episodes=100),
    "heldout": dict(scenarios="heldout", controllers="scbf-cantelli,scbf-learned,oracle", episodes=30,
                    learning_seeds="1-3", document="heldout"),
    "quick": dict(scenarios="paper", controllers="all", episodes=4, learning_seeds="1-2", rl_steps=2,
                  calibration=True, calibration_controllers="scbf-cantelli,scbf-conformal", epsilons="0.1,0.3",
                  calibration_episodes=4, fit_episodes=4, fit_rounds=3),
    "calibration": dict(scenarios="path_planning,forest_sparse,crossing", calibration_only=True, seed=6,
                        calibration_controllers=SCBF_VARIANTS + ",scbf-conformal@learned",
                        calibration_learned_on="path_planning", epsilons="0.05,0.1,0.2,0.3",
                        calibration_episodes=100, learning_seeds="1-5"),
}
DEFAULTS = dict(scenarios="paper", controllers="all", episodes=50, seed=0, learning_seeds="1-5", rl_steps=None,
                episode_steps=None, calibration=False, calibration_only=False, calibration_controllers=None,
                calibration_learned_on=None,
                epsilons=",".join(f"{e:g}" for e in EPSILONS), calibration_episodes=100, fit_episodes=FIT_EPISODES,
                fit_rounds=None, fit_method=METHODS[0], fit_bound=BOUNDS[0], document=None)


# the first heading of a preset's own document (Plan.document)
DOCUMENT_TITLES = {"heldout": "The learner on the held-out suite (scenarios/heldout/)"}


def default_out(preset: str | None) -> Path:
    """Where a run writes without ``--out``: ``runs/benchmark``, or ``runs/benchmark-PRESET`` for a
    preset (a folder holds the cells of one plan, and the presets' plans differ)."""
    return Path("runs") / ("benchmark" if preset is None else f"benchmark-{preset}")


@reports_os_errors("python -m scbf_mujoco.benchmark",
                   resume="the same command resumes from them")
def main(argv: Sequence[str] | None = None) -> int:
    import shlex

    from .episodes.runner import BACKENDS, usable_cores

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.benchmark", description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=tuple(PRESETS),
                        help="full (the docs' leaderboard), quick (the same tables, small), heldout (the learner "
                        "from scratch on the held-out suite scenarios/heldout/), calibration (the README's study of "
                        "eps)")
    parser.add_argument("--scenarios", help="comma list of scenario names, tags (paper, layouts), .toml files, "
                        "suite folders (heldout, or a folder of yours), or all (default: paper)")
    parser.add_argument("--controllers", help=f"comma list of {', '.join(controller_names())}, NAME@learned, "
                        "module:function, or all (default: all)")
    parser.add_argument("--episodes", type=int, help="held-out episodes per cell (default 50)")
    parser.add_argument("--episode-steps", type=int, help="shorten every episode (default: the scenarios')")
    parser.add_argument("--seed", type=int, help="evaluation seed (default 0)")
    parser.add_argument("--out", help="output folder (default runs/benchmark, with a preset "
                        "runs/benchmark-PRESET: presets differ in what a cell is, and one folder holds one plan)")
    parser.add_argument("--workers", type=int, default=usable_cores(), help="episodes in parallel (default: cores)")
    parser.add_argument("--backend", choices=BACKENDS, help="where the grid's episodes run (default: process with "
                        "more than one worker)")
    parser.add_argument("--learned", action="append", default=[], metavar="SCENARIO=DIR",
                        help="scbf-learned: a `run --seeds` folder of that scenario (default: learn now)")
    parser.add_argument("--learning-seeds", help="learning seeds of the learned rows (default 1-5)")
    parser.add_argument("--rl-steps", type=int, help="RL steps of the learned rows (default: the scenarios')")
    parser.add_argument("--calibration", action="store_true", default=None,
                        help="also calibrate epsilon (calibration.py)")
    parser.add_argument("--calibration-only", action="store_true", default=None,
                        help="the calibration study alone (no grid)")
    parser.add_argument("--calibration-controllers",
                        help="the chance-constrained controllers to calibrate (default: those of --controllers)")
    parser.add_argument("--calibration-learned-on", metavar="SCENARIOS",
                        help="the scenarios on which the study has its learned rows (NAME@learned; default: all)")
    parser.add_argument("--epsilons", help="eps of the calibration study (comma list)")
    parser.add_argument("--calibration-episodes", type=int, help="episodes per calibration cell (default 100)")
    parser.add_argument("--fit-episodes", type=int,
                        help=f"episodes per round of a conformal fit (default {FIT_EPISODES})")
    parser.add_argument("--fit-rounds", type=int, help=f"rounds of a conformal fit (default {ROUNDS}; of a curve "
                        f"fit, {CURVE_ROUNDS_PER_EPS} per eps)")
    parser.add_argument("--fit-method", choices=[m for m in METHODS if m != "quantile"],
                        help=f"model of a conformal fit's rounds (default {METHODS[0]}; calibration.py)")
    parser.add_argument("--fit-bound", choices=BOUNDS,
                        help=f"a conformal fit's bound: pairs independent or clustered by episode "
                             f"(default {BOUNDS[0]})")
    parser.add_argument("--docs", metavar="DIR", help="also write the leaderboard to DIR/leaderboard.md, "
                        "its figures to DIR/leaderboard/ (the calibration study alone: DIR/calibration.md and "
                        "DIR/calibration/; --preset heldout: DIR/heldout.md and DIR/heldout/)")
    parser.add_argument("--readme", metavar="FILE", help="also replace FILE's generated blocks, 'headline' (the "
                        "leaderboard) and 'calibration' (the study): '<!-- begin generated: NAME -->' ... "
                        "'<!-- end generated: NAME -->'")
    parser.add_argument("-q", "--quiet", action="store_true")
    a = parser.parse_args(argv)
    given = {k: v for k, v in vars(a).items() if k in DEFAULTS and v is not None}
    opt = {**DEFAULTS, **PRESETS.get(a.preset or "", {}), **given}
    from .learning.multiseed import parse_seeds

    try:
        scenario_names = scenario_sources(opt["scenarios"])
        controllers = parse_names(opt["controllers"], controller_names(), "controller")
        calibrated = (parse_names(opt["calibration_controllers"], controller_names(), "controller")
                      if opt["calibration_controllers"] else controllers)
        learning_seeds = parse_seeds(opt["learning_seeds"])
        learned_on = None
        if opt["calibration_learned_on"]:
            learned_on = tuple(n.strip() for n in opt["calibration_learned_on"].split(",") if n.strip())
        epsilons = [float(e) for e in opt["epsilons"].split(",") if e.strip()]
        if not epsilons or not all(0 < e < 1 for e in epsilons):
            raise ValueError(f"--epsilons must be numbers in (0, 1), got {opt['epsilons']!r}")
        learned_dirs = {}
        for item in a.learned:
            name, sep, folder = item.partition("=")
            if not sep or not Path(folder).is_dir():
                raise ValueError(f"--learned {item!r}: give SCENARIO=DIR with an existing folder")
            learned_dirs[name] = Path(folder)
    except ValueError as err:
        parser.error(str(err))
    if opt["fit_rounds"] is None:
        opt["fit_rounds"] = CURVE_ROUNDS_PER_EPS * len(epsilons) if opt["fit_method"] == "curve" else ROUNDS
    if min(opt["episodes"], a.workers, opt["calibration_episodes"], opt["fit_episodes"], opt["fit_rounds"]) < 1:
        parser.error("--episodes, --workers, --calibration-episodes, --fit-episodes and --fit-rounds must be >= 1")
    if a.readme and opt["document"] is not None:
        parser.error(f"--readme: the README's generated blocks are the leaderboard and the calibration study; "
                     f"--preset {a.preset} writes its own document (--docs DIR: DIR/{opt['document']}.md)")
    for key in ("rl_steps", "episode_steps"):
        if opt[key] is not None and opt[key] < 1:
            parser.error(f"--{key.replace('_', '-')} must be >= 1")
    calibration = Calibration(tuple(epsilons), opt["calibration_episodes"], opt["fit_episodes"], opt["fit_rounds"],
                              opt["fit_method"], opt["fit_bound"]) \
        if opt["calibration"] or opt["calibration_only"] else None
    plan = Plan(scenarios=tuple(scenario_names), controllers=() if opt["calibration_only"] else tuple(controllers),
                out=Path(a.out) if a.out else default_out(a.preset), episodes=opt["episodes"], seed=opt["seed"],
                workers=a.workers, backend=a.backend,
                learning_seeds=tuple(learning_seeds), learned_dirs=tuple(sorted(learned_dirs.items())),
                calibration=calibration, calibration_controllers=tuple(calibrated),
                calibration_learned_on=learned_on, rl_steps=opt["rl_steps"],
                episode_steps=opt["episode_steps"],
                command=" ".join(["python -m scbf_mujoco.benchmark", *map(shlex.quote, argv)]),
                docs=Path(a.docs) if a.docs else None, readme=Path(a.readme) if a.readme else None,
                document=opt["document"])
    from .learning.calibration import FitMismatchError

    try:
        return run(plan, quiet=a.quiet)
    except FitMismatchError as err:
        print(f"python -m scbf_mujoco.benchmark: {err}", file=sys.stderr)
        return 2


@dataclass(frozen=True)
class Calibration:
    """What the calibration study of a benchmark covers (:mod:`scbf_mujoco.calibration`)."""

    epsilons: tuple[float, ...] = EPSILONS
    episodes: int = 100
    fit_episodes: int = FIT_EPISODES
    fit_rounds: int = ROUNDS
    fit_method: str = METHODS[0]
    fit_bound: str = BOUNDS[0]


@dataclass(frozen=True)
class Plan:
    """What a benchmark run covers: the grid (scenarios x controllers, ``episodes`` held-out
    episodes of evaluation seed ``seed`` per cell, ``episode_steps`` shortening them), where it
    writes, how it runs the episodes, where learned rows take theta from (``learned_dirs``:
    scenario -> a ``run --seeds`` folder; otherwise the protocol learns from ``learning_seeds``,
    ``rl_steps`` each, default the scenario's), the calibration study, the command line that
    made it (for the report) and where else the report goes (``docs``, ``readme``; ``document``
    names the report in ``docs``, default ``leaderboard`` for a grid, ``calibration`` for the study
    alone: a preset whose tables are not the leaderboard has a name of its own)."""

    scenarios: tuple[str, ...]
    controllers: tuple[str, ...]
    out: Path
    episodes: int = 100
    seed: int = 0
    workers: int = 1
    backend: str | None = None
    learning_seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    learned_dirs: tuple[tuple[str, Path], ...] = ()
    calibration: Calibration | None = None
    calibration_controllers: tuple[str, ...] = ()
    calibration_learned_on: tuple[str, ...] | None = None
    rl_steps: int | None = None
    episode_steps: int | None = None
    command: str = "python -m scbf_mujoco.benchmark"
    docs: Path | None = None
    readme: Path | None = None
    document: str | None = None

    def cell_identity(self) -> dict:
        """What every cell of ``out`` depends on besides its scenario and controller: a rerun into
        the same ``out`` must agree on it, or its cells would mix two plans."""
        cal = self.calibration
        return {"episodes": self.episodes, "seed": self.seed, "episode_steps": self.episode_steps,
                "rl_steps": self.rl_steps, "learning_seeds": list(self.learning_seeds),
                "learned_dirs": {k: str(v) for k, v in self.learned_dirs},
                "calibration_episodes": None if cal is None else cal.episodes,
                "fit_episodes": None if cal is None else cal.fit_episodes,
                "fit_rounds": None if cal is None else cal.fit_rounds,
                "fit": None if cal is None else f"{cal.fit_method}/{cal.fit_bound}"}


def _check_identity(out: Path, plan: Plan) -> None:
    """``out/plan.json``: the plan's cell identity, written by the first run into ``out``; a later
    run with another refuses to mix its cells in (a calibration-only run, which has no grid,
    may add a calibration to a grid's folder, and vice versa)."""
    from .problem.files import write_json

    path = out / "plan.json"
    mine = plan.cell_identity()
    if path.is_file():
        theirs = json.loads(path.read_text())
        if theirs.get("fit_rounds") is not None:            # written before fits had a method to choose
            theirs.setdefault("fit", "/".join(LEGACY_FIT))
        differ = [k for k in mine if k in theirs and mine[k] != theirs[k] and mine[k] is not None
                  and theirs[k] is not None]
        if differ:
            raise SystemExit(f"python -m scbf_mujoco.benchmark: {out} holds a benchmark of another plan ("
                             + ", ".join(f"{k} {theirs[k]} there, {mine[k]} here" for k in differ)
                             + "); give another --out")
        mine = {k: theirs.get(k) if mine[k] is None else mine[k] for k in mine}
        if mine == theirs:
            return
    write_json(path, mine)


def _check_scenarios(out: Path, scenarios: dict) -> None:
    """``out/scenarios/<name>.toml``: each scenario as the first run into ``out`` read it. Cells,
    learned seeds and conformal fits are found by the scenario's name, so a later run whose
    scenario of that name has changed (an edited file) would mix results of the old one into the
    new table: it is refused, naming the keys that differ. A folder written before this record
    existed gets it from its next run."""
    from .problem.files import write_atomic
    from .problem.scenario import describe_differences, differences, load, to_toml

    for name, sc in scenarios.items():
        path = out / "scenarios" / f"{name}.toml"
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(path, to_toml(sc))
        elif found := differences(load(path), sc):
            raise SystemExit(f"python -m scbf_mujoco.benchmark: {out} holds results of another version of scenario "
                             f"{name!r} ({describe_differences(found)}; its file: {path}); give another --out")


def _pending(plan: Plan, scenarios: dict) -> int:
    """How many cells (grid cells, calibration cells) are not on disk yet."""
    from .learning.calibration import cell_file

    out = plan.out
    n = sum(not cell_path(out, s, c).is_file() for s in scenarios for c in plan.controllers)
    if plan.calibration is not None:
        n += sum(not cell_file(out, s, c, eps).is_file()
                 for s, c, eps in _calibration_cells(plan, scenarios))
    return n


# An RL step of ``episodes_per_step`` episodes costs about this many times their plain closed loops
# (the exploration batch with its sensitivities, the line search's batches, the critic): 2.3-7.9,
# median 3.6, over the full preset's 30 learned seeds (a seed's learning core-seconds per episode of
# its RL steps against its scenario's scbf-cantelli cell per episode, 2026-12-25).
LEARNING_STEP_COST = 4


@dataclass(frozen=True)
class _Part:
    """A piece of a plan's work: ``work`` closed-loop episodes of ``kind`` (learning, fits, grid,
    calibration), on disk or not; once it is, ``record`` holds its wall time under ``wall_key``, a
    ``share`` of the run's cores busy for it (a learned seed: its processes of the workers)."""
    kind: str
    work: float
    done: bool
    record: Path | None = None
    wall_key: str = "wall_s"
    share: float = 1.0


def _parts(plan: Plan, scenarios: dict) -> list[_Part]:
    """Every piece of the plan's work, each counted once: the cells' episodes, the learning of each
    learned seed (:data:`LEARNING_STEP_COST`) and the rounds of each conformal fit (a fit stopped
    midway: the rounds it played, done, and those it has not)."""
    from .learning.calibration import cell_file, curve_path, fit_path, rounds_path
    from .learning.multiseed import episode_workers

    out, cal = plan.out, plan.calibration
    parts: list[_Part] = []
    fits: set = set()
    learned: set = set()

    def fit(sc, eps: float) -> None:
        method = cal.fit_method if cal is not None else METHODS[0]
        episodes = cal.fit_episodes if cal is not None else FIT_EPISODES
        if method == "curve":
            key, path = (sc.name, "curve"), curve_path(out, sc.name)
            rounds = cal.fit_rounds or CURVE_ROUNDS_PER_EPS * len(cal.epsilons)
        else:
            key, path = (sc.name, eps), fit_path(out, sc.name, eps)
            rounds = cal.fit_rounds if cal is not None and cal.fit_rounds else ROUNDS
        if key in fits:
            return
        fits.add(key)
        played = 0
        if not path.is_file() and rounds_path(path).is_file():
            try:
                played = min(len(json.loads(rounds_path(path).read_text())["rounds"]), rounds)
            except (OSError, ValueError, KeyError, TypeError):
                played = 0
        parts.append(_Part("fits", played * episodes, True))
        parts.append(_Part("fits", (rounds - played) * episodes, path.is_file(), path))

    def learning(sc, base: str) -> None:
        if (sc.name, base) in learned:
            return
        learned.add((sc.name, base))
        given = dict(plan.learned_dirs).get(sc.name)          # learned elsewhere: not this run's time
        folder = learned_folder(out, sc.name, base, given)
        steps = plan.rl_steps or sc.learning.rl_steps
        seeds = list(plan.learning_seeds)
        for s, processes in zip(seeds, episode_workers(len(seeds), plan.workers)):
            parts.append(_Part("learning", steps * sc.learning.episodes_per_step * LEARNING_STEP_COST,
                               (folder / f"seed-{s}" / "theta.json").is_file(),
                               None if given else folder / f"seed-{s}" / "metrics.json", "learning_wall_s",
                               processes / max(plan.workers, 1)))

    def cells(kind: str, path: Path, base: str, is_learned: bool, episodes: int, sc) -> None:
        if is_learned:
            learning(sc, base)
            for s in plan.learning_seeds:
                seed_path = path.with_name(f"{path.stem}-seed-{s}.json")
                parts.append(_Part(kind, episodes, path.is_file() or seed_path.is_file(), seed_path))
        else:
            parts.append(_Part(kind, episodes, path.is_file(), path))

    for name, sc in scenarios.items():
        for controller in plan.controllers:
            base, is_learned = row_controller(controller)
            if base == "scbf-conformal":
                fit(sc, float(sc.epsilon))
            cells("grid", cell_path(out, name, controller), base, is_learned, plan.episodes, sc)
    if cal is not None:
        for name, controller, eps in _calibration_cells(plan, scenarios):
            sc = scenarios[name]
            base, is_learned = row_controller(controller)
            if base == "scbf-conformal":
                fit(sc, eps)
            cells("calibration", cell_file(out, name, controller, eps), base, is_learned, cal.episodes, sc)
    return parts


def _work_left(plan: Plan, scenarios: dict) -> tuple[float, float]:
    """(all, left): the plan's work in closed-loop episodes (:func:`_parts`), and what of it is not
    on disk yet. An estimate for the time left, which the cells' counts alone cannot give: a cell
    with a fit or a learning protocol behind it costs tens of times a plain one."""
    parts = _parts(plan, scenarios)
    return sum(p.work for p in parts), sum(p.work for p in parts if not p.done)


def _recorded_wall(plan: Plan, scenarios: dict) -> dict[str, float]:
    """The wall seconds of the run's cores that the parts on disk record, by kind (learning, fits,
    grid, calibration), whichever invocation made them: what a run resumed over several invocations
    cost, where no single clock saw it. A learned seed counts at its share of the cores (the
    protocol learns seeds side by side); a fit resumed from recorded rounds records only the rounds
    of its last invocation."""
    wall: dict[str, float] = {}
    for part in _parts(plan, scenarios):
        if not part.done or part.record is None:
            continue
        try:
            seconds = float(json.loads(part.record.read_text())[part.wall_key])
        except (OSError, ValueError, KeyError, TypeError):      # a part made before its time was recorded
            continue
        wall[part.kind] = wall.get(part.kind, 0.0) + seconds * part.share
    return wall


def _calibrated(plan: Plan, scenario: str | None = None) -> list[str]:
    """The rows of the calibration study (on ``scenario``: its learned rows only where
    ``plan.calibration_learned_on`` admits it)."""
    from .controllers import entry

    return [c for c in (plan.calibration_controllers or plan.controllers)
            if entry(row_controller(c)[0]).chance_constrained
            and not (scenario is not None and row_controller(c)[1] and plan.calibration_learned_on is not None
                     and scenario not in plan.calibration_learned_on)]


def _calibration_cells(plan: Plan, scenarios: dict) -> list[tuple[str, str, float]]:
    """Every (scenario, row, eps) of the calibration study: a learned row at its scenario's eps only."""
    from .learning.calibration import cell_epsilons

    return [(s, c, eps) for s, sc in scenarios.items() for c in _calibrated(plan, s)
            for eps in cell_epsilons(sc, row_controller(c)[1], plan.calibration.epsilons)]


def run(plan: Plan, quiet: bool = False) -> int:
    """Every cell of the plan (each written as it ends, so a rerun resumes), then the report."""
    from tqdm.auto import tqdm

    from .episodes.runner import usable_cores
    from .episodes.seeds import evaluation_seeds
    from .problem.files import write_atomic, write_json
    from .problem.scenario import load
    from .problem.versions import code_version, software_versions

    bar = None

    def count_work_on_disk() -> None:
        bar.n = round(work - _work_left(plan, scenarios)[1])

    def log(message: str) -> None:
        if not quiet:
            tqdm.write(message, file=sys.stderr)
        if bar is not None:             # a fit's round or a learned seed may have just been written
            count_work_on_disk()
            bar.refresh()

    controller_names = list(plan.controllers)
    out, workers, backend, calibration = plan.out, plan.workers, plan.backend, plan.calibration
    learning_seeds, learned_dirs = list(plan.learning_seeds), dict(plan.learned_dirs)
    episodes, seed = plan.episodes, plan.seed
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    _check_identity(out, plan)
    seeds = evaluation_seeds(seed, episodes)
    loaded = [load(source) for source in plan.scenarios]          # names or files: keyed by their names
    scenario_names = [sc.name for sc in loaded]
    if len(set(scenario_names)) < len(scenario_names):
        raise SystemExit(f"python -m scbf_mujoco.benchmark: two scenarios share a name ({', '.join(scenario_names)})")
    scenarios = dict(zip(scenario_names, loaded))
    unknown = sorted(set(plan.calibration_learned_on or ()) - set(scenario_names))
    if unknown:
        raise SystemExit(f"python -m scbf_mujoco.benchmark: --calibration-learned-on {', '.join(unknown)}: not among "
                         f"the scenarios ({', '.join(scenario_names)})")
    if plan.episode_steps is not None:
        scenarios = {name: sc.replace(episode_steps=plan.episode_steps) for name, sc in scenarios.items()}
    _check_scenarios(out, scenarios)
    version = code_version()
    pending = _pending(plan, scenarios)
    if pending == 0 and (out / "benchmark.json").is_file():
        report = json.loads((out / "benchmark.json").read_text())
        if report.get("plan") == _plan_record(plan):
            log(f"nothing to do: every cell of this plan is in {out} (delete a cell's file to run it again)")
            report.setdefault("recorded_wall_s", _recorded_wall(plan, scenarios))   # a report of before it was kept
            _publish(plan, report, scenarios)
            print(out)
            return 0
    total_cells = len(scenario_names) * len(controller_names) + (
        len(_calibration_cells(plan, scenarios)) if calibration else 0)
    log(f"{pending} of {total_cells} cells to run (the rest are in {out})")
    grid = [(s, c) for s in scenario_names for c in controller_names]
    results: dict = {s: {} for s in scenario_names}
    def controller_options(base: str, sc) -> dict:
        """What building ``base`` on ``sc`` needs besides the scenario: a conformal controller's
        beta, fitted at the scenario's eps (cached under ``out``)."""
        if base != "scbf-conformal":
            return {}
        from .learning.calibration import cached_fit

        return {"beta": cached_fit(out, sc, sc.epsilon, calibration.fit_episodes if calibration else FIT_EPISODES,
                                   workers, log, calibration.fit_rounds if calibration else ROUNDS,
                                   calibration.fit_method if calibration else METHODS[0],
                                   calibration.fit_bound if calibration else BOUNDS[0])["beta"]}

    # one bar for the whole run, in closed-loop episodes (_work_left: a cell with a fit or a learning
    # protocol behind it weighs what they cost); the work found on disk is its start, so the time
    # left is estimated from the work of this invocation alone
    work, work_left = _work_left(plan, scenarios)
    bar = tqdm(total=round(work), initial=round(work - work_left), desc="benchmark", unit=" episodes",
               disable=quiet, smoothing=0.0, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} episodes "
               "[{elapsed}<{remaining}{postfix}]")
    cells_done = total_cells - pending

    def advance(what: str = "") -> None:
        nonlocal cells_done
        cells_done += 1
        count_work_on_disk()
        bar.set_postfix_str(f"{cells_done}/{total_cells} cells" + (f", {what}" if what else ""))   # refreshes

    bar.set_postfix_str(f"{cells_done}/{total_cells} cells")
    try:
        for scenario_name, controller in grid:
            sc = scenarios[scenario_name]
            path = cell_path(out, scenario_name, controller)
            if path.is_file():
                results[scenario_name][controller] = json.loads(path.read_text())
                continue
            bar.set_postfix_str(f"{cells_done}/{total_cells} cells, {scenario_name} / {controller}")
            path.parent.mkdir(parents=True, exist_ok=True)
            base, learned = row_controller(controller)
            options = controller_options(base, sc)
            if learned:
                thetas = learned_thetas(sc, base, learned_dirs.get(scenario_name), learning_seeds, out, workers, log,
                                        options, plan.rl_steps)
                rows = []
                for s, theta in thetas.items():
                    seed_path = path.with_name(f"{controller}-seed-{s}.json")
                    if seed_path.is_file():
                        row = json.loads(seed_path.read_text())
                    else:
                        row = run_cell(sc, controller, seeds, workers, theta, backend, **options)
                        row["learning_seed"] = s
                        row["code_version"] = version
                        write_json(seed_path, row)
                    rows.append(row)
                row = over_seeds(rows)
                row["code_version"] = version
            else:
                row = run_cell(sc, controller, seeds, workers, backend=backend, **options)
                row["code_version"] = version
            write_json(path, row)
            results[scenario_name][controller] = row
            log(f"{scenario_name} / {controller}: failure {100 * row['failure_rate']:.0f}%, "
                f"solve median {row['solve_ms_median']:.2f} ms, {row.get('wall_s', 0):.0f} s")
            advance()
        report: dict = {"scenarios": scenario_names, "controllers": controller_names, "episodes": episodes,
                        "evaluation_seeds": [seeds[0], seeds[-1]], "learning_seeds": learning_seeds,
                        "goal_tasks": {n: sc.task.kind == "goal" for n, sc in scenarios.items()},
                        "cells": results}
        if calibration is not None:
            from .learning.calibration import study

            chance = _calibrated(plan)
            if not chance:
                raise SystemExit("--calibration: none of the controllers promises the chance constraint (12)")
            def learned_source(sc, row: str):
                """A learned row's controller and theta per learning seed, learned now where needed."""
                base, learned = row_controller(row)
                if not learned:
                    return None
                return base, learned_thetas(sc, base, learned_dirs.get(sc.name), learning_seeds, out, workers, log,
                                            controller_options(base, sc), plan.rl_steps)

            report["calibration"] = [
                row for n in scenario_names
                for row in study(out, [scenarios[n]], _calibrated(plan, n), calibration.epsilons,
                                 calibration.episodes, seed, workers, calibration.fit_episodes, log,
                                 on_cell=lambda: advance("calibration"), code_version=version,
                                 fit_rounds=calibration.fit_rounds, fit_method=calibration.fit_method,
                                 fit_bound=calibration.fit_bound, learned=learned_source)]
    finally:
        bar.close()
    report.update(plan=_plan_record(plan), command=plan.command, code_version=version,
                  cell_code_versions=_cell_versions(report), computed_cells=pending, total_cells=total_cells,
                  cores=usable_cores(), wall_s=time.perf_counter() - started,
                  recorded_wall_s=_recorded_wall(plan, scenarios), versions=software_versions())
    (out / "figures").mkdir(exist_ok=True)
    _figures(out / "figures", report, scenarios)
    write_json(out / "benchmark.json", report)
    markdown = _document(report, scenarios, "figures/", _fits_used(out, report.get("calibration", [])),
                         plan.document)
    write_atomic(out / "benchmark.md", markdown)
    _publish(plan, report, scenarios)
    if not quiet:
        print(markdown, file=sys.stderr)
    print(out)
    return 0


def _plan_record(plan: Plan) -> dict:
    """The plan as benchmark.json records it (what a rerun is compared with)."""
    cal = plan.calibration
    return {"scenarios": list(plan.scenarios), "controllers": list(plan.controllers), **plan.cell_identity(),
            "calibration": None if cal is None else {
                "epsilons": list(cal.epsilons), "controllers": list(plan.calibration_controllers),
                **({} if plan.calibration_learned_on is None else
                   {"learned_on": list(plan.calibration_learned_on)})}}


def _cell_versions(report: dict) -> dict[str, int]:
    """How many cells each code version made (one key when the whole report is of one version)."""
    versions: dict[str, int] = {}
    rows = [r for cells in report["cells"].values() for r in cells.values()] + report.get("calibration", [])
    for row in rows:
        v = row.get("code_version", "unknown")
        versions[v] = versions.get(v, 0) + 1
    return versions


def _figures(folder: Path, report: dict, scenarios: dict) -> None:
    from .reporting.calibration import calibration_figure
    from .reporting.leaderboard import pareto_figure

    folder.mkdir(parents=True, exist_ok=True)
    if any(report["cells"].values()):
        pareto_figure(folder / "pareto.png", report["cells"], scenarios)
    if report.get("calibration"):
        calibration_figure(folder / "calibration.png", report["calibration"])


def _document(report: dict, scenarios: dict, figures: str, fits: list[dict] | None = None,
              document_name: str | None = None) -> str:
    from .reporting.calibration import calibration_table, fits_table
    from .reporting.leaderboard import document

    calibration = calibration_table(report["calibration"]) if report.get("calibration") else ""
    if calibration and fits:
        calibration += "\n" + fits_table(fits)
    text = document(report, scenarios, calibration, DOCUMENT_TITLES.get(document_name or ""))
    return text.replace("](figures/", f"]({figures}")


def _fits_used(out: Path, rows: list[dict]) -> list[dict]:
    """The conformal fits behind the calibration rows (those whose files are in ``out``)."""
    from .learning.calibration import curve_path, fit_path

    keys = {(r["scenario"], float(r["eps"])) for r in rows if r["controller"].startswith("scbf-conformal")}
    curves = [curve_path(out, s) for s in sorted({s for s, _ in keys})]
    paths = curves + [fit_path(out, s, e) for s, e in sorted(keys)]
    return [json.loads(p.read_text()) for p in paths if p.is_file()]


def _publish(plan: Plan, report: dict, scenarios: dict) -> None:
    """The report into ``plan.docs`` (a grid: ``leaderboard.md`` and ``leaderboard/``; the
    calibration study alone: ``calibration.md`` and ``calibration/``; a plan with a ``document`` of
    its own, e.g. ``heldout``: ``heldout.md`` and ``heldout/``) and into ``plan.readme``
    (its block ``headline`` for a grid, ``calibration`` for the study alone: the promise table)."""
    from .problem.files import write_atomic
    from .reporting.calibration import promise_table
    from .reporting.leaderboard import headline_table, replace_block

    grid = any(report["cells"].values())
    if plan.docs is not None:
        name = plan.document or ("leaderboard" if grid else "calibration")
        _figures(plan.docs / name, report, scenarios)
        write_atomic(plan.docs / f"{name}.md", _document(report, scenarios, f"{name}/",
                                                         _fits_used(plan.out, report.get("calibration", [])),
                                                         plan.document))
    if plan.readme is not None:
        text = plan.readme.read_text(encoding="utf-8")
        # a grid's calibration goes to its leaderboard document only: the README's calibration
        # block is the study's own command (--preset calibration)
        blocks = [("headline", headline_table(report))] if grid else (
            [("calibration", promise_table(report["calibration"]))] if report.get("calibration") else [])
        try:
            for block, content in blocks:
                text = replace_block(text, block, content)
        except ValueError as err:
            raise SystemExit(f"python -m scbf_mujoco.benchmark: --readme {plan.readme}: {err}") from None
        write_atomic(plan.readme, text)


if __name__ == "__main__":
    raise SystemExit(main())
