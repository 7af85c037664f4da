"""Explicit fixed-step integration shared by the numeric model, the MPC discretisation and the checks.

Only arithmetic on the state is used, so the same function integrates numpy arrays (batched or not) and
CasADi SX/MX expressions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from lmpcc.vehicle.backend import is_casadi

__all__ = ["check_step", "rk4_step"]


def check_step(dt: Any, substeps: Any, where: str = "rk4_step") -> None:
    """Raise ``ValueError`` unless ``dt`` > 0 (finite; symbolic ``dt`` is accepted) and ``substeps`` >= 1."""
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"{where}: substeps = {substeps!r} is invalid: expected an integer >= 1")
    if is_casadi(dt):
        return
    try:
        h = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: dt = {dt!r} is invalid: expected a positive number of seconds") from None
    if not (math.isfinite(h) and h > 0.0):
        raise ValueError(f"{where}: dt = {dt!r} is invalid: allowed range (0, inf) s")


def rk4_step(f: Callable[[Any, Any], Any], x: Any, u: Any, dt: Any, substeps: int = 1) -> Any:
    """Advance ``x`` by ``dt`` with ``substeps`` classical Runge-Kutta-4 steps, ``u`` held constant.

    With h = dt / substeps and k1 = f(x, u), k2 = f(x + h/2 k1, u), k3 = f(x + h/2 k2, u),
    k4 = f(x + h k3, u), each sub-step is x <- x + h/6 (k1 + 2 k2 + 2 k3 + k4); the local error is O(h^5),
    the global error O(h^4).

    Args:
        f: right-hand side ``f(x, u) -> x_dot`` of the same shape/type as ``x``.
        x: state (numpy array, any batch shape, or CasADi column).
        u: input, passed through to ``f`` unchanged (zero-order hold over the step).
        dt: step length [s] (> 0; may be a CasADi symbol).
        substeps: number of RK4 sub-steps (>= 1).
    """
    check_step(dt, substeps)
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + (0.5 * h) * k1, u)
        k3 = f(x + (0.5 * h) * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x
