"""The non-predictive baseline: a CBF-QP safety filter (Ames et al. 2017 style) over the
pre-stabilising LQR tracking law.

The nominal input is the MPC's own feedback law without the plan, ``u_nom = u_ref + K e``
(K of eq. (23) on the reference-frame error e, the same gain the MPC pre-stabilises with).
The filter solves, at every step,

    min_u (u - u_nom)^T R (u - u_nom)   s.t.   h_i(x+) - h_i(x) + gamma h_i(x) >= 0 for every obstacle,
                                               u in the input box (21e),

with h_i the circle safety function of eq. (7) (believed radius + footprint), gamma the
scenario's ``baselines.qp_gamma`` and ``x+`` the one-step Euler prediction of the unicycle
(35). Written out, ``h_i(x+) = h_i(x) + 2 Ts v d.(p - c_i) - 2 Ts d_i.w_i + Ts^2 |v d - w_i|^2``
with d the heading and w_i the obstacle's velocity; the filter drops the last, nonnegative
term, which makes the constraint linear in v and sufficient for the nonlinear one. The
heading rate does not enter at first order (the position CBF has relative degree 2 in
omega), so with R diagonal the QP separates: omega = its nominal value clipped to the box,
v = the nominal speed clipped to the interval the constraints leave. That closed form is
the QP's exact minimiser. When the interval is empty (an obstacle closing in faster than
braking helps) the filter brakes (v at its lower bound) and reports the step as failed.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..problem.layouts import PERCEIVED_FIELDS
from ..problem.reference import reference
from ..problem.scenario import Scenario, load
from ..sim.geometry import reference_error, wrap_angle
from ..sim.world import robot_geometry
from .controller import ControllerSpec, SolveStats
from .dynamics import lqr_gain, reference_frame_linearisation
from .mpc import fixed_obstacles


class CbfQp:
    """CBF-QP safety filter over the LQR tracking law (module doc); a
    :class:`~scbf_mujoco.control.controller.Controller` without a learnable theta."""

    def __init__(self, scenario: str | Scenario):
        self.scenario = load(scenario)
        sc = self.scenario
        cc = sc.controller
        A_r, B_r = reference_frame_linearisation(sc.Ts, cc.lqr_speed)
        self.K, _ = lqr_gain(A_r, B_r, np.diag(cc.lqr_Q), np.diag(cc.lqr_R))    # eq. (23)-(24)
        self.gamma = sc.baselines.qp_gamma
        self.footprint = robot_geometry(sc).footprint_radius
        self.low, self.high = np.array(sc.inputs.low, float), np.array(sc.inputs.high, float)
        self.stop_speed = float(np.clip(0.0, self.low[0], self.high[0]))    # where no v meets every row
        self.spec = ControllerSpec(type(self), sc, ())
        self._last_stats: SolveStats | None = None

    @property
    def theta0(self) -> np.ndarray:
        return np.zeros(0)

    @property
    def last_stats(self) -> SolveStats | None:
        return self._last_stats

    @property
    def last_plan(self) -> np.ndarray | None:
        return None

    def reset(self) -> None:
        self._last_stats = None

    def close(self) -> None:
        pass

    def believed_circles(self, theta: np.ndarray | None = None,
                         obstacles: np.ndarray | None = None) -> tuple[tuple[float, float, float], ...]:
        rows = fixed_obstacles(self.scenario, 0.0) if obstacles is None else np.asarray(obstacles, float)
        return tuple((float(r[0]), float(r[1]), float(r[4]) + self.footprint) for r in rows.reshape(-1, 5))

    def nominal_input(self, x: np.ndarray, t: float) -> np.ndarray:
        """u_ref + K e: the pre-stabilising feedback (23) on the reference-frame error."""
        x_ref, u_ref = reference(self.scenario, np.array([t]))
        e = reference_error(np.asarray(x, float), x_ref[0])
        e[2] = wrap_angle(e[2])
        return u_ref[0] + self.K @ e

    def act(self, x: np.ndarray, t: float, theta: np.ndarray | None = None,
            obstacles: np.ndarray | None = None) -> np.ndarray:
        """The filtered input (module doc); ``last_stats.success`` is False when the QP was infeasible."""
        started = time.perf_counter()
        x = np.asarray(x, dtype=float).reshape(3)
        rows = fixed_obstacles(self.scenario, t) if obstacles is None else np.asarray(obstacles, float)
        rows = rows.reshape(-1, len(PERCEIVED_FIELDS))
        u_nom = self.nominal_input(x, t)
        Ts = self.scenario.Ts
        d = np.array([math.cos(x[2]), math.sin(x[2])])      # libm, as in sim/geometry.py
        v_lo, v_hi = self.low[0], self.high[0]
        feasible = True
        for cx, cy, vx, vy, radius in rows:
            delta = x[:2] - (cx, cy)
            h = delta @ delta - (radius + self.footprint) ** 2
            a = 2 * Ts * (delta @ d)                                  # a v >= b
            b = 2 * Ts * (delta @ (vx, vy)) - self.gamma * h
            if abs(a) < 1e-12:
                feasible &= b <= 0
            elif a > 0:
                v_lo = max(v_lo, b / a)
            else:
                v_hi = min(v_hi, b / a)
        if v_lo > v_hi:
            feasible = False
        v = self.stop_speed if not feasible else float(np.clip(u_nom[0], v_lo, v_hi))
        omega = float(np.clip(u_nom[1], self.low[1], self.high[1]))
        ms = 1000 * (time.perf_counter() - started)
        self._last_stats = SolveStats(solve_ms=ms, iterations=0, status="feasible" if feasible else "infeasible",
                                      solver="cbf-qp", fallback=not feasible, success=feasible, max_slack=0.0)
        return np.array([v, omega])
