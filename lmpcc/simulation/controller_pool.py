"""Built controllers kept per NLP structure, so that the runs of one process build each structure once.

Building an MPCC takes seconds: the CasADi graphs of the NLP, its derivatives, the solver, for the L-MPCC
the model's load and export, and with compiled derivatives the hash of their C source and the load of the
cached library. None of it depends on what a run of a sweep changes -- the entry speed, the path, the
obstacles, the road edges, the weights, the learned expansion points are NLP parameters, set at every
step -- and :meth:`lmpcc.control.controller.MPCCController.reset` starts a run as a new controller would.
So :func:`lmpcc.simulation.runs.simulate_run` takes its controller from :data:`POOL`: a controller built
for an earlier run with the same structure key is reset and driven again; the closed loop is the same bit
for bit (``tests/test_controller_pool.py``).

The key (:func:`structure_key`) is everything the controller is built from: its kind, the nominal vehicle
parameters (and for the oracle the plant's physics), every :class:`lmpcc.control.params.MPCCParams` field
(horizon, obstacle and edge slots, weights, lags, solver settings), and for the L-MPCC the model folder's
content digest, the export, the variance conversion and the estimator. A controller is lent to one run at
a time (two threads of one process that run the same structure at once get one each); a run that raised
does not give its controller back. The pool keeps the :data:`MAX_STRUCTURES` most recently used structures
(an NLP holds tens of MB).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["MAX_STRUCTURES", "POOL", "ControllerPool", "structure_key"]

MAX_STRUCTURES = 8
"""Structures the process-wide :data:`POOL` keeps (a study's sweep has a few per worker)."""


def structure_key(name: str, plant: Any, params: Any, *, model: Any = None, export: str = "", variance: str = "",
                  mean: str = "learned", estimator: str | None = None) -> str | None:
    """The key of the controller ``name`` built for ``plant`` with the :class:`MPCCParams` ``params``
    (module docstring); None for a controller that is not pooled (pursuit: nothing to build; an L-MPCC
    from a model in memory: no digest names it)."""
    from lmpcc.config import to_dict

    if name not in ("mpcc", "lmpcc", "oracle"):
        return None
    parts: list[Any] = [name, to_dict(plant.params), repr(params)]
    if name == "oracle":
        config = getattr(plant, "config", None)
        if dataclasses.is_dataclass(config):  # the physics the oracle predicts with, not the sensors' seed
            config = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name != "sensors"}
        parts.append(repr(config))
    if name == "lmpcc":
        if not isinstance(model, str):
            return None
        from lmpcc.io import content_digest

        parts += [content_digest(model), export, variance, mean, estimator]
    return repr(parts)


class ControllerPool:
    """Idle built controllers by structure key, the ``max_structures`` most recently used kept."""

    def __init__(self, max_structures: int = MAX_STRUCTURES) -> None:
        self.max_structures = int(max_structures)
        self._idle: OrderedDict[str, list[Any]] = OrderedDict()
        self._lock = threading.Lock()
        self.builds = 0
        """Controllers built through :meth:`lease` (a reused one does not count)."""

    @contextlib.contextmanager
    def lease(self, key: str | None, build: Callable[[], Any]) -> Iterator[Any]:
        """An idle controller of ``key``, else ``build()``; given back when the block ends without an
        exception. ``key`` None: always ``build()``, never kept."""
        controller = None
        if key is not None:
            with self._lock:
                idle = self._idle.get(key)
                if idle:
                    controller = idle.pop()
        if controller is None:
            controller = build()
            self.builds += 1
        yield controller
        if key is not None:
            self._give_back(key, controller)

    def _give_back(self, key: str, controller: Any) -> None:
        with self._lock:
            self._idle.setdefault(key, []).append(controller)
            self._idle.move_to_end(key)
            while len(self._idle) > self.max_structures:
                self._idle.popitem(last=False)

    def clear(self) -> None:
        """Drop every idle controller."""
        with self._lock:
            self._idle.clear()

    def __len__(self) -> int:
        """Idle controllers held."""
        with self._lock:
            return sum(len(v) for v in self._idle.values())


POOL = ControllerPool()
"""The process's pool, used by :func:`lmpcc.simulation.runs.simulate_run` (``reuse=True``)."""
