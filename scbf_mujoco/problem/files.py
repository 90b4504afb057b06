"""Files a run leaves behind, written so that a killed run never leaves one half-written."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary name beside ``path`` to write to; renamed over ``path`` when the block ends
    without an exception, removed when it raises.

    Args:
        path: the file the block produces.
        suffix: added to the temporary name (keep the extension where a writer reads it,
            e.g. ``".partial.mp4"``).

    Yields:
        The temporary path.
    """
    path = Path(path)
    tmp = path.with_name(path.name + suffix)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_atomic(path: str | Path, content: str | bytes) -> Path:
    """Write ``content`` to a temporary name beside ``path``, then rename it over ``path``.

    Args:
        path: the file to (over)write.
        content: text (UTF-8) or bytes.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        if isinstance(content, bytes):
            tmp.write_bytes(content)
        else:
            tmp.write_text(content, encoding="utf-8")
    return path


def write_json(path: str | Path, data: Any, indent: int | None = 2) -> Path:
    """``data`` as JSON (``indent=None`` for one compact line), written atomically."""
    return write_atomic(path, json.dumps(data, indent=indent) + "\n")
