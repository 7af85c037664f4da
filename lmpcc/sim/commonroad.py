"""Independent plant: the commonroad multi-body model ``vehicle_dynamics_mb`` behind the Plant interface.

Package ``commonroad-vehicle-models`` (module ``vehiclemodels``, TUM CPS, BSD): a 29-state multi-body car
(sprung mass with roll and pitch, two unsprung axles, four wheel spins, compliant joints) with four
PAC2002-type Magic Formula tyres with combined slip. Default car: parameter set 2, the BMW 320i.

Mapping of our command ``(delta_c, F_x,F,c, F_x,R,c)`` to its inputs ``[steering-angle rate, longitudinal
acceleration]``:

- Steering servo: ``delta_dot = clip((delta_c - delta) / tau_steer, -rate_max, rate_max)`` with
  ``delta = x[2]`` (the model's steering-angle state) and our :class:`~lmpcc.vehicle.params.InputLimits`
  range and rate. The model clips the rate again at ``p.steering.v_min/v_max`` (0.4 rad/s for the BMW),
  too slow for evasive manoeuvres, so the adapter raises that limit to ``rate_max`` and logs the change
  (logger ``lmpcc.sim.commonroad``, also kept in :attr:`CommonRoadPlant.steering_rate_limit`).
- Longitudinal: the axle forces go through the same first-order lags with rate and range limits as in
  the double-track plant (:mod:`lmpcc.sim.actuators`), then ``a = (F_x,F + F_x,R) / m``. The model turns
  ``a`` into drive torque (``T_se = 0``: all at the rear) or brake torque (``T_sb = 0.66`` at the front);
  the brake distribution is therefore the model's, not the command's. The model has no aerodynamic drag
  or rolling resistance.

Integration: classical RK4 at ``step`` (1 ms) on the 29 model states plus the two force-lag states, the
command held over :meth:`CommonRoadPlant.step`. The model mutates the state list it is given (it zeroes
negative wheel speeds), so every call receives a fresh copy and the adapter applies that clamp itself
after each sub-step.

Measurement from its state: pose ``x[0], x[1], x[4]``, velocities ``x[3], x[10]``, yaw rate ``x[5]``,
steering angle ``x[2]``; accelerations in the body frame from the derivatives, ``a_x = v_x_dot - r v_y``
and ``a_y`` the mass-weighted mean of the sprung and unsprung lateral accelerations
``(v_y,i_dot + r v_x)``. The axle tyre forces are **recomputed from its tyre model and state**: the
wheel loads from the tyre deflections, the slips and camber angles exactly as the model defines them,
then its Magic Formula functions (``vehiclemodels.utils.tire_model``); the axle values are the sums of
the two wheels' wheel-frame forces, as force-sensing bearings would report.

Known limits, turned into :class:`~lmpcc.sim.plant.PlantFailure`: the model is singular when a wheel
stops or the car spins (divisions by wheel speeds, ``math`` domain errors); any exception it raises, a
non-finite state, |beta| above the spin threshold or a yaw rate/speed divergence ends the run with a
PlantFailure (reason ``"model failure: ..."``, ``"non-finite state"``, ``"spin: ..."`` or
``"divergence: ..."``).

:func:`commonroad_vehicle_params` builds the :class:`VehicleParams` an MPC should use for this car, with
Fiala axles fitted to the model's Magic Formula at static load.
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lmpcc.config import check_range
from lmpcc.sim import actuators as act
from lmpcc.sim.plant import (
    SensedPlant,
    ActuatorCommand,
    Measurement,
    PlantFailure,
    PlantInitialState,
    PlantTruth,
    check_command,
    check_dt,
    find_failure,
)
from lmpcc.sim.sensors import SensorParams, Sensors
from lmpcc.vehicle.backend import NUMPY
from lmpcc.vehicle.params import GRAVITY, FialaParams, InputLimits, VehicleParams

__all__ = [
    "MB_STATE_NAMES",
    "N_MB",
    "CommonRoadParams",
    "CommonRoadPlant",
    "commonroad_parameters",
    "commonroad_vehicle_params",
]

log = logging.getLogger(__name__)

N_MB = 29
"""Number of states of ``vehicle_dynamics_mb``."""
MB_STATE_NAMES = (
    "X", "Y", "delta", "vx", "psi", "r", "roll", "roll_rate", "pitch", "pitch_rate", "vy", "z", "vz",
    "roll_f", "roll_rate_f", "vy_f", "z_f", "vz_f", "roll_r", "roll_rate_r", "vy_r", "z_r", "vz_r",
    "omega_fl", "omega_fr", "omega_rl", "omega_rr", "dy_f", "dy_r",
)
_I_DELTA, _I_VX, _I_PSI, _I_R, _I_VY = 2, 3, 4, 5, 10
_I_OMEGA = slice(23, 27)
_FXF, _FXR = N_MB, N_MB + 1
_VEHICLE_IDS = (1, 2, 3)


def commonroad_parameters(vehicle_id: int = 2) -> Any:
    """The package's parameter set (OmegaConf DictConfig): 1 Ford Escort, 2 BMW 320i, 3 VW Vanagon."""
    if vehicle_id not in _VEHICLE_IDS:
        raise ValueError(f"commonroad_parameters: vehicle_id = {vehicle_id!r} is invalid: allowed 1, 2, 3")
    from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

    return setup_vehicle_parameters(vehicle_id=vehicle_id)


def _static_axle_loads(p: Any) -> tuple[float, float]:
    """The model's static axle loads (sprung share plus unsprung weight) [N]."""
    L = p.a + p.b
    return (p.m_s * GRAVITY * p.b / L + p.m_uf * GRAVITY, p.m_s * GRAVITY * p.a / L + p.m_ur * GRAVITY)


def commonroad_vehicle_params(vehicle_id: int = 2, limits: InputLimits | None = None) -> VehicleParams:
    """:class:`VehicleParams` of a commonroad car, for an MPC that controls the commonroad plant.

    Mass, yaw inertia, axle distances (of the sprung-mass CG), size, tracks, CG height and wheel radius are
    the package's. Tyres: the model's lateral MF has ``K_y = |p_ky1| F_z`` and peak ``p_dy1 F_z`` (no
    camber), so the Fiala axles fitted at static load are ``C_alpha = |p_ky1| F_z,axle,static`` and
    ``mu = p_dy1``. Drag and rolling resistance keep the sedan defaults (the model itself has none).
    """
    p = commonroad_parameters(vehicle_id)
    fz_f, fz_r = _static_axle_loads(p)
    tyre = FialaParams(
        c_alpha_front=abs(p.tire.p_ky1) * fz_f,
        c_alpha_rear=abs(p.tire.p_ky1) * fz_r,
        mu=float(p.tire.p_dy1),
    )
    return VehicleParams(
        mass=float(p.m),
        yaw_inertia=float(p.I_z),
        l_f=float(p.a),
        l_r=float(p.b),
        width=float(p.w),
        length=float(p.l),
        track_front=float(p.T_f),
        track_rear=float(p.T_r),
        cg_height=float(p.h_cg),
        wheel_radius=float(p.R_w),
        tyre=tyre,
        limits=InputLimits() if limits is None else limits,
    )


@dataclass(frozen=True)
class CommonRoadParams:
    """Configuration of the commonroad multi-body plant.

    Attributes:
        vehicle_id: commonroad parameter set (1 Ford Escort, 2 BMW 320i, 3 VW Vanagon).
        limits: input ranges and rates of the servo and force lags (default :class:`InputLimits()`); its
            ``steer_rate_max`` also raises the model's own steering-rate limit.
        actuators: lag time constants (as in the double-track plant).
        step: RK4 step [s] (<= 2 ms; the model needs about 1 ms).
        spin_beta, spin_check_speed, max_yaw_rate, max_speed: failure detection (see
            :class:`~lmpcc.sim.params.DoubleTrackParams`).
        sensors: sensor noise and seed.
    """

    vehicle_id: int = 2
    limits: InputLimits = field(default_factory=InputLimits)
    actuators: act.ActuatorParams = field(default_factory=act.ActuatorParams)
    step: float = 1e-3
    spin_beta: float = 0.35
    spin_check_speed: float = 2.0
    max_yaw_rate: float = 4.0
    max_speed: float = 60.0
    sensors: SensorParams = field(default_factory=SensorParams)

    def __post_init__(self) -> None:
        o = type(self).__name__
        if self.vehicle_id not in _VEHICLE_IDS:
            raise ValueError(f"{o}.vehicle_id = {self.vehicle_id!r} is invalid: allowed 1, 2, 3")
        if not isinstance(self.limits, InputLimits):
            raise ValueError(f"{o}.limits = {self.limits!r} is invalid: expected InputLimits")
        if not isinstance(self.actuators, act.ActuatorParams):
            raise ValueError(f"{o}.actuators = {self.actuators!r} is invalid: expected ActuatorParams")
        check_range(o, "step", self.step, 0.0, 2e-3, high_open=False, unit="s")
        check_range(o, "spin_beta", self.spin_beta, 0.0, math.pi / 2, high_open=False, unit="rad")
        check_range(o, "spin_check_speed", self.spin_check_speed, 0.0, 50.0, low_open=False, unit="m/s")
        check_range(o, "max_yaw_rate", self.max_yaw_rate, 0.0, unit="rad/s")
        check_range(o, "max_speed", self.max_speed, 0.0, unit="m/s")
        if not isinstance(self.sensors, SensorParams):
            raise ValueError(f"{o}.sensors = {self.sensors!r} is invalid: expected SensorParams")
        for name in ("steer_tau", "fx_tau"):
            if getattr(self.actuators, name) < 2.0 * self.step:
                raise ValueError(
                    f"{o}.actuators.{name} = {getattr(self.actuators, name)!r} is invalid: must be >= 2 * step"
                )


class CommonRoadPlant(SensedPlant):
    """The commonroad ``mb`` model as a :class:`~lmpcc.sim.plant.Plant` (module docstring).

    Attributes:
        name: ``"commonroad_mb"``.
        params: :func:`commonroad_vehicle_params` of the car (what an MPC for it should use).
        config: the :class:`CommonRoadParams`.
        p: the package's parameter structure (steering-rate limit raised).
        steering_rate_limit: ``(original, applied)`` model steering-rate limit [rad/s].
    """

    name = "commonroad_mb"

    def __init__(self, params: CommonRoadParams | None = None):
        config = CommonRoadParams() if params is None else params
        if not isinstance(config, CommonRoadParams):
            raise ValueError(f"CommonRoadPlant: params = {params!r} is invalid: expected CommonRoadParams")
        from vehiclemodels.init_mb import init_mb
        from vehiclemodels.utils import tire_model
        from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb

        self._init_mb, self._f_mb, self._tyre = init_mb, vehicle_dynamics_mb, tire_model
        self.config = config
        self.p = commonroad_parameters(config.vehicle_id)
        original = float(self.p.steering.v_max)
        rate = config.limits.steer_rate_max
        applied = max(original, rate)
        if applied != original or float(-self.p.steering.v_min) < applied:
            self.p.steering.v_max = applied
            self.p.steering.v_min = -applied
            log.info(
                "commonroad vehicle %d: steering-rate limit raised from %.3g to %.3g rad/s (servo rate limit)",
                config.vehicle_id, original, applied,
            )
        self.steering_rate_limit = (original, applied)
        limits = config.limits
        if limits.steer_max > float(self.p.steering.max):
            limits = InputLimits(**{**limits.__dict__, "steer_max": float(self.p.steering.max)})
        self.params = commonroad_vehicle_params(config.vehicle_id, limits)
        self._mu = self.params.tyre.mu
        self.sensors = Sensors(config.sensors)
        self.reset()

    def __repr__(self) -> str:
        return f"CommonRoadPlant(vehicle_id={self.config.vehicle_id}, t={self._t:.3f})"

    @property
    def time(self) -> float:
        """Current simulated time [s]."""
        return self._t

    # ------------------------------------------------------------------------------------------------
    def _rhs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Derivative of the 31-state (29 model states, F_x,F, F_x,R) under the held command ``u``."""
        d_dot, f_dot, r_dot = act.actuator_rates(
            x[_I_DELTA], x[_FXF], x[_FXR], u[0], u[1], u[2], self.params, self._mu, self.config.actuators, NUMPY
        )
        accel = (x[_FXF] + x[_FXR]) / self.params.mass
        dx = self._f_mb([float(v) for v in x[:N_MB]], [float(d_dot), float(accel)], self.p)
        return np.array([*dx, float(f_dot), float(r_dot)])

    def reset(self, x0: PlantInitialState | None = None, seed: int | None = None) -> Measurement:
        """Start at ``x0`` (default straight at 20 m/s); ``fx_rear = None`` means 0 N (the model has no drag)."""
        init = PlantInitialState() if x0 is None else x0
        if not isinstance(init, PlantInitialState):
            raise ValueError(f"CommonRoadPlant.reset: x0 = {x0!r} is invalid: expected PlantInitialState")
        (d_lo, d_hi), (f_lo, f_hi), (r_lo, r_hi) = act.command_ranges(self.params, self._mu, self.config.actuators)
        speed = math.hypot(init.vx, init.vy)
        beta = math.atan2(init.vy, init.vx) if speed > 0 else 0.0
        delta = float(np.clip(init.delta, d_lo, d_hi))
        xm = self._init_mb([init.X, init.Y, delta, speed, init.psi, init.r, beta], self.p)
        fxr = 0.0 if init.fx_rear is None else float(np.clip(init.fx_rear, r_lo, r_hi))
        self._x = np.array([*xm, float(np.clip(init.fx_front, f_lo, f_hi)), fxr], dtype=float)
        self._u = np.array([delta, self._x[_FXF], fxr])
        self._t = 0.0
        self._failure: PlantFailure | None = None
        self._truth: PlantTruth | None = None
        self.sensors.reset(seed)
        return self.measure()

    def step(self, command: ActuatorCommand, dt: float) -> Measurement:
        """Hold ``command`` for ``dt`` [s] with RK4 sub-steps <= ``config.step``; PlantFailure on failure."""
        if self._failure is not None:
            raise self._failure
        u = np.array(check_command(command, "CommonRoadPlant.step"))
        h_total = check_dt(dt, "CommonRoadPlant.step")
        n = max(1, int(math.ceil(h_total / self.config.step - 1e-9)))
        h = h_total / n
        x = self._x
        for k in range(n):
            t_k = self._t + (k + 1) * h
            try:
                with np.errstate(all="raise"):
                    k1 = self._rhs(x, u)
                    k2 = self._rhs(x + 0.5 * h * k1, u)
                    k3 = self._rhs(x + 0.5 * h * k2, u)
                    k4 = self._rhs(x + h * k3, u)
                    x_new = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            except (ArithmeticError, ValueError, FloatingPointError) as exc:
                self._fail(t_k - h, x, f"model failure: {type(exc).__name__}: {exc}")
            # the model zeroes negative wheel speeds in the (copied) state it receives; keep that clamp
            x_new[_I_OMEGA] = np.maximum(x_new[_I_OMEGA], 0.0)
            self._check(x_new, t_k, x)
            x = x_new
        self._x = x
        self._u = u
        self._t += h_total
        self._truth = None
        return self.measure()

    # ------------------------------------------------------------------------------------------------
    def _fail(self, t: float, x: np.ndarray, reason: str) -> None:
        state = {n: float(v) for n, v in zip(MB_STATE_NAMES, x)}
        state["beta"] = math.atan2(state["vy"], state["vx"]) if math.isfinite(state["vx"]) else math.nan
        self._failure = PlantFailure(t, reason, state)
        self._t = t
        self._truth = None
        raise self._failure

    def _check(self, x: np.ndarray, t: float, x_prev: np.ndarray) -> None:
        c = self.config
        finite = np.array([bool(np.all(np.isfinite(x)))])
        wheel = np.array([float(np.max(np.abs(x[_I_OMEGA]))) * self.p.R_w]) if finite[0] else np.array([0.0])
        found = find_failure(
            np.array([x[_I_VX]]), np.array([x[_I_VY]]), np.array([x[_I_R]]), finite, wheel,
            spin_beta=c.spin_beta, spin_check_speed=c.spin_check_speed, max_yaw_rate=c.max_yaw_rate,
            max_speed=c.max_speed,
        )
        if found is not None:
            self._x = x_prev
            self._fail(t, x, found[1])

    def wheel_quantities(self, x: np.ndarray | None = None) -> dict[str, tuple[float, ...]]:
        """Per-wheel ``fz, kappa, alpha, gamma, fx, fy`` of the model at state ``x`` (default current).

        Wheels in the model's order (``LF, RF, LR, RR``). Our sign conventions: kappa > 0 when driving,
        alpha > 0 gives a positive (leftward) force; the forces are the model's combined-slip MF values
        in the wheel frames.
        """
        x = self._x if x is None else x
        p, tm = self.p, self._tyre
        delta, vx, vy, r = x[_I_DELTA], x[_I_VX], x[_I_VY], x[_I_R]
        roll, pitch = x[6], x[8]
        roll_f, z_f, roll_r, z_r, z_s = x[13], x[16], x[18], x[21], x[11]
        tf, tr = 0.5 * p.T_f, 0.5 * p.T_r
        # tyre loads from the vertical tyre deflections of the unsprung masses (left, right)
        fz = [
            (z_f + p.R_w * (math.cos(roll_f) - 1) - tf * math.sin(roll_f)) * p.K_zt,
            (z_f + p.R_w * (math.cos(roll_f) - 1) + tf * math.sin(roll_f)) * p.K_zt,
            (z_r + p.R_w * (math.cos(roll_r) - 1) - tr * math.sin(roll_r)) * p.K_zt,
            (z_r + p.R_w * (math.cos(roll_r) - 1) + tr * math.sin(roll_r)) * p.K_zt,
        ]
        # wheel-plane speeds (negative ones are zeroed by the model)
        lat_f = vy + p.a * r
        u_w = [
            max((vx + tf * r) * math.cos(delta) + lat_f * math.sin(delta), 0.0),
            max((vx - tf * r) * math.cos(delta) + lat_f * math.sin(delta), 0.0),
            max(vx + tr * r, 0.0),
            max(vx - tr * r, 0.0),
        ]
        omega = x[_I_OMEGA]
        if abs(vx) < 0.1:
            slip = [0.0] * 4
            alpha_m = [0.0] * 4
        else:
            slip = [1.0 - p.R_w * omega[i] / u_w[i] for i in range(4)]
            # lateral speed of the contact patch from the unsprung masses' roll rates
            lever_f = x[14] * (p.R_w - z_f)
            lever_r = x[19] * (p.R_w - z_r)
            alpha_m = [
                math.atan((lat_f - lever_f) / (vx + tf * r)) - delta,
                math.atan((lat_f - lever_f) / (vx - tf * r)) - delta,
                math.atan((vy - p.b * r - lever_r) / (vx + tr * r)),
                math.atan((vy - p.b * r - lever_r) / (vx - tr * r)),
            ]
        # suspension deflections -> camber (front/rear: left +, right -)
        base_f = (p.h_s - p.R_w + z_f - z_s) / math.cos(roll) - p.h_s + p.R_w
        base_r = (p.h_s - p.R_w + z_r - z_s) / math.cos(roll) - p.h_s + p.R_w
        z_susp = [
            base_f + p.a * pitch + 0.5 * (roll - roll_f) * p.T_f,
            base_f + p.a * pitch - 0.5 * (roll - roll_f) * p.T_f,
            base_r - p.b * pitch + 0.5 * (roll - roll_r) * p.T_r,
            base_r - p.b * pitch - 0.5 * (roll - roll_r) * p.T_r,
        ]
        gamma = []
        for i, z in enumerate(z_susp):
            d, e = (p.D_f, p.E_f) if i < 2 else (p.D_r, p.E_r)
            side = 1.0 if i % 2 == 0 else -1.0
            gamma.append(roll + side * (d * z + e * z * z))
        fx, fy = [], []
        for i in range(4):
            fx0 = tm.formula_longitudinal(slip[i], gamma[i], fz[i], p.tire)
            fy0, mu_y = tm.formula_lateral(alpha_m[i], gamma[i], fz[i], p.tire)
            fx.append(tm.formula_longitudinal_comb(slip[i], alpha_m[i], fx0, p.tire))
            fy.append(tm.formula_lateral_comb(slip[i], alpha_m[i], gamma[i], mu_y, fz[i], fy0, p.tire))
        return {
            "fz": tuple(fz),
            "kappa": tuple(-s for s in slip),
            "alpha": tuple(-a for a in alpha_m),
            "gamma": tuple(gamma),
            "fx": tuple(fx),
            "fy": tuple(fy),
        }

    def _evaluate_truth(self) -> PlantTruth:
        x, u = self._x, self._u
        p = self.p
        w = self.wheel_quantities(x)
        xd = self._rhs(x, u)
        vx, vy, r = x[_I_VX], x[_I_VY], x[_I_R]
        ax = xd[_I_VX] - r * vy
        ay = (p.m_s * (xd[10] + r * vx) + p.m_uf * (xd[15] + r * vx) + p.m_ur * (xd[20] + r * vx)) / p.m
        fx, fy = w["fx"], w["fy"]
        return PlantTruth(
            t=self._t,
            X=float(x[0]),
            Y=float(x[1]),
            psi=float(x[_I_PSI]),
            vx=float(vx),
            vy=float(vy),
            r=float(r),
            ax=float(ax),
            ay=float(ay),
            delta=float(x[_I_DELTA]),
            fx_front=float(fx[0] + fx[1]),
            fx_rear=float(fx[2] + fx[3]),
            fy_front=float(fy[0] + fy[1]),
            fy_rear=float(fy[2] + fy[3]),
            beta=float(math.atan2(vy, vx)),
            fz=tuple(float(v) for v in w["fz"]),
            kappa=tuple(float(v) for v in w["kappa"]),
            alpha=tuple(float(v) for v in w["alpha"]),
            fx_wheel=tuple(float(v) for v in fx),
            fy_wheel=tuple(float(v) for v in fy),
            omega=tuple(float(v) for v in x[_I_OMEGA]),
            command=tuple(float(v) for v in u),
            state=copy.deepcopy(x),
        )
