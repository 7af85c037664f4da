"""Fiala brush tyre with the friction circle, exact and smooth, on numbers and CasADi symbols.

Axle-level lateral force of the single-track prediction model (``shared/reference/vehicle-mpcc.md`` §2).
With the longitudinal force F_x already using part of the friction budget, the lateral capacity is

    F_y,max = sqrt((mu F_z)^2 - (eta F_x)^2)                                  [N]

(eta = 0.99 < 1 keeps the root real at |F_x| = mu F_z). With the normalised slip
``u = C_alpha tan(alpha) / (3 F_y,max)`` (|u| = 1 at the sliding angle), the exact Fiala force is

    F_y = F_y,max sgn(u) [1 - (1 - min(|u|, 1))^3]
        = F_y,max (3u - 3u|u| + u^3)            for |u| < 1,   F_y,max sgn(u) beyond,

so F_y has slope C_alpha at alpha = 0 and |F_y| <= F_y,max, i.e. F_y^2 + (eta F_x)^2 <= (mu F_z)^2.
The optimiser uses a smooth surrogate with the same slope and peak,

    tau = tanh(u),  |tau|_eps = sqrt(tau^2 + eps^2),  F_y = F_y,max (3 tau - 3 tau |tau|_eps + tau^3),

whose largest deviation from the exact form is 3.6 % of F_y,max (at |u| = 0.64).

Outside the friction circle (|eta F_x| >= mu F_z, which the MPC's bound |F_x| <= 0.99 mu F_z excludes) the
capacity is floored at ``CAPACITY_FLOOR * mu F_z`` so that the model stays finite and differentiable.
Slip angles are valid for |alpha| < pi/2 (forward driving).

Every function takes an ``ops`` namespace (:mod:`lmpcc.vehicle.backend`). With ``ops=None`` it is picked
from the arguments and numeric arguments are validated (NaN, non-positive loads, stiffness or friction
raise ``ValueError`` naming the argument); an explicit ``ops`` skips the checks for trusted inner loops.
Numeric arguments broadcast against each other.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lmpcc.vehicle.backend import Ops, ops_for

__all__ = ["CAPACITY_FLOOR", "fiala", "fiala_smooth", "lateral_capacity", "normalised_slip", "sliding_angle"]

CAPACITY_FLOOR = 1e-3
"""Smallest lateral capacity as a fraction of mu F_z, reached only outside the friction circle [-]."""


def _check_numeric(fn: str, **values: Any) -> None:
    """Reject NaN / non-physical numeric arguments with a message naming them (numpy path only)."""
    positive = ("fz", "c_alpha", "mu")
    for name, value in values.items():
        if value is None:
            continue
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(
                f"{fn}: {name} = {value!r} is invalid: expected a real number or array"
            ) from None
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{fn}: {name} contains NaN or inf: {value!r}")
        if name in positive and not np.all(arr > 0):
            raise ValueError(f"{fn}: {name} = {value!r} is invalid: must be > 0")
        if name == "eta" and not np.all((arr > 0) & (arr <= 1)):
            raise ValueError(f"{fn}: eta = {value!r} is invalid: allowed range (0, 1]")
        if name == "eps" and not np.all(arr > 0):
            raise ValueError(f"{fn}: eps = {value!r} is invalid: must be > 0")


def _resolve(fn: str, ops: Ops | None, **values: Any) -> Ops:
    # An explicit ``ops`` marks a trusted inner-loop call (the single-track model validates its own
    # inputs once per call); only the auto-detected numeric path checks the arguments.
    if ops is not None:
        return ops
    ops = ops_for(*values.values())
    if not ops.symbolic:
        _check_numeric(fn, **values)
    return ops


def _capacity(fz: Any, fx: Any, mu: Any, eta: Any, ops: Ops) -> Any:
    budget = (mu * fz) ** 2
    return ops.sqrt(ops.fmax(budget - (eta * fx) ** 2, CAPACITY_FLOOR**2 * budget))


def lateral_capacity(fz: Any, fx: Any, mu: Any, eta: Any = 0.99, ops: Ops | None = None) -> Any:
    """F_y,max = sqrt((mu F_z)^2 - (eta F_x)^2) [N] (floored outside the friction circle).

    Args:
        fz: normal load [N] (> 0).
        fx: longitudinal force on the same axle [N].
        mu: friction coefficient [-].
        eta: longitudinal derating factor [-].
    """
    ops = _resolve("lateral_capacity", ops, fz=fz, fx=fx, mu=mu, eta=eta)
    return _capacity(fz, fx, mu, eta, ops)


def normalised_slip(
    alpha: Any, fz: Any, fx: Any, c_alpha: Any, mu: Any, eta: Any = 0.99, ops: Ops | None = None
) -> Any:
    """u = C_alpha tan(alpha) / (3 F_y,max) [-]; the tyre slides fully for |u| >= 1."""
    ops = _resolve("normalised_slip", ops, alpha=alpha, fz=fz, fx=fx, c_alpha=c_alpha, mu=mu, eta=eta)
    return c_alpha * ops.tan(alpha) / (3.0 * _capacity(fz, fx, mu, eta, ops))


def fiala(
    alpha: Any, fz: Any, fx: Any, c_alpha: Any, mu: Any, eta: Any = 0.99, ops: Ops | None = None
) -> Any:
    """Exact piecewise Fiala lateral force with the friction circle [N].

    Args:
        alpha: slip angle [rad] (positive alpha gives positive force), |alpha| < pi/2.
        fz: normal load [N] (> 0).
        fx: longitudinal force of the same tyre/axle [N].
        c_alpha: cornering stiffness [N/rad] (> 0).
        mu: friction coefficient [-] (> 0).
        eta: longitudinal derating factor of the friction circle, (0, 1].
        ops: backend; ``None`` picks CasADi when any argument is a CasADi object.

    Returns:
        ``F_y,max sgn(u) [1 - (1 - min(|u|, 1))^3]``, broadcast over the arguments.
    """
    ops = _resolve("fiala", ops, alpha=alpha, fz=fz, fx=fx, c_alpha=c_alpha, mu=mu, eta=eta)
    fy_max = _capacity(fz, fx, mu, eta, ops)
    u = c_alpha * ops.tan(alpha) / (3.0 * fy_max)
    # The polynomial of the clamped slip equals sgn(u) [1 - (1 - min(|u|, 1))^3] and, unlike the sign
    # form, has the correct derivative 3 at u = 0 under algorithmic differentiation.
    uc = ops.fmax(ops.fmin(u, 1.0), -1.0)
    return fy_max * (3.0 * uc - 3.0 * uc * ops.fabs(uc) + uc**3)


def fiala_smooth(
    alpha: Any,
    fz: Any,
    fx: Any,
    c_alpha: Any,
    mu: Any,
    eta: Any = 0.99,
    eps: Any = 1e-4,
    ops: Ops | None = None,
) -> Any:
    """Smooth Fiala surrogate for the optimiser [N].

    ``F_y = F_y,max (3 tau - 3 tau sqrt(tau^2 + eps^2) + tau^3)`` with ``tau = tanh(u)``: infinitely
    differentiable, slope C_alpha (1 - eps) at alpha = 0, saturating at F_y,max (1 - 1.5 eps^2 + ...).
    Arguments as :func:`fiala`; ``eps`` > 0 smooths |tau| at tau = 0.
    """
    ops = _resolve("fiala_smooth", ops, alpha=alpha, fz=fz, fx=fx, c_alpha=c_alpha, mu=mu, eta=eta, eps=eps)
    fy_max = _capacity(fz, fx, mu, eta, ops)
    tau = ops.tanh(c_alpha * ops.tan(alpha) / (3.0 * fy_max))
    abs_tau = ops.sqrt(tau * tau + eps * eps)
    return fy_max * (3.0 * tau - 3.0 * tau * abs_tau + tau**3)


def sliding_angle(fz: Any, fx: Any, c_alpha: Any, mu: Any, eta: Any = 0.99, ops: Ops | None = None) -> Any:
    """alpha_sl = atan(3 F_y,max / C_alpha) [rad]: the slip angle beyond which the exact Fiala tyre slides."""
    ops = _resolve("sliding_angle", ops, fz=fz, fx=fx, c_alpha=c_alpha, mu=mu, eta=eta)
    return ops.atan(3.0 * _capacity(fz, fx, mu, eta, ops) / c_alpha)
