"""Compiled CasADi functions, cached on disk by the hash of their C source.

The NLP's derivative functions (Hessian of the Lagrangian, constraint Jacobian, objective gradient) are
SX graphs that CasADi's virtual machine interprets at every solver iteration. Generated as C and
compiled, the same functions evaluate several times faster. Compiling the source of a long horizon takes
a minute or more, so the shared library is kept in a cache folder under the SHA-256 of (C source,
compiler, flags, CasADi version): every later controller with the same NLP structure -- parameters such as
the speed, weights, obstacles and learned expansion points are NLP parameters, not constants -- loads it in
milliseconds, across processes, runs and studies.

Cache folder: ``$LMPCC_CODEGEN_CACHE``, else ``$XDG_CACHE_HOME/lmpcc/codegen``, else
``~/.cache/lmpcc/codegen``. Compiler: ``$CC``, else ``cc``. Concurrent processes that need the same
library wait on a lock file instead of compiling it twice; a library is written under a temporary name
and renamed into place, so a reader never loads a half-written file.

The setting (:attr:`lmpcc.control.params.SolverParams.codegen`, :data:`CODEGEN_SETTINGS`): ``True`` compiles
(a missing compiler is a :class:`CodegenError`), ``False`` never does, ``"auto"`` (the default) compiles when
the compiler is found and otherwise warns once per process (:class:`CodegenWarning`) and runs the
interpreter: the same closed loop, slower solves (:func:`resolve`). ``$LMPCC_CODEGEN=off`` (or ``0``,
``false``, ``no``) makes ``"auto"`` mean the interpreter without a warning, for a whole process tree (the
test suite builds dozens of NLP structures and sets it; a study's workers inherit it).

What a first compile costs: the fast path's stage-wise derivatives (:mod:`lmpcc.control.stage_functions`)
are 1-3 MB of C and compile in tens of seconds; IPOPT's whole-NLP Hessian and Jacobian of a 30-stage MPCC
are some 16 MB and compile for several minutes (once per structure: the library is cached).

Progress: a compile (a cache miss) prints to stderr what compiles, where it is cached, one line per
function with the size of its source, and the wall time at the end; inside :func:`announced` the
functions of one NLP are announced together. Cache hits print nothing.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import casadi as ca

__all__ = ["CODEGEN_SETTINGS", "CodegenError", "CodegenWarning", "announced", "cache_dir", "check_setting",
           "compile_function", "compiler", "resolve"]

CODEGEN_SETTINGS = (True, False, "auto")
"""Values of a codegen setting: compile, do not, or compile when a C compiler is found (:func:`resolve`)."""


class CodegenError(RuntimeError):
    """The C compiler is missing or failed."""


class CodegenWarning(UserWarning):
    """``codegen = "auto"`` found no C compiler: the NLP runs in CasADi's interpreter."""


def cache_dir() -> Path:
    """The folder holding the compiled libraries (module docstring)."""
    env = os.environ.get("LMPCC_CODEGEN_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lmpcc" / "codegen"


def compiler() -> str | None:
    """Path of the C compiler (``$CC``, else ``cc``), or None when it is not on PATH."""
    return shutil.which(os.environ.get("CC", "cc"))


def _compiler() -> str:
    path = compiler()
    if path is None:
        raise CodegenError(
            f"codegen needs a C compiler: {os.environ.get('CC', 'cc')!r} (from $CC, default 'cc') was not found "
            "on PATH; install gcc or clang, set CC, or turn codegen off (SolverParams.codegen = False, --no-codegen)"
        )
    return path


_warned = threading.Event()  # the missing compiler is said once per process


def check_setting(owner: str, value: object) -> None:
    """Raise ``ValueError`` unless ``value`` is one of :data:`CODEGEN_SETTINGS` (``1`` is not ``True``)."""
    if not (isinstance(value, bool) or value == "auto" and isinstance(value, str)):
        raise ValueError(f"{owner}.codegen = {value!r} is invalid: expected True, False or 'auto'")


def resolve(setting: bool | str) -> bool:
    """Whether to compile for ``setting`` (:data:`CODEGEN_SETTINGS`): ``"auto"`` compiles when the C compiler
    is found (and ``$LMPCC_CODEGEN`` is not ``off``), else warns once per process (:class:`CodegenWarning`)
    and does not; ``True`` and ``False`` as given (``True`` without a compiler fails later, in
    :func:`compile_function`, with the reason)."""
    check_setting("codegen", setting)
    if setting != "auto":
        return bool(setting)
    if os.environ.get("LMPCC_CODEGEN", "").strip().lower() in ("off", "0", "false", "no"):
        return False
    if compiler() is not None:
        return True
    if not _warned.is_set():
        _warned.set()
        # no file and line: the message is about this machine, not about a line of the caller's code
        warnings.warn_explicit(
            f"no C compiler {os.environ.get('CC', 'cc')!r} (from $CC, default 'cc') on PATH: the MPCC's NLP "
            "derivatives run in CasADi's interpreter (slower solves); install gcc or clang for compiled "
            "derivatives, or pass --no-codegen (SolverParams.codegen = False) to choose the interpreter",
            CodegenWarning, "lmpcc codegen", 0,
        )
    return False


def _say(text: str) -> None:
    print(f"lmpcc codegen: {text}", file=sys.stderr, flush=True)


class _Batch:
    """The compiles of one :func:`announced` block: a heading when the first starts, a line per function,
    the total wall time when the block ends."""

    def __init__(self, label: str) -> None:
        self.label, self.n, self.t0 = label, 0, 0.0

    def started(self, name: str, kb: float, flags: Sequence[str], root: Path) -> None:
        if not self.n:
            self.t0 = time.perf_counter()
            _say(f"compiling the derivatives of {self.label} to C ({' '.join(flags)}), once per NLP structure "
                 f"(cached in {root}: later builds load them; --no-codegen skips this):")
        self.n += 1
        _say(f"  {name}: {kb:.0f} kB of C{' (large: minutes)' if kb > 4000 else ''} ...")

    def ended(self) -> None:
        if self.n:
            _say(f"compiled the {self.n} functions of {self.label} in {time.perf_counter() - self.t0:.1f} s")


_local = threading.local()


@contextlib.contextmanager
def announced(label: str) -> Iterator[None]:
    """Inside, the compiles (cache misses) of :func:`compile_function` are announced together as ``label``'s
    (e.g. ``"mpcc's NLP (N = 40)"``): one line when the first starts, one with the wall time at the end."""
    outer = getattr(_local, "batch", None)
    batch = _local.batch = outer or _Batch(label)
    try:
        yield
    finally:
        _local.batch = outer
        if outer is None:
            batch.ended()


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


def _build(cc: str, flags: list[str], src: str, tmp: Path, lib: Path, fn_name: str) -> None:
    """Compile ``src`` into ``lib`` (through a temporary file renamed into place)."""
    c_file = tmp / "fn.c"
    c_file.write_text(src)
    part = lib.parent / f".{lib.name}.{os.getpid()}.part"
    proc = subprocess.run([cc, *flags, "-fPIC", "-shared", str(c_file), "-o", str(part), "-lm"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        part.unlink(missing_ok=True)
        if proc.returncode < 0:  # the compiler got the user's Ctrl-C (or a SIGTERM): stop as the signal asks
            from lmpcc.interrupt import Interrupted

            raise Interrupted(-proc.returncode)
        raise CodegenError(f"compiling {fn_name!r} with {cc} {' '.join(flags)} failed "
                           f"(exit {proc.returncode}): {proc.stderr.strip()[-2000:]}")
    os.replace(part, lib)


def _locked_build(cc: str, flags: list[str], src: str, tmp: Path, lib: Path, fn_name: str) -> None:
    """:func:`_build` under the library's lock file, announced (another process may be compiling it)."""
    with open(lib.with_suffix(".lock"), "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            _say(f"waiting for another process compiling {fn_name} into {lib.parent} ...")
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if lib.is_file():  # the other process compiled it
                return
            batch = getattr(_local, "batch", None)
            kb = len(src) / 1024
            if batch is not None:
                batch.started(fn_name, kb, flags, lib.parent)
            else:
                _say(f"compiling {fn_name} ({kb:.0f} kB of C, {' '.join(flags)}) into {lib.parent}, once: "
                     "later builds load it ...")
            t0 = time.perf_counter()
            _build(cc, flags, src, tmp, lib, fn_name)
            if batch is None:
                _say(f"compiled {fn_name} in {time.perf_counter() - t0:.1f} s")
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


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
            _locked_build(cc, flags, src, Path(tmp), lib, fn.name())
    return ca.external(fn.name(), str(lib))
