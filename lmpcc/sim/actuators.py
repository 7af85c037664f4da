"""Actuator dynamics of the plant: steering and longitudinal-force lags with rate and range limits.

The controller's command ``(delta_c, F_x,F,c, F_x,R,c)`` is first clipped to the ranges of
:class:`~lmpcc.vehicle.params.InputLimits` (the same bounds the MPC obeys)::

    delta_c   in [-steer_max, steer_max]
    F_x,F,c   in [-b mu F_z,F,stat, 0]                 (front axle brakes only)
    F_x,R,c   in [-b mu F_z,R,stat, fx_rear_drive_max]  (rear axle drives and brakes)

with ``b = brake_fraction * brake_capacity_factor`` and the *static* axle loads: the brake system does not
know the instantaneous load. The actuator states then follow first-order lags whose rates are clipped::

    delta_dot = clip((delta_c - delta) / tau_steer, -steer_rate_max, steer_rate_max)
    F_x_dot   = clip((F_x,c - F_x) / tau_fx,       -fx_rate_max,    fx_rate_max)

Written with ``fmin``/``fmax`` over the backend ops, so the same right-hand side serves the numeric plant
and a symbolic ("oracle") model; it is continuous but not differentiable at the clip corners.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from lmpcc.config import check_range
from lmpcc.vehicle.backend import Ops
from lmpcc.vehicle.params import VehicleParams

__all__ = ["ActuatorParams", "actuator_rates", "command_ranges", "saturate_command"]


@dataclass(frozen=True)
class ActuatorParams:
    """Actuator lags of the plant.

    Attributes:
        steer_tau: steering first-order lag time constant [s].
        fx_tau: longitudinal-force (drive/brake) lag time constant [s].
        brake_capacity_factor: scales the braking range ``brake_fraction mu F_z,static`` of InputLimits [-]
            (1 = exactly the MPC's bound at static load).
    """

    steer_tau: float = 0.05
    fx_tau: float = 0.1
    brake_capacity_factor: float = 1.0

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "steer_tau", self.steer_tau, 0.0, 5.0, unit="s")
        check_range(o, "fx_tau", self.fx_tau, 0.0, 5.0, unit="s")
        check_range(o, "brake_capacity_factor", self.brake_capacity_factor, 0.0, 3.0, high_open=False)


def command_ranges(
    vehicle: VehicleParams, mu: float, actuators: ActuatorParams
) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    """``((delta_lo, delta_hi), (fxf_lo, fxf_hi), (fxr_lo, fxr_hi))`` of the command clip [rad, N, N]."""
    lim = vehicle.limits
    b = lim.brake_fraction * actuators.brake_capacity_factor * mu
    return (
        (-lim.steer_max, lim.steer_max),
        (-b * vehicle.static_load_front, 0.0),
        (-b * vehicle.static_load_rear, lim.fx_rear_drive_max),
    )


def _clip(v: Any, lo: float, hi: float, ops: Ops) -> Any:
    return ops.fmin(ops.fmax(v, lo), hi)


def saturate_command(
    delta_c: Any, fxf_c: Any, fxr_c: Any, vehicle: VehicleParams, mu: float, actuators: ActuatorParams, ops: Ops
) -> tuple[Any, Any, Any]:
    """The command clipped to :func:`command_ranges`."""
    (d_lo, d_hi), (f_lo, f_hi), (r_lo, r_hi) = command_ranges(vehicle, mu, actuators)
    return _clip(delta_c, d_lo, d_hi, ops), _clip(fxf_c, f_lo, f_hi, ops), _clip(fxr_c, r_lo, r_hi, ops)


def actuator_rates(
    delta: Any,
    fxf: Any,
    fxr: Any,
    delta_c: Any,
    fxf_c: Any,
    fxr_c: Any,
    vehicle: VehicleParams,
    mu: float,
    actuators: ActuatorParams,
    ops: Ops,
) -> tuple[Any, Any, Any]:
    """Time derivatives ``(delta_dot, F_x,F_dot, F_x,R_dot)`` of the actuator states (module docstring)."""
    lim = vehicle.limits
    dc, fc, rc = saturate_command(delta_c, fxf_c, fxr_c, vehicle, mu, actuators, ops)
    d_dot = _clip((dc - delta) / actuators.steer_tau, -lim.steer_rate_max, lim.steer_rate_max, ops)
    f_dot = _clip((fc - fxf) / actuators.fx_tau, -lim.fx_rate_max, lim.fx_rate_max, ops)
    r_dot = _clip((rc - fxr) / actuators.fx_tau, -lim.fx_rate_max, lim.fx_rate_max, ops)
    return d_dot, f_dot, r_dot
