"""The shipped scenarios (TOML), package data: see :func:`scbf_mujoco.problem.scenario.scenario_dir`."""
