"""Compiled NLP callbacks, cached on disk.

CasADi writes the C code of an NLP's callbacks (f, g, their derivatives and the
Hessian of the Lagrangian); gcc turns it into a shared library once, keyed by a
hash of the source, and later solvers load the library instead of interpreting
the expression graph (about 2x faster here). Set ``SCBF_MUJOCO_COMPILE=0`` to
switch compilation off, ``SCBF_MUJOCO_CACHE`` to move the cache (default
``~/.cache/scbf_mujoco``), ``SCBF_MUJOCO_CFLAGS`` to change the optimisation flags
(default ``DEFAULT_CFLAGS``; the flags are part of the cache key).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca

from ..problem.files import atomic_path


def enabled() -> bool:
    """Whether compiled callbacks are wanted and a C compiler is there."""
    if os.environ.get("SCBF_MUJOCO_COMPILE", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    return shutil.which(os.environ.get("CC", "gcc")) is not None


DEFAULT_CFLAGS = "-O1"


def compiler_flags() -> list[str]:
    """The optimisation flags for generated code (``SCBF_MUJOCO_CFLAGS`` or the default)."""
    return os.environ.get("SCBF_MUJOCO_CFLAGS", DEFAULT_CFLAGS).split()


def cache_dir() -> Path:
    return Path(os.environ.get("SCBF_MUJOCO_CACHE", Path.home() / ".cache" / "scbf_mujoco"))


def _cached_build(prefix: str, write_source, quiet: bool) -> Path:
    """Generate C code into a temporary folder (``write_source(name)`` writes ``name`` in the cwd),
    then return the cached library of that exact source, compiling it the first time."""
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)                      # CasADi writes generated files into the cwd
        try:
            write_source(f"{prefix}.c")
        finally:
            os.chdir(cwd)
        source = Path(tmp) / f"{prefix}.c"
        flags = compiler_flags()
        digest = hashlib.sha256(source.read_bytes() + " ".join(flags).encode()).hexdigest()[:20]
        library = directory / f"{prefix}_{digest}.so"
        if not library.exists():
            if not quiet:
                print(f"scbf_mujoco: compiling {prefix} once ({source.stat().st_size // 1024} KiB of C); "
                      f"cached in {directory}", file=sys.stderr, flush=True)
            # One temporary name per process: two may compile the same library at once.
            with atomic_path(library, suffix=f".{os.getpid()}.tmp") as partial:   # never half-written
                subprocess.run([os.environ.get("CC", "gcc"), *flags, "-shared", "-fPIC", str(source), "-o",
                                str(partial)], check=True, capture_output=True)
    return library


def compiled_library(solver: ca.Function, quiet: bool = False) -> Path:
    """The shared library of ``solver``'s NLP callbacks (for ``nlpsol(name, plugin, library)``).

    Each callback is written with its common subexpressions merged (CasADi's ``cse``): the
    same values to the last bit in 16% fewer instructions (the Hessian of the Lagrangian:
    112,145 -> 93,915 at N = 20 with 2 obstacles), which matters because the generated code
    is straight-line and its solves are bound by fetching it. Build the solver with
    ``expand`` (SX callbacks): an MX function would be expanded to SX here, with its own,
    different derivative code."""
    def write(name: str) -> None:
        generator = ca.CodeGenerator(name)
        for function in [solver.oracle()] + [solver.get_function(n) for n in solver.get_function()]:
            generator.add(_merged(function))
        generator.generate()
    return _cached_build("nlp", write, quiet)


def _merged(function: ca.Function) -> ca.Function:
    """The same SX function (name, inputs, outputs, sparsity) with common subexpressions merged."""
    inputs = function.sx_in()
    return ca.Function(function.name(), inputs, function.call(inputs), function.name_in(), function.name_out(),
                       {"cse": True})


def compiled_function(function: ca.Function, quiet: bool = False) -> ca.Function:
    """``function`` compiled to C and loaded back (``casadi.external``), cached like the NLP."""
    return ca.external(function.name(), str(_cached_build(function.name(), function.generate, quiet)))
