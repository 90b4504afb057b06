"""What a benchmark folder cost, part by part, from the wall times its files record.

    python docs/studies/run_cost.py runs/benchmark-full [--workers 2]

A run of ``python -m scbf_mujoco.benchmark`` that was resumed over several invocations has no
single wall time, and its document's header gives only the last invocation's. Every part it
wrote records its own, so this sums them by kind:

- a learned seed: ``learned/*/seed-N/metrics.json``, ``learning_wall_s`` (one process, one core;
  carried over a resume by the checkpoint);
- a grid cell: ``cells/SCENARIO/*.json``, ``wall_s`` (its episodes on ``--workers`` processes); a
  learned row counts its per-seed files, not the row that averages them;
- a conformal fit: ``calibration/fits/*.json``, ``wall_s`` (``--workers`` processes; a fit resumed
  from recorded rounds counts only the rounds played in its last invocation, so this part is a
  lower bound when fits were interrupted);
- a calibration cell: ``calibration/SCENARIO/*.json``, ``wall_s`` (``--workers`` processes).

Core-hours are wall seconds times the processes each part ran on; the wall time of the whole
run on ``--workers`` cores, if its parts kept every core busy, is their sum over the cores. It
reads files only: it runs nothing.
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def parts(folder: Path, workers: int) -> dict[str, list[tuple[str, float]]]:
    """(scenario, core-seconds) of every part of the folder, by kind."""
    found: dict[str, list[tuple[str, float]]] = defaultdict(list)
    for metrics in sorted(folder.glob("learned/*/seed-*/metrics.json")):
        found["learning (a seed)"].append((metrics.parent.parent.name,
                                           json.loads(metrics.read_text())["learning_wall_s"]))
    for cell in sorted(folder.glob("cells/*/*.json")):
        if (cell.parent / f"{cell.stem}-seed-1.json").is_file():     # a learned row's average
            continue
        found["grid cells"].append((cell.parent.name, workers * json.loads(cell.read_text())["wall_s"]))
    for fit in sorted(folder.glob("calibration/fits/*.json")):
        if fit.name.endswith(".rounds.json"):                      # a fit under way: its rounds so far
            continue
        record = json.loads(fit.read_text())
        found["conformal fits"].append((record["scenario"], workers * record["wall_s"]))
    for cell in sorted(folder.glob("calibration/*/*.json")):
        if cell.parent.name == "fits":
            continue
        found["calibration cells"].append((cell.parent.name, workers * json.loads(cell.read_text())["wall_s"]))
    return found


def table(found: dict[str, list[tuple[str, float]]], workers: int) -> str:
    total = sum(s for rows in found.values() for _, s in rows)
    lines = [f"| part | files | core-hours | share | wall on {workers} cores, if packed |",
             "| --- | --- | --- | --- | --- |"]
    for kind, rows in found.items():
        seconds = sum(s for _, s in rows)
        lines.append(f"| {kind} | {len(rows)} | {seconds / 3600:.2f} | {100 * seconds / total:.0f}% | "
                     f"{seconds / workers / 3600:.2f} h |")
    lines.append(f"| all | {sum(map(len, found.values()))} | {total / 3600:.2f} | 100% | "
                 f"{total / workers / 3600:.2f} h |")
    by_scenario: dict[str, float] = defaultdict(float)
    for rows in found.values():
        for scenario, s in rows:
            by_scenario[scenario] += s
    lines += ["", "| scenario | core-hours |", "| --- | --- |"]
    lines += [f"| {name} | {s / 3600:.2f} |" for name, s in sorted(by_scenario.items())]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="a benchmark's --out folder")
    parser.add_argument("--workers", type=int, default=2, help="the --workers it ran with (default 2)")
    args = parser.parse_args()
    if not (args.folder / "plan.json").is_file():
        raise SystemExit(f"{args.folder}: not a benchmark folder (no plan.json)")
    print(table(parts(args.folder, args.workers), args.workers))


if __name__ == "__main__":
    main()
