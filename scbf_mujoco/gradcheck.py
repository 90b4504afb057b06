"""Check the DPG estimate against an independent gradient: ``python -m scbf_mujoco.gradcheck``.

The independent gradient is a central finite difference of J(theta) (27) with common
random numbers: the same noise seeds for theta + h e_j and theta - h e_j, no
exploration, J the mean discounted RL cost of the episodes. The DPG estimate is the
learner's own (:func:`scbf_mujoco.learning.dpg_gradient`) from batches of the size
used in learning, at the same theta. Both are compared in the coordinates the update
steps in (each entry times its step scale, :func:`~scbf_mujoco.learning.parameter_scale`):
the cosine per batch, its mean, and the cosine of the batches' mean; and, for the
step the learner actually takes from each batch (its line search on J with common
random numbers decides the sign and length, or rejects), the cosine of that step with
the descent direction -grad.

With ``--spsa B`` the same is done for B simultaneous-perturbation estimates
(:mod:`scbf_mujoco.learning.spsa`, ``[learning] gradient = "spsa"``) on the same B batches'
seeds, so that the two estimators are compared on the same episodes' noise.

Episodes run in parallel worker processes (``--workers``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .episodes.seeds import finite_difference_seeds, gradcheck_learning_seed
from .problem.files import reports_os_errors
from .problem.scenario import Scenario, load

_CACHE: dict = {}


def _setup(scenario: Scenario):
    from .control.mpc import StochasticCbfMpc
    from .sim.env import ScbfEnv
    if scenario not in _CACHE:
        _CACHE[scenario] = (ScbfEnv(scenario), StochasticCbfMpc(scenario))
    return _CACHE[scenario]


def episode_J(scenario: Scenario, theta: np.ndarray, seed: int) -> float:
    """Discounted RL cost of one episode without exploration (a sample of J)."""
    from .episodes.rollout import run_episode
    from .learning import discounted_cost
    env, ctrl = _setup(scenario)
    ep = run_episode(env, ctrl, theta, seed=seed)
    return discounted_cost(ep.costs, scenario.learning.discount)


def batch_gradient(scenario: Scenario, theta: np.ndarray, seed: int, step: int,
                   estimator: str = "dpg") -> tuple[np.ndarray, np.ndarray]:
    """The learner's estimate (``"dpg"``, (29), or ``"spsa"``) from one RL step's batch of
    exploring episodes, and the step the learner takes with it (its line search on J and its
    guards included; zero when it rejects): the learner's own code
    (:func:`scbf_mujoco.learning.dpg.estimate_and_search`)."""
    from .episodes.runner import SerialRunner
    from .learning import TrustRegion
    from .learning.dpg import estimate_and_search
    env, ctrl = _setup(scenario)
    mask = ctrl.theta_layout.mask(scenario.learning.learn)
    est = estimate_and_search(SerialRunner(env, ctrl), ctrl, theta, TrustRegion.for_scenario(scenario), mask,
                              step, seed, scenario, gradient=estimator)
    return est.grad, est.kept.theta - theta


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 0 and nb > 0 else float("nan")


def check(scenario: Scenario, theta: np.ndarray | None = None, fd_episodes: int = 6, batches: int = 8,
          rel_h: float = 0.05, workers: int = 2, seed: int = 0, progress: bool = True,
          fd_gradient: dict | None = None, spsa_batches: int = 0) -> dict:
    """Finite-difference, DPG and (``spsa_batches`` > 0) SPSA gradients at theta (default
    theta0); see the module doc.

    ``fd_gradient`` (name -> value, from an earlier check at the same theta) skips the
    finite differences."""
    from .control.theta import theta_layout
    from .learning import parameter_scale
    lay = theta_layout(scenario)
    theta = lay.initial.copy() if theta is None else lay.check(theta)
    mask = lay.mask(scenario.learning.learn)
    scale = parameter_scale(lay.initial)
    entries = np.flatnonzero(mask)
    fd_seeds = finite_difference_seeds(seed, fd_episodes)
    jobs = []
    for i in entries if fd_gradient is None else ():
        h = rel_h * scale[i]
        up, dn = theta.copy(), theta.copy()
        up[i], dn[i] = min(theta[i] + h, lay.upper[i]), max(theta[i] - h, lay.lower[i])
        for s in fd_seeds:
            jobs.append(("fd", i, +1, up[i] - dn[i], episode_J, (scenario, up, s)))
            jobs.append(("fd", i, -1, up[i] - dn[i], episode_J, (scenario, dn, s)))
    for b in range(batches):
        jobs.append(("dpg", b, 0, 0.0, batch_gradient, (scenario, theta, gradcheck_learning_seed(seed, b), 0)))
    for b in range(spsa_batches):
        jobs.append(("spsa", b, 0, 0.0, batch_gradient,
                     (scenario, theta, gradcheck_learning_seed(seed, b), 0, "spsa")))
    started = time.perf_counter()
    from tqdm.auto import tqdm

    from .episodes.runner import run_tasks

    with tqdm(total=len(jobs), desc="gradient check", disable=not progress) as bar:
        results = run_tasks([(tuple(key), fn, args) for (*key, fn, args) in jobs], workers,
                            on_done=lambda key, value: bar.update(1))
    fd = np.zeros(lay.size)
    if fd_gradient is not None:
        fd[entries] = [fd_gradient[lay.names[i]] for i in entries]
    for (kind, i, sign, width), value in results.items():
        if kind == "fd":
            fd[i] += sign * value / width / fd_episodes
    dpg = np.array([results[("dpg", b, 0, 0.0)][0] for b in range(batches)])
    steps = np.array([results[("dpg", b, 0, 0.0)][1] for b in range(batches)])
    scaled_fd = (fd * scale)[mask]
    scaled_dpg = (dpg * scale)[:, mask]
    per_batch = [cosine(g, scaled_fd) for g in scaled_dpg]
    # the step taken, in the scaled coordinates: a descent step has a positive cosine with -grad
    taken = [cosine(-d, scaled_fd) for d in (steps / scale)[:, mask] if np.any(d != 0)]
    names = [lay.names[i] for i in entries]
    top = np.argsort(-np.abs(scaled_fd))[:8]
    spsa = {}
    if spsa_batches:
        g_spsa = np.array([results[("spsa", b, 0, 0.0)][0] for b in range(spsa_batches)])
        s_spsa = np.array([results[("spsa", b, 0, 0.0)][1] for b in range(spsa_batches)])
        scaled_spsa = (g_spsa * scale)[:, mask]
        spsa_cos = [cosine(g, scaled_fd) for g in scaled_spsa]
        spsa_taken = [cosine(-d, scaled_fd) for d in (s_spsa / scale)[:, mask] if np.any(d != 0)]
        spsa = {"spsa_batches": spsa_batches, "spsa_directions": scenario.learning.spsa_directions,
                "spsa_size": scenario.learning.spsa_size,
                "spsa_cosine_per_batch": spsa_cos, "spsa_cosine_mean": float(np.nanmean(spsa_cos)),
                "spsa_cosine_of_mean": cosine(scaled_spsa.mean(axis=0), scaled_fd),
                "spsa_step_cosine_per_batch": spsa_taken, "spsa_steps_rejected": int(spsa_batches - len(spsa_taken)),
                "spsa_step_cosine_mean": float(np.mean(spsa_taken)) if spsa_taken else float("nan"),
                "spsa_gradients": [{n: float(g[i]) for n, i in zip(names, entries)} for g in g_spsa]}
    return {
        "scenario": scenario.name, "fd_episodes": fd_episodes, "batches": batches,
        "episodes_per_batch": scenario.learning.episodes_per_step, "rel_h": rel_h,
        "cosine_per_batch": per_batch, "cosine_mean": float(np.nanmean(per_batch)),
        "cosine_of_mean": cosine(scaled_dpg.mean(axis=0), scaled_fd),
        "step_cosine_per_batch": taken, "steps_rejected": int(batches - len(taken)),
        "step_cosine_mean": float(np.mean(taken)) if taken else float("nan"),
        "sign_agreement_top8": {names[j]: {"fd": float(fd[entries[j]]), "dpg_mean": float(dpg[:, entries[j]].mean()),
                                           "dpg_positive_share": float(np.mean(dpg[:, entries[j]] > 0))}
                                for j in top},
        "fd_gradient": {n: float(fd[i]) for n, i in zip(names, entries)},
        "dpg_gradients": [{n: float(g[i]) for n, i in zip(names, entries)} for g in dpg],
        **spsa,
        "wall_s": time.perf_counter() - started,
    }


@reports_os_errors("python -m scbf_mujoco.gradcheck")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.gradcheck", description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", nargs="?", default="tracking")
    parser.add_argument("--fd-episodes", type=int, default=6, help="noise seeds per finite difference (default 6)")
    parser.add_argument("--batches", type=int, default=8, help="independent DPG batches (default 8)")
    parser.add_argument("--spsa", type=int, default=0, metavar="B",
                        help="also B SPSA estimates on the first B batches' seeds (default 0)")
    parser.add_argument("--spsa-directions", type=int, metavar="D",
                        help="SPSA directions per estimate (default: the scenario's [learning] spsa_directions)")
    parser.add_argument("--rel-h", type=float, default=0.05, help="step h as a share of each entry's scale")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--theta", help="theta.json to check at (default theta0)")
    parser.add_argument("--json", help="write the full result here")
    parser.add_argument("--fd-from", help="reuse the finite-difference gradient of an earlier --json at this theta")
    a = parser.parse_args(argv)
    scenario = load(a.scenario)
    if a.spsa_directions is not None:
        if not 1 <= a.spsa_directions <= 100:
            parser.error(f"--spsa-directions must be between 1 and 100, got {a.spsa_directions}")
        import dataclasses
        scenario = scenario.replace(learning=dataclasses.replace(scenario.learning, spsa_directions=a.spsa_directions))
    theta = None
    if a.theta:
        from .control.theta import load_json, theta_layout
        theta = load_json(a.theta, theta_layout(scenario))
    from .problem.files import write_json

    fd = json.loads(Path(a.fd_from).read_text())["fd_gradient"] if a.fd_from else None
    if a.spsa < 0 or a.spsa > 10:
        parser.error(f"--spsa must be between 0 and 10 (the batches' seeds), got {a.spsa}")
    result = check(scenario, theta, a.fd_episodes, a.batches, a.rel_h, a.workers, a.seed, fd_gradient=fd,
                   spsa_batches=a.spsa)
    if a.json:
        write_json(a.json, result)
    print(json.dumps({k: result[k] for k in ("scenario", "episodes_per_batch", "cosine_per_batch", "cosine_mean",
                                            "cosine_of_mean", "step_cosine_per_batch", "step_cosine_mean",
                                            "steps_rejected", "sign_agreement_top8", "wall_s",
                                            *(k for k in result if k.startswith("spsa_") and k != "spsa_gradients"))
                      }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
