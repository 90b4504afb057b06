"""The same NLP, solved another way: ``python -m scbf_mujoco.solvercheck``.

``record`` keeps closed-loop states of the scenarios' own controllers in MuJoCo (the one shipped
in ``tests/data/recorded_states.npz``: the two paper scenarios and ``forest_dense``, 1000 states
or more each, moving and at rest); ``check`` solves each of them by the controller and by IPOPT
at tolerance 1e-10 from the same initial guess and reports how far apart the first inputs are
(:mod:`scbf_mujoco.episodes.recorded`).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .episodes.recorded import DEFAULT_RECORDING, INPUT_TOLERANCE, check, load_recording, record
from .problem.files import reports_os_errors


@reports_os_errors("python -m scbf_mujoco.solvercheck")
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.solvercheck", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record closed-loop states (the pose, time and obstacles of every step)")
    rec.add_argument("--states", type=int, default=1000, help="at least this many per scenario (default 1000)")
    rec.add_argument("--out", type=Path, default=DEFAULT_RECORDING)
    rec.add_argument("--noise-speed-floor", type=float, default=None,
                     help="the controllers' noise floor (m/s; default the scenarios'; the shipped recording: 0)")
    chk = sub.add_parser("check", help="the controller's first input against the reference at the recorded states")
    chk.add_argument("--recording", type=Path, default=DEFAULT_RECORDING)
    chk.add_argument("--states", type=int, default=None, help="the first N states of each scenario (default all)")
    chk.add_argument("--tol", type=float, default=None,
                     help="the controller's solver tolerance (default: its own, 1e-6)")
    chk.add_argument("--json", type=Path, default=None, help="also write the report to this file")
    a = parser.parse_args(argv)
    if a.command == "record":
        if a.states < 1:
            parser.error(f"--states must be >= 1, got {a.states}")
        if a.noise_speed_floor is not None and not 0 <= a.noise_speed_floor <= 1:
            parser.error(f"--noise-speed-floor must be in [0, 1], got {a.noise_speed_floor}")
        data = record(states=a.states, noise_speed_floor=a.noise_speed_floor)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(a.out, **data)
        print(f"{len(data['t'])} states in {a.out}")
        return 0
    if a.states is not None and a.states < 1:
        parser.error(f"--states must be >= 1, got {a.states}")
    if not a.recording.is_file():
        parser.error(f"no recording at {a.recording} (python -m scbf_mujoco.solvercheck record --out FILE)")
    if a.tol is not None and not 0 < a.tol < 1:
        parser.error(f"--tol must be in (0, 1), got {a.tol}")
    make = None
    if a.tol is not None:
        from .control.mpc import StochasticCbfMpc

        def make(name: str):
            return StochasticCbfMpc(name, isolate=False, tol=a.tol)
    report = check(load_recording(a.recording), make_controller=make, states=a.states)
    for name, row in report.items():
        print(f"{name}: {row['compared']} of {row['states']} states compared (not converged: controller "
              f"{row['unconverged']['controller']}, reference {row['unconverged']['reference']}); first input "
              f"differs by at most {row['max_input_difference']:.1e} (median {row['median_input_difference']:.1e}); "
              + ", ".join(f"{n} over {level}" for level, n in row["over"].items())
              + f" (the same solution: within {INPUT_TOLERANCE:g})")
        for part in ("moving", "at_rest"):
            r = row[part]
            print(f"  {part:8} {r['compared']:5d} states, iterations median {r['iterations_median']:.0f} "
                  f"p95 {r['iterations_p95']:.0f}, solve {r['solve_ms_median']:.2f} ms (median)")
    if a.json:
        from .problem.files import write_json
        write_json(a.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
