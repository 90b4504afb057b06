"""Test helpers: solvers made to fail or to hang on purpose, in place of a controller's own."""

from __future__ import annotations

import contextlib

from scbf_mujoco.control.bounded import Attempt


class FailingSolver:
    """Stands in for a BoundedSolver and reports a failed solve at once."""

    bounded = True

    def __init__(self, name: str):
        self.name = name

    def solve(self, x0, p, time_limit_s, clock="wall"):
        return Attempt(self.name, "failed", f"{self.name}: made to fail", 0, 0.0)

    def close(self):
        pass


@contextlib.contextmanager
def failing(controller, *names: str):
    """Within the block, the named solvers of ``controller`` fail every solve."""
    saved = {n: controller.solvers[n] for n in names}
    try:
        for n in names:
            controller.solvers[n] = FailingSolver(n)
        yield controller
    finally:
        controller.solvers.update(saved)
