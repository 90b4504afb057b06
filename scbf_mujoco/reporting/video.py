"""Videos of episodes: H.264 mp4 files written with mediapy and imageio-ffmpeg's ffmpeg."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..problem.files import atomic_path


def side_by_side(left: Sequence[np.ndarray], right: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Two frame sequences as one, the shorter padded with its last frame."""
    n = max(len(left), len(right))

    def pad(seq: Sequence[np.ndarray]) -> list[np.ndarray]:
        return list(seq) + [seq[-1]] * (n - len(seq))

    gap = np.full((left[0].shape[0], 6, 3), 255, dtype=np.uint8)
    return [np.concatenate([a, gap, b], axis=1) for a, b in zip(pad(left), pad(right))]


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: float) -> Path:
    """Write an H.264 mp4 with mediapy, using imageio-ffmpeg's ffmpeg binary."""
    import imageio_ffmpeg
    import mediapy

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    with atomic_path(path, suffix=".partial" + path.suffix) as tmp:
        mediapy.write_video(tmp, np.asarray(frames), fps=fps)
    return path


def video_frame_count(path: str | Path) -> int:
    """Number of frames in a video, counted by decoding it with imageio-ffmpeg."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    next(reader)  # metadata
    count = sum(1 for _ in reader)
    reader.close()
    return count
