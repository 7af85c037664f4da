"""Configuration of the double-track plant (``shared/reference/vehicle-mpcc.md`` §5 defaults).

One frozen dataclass, :class:`DoubleTrackParams`, holds everything that defines the simulated car: the
nominal :class:`~lmpcc.vehicle.params.VehicleParams` (shared with the MPC), the Magic Formula tyres
(default: calibrated to the vehicle's Fiala axles, :func:`lmpcc.vehicle.magic_formula.sedan_tyres`), the
road friction, load transfer, wheel, actuator, integration, failure-detection and sensor settings. Load it
from a file with :func:`lmpcc.config.load`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lmpcc.config import check_plausible, check_range
from lmpcc.sim.actuators import ActuatorParams
from lmpcc.sim.sensors import SensorParams
from lmpcc.vehicle import magic_formula as mf
from lmpcc.vehicle.params import VehicleParams

__all__ = ["ENGINES", "RK4_STABILITY_MARGIN", "DoubleTrackParams"]

ENGINES = ("casadi", "numpy")

RK4_STABILITY_MARGIN = 2.0
"""Largest |h lambda| allowed for the stiffest (wheel-spin) mode; classical RK4 is stable up to 2.785 on
the negative real axis, the margin covers the load and slip dependence of the stiffness."""


@dataclass(frozen=True)
class DoubleTrackParams:
    """Everything that defines the double-track plant.

    Attributes:
        vehicle: nominal vehicle parameters (shared with the MPC).
        tyre_front, tyre_rear: Magic Formula tyre of one front / rear wheel; ``None`` = calibrated to the
            vehicle's Fiala axles at static load (:func:`~lmpcc.vehicle.magic_formula.sedan_tyres`).
        mu: road friction coefficient [-]; ``None`` = the vehicle's nominal ``tyre.mu``.
        roll_stiffness_front: share of the roll stiffness at the front axle, i.e. of the lateral load
            transfer m a_y h carried by the front axle [-].
        wheel_inertia: spin inertia I_w of one wheel [kg m^2], 0.2-10 (a passenger-car wheel measures 0.5-3;
            outside that range the wheel-spin mode is a different machine).
        load_transfer_tau: time constant of the accelerations that drive the quasi-static load transfer
            [s] (a short lag that breaks the algebraic loop loads -> forces -> accelerations -> loads,
            standing in for the heavily damped pitch and roll modes).
        actuators: actuator lags.
        step: internal RK4 step h [s] (<= 2 ms, i.e. >= 500 Hz).
        slip_speed_floor: speed floor v_min of the slip-ratio denominator [m/s]; ``None`` = the smallest
            value that keeps the wheel-spin mode RK4-stable at ``step`` (:meth:`resolved_slip_speed_floor`).
        alpha_speed_floor: floor of the wheel's longitudinal speed in the slip angle [m/s].
        brake_omega_eps: wheel speed scale of the smooth brake-torque sign tanh(omega / eps) [rad/s].
        spin_beta: spin threshold on |beta| = |atan2(v_y, v_x)| [rad].
        spin_check_speed: beta is only checked above this speed [m/s] (it is meaningless near rest).
        max_yaw_rate: |r| above this is divergence [rad/s].
        max_speed: |v_x|, |v_y| or a wheel's surface speed above this is divergence [m/s].
        engine: ``"casadi"`` (the RHS compiled to a CasADi function, fast) or ``"numpy"`` (same
            equations evaluated with numpy; slow, for checks).
        sensors: sensor noise and seed.
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    tyre_front: mf.MagicFormulaParams | None = None
    tyre_rear: mf.MagicFormulaParams | None = None
    mu: float | None = None
    roll_stiffness_front: float = 0.55
    wheel_inertia: float = 1.2
    load_transfer_tau: float = 0.02
    actuators: ActuatorParams = field(default_factory=ActuatorParams)
    step: float = 1e-3
    slip_speed_floor: float | None = None
    alpha_speed_floor: float = 1.0
    brake_omega_eps: float = 2.0
    spin_beta: float = 0.35
    spin_check_speed: float = 2.0
    max_yaw_rate: float = 4.0
    max_speed: float = 100.0
    engine: str = "casadi"
    sensors: SensorParams = field(default_factory=SensorParams)

    def __post_init__(self) -> None:
        o = type(self).__name__
        if not isinstance(self.vehicle, VehicleParams):
            raise ValueError(f"{o}.vehicle = {self.vehicle!r} is invalid: expected VehicleParams")
        for name in ("tyre_front", "tyre_rear"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, mf.MagicFormulaParams):
                raise ValueError(f"{o}.{name} = {v!r} is invalid: expected MagicFormulaParams or None")
        if self.mu is not None:
            check_range(o, "mu", self.mu, 0.0, 2.0, high_open=False)
        check_range(o, "roll_stiffness_front", self.roll_stiffness_front, 0.0, 1.0, low_open=False, high_open=False)
        check_range(o, "wheel_inertia", self.wheel_inertia, 0.0, 100.0, unit="kg m^2")
        check_plausible(o, "wheel_inertia", self.wheel_inertia, 0.2, 10.0, unit="kg m^2",
                        why="the spin inertia of a passenger-car wheel with tyre and brake disc, 0.5-3 kg m^2")
        check_range(o, "load_transfer_tau", self.load_transfer_tau, 0.0, 1.0, unit="s")
        if not isinstance(self.actuators, ActuatorParams):
            raise ValueError(f"{o}.actuators = {self.actuators!r} is invalid: expected ActuatorParams")
        check_range(o, "step", self.step, 0.0, 2e-3, high_open=False, unit="s")
        check_range(o, "alpha_speed_floor", self.alpha_speed_floor, 0.0, 10.0, unit="m/s")
        check_range(o, "brake_omega_eps", self.brake_omega_eps, 0.0, 100.0, unit="rad/s")
        check_range(o, "spin_beta", self.spin_beta, 0.0, math.pi / 2, high_open=False, unit="rad")
        check_range(o, "spin_check_speed", self.spin_check_speed, 0.0, 50.0, low_open=False, unit="m/s")
        check_range(o, "max_yaw_rate", self.max_yaw_rate, 0.0, unit="rad/s")
        check_range(o, "max_speed", self.max_speed, 0.0, unit="m/s")
        if self.engine not in ENGINES:
            raise ValueError(f"{o}.engine = {self.engine!r} is invalid: allowed {', '.join(ENGINES)}")
        if not isinstance(self.sensors, SensorParams):
            raise ValueError(f"{o}.sensors = {self.sensors!r} is invalid: expected SensorParams")
        # Stability of the explicit integrator: the time constants must be resolved by the step.
        for name in ("load_transfer_tau",):
            if getattr(self, name) < 2.0 * self.step:
                raise ValueError(f"{o}.{name} = {getattr(self, name)!r} is invalid: must be >= 2 * step = {2 * self.step:g} s")
        for name in ("steer_tau", "fx_tau"):
            if getattr(self.actuators, name) < 2.0 * self.step:
                raise ValueError(
                    f"{o}.actuators.{name} = {getattr(self.actuators, name)!r} is invalid: must be >= 2 * step = "
                    f"{2 * self.step:g} s"
                )
        lam_brake = self._brake_stiffness()
        if self.step * lam_brake > RK4_STABILITY_MARGIN:
            raise ValueError(
                f"{o}.brake_omega_eps = {self.brake_omega_eps!r} is invalid: the smoothed brake torque makes the "
                f"wheel mode too stiff for step = {self.step:g} s; use brake_omega_eps >= "
                f"{self.brake_omega_eps * self.step * lam_brake / RK4_STABILITY_MARGIN:.3g} rad/s"
            )
        if self.slip_speed_floor is not None:
            check_range(o, "slip_speed_floor", self.slip_speed_floor, 0.0, 50.0, unit="m/s")
            need = self.minimum_slip_speed_floor()
            if self.slip_speed_floor < need:
                raise ValueError(
                    f"{o}.slip_speed_floor = {self.slip_speed_floor!r} is invalid: the wheel-spin mode is RK4-unstable "
                    f"at step = {self.step:g} s below {need:.3g} m/s (use a larger floor or a smaller step)"
                )

    # --- resolved values ---------------------------------------------------------------------------
    @property
    def road_mu(self) -> float:
        """The road friction coefficient in use [-]."""
        return float(self.vehicle.tyre.mu if self.mu is None else self.mu)

    @property
    def tyres(self) -> tuple[mf.MagicFormulaParams, mf.MagicFormulaParams]:
        """(front, rear) wheel tyres, the calibrated defaults filled in."""
        f, r = mf.sedan_tyres(self.vehicle)
        return (self.tyre_front or f, self.tyre_rear or r)

    def _brake_stiffness(self) -> float:
        """|d omega_dot / d omega| of the smoothed brake torque at full braking [1/s]."""
        v = self.vehicle
        b = v.limits.brake_fraction * self.actuators.brake_capacity_factor * self.road_mu
        t_max = 0.5 * b * max(v.static_load_front, v.static_load_rear) * v.wheel_radius
        return t_max / (self.wheel_inertia * self.brake_omega_eps)

    def minimum_slip_speed_floor(self) -> float:
        """Smallest slip-ratio speed floor that keeps the wheel-spin mode RK4-stable at ``step`` [m/s].

        Linearising I_w omega_dot = T - R_w F_x(kappa), kappa = (omega R_w - v) / max(|v|, v_min), gives
        the eigenvalue lambda = -R_w^2 K_x / (I_w max(|v|, v_min)), K_x = dF_x/dkappa. With K_x taken at
        twice the larger nominal wheel load (hard braking or cornering load), |h lambda| <= margin needs
        v_min >= h R_w^2 K_x / (I_w margin).
        """
        v = self.vehicle
        k_max = max(float(mf.slip_stiffness(2.0 * t.fz_nominal, t)) for t in self.tyres)
        return self.step * v.wheel_radius**2 * k_max / (self.wheel_inertia * RK4_STABILITY_MARGIN)

    def resolved_slip_speed_floor(self) -> float:
        """The slip-ratio speed floor in use [m/s] (at least 1 m/s)."""
        if self.slip_speed_floor is not None:
            return float(self.slip_speed_floor)
        return max(1.0, self.minimum_slip_speed_floor())
