"""Atomic file output: a crash mid-write never leaves a truncated log, model or summary behind.

Every writer in lmpcc goes through these helpers: the content is written to a temporary file in the
target folder, flushed to disk, and renamed over the target (``os.replace`` is atomic on POSIX). A folder
that must appear whole (a model directory, a cached run) is built beside its target and renamed into place
by :func:`atomic_dir`. Files and folders get the permissions of the user's umask (``mkstemp`` alone would
leave them 0600 / 0700).

A full disk (``ENOSPC``, or a quota: ``EDQUOT``) while writing raises :class:`DiskFullError`, a one-line
error naming the target, after the temporary file or folder is removed: the target is then exactly as it
was before the write (the old content, or nothing).

:func:`content_digest` hashes what a file or folder holds, so that a cached result that depends on a model
folder or a config file named by its path is redone when the content under that path changes.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
import signal
import stat
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable, Iterator

__all__ = ["DiskFullError", "atomic_dir", "atomic_path", "atomic_write_bytes", "atomic_write_many", "atomic_write_text",
           "content_digest", "disk_full", "file_kind", "plain_json", "umask", "write_json"]

DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
"""``errno`` values that mean "no room left": the device is full or the user's quota is used up."""


class DiskFullError(OSError):
    """A write ran out of disk space (or quota); the target was left as it was.

    An ``OSError`` (its ``errno`` is the original ``ENOSPC`` / ``EDQUOT``) whose message names the target and
    says that nothing was replaced, so the command line can print it as one line instead of a traceback.
    """


def disk_full(exc: BaseException, target: str | Path, staging: str | Path | None = None) -> DiskFullError | None:
    """The :class:`DiskFullError` for ``exc`` when it is a full-disk ``OSError`` (else None), naming
    ``target``, the file or folder being written. ``staging``: the temporary folder the target is built in;
    a full disk reported for a file inside it is reported for ``target`` (the user's path, not ours), with
    the file's name."""
    if not isinstance(exc, OSError) or exc.errno not in DISK_FULL_ERRNOS:
        return None
    inner = getattr(exc, "filename", None)
    part = ""
    if staging is not None and inner:
        with contextlib.suppress(ValueError):
            part = f" ({Path(inner).relative_to(staging)})"
    if isinstance(exc, DiskFullError) and not part:
        return exc
    reason = "the disk is full" if exc.errno == errno.ENOSPC else "the disk quota is exceeded"
    err = DiskFullError(exc.errno, f"{reason} while writing {str(target)!r}{part}; nothing was replaced: "
                                   f"{str(target)!r} is as it was before")
    err.filename = str(target)
    return err


_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def file_kind(path: str | Path) -> str:
    """``"file"`` for a regular file (also through symlinks), ``"missing"`` when nothing is there, else what
    it is, for messages: ``"a FIFO (named pipe)"``, ``"a character device (a symlink to /dev/zero)"``,
    ``"a folder"``, ``"a broken symlink to X"``, ...

    Why: ``Path.is_file()`` is False for a FIFO or a link to ``/dev/zero``, so "does not exist" would be
    reported for a file that is there, and opening such a file to read it blocks or never ends."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        if os.path.islink(path):
            return f"a broken symlink to {os.readlink(path)!r}"
        return "missing"
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if stat.S_ISREG(st.st_mode):
        return "file"
    kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
    if os.path.islink(path):
        kind += f" (a symlink to {os.path.realpath(path)!r})"
    return kind


_umask_lock = threading.Lock()


def umask() -> int:
    """The process's current umask (read without changing it for longer than the call)."""
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed.

    Use it for writers that want a file name (``df.to_parquet(tmp)``, ``fig.savefig(tmp)``)::

        with atomic_path(out / "log.parquet") as tmp:
            table.to_parquet(tmp)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except OSError as exc:
        full = disk_full(exc, path)
        if full is None:
            raise
        raise full from exc
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | Path, *, replace_if: Callable[[Path], bool] | None = None) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``path``; on success it replaces ``path`` as a whole.

    Whatever ``path`` held before is gone afterwards (no stale files of an earlier version); on error the
    temporary folder is removed and ``path`` is left as it was. The swap is two renames (old folder
    aside, new one in), so a crash between them leaves the old content in ``.<name>.old.*`` beside it.
    ``replace_if(path)`` (checked before the swap, when ``path`` exists and is not empty) says whether the
    old folder is one the caller may replace; when it says no, :class:`FileExistsError` is raised and
    ``path`` is kept: a folder of someone else's files is never deleted by a swap.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    except OSError as exc:
        full = disk_full(exc, path)
        if full is None:
            raise
        raise full from exc
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~umask())
        old = None
        if path.exists() or path.is_symlink():
            if not path.is_dir() or path.is_symlink():
                raise FileExistsError(f"{str(path)!r} exists and is not a folder")
            if replace_if is not None and any(path.iterdir()) and not replace_if(path):
                raise FileExistsError(f"{str(path)!r} holds files that were not written here; it was not replaced")
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
        with _signals_deferred():  # a Ctrl-C between the two renames would leave no folder at ``path``
            if old is not None:
                os.replace(path, old / path.name)
            os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        full = disk_full(exc, path, staging=tmp)
        if full is None:
            raise
        raise full from exc
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM held back for the block (they arrive right after it): for a few renames that must
    happen together."""
    signals = {signal.SIGINT, signal.SIGTERM}
    try:
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    except (AttributeError, OSError, ValueError):  # pragma: no cover -- no pthread_sigmask on this platform
        yield
        return
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_many(files: dict[str | Path, bytes]) -> list[Path]:
    """Write several files so that they change together: every file is written to a temporary beside its
    target and flushed to disk first, and only then are all renamed into place. A full disk (or any error)
    while writing leaves every target as it was (a rename needs no new space); for files that describe each
    other, like a sweep's summary.json and table.txt."""
    with contextlib.ExitStack() as stack:
        tmps = []
        for path, data in files.items():
            tmp = stack.enter_context(_staged(Path(path)))
            tmp.write_bytes(data)
            tmps.append((tmp, Path(path)))
        for tmp, path in tmps:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.chmod(tmp, 0o666 & ~umask())
        with _signals_deferred():
            for tmp, path in tmps:
                os.replace(tmp, path)
    return [Path(p) for p in files]


@contextlib.contextmanager
def _staged(path: Path) -> Iterator[Path]:
    """A temporary file beside ``path``, removed at the end unless it was renamed away; full disk named."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        yield tmp
    except OSError as exc:
        full = disk_full(exc, path)
        if full is None:
            raise
        raise full from exc
    finally:
        if tmp is not None and tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(obj: Any) -> Any:
    # numpy scalars/arrays and paths appear in summaries; make them plain JSON.
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _finite(obj: Any) -> Any:
    # JSON has no NaN/inf; keep the file valid for every reader and make the gap explicit (null).
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def plain_json(data: Any, *, default: Callable[[Any], Any] | None = None) -> Any:
    """``data`` exactly as :func:`write_json` stores it and ``json.load`` reads it back (tuples as lists,
    numpy scalars as numbers, non-finite floats as None): for comparing a file with what was written."""
    return _finite(json.loads(json.dumps(data, default=default or _json_default)))


def write_json(path: str | Path, data: Any, *, default: Callable[[Any], Any] | None = None) -> Path:
    """Write ``data`` as indented JSON atomically; non-finite floats become ``null``."""
    return atomic_write_text(path, json.dumps(plain_json(data, default=default), indent=2) + "\n")


def content_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes, or of a folder's files (relative names and bytes, sorted; hidden files
    skipped): for a spec's ``cache_inputs()`` when a field names a model folder or a config file, so that
    new content under the same path is a new run."""
    import hashlib

    path = Path(path)
    h = hashlib.sha256()
    if path.is_file():
        h.update(path.read_bytes())
        return h.hexdigest()
    if not path.is_dir():
        raise FileNotFoundError(f"content_digest: {str(path)!r} does not exist")
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        rel = p.relative_to(path)
        if any(part.startswith(".") for part in rel.parts):
            continue
        h.update(str(rel).encode("utf-8") + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()
