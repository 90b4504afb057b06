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
     exploration seeds (common random numbers), falls: a line search along the
     estimate's axis (:class:`TrustRegion`), rejecting the step when no point on it
     lowers J. Why: measured with ``python -m scbf_mujoco.gradcheck``, the estimate
     from one RL step's batch has a cosine of about +-0.3 with the finite-difference
     gradient and a sign that flips from batch to batch; Adam, which normalised every
     entry to the same step, turned that noise into a steady drift of all of them.

A transition whose solve failed, or whose derivative is undefined, is dropped and
ends its TD segment. A NaN stops the RL step with :class:`LearningError` before
theta changes. After every RL step the state is checkpointed atomically; a run
resumed from its checkpoint gives the same theta as an uninterrupted one.

Seeds: RL step i, episode b of a run with seed s uses noise seed
``s * 1_000_003 + 1000 i + b`` and exploration seed ``+ 500``. Evaluation seeds
(:mod:`scbf_mujoco.evaluation`) start at 10**9 and never meet these.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .env import ScbfEnv, wrap_angle
from .mpc import StochasticCbfMpc, solver_health
from .reference import reference
from .rollout import Episode, run_episode
from .scenario import Scenario, load

CHECKPOINT = "checkpoint.json"


class LearningError(RuntimeError):
    """Learning cannot go on (a NaN, nothing left to learn from); theta was not changed."""


# ----------------------------------------------------------------------------- exploration


class CentredExploration:
    """Gaussian perturbation of u kept inside the input bounds without bias.

    Each component is drawn from N(0, std^2) truncated to [-m, m], m the distance of
    u to the nearer bound: a symmetric truncation, so the perturbation has mean zero
    (clipping to the bounds would not) and the applied input never leaves the box."""

    def __init__(self, std: np.ndarray, low: np.ndarray, high: np.ndarray, seed: int):
        self.std = np.asarray(std, dtype=float)
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self.rng = np.random.default_rng(seed)

    def __call__(self, u: np.ndarray, k: int = 0) -> np.ndarray:
        margin = np.maximum(np.minimum(u - self.low, self.high - u), 0.0)
        z = np.zeros_like(u)
        for i in range(u.size):
            if self.std[i] <= 0 or margin[i] <= 1e-9:
                continue
            for _ in range(50):
                candidate = self.rng.normal(0.0, self.std[i])
                if abs(candidate) <= margin[i]:
                    z[i] = candidate
                    break
        return u + z


# ----------------------------------------------------------------------------- critic


def value_features(scenario: Scenario, pose: np.ndarray, t: float) -> np.ndarray:
    """Upsilon(x) of eq. (31): [1, e, the quadratic monomials of e, per obstacle d and d^2,
    tau, tau^2], with e the pose error in the reference frame at time t (for a goal: to the
    goal), d the distance to the obstacle's centre (no radius: the learner does not know
    the true ones) and tau = t / episode length (the tracking task is time-varying)."""
    x_ref = reference(scenario, np.array([t]))[0][0]
    c, s = np.cos(x_ref[2]), np.sin(x_ref[2])
    dx, dy = pose[0] - x_ref[0], pose[1] - x_ref[1]
    e = np.array([c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(pose[2] - x_ref[2]))])
    quad = np.array([e[i] * e[j] for i in range(3) for j in range(i, 3)])
    dists = [np.hypot(pose[0] - o.center[0], pose[1] - o.center[1]) for o in scenario.obstacles]
    obstacle = np.array([f for d in dists for f in (d, d * d)])
    tau = t / (scenario.Ts * scenario.episode_steps)
    return np.concatenate([[1.0], e, quad, obstacle, [tau, tau * tau]])


@dataclass(frozen=True)
class Batch:
    """Transitions of one RL step (segments already cut at failed solves)."""

    features: np.ndarray       # Upsilon(x_k), (n, n_v)
    next_features: np.ndarray  # Upsilon(x_{k+1}), (n, n_v)
    costs: np.ndarray          # L_k, (n,)
    psi: np.ndarray            # Psi_k = dpi~/dtheta^T (u~_k - pi~_k), whitened actions, (n, n_theta)
    jacobians: np.ndarray      # dpi~/dtheta (whitened), (n, 2, n_theta)
    segment_end: np.ndarray    # True where the next transition does not continue this one
    dropped: int


def batch_from_episodes(scenario: Scenario, episodes: list[Episode], exploration_std: np.ndarray) -> Batch:
    """Transitions with a defined derivative; a failed one is dropped and ends its segment.

    Actions are whitened by the exploration std (u~ = u / std per channel), so that the
    exploration is isotropic: only then does the least-squares fit of the compatible critic
    (32) give w with E[J~^T J~] w = E[J^T grad_u Q], the exact gradient (29). With
    anisotropic exploration and unwhitened features the estimate is biased. A channel that
    is not explored (std 0) carries no information about grad_u Q and is left out."""
    std = np.asarray(exploration_std, dtype=float)
    explored = std > 0
    whiten = np.where(explored, 1.0 / np.where(explored, std, 1.0), 0.0)
    feats, nxt, costs, psi, jacs, ends, dropped = [], [], [], [], [], [], 0
    for ep in episodes:
        for k in range(len(ep.costs)):
            usable = ep.stats[k].success and bool(ep.jacobian_ok[k])
            if not usable:
                dropped += 1
                if ends:
                    ends[-1] = True
                continue
            t = k * scenario.Ts
            feats.append(value_features(scenario, ep.poses[k], t))
            nxt.append(value_features(scenario, ep.poses[k + 1], t + scenario.Ts))
            costs.append(ep.costs[k])
            J = whiten[:, None] * ep.jacobians[k]                              # d pi~ / d theta
            psi.append(J.T @ (whiten * (ep.inputs[k] - ep.policy_inputs[k])))
            jacs.append(J)
            ends.append(False)
        if ends:
            ends[-1] = True
    if not costs:
        raise LearningError("no usable transition in this RL step (every solve or derivative failed)")
    return Batch(np.array(feats), np.array(nxt), np.array(costs), np.array(psi), np.array(jacs),
                 np.array(ends), dropped)


def advantage_targets(td_errors: np.ndarray, segment_end: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """lambda-returns of the TD errors, sum_j (gamma lambda)^j delta_{k+j} within a segment
    (generalised advantage estimation): lambda = 0 is TD(0), lambda = 1 the Monte Carlo return
    minus the baseline V. A segment never runs across a dropped transition or an episode end."""
    out = np.empty_like(td_errors)
    running = 0.0
    for k in range(len(td_errors) - 1, -1, -1):
        if segment_end[k]:
            running = 0.0
        running = td_errors[k] + gamma * lam * running
        out[k] = running
    return out


def lstd_value(features: np.ndarray, next_features: np.ndarray, costs: np.ndarray, gamma: float,
               ridge: float = 0.0) -> np.ndarray:
    """nu of V(x) = Upsilon(x)^T nu by LSTD(0): sum Upsilon_k (Upsilon_k - gamma Upsilon_k')^T nu
    = sum Upsilon_k L_k, solved with lstsq (plus a ridge row block when ridge > 0)."""
    A = features.T @ (features - gamma * next_features)
    b = features.T @ costs
    if ridge > 0:
        A = np.vstack([A, np.sqrt(ridge) * np.eye(A.shape[1])])
        b = np.concatenate([b, np.zeros(A.shape[1])])
    return np.linalg.lstsq(A, b, rcond=None)[0]


def compatible_weights(psi: np.ndarray, td_errors: np.ndarray, ridge: float = 0.0) -> np.ndarray:
    """w of A^w = Psi^T w (30): least squares of Psi_k^T w on the TD errors, eq. (32)."""
    A, b = psi, td_errors
    if ridge > 0:
        A = np.vstack([A, np.sqrt(ridge) * np.eye(A.shape[1])])
        b = np.concatenate([b, np.zeros(A.shape[1])])
    return np.linalg.lstsq(A, b, rcond=None)[0]


def policy_gradient(jacobians: np.ndarray, w: np.ndarray) -> np.ndarray:
    """grad J = mean_k dpi_k/dtheta^T dpi_k/dtheta w, eq. (29) with the compatible critic (30)."""
    return np.einsum("kui,kuj,j->i", jacobians, jacobians, w) / len(jacobians)


# ----------------------------------------------------------------------------- update


@dataclass
class TrustRegion:
    """The step length of the update, in coordinates scaled per parameter, kept by a test on J.

    A step goes a distance t along the steepest descent of the scaled gradient
    (``theta = theta0 + scale * eta``, so ``dJ/d eta = scale * grad``):
    ``theta' = Proj(theta - t * scale * g_eta / ||g_eta||)``, eq. (28), and is taken only if
    J, re-measured on the same noise and exploration seeds (common random numbers), falls.
    The line search tries t = radius, then -radius, radius / 2 and -radius / 2, and keeps
    the first that lowers J; when none does, the step is rejected. Why both signs: on the
    tracking task the sign of the estimate is a coin flip from one batch to the next
    while its axis carries the information (see ``python -m scbf_mujoco.gradcheck``), and
    the measurement on common random numbers tells the sign reliably. The radius grows
    after the first try succeeds and halves after a rejection, between ``min_radius`` and
    ``max_radius``."""

    radius: float
    min_radius: float
    max_radius: float
    grow: float = 1.5

    def line(self) -> tuple[float, ...]:
        """The step lengths the line search tries, in order."""
        return (self.radius, -self.radius, self.radius / 2, -self.radius / 2)

    def direction(self, grad: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """The unit step of the scaled gradient, mapped back to theta's coordinates."""
        g_eta = scale * grad
        norm = np.linalg.norm(g_eta)
        return scale * g_eta / norm if norm > 0 else np.zeros_like(grad)

    def accepted(self, first_try: bool) -> None:
        if first_try:
            self.radius = min(self.radius * self.grow, self.max_radius)

    def rejected(self) -> None:
        self.radius = max(self.radius / 2, self.min_radius)

    def state(self) -> dict:
        return {"radius": self.radius}

    def load(self, state: dict) -> None:
        self.radius = float(state["radius"])

    @classmethod
    def for_scenario(cls, scenario: Scenario) -> "TrustRegion":
        lr = scenario.learning.learning_rate
        return cls(radius=lr, min_radius=lr / 16, max_radius=8 * lr)


def parameter_scale(theta0: np.ndarray) -> np.ndarray:
    """Per-parameter step scale: relative for sizeable entries, 0.1 for those that start near 0."""
    return np.maximum(np.abs(theta0), 0.1)


# ----------------------------------------------------------------------------- the loop


@dataclass
class LearningResult:
    """theta per RL step (steps + 1, n_theta; row 0 the initial), J and diagnostics per step."""

    theta_names: list[str]
    thetas: list[np.ndarray] = field(default_factory=list)
    J: list[float] = field(default_factory=list)
    collisions: list[int] = field(default_factory=list)
    diagnostics: list[dict] = field(default_factory=list)
    paths: list[list[list[float]]] = field(default_factory=list)   # one episode's path per step
    wall_s: float = 0.0

    @property
    def theta(self) -> np.ndarray:
        return self.thetas[-1]

    def to_json(self) -> dict:
        return {"theta_names": self.theta_names, "thetas": [t.tolist() for t in self.thetas], "J": self.J,
                "collisions": self.collisions, "diagnostics": self.diagnostics, "paths": self.paths,
                "wall_s": self.wall_s}

    @classmethod
    def from_json(cls, data: dict) -> "LearningResult":
        return cls(theta_names=list(data["theta_names"]), thetas=[np.array(t) for t in data["thetas"]],
                   J=list(data["J"]), collisions=list(data["collisions"]), diagnostics=list(data["diagnostics"]),
                   paths=list(data.get("paths", [])), wall_s=float(data.get("wall_s", 0.0)))


def training_seed(seed: int, step: int, episode: int) -> int:
    return seed * 1_000_003 + 1000 * step + episode


def _write_checkpoint(out_dir: Path, result: LearningResult, region: TrustRegion, seed: int, step: int) -> None:
    payload = {"version": 2, "seed": seed, "next_step": step, "trust_region": region.state(),
               "result": result.to_json()}
    tmp = out_dir / (CHECKPOINT + ".tmp")
    tmp.write_text(json.dumps(payload))
    os.replace(tmp, out_dir / CHECKPOINT)


def read_checkpoint(out_dir: str | Path) -> dict:
    path = Path(out_dir) / CHECKPOINT
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise LearningError(f"{path}: no checkpoint to resume from") from None
    except json.JSONDecodeError as err:
        raise LearningError(f"{path}: checkpoint is not valid JSON ({err})") from None


def exploration_std(scenario: Scenario, step: int) -> np.ndarray:
    """The exploration std of RL step ``step`` (decaying geometrically)."""
    lc = scenario.learning
    return np.asarray(lc.exploration_std) * lc.exploration_decay ** step


def exploring_episodes(env: ScbfEnv, controller: StochasticCbfMpc, theta: np.ndarray, step: int,
                       seed: int, sensitivities: bool = True) -> list[Episode]:
    """The episodes of RL step ``step``, with exploration (seeds: module doc). The same call with
    another theta replays the same noise and exploration draws (common random numbers)."""
    lc = env.scenario.learning
    std = exploration_std(env.scenario, step)
    episodes = []
    for b in range(lc.episodes_per_step):
        s = training_seed(seed, step, b)
        explore = CentredExploration(std, env.action_space.low, env.action_space.high, seed=s + 500)
        episodes.append(run_episode(env, controller, theta, seed=s, explore=explore, sensitivities=sensitivities))
    return episodes


def dpg_gradient(scenario: Scenario, episodes: list[Episode], std: np.ndarray,
                 mask: np.ndarray) -> tuple[np.ndarray, dict]:
    """The policy gradient (29) with the compatible critic (30)-(32) fitted on the episodes.

    Returns the gradient (zero outside ``mask``) and the critic's diagnostics."""
    lc = scenario.learning
    batch = batch_from_episodes(scenario, episodes, std)
    gamma = lc.discount
    nu = lstd_value(batch.features, batch.next_features, batch.costs, gamma, lc.critic_ridge)
    td = batch.costs + gamma * batch.next_features @ nu - batch.features @ nu
    targets = advantage_targets(td, batch.segment_end, gamma, lc.critic_lambda)
    w = compatible_weights(batch.psi[:, mask], targets, lc.critic_ridge)
    w_full = np.zeros(mask.size)
    w_full[mask] = w
    grad = policy_gradient(batch.jacobians, w_full)
    grad[~mask] = 0.0
    for name, value in (("critic", nu), ("advantage weights", w), ("gradient", grad)):
        if not np.all(np.isfinite(value)):
            raise LearningError(f"NaN or inf in the {name}; theta left unchanged")
    return grad, {"transitions": int(len(batch.costs)), "dropped": int(batch.dropped),
                  "td_rmse": float(np.sqrt(np.mean(td ** 2)))}


def discounted_cost(costs: np.ndarray, gamma: float) -> float:
    """sum_k gamma^k L_k of one episode: its sample of J (27)."""
    return float(np.sum(gamma ** np.arange(len(costs)) * np.asarray(costs)))


def batch_J(episodes: list[Episode], gamma: float) -> float:
    """The mean discounted RL cost of a batch of episodes."""
    return float(np.mean([discounted_cost(ep.costs, gamma) for ep in episodes]))


def line_search(env: ScbfEnv, controller: StochasticCbfMpc, theta: np.ndarray, grad: np.ndarray, J: float,
                region: TrustRegion, mask: np.ndarray, step: int, seed: int) -> tuple[np.ndarray, float, int, float]:
    """The update (28) along the scaled gradient, kept only where J, re-measured on RL step
    ``step``'s noise and exploration seeds (common random numbers), falls below the batch's J.

    Returns the new theta (theta itself when rejected), its J, the tries and the step length
    taken (0 when rejected); updates the trust region."""
    gamma = env.scenario.learning.discount
    direction = region.direction(grad, parameter_scale(controller.theta0))
    direction[~mask] = 0.0
    tries = 0
    for tries, t in enumerate(region.line(), start=1):
        candidate = controller.layout.project(theta - t * direction)
        J_candidate = batch_J(exploring_episodes(env, controller, candidate, step, seed, sensitivities=False), gamma)
        if J_candidate < J:
            region.accepted(first_try=tries == 1)
            return candidate, J_candidate, tries, t
    region.rejected()
    return theta, J, tries, 0.0


def rl_step(env: ScbfEnv, controller: StochasticCbfMpc, theta: np.ndarray, region: TrustRegion, mask: np.ndarray,
            step: int, seed: int) -> tuple[np.ndarray, dict, list[Episode]]:
    """One RL step: rollouts, critic, gradient (29), and the update (28) kept only where J,
    re-measured with common random numbers, does not rise (:class:`TrustRegion`)."""
    scenario = env.scenario
    gamma = scenario.learning.discount
    std = exploration_std(scenario, step)
    start = time.perf_counter()
    episodes = exploring_episodes(env, controller, theta, step, seed)
    try:
        grad, critic = dpg_gradient(scenario, episodes, std, mask)
    except LearningError as err:
        raise LearningError(f"RL step {step}: {err}") from None
    J = batch_J(episodes, gamma)
    new_theta, J_new, tries, length = line_search(env, controller, theta, grad, J, region, mask, step, seed)
    diagnostics = {
        "step": step, "J": J, "J_after": J_new, "accepted": bool(length != 0.0), "tries": tries,
        "step_length": float(length), "trust_radius": region.radius,
        "collisions": int(sum(ep.metrics["collided"] for ep in episodes)),
        **critic,
        "grad_norm": float(np.linalg.norm(grad)), "step_norm": float(np.linalg.norm(new_theta - theta)),
        "solve_ms_mean": float(np.mean([s.solve_ms for ep in episodes for s in ep.stats])),
        "fallbacks": int(sum(ep.metrics["fallbacks"] for ep in episodes)),
        "solver_health": solver_health(s for ep in episodes for s in ep.stats),
        "exploration_std": std.tolist(), "wall_s": time.perf_counter() - start,
    }
    return new_theta.copy(), diagnostics, episodes


def learn(scenario: str | Scenario, rl_steps: int | None = None, seed: int = 0, out_dir: str | Path | None = None,
          resume: bool = False, theta0: np.ndarray | None = None, controller: StochasticCbfMpc | None = None,
          backoff: str | None = None, progress: bool = True,
          on_step: Callable[[int, LearningResult], None] | None = None, **overrides) -> LearningResult:
    """Run DPG on a scenario for ``rl_steps`` (default: the scenario's) RL steps.

    ``out_dir`` receives ``checkpoint.json`` after every step; ``resume=True`` continues
    from it. ``on_step(step, result)`` is called after each checkpoint. Keyword overrides
    replace fields of the scenario's ``[learning]`` table, e.g. ``learning_rate=0.05``,
    ``episodes_per_step=8``, ``discount=0.99``."""
    scenario = load(scenario)
    if overrides:
        try:
            scenario = scenario.replace(learning=dataclasses.replace(scenario.learning, **overrides))
        except TypeError as err:
            raise LearningError(f"unknown learning setting: {err}") from None
    steps = scenario.learning.rl_steps if rl_steps is None else int(rl_steps)
    controller = controller or StochasticCbfMpc(scenario, backoff=backoff)
    env = ScbfEnv(controller.scenario)
    lay = controller.layout
    mask = lay.mask(scenario.learning.learn)
    theta = lay.check(controller.theta0 if theta0 is None else theta0)
    region = TrustRegion.for_scenario(scenario)
    result = LearningResult(theta_names=list(lay.names), thetas=[theta.copy()])
    first = 0
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    if resume:
        if out is None:
            raise LearningError("resume needs the output folder of the run to continue")
        state = read_checkpoint(out)
        if state.get("seed") != seed:
            raise LearningError(f"{out}: the checkpoint was made with seed {state.get('seed')}, not {seed}")
        result = LearningResult.from_json(state["result"])
        if result.theta_names != list(lay.names):
            raise LearningError(f"{out}: the checkpoint's theta does not fit this scenario's controller")
        if "trust_region" not in state:
            raise LearningError(f"{out}: the checkpoint was written by an older version; start a new run")
        region.load(state["trust_region"])
        theta = result.theta.copy()
        first = int(state["next_step"])
    bar = None
    if progress and steps > first:
        from tqdm.auto import tqdm
        bar = tqdm(total=steps, initial=first, desc="learning", unit="RL step", dynamic_ncols=True)
    started = time.perf_counter() - result.wall_s
    try:
        for step in range(first, steps):
            theta, diag, episodes = rl_step(env, controller, theta, region, mask, step, seed)
            result.thetas.append(theta.copy())
            result.J.append(diag["J"])
            result.collisions.append(diag["collisions"])
            result.diagnostics.append(diag)
            result.paths.append(np.round(episodes[0].poses[:, :2], 4).tolist())
            result.wall_s = time.perf_counter() - started
            if out is not None:
                _write_checkpoint(out, result, region, seed, step + 1)
            if bar is not None:
                bar.set_postfix(J=f"{diag['J']:.2f}", collisions=f"{diag['collisions']}/{len(episodes)}")
                bar.update(1)
            if on_step is not None:
                on_step(step, result)
    finally:
        if bar is not None:
            bar.close()
    return result
