"""Analytic linear bicycle model: steady-state gains, understeer and characteristic speed.

Small angles, linear axle tyres F_y,i = C_alpha,i alpha_i, constant speed v, no drag. Steady cornering on a
radius R (r = v/R, a_y = v^2/R) then satisfies

    delta = L / R + K_us a_y,      K_us = m / L (l_r / C_F - l_f / C_R)       [rad / (m/s^2)]

so that, with the stability factor K = K_us / L [s^2/m^2],

    r / delta     = (v / L) / (1 + K v^2)                                     [1/s]
    a_y / delta   = (v^2 / L) / (1 + K v^2)                                   [m/s^2 / rad]
    beta / delta  = (l_r - m l_f v^2 / (L C_R)) / (L (1 + K v^2))             [-]

K_us > 0 (understeer): the yaw-rate gain peaks at the characteristic speed v_ch = sqrt(L / K_us).
K_us < 0 (oversteer): the gain diverges at the critical speed v_crit = sqrt(-L / K_us).

All functions take :class:`~lmpcc.vehicle.params.VehicleParams` and broadcast over numpy ``speed`` [m/s].
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lmpcc.vehicle.params import VehicleParams

__all__ = [
    "characteristic_speed",
    "critical_speed",
    "lateral_acceleration_gain",
    "sideslip_gain",
    "stability_factor",
    "steering_for_lateral_acceleration",
    "understeer_gradient",
    "yaw_rate_gain",
]


def _speed(speed: Any) -> np.ndarray:
    try:
        v = np.asarray(speed, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"speed = {speed!r} is invalid: expected numbers in m/s") from None
    if not np.all(np.isfinite(v) & (v > 0.0)):
        raise ValueError(f"speed = {speed!r} is invalid: allowed range (0, inf) m/s")
    return v


def understeer_gradient(params: VehicleParams) -> float:
    """K_us = m / L (l_r / C_F - l_f / C_R) [rad/(m/s^2)]."""
    return params.understeer_gradient


def stability_factor(params: VehicleParams) -> float:
    """K = K_us / L [s^2/m^2], the coefficient of v^2 in the denominator of the steady-state gains."""
    return params.understeer_gradient / params.L


def characteristic_speed(params: VehicleParams) -> float:
    """v_ch = sqrt(L / K_us) [m/s] for an understeering car (the speed of largest yaw-rate gain); inf otherwise."""
    k = params.understeer_gradient
    return math.sqrt(params.L / k) if k > 0 else math.inf


def critical_speed(params: VehicleParams) -> float:
    """v_crit = sqrt(-L / K_us) [m/s] for an oversteering car (unstable above it); inf otherwise."""
    k = params.understeer_gradient
    return math.sqrt(-params.L / k) if k < 0 else math.inf


def yaw_rate_gain(params: VehicleParams, speed: Any) -> Any:
    """Steady-state r / delta = (v / L) / (1 + K v^2) [1/s]."""
    v = _speed(speed)
    return (v / params.L) / (1.0 + stability_factor(params) * v * v)


def lateral_acceleration_gain(params: VehicleParams, speed: Any) -> Any:
    """Steady-state a_y / delta = v r / delta [m/s^2 per rad]."""
    v = _speed(speed)
    return v * yaw_rate_gain(params, v)


def sideslip_gain(params: VehicleParams, speed: Any) -> Any:
    """Steady-state beta / delta = (l_r - m l_f v^2 / (L C_R)) / (L (1 + K v^2)) [-] (beta = v_y / v)."""
    v = _speed(speed)
    p = params
    num = p.l_r - p.mass * p.l_f * v * v / (p.L * p.tyre.c_alpha_rear)
    return num / (p.L * (1.0 + stability_factor(p) * v * v))


def steering_for_lateral_acceleration(params: VehicleParams, speed: Any, ay: Any) -> Any:
    """delta = L a_y / v^2 + K_us a_y [rad]: the linear model's steady steering for a_y [m/s^2] at v."""
    v = _speed(speed)
    a = np.asarray(ay, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"ay = {ay!r} is invalid: expected finite numbers in m/s^2")
    return params.L * a / (v * v) + params.understeer_gradient * a
