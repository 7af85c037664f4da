"""Vehicle, tyre and input-limit parameters (SI units), validated on construction.

Defaults are the project's sedan (``shared/reference/vehicle-mpcc.md`` §4). The MPC's prediction model
and the simulated plant share these nominal values: the mismatch the learned models correct is
structural (double track, load transfer, Magic Formula tyres, actuator lags), never a wrong mass.

All dataclasses are frozen; build variants with :func:`lmpcc.config.replace` or load them from a file
with :meth:`VehicleParams.load`. Every invalid value raises ``ValueError`` naming the field, the value and
the allowed range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from lmpcc import config
from lmpcc.config import check_range

__all__ = ["FialaParams", "InputLimits", "VehicleParams", "GRAVITY"]

GRAVITY = 9.81
"""Standard gravitational acceleration used throughout [m/s^2]."""


@dataclass(frozen=True)
class FialaParams:
    """Axle-level Fiala brush tyre of the single-track prediction model.

    Attributes:
        c_alpha_front: front-axle cornering stiffness C_a,F [N/rad] (both tyres together).
        c_alpha_rear: rear-axle cornering stiffness C_a,R [N/rad].
        mu: tyre-road friction coefficient [-], in (0, 2].
        fx_derating: factor eta < 1 in F_y,max = sqrt((mu F_z)^2 - (eta F_x)^2); it keeps a lateral
            capacity left when the longitudinal force reaches mu F_z, so the root stays real [-].
        smooth_eps: epsilon of the smooth |tau| = sqrt(tau^2 + eps^2) in the optimiser's Fiala form [-].
    """

    c_alpha_front: float = 120e3
    c_alpha_rear: float = 150e3
    mu: float = 1.0
    fx_derating: float = 0.99
    smooth_eps: float = 1e-4

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "c_alpha_front", self.c_alpha_front, 0.0, unit="N/rad")
        check_range(o, "c_alpha_rear", self.c_alpha_rear, 0.0, unit="N/rad")
        check_range(o, "mu", self.mu, 0.0, 2.0, high_open=False)
        check_range(o, "fx_derating", self.fx_derating, 0.0, 1.0)
        check_range(o, "smooth_eps", self.smooth_eps, 0.0, 0.1)


@dataclass(frozen=True)
class InputLimits:
    """Actuator ranges and rates shared by the MPC bounds and the plant's actuator saturation.

    Attributes:
        steer_max: road-wheel angle bound |delta| <= steer_max [rad].
        steer_rate_max: |d delta/dt| bound [rad/s].
        fx_rear_drive_max: largest rear-axle drive force [N] (front axle brakes only, rear drives).
        fx_rate_max: |dF_x/dt| bound per axle [N/s].
        brake_fraction: braking force is bounded by brake_fraction * mu * F_z per axle [-].
    """

    steer_max: float = 0.45
    steer_rate_max: float = 1.0
    fx_rear_drive_max: float = 4000.0
    fx_rate_max: float = 5e4
    brake_fraction: float = 0.99

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "steer_max", self.steer_max, 0.0, math.pi / 2, unit="rad")
        check_range(o, "steer_rate_max", self.steer_rate_max, 0.0, unit="rad/s")
        check_range(o, "fx_rear_drive_max", self.fx_rear_drive_max, 0.0, low_open=False, unit="N")
        check_range(o, "fx_rate_max", self.fx_rate_max, 0.0, unit="N/s")
        check_range(o, "brake_fraction", self.brake_fraction, 0.0, 1.0, high_open=False)


@dataclass(frozen=True)
class VehicleParams:
    """Rigid-body, geometry and resistance parameters of the car, with its tyre and input limits.

    Attributes:
        mass: total mass m [kg].
        yaw_inertia: yaw moment of inertia I_zz [kg m^2].
        l_f: CG to front axle [m].
        l_r: CG to rear axle [m].
        wheelbase: L [m]; if given it must equal l_f + l_r within 1 mm (a consistency check on files
            that state all three). ``None`` means l_f + l_r.
        width: body width w [m] (gate widths and footprint).
        length: body length [m] (footprint).
        track_front: front track width [m] (plant only).
        track_rear: rear track width [m] (plant only).
        cg_height: CG height h [m] (load transfer).
        wheel_radius: loaded wheel radius R_w [m].
        drag_area: C_d A [m^2].
        air_density: rho [kg/m^3].
        rolling_resistance: coefficient f_r [-].
        tyre: the prediction model's Fiala axle tyres.
        limits: input bounds and rates.
    """

    mass: float = 1600.0
    yaw_inertia: float = 2700.0
    l_f: float = 1.20
    l_r: float = 1.50
    wheelbase: float | None = None
    width: float = 1.85
    length: float = 4.8
    track_front: float = 1.60
    track_rear: float = 1.60
    cg_height: float = 0.55
    wheel_radius: float = 0.32
    drag_area: float = 0.70
    air_density: float = 1.225
    rolling_resistance: float = 0.012
    tyre: FialaParams = field(default_factory=FialaParams)
    limits: InputLimits = field(default_factory=InputLimits)

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "mass", self.mass, 0.0, unit="kg")
        check_range(o, "yaw_inertia", self.yaw_inertia, 0.0, unit="kg m^2")
        check_range(o, "l_f", self.l_f, 0.0, 10.0, unit="m")
        check_range(o, "l_r", self.l_r, 0.0, 10.0, unit="m")
        if self.wheelbase is not None:
            check_range(o, "wheelbase", self.wheelbase, 0.0, 20.0, unit="m")
            if abs(self.wheelbase - (self.l_f + self.l_r)) > 1e-3:
                raise ValueError(
                    f"{o}.wheelbase = {self.wheelbase!r} is invalid: must equal l_f + l_r = "
                    f"{self.l_f + self.l_r:g} m within 0.001 m"
                )
        check_range(o, "width", self.width, 0.0, 5.0, unit="m")
        check_range(o, "length", self.length, 0.0, 30.0, unit="m")
        check_range(o, "track_front", self.track_front, 0.0, 5.0, unit="m")
        check_range(o, "track_rear", self.track_rear, 0.0, 5.0, unit="m")
        check_range(o, "cg_height", self.cg_height, 0.0, 5.0, low_open=False, unit="m")
        check_range(o, "wheel_radius", self.wheel_radius, 0.0, 2.0, unit="m")
        check_range(o, "drag_area", self.drag_area, 0.0, low_open=False, unit="m^2")
        check_range(o, "air_density", self.air_density, 0.0, low_open=False, unit="kg/m^3")
        check_range(o, "rolling_resistance", self.rolling_resistance, 0.0, 1.0, low_open=False)
        if not isinstance(self.tyre, FialaParams):
            raise ValueError(f"{o}.tyre = {self.tyre!r} is invalid: expected FialaParams")
        if not isinstance(self.limits, InputLimits):
            raise ValueError(f"{o}.limits = {self.limits!r} is invalid: expected InputLimits")

    # --- derived quantities -------------------------------------------------------------------
    @property
    def L(self) -> float:
        """Wheelbase l_f + l_r [m]."""
        return self.l_f + self.l_r

    @property
    def static_load_front(self) -> float:
        """Static front-axle normal load m g l_r / L [N]."""
        return self.mass * GRAVITY * self.l_r / self.L

    @property
    def static_load_rear(self) -> float:
        """Static rear-axle normal load m g l_f / L [N]."""
        return self.mass * GRAVITY * self.l_f / self.L

    @property
    def understeer_gradient(self) -> float:
        """K_us = m/L (l_r/C_F - l_f/C_R) [rad/(m/s^2)] of the linear bicycle model."""
        t = self.tyre
        return self.mass / self.L * (self.l_r / t.c_alpha_front - self.l_f / t.c_alpha_rear)

    # --- files --------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, section: str | None = None) -> "VehicleParams":
        """Load from a TOML/YAML/JSON file; missing keys keep their defaults, unknown keys raise."""
        return config.load(cls, path, section=section)

    def save(self, path: str | Path) -> Path:
        """Write these parameters to ``path`` (format from the suffix), atomically."""
        return config.save(self, path)
