"""Vehicle, tyre and input-limit parameters (SI units), validated on construction.

Defaults are the project's sedan (``shared/reference/vehicle-mpcc.md`` §4). The MPC's prediction model
and the simulated plant share these nominal values: the mismatch the learned models correct is
structural (double track, load transfer, Magic Formula tyres, actuator lags), never a wrong mass.

All dataclasses are frozen; build variants with :func:`lmpcc.config.replace` or load them from a file
with :meth:`VehicleParams.load`. Every invalid value raises ``ValueError`` naming the field, the value and
the allowed range, in two tiers: a value that is impossible (negative, NaN) fails :func:`~lmpcc.config.check_range`;
a value that is possible but not for a passenger car (:data:`PASSENGER_CAR`) raises
:class:`~lmpcc.config.ImplausibleParameterError`; values that are each plausible but contradict each other
(:meth:`VehicleParams.check_consistency`) raise :class:`~lmpcc.config.InconsistentParametersError`. Each field
is checked on its own first, so the error names the field that is wrong (a 5 kg car is refused for its mass,
not for the tyre stiffness derived from it later).

Why ranges at all: the single-track model, the plant and the MPC are written for road cars. Outside that
class they do not fail loudly. A 4.9 m CG height, a 0.1 m wheelbase or a yaw inertia of 1e-9 kg m^2 runs
and ends in failed solves or a nonsense "result".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from lmpcc import config
from lmpcc.config import InconsistentParametersError, check_plausible, check_range

__all__ = ["FialaParams", "InputLimits", "PASSENGER_CAR", "VehicleParams", "GRAVITY"]

GRAVITY = 9.81
"""Standard gravitational acceleration used throughout [m/s^2]."""


PASSENGER_CAR: dict[str, tuple[float, float]] = {
    "mass": (300.0, 4500.0),
    "l_f": (0.3, 3.0),
    "l_r": (0.3, 3.0),
    "wheelbase": (1.5, 4.5),
    "cg_share": (0.25, 0.75),
    "dynamic_index": (0.5, 2.0),
    "width": (1.2, 2.6),
    "length": (2.0, 7.5),
    "track": (0.9, 2.2),
    "cg_height": (0.2, 1.5),
    "stability_factor": (0.9, math.inf),
    "wheel_radius": (0.2, 0.55),
    "drag_area": (0.2, 3.0),
    "air_density": (0.9, 1.5),
    "rolling_resistance": (0.003, 0.05),
    "c_alpha": (1e4, 1e6),
    "cornering_coefficient": (4.0, 40.0),
    "steer_max": (0.05, 0.8),
}
"""Plausible ranges of a passenger car, SI (kg, m, m^2, kg/m^3, N/rad, rad; the rest dimensionless), from
a two-seat city car to a van at the 3.5 t licence limit:

- ``mass``: 300 kg (a quadricycle) to 4.5 t (a loaded van);
- ``l_f``, ``l_r``: each axle 0.3-3 m from the CG; ``wheelbase`` l_f + l_r 1.5 m (city car 1.8 m) to 4.5 m
  (long van 4.3 m); ``cg_share`` l_f / L 0.25-0.75 (the axle loads of rear- and front-engined cars);
- ``dynamic_index`` I_zz / (m l_f l_r): 0.5-2 (cars measure 0.8-1.2; the sedan has 0.94). The yaw
  inertia is checked against the mass and geometry it belongs to, not on its own;
- ``width`` 1.2-2.6 m (the EU limit is 2.55 m), ``length`` 2-7.5 m and at least the wheelbase, ``track``
  0.9-2.2 m and at most the width;
- ``cg_height`` 0.2-1.5 m (0 is allowed: the model's idealisation without load transfer);
  ``stability_factor`` t / (2 h) at least 0.9: cars measure 1.0 (vans, SUVs) to 1.5 (sedans); below it the
  inner wheels of the plant lift (negative normal loads) before the tyres reach a dry road's friction;
- ``wheel_radius`` 0.2-0.55 m (13 inch to large SUV wheels);
- ``drag_area`` C_d A 0.2-3 m^2, ``air_density`` 0.9 (high altitude) to 1.5 (cold) kg/m^3,
  ``rolling_resistance`` 0.003-0.05 (0 is allowed for each of the three: the model without resistance);
- ``c_alpha``: 10-1000 kN/rad per axle; ``cornering_coefficient`` C_alpha / F_z at static load 4-40 1/rad
  (tyres measure 10-25);
- ``steer_max``: 0.05-0.8 rad road-wheel angle.
"""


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
        for name in ("c_alpha_front", "c_alpha_rear"):
            check_plausible(o, name, getattr(self, name), *PASSENGER_CAR["c_alpha"], unit="N/rad",
                            why="the cornering stiffness of an axle of two passenger-car tyres")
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
        check_plausible(o, "steer_max", self.steer_max, *PASSENGER_CAR["steer_max"], unit="rad",
                        why="the road-wheel lock of a passenger car, at most about 45 deg")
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
        self._check_plausible()
        self.check_consistency()

    def _check_plausible(self) -> None:
        """Each field against :data:`PASSENGER_CAR` (the yaw inertia against its mass and geometry)."""
        o = type(self).__name__
        car = "a passenger car's"
        check_plausible(o, "mass", self.mass, *PASSENGER_CAR["mass"], unit="kg", why=f"{car} mass")
        check_plausible(o, "l_f", self.l_f, *PASSENGER_CAR["l_f"], unit="m", why=f"{car} CG-to-front-axle distance")
        check_plausible(o, "l_r", self.l_r, *PASSENGER_CAR["l_r"], unit="m", why=f"{car} CG-to-rear-axle distance")
        lo, hi = PASSENGER_CAR["wheelbase"]
        if not lo <= self.L <= hi:
            raise config.ImplausibleParameterError(
                f"{o}.l_f + l_r = {self.l_f:g} + {self.l_r:g} = {self.L:g} m is implausible: allowed wheelbase "
                f"[{lo:g}, {hi:g}] m ({car} wheelbase)"
            )
        mll = self.mass * self.l_f * self.l_r
        lo, hi = PASSENGER_CAR["dynamic_index"]
        check_plausible(o, "yaw_inertia", self.yaw_inertia, lo * mll, hi * mll, unit="kg m^2",
                        why=f"{lo:g}-{hi:g} x m l_f l_r = {mll:.4g} kg m^2; cars measure 0.8-1.2 x")
        check_plausible(o, "width", self.width, *PASSENGER_CAR["width"], unit="m", why=f"{car} width")
        check_plausible(o, "length", self.length, *PASSENGER_CAR["length"], unit="m", why=f"{car} length")
        for name in ("track_front", "track_rear"):
            check_plausible(o, name, getattr(self, name), *PASSENGER_CAR["track"], unit="m", why=f"{car} track width")
        if self.cg_height != 0.0:
            check_plausible(o, "cg_height", self.cg_height, *PASSENGER_CAR["cg_height"], unit="m",
                            why=f"{car} CG height; 0 = no load transfer")
        check_plausible(o, "wheel_radius", self.wheel_radius, *PASSENGER_CAR["wheel_radius"], unit="m",
                        why=f"{car} loaded wheel radius")
        for name, what in (("drag_area", "drag area C_d A"), ("air_density", "air density"),
                           ("rolling_resistance", "rolling-resistance coefficient")):
            if getattr(self, name) != 0.0:
                check_plausible(o, name, getattr(self, name), *PASSENGER_CAR[name],
                                unit={"drag_area": "m^2", "air_density": "kg/m^3"}.get(name, ""),
                                why=f"{car} {what}; 0 = none")

    def check_consistency(self) -> None:
        """Rules between plausible fields (:data:`PASSENGER_CAR`): the CG between the axles where cars have it,
        a body that holds its wheelbase and tracks, a track wide enough for the CG height (no wheel lift
        below a dry road's friction), tyres stiff enough for the axle loads; else
        :class:`~lmpcc.config.InconsistentParametersError` naming the fields and the rule."""
        o = type(self).__name__
        share = self.l_f / self.L
        lo, hi = PASSENGER_CAR["cg_share"]
        if not lo <= share <= hi:
            raise InconsistentParametersError(
                f"{o}.l_f / (l_f + l_r) = {self.l_f:g} / {self.L:g} = {share:.3g} is inconsistent: allowed "
                f"[{lo:g}, {hi:g}] (the CG of a passenger car carries 25-75 % of its weight on each axle)"
            )
        if self.length < self.L:
            raise InconsistentParametersError(
                f"{o}.length = {self.length!r} m is inconsistent with l_f + l_r = {self.L:g} m: the body must be at "
                "least as long as the wheelbase"
            )
        for name in ("track_front", "track_rear"):
            if getattr(self, name) > self.width:
                raise InconsistentParametersError(
                    f"{o}.{name} = {getattr(self, name)!r} m is inconsistent with width = {self.width!r} m: the "
                    "wheels sit inside the body, so the track must not exceed the width"
                )
        if self.cg_height > 0.0:
            track = min(self.track_front, self.track_rear)
            ssf = track / (2.0 * self.cg_height)
            lo = PASSENGER_CAR["stability_factor"][0]
            if ssf < lo:
                raise InconsistentParametersError(
                    f"{o}.cg_height = {self.cg_height!r} m is inconsistent with the track {track:g} m: the static "
                    f"stability factor track / (2 cg_height) = {ssf:.3g} must be >= {lo:g} (cars have 1.0-1.5; "
                    f"below {lo:g} the inner wheels lift before the tyres slide), i.e. cg_height <= "
                    f"{track / (2 * lo):.3g} m"
                )
        lo, hi = PASSENGER_CAR["cornering_coefficient"]
        for name, load in (("c_alpha_front", self.static_load_front), ("c_alpha_rear", self.static_load_rear)):
            c = getattr(self.tyre, name) / load
            if not lo <= c <= hi:
                raise InconsistentParametersError(
                    f"{o}.tyre.{name} = {getattr(self.tyre, name):g} N/rad is inconsistent with the static axle load "
                    f"{load:.4g} N: C_alpha / F_z = {c:.3g} 1/rad, allowed [{lo:g}, {hi:g}] (tyres measure 10-25)"
                )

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
