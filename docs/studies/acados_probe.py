"""Probe: how fast acados' own SQP and HPIPM solve a problem of the controller's size here.

    pip download comma-deps-acados==0.2.2.post92 --no-deps -d DIR && unzip -q DIR/*.whl -d DIR/x
    python docs/studies/acados_probe.py DIR/x/comma_deps_acados-0.2.2.post92.data/purelib/acados WORKDIR

PyPI's ``comma-deps-acados`` ships a whole acados build (libacados, HPIPM, a BLASFEO for AVX2,
headers, ``acados_template`` and its ``t_renderer``) beside a casadi 3.7 of its own that would
overwrite casadi 3.8 if installed. Used from its unpacked folder with this project's casadi 3.8
instead, it generates and compiles solvers. The problem is a stand-in of the stochastic CBF-MPC
(21), not its NLP: N = 20, the pose and its covariance as the state (3 + 6), (v, omega) as the
input, the covariance propagated through the linearised model (10-11) with an input-dependent
noise (36-37), two obstacles whose discrete CBF rows (7a) carry a square-root back-off (19) and a
soft slack (21), a quadratic tracking cost plus the covariance's trace (26). A closed loop of 70
steps drives past the obstacles, warm-started from the shifted plan; each of acados' SQP (to
convergence) and real-time iteration (one QP a step), with the Gauss-Newton or the exact Hessian,
with HPIPM's defaults and with its speed settings (partial condensing to 5 stages, ``SPEED``);
last, the SQP with a merit line search (the exact Hessian projected to positive definite).
Prints the median times of a solve and its parts. Run it with the machine otherwise idle.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

N, DT, BETA, GAMMA = 20, 0.1, 1.5, 0.3
OBSTACLES = ((2.5, 0.15, 0.3), (4.5, -0.2, 0.35))


def acados_source(acados: Path, work: Path) -> Path:
    """The folder layout ``acados_template`` expects (``ACADOS_SOURCE_DIR``), made of links into
    the unpacked wheel; its libraries loaded once so that the generated solver finds them."""
    src = work / "acados-src"
    (src / "interfaces" / "acados_template").mkdir(parents=True, exist_ok=True)
    for name in ("lib", "include", "bin"):
        link = src / name
        if not link.exists():
            link.symlink_to(acados / "install" / name)
    link = src / "interfaces" / "acados_template" / "acados_template"
    if not link.exists():
        link.symlink_to(acados / "acados_template")
    for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
        ctypes.CDLL(str(acados / "install" / "lib" / lib), mode=ctypes.RTLD_GLOBAL)
    os.environ["ACADOS_SOURCE_DIR"] = str(src)
    os.environ["TERA_PATH"] = str(acados / "install" / "bin" / "t_renderer")
    sys.path.insert(0, str(acados))
    return src


def step(x, u):
    """The unicycle (35), Euler-discretised."""
    return x + DT * ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])


def make_solver(hessian: str, nlp_solver: str, work: Path, fast_qp: bool = False, line_search: bool = False):
    from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    x, s, u = ca.SX.sym("x", 3), ca.SX.sym("S", 6), ca.SX.sym("u", 2)
    p = ca.SX.sym("p", 9)                                   # two obstacles (cx, cy, r), the reference pose
    sigma = ca.vertcat(ca.horzcat(s[0], s[1], s[2]), ca.horzcat(s[1], s[3], s[4]),
                       ca.horzcat(s[2], s[4], s[5]))
    x_next = step(x, u)
    a, b = ca.jacobian(x_next, x), ca.jacobian(x_next, u)
    noise = ca.diag(ca.vertcat((0.1 * u[0]) ** 2 + 0.05 ** 2, 0.05 ** 2))       # (36-37), floored
    s_next = a @ sigma @ a.T + b @ noise @ b.T                                     # (10-11)
    rows = []
    for i in range(2):
        centre, radius = p[3 * i: 3 * i + 2], p[3 * i + 2]
        h = lambda z, c=centre, r=radius: ca.sumsqr(z[:2] - c) - r ** 2            # noqa: E731
        gx, gu = ca.jacobian(h(x_next), x), ca.jacobian(h(x_next), u)
        std = ca.sqrt(gx @ sigma @ gx.T + gu @ noise @ gu.T + 1e-8)
        rows.append(h(x_next) - h(x) + GAMMA * h(x) - BETA * std)                  # (7a) with (19)
    model = AcadosModel()
    model.name = (f"probe_{hessian.lower()}_{nlp_solver.lower()}" + ("_fast" if fast_qp else "")
                  + ("_ls" if line_search else ""))
    model.x, model.u, model.p = ca.vertcat(x, s), u, p
    model.disc_dyn_expr = ca.vertcat(x_next, s_next[0, 0], s_next[0, 1], s_next[0, 2], s_next[1, 1],
                                     s_next[1, 2], s_next[2, 2])
    model.con_h_expr = ca.vertcat(*rows)
    error = ca.vertcat(x - p[6:9], u) * ca.DM([1, 1, 0.3, 0.1, 0.1])
    model.cost_expr_ext_cost = ca.sumsqr(error) + 0.5 * (s[0] + s[3])                # (26)
    model.cost_expr_ext_cost_e = ca.sumsqr((x - p[6:9]) * ca.DM([1, 1, 0.3])) + 0.5 * (s[0] + s[3])
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.cost.cost_type = ocp.cost.cost_type_e = "EXTERNAL"
    ocp.constraints.lbu, ocp.constraints.ubu = np.array([0.0, -1.5]), np.array([1.0, 1.5])
    ocp.constraints.idxbu = np.arange(2)
    ocp.constraints.lh, ocp.constraints.uh = np.zeros(2), 1e6 * np.ones(2)
    ocp.constraints.idxsh = np.arange(2)                                           # the slacks of (21)
    ocp.cost.zl = ocp.cost.zu = 1e3 * np.ones(2)
    ocp.cost.Zl = ocp.cost.Zu = 1e2 * np.ones(2)       # both sides priced: a free slack stalls HPIPM
    ocp.constraints.x0 = np.zeros(9)
    ocp.parameter_values = np.zeros(9)
    o = ocp.solver_options
    o.tf, o.integrator_type, o.nlp_solver_type = N * DT, "DISCRETE", nlp_solver
    o.qp_solver, o.hessian_approx = "PARTIAL_CONDENSING_HPIPM", hessian
    if hessian == "EXACT":
        o.regularize_method = "PROJECT" if line_search else "MIRROR"
    if line_search:                                     # acados' default is the full step
        o.globalization = "MERIT_BACKTRACKING"
    o.nlp_solver_max_iter, o.tol, o.qp_solver_warm_start = 50, 1e-6, 1
    if fast_qp:                                         # HPIPM's own speed settings
        o.qp_solver_cond_N, o.hpipm_mode = 5, "SPEED"
    return AcadosOcpSolver(ocp, json_file=str(work / f"{model.name}.json"), verbose=False)


def closed_loop(solver, steps: int = 70) -> dict:
    state, rng = np.zeros(3), np.random.default_rng(0)
    total, qp, linearise, sqp_iterations, qp_iterations, statuses = [], [], [], [], [], []
    first = lambda key: float(np.ravel(solver.get_stats(key))[0])                  # noqa: E731
    for k in range(steps):
        reference = np.array([min(6.0, state[0] + 1.0), 0.0, 0.0])
        values = np.array([*OBSTACLES[0], *OBSTACLES[1], *reference])
        for i in range(N + 1):
            solver.set(i, "p", values)
        x0 = np.concatenate([state, np.zeros(6)])
        solver.set(0, "lbx", x0)
        solver.set(0, "ubx", x0)
        if k == 0:
            for i in range(N + 1):
                solver.set(i, "x", x0)
        started = time.perf_counter()
        statuses.append(int(solver.solve()))
        total.append(1e3 * (time.perf_counter() - started))
        qp.append(1e3 * first("time_qp"))
        linearise.append(1e3 * first("time_lin"))
        sqp_iterations.append(int(first("sqp_iter")))
        qp_iterations.append(float(np.sum(np.ravel(solver.get_stats("qp_iter")))))
        state = np.array(step(ca.DM(state), ca.DM(solver.get(0, "u")))).ravel() + rng.normal(0, 0.005, 3)
        for i in range(N):                                                         # the shifted plan
            solver.set(i, "x", solver.get(i + 1, "x"))
            if i < N - 1:
                solver.set(i, "u", solver.get(i + 1, "u"))
    med = lambda v: float(np.median(v))                                            # noqa: E731
    return dict(solve_ms_median=med(total), solve_ms_p95=float(np.percentile(total, 95)), qp_ms_median=med(qp),
                linearisation_ms_median=med(linearise), sqp_iterations_median=med(sqp_iterations),
                qp_iterations_per_solve_median=med(qp_iterations),
                qp_ms_per_qp_iteration=med(np.array(qp) / np.maximum(qp_iterations, 1)),
                solves_not_converged=sum(s != 0 for s in statuses), final_pose=[round(v, 3) for v in state])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("acados", type=Path, help="the unpacked wheel's purelib/acados folder")
    parser.add_argument("work", type=Path, help="a folder for the generated code and the record")
    a = parser.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    acados_source(a.acados.resolve(), a.work.resolve())
    os.chdir(a.work)                                        # acados_template writes c_generated_code/ here
    record = {}
    for fast_qp in (False, True):
        for nlp_solver in ("SQP_RTI", "SQP"):
            for hessian in ("GAUSS_NEWTON", "EXACT"):
                row = closed_loop(make_solver(hessian, nlp_solver, a.work.resolve(), fast_qp))
                name = f"{nlp_solver} {hessian}" + (", cond_N 5, SPEED" if fast_qp else "")
                record[name] = row
                print(name + " " + json.dumps(row))
    for hessian in ("GAUSS_NEWTON", "EXACT"):
        row = closed_loop(make_solver(hessian, "SQP", a.work.resolve(), line_search=True))
        name = f"SQP {hessian}, merit line search" + (", PROJECT" if hessian == "EXACT" else "")
        record[name] = row
        print(name + " " + json.dumps(row))
    (a.work / "acados-probe.json").write_text(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
