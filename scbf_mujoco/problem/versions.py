"""The software that made a result: every result file lists it, since the versions of the physics
and the solvers move the numbers (docs/guide.md, "Same numbers, same versions")."""

from __future__ import annotations

import platform
import re
from importlib import metadata
from pathlib import Path

# what decides a closed loop's arithmetic (the rest only draws, writes or schedules)
NUMERIC = ("mujoco", "casadi", "numpy", "scipy")


def software_versions() -> dict[str, str]:
    """Python's and the installed versions of this package and of :data:`NUMERIC`."""
    versions = {"python": platform.python_version(), "scbf-mujoco": metadata.version("scbf-mujoco")}
    for name in NUMERIC:
        versions[name] = metadata.version(name)
    return versions


# what a result depends on in a checkout: the package, the robot's model, the scenario files
CODE_PATHS = ("scbf_mujoco", "models", "scenarios")


def code_version(root: Path | None = None) -> str:
    """The last commit that changed :data:`CODE_PATHS` in the checkout ``root`` (default: the one this
    package runs from), 12 hex digits, ``-dirty`` when they hold uncommitted changes: a commit of docs
    or tests alone leaves it, so two results of one code version come from the same code. Outside a
    git checkout, the package's version."""
    import subprocess

    root = Path(__file__).resolve().parents[2] if root is None else Path(root)

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args, "--", *CODE_PATHS], cwd=root, capture_output=True, text=True,
                                  timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    if (root / ".git").exists() and (root / CODE_PATHS[0]).is_dir():
        commit, changes = git("log", "-1", "--format=%H"), git("status", "--porcelain")
        if commit:
            return commit[:12] + ("-dirty" if changes else "")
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
