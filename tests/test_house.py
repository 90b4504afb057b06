"""The house: commands on top, the library in rooms, and imports that only run downwards.

Read from the source (every import, at module level or inside a function), not from what
happens to be imported at run time, so a lazy import cannot hide an upward arrow."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "scbf_mujoco"

# From the ground up: a room may import itself and the rooms before it, never one after it.
ROOMS = ("problem", "sim", "control", "controllers", "episodes", "learning", "reporting")
COMMANDS = ("run", "benchmark", "soak", "solverbench", "bench", "gradcheck", "calibration", "solvercheck")
ALIASES = {"scbf_mujoco.bench": "scbf_mujoco.solverbench"}   # a command's former name, for users' scripts


def room_of(module: str) -> str:
    """'scbf_mujoco.control.mpc' -> 'control'; a top-level module -> its own name."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def imported_modules(path: Path) -> set[str]:
    """Every scbf_mujoco module that ``path`` imports, with relative imports resolved."""
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    package = list(rel.parts[:-1]) if rel.name != "__init__" else list(rel.parts[:-1])
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("scbf_mujoco"):
                if node.module is None or target.count(".") == 0:   # from . import a, b
                    found.update(f"{target}.{a.name}" for a in node.names)
                else:
                    found.add(target)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("scbf_mujoco"))
    return found


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        out[".".join(parts)] = path
    return out


def test_the_top_level_holds_the_commands_and_nothing_else():
    top = {p.stem for p in PACKAGE.glob("*.py")} - {"__init__"}
    assert top == set(COMMANDS), f"not a command, or a command missing: {sorted(top ^ set(COMMANDS))}"
    rooms = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert rooms == set(ROOMS), sorted(rooms ^ set(ROOMS))


@pytest.mark.parametrize("module", sorted(modules()))
def test_imports_run_downwards(module):
    path = modules()[module]
    here = room_of(module)
    for target in sorted(imported_modules(path)):
        there = room_of(target)
        if module == "scbf_mujoco":
            pytest.fail(f"the package's __init__ imports {target}: importing scbf_mujoco must stay cheap")
        if there in COMMANDS:
            assert here not in ROOMS, f"{module} (room {here}) imports the command {target}"
            assert here == there or ALIASES.get(module) == target, f"the command {module} imports the command {target}"
            continue
        assert there in ROOMS, f"{module} imports {target}, which is in no room"
        if here in ROOMS:
            assert ROOMS.index(there) <= ROOMS.index(here), (
                f"{module} (room {here}) imports {target} (room {there}, above it)")


def test_the_checker_sees_an_upward_import(tmp_path):
    """The rule can fail: a control module importing the episodes room is caught."""
    fake = PACKAGE / "control" / "_house_probe.py"
    fake.write_text("def f():\n    from ..episodes.rollout import run_episode\n    return run_episode\n")
    try:
        assert imported_modules(fake) == {"scbf_mujoco.episodes.rollout"}
        with pytest.raises(AssertionError, match="above it"):
            test_imports_run_downwards("scbf_mujoco.control._house_probe")
    finally:
        fake.unlink()
