"""One set of maths for numbers and for CasADi symbols.

Every physical equation of :mod:`lmpcc.vehicle` is written once against an :class:`Ops` namespace. With
:data:`NUMPY` the same function evaluates vectorised numpy arrays (elementwise, with broadcasting, so a
whole log is processed in one call); with :data:`CASADI` it builds an SX/MX expression for the
optimiser. :func:`ops_for` picks the namespace from the arguments.

Conventions that differ between the two worlds are hidden behind three helpers:

- ``component(v, i)``: entry ``i`` of a state/input vector -- ``v[..., i]`` for numpy (the vector lives in
  the last axis, so ``(N, 6)`` arrays are N states), ``v[i]`` for a CasADi column;
- ``stack(parts)``: the inverse -- ``np.stack(broadcast parts, axis=-1)`` or ``casadi.vertcat``;
- ``if_else(c, a, b)``: ``np.where`` (both branches are evaluated) or ``casadi.if_else``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["CASADI", "NUMPY", "Ops", "is_casadi", "ops_for"]

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


@dataclass(frozen=True)
class Ops:
    """Namespace of the elementary functions the vehicle equations use.

    Attributes:
        name: ``"numpy"`` or ``"casadi"``.
        symbolic: True for the CasADi namespace.
        sin, cos, tan, atan, atan2, sqrt, tanh, exp, fabs, sign: elementwise functions
            (``atan2(y, x)`` takes the ordinate first).
        fmin, fmax: elementwise minimum / maximum of two arguments.
        if_else: ``if_else(cond, a, b)``, elementwise selection.
        component: ``component(v, i)``, entry i of a vector (see module docstring).
        stack: ``stack(parts)``, the vector with the given entries.
        vertcat: alias of ``stack`` (the CasADi name).
    """

    name: str
    symbolic: bool
    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    tan: Callable[[Any], Any]
    atan: Callable[[Any], Any]
    atan2: Callable[[Any, Any], Any]
    sqrt: Callable[[Any], Any]
    tanh: Callable[[Any], Any]
    exp: Callable[[Any], Any]
    fabs: Callable[[Any], Any]
    sign: Callable[[Any], Any]
    fmin: Callable[[Any, Any], Any]
    fmax: Callable[[Any, Any], Any]
    if_else: Callable[[Any, Any, Any], Any]
    component: Callable[[Any, int], Any]
    stack: Callable[[Sequence[Any]], Any]

    def vertcat(self, parts: Sequence[Any]) -> Any:
        """Alias of :attr:`stack`."""
        return self.stack(parts)

    def __repr__(self) -> str:
        return f"Ops({self.name!r})"


def _np_stack(parts: Sequence[Any]) -> np.ndarray:
    # Entries may have different shapes (a constant next to a per-sample array): broadcast first.
    return np.stack(np.broadcast_arrays(*[np.asarray(p, dtype=float) for p in parts]), axis=-1)


def _np_component(v: Any, i: int) -> Any:
    return np.asarray(v)[..., i]


NUMPY = Ops(
    name="numpy",
    symbolic=False,
    sin=np.sin,
    cos=np.cos,
    tan=np.tan,
    atan=np.arctan,
    atan2=np.arctan2,
    sqrt=np.sqrt,
    tanh=np.tanh,
    exp=np.exp,
    fabs=np.abs,
    sign=np.sign,
    fmin=np.minimum,
    fmax=np.maximum,
    if_else=lambda c, a, b: np.where(c, a, b),
    component=_np_component,
    stack=_np_stack,
)
"""Vectorised numpy namespace (float64, broadcasting)."""


def _ca_stack(parts: Sequence[Any]) -> Any:
    return ca.vertcat(*parts)


def _ca_component(v: Any, i: int) -> Any:
    return v[i]


CASADI = Ops(
    name="casadi",
    symbolic=True,
    sin=ca.sin,
    cos=ca.cos,
    tan=ca.tan,
    atan=ca.atan,
    atan2=ca.atan2,
    sqrt=ca.sqrt,
    tanh=ca.tanh,
    exp=ca.exp,
    fabs=ca.fabs,
    sign=ca.sign,
    fmin=ca.fmin,
    fmax=ca.fmax,
    if_else=lambda c, a, b: ca.if_else(c, a, b),
    component=_ca_component,
    stack=_ca_stack,
)
"""CasADi namespace (SX, MX or DM expressions)."""


def is_casadi(value: Any) -> bool:
    """True if ``value`` is a CasADi SX/MX/DM, or a list/tuple holding one."""
    if isinstance(value, _CASADI_TYPES):
        return True
    if isinstance(value, (list, tuple)):
        return any(is_casadi(v) for v in value)
    return False


def ops_for(*values: Any) -> Ops:
    """:data:`CASADI` if any value is a CasADi SX/MX/DM (or a list holding one), else :data:`NUMPY`."""
    return CASADI if any(is_casadi(v) for v in values) else NUMPY
