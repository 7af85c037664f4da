"""Feature vector z of the mismatch models, one definition for logs (numpy) and the MPC (CasADi).

Default (the paper does not list its features):

    z = [alpha_F, alpha_R, r, delta, F_x,F, F_x,R]

with the slip angles of the single-track model from the (estimated) lateral velocity,

    alpha_F = delta - atan2(v_y + l_f r, v_x),   alpha_R = -atan2(v_y - l_r r, v_x)      [rad]

computed by :meth:`lmpcc.vehicle.single_track.SingleTrack.slip_angles`, the same function the MPC's tyre
model uses. A :class:`FeatureSpec` selects and orders any of the named features in :data:`FEATURES`
(the reference design's minimal alternative is e.g. ``FeatureSpec(("alpha_front", "vx", "r"))``).

The reference design (``shared/reference/vehicle-mpcc.md`` §9) also has v_x. It is left out by default
because the speed acts on the tyre forces mainly through the slip angles (the lateral load transfer,
with a_y ~ r v_x, is then seen through r alone), and as an input of its own it is a label of the
training runs: with the paper's split (55 and 80 km/h training runs, 60 km/h test runs)
the model interpolates along v_x between two runs, and a short v_x lengthscale turns that into a
function the test speed never supported. ``FeatureSpec(REFERENCE_FEATURES)`` (``--features alpha_front
alpha_rear vx r delta fx_front fx_rear``) gives the reference's vector; docs/fitting.md, "Features", says
what was compared.

:func:`features` takes the model state x = [X, Y, psi, v_x, v_y, r] and input u = [delta, F_x,F, F_x,R]
in the layout of :class:`~lmpcc.vehicle.single_track.SingleTrack`: numpy ``(6,)``/``(N, 6)`` arrays give a
``(d,)``/``(N, d)`` array, CasADi columns give a d x 1 expression, so the MPC evaluates a learned mean at
its stage features z(x_k, u_k) with the code that built the training set. Standardisation is not part of
the features; the models store their own transform fitted on the training set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import pandas as pd

from lmpcc.vehicle.backend import Ops, ops_for
from lmpcc.vehicle.params import VehicleParams
from lmpcc.vehicle.single_track import DELTA, FXF, FXR, VX, VY, R, SingleTrack

__all__ = [
    "DEFAULT_FEATURES",
    "FEATURES",
    "REFERENCE_FEATURES",
    "FEATURE_UNITS",
    "FeatureSpec",
    "feature_function",
    "features",
    "features_from_log",
]

FEATURE_UNITS: dict[str, str] = {
    "alpha_front": "rad",
    "alpha_rear": "rad",
    "vx": "m/s",
    "vy": "m/s",
    "r": "rad/s",
    "beta": "rad",
    "delta": "rad",
    "fx_front": "N",
    "fx_rear": "N",
}
"""Every available feature and its unit: slip angles, body velocities, yaw rate, sideslip
beta = atan2(v_y, v_x), road-wheel angle, axle longitudinal forces."""

FEATURES: tuple[str, ...] = tuple(FEATURE_UNITS)
DEFAULT_FEATURES: tuple[str, ...] = ("alpha_front", "alpha_rear", "r", "delta", "fx_front", "fx_rear")
"""z of every model unless a :class:`FeatureSpec` says otherwise (module docstring: why without v_x)."""
REFERENCE_FEATURES: tuple[str, ...] = ("alpha_front", "alpha_rear", "vx", "r", "delta", "fx_front", "fx_rear")
"""The reference design's z (``shared/reference/vehicle-mpcc.md`` §9), with v_x."""


@dataclass(frozen=True)
class FeatureSpec:
    """An ordered selection of named features (:data:`FEATURES`).

    Attributes:
        names: feature names in the order of z (default :data:`DEFAULT_FEATURES`); no repeats.
    """

    names: tuple[str, ...] = DEFAULT_FEATURES

    def __post_init__(self) -> None:
        names = self.names
        if isinstance(names, str) or not isinstance(names, (tuple, list)):
            raise ValueError(f"FeatureSpec.names = {names!r} is invalid: expected a tuple of feature names")
        names = tuple(names)
        object.__setattr__(self, "names", names)
        if not names:
            raise ValueError("FeatureSpec.names = () is invalid: at least one feature is needed")
        unknown = [n for n in names if n not in FEATURE_UNITS]
        if unknown:
            raise ValueError(
                f"FeatureSpec.names: {', '.join(map(repr, unknown))} is invalid: allowed {', '.join(FEATURES)}"
            )
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise ValueError(f"FeatureSpec.names: {', '.join(map(repr, repeated))} appear(s) more than once")

    @property
    def dim(self) -> int:
        """Number of features d."""
        return len(self.names)

    @property
    def units(self) -> tuple[str, ...]:
        return tuple(FEATURE_UNITS[n] for n in self.names)

    def to_dict(self) -> dict[str, Any]:
        return {"names": list(self.names)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureSpec:
        if not isinstance(data, dict) or set(data) != {"names"}:
            raise ValueError(f"FeatureSpec.from_dict: {data!r} is invalid: expected {{'names': [...]}}")
        return cls(tuple(data["names"]))


def features(
    x: Any, u: Any, params: VehicleParams | None = None, spec: FeatureSpec | None = None, ops: Ops | None = None
) -> Any:
    """Feature vector z at state ``x`` and input ``u`` (module docstring for the definitions).

    Args:
        x: state ``[X, Y, psi, v_x, v_y, r]``: numpy ``(6,)`` or ``(N, 6)``, or a 6x1 CasADi column.
        u: input ``[delta, F_x,F, F_x,R]``: numpy ``(3,)`` or ``(N, 3)``, or a 3x1 CasADi column.
        params: nominal vehicle parameters (l_f, l_r of the slip angles); default ``VehicleParams()``.
        spec: which features, in which order; default :class:`FeatureSpec()`.
        ops: backend; default chosen from the arguments (:func:`lmpcc.vehicle.backend.ops_for`).

    Returns:
        numpy ``(d,)``/``(N, d)`` float64 array, or a d x 1 CasADi expression.

    Raises:
        ValueError: for a wrongly shaped or non-finite numeric argument (message names it).
    """
    spec = FeatureSpec() if spec is None else spec
    if not isinstance(spec, FeatureSpec):
        raise ValueError(f"features: spec = {spec!r} is invalid: expected FeatureSpec")
    params = VehicleParams() if params is None else params
    ops = ops_for(x, u) if ops is None else ops
    if ops.symbolic:
        x = _column(x, 6, "x")
        u = _column(u, 3, "u")
    else:
        x, u = _array(x, 6, "x"), _array(u, 3, "u")
    c = ops.component
    delta = c(u, DELTA)
    model = SingleTrack(params)
    alpha_f, alpha_r = model.slip_angles(x, delta)
    vx, vy = c(x, VX), c(x, VY)
    values = {
        "alpha_front": alpha_f,
        "alpha_rear": alpha_r,
        "vx": vx,
        "vy": vy,
        "r": c(x, R),
        "beta": ops.atan2(vy, vx),
        "delta": delta,
        "fx_front": c(u, FXF),
        "fx_rear": c(u, FXR),
    }
    return ops.stack([values[n] for n in spec.names])


def feature_function(
    params: VehicleParams | None = None, spec: FeatureSpec | None = None, kind: str = "SX"
) -> ca.Function:
    """``casadi.Function`` ``z(x, u)`` with x 6x1, u 3x1 and z d x 1 (:func:`features` on symbols)."""
    if kind not in ("SX", "MX"):
        raise ValueError(f"feature_function: kind = {kind!r} is invalid: allowed SX, MX")
    sym = ca.SX.sym if kind == "SX" else ca.MX.sym
    x, u = sym("x", 6), sym("u", 3)
    return ca.Function("features", [x, u], [features(x, u, params, spec)], ["x", "u"], ["z"])


def features_from_log(
    frame: pd.DataFrame,
    params: VehicleParams | None = None,
    spec: FeatureSpec | None = None,
    options: Any = None,
) -> np.ndarray:
    """Features (n, d) of every log row from the state estimate and the measured actuator values; NaN rows
    where a needed value is not finite. The estimate is the one of ``options``
    (:class:`lmpcc.data.targets.TargetOptions`, default smoothed; pass the targets' options so features
    and targets see the same state), unless ``frame`` already comes from
    :func:`lmpcc.data.targets.estimated_frame`."""
    from lmpcc.data.targets import estimated_frame, measured_inputs, measured_state

    spec = FeatureSpec() if spec is None else spec
    frame = estimated_frame(frame, options)
    x, u = measured_state(frame), measured_inputs(frame)
    z = np.full((len(x), spec.dim), np.nan)
    ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(u), axis=1)
    if ok.any():
        z[ok] = features(x[ok], u[ok], params, spec)
    return z


def _array(value: Any, n: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"features: {name} = {value!r} is invalid: expected real numbers") from None
    if arr.ndim not in (1, 2) or arr.shape[-1] != n:
        raise ValueError(f"features: {name} has shape {arr.shape}, expected ({n},) or (N, {n})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"features: {name} contains NaN or inf")
    return arr


def _column(value: Any, n: int, name: str) -> Any:
    if isinstance(value, (list, tuple)):
        value = ca.vertcat(*value)
    if not isinstance(value, (ca.SX, ca.MX, ca.DM)):
        value = ca.DM(_array(value, n, name))
    if value.shape == (1, n) and n != 1:
        value = value.T
    if value.shape != (n, 1):
        raise ValueError(f"features: {name} has shape {value.shape}, expected a {n}x1 column")
    return value
