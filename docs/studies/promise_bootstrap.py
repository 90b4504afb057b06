"""Which interval should judge a calibration cell: Wilson's, the one clustered by episode, or an
episode bootstrap's? The three verdicts of every recorded cell, side by side.

    python docs/studies/promise_bootstrap.py runs/benchmark-calibration [runs/benchmark-full ...]

For each calibration cell on disk (``calibration/SCENARIO/*.json``, not a learned row's per-seed
file) it resamples the cell's episodes with replacement (4,000 draws, seed 0), takes the pooled
violation frequency on active pairs of each draw, and its 2.5-97.5% percentile interval; then it
prints the cells where the verdicts of (12)'s promise (``reporting/calibration.py:
promise_verdict``) by Wilson's interval, by the clustered one (``episodes/metrics.py:
clustered_interval``) and by the bootstrap's are not all the same, and how often each pair of
them agrees. It reads files only. Study of docs/benchmark.md, "The calibration of epsilon".
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from scbf_mujoco.reporting.calibration import promise_verdict

DRAWS = 4000


def bootstrap_interval(active: np.ndarray, violated: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """The percentile interval of the pooled frequency over episodes drawn with replacement."""
    draw = rng.integers(0, len(active), (DRAWS, len(active)))
    pairs, hits = active[draw].sum(axis=1), violated[draw].sum(axis=1)
    lo, hi = np.percentile(hits[pairs > 0] / pairs[pairs > 0], [2.5, 97.5])
    return float(lo), float(hi)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", type=Path, nargs="+", help="benchmark --out folders with a calibration study")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    verdicts = []
    for folder in args.folders:
        for path in sorted(folder.glob("calibration/*/*.json")):
            if path.parent.name == "fits" or "-seed-" in path.name:
                continue
            r = json.loads(path.read_text())
            if not r.get("active_pairs") or "active_pairs_by_episode" not in r:
                continue
            boot = bootstrap_interval(np.array(r["active_pairs_by_episode"]),
                                      np.array(r["violations_active_by_episode"]), rng)
            by = {"Wilson": r["violation_active_ci95"], "clustered": r["violation_active_ci95_episodes"],
                  "bootstrap": boot}
            verdict = {k: promise_verdict(r["eps"], *ci) for k, ci in by.items()}
            verdicts.append(verdict)
            if len(set(verdict.values())) > 1:
                print(f"{folder.name} {r['scenario']} {r['controller']} eps {r['eps']:g}: "
                      f"{100 * r['violation_active']:.1f}% of {r['active_pairs']}; "
                      + "; ".join(f"{k} {100 * ci[0]:.1f}-{100 * ci[1]:.1f}%: {verdict[k]}" for k, ci in by.items()))
    if not verdicts:
        raise SystemExit("no calibration cell with per-episode counts under " + ", ".join(map(str, args.folders)))
    for a, b in (("clustered", "bootstrap"), ("Wilson", "bootstrap"), ("Wilson", "clustered")):
        same = sum(v[a] == v[b] for v in verdicts)
        print(f"{a} and {b} give the same verdict in {same} of {len(verdicts)} cells")


if __name__ == "__main__":
    main()
