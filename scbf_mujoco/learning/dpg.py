"""Learn theta from MuJoCo rollouts: MPC-based deterministic policy gradient (section IV).

One RL step:
  1. run ``episodes_per_step`` episodes of the MPC policy with centred exploration,
     recording the RL cost L (27), the policy pi_theta(x_k) and d pi / d theta (34);
  2. fit the compatible critic (30)-(31), (32) on the batch: the baseline
     ``V^nu(x) = Upsilon(x)^T nu`` by LSTD(0), then the advantage weights ``w`` by
     least squares of ``Psi_k^T w`` on the lambda-returns of the TD errors
     ``delta_k = L_k + gamma V(x_{k+1}) - V(x_k)``, with ``Psi_k = d pi / d theta^T (u_k - pi(x_k))``
     in actions whitened by the exploration std (see :func:`batch_from_episodes`)
     (both problems solved with ``lstsq``, never through normal equations). With
     lambda = 0 the target is the TD error itself; contact with a solid obstacle
     lasts many steps, and lambda near 1 lets the advantage see the cost an
     exploratory input saves later, which a linear V cannot carry;
  3. take the policy gradient (29) with the compatible critic,
     ``grad J = mean_k d pi_k/d theta^T d pi_k/d theta w``, and step (28) along its
     steepest descent in coordinates scaled per parameter, projected onto theta's
     bounds, by the length of a trust region (:class:`TrustRegion`);
  4. keep the step only if J, re-measured at the new theta on the same noise and
     exploration seeds (common random numbers), falls, and (``[learning] guard_failures``,
     the default) no more of those episodes fail: a line search along the estimate's
     axis (:class:`TrustRegion`), rejecting the step when no point on it passes.
     Why: measured with ``python -m scbf_mujoco.gradcheck``, the estimate from one RL
     step's batch has a cosine of about +-0.3 with the finite-difference gradient and a
     sign that flips from batch to batch; Adam, which normalised every
     entry to the same step, turned that noise into a steady drift of all of them.

A transition whose solve failed, or whose derivative is undefined, is dropped and
ends its TD segment. A NaN stops the RL step with :class:`LearningError` before
theta changes. After every RL step the state is checkpointed atomically; a run
resumed from its checkpoint gives the same theta as an uninterrupted one.

Seeds: RL step i, episode b of a run with seed s uses noise seed
``s * 1_000_003 + 1000 i + b`` and exploration seed ``+ 500``. Evaluation seeds
(:mod:`scbf_mujoco.episodes.evaluation`) start at 10**9 and never meet these.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..control.controller import solver_health
from ..control.mpc import StochasticCbfMpc
from ..episodes.rollout import Episode
from ..episodes.runner import EpisodeRunner, make_runner
from ..episodes.seeds import learning_seed
from ..problem.scenario import GRADIENTS, Scenario, load
from .checkpoint import LearningResult, resumed_state, write_checkpoint
from .critic import dpg_gradient
from .errors import LearningError
from .exploration import exploration_std, exploring_episodes
from .optimiser import (
    LineSearchResult,
    TrustRegion,
    batch_J,
    contact_risk,
    failed_episodes,
    guards_risk,
    line_search,
    parameter_scale,
)
from .spsa import spsa_gradient


@dataclass(frozen=True)
class StepEstimate:
    """What one RL step measured and kept: its batch, the gradient estimate, and the line search."""

    episodes: list[Episode]
    grad: np.ndarray
    critic: dict                 # the estimate's own diagnostics (the critic's fit, or SPSA's J+- )
    J: float
    failures: int
    risk: float
    kept: LineSearchResult


def estimate_and_search(runner: EpisodeRunner, controller: StochasticCbfMpc, theta: np.ndarray,
                        region: TrustRegion, mask: np.ndarray, step: int, seed: int, scenario: Scenario,
                        gradient: str | None = None) -> StepEstimate:
    """RL step ``step``'s batch at theta, the estimate of grad J from it (``gradient``: "dpg", (29),
    or "spsa", :mod:`.spsa` on the same seeds; default the scenario's), and the update (28) kept by
    the line search with the failure and risk guards: the learner's step, and the gradient
    check's (:mod:`scbf_mujoco.gradcheck`), from one place."""
    gradient = gradient or scenario.learning.gradient
    if gradient not in GRADIENTS:
        raise LearningError(f"gradient must be one of {', '.join(GRADIENTS)}, got {gradient!r}")
    spsa = gradient == "spsa"
    episodes = exploring_episodes(runner, scenario, theta, step, seed, sensitivities=not spsa)
    try:
        if spsa:
            grad, critic = spsa_gradient(runner, scenario, controller.theta_layout, theta, mask,
                                         parameter_scale(controller.theta0), step, seed)
        else:
            grad, critic = dpg_gradient(scenario, episodes, exploration_std(scenario, step), mask)
    except LearningError as err:
        raise LearningError(f"RL step {step}: {err}") from None
    J = batch_J(episodes, scenario.learning.discount)
    failures = failed_episodes(episodes)
    risk = contact_risk(episodes)
    kept = line_search(runner, controller, theta, grad, J, region, mask, step, seed, scenario,
                       failures=failures if scenario.learning.guard_failures else None,
                       risk=risk if guards_risk(scenario, failures) else None)
    return StepEstimate(episodes, grad, critic, J, failures, risk, kept)


def rl_step(runner: EpisodeRunner, controller: StochasticCbfMpc, theta: np.ndarray, region: TrustRegion,
            mask: np.ndarray, step: int, seed: int, scenario: Scenario | None = None
            ) -> tuple[np.ndarray, dict, list[Episode]]:
    """One RL step: rollouts, critic, gradient (29) (or, with ``[learning] gradient = "spsa"``,
    the simultaneous-perturbation estimate of :mod:`.spsa` on the same seeds), and the update (28)
    kept only where J, re-measured with common random numbers, does not rise (:class:`TrustRegion`)."""
    scenario = scenario or controller.scenario
    std = exploration_std(scenario, step)
    start = time.perf_counter()
    est = estimate_and_search(runner, controller, theta, region, mask, step, seed, scenario)
    kept, episodes, failures, risk = est.kept, est.episodes, est.failures, est.risk
    new_theta = kept.theta
    diagnostics = {
        "step": step, "J": est.J, "J_after": kept.J, "accepted": kept.accepted, "tries": kept.tries,
        "step_length": float(kept.length), "trust_radius": region.radius,
        "collisions": failures, "collisions_after": kept.failures if kept.accepted else failures,
        "refused_for_failures": kept.refused_for_failures,
        "contact_risk": risk, "contact_risk_after": kept.risk if kept.risk is not None else risk,
        "refused_for_risk": kept.refused_for_risk,
        **est.critic,
        "grad_norm": float(np.linalg.norm(est.grad)), "step_norm": float(np.linalg.norm(new_theta - theta)),
        "solve_ms_mean": float(np.mean([s.solve_ms for ep in episodes for s in ep.stats])),
        "fallbacks": int(sum(ep.metrics["fallbacks"] for ep in episodes)),
        "solver_health": solver_health(s for ep in episodes for s in ep.stats),
        "exploration_std": std.tolist(), "wall_s": time.perf_counter() - start,
    }
    return new_theta.copy(), diagnostics, episodes


@dataclass(frozen=True)
class LearningRun:
    """What one learning run does (the settings of :func:`learn`).

    rl_steps: RL steps (default the scenario's ``learning.rl_steps``); seed: the learning seed
    (every episode's noise and exploration seeds, :mod:`scbf_mujoco.episodes.seeds`); out_dir:
    receives ``checkpoint.json`` after every RL step (atomically); resume: continue from the
    checkpoint in ``out_dir`` (same seed and controller); theta0: where to start (default the
    controller's theta0); overrides: fields of the scenario's ``[learning]`` table, e.g.
    ``{"learning_rate": 0.05, "episodes_per_step": 8}``.
    """

    rl_steps: int | None = None
    seed: int = 0
    out_dir: str | Path | None = None
    resume: bool = False
    theta0: tuple[float, ...] | None = None
    overrides: tuple[tuple[str, object], ...] = ()

    @classmethod
    def of(cls, theta0=None, overrides: dict | None = None, **fields) -> LearningRun:
        """Settings from plain values (an array theta0, a dict of overrides)."""
        return cls(theta0=None if theta0 is None else tuple(float(v) for v in np.ravel(theta0)),
                   overrides=tuple(sorted((overrides or {}).items())), **fields)


def learn(scenario: str | Scenario, run: LearningRun | None = None, controller: StochasticCbfMpc | None = None,
          runner: EpisodeRunner | None = None, on_step: Callable[[int, LearningResult], None] | None = None,
          progress: bool = True) -> LearningResult:
    """Learn theta by DPG (section IV) on MuJoCo rollouts of a scenario.

    Args:
        scenario: a scenario name, path or :class:`~scbf_mujoco.problem.scenario.Scenario`.
        run: the run's settings (:class:`LearningRun`; default: the scenario's, seed 0).
        controller: the controller to learn (a
            :class:`~scbf_mujoco.control.controller.DifferentiableController`; default the
            scenario's stochastic CBF-MPC).
        runner: plays the episodes (default serial, in this process; for parallel episodes
            :func:`~scbf_mujoco.episodes.runner.make_runner`); the result does not depend on it.
        on_step: ``on_step(step, result)`` after each checkpoint.
        progress: show a progress bar.

    Returns:
        The :class:`~scbf_mujoco.learning.checkpoint.LearningResult` (theta per RL step, J,
        diagnostics).

    Raises:
        LearningError: an unknown setting, a NaN in the critic or gradient (theta unchanged),
            or a checkpoint that does not fit.
    """
    run = run or LearningRun()
    rl_steps, seed, out_dir, resume = run.rl_steps, run.seed, run.out_dir, run.resume
    theta0 = None if run.theta0 is None else np.array(run.theta0)
    overrides = dict(run.overrides)
    scenario = load(scenario)
    if overrides:
        try:
            scenario = scenario.replace(learning=dataclasses.replace(scenario.learning, **overrides))
        except TypeError as err:
            raise LearningError(f"unknown learning setting: {err}") from None
        except ValueError as err:
            raise LearningError(str(err)) from None
    steps = scenario.learning.rl_steps if rl_steps is None else int(rl_steps)
    learning_seed(seed, max(steps - 1, 0), scenario.learning.episodes_per_step - 1)   # in bounds, or a ValueError now
    controller = controller or StochasticCbfMpc(scenario)
    # the world and the controller are the controller's; the learning settings these (with overrides)
    scenario = controller.scenario.replace(learning=scenario.learning)
    if scenario.learning.gradient == "dpg":
        controller.prepare_sensitivity()      # compiled once here, then loaded by every worker
    own_runner = runner is None
    if own_runner:
        runner = make_runner(controller, workers=1)
    lay = controller.theta_layout
    mask = lay.mask(scenario.learning.learn)
    theta = lay.check(controller.theta0 if theta0 is None else theta0)
    region = TrustRegion.for_scenario(scenario)
    result = LearningResult(theta_names=list(lay.names), thetas=[theta.copy()])
    first = 0
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    if resume:
        result, optimiser_state, first = resumed_state(out, seed, list(lay.names))
        region.load(optimiser_state)
        theta = result.theta.copy()
    bar = None
    if progress and steps > first:
        from tqdm.auto import tqdm
        bar = tqdm(total=steps, initial=first, desc="learning", unit="RL step", dynamic_ncols=True)
    started = time.perf_counter() - result.wall_s
    try:
        for step in range(first, steps):
            theta, diag, episodes = rl_step(runner, controller, theta, region, mask, step, seed, scenario)
            result.thetas.append(theta.copy())
            result.J.append(diag["J"])
            result.collisions.append(diag["collisions"])
            result.diagnostics.append(diag)
            result.paths.append(np.round(episodes[0].poses[:, :2], 4).tolist())
            result.wall_s = time.perf_counter() - started
            if out is not None:
                write_checkpoint(out, result, region.state(), seed, step + 1)
            if bar is not None:
                bar.set_postfix(J=f"{diag['J']:.2f}", collisions=f"{diag['collisions']}/{len(episodes)}")
                bar.update(1)
            if on_step is not None:
                on_step(step, result)
    finally:
        if bar is not None:
            bar.close()
        if own_runner:
            runner.close()
    return result
