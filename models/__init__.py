"""The robot model (MJCF), shipped as package data: ``importlib.resources.files("scbf_mujoco.models")``."""
