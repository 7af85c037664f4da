"""Output folders a command owns: recognised by its marker, locked while it writes, replaced whole.

Why: ``--out`` is a path the user types, and it may name a folder of their own, another command's output or
a folder another lmpcc process is writing right now. The rule is that **no command deletes or overwrites a
file it did not write**, and that a folder a command produces is either the old one or the new one, whole
(never the new log beside the old run's figure). Three pieces give that:

- **Ownership.** Every command writes ``summary.json`` with its ``command`` and the ``files`` it wrote
  (:func:`owned_names` also knows each command's fixed file names, so folders of earlier lmpcc versions are
  recognised). A model folder is also recognised by its ``model.json`` format. Before any work,
  :class:`OutputFolder` refuses (:class:`ForeignFilesError`) a folder holding anything else.
- **A lock.** ``.lmpcc.lock`` in the folder, held with ``fcntl.flock`` for the command's lifetime: a second
  process writing into the same folder is refused (:class:`FolderInUseError`, naming the first one's
  command, pid and host) instead of both printing "wrote" and the last writer winning. The kernel releases
  the lock of a killed process, so a stale lock file never blocks anyone.
- **Whole replacement.** Commands whose output is one result (``simulate``, ``train``, ``import-log``,
  ``evaluate-models``, ``outlier-study``, ``compare-models``) write into a temporary folder beside
  ``--out`` and rename it into place (:meth:`OutputFolder.replace`, :func:`lmpcc.io.atomic_dir`). A failure
  on the way (a full disk: :class:`lmpcc.io.DiskFullError`, Ctrl-C, an exception) removes the temporary
  folder and leaves the old one as it was. Commands that grow a cache of runs (``sweep``, ``collect``,
  ``reproduce``) are checked only for the files they overwrite (``writes``), each written atomically.

Usage::

    with OutputFolder(args.out, "simulate") as folder:     # checks and locks before any work
        result = ...                                       # the long part
        with folder.replace() as tmp:                      # write everything into tmp
            write_log(tmp / "log.parquet", ...)
            write_json(tmp / "summary.json", {"command": "simulate", "files": [...], ...})
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import json
import os
import re
import socket
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from lmpcc.io import atomic_dir, disk_full, umask

__all__ = [
    "LOCK_NAME",
    "FolderInUseError",
    "ForeignFilesError",
    "OutputFolder",
    "OutputFolderError",
    "command_of",
    "foreign_entries",
    "owned_names",
]

LOCK_NAME = ".lmpcc.lock"
"""The lock file every command holds in its output folder while it runs."""

SUMMARY = "summary.json"

FIXED_FILES: dict[str, tuple[str, ...]] = {
    "simulate": ("summary.json", "log.parquet", "controller.arrow", "run.png"),
    "train": ("summary.json", "model.json", "model.pt", "train.parquet", "dfy_front.posterior.json",
              "dfy_rear.posterior.json", "dr.posterior.json"),
    "import-log": ("summary.json", "log.parquet"),
    "evaluate-models": ("summary.json",),
    "outlier-study": ("summary.json", "outliers.png"),
    "compare-models": ("summary.json", "compare_models.png"),
    "sweep": ("summary.json", "table.txt"),
    "collect": ("summary.json",),
    "reproduce": ("summary.json", "fig1.png", "mismatch.png", "limits.png", "results.md", "results.csv",
                  "report.md"),
}
"""The file names each command writes at the top of its folder (whatever its summary lists besides)."""

FOLDER_NOUNS = {"simulate": "a run folder", "train": "a model folder", "import-log": "an imported log's folder",
                "evaluate-models": "an evaluation folder", "outlier-study": "an outlier study's folder",
                "compare-models": "a model comparison's folder", "sweep": "a sweep folder",
                "collect": "a data folder of lmpcc collect", "reproduce": "a study folder"}
"""What each command's folder is called in messages."""

_PATTERNS: dict[str, re.Pattern[str]] = {
    "evaluate-models": re.compile(r"^mismatch_.+\.png$"),
}
"""Families of file names a command writes (the per-run figures of ``evaluate-models``)."""

# Our own temporary names: lmpcc.io.atomic_path's ``.<name>.<8 random>.tmp<suffix>``, the write probe of
# lmpcc.path_checks, and the lock.
_OWN_HIDDEN = re.compile(r"^(\.lmpcc\.lock|\.lmpcc-write-check\..+|\..+\.[A-Za-z0-9_]{8}\.tmp(\..*)?)$")

_MAX_SUMMARY_BYTES = 64 << 20


class OutputFolderError(ValueError):
    """``--out`` cannot be used as this command's output folder (the message names the folder and why)."""


class ForeignFilesError(OutputFolderError):
    """The folder holds files the command did not write; they would be deleted or overwritten."""

    def __init__(self, message: str, entries: list[str]) -> None:
        super().__init__(message)
        self.entries = entries


class FolderInUseError(OutputFolderError):
    """Another process holds the folder's lock (the message names its command, pid and host)."""


# ---- who wrote a folder ---------------------------------------------------------------------------------
def read_summary(folder: Path) -> dict[str, Any] | None:
    """``folder/summary.json`` as a dict, or None when it is missing, not a regular file, too big or not a
    JSON object (such a file is then simply not a marker of ours)."""
    path = Path(folder) / SUMMARY
    try:
        st = path.lstat()
        if not stat.S_ISREG(st.st_mode) or st.st_size > _MAX_SUMMARY_BYTES:
            return None
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def command_of(summary: dict[str, Any] | None) -> str | None:
    """The command that wrote a summary: its ``command`` key, or for summaries of lmpcc versions that had
    none, the command whose keys it has (``simulate``: a run's summary; ``sweep``: a sweep's)."""
    if not summary:
        return None
    cmd = summary.get("command")
    if isinstance(cmd, str):
        return cmd
    if {"scenario", "controller", "plant", "status", "files"} <= set(summary):
        return "simulate"
    if {"scenarios", "controllers", "results", "limits"} <= set(summary):
        return "sweep"
    return None


def _listed(value: Any) -> set[str]:
    """File names in a summary's ``files`` / ``figures`` value (a dict of names, a list, or one name);
    only names at the top of the folder count."""
    if isinstance(value, dict):
        items: Iterable[Any] = value.values()
    elif isinstance(value, (list, tuple)):
        items = value
    else:
        items = [value]
    return {v for v in items if isinstance(v, str) and v and "/" not in v and v not in (".", "..")}


def _model_files(folder: Path) -> set[str]:
    """The files of a model folder written by :meth:`lmpcc.learn.mismatch_model.MismatchModel.save`, when its
    ``model.json`` says so (format ``lmpcc-mismatch-model``); else nothing."""
    path = folder / "model.json"
    try:
        if not stat.S_ISREG(path.lstat().st_mode) or path.lstat().st_size > _MAX_SUMMARY_BYTES:
            return set()
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return set()
    if not isinstance(meta, dict) or meta.get("format") != "lmpcc-mismatch-model":
        return set()
    names = {"model.json", "train.parquet"} | _listed(meta.get("model_file"))
    channels = meta.get("channels")
    if isinstance(channels, dict):
        for info in channels.values():
            if isinstance(info, dict):
                names |= _listed(info.get("posterior"))
    return names


def owned_names(folder: str | Path, command: str) -> set[str]:
    """The names at the top of ``folder`` that ``command`` wrote (module docstring): those its summary lists
    and the command's fixed names when the summary is the command's; for ``train`` the files its
    ``model.json`` lists, and an ``evaluation`` folder that ``evaluate-models`` wrote (the default place of
    the model's evaluation, which describes the model it sits in and goes with it)."""
    folder = Path(folder)
    summary = read_summary(folder)
    names: set[str] = set()
    if command_of(summary) == command:
        assert summary is not None
        names |= {SUMMARY} | set(FIXED_FILES.get(command, ())) | _listed(summary.get("files"))
        names |= _listed(summary.get("figures")) | _listed(summary.get("figure"))
        pattern = _PATTERNS.get(command)
        if pattern is not None:
            names |= {p.name for p in _entries(folder) if pattern.match(p.name)}
    if command == "train":
        model = _model_files(folder)
        if model and (summary is None or command_of(summary) == "train"):
            names |= model | ({SUMMARY} if summary is not None else set())
        elif (folder / "model.json").exists():
            names -= set(FIXED_FILES["train"]) - {SUMMARY}  # a model.json that is not ours: nor are the rest
        ev = folder / "evaluation"
        if names and ev.is_dir() and not ev.is_symlink() and not foreign_entries(ev, "evaluate-models"):
            names.add("evaluation")
    return names


def _entries(folder: Path) -> list[Path]:
    try:
        return sorted(folder.iterdir())
    except FileNotFoundError:
        return []


def foreign_entries(folder: str | Path, command: str, only: Iterable[str] | None = None) -> list[str]:
    """Names in ``folder`` that ``command`` did not write (lmpcc's own hidden lock and temporary files
    aside); with ``only``: just those of these names that exist and are not the command's."""
    folder = Path(folder)
    owned = owned_names(folder, command)
    if only is not None:
        present = [n for n in only if (folder / n).exists() or (folder / n).is_symlink()]
        return sorted(n for n in present if n not in owned)
    out = []
    for p in _entries(folder):
        if _OWN_HIDDEN.match(p.name):
            continue
        if p.name in owned and (p.is_dir() if p.name == "evaluation" else not p.is_dir() or p.is_symlink()):
            continue
        out.append(p.name + ("/" if p.is_dir() and not p.is_symlink() else ""))
    return out


# ---- the folder of one command run -----------------------------------------------------------------------
class OutputFolder:
    """A command's output folder (module docstring): checked and locked on ``__enter__``, released on exit.

    Args:
        path: the folder (``--out``); created when missing.
        command: the command's name as in ``summary.json`` (``simulate``, ``train``, ...).
        option: the option the path came from, for messages.
        whole: the folder is replaced as a whole by :meth:`replace` (then nothing in it may be foreign);
            False: the command adds to it and overwrites only ``writes``.
        writes: with ``whole=False``, the top-level files the command overwrites (each must be its own).
    """

    def __init__(self, path: str | Path, command: str, *, option: str = "--out", whole: bool = True,
                 writes: Iterable[str] | None = None) -> None:
        self.given = Path(path)
        self.command = command
        self.option = option
        self.whole = whole
        self.writes = tuple(FIXED_FILES.get(command, (SUMMARY,)) if writes is None else writes)
        self.path = self.given
        self._fd: int | None = None
        self._created = False

    # ---- messages
    def _where(self) -> str:
        return f"{self.option} = {str(self.given)!r}"

    def _foreign_error(self, names: list[str], when: str = "") -> ForeignFilesError:
        shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
        owner = command_of(read_summary(self.path))
        what = f" (its summary.json is lmpcc {owner}'s)" if owner and owner != self.command else ""
        verb = "replaces the folder as a whole" if self.whole else "overwrites these files"
        noun = FOLDER_NOUNS.get(self.command, f"a folder of lmpcc {self.command}")
        return ForeignFilesError(
            f"{self._where()} is invalid{when}: it is not {noun}: it holds {len(names)} "
            f"entr{'y' if len(names) == 1 else 'ies'} that lmpcc {self.command} did not write{what}: {shown}; "
            f"{self.command} {verb}, so give a new or empty folder (or one an earlier lmpcc {self.command} wrote)",
            names)

    # ---- checks
    def check(self) -> None:
        """Refuse, before any work, what this command must not use as its folder (module docstring)."""
        from lmpcc.path_checks import check_output_dir

        if self.whole and (self.given.is_symlink() or self.given.exists()):
            # a symlinked --out: the folder it points to is the output (the link itself stays)
            self.path = Path(os.path.realpath(self.given))
        existed = self.path.exists()
        check_output_dir(self.path, self.option)
        self._created = not existed
        if self.whole:
            cwd = Path(os.getcwd()).resolve()
            real = self.path.resolve()
            if real == cwd or real in cwd.parents:
                raise OutputFolderError(
                    f"{self._where()} is invalid: it is (or holds) the current folder, and lmpcc {self.command} "
                    "replaces its output folder as a whole; give a subfolder")
            if os.path.ismount(real):
                raise OutputFolderError(
                    f"{self._where()} is invalid: it is a mount point, and lmpcc {self.command} replaces its "
                    "output folder as a whole; give a folder inside it")
            try:  # the new folder is built beside the old one and renamed into place
                probe = tempfile.mkdtemp(prefix=f".{real.name}.probe.", dir=real.parent)
                os.rmdir(probe)
            except OSError as exc:
                raise OutputFolderError(
                    f"{self._where()} is invalid: cannot write beside it in {str(real.parent)!r} "
                    f"({exc.strerror}); lmpcc {self.command} builds the new folder there and renames it into place"
                ) from None
        names = foreign_entries(self.path, self.command, None if self.whole else self.writes)
        if names:
            raise self._foreign_error(names)

    def __enter__(self) -> OutputFolder:
        self.check()
        self._lock()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

    # ---- the lock
    def _lock(self) -> None:
        lock = self.path / LOCK_NAME
        try:
            while True:
                fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666 & ~umask())
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError as exc:
                    if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                        os.close(fd)
                        raise
                    holder = _read_holder(fd)
                    os.close(fd)
                    raise FolderInUseError(
                        f"{self._where()} is in use by {holder}: two runs into one folder would overwrite "
                        "each other; wait for it to end or give another folder") from None
                # the holder before us may have removed the file between our open and flock: retry on the
                # new one, or two processes would hold locks on different files
                try:
                    same = os.stat(lock).st_ino == os.fstat(fd).st_ino
                except FileNotFoundError:
                    same = False
                if same:
                    break
                os.close(fd)
            info = {"command": self.command, "pid": os.getpid(), "host": socket.gethostname(),
                    "started": datetime.datetime.now().isoformat(timespec="seconds")}
            os.ftruncate(fd, 0)
            os.write(fd, (json.dumps(info) + "\n").encode())
        except OSError as exc:
            full = disk_full(exc, lock)
            if full is None:
                raise
            raise full from exc
        self._fd = fd

    def release(self) -> None:
        """Drop the lock (its file is removed) and a folder this command created but left empty."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        lock = self.path / LOCK_NAME
        with contextlib.suppress(OSError):  # another process may have replaced or removed it already
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                os.unlink(lock)
        os.close(fd)
        if self._created:
            with contextlib.suppress(OSError):
                self.path.rmdir()  # only when empty: a failed command leaves nothing behind

    # ---- writing
    @contextlib.contextmanager
    def replace(self) -> Iterator[Path]:
        """Yield an empty temporary folder beside the output folder; when the block ends without an error it
        replaces the folder as a whole (the lock file is not carried over). On an error, a full disk
        (:class:`lmpcc.io.DiskFullError`) or an interrupt, the temporary folder is removed and the old
        folder is as it was. Files added to the folder meanwhile by someone else stop the swap
        (:class:`ForeignFilesError`), so they are never deleted."""
        if not self.whole:
            raise RuntimeError("OutputFolder.replace: this folder is not replaced as a whole (whole=False)")
        old_mode = None
        with contextlib.suppress(OSError):
            old_mode = stat.S_IMODE(self.path.stat().st_mode)
        try:
            with atomic_dir(self.path, replace_if=lambda p: not foreign_entries(p, self.command)) as tmp:
                yield tmp
                if old_mode is not None:
                    os.chmod(tmp, old_mode)
        except FileExistsError:
            names = foreign_entries(self.path, self.command)
            if names:
                raise self._foreign_error(names, " now (files appeared while the command ran)") from None
            raise
        self._created = False


def _read_holder(fd: int) -> str:
    """``lmpcc <command> (pid N on HOST, since TIME)`` from a lock file, or a generic name."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 4096).decode() or "{}")
    except (OSError, ValueError):
        info = {}
    if not isinstance(info, dict) or "pid" not in info:
        return "another lmpcc process"
    return (f"lmpcc {info.get('command', '?')} (pid {info.get('pid')} on {info.get('host', '?')}, "
            f"since {info.get('started', '?')})")
