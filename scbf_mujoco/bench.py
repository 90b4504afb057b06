"""``python -m scbf_mujoco.bench``: the former name of the solver bench, kept for scripts that use
it; the command is :mod:`scbf_mujoco.solverbench` (not to be confused with the controller
leaderboard, :mod:`scbf_mujoco.benchmark`)."""

from __future__ import annotations

from .solverbench import main

if __name__ == "__main__":
    raise SystemExit(main())
