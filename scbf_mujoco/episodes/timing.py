"""The fields that may differ between two runs of the same command: timings, by name.

With the "iterations" budget (``[controller] budget``, the default) every solve does the same
work on any machine, so two runs of a command with the same seeds give the same numbers in
every file they write, except the fields named here, which measure time on the clock (and two
that describe the invocation, not its numbers: the command line, and how many of a benchmark's
cells it ran, fewer when it resumed; and the solver processes forked, which a resumed run's new
workers fork anew). The
CPU-time net that ends a looping solver is the one thing left that could make two runs
differ; it is counted (``solver_health.net_cuts``), not hidden.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

TIMING_FIELDS = frozenset({
    "solve_ms_median", "solve_ms_p95", "solve_ms_p99", "solve_ms_max", "solve_ms_mean",   # per control step
    "wall_s",              # a command's, a cell's or a fit's wall time
    "learning_wall_s",     # a learning seed's wall time (the multi-seed protocol)
    "recorded_wall_s",     # benchmark.json: the wall times its parts record, by part
    "deadline_misses",     # steps past their deadline on the wall clock
    "solve_ms",            # a soak record's per-step solve times
    "misses",              # a soak record's late steps: [step, started, solve_ms]
    "stalls",              # a soak's machine stalls and the late steps they explain (episodes/stalls.py)
    # not timings, but of the invocation rather than of the numbers (benchmark.json):
    "command",             # the command line as typed (its --out differs between two runs compared)
    "computed_cells",      # how many cells this invocation ran (fewer when it resumed)
    # nor of the numbers: the solver processes behind them (a resumed run's new workers fork anew)
    "forked_steps",        # a soak record's steps that forked a solver process
    "spare_steps",         # ... that were served by a spare process
    "spares_forked",       # ... spare processes forked at a step's end
    "solver_processes",    # soak.json: the sums of those three
})


# files that are measurements of the clock as a whole (the soak's machine stalls)
TIMING_FILES = frozenset({"stalls.jsonl"})


def is_timing(key: str) -> bool:
    """Whether a key is a timing field, or its spread over seeds (``<field>_std``)."""
    return key in TIMING_FIELDS or (key.endswith("_std") and key[:-4] in TIMING_FIELDS)


def without_timing(value: Any) -> Any:
    """``value`` (JSON-like: dicts, lists, numbers) with every timing field dropped, at any depth."""
    if isinstance(value, dict):
        return {k: without_timing(v) for k, v in value.items() if not is_timing(k)}
    if isinstance(value, list):
        return [without_timing(v) for v in value]
    return value


def csv_without_timing(text: str) -> list[dict[str, str]]:
    """The rows of a CSV text (``history.csv``) without the columns of TIMING_FIELDS."""
    return [{k: v for k, v in row.items() if not is_timing(k)} for row in csv.DictReader(io.StringIO(text))]


def run_results(folder: str | Path) -> dict[str, Any]:
    """Every file of results a command wrote under ``folder``, timing fields dropped, by path:
    JSON files (not the checkpoint, which records progress), CSV tables, and JSON-lines logs
    (records in the order of their ``index``, which is the order of a run's cases, not of their
    completion); not the files of TIMING_FILES. Two runs of a command gave the same numbers when
    these are equal."""
    folder = Path(folder)
    files: dict[str, Any] = {}
    for path in sorted(folder.rglob("*")):
        name = str(path.relative_to(folder))
        if path.name in TIMING_FILES:
            continue
        if path.suffix == ".json" and path.name != "checkpoint.json":
            files[name] = without_timing(json.loads(path.read_text()))
        elif path.suffix == ".csv":
            files[name] = csv_without_timing(path.read_text())
        elif path.suffix == ".jsonl":
            records = [without_timing(json.loads(line)) for line in path.read_text().splitlines() if line.strip()]
            files[name] = sorted(records, key=lambda r: r.get("index", 0))
    return files
