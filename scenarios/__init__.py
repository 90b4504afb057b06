"""The shipped scenarios (TOML), package data: see :func:`scbf_mujoco.scenario.scenario_dir`."""
