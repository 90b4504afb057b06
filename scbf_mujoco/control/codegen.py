"""Compiled NLP callbacks, cached on disk.

CasADi writes the C code of an NLP's callbacks (f, g, their derivatives and the
Hessian of the Lagrangian); gcc turns it into a shared library once, keyed by what
determines that code (:func:`cache_key`), and later solvers load the library instead of interpreting
the expression graph (about 2x faster here). Set ``SCBF_MUJOCO_COMPILE=0`` to
switch compilation off, ``SCBF_MUJOCO_CACHE`` to move the cache (default
``~/.cache/scbf_mujoco``), ``SCBF_MUJOCO_CFLAGS`` to change the optimisation flags
(default ``DEFAULT_CFLAGS``; the flags, and with ``-march=native`` the processor, are part
of the cache key).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import platform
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


# -march=native: the callbacks in this processor's instructions (a Hessian call 0.098 -> 0.062 ms
# here); -ffp-contract=off: no fused multiply-adds, so the same numbers to the last bit as
# plain -O1 and as the interpreted callbacks; -O1: compiling takes 18-21 s, -O2 and -O3 55-63 s.
DEFAULT_CFLAGS = "-O1 -march=native -ffp-contract=off"
PORTABLE_CFLAGS = "-O1"      # where the compiler does not know -march=native


def compiler_flags() -> list[str]:
    """The optimisation flags for generated code (``SCBF_MUJOCO_CFLAGS`` or the default)."""
    return os.environ.get("SCBF_MUJOCO_CFLAGS", DEFAULT_CFLAGS).split()


@functools.cache
def processor_identity() -> str:
    """What -march=native compiles for: the processor's model and instruction-set flags (Linux), or
    what the platform module says. A cache shared by machines of other processors never hands one
    of them a library with instructions it lacks."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    wanted = [line for line in lines if line.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
    described = sorted(set(wanted)) or [platform.machine(), platform.processor()]
    return "\n".join(described)


# Bumped whenever the way C code is written from the functions changes (e.g. _merged), since the
# cache is keyed by what goes in, not by the source that comes out.
RECIPE = b"scbf-codegen-2"


def cache_key(material: bytes, flags: list[str]) -> str:
    """The library's name in the cache: what determines its source (the functions, serialized,
    CasADi's version, the recipe), its flags and, for native code, the processor."""
    native = any(flag.startswith(("-march=native", "-mcpu=native", "-mtune=native")) for flag in flags)
    identity = processor_identity().encode() if native else b""
    return hashlib.sha256(material + RECIPE + ca.__version__.encode() + " ".join(flags).encode()
                          + identity).hexdigest()[:20]


def cache_dir() -> Path:
    return Path(os.environ.get("SCBF_MUJOCO_CACHE", Path.home() / ".cache" / "scbf_mujoco"))


class LibraryBuild:
    """A library of the cache: there already, or being compiled into it by a gcc process in the
    background until :meth:`wait`. Two started one after the other compile at once, on two cores:
    the NLP's callbacks and the policy Jacobian (34) of a controller about to learn are 20 s of
    gcc each the first time."""

    def __init__(self, library: Path, compiling: tuple | None = None):
        self.library = library
        self._compiling = compiling          # (exit stack, gcc process, its command, flags)

    def wait(self) -> Path:
        """The library's path, once it is compiled; the lock is released and the C code removed."""
        if self._compiling is None:
            return self.library
        stack, process, command, flags = self._compiling
        self._compiling = None
        try:
            _, err = process.communicate()
            if process.returncode != 0:
                if " ".join(flags) != DEFAULT_CFLAGS:   # flags the user asked for: their error is theirs to see
                    raise subprocess.CalledProcessError(process.returncode, command, stderr=err)
                # A compiler without -march=native (some clang and cross compilers): the portable
                # flags, the same numbers, slower callbacks.
                subprocess.run(command[:1] + PORTABLE_CFLAGS.split() + command[1 + len(flags):], check=True,
                               capture_output=True)
        except BaseException:
            stack.__exit__(*sys.exc_info())      # the partial library removed, the lock released
            raise
        stack.close()                            # renamed into place, C code removed, lock released
        return self.library


def start_build(prefix: str, material: bytes, write_source, quiet: bool) -> LibraryBuild:
    """The library of the functions that ``material`` identifies, found in the cache, or started:
    C code is generated into a temporary folder (``write_source(name)`` writes ``name`` in the cwd)
    and gcc compiles it in the background. A cached library is found without generating anything:
    writing the C code of an NLP's callbacks with merged subexpressions takes seconds (5.5 s of a
    6.8 s controller construction on ``forest_sparse``), serializing what determines it milliseconds."""
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    flags = compiler_flags()
    library = directory / f"{prefix}_{cache_key(material, flags)}.so"
    if library.exists():
        return LibraryBuild(library)
    stack = contextlib.ExitStack()
    try:
        stack.enter_context(_one_compiler(library))
        if library.exists():                 # the process that held the lock compiled it
            stack.close()
            return LibraryBuild(library)
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(dir=directory)))
        cwd = os.getcwd()
        os.chdir(tmp)                        # CasADi writes generated files into the cwd
        try:
            write_source(f"{prefix}.c")
        finally:
            os.chdir(cwd)
        source = tmp / f"{prefix}.c"
        if not quiet:
            print(f"scbf_mujoco: compiling {prefix} once ({source.stat().st_size // 1024} KiB of C); "
                  f"cached in {directory}", file=sys.stderr, flush=True)
        # One temporary name per process: two may compile the same library at once (no POSIX locks).
        partial = stack.enter_context(atomic_path(library, suffix=f".{os.getpid()}.tmp"))   # never half-written
        command = [os.environ.get("CC", "gcc"), *flags, "-shared", "-fPIC", str(source), "-o", str(partial)]
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    except BaseException:
        stack.__exit__(*sys.exc_info())
        raise
    return LibraryBuild(library, (stack, process, command, flags))


@contextlib.contextmanager
def _one_compiler(library: Path):
    """Hold ``library``'s lock file: processes that need the same library at once (workers of one
    run, two runs sharing the cache) wait for the first one's compile instead of each compiling it."""
    try:
        import fcntl
    except ImportError:                      # no POSIX locks: each compiles, atomic_path keeps it whole
        yield
        return
    with open(library.with_name(library.name + ".lock"), "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def compiled_library(solver: ca.Function, quiet: bool = False) -> Path:
    """The shared library of ``solver``'s NLP callbacks (for ``nlpsol(name, plugin, library)``)
    (:func:`start_compiled_library`, waited for)."""
    return start_compiled_library(solver, quiet).wait()


def start_compiled_library(solver: ca.Function, quiet: bool = False) -> LibraryBuild:
    """The shared library of ``solver``'s NLP callbacks, found or started (:class:`LibraryBuild`).

    Each callback is written with its common subexpressions merged (CasADi's ``cse``): the
    same values to the last bit in 16% fewer instructions (the Hessian of the Lagrangian:
    112,145 -> 93,915 at N = 20 with 2 obstacles), which matters because the generated code
    is straight-line and its solves are bound by fetching it. Build the solver with
    ``expand`` (SX callbacks): an MX function would be expanded to SX here, with its own,
    different derivative code."""
    functions = [solver.oracle()] + [solver.get_function(n) for n in solver.get_function()]

    def write(name: str) -> None:
        generator = ca.CodeGenerator(name)
        for function in functions:
            generator.add(_merged(function))
        generator.generate()
    # The derivatives are CasADi's, determined by the oracle and CasADi's version; their names,
    # sizes and output sparsity are added as a check on that.
    material = nlp_identity(solver) + repr(
        [(f.name(), f.n_instructions(), f.nnz_out(), f.size_out(0)) for f in functions[1:]]).encode()
    return start_build("nlp", material, write, quiet)


def _merged(function: ca.Function) -> ca.Function:
    """The same SX function (name, inputs, outputs, sparsity) with common subexpressions merged."""
    inputs = function.sx_in()
    return ca.Function(function.name(), inputs, function.call(inputs), function.name_in(), function.name_out(),
                       {"cse": True})


def compiled_function_of(name: str, material: bytes, build, quiet: bool = False,
                         started: LibraryBuild | None = None) -> ca.Function:
    """The compiled function ``name`` that ``material`` identifies, loaded from the cache; ``build()``
    makes the function only when it has to be generated and compiled (the first time).
    ``started``: its build begun earlier (:func:`start_compiled_function`)."""
    library = (started or start_compiled_function(name, material, build, quiet)).wait()
    return ca.external(name, str(library))


def start_compiled_function(name: str, material: bytes, build, quiet: bool = False) -> LibraryBuild:
    """The library of :func:`compiled_function_of`, found or started (:class:`LibraryBuild`)."""
    return start_build(name, material, lambda source: build().generate(source), quiet)


def stored_function_of(name: str, material: bytes, build) -> ca.Function:
    """The function ``name`` that ``material`` identifies, for interpreted use: built by ``build()``
    once per machine and kept in the cache serialized. Loading it takes a fifth of building it
    (0.5 s against 2.7 s for the policy Jacobian (34) of tracking, whose merging of common
    subexpressions is what costs) and gives the same function, to the last bit. Where the cache
    cannot be written, the function is built each time."""
    path = cache_dir() / f"{name}_{cache_key(material, [])}.casadi"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with _one_compiler(path):            # processes that need it at once: one builds, the others load
            if path.exists():
                with contextlib.suppress(RuntimeError):          # unreadable (another CasADi?): built again
                    return ca.Function.load(str(path))
            function = build()
            with atomic_path(path, suffix=f".{os.getpid()}.tmp") as partial:   # never half-written
                function.save(str(partial))
            return function
    except OSError:                          # a read-only or full cache: nothing kept, nothing lost
        return build()


def nlp_identity(solver: ca.Function) -> bytes:
    """What determines an nlpsol's problem: its oracle (x, p -> f, g), serialized."""
    return solver.oracle().serialize().encode()
