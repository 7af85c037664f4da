"""Every physical parameter must be finite: inf and NaN are refused with the field named (issue: mass = inf
passed the range check)."""

from __future__ import annotations

import dataclasses
import importlib
import math

import pytest

from lmpcc.config import replace

MODULES = ("lmpcc.vehicle.params", "lmpcc.vehicle.magic_formula", "lmpcc.sim.params", "lmpcc.sim.sensors",
           "lmpcc.sim.actuators")


def _cases() -> list[tuple[type, str, float]]:
    cases = []
    for name in MODULES:
        mod = importlib.import_module(name)
        for cls in vars(mod).values():
            if not (isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == name):
                continue
            try:
                base = cls()
            except TypeError:
                continue
            for f in dataclasses.fields(cls):
                v = getattr(base, f.name)
                if isinstance(v, float) and math.isfinite(v):
                    cases += [(cls, f.name, bad) for bad in (math.inf, -math.inf, math.nan)]
    return cases


CASES = _cases()


def test_there_are_many_parameters_to_check():
    assert len(CASES) > 150


@pytest.mark.parametrize("cls, field, bad", CASES, ids=[f"{c.__name__}.{f}={b}" for c, f, b in CASES])
def test_non_finite_parameter_is_refused(cls, field, bad):
    with pytest.raises(ValueError, match=rf"{field}"):
        replace(cls(), **{field: bad})
