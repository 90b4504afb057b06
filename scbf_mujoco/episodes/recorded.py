"""Closed-loop states recorded for the solver check, and the check itself (``python -m
scbf_mujoco.solvercheck``).

A change to how (21) is solved (another solver, formulation, Hessian or compile flag) must
leave its solution where it was. :func:`record` keeps the pose, time and obstacles of every step
of episodes of the scenario's own controller in MuJoCo (on seeds of their own stream);
:func:`check` solves each recorded state twice, by the controller and by a reference solve of
the same NLP (IPOPT at tolerance 1e-10, an independent solver), both from the nominal rollout
(the same initial guess), and compares their first applied inputs u_0 = ubar_0 + K_theta e_0 (23)
wherever both converge.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import casadi as ca
import numpy as np

SCENARIOS = ("tracking", "path_planning", "forest_dense")
REFERENCE_TOL = 1e-10
INPUT_TOLERANCE = 1e-4     # largest first-input difference counted as the same solution
DIFFERENCE_LEVELS = (1e-4, 1e-3, 1e-2)    # reported: tolerance-sized differences apart from other local solutions
MAX_OBSTACLES = 12         # rows of the recording's obstacle table (NaN rows unused)
DEFAULT_RECORDING = Path(__file__).resolve().parents[2] / "tests" / "data" / "recorded_states.npz"


def record(scenarios: Sequence[str] = SCENARIOS, states: int = 1000, noise_speed_floor: float | None = None,
           log: Callable[[str], None] = print) -> dict[str, np.ndarray]:
    """At least ``states`` closed-loop states per scenario: whole episodes of its own controller
    (nominal theta; ``noise_speed_floor`` in place of the scenario's, if given) on
    :func:`~scbf_mujoco.episodes.seeds.recording_seed` episodes. The recording keeps the floor
    it was made with (``noise_speed_floor``, one per scenario)."""
    import dataclasses

    from ..control.mpc import StochasticCbfMpc
    from ..problem.scenario import load
    from ..sim.env import ScbfEnv
    from .seeds import recording_seed

    rows: dict[str, list] = {"scenario": [], "pose": [], "t": [], "obstacles": [], "moving": []}
    floors = []
    for index, name in enumerate(scenarios):
        sc = load(name)
        if noise_speed_floor is not None:
            sc = sc.replace(controller=dataclasses.replace(sc.controller, noise_speed_floor=noise_speed_floor))
        floors.append(sc.controller.noise_speed_floor)
        ctrl = StochasticCbfMpc(sc, isolate=False)
        env = ScbfEnv(sc)
        count, episode = 0, 0
        while count < states:
            ctrl.reset()
            pose, info = env.reset(seed=recording_seed(index, episode))
            for k in range(env.scenario.episode_steps):
                t = k * env.scenario.Ts
                perceived = np.asarray(info["obstacles"], dtype=float).reshape(-1, 5)
                if perceived.shape[0] > MAX_OBSTACLES:
                    raise ValueError(f"{name}: {perceived.shape[0]} obstacles, the recording holds {MAX_OBSTACLES}")
                u = ctrl.act(pose, t, None, perceived)
                table = np.full((MAX_OBSTACLES, 5), np.nan)
                table[:perceived.shape[0]] = perceived
                rows["scenario"].append(index)
                rows["pose"].append(np.asarray(pose, dtype=float))
                rows["t"].append(t)
                rows["obstacles"].append(table)
                rows["moving"].append(bool(abs(u[0]) >= 0.02))
                count += 1
                pose, _, terminated, _, info = env.step(u)
                if terminated:
                    break
            episode += 1
            log(f"record {name}: episode {episode}, {count} states")
        ctrl.close()
    out = {key: np.asarray(value) for key, value in rows.items()}
    out["names"] = np.asarray(scenarios)
    out["noise_speed_floor"] = np.asarray(floors, dtype=float)
    return out


def reference_solver(ctrl) -> ca.Function:
    """IPOPT on the controller's own NLP at tolerance :data:`REFERENCE_TOL`."""
    nlp = {"x": ctrl.ocp.w, "p": ctrl.ocp.p, "f": ctrl.ocp.f, "g": ctrl.ocp.g}
    return ca.nlpsol("reference", "ipopt", nlp, {
        "expand": True, "print_time": False, "error_on_fail": False,
        "ipopt": {"print_level": 0, "sb": "yes", "tol": REFERENCE_TOL, "max_iter": 3000,
                  "acceptable_iter": 0}})


def check(recording: dict[str, np.ndarray], make_controller: Callable[[str], object] | None = None,
          states: int | None = None, log: Callable[[str], None] = print) -> dict[str, dict]:
    """Per scenario of the recording (its first ``states`` states, default all): states compared,
    where the controller or the reference did not converge, the largest and the median
    first-input difference, how many exceed each of :data:`DIFFERENCE_LEVELS`, the controller's
    iterations and solve time (median), separately for the robot moving and at rest."""
    from ..control.mpc import StochasticCbfMpc

    make_controller = make_controller or (lambda name: StochasticCbfMpc(name, isolate=False))
    report: dict[str, dict] = {}
    for index, name in enumerate(recording["names"].tolist()):
        rows = np.flatnonzero(recording["scenario"] == index)[:states]
        ctrl = make_controller(name)
        reference = reference_solver(ctrl)
        theta = ctrl.theta0
        lbg, ubg = ctrl.ocp.lbg, ctrl.ocp.ubg
        diffs, moving, iterations, solve_ms = [], [], [], []
        unconverged = {"controller": 0, "reference": 0}
        started = time.perf_counter()
        for n, i in enumerate(rows):
            pose, t = recording["pose"][i], float(recording["t"][i])
            table = recording["obstacles"][i]
            obstacles = table[~np.isnan(table[:, 0])]
            ctrl.reset()                                   # from the nominal rollout, as the reference
            solution = ctrl.solve(pose, t, theta, obstacles=obstacles)
            p = solution.p
            guess = np.asarray(ctrl.ocp.initial_guess(p)).ravel()
            result = reference(x0=guess, p=p, lbg=lbg, ubg=ubg)
            converged = bool(reference.stats()["success"])
            if not solution.stats.success:
                unconverged["controller"] += 1
            if not converged:
                unconverged["reference"] += 1
            if solution.stats.success and converged:
                u_ref = ctrl._plan(np.asarray(result["x"]).ravel(), p)[1][0]
                diffs.append(float(np.max(np.abs(solution.inputs[0] - u_ref))))
                moving.append(bool(recording["moving"][i]))
                iterations.append(solution.stats.iterations)
                solve_ms.append(solution.stats.solve_ms)
            if (n + 1) % 200 == 0:
                log(f"check {name}: {n + 1} of {len(rows)} states ({time.perf_counter() - started:.0f} s)")
        d, m = np.asarray(diffs), np.asarray(moving, dtype=bool)
        it, ms = np.asarray(iterations), np.asarray(solve_ms)
        row = {"states": int(len(rows)), "compared": int(d.size), "unconverged": unconverged,
               "max_input_difference": float(d.max()) if d.size else float("nan"),
               "median_input_difference": float(np.median(d)) if d.size else float("nan"),
               "over": {f"{level:g}": int(np.sum(d > level)) for level in DIFFERENCE_LEVELS},
               "differences": [float(v) for v in d], "moving_flags": [bool(v) for v in m]}
        for part, mask in (("moving", m), ("at_rest", ~m)):
            row[part] = {"compared": int(mask.sum()),
                         "max_input_difference": float(d[mask].max()) if mask.any() else float("nan"),
                         "iterations_median": float(np.median(it[mask])) if mask.any() else float("nan"),
                         "iterations_p95": float(np.percentile(it[mask], 95)) if mask.any() else float("nan"),
                         "solve_ms_median": float(np.median(ms[mask])) if mask.any() else float("nan")}
        report[name] = row
        if hasattr(ctrl, "close"):
            ctrl.close()
    return report


def load_recording(path: str | Path = DEFAULT_RECORDING) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}
