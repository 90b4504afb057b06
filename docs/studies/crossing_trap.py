"""Does crossing's trap go with a longer horizon or a radius margin? ``scbf-conformal`` at one beta on
100 calibration episodes of a round no fit plays (round 40 of calibration seed 0): its active
pairs, the violated ones, and how many needed the plan's slack.

    python docs/studies/crossing_trap.py --beta 1.168
    python docs/studies/crossing_trap.py --beta 1.168 --horizon 30
    python docs/studies/crossing_trap.py --beta 1.168 --radius-margin 0.05

(about 4, 12 and 4 min on one core). Study of docs/benchmark.md, "Why crossing at 0.2 and 0.3
ends far below".
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from scbf_mujoco.controllers import make
from scbf_mujoco.episodes.seeds import calibration_seeds
from scbf_mujoco.learning import calibration
from scbf_mujoco.problem.scenario import load


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--beta", type=float, required=True)
    parser.add_argument("--horizon", type=int, help="the NLP's horizon N (default the scenario's, 20)")
    parser.add_argument("--radius-margin", type=float, default=0.0, help="theta's radius_margin (m)")
    parser.add_argument("--workers", type=int, default=1)
    a = parser.parse_args()
    sc = load("crossing").replace(epsilon=0.3)
    if a.horizon is not None:
        sc = sc.replace(controller=dataclasses.replace(sc.controller, horizon=a.horizon))
    controller = make("scbf-conformal", sc, beta=a.beta)
    theta = controller.theta0.copy()
    theta[list(controller.theta_names).index("radius_margin")] = a.radius_margin
    controller.close()
    episodes = calibration.play(sc, "scbf-conformal", calibration_seeds(0, 40, 100), a.workers, theta, beta=a.beta)
    pairs = calibration.chance_pairs(episodes)
    active, violated, slack = pairs["active"], pairs["realised"] < 0, pairs["slack_used"]
    by_episode = np.bincount(pairs["episode"][active].astype(int), weights=violated[active].astype(float),
                             minlength=len(episodes))
    failures = np.mean([e.metrics["failed"] for e in episodes])
    print(f"beta {a.beta}, horizon {sc.controller.horizon}, radius_margin {a.radius_margin}: "
          f"{int((violated & active).sum())} of {int(active.sum())} active pairs violated; "
          f"with slack {int((active & slack).sum())} ({int((active & slack & violated).sum())} violated); "
          f"met without it {int((active & ~slack & violated).sum())} of {int((active & ~slack).sum())}; "
          f"episodes with a violation {int((by_episode > 0).sum())}, the most in one {int(by_episode.max())}; "
          f"episode failures {100 * failures:.0f}%")


if __name__ == "__main__":
    main()
