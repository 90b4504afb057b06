"""The calibration of epsilon: does the chance constraint (12) deliver its probability in MuJoCo?

(12) promises ``P[CBF_i(x_{k+1}, x_k) >= 0] >= 1 - eps`` at every step. A controller that
keeps the promise violates the realised condition (7a),

    c_0 = h_i(x_{k+1}) - h_i(x_k) + kappa(h_i(x_k)),

with its own h (believed radius + footprint) and kappa at the realised MuJoCo poses, at most
an eps share of the steps where the stage-0 constraint (21d) is *active* (at its bound: its
residual within ``ACTIVE_RESIDUAL``, or its multiplier positive; the same test for every
variant, :meth:`~scbf_mujoco.control.mpc.StochasticCbfMpc.chance_record`). Where it is not
active the promise holds with room to spare, so the active steps are the tight test. Each cell
also splits its active pairs by whether the plan met (21d) without its slack (``*_met``) or
only with it (``*_slack``): where no input meets the constraint (a moving obstacle closing in on
a robot that cannot back up, say) the plan gives the promise up, and no back-off can keep it.

The calibrated back-off (``backoff = "conformal"``, the one-step variance of
:func:`~scbf_mujoco.control.cbf.condition_std` with a beta measured in MuJoCo) is fitted by one
of three methods, each by rounds of calibration episodes played at the beta the rounds before
propose (:func:`fit_frequency`). ``monotone`` (the default): the measured violation frequency on
active steps is taken to fall with beta and nothing more (:func:`monotone_upper`), each pooled
block of it held at its one-sided upper bound clustered by episode (``bound = "episodes"``), in
rounds of ``FIT_EPISODES`` = 100 episodes; beta is where that bound meets eps. ``curve``
(:func:`fit_curve`): the same model, but one for the scenario, fed by the rounds of every eps
(eps enters the controller only through beta, so ``v(beta)`` is one curve), the rounds taking
the eps in turn; a round where a few episodes hold most of the violations then weighs less
against the rest. ``frequency``:
the same rounds with a logistic model of ``v`` (the default until it was measured above eps
when pooled over held-out samples of a generated layout: docs/benchmark.md).
``quantile`` (the first
method, kept for comparison; it was measured to stop short of the diagonal, far below eps at
small eps and above it at eps = 0.3):
on calibration episodes, on active
stage-0 pairs, the score ``s = (planned c_0 - realised c_0) / sigma_0`` (sigma_0 the one-step
standard deviation, :func:`~scbf_mujoco.control.cbf.condition_std`); beta(eps) is the
``ceil((n + 1)(1 - eps))``-th smallest of the n scores (split conformal: coverage between
``1 - eps`` and ``1 - eps + 1/(n + 1)`` for exchangeable scores). The closed loop changes with
beta, so the fit is repeated under the fitted controller for a few rounds, each on fresh
episodes: measured in MuJoCo, the scores move with beta (a larger margin slows the robot where
the constraint is active, and the model's error there is not Gaussian noise), so a round's
quantile is taken only where it lies between the betas already seen to be too small (below the
quantile of their own scores) and too large, and their midpoint otherwise (a bracketed fixed
point); a round with too few active
pairs for a quantile at its eps is played again at the same beta, its scores pooled. The
fitted beta is the smallest that a round played and found at or above its own scores' quantile
(for that closed loop the split-conformal guarantee holds); every round's beta, coverage and
quantile is kept in the fit's file.

Commands::

    python -m scbf_mujoco.calibration fit SCENARIO --eps E [--episodes K] [--rounds R] [--out FILE]
    python -m scbf_mujoco.calibration curve SCENARIO [--epsilons 0.05,0.1,0.2,0.3] [--out FILE]

writes the fit (name it in the scenario as ``[controller] calibration = "FILE"``); the study
over controllers, scenarios and eps is ``python -m scbf_mujoco.benchmark --calibration``.

Seeds: calibration episodes use their own stream
(:func:`~scbf_mujoco.episodes.seeds.calibration_seeds`), disjoint from every other; a study cell
plays the evaluation seeds.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..episodes.seeds import CALIBRATION_EPISODES as CALIBRATION_EPISODES_PER_ROUND
from ..episodes.seeds import calibration_seeds

EPSILONS = (0.05, 0.1, 0.2, 0.3, 0.4)
ROUNDS = 6
FIT_EPISODES = 100      # a round of 40 had 9-14 active pairs near the root: too few for an upper bound
METHODS = ("monotone", "frequency", "quantile", "curve")      # the first is the default
CURVE_EPSILONS = (0.05, 0.1, 0.2, 0.3)   # a curve fit's eps (the calibration table's)
CURVE_ROUNDS_PER_EPS = 3  # synthetic Monte Carlo: 12 rounds on one curve ~ six-round fits per eps, half the episodes
BOUNDS = ("episodes", "pairs")   # a fit's bound: clustered by episode (default), or pairs independent
LEGACY_FIT = ("frequency", "pairs")   # what a fit or plan recorded before it named its method and bound
BETA_MAX = 8.0           # a back-off of 8 standard deviations: beyond it the constraint only stalls the robot
MOVING_SPEED = 0.05      # m/s: an active pair whose robot moved slower over its step is counted as at rest
CONFIDENCE_Z = 1.0       # the fitted v(beta) is held to eps at its one-sided 84% upper bound, not at its estimate


class FitMismatchError(ValueError):
    """A cached fit found where a run expected one of another method or bound."""


def chance_pairs(episodes: Sequence) -> dict[str, np.ndarray]:
    """Every (step, used obstacle slot) pair with a solved plan, over the episodes: the planned and
    realised (7a), its standard deviation, whether (21d) was active, whether the plan needed
    its slack to meet it, the robot's realised speed over the step, and which episode it came
    from (its index in ``episodes``; flat arrays)."""
    indexed = [(i, ep.chance.transpose(0, 2, 1).reshape(-1, ep.chance.shape[1])) for i, ep in enumerate(episodes)
               if ep.chance is not None]
    if not indexed or not sum(len(r) for _, r in indexed):
        raise ValueError("these episodes carry no chance records (a controller without the chance constraint?)")
    rows = np.concatenate([r for _, r in indexed])
    episode = np.concatenate([np.full(len(r), i) for i, r in indexed])
    keep = np.isfinite(rows[:, 0]) & (rows[:, 4] > 0)
    rows = rows[keep]
    return {"planned": rows[:, 0], "realised": rows[:, 1], "std": rows[:, 2], "active": rows[:, 3] > 0,
            "slack_used": rows[:, 5] > 0, "speed": rows[:, 6], "episode": episode[keep]}


def scores(pairs: dict[str, np.ndarray]) -> np.ndarray:
    """The conformal scores (planned c_0 - realised c_0) / sigma_0 of the active pairs."""
    act = pairs["active"]
    return (pairs["planned"][act] - pairs["realised"][act]) / pairs["std"][act]


def conformal_quantile(values: np.ndarray, eps: float) -> float:
    """The ceil((n + 1)(1 - eps))-th smallest of n scores (split conformal)."""
    n = len(values)
    k = math.ceil((n + 1) * (1 - eps))
    if k > n:
        raise ValueError(f"{n} active pairs are too few for eps = {eps:g} (need at least {math.ceil(1 / eps - 1)})")
    return float(np.sort(values)[k - 1])


def play(scenario, controller: str, seeds: list[int], workers: int, theta: np.ndarray | None = None,
         **options) -> list:
    """The episodes of ``controller`` (a registry name) on ``seeds``."""
    from ..controllers import make
    from ..episodes.runner import EpisodeJob, make_runner
    from ..sim.env import ScbfEnv

    ctrl = make(controller, scenario, **options)
    try:
        theta = ctrl.theta0 if theta is None else theta
        with make_runner(ctrl, ScbfEnv(ctrl.scenario), workers=workers) as runner:
            return runner.run([EpisodeJob(seed=s, theta=theta) for s in seeds])
    finally:
        ctrl.close()


def logistic_fit(betas: np.ndarray, violated: np.ndarray, ridge: float = 1e-2,
                 covariance: bool = False,
                 clusters: np.ndarray | None = None) -> tuple[float, float] | tuple[float, float, np.ndarray]:
    """(a, b) of P[violation | beta] = 1 / (1 + exp(-(a + b beta))), by Newton's method on the
    log-likelihood of every active pair, with a small ridge so that a round without a single
    violation (or without a single kept one) still gives finite coefficients; with
    ``covariance``, also their covariance: the inverse of the penalised information, or, given
    the pairs' ``clusters`` (their episodes), the cluster-robust sandwich
    ``I^-1 (sum_c g_c g_c^T) I^-1`` with ``g_c`` the score summed over a cluster's pairs (pairs of
    one episode, one layout, are not independent)."""
    X = np.column_stack([np.ones_like(betas), betas])
    w = np.zeros(2)
    for _ in range(100):
        p = 1 / (1 + np.exp(-(X @ w)))
        grad = X.T @ (violated - p) - ridge * w
        hess = X.T @ (X * (p * (1 - p))[:, None]) + ridge * np.eye(2)
        step = np.linalg.solve(hess, grad)
        w = w + step
        if np.max(np.abs(step)) < 1e-10:
            break
    if not covariance:
        return float(w[0]), float(w[1])
    p = 1 / (1 + np.exp(-(X @ w)))
    information = X.T @ (X * (p * (1 - p))[:, None]) + ridge * np.eye(2)
    bread = np.linalg.inv(information)
    if clusters is None:
        return float(w[0]), float(w[1]), bread
    _, index = np.unique(clusters, return_inverse=True)
    count = int(index.max()) + 1
    score = np.zeros((count, 2))
    np.add.at(score, index, X * (violated - p)[:, None])
    meat = score.T @ score * (count / max(count - 1, 1))
    return float(w[0]), float(w[1]), bread @ meat @ bread


def confident_root(a: float, b: float, cov: np.ndarray, eps: float, z: float = CONFIDENCE_Z) -> float:
    """The smallest beta in [0, BETA_MAX] whose upper bound ``a + b beta + z se(beta)`` of the
    logit of v lies at or below logit(eps) (NaN: none does); se from the coefficients' covariance."""
    target = math.log(eps / (1 - eps))

    def upper(beta: float) -> float:
        x = np.array([1.0, beta])
        return a + b * beta + z * math.sqrt(max(float(x @ cov @ x), 0.0))

    grid = np.linspace(0.0, BETA_MAX, 801)
    below = [beta for beta in grid if upper(beta) <= target]
    if not below:
        return math.nan
    hi = below[0]
    lo = max(hi - grid[1], 0.0)
    if upper(lo) <= target:
        return float(lo)
    for _ in range(40):                       # bisection between the last grid point above and the first below
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if upper(mid) <= target else (mid, hi)
    return float(hi)


def monotone_upper(betas: np.ndarray, violated: np.ndarray, clusters: np.ndarray | None = None,
                   z: float = CONFIDENCE_Z) -> tuple[np.ndarray, np.ndarray]:
    """A one-sided upper bound of the violation frequency ``v`` at each distinct played beta,
    with ``v`` only assumed to fall with beta: every pair of a beta pooled, the frequencies made
    non-increasing by the pool-adjacent-violators algorithm (weighted by active pairs), each
    pooled block's Wilson upper end at ``z`` (or, given the pairs' ``clusters``, the episodes',
    :func:`~scbf_mujoco.episodes.metrics.clustered_interval`), and the bounds made
    non-increasing again (a running maximum from the largest beta down). Nothing ties a
    beta's estimate to pairs played far from it, unlike a logistic model (measured on
    forest_sparse: a round at beta 1.74 with 139 pairs and 3 violations pulled the logistic root
    to 1.60, where the rounds near it had 14 of 68 violated). Returns the sorted betas and the
    bounds."""
    from ..episodes.metrics import clustered_interval, wilson_interval

    grid, index = np.unique(betas, return_inverse=True)
    hits = np.bincount(index, weights=violated, minlength=grid.size)
    trials = np.bincount(index, minlength=grid.size).astype(float)
    blocks: list[list[int]] = []                # consecutive beta indices pooled into one value
    for i in range(grid.size):
        blocks.append([i])
        while len(blocks) > 1:
            left, right = blocks[-2], blocks[-1]
            rate = [hits[b].sum() / trials[b].sum() for b in (left, right)]     # every beta has a pair
            if rate[0] >= rate[1]:
                break
            blocks[-2:] = [left + right]
    upper = np.ones(grid.size)
    for block in blocks:
        in_block = np.isin(index, block)
        if clusters is None:
            upper[block] = wilson_interval(int(violated[in_block].sum()), int(in_block.sum()), z)[1]
        else:
            _, episode = np.unique(clusters[in_block], return_inverse=True)
            upper[block] = clustered_interval(np.bincount(episode, weights=violated[in_block]).astype(int),
                                              np.bincount(episode), z)[1]
    return grid, np.maximum.accumulate(upper[::-1])[::-1]


def monotone_root(grid: np.ndarray, upper: np.ndarray, eps: float) -> tuple[float, str]:
    """Where :func:`monotone_upper`'s bound meets eps: ``(beta, "bracketed")``, linear between the
    largest played beta above eps and the next one, at or below it; ``(smallest beta, "below")``
    where even the smallest played beta meets eps (the root lies below it); ``(nan, "above")``
    where none does."""
    meets = np.flatnonzero(upper <= eps)
    if not meets.size:
        return math.nan, "above"
    j = int(meets[0])
    if j == 0:
        return float(grid[0]), "below"
    share = (upper[j - 1] - eps) / (upper[j - 1] - upper[j])
    return float(grid[j - 1] + share * (grid[j] - grid[j - 1])), "bracketed"


def first_step(beta: float, violated: np.ndarray, eps: float) -> float:
    """The next beta where no model gives a root yet: more margin where the pairs at ``beta``
    were violated more than eps of the time, less where none (or too few) were."""
    return 2 * beta + 0.5 if violated.size and violated.mean() > eps else beta / 2


def monotone_step(betas: np.ndarray, violated: np.ndarray, clusters: np.ndarray | None,
                  eps: float) -> tuple[float, float, str, np.ndarray, np.ndarray]:
    """The monotone model's next beta for ``eps`` from every active pair so far (at least one):
    its root where its bound meets eps (:func:`monotone_root`), 0.75 of the smallest beta played
    where even that one meets eps, and where none does, the largest played again (when its own
    frequency is at or below eps only its pairs are too few, and they pool) or twice it plus
    0.5. Returns (next beta, root, side, grid, bound); the caller clips the step."""
    grid, upper = monotone_upper(betas, violated, clusters)
    root, side = monotone_root(grid, upper, eps)
    if side == "below":
        proposal = 0.75 * root
    elif side == "above":
        top = betas == grid[-1]
        proposal = 2 * grid[-1] + 0.5 if violated[top].mean() > eps else float(grid[-1])
    else:
        proposal = root
    return float(proposal), root, side, grid, upper


def fit(scenario, eps: float, episodes: int = FIT_EPISODES, rounds: int = ROUNDS, seed: int = 0, workers: int = 1,
        theta: np.ndarray | None = None, log: Callable[[str], None] = print, method: str = METHODS[0],
        progress: Path | None = None, bound: str = BOUNDS[0]) -> dict:
    """Fit the beta of ``scenario`` at ``eps`` (module doc); the fit's record.

    ``method="monotone"`` (default): the root of the measured violation frequency on active
    steps, ``v(beta) = eps``, under a model that only assumes ``v`` falls with beta
    (:func:`monotone_upper`), resumable from ``progress`` (see :func:`fit_frequency`).
    ``"frequency"``: the same rounds under a logistic model. ``"quantile"``: the split-conformal
    fixed point."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if bound not in BOUNDS:
        raise ValueError(f"bound must be one of {', '.join(BOUNDS)}, got {bound!r}")
    if method == "curve":
        raise ValueError("a curve fit covers every eps of a scenario at once: fit_curve "
                         "(python -m scbf_mujoco.calibration curve SCENARIO)")
    if method in ("frequency", "monotone"):
        return fit_frequency(scenario, eps, episodes, rounds, seed, workers, theta, log, progress, bound, method)
    from ..control import cbf
    from ..episodes.metrics import wilson_interval
    from ..problem.scenario import load

    started = time.perf_counter()
    sc = load(scenario).replace(epsilon=eps)
    beta = cbf.backoff(eps, "gaussian")     # round 0: the quantile a calibrated Gaussian model would have
    low, high = 0.0, math.inf               # betas seen to be below / above their own scores' quantile
    pooled, pooled_violated = np.zeros(0), 0     # the scores of the rounds played at the current beta
    history = []
    for r in range(rounds):
        pairs = chance_pairs(play(sc, "scbf-conformal", calibration_seeds(seed, r, episodes), workers, theta,
                                  beta=beta))
        s = scores(pairs)
        violated = int(np.sum(pairs["realised"][pairs["active"]] < 0))
        pooled, pooled_violated = np.concatenate([pooled, s]), pooled_violated + violated
        n = len(pooled)
        try:
            quantile = conformal_quantile(pooled, eps)
        except ValueError:
            quantile = math.nan
        if math.isnan(quantile):
            proposal = beta          # too few active pairs to say anything at this eps: play again
        else:
            if quantile > beta:          # more than eps of the scores lie above beta: beta is too small
                low = max(low, beta)
            else:
                high = min(high, beta)
            # The scores move with beta (a larger margin makes the robot slower where it is active),
            # so the next beta is the quantile where it lies between the betas seen to be too small
            # and too large, and their midpoint (or twice the too-small one) where it does not.
            if low < quantile < high:
                proposal = quantile
            elif math.isinf(high):
                proposal = 2 * max(low, beta)
            else:
                proposal = (low + high) / 2
        history.append({"round": r, "beta": beta, "active_pairs": len(s), "pooled_pairs": n,
                        "violation_active": pooled_violated / max(n, 1),
                        "violation_active_ci95": list(wilson_interval(pooled_violated, n)), "quantile": quantile,
                        "next_beta": proposal})
        log(f"fit {sc.name} eps = {eps:g}, round {r}: beta {beta:.3f}: {100 * pooled_violated / max(n, 1):.1f}% "
            f"of {n} active pairs violated; quantile {quantile:.3f} -> next beta {proposal:.3f}")
        if proposal != beta:
            pooled, pooled_violated = np.zeros(0), 0
        beta = proposal
    fitted = validated_beta(history)
    return {"scenario": sc.name, "eps": eps, "beta": fitted, "method": "quantile", "last_proposal": beta,
            "variance": "one_step",
            "episodes_per_round": episodes,
            "rounds": history, "seed": seed, "theta": None if theta is None else [float(v) for v in theta],
            "wall_s": time.perf_counter() - started}


def _rounds_played(progress: Path | None, identity: dict) -> list[dict]:
    """The rounds a killed fit of the same identity recorded in ``progress`` (none if it is absent or
    another fit's)."""
    if progress is None or not progress.is_file():
        return []
    try:
        record = json.loads(progress.read_text())
    except (OSError, ValueError):
        return []
    return record.get("rounds", []) if record.get("identity") == identity else []


def round_pairs(played: list[dict], r: int, beta: float, measure, sc, seed: int, episodes: int, workers: int,
                theta: np.ndarray | None) -> tuple[float, np.ndarray, np.ndarray]:
    """Round ``r`` of a fit: (its beta, whether each active pair was violated, each pair's episode),
    from the rounds a killed fit recorded, from ``measure`` or from MuJoCo episodes at ``beta``."""
    if r < len(played):
        violated = np.array(played[r]["violated"], dtype=float)
        episode_of = np.array(played[r].get("episode", np.zeros(violated.size)), dtype=float)
        return float(played[r]["entry"]["beta"]), violated, episode_of
    if measure is not None:
        violated, episode_of = (np.asarray(a, dtype=float) for a in measure(beta, r))
        return beta, violated, episode_of
    pairs = chance_pairs(play(sc, "scbf-conformal", calibration_seeds(seed, r, episodes), workers, theta, beta=beta))
    return beta, (pairs["realised"][pairs["active"]] < 0).astype(float), pairs["episode"][pairs["active"]].astype(float)


def fit_frequency(scenario, eps: float, episodes: int = FIT_EPISODES, rounds: int = ROUNDS, seed: int = 0,
                  workers: int = 1, theta: np.ndarray | None = None, log: Callable[[str], None] = print,
                  progress: Path | None = None, bound: str = BOUNDS[0], method: str = METHODS[0],
                  measure: Callable[[float, int], tuple[np.ndarray, np.ndarray]] | None = None) -> dict:
    """beta with ``v(beta) = eps``, ``v`` the share of active stage-0 pairs whose realised (7a) is
    negative, measured in MuJoCo under the controller with that beta.

    What a controller with back-off beta does where its constraint is active depends on beta
    (measured: the scores of the split-conformal fit move with it, so its quantile is not a fixed
    point), but ``v`` falls with beta. So every round plays ``episodes`` calibration episodes at
    one beta, a model of ``v`` (``method="frequency"``: the logistic
    ``v(beta) = 1 / (1 + exp(-(a + b beta)))``; ``"monotone"``: below) is fitted to every
    active pair of every round so far, and the next round plays the smallest beta at which the
    model's one-sided upper bound (``CONFIDENCE_Z`` standard errors) on v is eps: a promise made
    from a few hundred Bernoulli pairs is held at its upper bound, not at its estimate (measured:
    held at the estimate, 9 of 48 held-out active pairs were violated at eps = 0.1). Round 0
    plays the Gaussian quantile; a step is held within [beta / 2, 2 beta + 0.5] and
    [0, BETA_MAX]. The fitted beta is that bound's root for the model of all rounds.

    ``progress``: a file where every round is recorded as it ends (atomically); a fit killed
    and started again with the same file and settings plays only the rounds it has not, and
    ends with the record of an uninterrupted fit (wall time apart).

    ``bound="episodes"`` (default): the model's standard error clustered by episode (every
    round's episodes are clusters of their own; :func:`logistic_fit`, :func:`monotone_upper`),
    since a generated scenario's active pairs come a layout at a time; ``"pairs"`` treats them
    as independent (the fits made before this was the default).

    ``method="monotone"`` (default): the model of ``v`` is :func:`monotone_upper`'s
    bound, which only assumes that ``v`` falls with beta; a round plays its root
    (:func:`monotone_root`), or 0.75 of the smallest beta played where even that one meets eps,
    or the doubling step where none does. Rounds that play the same beta pool their pairs, so
    the bound tightens where the fit settles. ``measure``: as in :func:`fit_curve`."""
    from ..control import cbf
    from ..episodes.metrics import wilson_interval
    from ..problem.files import write_json
    from ..problem.scenario import load

    started = time.perf_counter()
    sc = load(scenario).replace(epsilon=eps)
    identity = {"scenario": sc.name, "eps": eps, "episodes": episodes, "seed": seed,
                "theta": None if theta is None else [float(v) for v in theta]}
    if bound != LEGACY_FIT[1]:                  # a legacy fit's progress file stays what it was
        identity["bound"] = bound
    if method != LEGACY_FIT[0]:
        identity["model"] = method
    played = _rounds_played(progress, identity)
    beta = float(cbf.backoff(eps, "gaussian"))
    all_betas, all_violated, all_clusters = np.zeros(0), np.zeros(0), np.zeros(0)
    history: list[dict] = []
    root = math.nan
    for r in range(rounds):
        beta, violated, episode_of = round_pairs(played, r, beta, measure, sc, seed, episodes, workers, theta)
        all_betas = np.concatenate([all_betas, np.full(violated.size, beta)])
        all_violated = np.concatenate([all_violated, violated])
        all_clusters = np.concatenate([all_clusters, r * CALIBRATION_EPISODES_PER_ROUND + episode_of])
        clusters = all_clusters if bound == "episodes" else None
        a = b = math.nan
        side, grid, upper = "", np.zeros(0), np.zeros(0)
        proposal = math.nan
        if method == "monotone" and all_violated.size:        # none yet: the step down below
            proposal, root, side, grid, upper = monotone_step(all_betas, all_violated, clusters, eps)
        elif all_violated.size and np.unique(all_betas).size > 1:
            a, b, cov = logistic_fit(all_betas, all_violated, covariance=True, clusters=clusters)
            root = confident_root(a, b, cov, eps) if b < 0 else math.nan
        else:                                  # one beta seen: no slope to fit yet
            root = math.nan
        freq = float(violated.mean()) if violated.size else math.nan
        if not side:                           # no monotone model's step: the logistic root, or a first step
            proposal = root if np.isfinite(root) else first_step(beta, violated, eps)
        proposal = float(np.clip(proposal, max(beta / 2, 0.0), min(2 * beta + 0.5, BETA_MAX)))
        history.append({"round": r, "beta": beta, "active_pairs": int(violated.size),
                        "violations": int(violated.sum()), "violation_active": freq,
                        "violation_active_ci95": list(wilson_interval(int(violated.sum()), int(violated.size))),
                        "root": root, "next_beta": proposal})
        if method == "monotone":
            history[-1]["upper"] = [[float(g), float(u)] for g, u in zip(grid, upper)]
        else:
            history[-1]["logistic"] = [a, b]
        recorded_before = r < len(played)
        if progress is not None and not recorded_before:
            played.append({"entry": history[-1], "violated": [int(v) for v in violated],
                           "episode": [int(e) for e in episode_of]})
            write_json(progress, {"identity": identity, "rounds": played})
        # after the round is on disk: the benchmark's progress bar, refreshed on each line, counts it
        log(f"fit {sc.name} eps = {eps:g}, round {r}: beta {beta:.3f}: {int(violated.sum())} of {violated.size} "
            f"active pairs violated; v(beta) = eps at {root:.3f} -> next beta {proposal:.3f}"
            + (" (recorded before)" if recorded_before else ""))
        beta = proposal
    fitted = float(np.clip(root, 0.0, BETA_MAX)) if np.isfinite(root) else beta
    return {"scenario": sc.name, "eps": eps, "beta": fitted,
            "method": method, "variance": "one_step",
            "bound": bound,
            "episodes_per_round": episodes, "rounds": history, "seed": seed,
            "theta": None if theta is None else [float(v) for v in theta], "wall_s": time.perf_counter() - started}


def curve_epsilons(epsilons: Sequence[float]) -> list[float]:
    """A curve fit's eps, checked: at least one, each in (0, 1), sorted, no repeats."""
    values = sorted({float(e) for e in epsilons})
    if not values or not all(0 < e < 1 for e in values):
        raise ValueError(f"a curve fit needs eps in (0, 1), got {list(epsilons)}")
    return values


def fit_curve(scenario, epsilons: Sequence[float] = CURVE_EPSILONS, episodes: int = FIT_EPISODES,
              rounds: int | None = None, seed: int = 0, workers: int = 1, theta: np.ndarray | None = None,
              log: Callable[[str], None] = print, progress: Path | None = None, bound: str = BOUNDS[0],
              measure: Callable[[float, int], tuple[np.ndarray, np.ndarray]] | None = None) -> dict:
    """One violation curve ``v(beta)`` of ``scenario`` and the beta of every eps in ``epsilons`` on it.

    eps enters the conformal controller only through its beta, so ``v`` (the share of active
    stage-0 pairs whose realised (7a) is negative, with the back-off beta) is one function of
    beta for a scenario, whatever eps the beta is meant for. A per-eps fit
    (:func:`fit_frequency`) learns it again for every eps from its own rounds, and a single
    round in which a few episodes hold most of the violations (measured: crossing, beta 2.183,
    40 of 150 pairs in one round and 4 of 209 in another at the same beta) holds that fit's root
    above it. Here every round adds to one monotone model (:func:`monotone_upper`, clustered
    by episode with ``bound="episodes"``): round ``r`` plays the next beta
    (:func:`monotone_step`) of ``epsilons[r % len(epsilons)]`` from every pair so far (round 0:
    the Gaussian quantile of the smallest eps), on ``episodes`` fresh calibration episodes. The
    fitted beta of each eps is that model's root after the last round (where no played beta
    meets that eps, the step the model would play next). A step is held within [0, BETA_MAX]
    only: the next round's eps is another than this one's. ``rounds``: default ``CURVE_ROUNDS_PER_EPS`` per eps.
    ``progress``: as in :func:`fit_frequency` (a killed fit resumes; the record is the same).
    ``measure(beta, r)``: round ``r``'s active pairs at ``beta``, whether each was violated and
    its episode (default: MuJoCo episodes of ``scbf-conformal``; a known curve for a Monte Carlo
    check of the schedule)."""
    from ..control import cbf
    from ..episodes.metrics import wilson_interval
    from ..problem.files import write_json
    from ..problem.scenario import load

    if bound not in BOUNDS:
        raise ValueError(f"bound must be one of {', '.join(BOUNDS)}, got {bound!r}")
    targets = curve_epsilons(epsilons)
    rounds = CURVE_ROUNDS_PER_EPS * len(targets) if rounds is None else int(rounds)
    if rounds < 1:
        raise ValueError(f"a curve fit needs at least one round, got {rounds}")
    started = time.perf_counter()
    sc = load(scenario)
    identity = {"scenario": sc.name, "curve": targets, "episodes": episodes, "seed": seed, "bound": bound,
                "theta": None if theta is None else [float(v) for v in theta]}
    played = _rounds_played(progress, identity)
    betas, violations, clusters = np.zeros(0), np.zeros(0), np.zeros(0)
    beta = float(cbf.backoff(targets[0], "gaussian"))
    history: list[dict] = []

    def step(eps: float) -> tuple[float, float, str, np.ndarray, np.ndarray]:
        """The model's next beta for eps, its root, side, grid and bound (no pair yet: a first step)."""
        if not violations.size:
            return first_step(beta, violations, eps), math.nan, "above", np.zeros(0), np.zeros(0)
        return monotone_step(betas, violations, clusters if bound == "episodes" else None, eps)

    for r in range(rounds):
        target = targets[r % len(targets)]
        beta, violated, episode_of = round_pairs(played, r, beta, measure, sc, seed, episodes, workers, theta)
        betas = np.concatenate([betas, np.full(violated.size, beta)])
        violations = np.concatenate([violations, violated])
        clusters = np.concatenate([clusters, r * CALIBRATION_EPISODES_PER_ROUND + episode_of])
        upcoming = targets[(r + 1) % len(targets)]
        proposal = float(np.clip(step(upcoming)[0], 0.0, BETA_MAX))
        history.append({"round": r, "eps": target, "beta": beta, "active_pairs": int(violated.size),
                        "violations": int(violated.sum()),
                        "violation_active": float(violated.mean()) if violated.size else math.nan,
                        "violation_active_ci95": list(wilson_interval(int(violated.sum()), int(violated.size))),
                        "next_eps": upcoming, "next_beta": proposal})
        recorded_before = r < len(played)
        if progress is not None and not recorded_before:
            played.append({"entry": history[-1], "violated": [int(v) for v in violated],
                           "episode": [int(e) for e in episode_of]})
            write_json(progress, {"identity": identity, "rounds": played})
        log(f"curve {sc.name}, round {r} (eps {target:g}): beta {beta:.3f}: {int(violated.sum())} of "
            f"{violated.size} active pairs violated -> next beta {proposal:.3f} (eps {upcoming:g})"
            + (" (recorded before)" if recorded_before else ""))
        history[-1].update(violated=[int(v) for v in violated], episode=[int(e) for e in episode_of])
        beta = proposal
    fitted, sides = {}, {}
    for eps in targets:
        proposal, root, side, final_grid, final_upper = step(eps)
        fitted[f"{eps:g}"] = float(np.clip(root if np.isfinite(root) else proposal, 0.0, BETA_MAX))
        sides[f"{eps:g}"] = side
    return {"scenario": sc.name, "epsilons": targets, "betas": fitted, "sides": sides,
            "method": "curve", "variance": "one_step", "bound": bound,
            "upper": [[float(g), float(u)] for g, u in zip(final_grid, final_upper)],
            "episodes_per_round": episodes, "rounds": history, "seed": seed,
            "theta": None if theta is None else [float(v) for v in theta], "wall_s": time.perf_counter() - started}


def curve_beta(record: dict, eps: float) -> float:
    """The beta of ``eps`` on a curve fit's record (:func:`fit_curve`): its fitted beta for one of
    its eps, and for another eps the root of the same model of its rounds (an error where no
    played beta meets that eps)."""
    for key, beta in record["betas"].items():
        if math.isclose(float(key), eps):
            return float(beta)
    rounds = record["rounds"]
    betas = np.concatenate([np.full(len(r["violated"]), r["beta"]) for r in rounds])
    violated = np.concatenate([np.asarray(r["violated"], dtype=float) for r in rounds])
    clusters = np.concatenate([r["round"] * CALIBRATION_EPISODES_PER_ROUND + np.asarray(r["episode"], dtype=float)
                               for r in rounds])
    if violated.size:
        _, root, side, _, _ = monotone_step(betas, violated, clusters if record["bound"] == "episodes" else None, eps)
        if side != "above":
            return float(np.clip(root, 0.0, BETA_MAX))
    raise ValueError(f"the curve fit of {record.get('scenario')} (eps {', '.join(record['betas'])}) played no beta "
                     f"that meets eps = {eps:g}: fit it with this eps among its epsilons")


def validated_beta(history: list[dict]) -> float:
    """The fitted beta of a fit's rounds: the smallest beta that a round played and found at or above
    the conformal quantile of its own scores (the guarantee then holds for the closed loop that
    produced them: P[s <= beta] >= P[s <= quantile] >= 1 - eps); the last proposal, unvalidated,
    only where no round was."""
    validated = [r["beta"] for r in history if np.isfinite(r["quantile"]) and r["quantile"] <= r["beta"]]
    return min(validated) if validated else history[-1]["next_beta"]


def study_cell(scenario, controller: str, eps: float, seeds: list[int], workers: int, beta: float | None = None,
               theta: np.ndarray | None = None) -> dict:
    """One row of the calibration study: ``controller`` on ``scenario`` at ``eps`` (module doc)."""
    from ..problem.scenario import load

    started = time.perf_counter()
    sc = load(scenario).replace(epsilon=eps)
    options = {} if beta is None else {"beta": beta}
    row = cell_row(sc, controller, beta, play(sc, controller, seeds, workers, theta, **options))
    row["wall_s"] = time.perf_counter() - started
    return row


def cell_row(scenario, controller: str, beta: float | None, episodes: list) -> dict:
    """The study row of ``controller``'s ``episodes`` on ``scenario`` (its eps the cell's), without
    its wall time."""
    from ..episodes.metrics import clustered_interval, summarise, wilson_interval

    sc, eps = scenario, scenario.epsilon
    pairs = chance_pairs(episodes)
    by_episode = active_counts_by_episode(pairs, len(episodes))
    violated = pairs["realised"] < 0
    n_all, v_all = violated.size, int(violated.sum())
    n_act, v_act = int(pairs["active"].sum()), int((violated & pairs["active"]).sum())
    met = pairs["active"] & ~pairs["slack_used"]          # the plan met (21d) without its slack
    n_met, v_met = int(met.sum()), int((violated & met).sum())
    moving = pairs["active"] & (pairs["speed"] >= MOVING_SPEED)    # the rest: held near rest by the constraint
    n_mov, v_mov = int(moving.sum()), int((violated & moving).sum())
    metrics = summarise(episodes)
    row = {"controller": controller, "scenario": sc.name, "eps": eps, "beta": beta, "episodes": len(episodes),
           "pairs": n_all, "violations_all": v_all, "violation_all": v_all / n_all,
           "violation_all_ci95": list(wilson_interval(v_all, n_all)),
           "active_pairs": n_act, "violations_active": v_act,
           "violation_active": v_act / n_act if n_act else float("nan"),
           "violation_active_ci95": list(wilson_interval(v_act, n_act)),
           "active_pairs_met": n_met, "violations_active_met": v_met,
           "violation_active_met": v_met / n_met if n_met else float("nan"),
           "violation_active_met_ci95": list(wilson_interval(v_met, n_met)),
           "active_pairs_slack": n_act - n_met, "violations_active_slack": v_act - v_met,
           "active_pairs_moving": n_mov, "violations_active_moving": v_mov,
           "violation_active_moving": v_mov / n_mov if n_mov else float("nan"),
           "violation_active_moving_ci95": list(wilson_interval(v_mov, n_mov)),
           "active_pairs_by_episode": by_episode[0], "violations_active_by_episode": by_episode[1],
           "violation_active_ci95_episodes": list(clustered_interval(by_episode[1], by_episode[0]))}
    keep = ("failure_rate", "failure_rate_ci95", "success_rate", "success_rate_ci95", "time_to_goal",
            "final_distance", "tracking_rmse", "solver_health")
    row.update({k: metrics[k] for k in keep if k in metrics})
    return row


def active_counts_by_episode(pairs: dict[str, np.ndarray], episodes: int) -> tuple[list[int], list[int]]:
    """Per episode of the ``episodes`` that gave ``pairs`` (:func:`chance_pairs`), its active pairs
    and how many of them were violated: a generated scenario's pairs come in clusters (one layout
    per episode), and an interval that treats them as independent is too narrow
    (:func:`~scbf_mujoco.episodes.metrics.clustered_interval`)."""
    act = pairs["active"]
    episode = pairs["episode"][act].astype(int)
    active = np.bincount(episode, minlength=episodes)
    violated = np.bincount(episode, weights=(pairs["realised"][act] < 0).astype(float), minlength=episodes)
    return [int(n) for n in active], [int(v) for v in violated]


def pooled_cell(rows: list[dict]) -> dict:
    """A learned controller's study row: every learning seed's pairs and episodes counted together
    (the violation and failure frequencies with their Wilson intervals), the task metrics averaged
    over the seeds, and each seed's own row under ``per_seed``."""
    from ..episodes.metrics import wilson_interval

    def count(row: dict, total: str, frequency: str) -> int:
        return int(round(row[frequency] * row[total]))

    n_all = sum(r["pairs"] for r in rows)
    v_all = sum(count(r, "pairs", "violation_all") for r in rows)
    n_act = sum(r["active_pairs"] for r in rows)
    v_act = sum(count(r, "active_pairs", "violation_active") for r in rows if r["active_pairs"])
    episodes = sum(r["episodes"] for r in rows)
    failures = sum(count(r, "episodes", "failure_rate") for r in rows)
    first = rows[0]
    out = {"controller": first["controller"], "scenario": first["scenario"], "eps": first["eps"],
           "beta": first["beta"], "learning_seeds": [r["learning_seed"] for r in rows], "episodes": episodes,
           "pairs": n_all, "violations_all": v_all, "violation_all": v_all / n_all if n_all else float("nan"),
           "violation_all_ci95": list(wilson_interval(v_all, n_all)), "active_pairs": n_act,
           "violations_active": v_act, "violation_active": v_act / n_act if n_act else float("nan"),
           "violation_active_ci95": list(wilson_interval(v_act, n_act)), "failure_rate": failures / episodes,
           "failure_rate_ci95": list(wilson_interval(failures, episodes))}
    if all("active_pairs_met" in r for r in rows):
        n_met = sum(r["active_pairs_met"] for r in rows)
        v_met = sum(r["violations_active_met"] for r in rows)
        out.update(active_pairs_met=n_met, violations_active_met=v_met,
                   violation_active_met=v_met / n_met if n_met else float("nan"),
                   violation_active_met_ci95=list(wilson_interval(v_met, n_met)),
                   active_pairs_slack=n_act - n_met, violations_active_slack=v_act - v_met)
    if all("active_pairs_moving" in r for r in rows):
        n_mov = sum(r["active_pairs_moving"] for r in rows)
        v_mov = sum(r["violations_active_moving"] for r in rows)
        out.update(active_pairs_moving=n_mov, violations_active_moving=v_mov,
                   violation_active_moving=v_mov / n_mov if n_mov else float("nan"),
                   violation_active_moving_ci95=list(wilson_interval(v_mov, n_mov)))
    if all("active_pairs_by_episode" in r for r in rows):
        from ..episodes.metrics import clustered_interval

        out["active_pairs_by_episode"] = [n for r in rows for n in r["active_pairs_by_episode"]]
        out["violations_active_by_episode"] = [v for r in rows for v in r["violations_active_by_episode"]]
        out["violation_active_ci95_episodes"] = list(clustered_interval(out["violations_active_by_episode"],
                                                                        out["active_pairs_by_episode"]))
    if all("success_rate" in r for r in rows):
        successes = sum(count(r, "episodes", "success_rate") for r in rows)
        out["success_rate"] = successes / episodes
        out["success_rate_ci95"] = list(wilson_interval(successes, episodes))
    for key in ("time_to_goal", "final_distance", "tracking_rmse"):
        if all(key in r for r in rows):
            values = np.array([r[key] for r in rows], dtype=float)
            out[key] = float(np.mean(values[np.isfinite(values)])) if np.isfinite(values).any() else float("nan")
    out["wall_s"] = float(sum(r.get("wall_s", 0.0) for r in rows))
    out["per_seed"] = rows
    return out


def cell_epsilons(scenario, learned: bool, epsilons: Sequence[float]) -> list[float]:
    """The eps a study row is calibrated at: every one of ``epsilons``, or for a learned theta
    only the scenario's own eps (the one its theta was learned for)."""
    return [float(scenario.epsilon)] if learned else [float(e) for e in epsilons]


def fit_path(out: Path, scenario: str, eps: float) -> Path:
    return out / "calibration" / "fits" / f"{scenario}-eps-{eps:g}.json"


def cell_file(out: Path, scenario: str, row: str, eps: float) -> Path:
    """Where the calibration study keeps its cell of (scenario, row, eps)."""
    return out / "calibration" / scenario / f"{row}-eps-{eps:g}.json"


def rounds_path(fit_file: Path) -> Path:
    """Where a fit writing ``fit_file`` records its rounds as they end (removed once it is whole)."""
    return fit_file.with_name(fit_file.stem + ".rounds.json")


def curve_path(out: Path, scenario: str) -> Path:
    return out / "calibration" / "fits" / f"{scenario}-curve.json"


def cached_fit(out: Path, scenario, eps: float, episodes: int, workers: int, log: Callable[[str], None],
               rounds: int | None = None, method: str = METHODS[0], bound: str = BOUNDS[0],
               epsilons: Sequence[float] = CURVE_EPSILONS) -> dict:
    """The conformal fit of (scenario, eps) under ``out``, fitted now when there is none; a fit
    found there by another method or bound is an error, not a silent substitute. With
    ``method="curve"`` the scenario's one curve, fitted over ``epsilons`` where there is none, its
    record with ``beta`` that of ``eps`` (:func:`curve_beta`); ``rounds``: default the method's."""
    from ..problem.files import write_json
    from ..problem.scenario import load

    sc = load(scenario)
    path = curve_path(out, sc.name) if method == "curve" else fit_path(out, sc.name, eps)
    if path.is_file():
        record = json.loads(path.read_text())
        found = (record.get("method", LEGACY_FIT[0]), record.get("bound", LEGACY_FIT[1]))
        if found != (method, bound):
            raise FitMismatchError(f"{path} is a fit by method {found[0]}, bound {found[1]}; this run asks for "
                             f"{method}, {bound} (give another --out, or remove the file to refit)")
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        progress = rounds_path(path)
        if method == "curve":
            record = fit_curve(sc, epsilons, episodes, rounds, workers=workers, log=log, progress=progress,
                               bound=bound)
        else:
            record = fit(sc, eps, episodes=episodes, rounds=ROUNDS if rounds is None else rounds, workers=workers,
                         log=log, progress=progress, method=method, bound=bound)
        write_json(path, record)
        progress.unlink(missing_ok=True)
    return {**record, "beta": curve_beta(record, eps)} if method == "curve" else record


def study(out: Path, scenarios: Sequence, controllers: Sequence[str], epsilons: Sequence[float], episodes: int,
          seed: int, workers: int, fit_episodes: int = FIT_EPISODES, log: Callable[[str], None] = print,
          on_cell: Callable[[], None] | None = None, code_version: str | None = None,
          fit_rounds: int | None = None, fit_method: str = METHODS[0], fit_bound: str = BOUNDS[0],
          learned: Callable[[object, str], tuple[str, dict[int, np.ndarray]] | None] | None = None) -> list[dict]:
    """Every (controller, scenario, eps) cell, one atomic file each under ``out/calibration/``
    (resumable); the conformal controller's fits are cached beside them. ``scenarios``: names or
    :class:`~scbf_mujoco.problem.scenario.Scenario` objects (e.g. with shortened episodes);
    ``code_version`` is written into each new cell, and ``on_cell()`` is called as each new cell
    ends (not for those found on disk). ``learned(scenario, row)``: for a row whose
    theta is learned, its controller and theta per learning seed (None for any other row); such a
    row is calibrated at the scenario's eps, a file per seed and the seeds pooled
    (:func:`pooled_cell`)."""
    from ..episodes.seeds import evaluation_seeds
    from ..problem.files import write_json
    from ..problem.scenario import load

    folder = out / "calibration"
    folder.mkdir(parents=True, exist_ok=True)
    seeds = evaluation_seeds(seed, episodes)

    def cell(path: Path, scenario, controller: str, eps: float, beta: float | None, theta=None,
             row_name: str | None = None, learning_seed: int | None = None) -> dict:
        if path.is_file():
            return json.loads(path.read_text())
        row = study_cell(scenario, controller, eps, seeds, workers, beta, theta)
        if row_name is not None:
            row["controller"], row["learning_seed"] = row_name, learning_seed
        if code_version is not None:
            row["code_version"] = code_version
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, row)
        seed_text = "" if learning_seed is None else f" (learning seed {learning_seed})"
        log(f"calibration {scenario.name} / {row['controller']}{seed_text} eps = {eps:g}: "
            f"{100 * row['violation_active']:.1f}% "
            f"of {row['active_pairs']} active pairs violated "
            f"({100 * row['violation_active_ci95'][0]:.1f}-{100 * row['violation_active_ci95'][1]:.1f}%), "
            f"failures {100 * row['failure_rate']:.0f}%")
        return row

    rows = []
    for scenario in map(load, scenarios):
        for controller in controllers:
            source = learned(scenario, controller) if learned is not None else None
            for eps in cell_epsilons(scenario, source is not None, epsilons):
                path = cell_file(out, scenario.name, controller, eps)
                if path.is_file():
                    rows.append(json.loads(path.read_text()))
                else:
                    base = controller if source is None else source[0]
                    beta = None
                    if base == "scbf-conformal":
                        beta = cached_fit(out, scenario, eps, fit_episodes, workers, log, fit_rounds, fit_method,
                                          fit_bound, epsilons=epsilons)["beta"]
                    if source is None:
                        rows.append(cell(path, scenario, controller, eps, beta))
                    else:
                        per_seed = [cell(path.with_name(f"{path.stem}-seed-{s}.json"), scenario, base, eps, beta,
                                         theta, row_name=controller, learning_seed=s)
                                    for s, theta in source[1].items()]
                        row = pooled_cell(per_seed)
                        if code_version is not None:
                            row["code_version"] = code_version
                        write_json(path, row)
                        rows.append(row)
                    if on_cell is not None:
                        on_cell()
    return rows
