"""scbf-mujoco: learning-based safety-critical MPC with stochastic CBFs, on MuJoCo.

Importing the package registers the Gymnasium ids ``scbf_mujoco/Tracking-v0``
and ``scbf_mujoco/PathPlanning-v0``. MuJoCo picks its GL backend when it is
first imported, so the off-screen default (EGL, else OSMesa) is set here,
before anything imports MuJoCo; an explicit ``MUJOCO_GL`` always wins.
"""

import ctypes.util as _ctypes_util
import os as _os

if "MUJOCO_GL" not in _os.environ:
    if _ctypes_util.find_library("EGL"):
        _os.environ["MUJOCO_GL"] = "egl"
    elif _ctypes_util.find_library("OSMesa"):
        _os.environ["MUJOCO_GL"] = "osmesa"
if _os.environ.get("MUJOCO_GL") in ("egl", "osmesa"):
    _os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

try:  # MuJoCo starts its GL backend when imported; say plainly what to do when that fails
    import mujoco as _mujoco  # noqa: E402,F401
except ModuleNotFoundError as _err:
    if _err.name != "mujoco":
        raise
    raise ImportError("scbf_mujoco needs MuJoCo, which is not installed in this Python "
                      "(pip install scbf-mujoco, or pip install -e . in a checkout)") from _err
except Exception as _err:  # PyOpenGL raises AttributeError, OSError or ImportError here
    raise ImportError(
        f"MuJoCo could not start its GL backend MUJOCO_GL={_os.environ.get('MUJOCO_GL')!r} "
        f"({type(_err).__name__}: {_err}). For off-screen rendering install EGL (Debian: libegl1) "
        "or OSMesa (Debian: libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa; "
        "MUJOCO_GL=disable runs without rendering.") from _err

import gymnasium as _gym  # noqa: E402

__version__ = "0.1.0"

_gym.register(id="scbf_mujoco/Tracking-v0", entry_point="scbf_mujoco.sim.env:ScbfEnv",
              kwargs={"scenario": "tracking"})
_gym.register(id="scbf_mujoco/PathPlanning-v0", entry_point="scbf_mujoco.sim.env:ScbfEnv",
              kwargs={"scenario": "path_planning"})
