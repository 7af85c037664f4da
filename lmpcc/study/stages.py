"""A study as a graph of cached stages: each stage's folder is keyed by a hash of its inputs.

A *stage* is a named step of a study (collect, train-stp, sweep-mpcc, ...) with JSON-able ``params`` and
the stages it depends on. Its key is :func:`lmpcc.study.cache.spec_key` of a :class:`StageSpec`
holding its name, a version, its params and the *keys* of its inputs, so a change anywhere upstream
changes every key downstream (a Merkle chain) and nothing else::

    graph = StageGraph("study")
    data = graph.stage("collect", {"runs": [...]}, collect_fn)
    model = graph.stage("train-stp", {"n_dict": 300}, train_fn, deps={"collect": data})

A stage function ``fn(folder: Path) -> dict`` writes whatever it produces into ``folder`` (a fresh
temporary folder) and returns a JSON-able result; the folder then replaces ``<root>/stages/<name>-<key12>/``
as a whole (:func:`lmpcc.io.atomic_dir`), with ``spec.json`` and ``result.json`` (written last) as in
:class:`lmpcc.study.cache.RunCache`, whose :meth:`~RunCache.get` reads it back. A stage whose
function raises :class:`StageIncomplete` (stopped by a signal, a sweep that did not finish) or any other
exception leaves no folder: the next run of the study redoes it, and the stage functions with run-level
caches of their own (collect, sweeps, closed-loop runs keep theirs under ``<root>/runs``) continue where
they stopped.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from lmpcc.study.cache import RESULT_FILE, SPEC_FILE, RunCache, _type_name, canonical, spec_key
from lmpcc.io import atomic_dir, write_json

__all__ = ["StageGraph", "StageIncomplete", "StageResult", "StageSpec"]


class StageIncomplete(RuntimeError):
    """A stage function stopped before it finished (signal, incomplete sweep): its result is not cached."""


@dataclass(frozen=True)
class StageSpec:
    """What defines a stage's output: ``name``, ``version`` (bump when its code's meaning changes),
    ``params`` (canonical JSON data) and ``inputs`` ((dependency name, dependency key) pairs)."""

    name: str
    version: int
    params: Any
    inputs: tuple[tuple[str, str], ...] = ()

    CACHE_TYPE_NAME: ClassVar[str] = "lmpcc.experiments.stages.StageSpec"
    """The type name every stage key holds (:func:`lmpcc.study.cache.spec_key`): the module this class was
    defined in when studies were first cached. A key, not an import path: it stays, so stages cached before
    the class moved are still found."""


@dataclass
class StageResult:
    """A stage's outcome: ``state`` is ``cached`` (reused) or ``done`` (run now); ``folder`` holds its files."""

    name: str
    key: str
    folder: Path
    result: dict[str, Any]
    state: str
    wall_time: float = 0.0

    def path(self, rel: str | Path) -> Path:
        """A file of the stage, from a path relative to its folder."""
        return self.folder / rel


@dataclass
class StageGraph:
    """Runs stages under ``root`` (module docstring).

    Attributes:
        root: the study folder; stages live in ``root/stages``.
        force: names of stages to redo even when cached (``{"*"}``: every stage).
        on_stage: called as ``on_stage(name, state, result_or_None)`` before (state ``running``) and after
            each stage (``cached`` / ``done``): the study's progress display.
        history: every :class:`StageResult` of this graph, in order.
    """

    root: Path
    force: frozenset[str] = frozenset()
    on_stage: Callable[[str, str, StageResult | None], None] | None = None
    history: list[StageResult] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        self.force = frozenset(self.force)
        self._cache = RunCache(self.root / "stages", layout=lambda spec: spec.name)

    def spec(self, name: str, params: Any, deps: Mapping[str, StageResult] | None = None,
             version: int = 1) -> StageSpec:
        """The :class:`StageSpec` of a stage (its key is :func:`spec_key` of it)."""
        inputs = tuple(sorted((str(k), d.key) for k, d in (deps or {}).items()))
        return StageSpec(str(name), int(version), canonical(params), inputs)

    def key(self, name: str, params: Any, deps: Mapping[str, StageResult] | None = None, version: int = 1) -> str:
        """The key a stage would have."""
        return spec_key(self.spec(name, params, deps, version))

    def folder(self, name: str, params: Any, deps: Mapping[str, StageResult] | None = None,
               version: int = 1) -> Path:
        """The folder a stage would have."""
        spec = self.spec(name, params, deps, version)
        return self._cache.folder(spec, spec_key(spec))

    def cached(self, name: str, params: Any, deps: Mapping[str, StageResult] | None = None,
               version: int = 1) -> StageResult | None:
        """The stored result of the stage, or None when it has not completed with these inputs."""
        spec = self.spec(name, params, deps, version)
        key = spec_key(spec)
        stored = self._cache.get(spec, key)
        if stored is None:
            return None
        return StageResult(name, key, self._cache.folder(spec, key), stored, "cached")

    def stage(self, name: str, params: Any, fn: Callable[[Path], dict[str, Any]], *,
              deps: Mapping[str, StageResult] | None = None, version: int = 1) -> StageResult:
        """The stage's result: from its folder when complete with the same inputs, else ``fn`` is run."""
        spec = self.spec(name, params, deps, version)
        key = spec_key(spec)
        folder = self._cache.folder(spec, key)
        forced = "*" in self.force or name in self.force
        stored = None if forced else self._cache.get(spec, key)
        if stored is not None:
            res = StageResult(name, key, folder, stored, "cached")
            self._notify(name, "cached", res)
            self.history.append(res)
            return res
        self._notify(name, "running", None)
        t0 = time.perf_counter()
        with atomic_dir(folder, replace_if=lambda p: (p / SPEC_FILE).is_file()) as tmp:  # never a foreign folder
            result = fn(tmp)
            if not isinstance(result, dict):
                raise TypeError(f"stage {name!r}: its function returned {type(result).__name__}, expected a dict")
            write_json(tmp / SPEC_FILE, {"key": key, "type": _type_name(spec), "spec": canonical(spec)})
            write_json(tmp / RESULT_FILE, result)
        # read back what was stored (non-finite numbers are null in JSON, as for a cached stage)
        stored = self._cache.get(spec, key) or result
        res = StageResult(name, key, folder, stored, "done", time.perf_counter() - t0)
        self._notify(name, "done", res)
        self.history.append(res)
        return res

    def _notify(self, name: str, state: str, res: StageResult | None) -> None:
        if self.on_stage is not None:
            self.on_stage(name, state, res)
