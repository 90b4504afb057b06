"""Solver benchmark: ``python -m scbf_mujoco.solverbench``.

One closed-loop tracking episode in MuJoCo solved by the structured controller
(:class:`~scbf_mujoco.control.mpc.StochasticCbfMpc`: covariance in the stage state, FATROP,
compiled callbacks) and, in the same run, by a straightforward formulation of the
same scheme (21) the way a careful first implementation writes it: ``casadi.Opti``
expanded to SX, the covariance eliminated (Sigma_k an expression of all earlier states
and inputs), IPOPT. Prints median and p95 ms per solve, the ratio and failure counts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from .control.mpc import StochasticCbfMpc
from .control.straightforward import StraightforwardMpc
from .problem.files import reports_os_errors
from .problem.scenario import load
from .sim.env import ScbfEnv


def _row(times: list[float], stats: list) -> dict:
    t = np.asarray(times)
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "p99_ms": float(np.percentile(t, 99)), "max_ms": float(np.max(t)), "solves": len(t),
            "failures": int(sum(not s.success or s.fallback for s in stats)) if stats else 0,
            "timeouts": int(sum(s.timeouts for s in stats)) if stats else 0,
            "deadline_misses": int(sum(s.deadline_missed for s in stats)) if stats else 0}


BOUNDED = "structured, bounded (FATROP in a child process, deadline)"
IN_PROCESS = "structured, in-process (no time limit)"
STRAIGHTFORWARD = "straightforward (IPOPT, Opti expanded to SX, Sigma eliminated)"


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
            u = slow.act(pose, k * sc.Ts, theta)
            slow_times.append(slow.last_stats.solve_ms)
            failures += int(not slow.last_stats.success)
            pose, *_ = env.step(u)
        results[STRAIGHTFORWARD] = {**_row(slow_times, []), "failures": failures}
    return results


def with_slots(scenario, slots: int):
    """The scenario with ``slots`` obstacle slots in the NLP and shared theta (a generated layout's
    controller); with nominal theta it plans as the scenario's own controller does."""
    from dataclasses import replace

    sc = load(scenario)
    return sc.replace(controller=replace(sc.controller, max_obstacles=slots, theta_sharing="shared"))


def padded_slots(scenario: str = "tracking", slots: int = 6, seed: int = 0, steps: int | None = None) -> dict:
    """Solve time of the scenario's controller against one with ``slots`` obstacle slots (the
    unused ones padded), in-process, at the same poses of one closed-loop episode, and the largest
    difference of their inputs."""
    sc = load(scenario)
    own = StochasticCbfMpc(sc, isolate=False)
    padded = StochasticCbfMpc(with_slots(sc, slots), isolate=False)
    env = ScbfEnv(sc)
    pose, _ = env.reset(seed=seed)
    times = {"own": [], "padded": []}
    gap = 0.0
    for k in range(steps or sc.episode_steps):
        u = own.act(pose, k * sc.Ts)
        u_padded = padded.act(pose, k * sc.Ts)
        gap = max(gap, float(np.max(np.abs(u - u_padded))))
        times["own"].append(own.last_stats.solve_ms)
        times["padded"].append(padded.last_stats.solve_ms)
        pose, *_ = env.step(u)
    own_row, padded_row = _row(times["own"], own.history), _row(times["padded"], padded.history)
    return {"obstacles": len(sc.obstacles), "slots": slots, "own": own_row, "padded": padded_row,
            "ratio_median": padded_row["median_ms"] / own_row["median_ms"], "max_input_difference": gap}


def transition_breakdown(scenario: str = "tracking", seed: int = 0, steps: int | None = None) -> dict:
    """Where a learning transition's time goes: solve, d pi / d theta, physics and the rest
    (exploration, RL cost, bookkeeping), from one exploring episode with sensitivities."""
    from .episodes.runner import SerialRunner
    from .learning import exploring_jobs

    controller = StochasticCbfMpc(load(scenario))
    sc = controller.scenario if steps is None else controller.scenario.replace(episode_steps=steps)
    job = exploring_jobs(sc, controller.theta0, step=0, seed=seed)[0]
    runner = SerialRunner(ScbfEnv(sc), controller)
    runner.run([job])                                      # first calls (allocations, the sensitivity function)
    timings = runner.run([job])[0].timings_ms
    controller.close()
    solve, sensitivity, physics, total = timings.T
    overhead = total - solve - sensitivity - physics
    row = {}
    for name, values in (("solve", solve), ("sensitivity", sensitivity), ("physics", physics),
                         ("overhead", overhead), ("transition", total)):
        row[name] = {"median_ms": float(np.median(values)), "p95_ms": float(np.percentile(values, 95))}
    return row


def throughput(scenario: str = "tracking", workers: int = 2, seed: int = 0,
               backends: tuple[str, ...] = ("process",)) -> dict:
    """Wall time of one RL step's batch (with sensitivities) and of an evaluation batch of the
    same size, serial against ``workers`` workers of each backend ("process", "ray": a local
    Ray with ``workers`` CPUs), side by side on the same episodes; each pool is started (and
    its solvers loaded) before the clock starts, as it is once per run."""
    from .episodes.runner import EpisodeJob, SerialRunner, make_runner
    from .episodes.seeds import evaluation_seeds
    from .learning import exploring_jobs

    controller = StochasticCbfMpc(load(scenario))
    sc = controller.scenario
    learning_jobs = exploring_jobs(sc, controller.theta0, step=0, seed=seed)
    evaluation_jobs = [EpisodeJob(seed=s, theta=controller.theta0) for s in evaluation_seeds(0, len(learning_jobs))]
    batches = (("learning", learning_jobs), ("evaluation", evaluation_jobs))
    serial = SerialRunner(ScbfEnv(sc), controller)
    serial.run(learning_jobs[:1])
    out = {"workers": workers}
    serial_s = {}
    for name, jobs in batches:
        started = time.perf_counter()
        serial.run(jobs)
        serial_s[name] = time.perf_counter() - started
    for backend in backends:
        with make_runner(controller, backend=backend, workers=workers) as pool:
            started = time.perf_counter()
            pool.run(learning_jobs[:workers])                  # start the workers, load the solvers
            row = {"pool_start_s": time.perf_counter() - started}
            for name, jobs in batches:
                started = time.perf_counter()
                pool.run(jobs)
                pool_s = time.perf_counter() - started
                row[name] = {"episodes": len(jobs), "serial_s": serial_s[name], "pool_s": pool_s,
                             "speedup": serial_s[name] / pool_s}
        out[backend] = row
    controller.close()
    return out


@reports_os_errors("python -m scbf_mujoco.solverbench")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scbf_mujoco.solverbench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="tracking")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, help="closed-loop steps (default: the scenario's episode)")
    parser.add_argument("--no-straightforward", action="store_true",
                        help="skip the straightforward formulation (about a minute)")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes of the throughput comparison (default 2; 1 skips it)")
    parser.add_argument("--slots", type=int, default=6,
                        help="obstacle slots of the padded-controller comparison (default 6; 0 skips it)")
    parser.add_argument("--ray", action="store_true",
                        help="also measure the throughput on a local Ray with the same worker count (needs .[ray])")
    parser.add_argument("--json", help="also write every figure to this file")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be >= 1")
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
    breakdown = transition_breakdown(args.scenario, args.seed, args.steps)
    print("\none learning transition (exploring episode with d pi / d theta), ms:")
    print(f"{'':14}{'median':>10}{'p95':>10}")
    for name, r in breakdown.items():
        print(f"{name:14}{r['median_ms']:10.2f}{r['p95_ms']:10.2f}")
    report = {"solvers": results, "transition": breakdown}
    if args.slots:
        pad = padded_slots(args.scenario, args.slots, args.seed, args.steps)
        report["padded_slots"] = pad
        print(f"\nobstacle slots as run-time parameters: {pad['obstacles']} obstacles in {pad['obstacles']} slots "
              f"against {pad['slots']} slots (in-process, same poses):")
        for name in ("own", "padded"):
            r = pad[name]
            print(f"  {name:7} median {r['median_ms']:.2f} ms, p95 {r['p95_ms']:.2f} ms, failures {r['failures']}")
        print(f"  ratio of medians {pad['ratio_median']:.2f}x; "
              f"largest input difference {pad['max_input_difference']:.2e}")
    if args.workers > 1:
        backends = ("process", "ray") if args.ray else ("process",)
        tp = throughput(args.scenario, args.workers, args.seed, backends)
        report["throughput"] = tp
        print(f"\nthroughput, {tp['workers']} workers against serial, same episodes:")
        for backend in backends:
            row = tp[backend]
            print(f"  {backend} (pool started in {row['pool_start_s']:.1f} s)")
            for name in ("learning", "evaluation"):
                r = row[name]
                print(f"    {name:11} {r['episodes']} episodes: serial {r['serial_s']:.1f} s, "
                      f"{backend} {r['pool_s']:.1f} s, {r['speedup']:.2f}x")
    if args.json:
        from .problem.files import write_json
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
