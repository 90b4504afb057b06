"""Off-screen frames of the MuJoCo scene, labels and video files.

The GL backend is chosen in ``scbf_mujoco/__init__.py`` before MuJoCo is
imported (MuJoCo reads ``MUJOCO_GL`` at import): EGL when libEGL is present,
OSMesa otherwise. Videos go through mediapy with imageio-ffmpeg's bundled
ffmpeg binary, so no system ffmpeg is needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..problem.reference import path_points
from ..problem.scenario import Scenario

REFERENCE_RGBA = (0.1, 0.1, 0.1, 0.9)
BELIEVED_RGBA = (0.1, 0.7, 0.2, 1.0)
PREDICTED_RGBA = (0.0, 0.75, 0.9, 1.0)
TRAIL_RGBA = (0.2, 0.3, 0.9, 1.0)
GOAL_RGBA = (0.1, 0.7, 0.2, 0.8)


class RenderError(RuntimeError):
    """Off-screen rendering is not available; the message says how to get it."""


@dataclass(frozen=True)
class Overlay:
    """What a controller wants drawn: believed obstacle circles, its predicted path, the driven trail."""

    believed: tuple[tuple[float, float, float], ...] = ()     # (cx, cy, radius incl. robot footprint)
    predicted: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    trail: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


def _top_camera(scenario: Scenario, aspect: float, obstacles=None) -> tuple[mujoco.MjvCamera, float]:
    """A top-down view of the start, the path and the obstacles (a moving one over the whole
    episode, clipped to 2 m around the rest, where it comes from far), and the half height in
    metres of what it sees."""
    points = [scenario.x0[:2], *path_points(scenario, 50)]
    if scenario.task.kind == "tracking":
        points.append(scenario.task.waypoints[-1])
    if scenario.layout is not None:            # every layout of the scenario in the same view
        points += [np.asarray(corner) for corner in scenario.layout.region]
    core = np.asarray(points)
    core_lo, core_hi = core.min(axis=0) - 2.0, core.max(axis=0) + 2.0
    duration = scenario.Ts * scenario.episode_steps
    for o in scenario.obstacles if obstacles is None else obstacles:
        for c in (o.center, o.center_at(duration)) if o.moving else (o.center,):
            c = np.clip(c, core_lo, core_hi)
            points += [c + o.radius, c - o.radius]
    points = np.asarray(points)
    lo, hi = points.min(axis=0) - 0.6, points.max(axis=0) + 0.6
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = [*(lo + hi) / 2, 0.0]
    cam.elevation = -90.0
    cam.azimuth = 90.0
    half_height = max((hi[1] - lo[1]) / 2, (hi[0] - lo[0]) / 2 / aspect)
    cam.distance = half_height / np.tan(np.deg2rad(45.0 / 2))   # default fovy 45 degrees
    return cam, half_height


class SceneRenderer:
    """Top-down frames of a world, with the reference, goal and controller overlays drawn in."""

    def __init__(self, world, scenario: Scenario, width: int = 480, height: int = 360):
        try:
            self.renderer = mujoco.Renderer(world.model, height=height, width=width, max_geom=4000)
        except Exception as err:  # the GL backends raise several unrelated types
            raise RenderError(
                f"off-screen rendering failed ({type(err).__name__}: {err}). Install an off-screen GL: "
                "EGL (Debian: libegl1) or OSMesa (Debian: libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa."
            ) from None
        self.scenario = scenario
        self.camera, half_height = _top_camera(scenario, width / height, world.obstacles)
        self.pixels_per_metre = height / (2 * half_height)
        self.reference = path_points(scenario)

    def _add(self, geom_type: int, size, pos, mat=None, rgba=(1, 1, 1, 1)) -> mujoco.MjvGeom | None:
        scene = self.renderer.scene
        if scene.ngeom >= scene.maxgeom:
            return None
        g = scene.geoms[scene.ngeom]
        rotation = np.eye(3) if mat is None else np.asarray(mat, float)
        mujoco.mjv_initGeom(g, geom_type, np.asarray(size, float), np.asarray(pos, float),
                            rotation.reshape(9), np.asarray(rgba, np.float32))
        scene.ngeom += 1
        return g

    def _polyline(self, points: np.ndarray, rgba, width: float = 0.012, z: float = 0.005) -> None:
        """Segments of GL lines ``2 width`` metres wide (at least 2 pixels). Lines, not capsules: with
        a software renderer (Mesa's llvmpipe behind EGL or OSMesa) the 200 capsules of a reference
        path cost 78 ms a frame, the lines under 1 ms."""
        pixels = max(2.0, 2 * width * self.pixels_per_metre)
        for a, b in zip(points[:-1], points[1:]):
            g = self._add(mujoco.mjtGeom.mjGEOM_LINE, [pixels, 0, 0], [0, 0, 0], rgba=rgba)
            if g is None:
                return
            mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_LINE, pixels, np.array([a[0], a[1], z]),
                                 np.array([b[0], b[1], z]))

    def frame(self, data: mujoco.MjData, overlay: Overlay = Overlay()) -> np.ndarray:
        self.renderer.update_scene(data, camera=self.camera)
        if self.scenario.task.kind == "goal":
            gx, gy = self.scenario.task.goal
            self._add(mujoco.mjtGeom.mjGEOM_CYLINDER, [self.scenario.task.goal_tolerance, 0.002, 0],
                      [gx, gy, 0.003], rgba=GOAL_RGBA)
        else:
            self._polyline(self.reference, REFERENCE_RGBA, width=0.008)
        angles = np.linspace(0, 2 * np.pi, 49)
        for cx, cy, r in overlay.believed:
            circle = np.column_stack([cx + r * np.cos(angles), cy + r * np.sin(angles)])
            self._polyline(circle, BELIEVED_RGBA, width=0.01, z=0.32)
        if len(overlay.trail) > 1:
            self._polyline(np.asarray(overlay.trail)[::2], TRAIL_RGBA, width=0.01)
        if len(overlay.predicted) > 1:
            self._polyline(np.asarray(overlay.predicted), PREDICTED_RGBA, width=0.014, z=0.33)
        return self.renderer.render().copy()

    def close(self) -> None:
        self.renderer.close()


def label(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """Write text lines in the top-left corner of a frame."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    text = "\n".join(lines)
    box = draw.multiline_textbbox((6, 4), text)
    draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(255, 255, 255))
    draw.multiline_text((6, 4), text, fill=(0, 0, 0))
    return np.asarray(image)
