"""``python -m scbf_mujoco.calibration``: fit the conformal back-off of a scenario.

    python -m scbf_mujoco.calibration fit SCENARIO --eps E [--episodes K] [--rounds R] [--out FILE]
    python -m scbf_mujoco.calibration curve SCENARIO [--epsilons 0.05,0.1,0.2,0.3] [--rounds R] [--out FILE]

``fit`` fits the beta of one eps; ``curve`` one violation curve of the scenario and the beta of
every eps on it (eps enters the controller only through beta). Name the file in the scenario as
``[controller] calibration = "FILE"``. Every round is recorded beside it as it ends (``FILE``
with ``.rounds.json``): a fit stopped midway and run again with the same arguments plays only
the rounds it has not. The method is
in :mod:`scbf_mujoco.learning.calibration`; the study over controllers, scenarios and eps is
``python -m scbf_mujoco.benchmark --calibration``.
"""


from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .learning.calibration import (
    BOUNDS,
    CURVE_EPSILONS,
    CURVE_ROUNDS_PER_EPS,
    FIT_EPISODES,
    METHODS,
    ROUNDS,
    fit,
    fit_curve,
    rounds_path,
)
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
    f.add_argument("--method", choices=[m for m in METHODS if m != "curve"], default="monotone",
                   help="monotone: the root of the measured violation frequency under a model that only "
                        "assumes it falls with beta (default); frequency: the same under a logistic model; "
                        "quantile: the split-conformal fixed point")
    f.add_argument("--bound", choices=BOUNDS, default=BOUNDS[0],
                   help="the monotone or frequency fit's bound: clustered by episode (default), or pairs "
                        "independent")
    f.add_argument("--workers", type=int, default=usable_cores(), help="episodes in parallel (default: cores)")
    f.add_argument("--out", help="the fit's file (default calibration-<scenario>-eps-<eps>.json)")
    c = sub.add_parser("curve", help="fit one violation curve of a scenario and the beta of every eps on it")
    c.add_argument("scenario", help="a shipped scenario's name or a .toml path")
    c.add_argument("--epsilons", default=",".join(f"{e:g}" for e in CURVE_EPSILONS),
                   help="the eps to fit (comma list; default %(default)s)")
    c.add_argument("--episodes", type=int, default=FIT_EPISODES, help=f"episodes per round (default {FIT_EPISODES})")
    c.add_argument("--rounds", type=int, help=f"rounds in all (default {CURVE_ROUNDS_PER_EPS} per eps)")
    c.add_argument("--seed", type=int, default=0, help="seed of the calibration episodes (default 0)")
    c.add_argument("--bound", choices=BOUNDS, default=BOUNDS[0],
                   help="the curve's bound: clustered by episode (default), or pairs independent")
    c.add_argument("--workers", type=int, default=usable_cores(), help="episodes in parallel (default: cores)")
    c.add_argument("--out", help="the fit's file (default calibration-<scenario>-curve.json)")
    a = parser.parse_args(argv)
    try:
        sc = load(a.scenario)
    except ScenarioError as err:
        parser.error(str(err))
    if a.command == "curve":
        try:
            epsilons = [float(e) for e in a.epsilons.split(",")]
        except ValueError:
            parser.error(f"--epsilons must be a comma list of numbers, got {a.epsilons!r}")
        if not all(0 < e < 1 for e in epsilons):
            parser.error(f"every eps of --epsilons must be in (0, 1), got {a.epsilons}")
    else:
        eps = sc.epsilon if a.eps is None else a.eps
        if not 0 < eps < 1:
            parser.error(f"--eps must be in (0, 1), got {eps:g}")
    if not 0 < a.episodes <= 1000 or (a.rounds is not None and a.rounds < 1) or a.workers < 1:
        parser.error("--episodes must be in 1..1000, --rounds and --workers >= 1")
    if a.command == "curve":
        out = Path(a.out or f"calibration-{sc.name}-curve.json")
    else:
        out = Path(a.out or f"calibration-{sc.name}-eps-{eps:g}.json")
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        if a.command == "curve":
            record = fit_curve(sc, epsilons, a.episodes, a.rounds, a.seed, a.workers, log=log,
                               progress=rounds_path(out), bound=a.bound)
        else:
            record = fit(sc, eps, a.episodes, a.rounds, a.seed, a.workers, log=log, method=a.method,
                         progress=rounds_path(out), bound=a.bound)
    except ValueError as err:
        print(f"python -m scbf_mujoco.calibration: {err}", file=sys.stderr)
        return 2
    write_json(out, {**record, "versions": software_versions()})
    rounds_path(out).unlink(missing_ok=True)
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
