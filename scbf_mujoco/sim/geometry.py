"""Angles and frames, one definition each, for numbers (NumPy) and CasADi symbols alike.

Numbers go through :mod:`math` (the C library's scalar functions), not NumPy's ufuncs: NumPy
picks its sin, cos and arctan2 by the processor (on AVX-512 machines its own vector routines,
a few units in the last place from the C library's), so the same pose would be a few ulp apart
on two machines, and the closed loop can grow that into another trajectory (measured: 1 ulp
in a heading at step 60 of a tracking episode became 0.46 m; docs/guide.md)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

_SYMBOLIC = (ca.SX, ca.MX, ca.DM)


def _is_symbolic(*values) -> bool:
    return any(isinstance(v, _SYMBOLIC) for v in values)


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def yaw_of(quat: np.ndarray) -> float:
    """Heading of a MuJoCo quaternion (w, x, y, z) of a rotation about z."""
    w, x, y, z = quat
    w, x, y, z = (float(v) for v in (w, x, y, z))
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_of_yaw(psi: float) -> np.ndarray:
    """The MuJoCo quaternion (w, x, y, z) of heading ``psi`` (a rotation about z)."""
    return np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])


def reference_rotation(psi_ref):
    """T(psi_ref) (3 x 3): the planar rotation into the reference's frame, heading unchanged."""
    if _is_symbolic(psi_ref):
        c, s = ca.cos(psi_ref), ca.sin(psi_ref)
        return ca.vertcat(ca.horzcat(c, s, 0), ca.horzcat(-s, c, 0), ca.horzcat(0, 0, 1))
    c, s = math.cos(float(psi_ref)), math.sin(float(psi_ref))
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def reference_error(x, x_ref):
    """Pose error in the reference's frame, T(psi_ref) (x - x_ref) = [R^T (p - p_ref), psi - psi_ref].

    The heading error is not wrapped (the controller unwraps the measured heading to the
    reference's before it solves; wrap it where a pose is compared outside the NLP)."""
    symbolic = _is_symbolic(x, x_ref)
    if symbolic:
        c, s = ca.cos(x_ref[2]), ca.sin(x_ref[2])
    else:
        x, x_ref = np.asarray(x, dtype=float).ravel(), np.asarray(x_ref, dtype=float).ravel()
        c, s = math.cos(float(x_ref[2])), math.sin(float(x_ref[2]))
    dx, dy = x[0] - x_ref[0], x[1] - x_ref[1]
    rows = (c * dx + s * dy, -s * dx + c * dy, x[2] - x_ref[2])     # written out: no FMA in a matmul
    return ca.vertcat(*rows) if symbolic else np.array(rows)
