"""A folder per run, keyed by a hash of the run's full spec: what makes studies resumable.

A *spec* is a dataclass instance (e.g. :class:`lmpcc.simulation.spec.SimulationSpec`) that fully
defines one unit of work. :func:`spec_key` hashes its type (:func:`_type_name`) and every field (SHA-256
of canonical JSON; ``60`` and ``60.0`` hash alike), so a field added to the dataclass later enters the key
by itself. A spec may add inputs that its fields only point to (the content of a model folder named by a path,
:func:`lmpcc.io.content_digest`) through a method ``cache_inputs() -> JSON-able``, which is hashed with the
fields.

:class:`RunCache` keeps one folder per key under a root::

    <root>/<layout(spec)>-<key[:12]>/     (or <root>/<key[:16]>/ without a layout)
        spec.json      {"key", "type", "spec"}: what was run
        <files>        what the task produced (log.parquet, summary.json, run.png, ...)
        result.json    the task's result dict: written last, its presence means "complete"

The folder is written as a whole (:func:`lmpcc.io.atomic_dir`): an interrupted or failed run leaves no
folder that could pass for a complete one. :meth:`RunCache.get` returns the stored result only when
``result.json`` is there and ``spec.json`` holds the same key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc.io import atomic_dir, write_json

__all__ = ["CACHE_VERSION", "RunCache", "TaskOutput", "canonical", "spec_key"]

CACHE_VERSION = 1
"""Enters every key: bump it when a cached result's meaning changes for the same spec."""

RESULT_FILE = "result.json"
SPEC_FILE = "spec.json"


@dataclass
class TaskOutput:
    """What a task returns: a JSON-able ``result`` and the ``files`` it produced (name -> bytes).

    The bytes travel back to the client (a Dask worker needs no shared disk); the client writes them
    into the run's cache folder. File names are relative paths without ``..``.
    """

    result: dict[str, Any]
    files: dict[str, bytes] = field(default_factory=dict)


def canonical(obj: Any) -> Any:
    """``obj`` as plain JSON data with one spelling per value (for hashing)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        # metadata {"cache_key": False}: an execution option (same results), never hashed;
        # {"cache_key": "non_default"}: a field added later whose default reproduces the old behaviour,
        # hashed only when set, so the runs cached before it existed keep their keys
        out = {}
        for f in dataclasses.fields(obj):
            mode = f.metadata.get("cache_key", True)
            value = getattr(obj, f.name)
            if mode is False or (mode == "non_default" and value == f.default):
                continue
            out[f.name] = canonical(value)
        return out
    if isinstance(obj, Mapping):
        return {str(k): canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return sorted((canonical(v) for v in obj), key=repr)
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        if not math.isfinite(obj):
            return repr(obj)
        return int(obj) if obj.is_integer() and abs(obj) < 2**53 else obj
    raise TypeError(f"spec value {obj!r} of type {type(obj).__name__} cannot be hashed")


def _type_name(spec: Any) -> str:
    """The spec's type as its key holds it: the class's own ``CACHE_TYPE_NAME`` when it sets one (the name its
    runs were cached under before the class moved to another module), else its module and name."""
    t = type(spec)
    return vars(t).get("CACHE_TYPE_NAME") or f"{t.__module__}.{t.__qualname__}"


def spec_key(spec: Any) -> str:
    """SHA-256 (hex) of the spec's type, every field and its ``cache_inputs()`` (if any)."""
    if not (dataclasses.is_dataclass(spec) and not isinstance(spec, type)):
        raise TypeError(f"spec_key: expected a dataclass instance, got {type(spec).__name__}")
    extra = spec.cache_inputs() if callable(getattr(spec, "cache_inputs", None)) else None
    doc = {"cache_version": CACHE_VERSION, "type": _type_name(spec), "fields": canonical(spec)}
    if extra is not None:
        doc["inputs"] = canonical(extra)
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


_SAFE = re.compile(r"[^A-Za-z0-9._+=@-]+")


class RunCache:
    """Run folders under ``root``, one per spec key.

    Args:
        root: the cache folder (created on the first :meth:`put`).
        layout: optional ``spec -> relative path`` (e.g. ``"dlc/mpcc/60kmh"``) that makes the folders
            readable; the key's first 12 hex digits are appended to its last part.
    """

    def __init__(self, root: str | Path, layout: Callable[[Any], str] | None = None) -> None:
        self.root = Path(root)
        self.layout = layout

    def key(self, spec: Any) -> str:
        """:func:`spec_key` of ``spec``."""
        return spec_key(spec)

    def folder(self, spec: Any, key: str | None = None) -> Path:
        """The run folder of ``spec`` (whether or not it exists)."""
        key = key or self.key(spec)
        if self.layout is None:
            return self.root / key[:16]
        parts = [(_SAFE.sub("_", p) or "_") for p in Path(self.layout(spec)).parts if p not in ("", ".", "..", "/")]
        if not parts:
            return self.root / key[:16]
        parts[-1] = f"{parts[-1]}-{key[:12]}"
        return self.root.joinpath(*parts)

    def get(self, spec: Any, key: str | None = None) -> dict[str, Any] | None:
        """The stored result of ``spec``, or ``None`` when there is no complete run with this spec."""
        key = key or self.key(spec)
        folder = self.folder(spec, key)
        try:
            stored = json.loads((folder / SPEC_FILE).read_text())
            if stored.get("key") != key:
                return None
            result = json.loads((folder / RESULT_FILE).read_text())
        except (OSError, ValueError):
            return None
        return result if isinstance(result, dict) else None

    def put(self, spec: Any, output: TaskOutput, key: str | None = None) -> Path:
        """Store ``output`` as the complete run of ``spec`` (the folder replaced as a whole). A folder at that
        place that is not a run folder (no ``spec.json``: not written here) is kept and ``FileExistsError``
        raised: the cache never deletes what it did not write."""
        key = key or self.key(spec)
        folder = self.folder(spec, key)
        with atomic_dir(folder, replace_if=lambda p: (p / SPEC_FILE).is_file()) as tmp:
            for name, data in output.files.items():
                rel = Path(name)
                if rel.is_absolute() or ".." in rel.parts or name in (SPEC_FILE, RESULT_FILE):
                    raise ValueError(f"TaskOutput.files: {name!r} is invalid: a relative path, not {SPEC_FILE}/{RESULT_FILE}")
                (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                (tmp / rel).write_bytes(data)
            write_json(tmp / SPEC_FILE, {"key": key, "type": _type_name(spec), "spec": canonical(spec)})
            write_json(tmp / RESULT_FILE, output.result)
        return folder
