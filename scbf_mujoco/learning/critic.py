"""The compatible critic (30)-(32) fitted by LSTD on one RL step's batch, and the policy
gradient (29) it gives."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..episodes.rollout import Episode
from ..problem.reference import reference
from ..problem.scenario import Obstacle, Scenario
from ..sim.geometry import reference_error, wrap_angle
from .errors import LearningError

NEAREST_FEATURES = 2      # generated layouts: d, d^2 of this many nearest obstacles
FAR = 10.0                # m: the distance of an obstacle that is not there (fewer than NEAREST_FEATURES)


def value_features(scenario: Scenario, pose: np.ndarray, t: float,
                   obstacles: tuple[Obstacle, ...] | None = None) -> np.ndarray:
    """Upsilon(x) of eq. (31): [1, e, the quadratic monomials of e, per obstacle d and d^2,
    tau, tau^2], with e the pose error in the reference frame at time t (for a goal: to the
    goal), d the distance to the obstacle's centre at t (no radius: the learner does not know
    the true ones) and tau = t / episode length (the tracking task is time-varying).

    ``obstacles`` (default the scenario's fixed ones) are the episode's. A fixed layout has a
    feature pair per obstacle in its order; a generated one, whose obstacle i means nothing
    from one episode to the next, the pair of each of the NEAREST_FEATURES nearest (sorted)."""
    x_ref = reference(scenario, np.array([t]))[0][0]
    e = reference_error(pose, x_ref)
    e[2] = wrap_angle(e[2])
    quad = np.array([e[i] * e[j] for i in range(3) for j in range(i, 3)])
    obstacles = scenario.obstacles if obstacles is None else obstacles
    dists = [float(np.hypot(pose[0] - c[0], pose[1] - c[1])) for c in (o.center_at(t) for o in obstacles)]
    if scenario.layout is not None:
        dists = (sorted(dists) + [FAR] * NEAREST_FEATURES)[:NEAREST_FEATURES]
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
            feats.append(value_features(scenario, ep.poses[k], t, ep.obstacles))
            nxt.append(value_features(scenario, ep.poses[k + 1], t + scenario.Ts, ep.obstacles))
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
