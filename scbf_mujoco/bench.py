"""Solver benchmark: ``python -m scbf_mujoco.bench``.

One closed-loop tracking episode in MuJoCo solved by the structured controller
(:class:`~scbf_mujoco.mpc.StochasticCbfMpc`: covariance in the stage state, FATROP,
compiled callbacks) and, in the same run, by a straightforward formulation of the
same scheme (21) the way a first implementation writes it: ``casadi.Opti``, an MX
graph, the covariance eliminated (Sigma_k an expression of all earlier states and
inputs), IPOPT. Prints median and p95 ms per solve, the ratio and failure counts.
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import numpy as np

from . import cbf
from .dynamics import disturbed_step
from .env import ScbfEnv
from .mpc import StochasticCbfMpc
from .ocp import reference_error, split_theta
from .scenario import load


class StraightforwardMpc:
    """Scheme (21) with the covariance eliminated, in Opti/MX, solved by IPOPT (the baseline)."""

    def __init__(self, reference_controller: StochasticCbfMpc):
        ref = reference_controller
        self.ref = ref
        sc, N, ocp = ref.scenario, ref.horizon, ref.ocp
        n_obs = ocp.n_obs
        opti = ca.Opti()
        X, U, D = opti.variable(3, N + 1), opti.variable(2, N), opti.variable(n_obs, N)
        P = opti.parameter(ocp.p.numel())
        x0, x_ref = P[:3], ca.reshape(P[3:3 + 3 * (N + 1)], 3, N + 1)
        u_ref = ca.reshape(P[3 + 3 * (N + 1):3 + 3 * (N + 1) + 2 * N], 2, N)
        th = split_theta(P[ocp.theta_offset:], ocp.layout, n_obs)
        K_theta = ca.DM(ocp.K) + th.K_hat
        # Jacobians (22) of one step, as a function of its own symbols (Opti's variables are slices).
        xs, us, ds = ca.MX.sym("x", 3), ca.MX.sym("u", 2), ca.MX.sym("d", 3)
        step = disturbed_step(xs, us, ds, sc.Ts)
        jac_x, jac_u, jac_d = (ca.Function(n, [xs, us, ds], [ca.jacobian(step, v)]) for n, v in
                               (("A", xs), ("B", us), ("G", ds)))
        xr_s = ca.MX.sym("xr", 3)
        err_jac = ca.Function("E", [xs, xr_s], [ca.jacobian(reference_error(xs, xr_s), xs)])
        Sigma = ca.MX.zeros(3, 3)
        cost = 0
        opti.subject_to(X[:, 0] == x0)
        for k in range(N):
            xk = X[:, k]
            err = reference_error(xk, x_ref[:, k])
            uk = U[:, k] + K_theta @ err
            xn = disturbed_step(xk, uk, th.d_bar, sc.Ts)
            opti.subject_to(X[:, k + 1] == xn)
            A = jac_x(xk, uk, th.d_bar) + jac_u(xk, uk, th.d_bar) @ K_theta @ err_jac(xk, x_ref[:, k])   # closed loop
            G = jac_d(xk, uk, th.d_bar)
            for i, o in enumerate(sc.obstacles):
                r = th.radius[i] + ref.footprint
                value = cbf.cbf(xk, xn, o.center, r, th.kappa[i])
                if k == 0:
                    margin = 0
                else:
                    margin = cbf.stochastic_margin(cbf.cbf_gradient(xk, xn, o.center, r, th.kappa[i]), Sigma, ocp.beta)
                opti.subject_to(value + D[i, k] >= margin)
            opti.subject_to(opti.bounded(np.array(sc.inputs.low), uk, np.array(sc.inputs.high)))
            du = uk - u_ref[:, k]
            c, s = ca.cos(x_ref[2, k]), ca.sin(x_ref[2, k])
            T = ca.vertcat(ca.horzcat(c, s, 0), ca.horzcat(-s, c, 0), ca.horzcat(0, 0, 1))
            phi = ca.trace(2 * ca.diag(th.Q) @ ca.diag(th.M) @ T @ Sigma @ T.T)
            cost += sc.controller.gamma ** k * (err.T @ ca.diag(th.Q) @ err + du.T @ ca.diag(th.R) @ du + phi
                                                 + sc.controller.slack_penalty * ca.sum1(D[:, k]))
            Sigma = A @ Sigma @ A.T + G @ ca.diag(th.Lambda) @ G.T            # eliminated: (21c)
        eN = reference_error(X[:, N], x_ref[:, N])
        cost += sc.controller.gamma ** N * (eN.T @ ca.diag(th.P) @ eN)
        opti.subject_to(ca.vec(D) >= 0)
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-6, "max_iter": 500})
        self.opti, self.X, self.U, self.D, self.P = opti, X, U, D, P
        self.K_theta = K_theta
        self.previous = None
        self.failures = 0

    def act(self, x: np.ndarray, t: float, theta: np.ndarray) -> tuple[np.ndarray, float, bool]:
        p = self.ref.parameters(x, t, theta)
        self.opti.set_value(self.P, p)
        if self.previous is not None:
            X, U, D = self.previous
            self.opti.set_initial(self.X, np.hstack([X[:, 1:], X[:, -1:]]))
            self.opti.set_initial(self.U, np.hstack([U[:, 1:], U[:, -1:]]))
            self.opti.set_initial(self.D, np.hstack([D[:, 1:], D[:, -1:]]))
        start = time.perf_counter()
        try:
            sol = self.opti.solve()
            ok = True
        except RuntimeError:
            sol = self.opti.debug
            ok = False
            self.failures += 1
        ms = 1000 * (time.perf_counter() - start)
        X, U, D = (np.atleast_2d(sol.value(v)) for v in (self.X, self.U, self.D))
        self.previous = (X.reshape(3, -1), U.reshape(2, -1), D.reshape(self.D.shape))
        err = np.array(ca.evalf(reference_error(ca.DM(X[:, 0]), ca.DM(p[3:6])))).ravel()
        K = self.ref.ocp.K + theta[self.ref.layout.index("K_hat")].reshape(2, 3)
        return U[:, 0] + K @ err, ms, ok


def _row(times: list[float], stats: list) -> dict:
    t = np.asarray(times)
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "p99_ms": float(np.percentile(t, 99)), "max_ms": float(np.max(t)), "solves": len(t),
            "failures": int(sum(not s.success or s.fallback for s in stats)) if stats else 0,
            "timeouts": int(sum(s.timeouts for s in stats)) if stats else 0,
            "deadline_misses": int(sum(s.deadline_missed for s in stats)) if stats else 0}


BOUNDED = "structured, bounded (FATROP in a child process, deadline)"
IN_PROCESS = "structured, in-process (no time limit)"
STRAIGHTFORWARD = "straightforward (IPOPT, Opti/MX, Sigma eliminated)"


def run_benchmark(scenario: str = "tracking", seed: int = 0, steps: int | None = None,
                  straightforward: bool = True) -> dict:
    """Time the controllers on one closed-loop episode; returns a row of figures per formulation.

    The bounded and the in-process controller act on the same pose at every step (the
    bounded one drives the robot), so their difference is the cost of the bound."""
    sc = load(scenario)
    n = steps or sc.episode_steps
    bounded = StochasticCbfMpc(sc)
    in_process = StochasticCbfMpc(sc, isolate=False)
    theta = bounded.theta0
    env = ScbfEnv(sc)
    pose, _ = env.reset(seed=seed)
    times = {BOUNDED: [], IN_PROCESS: []}
    for k in range(n):
        t = k * sc.Ts
        u = bounded.act(pose, t, theta)
        in_process.act(pose, t, theta)
        times[BOUNDED].append(bounded.last_solution.stats.solve_ms)
        times[IN_PROCESS].append(in_process.last_solution.stats.solve_ms)
        pose, *_ = env.step(u)
    results = {BOUNDED: _row(times[BOUNDED], bounded.history), IN_PROCESS: _row(times[IN_PROCESS], in_process.history)}
    bounded.close()
    if straightforward:
        slow = StraightforwardMpc(StochasticCbfMpc(sc, compiled=False, isolate=False))
        env = ScbfEnv(sc)
        pose, _ = env.reset(seed=seed)
        slow_times, failures = [], 0
        for k in range(n):
            u, ms, ok = slow.act(pose, k * sc.Ts, theta)
            slow_times.append(ms)
            failures += int(not ok)
            pose, *_ = env.step(u)
        results[STRAIGHTFORWARD] = {**_row(slow_times, []), "failures": failures}
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="tracking")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, help="closed-loop steps (default: the scenario's episode)")
    parser.add_argument("--no-straightforward", action="store_true",
                        help="skip the straightforward formulation (about a minute)")
    args = parser.parse_args(argv)
    results = run_benchmark(args.scenario, args.seed, args.steps, straightforward=not args.no_straightforward)
    cols = ("median_ms", "p95_ms", "p99_ms", "max_ms")
    print(f"{'formulation':58}" + "".join(f"{c.replace('_ms', ' ms'):>10}" for c in cols)
          + f"{'solves':>8}{'failures':>9}{'timeouts':>9}{'missed':>7}")
    for name, r in results.items():
        print(f"{name:58}" + "".join(f"{r[c]:10.2f}" for c in cols)
              + f"{r['solves']:8d}{r['failures']:9d}{r['timeouts']:9d}{r['deadline_misses']:7d}")
    fast = results[BOUNDED]
    print(f"cost of the bound (median): {fast['median_ms'] - results[IN_PROCESS]['median_ms']:+.2f} ms per solve")
    if STRAIGHTFORWARD in results:
        print(f"speed-up over the straightforward formulation (median): "
              f"{results[STRAIGHTFORWARD]['median_ms'] / fast['median_ms']:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
