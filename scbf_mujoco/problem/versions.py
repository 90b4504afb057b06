"""The software that made a result: every result file lists it, since the versions of the physics
and the solvers move the numbers (docs/guide.md, "Same numbers, same versions")."""

from __future__ import annotations

import platform
import re
from importlib import metadata

# what decides a closed loop's arithmetic (the rest only draws, writes or schedules)
NUMERIC = ("mujoco", "casadi", "numpy", "scipy")


def software_versions() -> dict[str, str]:
    """Python's and the installed versions of this package and of :data:`NUMERIC`."""
    versions = {"python": platform.python_version(), "scbf-mujoco": metadata.version("scbf-mujoco")}
    for name in NUMERIC:
        versions[name] = metadata.version(name)
    return versions


def code_version() -> str:
    """``git describe --always --dirty`` of the checkout this package runs from, else its version."""
    import subprocess
    from pathlib import Path

    here = Path(__file__).resolve().parent
    try:
        done = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=here,
                              capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        done = None
    if done is not None and done.returncode == 0 and done.stdout.strip():
        return done.stdout.strip()
    return metadata.version("scbf-mujoco")


def pinned_versions() -> dict[str, str]:
    """The exact versions this package's metadata requires (``name==version``), by name."""
    pins = {}
    for requirement in metadata.requires("scbf-mujoco") or []:
        match = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)\s*==\s*([^;\s]+)\s*", requirement)
        if match:
            pins[match.group(1).lower()] = match.group(2)
    return pins


def mismatched_pins() -> dict[str, tuple[str, str]]:
    """Pinned packages installed at another version: {name: (pinned, installed)}."""
    return {name: (version, metadata.version(name)) for name, version in pinned_versions().items()
            if metadata.version(name) != version}
