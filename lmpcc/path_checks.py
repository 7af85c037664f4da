"""Checks every command makes before its first simulation or fit: output folder and input files.

An hour-long sweep that fails at the end because ``--out`` names a file loses the hour; these checks
run first and raise ``ValueError`` / ``FileNotFoundError`` (one line at the command line) naming the
option, the path and what is wrong.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["check_input_dir", "check_input_file", "check_output_dir"]


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """Create ``path`` as a folder if needed and check that it is one and writable; return it.

    Refused: an existing file, a path under a file, a folder that cannot be created or written to.
    """
    path = Path(path)
    for parent in [path, *path.parents]:
        if parent.exists() and not parent.is_dir():
            where = "is a file" if parent == path else f"lies under the file {str(parent)!r}"
            raise ValueError(f"{option} = {str(path)!r} is invalid: it {where}; expected a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{option} = {str(path)!r} is invalid: cannot create the folder ({exc.strerror})") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".lmpcc-write-check.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{option} = {str(path)!r} is invalid: the folder is not writable ({exc.strerror})") from None
    return path


def check_input_file(path: str | Path, option: str) -> Path:
    """``path`` must be an existing, readable file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{option} = {str(path)!r}: no such file")
    if not path.is_file():
        raise ValueError(f"{option} = {str(path)!r} is invalid: not a file")
    if not os.access(path, os.R_OK):
        raise ValueError(f"{option} = {str(path)!r} is invalid: not readable")
    return path


def check_input_dir(path: str | Path, option: str) -> Path:
    """``path`` must be an existing, readable folder."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{option} = {str(path)!r}: no such folder")
    if not path.is_dir():
        raise ValueError(f"{option} = {str(path)!r} is invalid: not a folder")
    if not os.access(path, os.R_OK | os.X_OK):
        raise ValueError(f"{option} = {str(path)!r} is invalid: not readable")
    return path
