"""Reference trajectories x_ref(t), u_ref(t) for a scenario's task.

Tracking: the waypoints are followed at constant speed, piecewise linearly, and
the reference holds at the last waypoint. Goal reaching: the reference is the
goal itself, with the heading of the straight line from the start to the goal
and zero reference input.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .scenario import Scenario


@functools.lru_cache(maxsize=64)
def _path(task) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A tracking task's segments, computed once per task (a reference is asked for several times
    at every control step): waypoints, segment vectors and lengths, headings, arrival times."""
    points = np.asarray(task.waypoints, dtype=float)
    seg = np.diff(points, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    headings = np.unwrap([math.atan2(dy, dx) for dx, dy in seg.tolist()])    # libm: sim/geometry.py
    arrival = np.concatenate([[0.0], np.cumsum(seg_len)]) / task.speed
    for array in (points, seg, seg_len, headings, arrival):
        array.flags.writeable = False                 # shared by every later call
    return points, seg, seg_len, headings, arrival


def reference(scenario: Scenario, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference poses (n, 3) and inputs (n, 2) at the given times (s)."""
    times = np.atleast_1d(np.asarray(times, dtype=float))
    task = scenario.task
    if task.kind == "goal":
        start = np.asarray(scenario.x0[:2])
        goal = np.asarray(task.goal)
        heading = math.atan2(float(goal[1] - start[1]), float(goal[0] - start[0]))   # libm: sim/geometry.py
        x_ref = np.tile([goal[0], goal[1], heading], (times.size, 1))
        return x_ref, np.zeros((times.size, 2))
    points, seg, seg_len, headings, arrival = _path(task)
    if times.size == 1:                   # the common call, once per control step: the same IEEE operations
        time_ = float(times[0])
        t_clip = min(max(time_, 0.0), float(arrival[-1]))
        i = min(max(int(np.searchsorted(arrival, t_clip, side="right")) - 1, 0), len(seg) - 1)
        frac = (t_clip - float(arrival[i])) * task.speed / float(seg_len[i])
        (px, py), (sx, sy) = points[i].tolist(), seg[i].tolist()
        return (np.array([[px + frac * sx, py + frac * sy, float(headings[i])]]),
                np.array([[task.speed if time_ < arrival[-1] else 0.0, 0.0]]))
    t = np.clip(times, 0.0, arrival[-1])
    idx = np.clip(np.searchsorted(arrival, t, side="right") - 1, 0, len(seg) - 1)
    frac = (t - arrival[idx]) * task.speed / seg_len[idx]
    pos = points[idx] + frac[:, None] * seg[idx]
    moving = times < arrival[-1]
    u_ref = np.stack([np.where(moving, task.speed, 0.0), np.zeros_like(times)], axis=1)
    return np.column_stack([pos, headings[idx]]), u_ref


def path_points(scenario: Scenario, n: int = 200) -> np.ndarray:
    """Points (n, 2) along the reference path or, for a goal, the goal alone (1, 2)."""
    if scenario.task.kind == "goal":
        return np.asarray([scenario.task.goal], dtype=float)
    points = np.asarray(scenario.task.waypoints, dtype=float)
    total = np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)) / scenario.task.speed
    return reference(scenario, np.linspace(0.0, total, n))[0][:, :2]
