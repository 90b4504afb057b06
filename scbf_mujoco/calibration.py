"""``python -m scbf_mujoco.calibration``: fit the conformal back-off of a scenario.

    python -m scbf_mujoco.calibration fit SCENARIO --eps E [--episodes K] [--rounds R] [--out FILE]

writes the fit (name it in the scenario as ``[controller] calibration = "FILE"``). Every round is
recorded beside it as it ends (``FILE`` with ``.rounds.json``): a fit stopped midway and run
again with the same arguments plays only the rounds it has not. The method is
in :mod:`scbf_mujoco.learning.calibration`; the study over controllers, scenarios and eps is
``python -m scbf_mujoco.benchmark --calibration``.
"""


from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .learning.calibration import BOUNDS, FIT_EPISODES, METHODS, ROUNDS, fit, rounds_path
from .problem.files import reports_os_errors


@reports_os_errors("python -m scbf_mujoco.calibration")
def main(argv: Sequence[str] | None = None) -> int:
    from .episodes.runner import usable_cores
    from .problem.files import write_json
    from .problem.scenario import ScenarioError, load
    from .problem.versions import software_versions

    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.calibration", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="fit the conformal back-off of a scenario at an eps")
    f.add_argument("scenario", help="a shipped scenario's name or a .toml path")
    f.add_argument("--eps", type=float, help="the probability level (default: the scenario's)")
    f.add_argument("--episodes", type=int, default=FIT_EPISODES, help=f"episodes per round (default {FIT_EPISODES})")
    f.add_argument("--rounds", type=int, default=ROUNDS, help=f"fits under the fitted controller (default {ROUNDS})")
    f.add_argument("--seed", type=int, default=0, help="seed of the calibration episodes (default 0)")
    f.add_argument("--method", choices=METHODS, default=METHODS[0],
                   help="monotone: the root of the measured violation frequency under a model that only "
                        "assumes it falls with beta (default); frequency: the same under a logistic model; "
                        "quantile: the split-conformal fixed point")
    f.add_argument("--bound", choices=BOUNDS, default=BOUNDS[0],
                   help="the monotone or frequency fit's bound: clustered by episode (default), or pairs "
                        "independent")
    f.add_argument("--workers", type=int, default=usable_cores(), help="episodes in parallel (default: cores)")
    f.add_argument("--out", help="the fit's file (default calibration-<scenario>-eps-<eps>.json)")
    a = parser.parse_args(argv)
    try:
        sc = load(a.scenario)
    except ScenarioError as err:
        parser.error(str(err))
    eps = sc.epsilon if a.eps is None else a.eps
    if not 0 < eps < 1:
        parser.error(f"--eps must be in (0, 1), got {eps:g}")
    if not 0 < a.episodes <= 1000 or a.rounds < 1 or a.workers < 1:
        parser.error("--episodes must be in 1..1000, --rounds and --workers >= 1")
    out = Path(a.out or f"calibration-{sc.name}-eps-{eps:g}.json")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        record = fit(sc, eps, a.episodes, a.rounds, a.seed, a.workers, log=lambda m: print(m, file=sys.stderr),
                     method=a.method, progress=rounds_path(out), bound=a.bound)
    except ValueError as err:
        print(f"python -m scbf_mujoco.calibration: {err}", file=sys.stderr)
        return 2
    write_json(out, {**record, "versions": software_versions()})
    rounds_path(out).unlink(missing_ok=True)
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
