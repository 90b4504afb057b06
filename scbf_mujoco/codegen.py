"""Compiled NLP callbacks, cached on disk.

CasADi writes the C code of an NLP's callbacks (f, g, their derivatives and the
Hessian of the Lagrangian); gcc turns it into a shared library once, keyed by a
hash of the source, and later solvers load the library instead of interpreting
the expression graph (about 2x faster here). Set ``SCBF_MUJOCO_COMPILE=0`` to
switch compilation off, ``SCBF_MUJOCO_CACHE`` to move the cache (default
``~/.cache/scbf_mujoco``).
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


def enabled() -> bool:
    """Whether compiled callbacks are wanted and a C compiler is there."""
    if os.environ.get("SCBF_MUJOCO_COMPILE", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    return shutil.which(os.environ.get("CC", "gcc")) is not None


def cache_dir() -> Path:
    return Path(os.environ.get("SCBF_MUJOCO_CACHE", Path.home() / ".cache" / "scbf_mujoco"))


def compiled_library(solver: ca.Function, quiet: bool = False) -> Path:
    """The shared library of ``solver``'s NLP callbacks, compiling it if it is not cached yet."""
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        source = Path(tmp) / "nlp.c"
        cwd = os.getcwd()
        os.chdir(tmp)                      # generate_dependencies writes next to the cwd
        try:
            solver.generate_dependencies("nlp.c")
        finally:
            os.chdir(cwd)
        digest = hashlib.sha256(source.read_bytes()).hexdigest()[:20]
        library = directory / f"nlp_{digest}.so"
        if library.exists():
            return library
        if not quiet:
            print(f"scbf_mujoco: compiling the MPC's NLP once ({source.stat().st_size // 1024} KiB of C, "
                  "about 20 s); cached in " + str(directory), file=sys.stderr, flush=True)
        partial = Path(tmp) / library.name
        subprocess.run([os.environ.get("CC", "gcc"), "-O1", "-shared", "-fPIC", str(source), "-o", str(partial)],
                       check=True, capture_output=True)
        os.replace(partial, library)       # atomic: a half-written library is never loaded
    return library


def compiled_function(function: ca.Function, quiet: bool = False) -> ca.Function:
    """``function`` compiled to C and loaded back (``casadi.external``), cached like the NLP."""
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    name = function.name()
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            function.generate(f"{name}.c")
        finally:
            os.chdir(cwd)
        source = Path(tmp) / f"{name}.c"
        digest = hashlib.sha256(source.read_bytes()).hexdigest()[:20]
        library = directory / f"{name}_{digest}.so"
        if not library.exists():
            if not quiet:
                print(f"scbf_mujoco: compiling {name} once; cached in {directory}", file=sys.stderr, flush=True)
            partial = Path(tmp) / library.name
            subprocess.run([os.environ.get("CC", "gcc"), "-O1", "-shared", "-fPIC", str(source), "-o", str(partial)],
                           check=True, capture_output=True)
            os.replace(partial, library)
    return ca.external(name, str(library))
