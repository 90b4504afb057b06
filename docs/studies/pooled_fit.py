"""Tried, not adopted: per-eps conformal fits whose model also takes the rounds of the scenario's
fits at the smaller eps, judged against the default fits on an evaluation seed no study used.

    python docs/studies/pooled_fit.py crossing runs/pooled-crossing.json 8

(arguments: scenario, the study's record, evaluation seed; the default fits' betas are read from
``runs/benchmark-calibration/calibration/fits/``, the folder of ``--preset calibration``; 24 min on
2 cores for crossing). eps is taken in ascending order. eps 0.05 replays the default fit exactly
(rounds 0-5 of calibration seed 0 from the Gaussian beta), so its beta must equal the default's.
Each later eps plays 6 rounds of its own on fresh calibration rounds (6k .. 6k + 5), its first
beta the pooled monotone model's root for it, and every step from every round so far
(:func:`scbf_mujoco.learning.calibration.monotone_step`, the default fit's model and bound).
Then 100 held-out episodes a cell, at the shared and at the default beta of each eps. Resumable:
every round and cell is written to the record as it ends. Study of docs/benchmark.md, "Why
crossing at 0.2 and 0.3 ends far below".
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from scbf_mujoco.control import cbf
from scbf_mujoco.episodes.seeds import calibration_seeds, evaluation_seeds
from scbf_mujoco.learning import calibration as cal
from scbf_mujoco.problem.files import write_json
from scbf_mujoco.problem.scenario import load

EPS = (0.05, 0.1, 0.2, 0.3)
ROUNDS = 6
EPISODES = 100
WORKERS = 2
DEFAULT_FITS = Path("runs/benchmark-calibration/calibration/fits")


def main() -> None:
    scenario, out = sys.argv[1], Path(sys.argv[2])
    eval_seed = int(sys.argv[3]) if len(sys.argv) > 3 else 8
    state = json.loads(out.read_text()) if out.is_file() else {"rounds": [], "fits": {}, "cells": {}}
    betas, violated, clusters = np.zeros(0), np.zeros(0), np.zeros(0)
    done = {(r["eps"], r["round"]): r for r in state["rounds"]}
    for k, eps in enumerate(EPS):
        sc = load(scenario).replace(epsilon=eps)
        beta = float(cbf.backoff(eps, "gaussian")) if k == 0 else None
        if beta is None:
            beta, *_ = cal.monotone_step(betas, violated, clusters, eps)
            beta = float(np.clip(beta, 0.0, cal.BETA_MAX))
        root = float("nan")
        for j in range(ROUNDS):
            r = ROUNDS * k + j
            if (eps, j) in done:
                rec = done[(eps, j)]
                beta = rec["beta"]
                v = np.array(rec["violated"], float)
                e = np.array(rec["episode"], float)
            else:
                t0 = time.perf_counter()
                pairs = cal.chance_pairs(cal.play(sc, "scbf-conformal", calibration_seeds(0, r, EPISODES), WORKERS,
                                                  beta=beta))
                v = (pairs["realised"][pairs["active"]] < 0).astype(float)
                e = pairs["episode"][pairs["active"]].astype(float)
                rec = {"eps": eps, "round": j, "global_round": r, "beta": beta, "violated": [int(x) for x in v],
                       "episode": [int(x) for x in e], "wall_s": time.perf_counter() - t0}
                state["rounds"].append(rec)
                write_json(out, state)
            betas = np.concatenate([betas, np.full(v.size, beta)])
            violated = np.concatenate([violated, v])
            clusters = np.concatenate([clusters, r * 1000 + e])
            proposal, root, side, _, _ = cal.monotone_step(betas, violated, clusters, eps)
            proposal = float(np.clip(proposal, max(beta / 2, 0.0), min(2 * beta + 0.5, cal.BETA_MAX)))
            print(f"{scenario} eps {eps:g} round {j} (global {r}): beta {beta:.3f}: {int(v.sum())}/{v.size} "
                  f"violated; pooled root {root:.3f} ({side}) -> next {proposal:.3f}", flush=True)
            beta = proposal
        fitted = float(np.clip(root, 0.0, cal.BETA_MAX)) if np.isfinite(root) else beta
        state["fits"][f"{eps:g}"] = fitted
        write_json(out, state)
        print(f"{scenario} eps {eps:g}: shared fit beta {fitted:.3f}", flush=True)
    default = {f"{e:g}": json.loads((DEFAULT_FITS / f"{scenario}-eps-{e:g}.json").read_text())["beta"]
               for e in EPS}
    seeds = evaluation_seeds(eval_seed, EPISODES)
    for eps in EPS:
        for name, beta in (("shared", state["fits"][f"{eps:g}"]), ("default", default[f"{eps:g}"])):
            key = f"{name} {eps:g}"
            if key in state["cells"]:
                continue
            same = [c for c in state["cells"].values() if c["eps"] == eps and abs(c["beta"] - beta) < 1e-12]
            row = dict(same[0]) if same else cal.study_cell(scenario, "scbf-conformal", eps, seeds, WORKERS,
                                                            beta=beta)
            state["cells"][key] = row
            write_json(out, state)
            lo, hi = row["violation_active_ci95"]
            print(f"cell {key}: beta {beta:.3f}: {100 * row['violation_active']:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}%)"
                  f" of {row['active_pairs']}; failures {100 * row['failure_rate']:.0f}%, success "
                  f"{100 * row.get('success_rate', float('nan')):.0f}%", flush=True)


if __name__ == "__main__":
    main()
