"""Compiled CasADi functions, cached on disk by the hash of their C source.

The NLP's derivative functions (Hessian of the Lagrangian, constraint Jacobian, objective gradient) are
SX graphs that CasADi's virtual machine interprets at every solver iteration. Generated as C and
compiled, the same functions evaluate several times faster. Compiling the source of a long horizon takes
minutes, so the shared library is kept in a cache
folder under the SHA-256 of (C source, compiler, flags, CasADi version): every later controller with the
same NLP structure -- parameters such as the speed, weights, obstacles and learned expansion points are
NLP parameters, not constants -- loads it in milliseconds, across processes and runs.

Cache folder: ``$LMPCC_CODEGEN_CACHE``, else ``$XDG_CACHE_HOME/lmpcc/codegen``, else
``~/.cache/lmpcc/codegen``. Compiler: ``$CC``, else ``cc``. Concurrent processes that need the same
library wait on a lock file instead of compiling it twice; a library is written under a temporary name
and renamed into place, so a reader never loads a half-written file.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import casadi as ca

__all__ = ["CodegenError", "cache_dir", "compile_function"]


class CodegenError(RuntimeError):
    """The C compiler is missing or failed."""


def cache_dir() -> Path:
    """The folder holding the compiled libraries (module docstring)."""
    env = os.environ.get("LMPCC_CODEGEN_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lmpcc" / "codegen"


def _compiler() -> str:
    cc = os.environ.get("CC", "cc")
    path = shutil.which(cc)
    if path is None:
        raise CodegenError(
            f"codegen needs a C compiler: {cc!r} (from $CC, default 'cc') was not found on PATH; install gcc "
            "or clang, set CC, or turn codegen off (SolverParams.codegen = False, no --codegen)"
        )
    return path


def _source(fn: ca.Function, workdir: Path) -> str:
    """C source of ``fn`` alone (CasADi's code generator writes into the current folder)."""
    name = "lmpcc_" + hashlib.sha1(fn.name().encode()).hexdigest()[:8]
    here = os.getcwd()
    try:
        os.chdir(workdir)
        gen = ca.CodeGenerator(name + ".c", {"with_header": False})
        gen.add(fn)
        gen.generate()
        return (workdir / (name + ".c")).read_text()
    finally:
        os.chdir(here)


def compile_function(fn: ca.Function, flags: Sequence[str] = ("-O1",), folder: str | Path | None = None) -> ca.Function:
    """``fn`` as a compiled external function with the same name, inputs and outputs.

    Args:
        fn: a CasADi function whose graph can be generated as C (SX or MX of generatable nodes).
        flags: optimisation and other flags for the compiler (``-fPIC -shared`` are added).
        folder: cache folder (default :func:`cache_dir`).

    Raises:
        CodegenError: no compiler, or the compiler failed (its message is included).
    """
    if not isinstance(fn, ca.Function):
        raise ValueError(f"compile_function: fn = {fn!r} is invalid: expected a casadi.Function")
    flags = [str(f) for f in flags]
    cc = _compiler()
    root = Path(folder) if folder is not None else cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lmpcc-codegen-") as tmp:
        src = _source(fn, Path(tmp))
        digest = hashlib.sha256(
            "\0".join([src, os.path.basename(cc), " ".join(flags), ca.__version__]).encode()
        ).hexdigest()[:20]
        lib = root / f"{fn.name()}-{digest}.so"
        if not lib.is_file():
            with open(root / f"{fn.name()}-{digest}.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be compiling the same library
                try:
                    if not lib.is_file():
                        c_file = Path(tmp) / "fn.c"
                        c_file.write_text(src)
                        part = root / f".{lib.name}.{os.getpid()}.part"
                        proc = subprocess.run(
                            [cc, *flags, "-fPIC", "-shared", str(c_file), "-o", str(part), "-lm"],
                            capture_output=True,
                            text=True,
                        )
                        if proc.returncode != 0:
                            part.unlink(missing_ok=True)
                            raise CodegenError(
                                f"compiling {fn.name()!r} with {cc} {' '.join(flags)} failed "
                                f"(exit {proc.returncode}): {proc.stderr.strip()[-2000:]}"
                            )
                        os.replace(part, lib)
                finally:
                    fcntl.flock(lock, fcntl.LOCK_UN)
    return ca.external(fn.name(), str(lib))
