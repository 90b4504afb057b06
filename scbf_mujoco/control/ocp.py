"""The stochastic parameterized CBF-MPC (21) as a CasADi NLP with optimal-control structure.

Decision variables, ordered stage by stage as FATROP wants them:
``s_0, w_0, s_1, w_1, ..., s_N`` with the stage state ``s_k = [x_k (3), vech(Sigma_k) (6)]``
and the stage control ``w_k = [u_bar_k (2), delta_k (n_slack)]``. Every constraint
involves one stage only: the CBF (7a) uses ``x_{k+1} = f(x_k, u_k)`` written out
in terms of stage k, and ``C_i`` of (20) likewise.

Pre-stabilising feedback (21b), (23): the applied input is
``u_k = u_bar_k + K_theta e_k`` with ``K_theta = K + K_hat`` and ``e_k`` the pose
error expressed in the reference's own frame, ``e = [R(psi_ref)^T (p - p_ref), psi - psi_ref]``.
In that frame the unicycle's linearisation (24b) does not depend on the
reference heading, so the single time-invariant K of (23) is the right gain
along a whole (curved) path; in world coordinates it would be right for one
heading only. The input bounds (21e) hold for the applied input.

Parameters ``p = [x0 (3), x_ref (3 (N+1)), u_ref (2 N), obstacles (6 M), beta, theta]``: theta
last, so its sensitivities are the trailing columns; the back-off coefficient beta of (13),
(19) or of a conformal fit is a parameter, so that one compiled NLP serves every beta.

The variance in (21d): ``variance = "paper"`` takes (18b), ``C_i Sigma_k C_i^T`` with C of (20);
``"one_step"`` the variance of the condition (7a) itself (:func:`scbf_mujoco.control.cbf.condition_std`),
which is not zero at stage 0. The obstacles are run-time parameters,
``M = max_obstacles`` slots of ``[cx, cy, vx, vy, r, active]`` (centre now, velocity,
the radius the controller is given, 1 for a used slot): one compiled NLP serves every layout.
The CBF of stage k uses the centre predicted for stage k, ``c + k Ts v`` (a constant-velocity
obstacle). An unused slot (active = 0) has the constant row ``1 >= 0`` in place of (21d): never
active, zero derivatives, and its slack sits at its bound with multiplier p^i (strictly
complementary), so neither the solve nor the sensitivity (34) sees it.

Slacks of (21d), (21f): one per obstacle and stage with per-obstacle theta (the paper's
p^i delta^i); with shared theta one per stage, common to all the slots' rows (an exact
L-infinity penalty: it covers the largest violation), so that the stage control stays
``[u_bar, delta]`` (3 entries) however many slots there are: the Riccati recursion's cost
grows with the cube of the stage size.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..problem.scenario import VARIANCES, Scenario
from ..sim.geometry import reference_error, reference_rotation
from . import cbf
from .dynamics import NU, NX, disturbed_step, lqr_gain, noise_gain, reference_frame_linearisation
from .theta import ThetaLayout, theta_layout

NS = NX + 6          # stage state: pose + the 6 entries of the symmetric Sigma
SAFETY_KINDS = ("scbf", "cbf", "distance")   # the paper's; the benchmark's two deterministic baselines
OBSTACLE_FIELDS = ("cx", "cy", "vx", "vy", "radius", "active")
NO = len(OBSTACLE_FIELDS)
TRIU = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def sym_from_vech(v) -> ca.SX:
    """Symmetric 3x3 matrix from its 6 upper-triangle entries."""
    return ca.vertcat(ca.horzcat(v[0], v[1], v[2]), ca.horzcat(v[1], v[3], v[4]), ca.horzcat(v[2], v[4], v[5]))


def vech(S) -> ca.SX:
    return ca.vertcat(*[S[i, j] for i, j in TRIU])


def vech_to_matrix(v: np.ndarray) -> np.ndarray:
    """Numeric version of :func:`sym_from_vech`; works on (..., 6) arrays."""
    v = np.asarray(v)
    out = np.zeros(v.shape[:-1] + (3, 3))
    if v.shape[-1] == 0:            # a deterministic controller carries no covariance
        return out
    for n, (i, j) in enumerate(TRIU):
        out[..., i, j] = v[..., n]
        out[..., j, i] = v[..., n]
    return out


@dataclass(frozen=True)
class Theta:
    """theta split into the symbols each part of (21) uses."""

    Q: ca.SX
    R: ca.SX
    P: ca.SX
    K_hat: ca.SX
    Lambda: ca.SX
    d_bar: ca.SX
    M: ca.SX
    kappa: list                  # per obstacle slot (shared theta: the same symbols in every slot)
    radius: ca.SX                # per_obstacle: the believed radii; shared: [scale, margin]
    shared: bool

    def believed_radius(self, slot: int, given):
        """The radius the CBF of a slot uses (h_a of eq. 7), from the radius the slot is given."""
        if self.shared:
            return self.radius[0] * given + self.radius[1]
        return self.radius[slot]


def split_theta(theta: ca.SX, lay: ThetaLayout, n_obs: int) -> Theta:
    part = {g: theta[lay.index(g).tolist()] for g in ("Q", "R", "P", "K_hat", "Lambda", "d_bar", "M")}
    kappa_idx = lay.index("kappa")
    if lay.shared:
        kappa = [theta[kappa_idx.tolist()]] * n_obs
    else:
        p_terms = len(kappa_idx) // max(n_obs, 1)
        kappa = [theta[kappa_idx[o * p_terms:(o + 1) * p_terms].tolist()] for o in range(n_obs)]
    radius = theta[lay.index("radius").tolist()] if n_obs else ca.SX(0, 1)
    return Theta(Q=part["Q"], R=part["R"], P=part["P"], K_hat=ca.reshape(part["K_hat"], 3, 2).T,
                 Lambda=part["Lambda"], d_bar=part["d_bar"], M=part["M"], kappa=kappa, radius=radius,
                 shared=lay.shared)


@dataclass(frozen=True)
class Ocp:
    """The NLP of (21) with everything a solver and a sensitivity analysis need."""

    scenario: Scenario
    horizon: int
    beta: float                 # the back-off packed into p by default
    footprint: float
    theta_layout: ThetaLayout
    K: np.ndarray               # LQR gain of eq. (23), applied to the reference-frame error
    w: ca.MX                    # decision variables
    p: ca.MX                    # parameters
    f: ca.MX                    # cost (21a)
    g: ca.MX                    # constraints (21b)-(21f)
    lbg: np.ndarray
    ubg: np.ndarray
    equality: np.ndarray        # which rows of g are equalities
    safety: str                 # SAFETY_KINDS: the paper's (21d) or a deterministic baseline
    n_obs: int                  # obstacle slots, M
    n_slack: int                # slacks per stage: M (per-obstacle theta) or 1 (shared)
    state_index: np.ndarray     # (N+1, NS) positions of s_k in w (NX without a covariance)
    control_index: np.ndarray   # (N, NU + n_slack) positions of w_k in w
    theta_offset: int           # theta = p[theta_offset:]
    outputs: ca.Function        # (w, p) -> poses (N+1,3), applied inputs (N,2), vech Sigma (N+1,6), slacks
    initial_guess: ca.Function  # p -> w from a closed-loop rollout of the nominal model
    variance: str = "paper"     # VARIANCES of the scenario module: what the back-off multiplies
    cbf_index: np.ndarray | None = None   # (N, M) rows of g holding (21d), per stage and slot
    chance: ca.Function | None = None     # (w, p) -> planned (7a) (N, M), its standard deviation (N, M)
    condition0: ca.Function | None = None  # (x0, x1, p) -> (7a) of stage 0 per slot (M,), at any x1

    def pack_parameters(self, x0: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray, obstacles: np.ndarray,
                        theta: np.ndarray, beta: float | None = None) -> np.ndarray:
        """p = [x0, x_ref (N+1 poses), u_ref (N inputs), obstacle slots (M, 6), beta, theta], the inverse
        of :meth:`unpack_parameters` (beta: default the Ocp's)."""
        beta = self.beta if beta is None else beta
        return np.concatenate([x0, x_ref.reshape(-1), u_ref.reshape(-1), obstacles.reshape(-1), [beta], theta])

    def unpack_parameters(self, p):
        """(x0 (3,), x_ref, u_ref, obstacle slots, beta, theta) of a parameter vector, NumPy or CasADi.

        NumPy parts come back in the layout :meth:`pack_parameters` takes them: x_ref (N+1, 3),
        u_ref (N, 2), obstacles (M, 6); CasADi ones transposed (one column per stage or slot)."""
        N, M = self.horizon, self.n_obs
        end_x, end_u = NX + NX * (N + 1), NX + NX * (N + 1) + NU * N
        x0, x_ref, u_ref = p[:NX], p[NX:end_x], p[end_x:end_u]
        obstacles, beta, theta = p[end_u:self.theta_offset - 1], p[self.theta_offset - 1], p[self.theta_offset:]
        if isinstance(p, np.ndarray):
            return x0, x_ref.reshape(N + 1, NX), u_ref.reshape(N, NU), obstacles.reshape(M, NO), float(beta), theta
        return (x0, ca.reshape(x_ref, NX, N + 1), ca.reshape(u_ref, NU, N), ca.reshape(obstacles, NO, M), beta,
                theta)


@dataclass(frozen=True)
class StageFunctions:
    """One stage of (21) as SX functions of their own symbols: the NLP calls them per stage, so
    generated code holds each stage derivative once, not N times."""

    stage: ca.Function        # (x, vech Sigma, u_bar, delta, x_ref, obstacles, t_k, beta, theta) -> x+, Sigma+, u, rows
    stage_first: ca.Function  # the same with Sigma = 0
    stage_chance: ca.Function  # the same inputs -> (7a) per slot, the standard deviation the back-off multiplies
    condition: ca.Function    # (x, any next pose, obstacles, t_k, theta) -> (7a) per slot
    stage_cost: ca.Function   # (x, vech Sigma, u_bar, delta, x_ref, u_ref, theta, k) -> gamma^k (L + phi + p delta)
    terminal: ca.Function     # (x, x_ref, theta) -> T_theta


def build_ocp(scenario: Scenario, horizon: int, backoff: str, footprint: float, safety: str = "scbf",
              variance: str = "paper", beta: float | None = None) -> Ocp:
    """Formulate (21) for a scenario.

    Args:
        scenario: the task and controller settings (``max_obstacles`` slots, theta's layout).
        horizon: N.
        backoff: "cantelli" (13), "gaussian" (19) or "conformal" (a fitted ``beta``, required).
        footprint: the robot's footprint radius (m), added to every believed radius.
        safety: "scbf", the paper's (21d); or a deterministic baseline with the same cost,
            horizon, feedback and bounds but no covariance in the stage state: "cbf", the
            discrete CBF with the linear class-K function ``baselines.cbf_gamma h`` (Zeng et
            al. 2021), or "distance", ``h(x_{k+1}) >= 0`` at every stage (MPC-DC).
        variance: "paper" (18b) or "one_step" (the variance of (7a) itself, module doc).
        beta: the back-off coefficient packed into p by default (default: that of ``backoff``).

    Returns:
        The :class:`Ocp`: an MX graph of calls to the per-stage SX functions (solvers expand it).
    """
    if safety not in SAFETY_KINDS:
        raise ValueError(f"safety must be one of {', '.join(SAFETY_KINDS)}, got {safety!r}")
    if variance not in VARIANCES:
        raise ValueError(f"variance must be one of {', '.join(VARIANCES)}, got {variance!r}")
    lay = theta_layout(scenario)
    if beta is None:                        # the deterministic baselines have no back-off
        beta = cbf.backoff(scenario.epsilon, backoff) if safety == "scbf" else 0.0
    cc = scenario.controller
    A_r, B_r = reference_frame_linearisation(scenario.Ts, cc.lqr_speed)
    K, _ = lqr_gain(A_r, B_r, np.diag(cc.lqr_Q), np.diag(cc.lqr_R))       # eq. (23)-(24)
    stages = stage_functions(scenario, lay, K, footprint, safety, variance)
    return _assemble(scenario, horizon, lay, K, float(beta), footprint, stages, safety, variance)


def stage_functions(scenario: Scenario, lay: ThetaLayout, K: np.ndarray, footprint: float,
                    safety: str = "scbf", variance: str = "paper") -> StageFunctions:
    """The stage functions of (21b)-(21d), (22), (25), (26) with the pre-stabilising gain K (23)
    (``safety``, ``variance``: see :func:`build_ocp`)."""
    stochastic = safety == "scbf"
    beta = ca.SX.sym("beta")
    Ts = scenario.Ts
    n_obs = scenario.controller.max_obstacles
    cc = scenario.controller
    slack_penalty = cc.slack_penalty
    gamma = cc.gamma
    theta = ca.SX.sym("theta", lay.size)
    th = split_theta(theta, lay, n_obs)
    K_theta = ca.DM(K) + th.K_hat
    Lambda = ca.diag(th.Lambda)

    xs, Ss = ca.SX.sym("x", NX), ca.SX.sym("S", 6 if stochastic else 0)
    ubar, delta = ca.SX.sym("ubar", NU), ca.SX.sym("delta", slack_count(n_obs, lay))
    xr = ca.SX.sym("xr", NX)
    obs, t_k = ca.SX.sym("obstacles", NO, n_obs), ca.SX.sym("t_k")
    err = reference_error(xs, xr)
    u_applied = ubar + K_theta @ err
    x_next = disturbed_step(xs, u_applied, th.d_bar, Ts)                    # eq. (21b)
    A_cl = ca.jacobian(x_next, xs)                                          # eq. (22), feedback included
    G = noise_gain(xs, u_applied, th.d_bar, Ts, scenario.controller.noise_speed_floor)   # (21c), speed floored
    Sigma = sym_from_vech(Ss) if stochastic else ca.SX.zeros(3, 3)
    Sigma_next = A_cl @ Sigma @ A_cl.T + G @ Lambda @ G.T                  # eq. (21c)
    gamma_cbf = scenario.baselines.cbf_gamma
    cbf_rows, conditions, stds, given = [], [], [], []
    x_given = ca.SX.sym("x_given", NX)
    for i in range(n_obs):
        center, velocity, active = obs[0:2, i], obs[2:4, i], obs[5, i]
        c_k, c_next = center + t_k * velocity, center + (t_k + Ts) * velocity         # predicted centres
        safe_radius = th.believed_radius(i, obs[4, i]) + footprint                  # + robot footprint
        slack = delta[0] if lay.shared else delta[i]
        if safety == "distance":
            row = cbf.safety(x_next, c_next, safe_radius) + slack                   # h(x_{k+1}) >= 0
        elif safety == "cbf":
            row = cbf.cbf(xs, x_next, c_k, safe_radius, [gamma_cbf], c_next) + slack  # (7a), linear class-K
        else:
            value = cbf.cbf(xs, x_next, c_k, safe_radius, th.kappa[i], c_next)      # eq. (7a)
            if variance == "one_step":
                std = cbf.condition_std(xs, x_next, c_k, safe_radius, th.kappa[i], A_cl, Sigma, G, Lambda, c_next)
            else:
                C = cbf.cbf_gradient(xs, x_next, c_k, safe_radius, th.kappa[i], c_next)  # eq. (20)
                std = cbf.paper_std(C, Sigma)                                        # (18b)
            row = value + slack - beta * std                                             # eq. (21d) >= 0
            conditions.append(value)
            stds.append(std)
            given.append(cbf.cbf(xs, x_given, c_k, safe_radius, th.kappa[i], c_next))
        cbf_rows.append(active * row + (1 - active))
    inputs = [xs, Ss, ubar, delta, xr, obs, t_k, beta, theta]
    stage = ca.Function("stage", inputs,
                        [x_next, vech(Sigma_next) if stochastic else ca.SX(0, 1), u_applied, ca.vertcat(*cbf_rows)])
    stage_chance = ca.Function("stage_chance", inputs, [ca.vertcat(*conditions), ca.vertcat(*stds)])
    condition = ca.Function("condition", [xs, x_given, obs, t_k, theta], [ca.vertcat(*given)])
    # With Sigma_hat = 0 (the paper's choice) the first stage takes the constant, which keeps its
    # (zero) back-off away from the square root's floor, where the curvature would be ~1e15.
    stage_first = ca.Function("stage_first", [xs, ubar, delta, xr, obs, t_k, beta, theta],
                              stage(xs, ca.DM.zeros(Ss.numel()), ubar, delta, xr, obs, t_k, beta, theta))
    # Stage cost gamma^k (L_theta + phi_theta + p^T delta), eq. (21a), (25), (26).
    ur, k_sym = ca.SX.sym("ur", NU), ca.SX.sym("k")
    du = u_applied - ur
    L = err.T @ ca.diag(th.Q) @ err + du.T @ ca.diag(th.R) @ du                   # L_theta, eq. (25)
    # The Hessian of L in x is T^T 2Q T, T the rotation into the reference frame, and
    # trace(T^T 2Q T M Sigma) = trace(2Q M T Sigma T^T): eq. (26).
    T = reference_rotation(xr[2])
    phi = ca.trace(2 * ca.diag(th.Q) @ ca.diag(th.M) @ T @ Sigma @ T.T)
    stage_cost = ca.Function("stage_cost", [xs, Ss, ubar, delta, xr, ur, theta, k_sym],
                             [gamma ** k_sym * (L + phi + slack_penalty * ca.sum1(delta))])
    terminal = ca.Function("terminal", [xs, xr, theta],
                           [(lambda e: e.T @ ca.diag(th.P) @ e)(reference_error(xs, xr))])
    return StageFunctions(stage=stage, stage_first=stage_first, stage_chance=stage_chance, condition=condition,
                          stage_cost=stage_cost, terminal=terminal)


def slack_count(n_obs: int, lay: ThetaLayout) -> int:
    """Slacks per stage (module doc)."""
    return min(n_obs, 1) if lay.shared else n_obs


def _assemble(scenario: Scenario, N: int, lay: ThetaLayout, K: np.ndarray, beta: float, footprint: float,
              stages: StageFunctions, safety: str = "scbf", variance: str = "paper") -> Ocp:
    """The NLP (21) over N stages: decision variables, cost, constraints and their bounds."""
    n_obs = scenario.controller.max_obstacles
    n_slack = slack_count(n_obs, lay)
    cc = scenario.controller
    gamma = cc.gamma
    u_lo, u_hi = np.array(scenario.inputs.low), np.array(scenario.inputs.high)
    stage, stage_first, stage_cost, terminal = stages.stage, stages.stage_first, stages.stage_cost, stages.terminal
    sym = ca.MX
    x0 = sym.sym("x0", NX)
    x_ref = sym.sym("x_ref", NX, N + 1)
    u_ref = sym.sym("u_ref", NU, N)
    obstacles = sym.sym("obstacles", NO, n_obs)
    beta_p = sym.sym("beta")
    theta_p = sym.sym("theta", lay.size)
    K_theta_p = ca.DM(K) + split_theta(theta_p, lay, n_obs).K_hat

    w_parts, g_parts, lbg, ubg = [], [], [], []
    state_index, control_index, cbf_index = [], [], []
    cost = 0
    offset = 0

    def new(name, n):
        nonlocal offset
        v = sym.sym(name, n)
        w_parts.append(v)
        idx = np.arange(offset, offset + n)
        offset += n
        return v, idx

    def constrain(expr, lo, hi):
        g_parts.append(expr)
        lbg.extend(np.broadcast_to(lo, (expr.numel(),)))
        ubg.extend(np.broadcast_to(hi, (expr.numel(),)))

    sigma_hat = np.diag(cc.sigma_hat)                                        # Sigma_hat (diagonal), eq. (21c)
    sigma_hat_vech = np.array([sigma_hat[i, j] for i, j in TRIU]) if safety == "scbf" else np.zeros(0)
    n_state = NX + sigma_hat_vech.size
    s, idx = new("s0", n_state)
    state_index.append(idx)
    constrain(s - ca.vertcat(x0, ca.DM(sigma_hat_vech)), 0.0, 0.0)          # x_0 = x, Sigma_0 = Sigma_hat
    for k in range(N):
        wk, idx = new(f"w{k}", NU + n_slack)
        control_index.append(idx)
        xk, Sk, ubk, dk = s[:NX], s[NX:], wk[:NU], wk[NU:]
        if k == 0 and not sigma_hat_vech.any():
            xn, Sn, uk, cbf_k = stage_first(xk, ubk, dk, x_ref[:, k], obstacles, k * scenario.Ts, beta_p, theta_p)
        else:
            xn, Sn, uk, cbf_k = stage(xk, Sk, ubk, dk, x_ref[:, k], obstacles, k * scenario.Ts, beta_p, theta_p)
        cost += stage_cost(xk, Sk, ubk, dk, x_ref[:, k], u_ref[:, k], theta_p, k)               # eq. (21a)
        s_next, idx = new(f"s{k + 1}", n_state)
        state_index.append(idx)
        constrain(s_next - ca.vertcat(xn, Sn), 0.0, 0.0)                    # eq. (21b), (21c)
        constrain(uk, u_lo, u_hi)                                            # eq. (21e)
        if n_obs:
            cbf_index.append(len(lbg) + np.arange(n_obs))
            constrain(cbf_k, 0.0, np.inf)                                    # eq. (21d)
            constrain(dk, 0.0, np.inf)                                       # eq. (21f)
        s = s_next
    cost += gamma ** N * terminal(s[:NX], x_ref[:, N], theta_p)                # T_theta

    w = ca.vertcat(*w_parts)
    g = ca.vertcat(*g_parts)
    p = ca.vertcat(x0, ca.vec(x_ref), ca.vec(u_ref), ca.vec(obstacles), beta_p, theta_p)
    state_index = np.array(state_index)
    control_index = np.array(control_index)
    lbg, ubg = np.array(lbg, float), np.array(ubg, float)

    outputs = _outputs_function(w, p, x_ref, K_theta_p, state_index, control_index)
    initial_guess = _initial_guess_function(p, x0, x_ref, u_ref, obstacles, beta_p, theta_p, K_theta_p,
                                            sigma_hat_vech, stage, N, n_slack, u_lo, u_hi, scenario.Ts)
    chance = condition0 = None
    if safety == "scbf" and n_obs:
        chance, condition0 = _chance_functions(w, p, x_ref, obstacles, beta_p, theta_p, state_index, control_index,
                                               stages.stage_chance, stages.condition, N, scenario.Ts)
    return Ocp(scenario=scenario, horizon=N, beta=beta, footprint=footprint, theta_layout=lay, K=K, w=w, p=p, f=cost,
               g=g, lbg=lbg, ubg=ubg, equality=lbg == ubg, safety=safety, n_obs=n_obs, n_slack=n_slack,
               state_index=state_index,
               control_index=control_index, theta_offset=p.numel() - lay.size, outputs=outputs,
               initial_guess=initial_guess, variance=variance,
               cbf_index=np.array(cbf_index, dtype=int).reshape(N, n_obs), chance=chance, condition0=condition0)


def _chance_functions(w, p, x_ref, obstacles, beta_p, theta_p, state_index: np.ndarray, control_index: np.ndarray,
                      stage_chance: ca.Function, condition: ca.Function, N: int, Ts: float
                      ) -> tuple[ca.Function, ca.Function]:
    """``chance(w, p)``: the plan's (7a) and its standard deviation per stage and slot, (N, M) each;
    ``condition0(x0, x1, p)``: (7a) of stage 0 per slot with any next pose x1 (the realised one)."""
    values, stds = [], []
    for k in range(N):
        sk, wk = w[state_index[k].tolist()], w[control_index[k].tolist()]
        value, std = stage_chance(sk[:NX], sk[NX:], wk[:NU], wk[NU:], x_ref[:, k], obstacles, k * Ts, beta_p, theta_p)
        values.append(value.T)
        stds.append(std.T)
    chance = ca.Function("chance", [w, p], [ca.vertcat(*values), ca.vertcat(*stds)], ["w", "p"],
                         ["values", "stds"]).expand()
    x0s, x1s = ca.MX.sym("x0", NX), ca.MX.sym("x1", NX)
    condition0 = ca.Function("condition0", [x0s, x1s, p], [condition(x0s, x1s, obstacles, 0.0, theta_p)],
                             ["x0", "x1", "p"], ["values"]).expand()
    return chance, condition0


def _outputs_function(w, p, x_ref, K_theta_p, state_index: np.ndarray, control_index: np.ndarray) -> ca.Function:
    """(w, p) -> predicted poses (N+1, 3), applied inputs (N, 2), vech Sigma (N+1, 6), slacks."""
    poses = ca.horzcat(*[w[idx[:NX].tolist()] for idx in state_index]).T
    sigmas = ca.horzcat(*[w[idx[NX:].tolist()] for idx in state_index]).T
    inputs, slacks = [], []
    for k, idx in enumerate(control_index):
        xk = w[state_index[k][:NX].tolist()]
        inputs.append(w[idx[:NU].tolist()] + K_theta_p @ reference_error(xk, x_ref[:, k]))
        slacks.append(w[idx[NU:].tolist()])
    return ca.Function("outputs", [w, p], [poses, ca.horzcat(*inputs).T, sigmas, ca.horzcat(*slacks).T],
                       ["w", "p"], ["poses", "inputs", "sigmas", "slacks"]).expand()


def _initial_guess_function(p, x0, x_ref, u_ref, obstacles, beta_p, theta_p, K_theta_p, sigma_hat_vech: np.ndarray,
                            stage: ca.Function, N: int, n_slack: int, u_lo: np.ndarray, u_hi: np.ndarray,
                            Ts: float) -> ca.Function:
    """p -> w: the pre-stabilised nominal model driven by u_ref, slacks at what makes (21d) hold."""
    guess, s = [], ca.vertcat(x0, ca.DM(sigma_hat_vech))
    for k in range(N):
        xk, Sk = s[:NX], s[NX:]
        err_k = reference_error(xk, x_ref[:, k])
        ubar_k = ca.fmin(ca.fmax(u_ref[:, k] + K_theta_p @ err_k, u_lo), u_hi) - K_theta_p @ err_k
        xn, Sn, _, cbf_k = stage(xk, Sk, ubar_k, ca.DM.zeros(n_slack), x_ref[:, k], obstacles, k * Ts, beta_p,
                                 theta_p)
        shortfall = ca.fmax(-cbf_k, 0)
        if n_slack == 1 and cbf_k.numel() > 1:
            shortfall = ca.mmax(shortfall)
        delta_k = shortfall + 1e-3 if n_slack else ca.MX.zeros(0)
        guess += [s, ubar_k, delta_k]
        s = ca.vertcat(xn, Sn)
    guess.append(s)
    return ca.Function("initial_guess", [p], [ca.vertcat(*guess)], ["p"], ["w"]).expand()
