"""Files a run leaves behind, written so that a killed run never leaves one half-written."""

from __future__ import annotations

import contextlib
import functools
import json
import os
import sys
from collections.abc import Callable, Iterator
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
    except BaseException as err:
        with contextlib.suppress(OSError):     # on a read-only folder: keep the error that matters
            tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and not err.filename:        # a full disk names no file
            raise OSError(err.errno, err.strerror, str(path)) from err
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


EXIT_IO_ERROR = 74       # EX_IOERR of sysexits.h
EXIT_INTERRUPTED = 130   # 128 + SIGINT, as a shell reports a command ended by Ctrl-C


def reports_os_errors(prog: str, resume: str = "") -> Callable[[Callable[..., int]], Callable[..., int]]:
    """For a command's ``main(argv)``: an ``OSError`` (a full disk, a read-only output folder, a
    file that cannot be read) ends the command with one line on stderr naming the file, and exit
    status EXIT_IO_ERROR, instead of a traceback; Ctrl-C ends it with one line and EXIT_INTERRUPTED.
    Every file is written atomically, so what was written before (the last checkpoint, finished
    cells) is complete; ``resume`` says how the command continues from it."""
    def wrap(main: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(main)
        def guarded(argv=None) -> int:
            then = f"; {resume}" if resume else ""
            try:
                return main(argv)
            except OSError as err:
                where = f": {err.filename}" if err.filename else ""
                print(f"{prog}: stopped: {err.strerror or err}{where} (the files written before are complete{then})",
                      file=sys.stderr)
                return EXIT_IO_ERROR
            except KeyboardInterrupt:
                print(f"\n{prog}: interrupted (the files written before are complete{then})", file=sys.stderr)
                return EXIT_INTERRUPTED
        return guarded
    return wrap
