"""Where the nominal single-track model agrees with the plants, and where not (``lmpcc compare-models``).

The MPC predicts with the single-track model of eq. (1) (:class:`lmpcc.vehicle.single_track.SingleTrack`,
Fiala tyres). The plants add what it leaves out (double track, load transfer, Magic Formula tyres with
combined slip, wheel spin, actuator lags). This command drives both through the same manoeuvres at one
speed and tabulates the differences -- the structural mismatch the learned models must correct.

Manoeuvres (:mod:`lmpcc.scenarios.manoeuvres`):

1. **Steady-state circle at constant speed** (ISO 4138, constant-speed method). Lateral-acceleration
   levels 0.1 g, 0.2 g, ... are driven on the plant by a closed-loop driver: a PI yaw-rate controller on
   the steering (feed-forward: the nominal model's steady-state steering angle) and a PI speed controller
   on the rear drive force. Each level is held for ``hold_time`` and averaged over the last
   ``average_time`` seconds (noise-free truth). A level counts as reached when the averaged a_y is within
   ``ay_tolerance`` of the target, the yaw rate is steady and the steering is not saturated. The first
   level that is not reached (or a spin) brackets the plant's limit, which ``refine`` bisection steps
   narrow (each restarted from the last reached steady state).
   At every reached level the nominal model is compared with the plant in two ways:

   * **same input**: the nominal steady state at the plant's speed and steering angle
     (:func:`~lmpcc.vehicle.single_track.steady_state`): yaw rate, slip angles, axle lateral forces;
   * **same state**: the nominal tyre forces evaluated at the plant's own state, inputs and a_x -- exactly
     the mismatch target dF_y = F_y,plant - F_y,model the learned models are trained on.

   Slip angles of the plant are the single-track (axle) slip angles of its state, as in the data set.
2. **Step steer** (ISO 7401): the road-wheel angle ramps in ``step_ramp`` seconds to the value that gives
   the nominal model a steady ``step_ay`` at the test speed, with the speed held by the same PI
   controller. Both models receive the same commanded angle (the plant then applies its actuator lag).
   Yaw-rate metrics: steady value (mean of the last 0.5 s), peak, overshoot (peak / steady - 1), rise
   time (10 % -> 90 % of steady), response time (50 % steering -> 90 % yaw rate) and peak time (50 %
   steering -> peak; ``null`` when the overshoot is below 0.5 %, i.e. there is no distinct peak).

Outputs in ``out`` (``lmpcc compare-models --out``, default ``results/compare-models``), written atomically:

- ``compare_models.png``: per plant a row of panels: front and rear axle lateral force against slip
  angle (nominal Fiala curve at static load, nominal steady states, plant steady states), yaw rate against
  a_y (plant; nominal at the same steering angle), steering angle against a_y (understeer
  characteristic), step-steer yaw rate against time.
- ``summary.json`` with keys

  - ``command`` (``"compare-models"``), ``speed`` [m/s], ``speed_kmh``, ``mu`` (``null`` = each plant's
    nominal), ``tyre`` (nominal tyre form), ``settings`` (all :class:`CompareSettings` fields), ``figure``;
  - ``plants``: one entry per plant name with

    - ``vehicle``: the nominal parameters used (dict of :class:`VehicleParams`);
    - ``limit``: ``ay_max`` (highest reached plant a_y [m/s^2]), ``ay_max_g``, ``ay_failed`` (lowest level
      not reached, ``null`` if all were), ``reason`` (why that level failed), ``ay_nominal_max`` (largest
      a_y with a nominal steady state at this speed);
    - ``steady_state``: list over reached levels, each with ``ay_target``, ``ay`` (plant), ``ay_g``, ``vx``,
      ``delta``, ``r``, ``beta``, ``r_nominal``, ``r_diff_pct``, ``ay_nominal``, ``alpha_front``,
      ``alpha_front_nominal``, ``alpha_rear``, ``alpha_rear_nominal`` [rad], ``delta_nominal_for_ay`` (the
      nominal steering for the plant's a_y), and per axle ``a`` in (front, rear): ``fy_a`` (plant [N]),
      ``fy_a_nominal`` (same input), ``fy_a_diff`` (nominal - plant [N]), ``fy_a_diff_pct``,
      ``fy_a_model`` (nominal tyre at the plant's state), ``fy_a_model_diff``, ``fy_a_model_diff_pct``;
    - ``attempts``: every level tried (``ay_target``, ``reached``, ``reason``);
    - ``step_steer``: ``amplitude`` [rad], ``nominal`` and ``plant`` metric dicts (``r_steady``,
      ``r_peak`` [rad/s], ``overshoot_pct``, ``rise_time``, ``response_time``, ``peak_time`` [s],
      ``ay_steady`` [m/s^2]), ``diff_pct`` ((nominal - plant) / |plant| in %, per metric except the
      overshoot), ``overshoot_diff_pp`` (nominal - plant overshoot in percentage points), ``failure``
      (``null`` or the plant failure message);
    - ``agreement``: ``linear_ay_max`` [m/s^2] (levels up to ``linear_ay_g`` mu g), the largest
      |difference| in % over those levels of ``r`` (same input), ``fy_front``/``fy_rear`` (same input) and
      ``fy_front_model``/``fy_rear_model`` (same state) under ``max_abs_pct_linear``, and
      ``first_divergence_ay`` (lowest reached a_y where the same-state force or the same-input yaw rate
      differ by more than the thresholds, ``null`` if none), ``thresholds_pct``, and over all reached levels
      ``max_abs_pct_all`` (same-state force, per axle) with the a_y where it occurs (``max_abs_pct_all_at_ay``);
    - ``wall_time`` [s].
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc import config
from lmpcc.config import check_range
from lmpcc.io import write_json
from lmpcc.scenarios.manoeuvres import ConstantSpeedCircle, SteadyStateTarget, StepSteer
from lmpcc.vehicle import tyres
from lmpcc.vehicle.params import GRAVITY, VehicleParams
from lmpcc.vehicle.single_track import SingleTrack, steady_state, steady_state_for_lateral_acceleration

__all__ = ["DEFAULT_OUT", "FIGURE_NAME", "PLANTS", "CompareSettings", "compare_models", "format_report",
           "step_response_metrics"]

PLANTS: tuple[str, ...] = ("highfidelity", "commonroad")
"""Plant names accepted by ``--plant`` (``all`` runs every one)."""

DEFAULT_OUT = Path("results/compare-models")
FIGURE_NAME = "compare_models.png"


@dataclass(frozen=True)
class CompareSettings:
    """Resolution and thresholds of the comparison (SI units).

    Attributes:
        speed: test speed [m/s].
        mu: road friction for plant and model; ``None`` = the plant's nominal value.
        tyre: nominal tyre form, ``"smooth"`` (the optimiser's) or ``"exact"``.
        ay_step_g: spacing of the steady-state levels [g].
        ay_levels: explicit levels [m/s^2] instead of the ladder (e.g. for a quick run).
        max_ay_g: the ladder goes up to max_ay_g * mu * g (the closed loop finds the real limit below).
        hold_time: time per level [s] (the first level, started from straight driving, gets 1.5x).
        average_time: averaging window at the end of each level [s].
        refine: bisection steps between the last reached and the first failed level.
        control_dt: sampling time of the driver [s].
        ay_tolerance: a level is reached when |a_y - target| <= max(ay_tolerance * target, 0.05 m/s^2).
        step_ay: steady a_y of the nominal model the step-steer angle is sized for [m/s^2].
        step_ramp: steering ramp time [s].
        step_duration: step-steer length [s].
        linear_ay_g: levels up to linear_ay_g * mu * g form the "linear range" [g].
        r_threshold_pct, fy_threshold_pct: divergence thresholds on the same-input yaw rate and the
            same-state force difference [%].
    """

    speed: float
    mu: float | None = None
    tyre: str = "smooth"
    ay_step_g: float = 0.1
    ay_levels: tuple[float, ...] | None = None
    max_ay_g: float = 1.0
    hold_time: float = 3.0
    average_time: float = 0.5
    refine: int = 3
    control_dt: float = 0.01
    ay_tolerance: float = 0.03
    step_ay: float = 4.0
    step_ramp: float = 0.1
    step_duration: float = 3.0
    linear_ay_g: float = 0.4
    r_threshold_pct: float = 5.0
    fy_threshold_pct: float = 10.0

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "speed", self.speed, 3.0, 60.0, high_open=False, unit="m/s")
        if self.mu is not None:
            check_range(o, "mu", self.mu, 0.1, 1.5, high_open=False)
        if self.tyre not in ("smooth", "exact"):
            raise ValueError(f"{o}.tyre = {self.tyre!r} is invalid: allowed 'smooth', 'exact'")
        check_range(o, "ay_step_g", self.ay_step_g, 0.0, 1.0, high_open=False, unit="g")
        if self.ay_levels is not None:
            ConstantSpeedCircle(self.speed, tuple(self.ay_levels))  # validates the list
        check_range(o, "max_ay_g", self.max_ay_g, 0.0, 1.5, high_open=False, unit="g")
        check_range(o, "hold_time", self.hold_time, 0.5, 60.0, high_open=False, unit="s")
        check_range(o, "average_time", self.average_time, 0.0, self.hold_time, high_open=False, unit="s")
        if isinstance(self.refine, bool) or not isinstance(self.refine, int) or not 0 <= self.refine <= 8:
            raise ValueError(f"{o}.refine = {self.refine!r} is invalid: expected an integer in [0, 8]")
        check_range(o, "control_dt", self.control_dt, 0.0, 0.1, high_open=False, unit="s")
        check_range(o, "ay_tolerance", self.ay_tolerance, 0.0, 0.5, unit="-")
        check_range(o, "step_ay", self.step_ay, 0.0, 15.0, unit="m/s^2")
        check_range(o, "step_ramp", self.step_ramp, 0.0, 2.0, unit="s")
        check_range(o, "step_duration", self.step_duration, 1.0, 60.0, high_open=False, unit="s")
        check_range(o, "linear_ay_g", self.linear_ay_g, 0.0, 1.5, unit="g")
        check_range(o, "r_threshold_pct", self.r_threshold_pct, 0.0, unit="%")
        check_range(o, "fy_threshold_pct", self.fy_threshold_pct, 0.0, unit="%")


# ----------------------------------------------------------------------------------------------------
# plants
def _make_plant(name: str, mu: float | None) -> Any:
    """A noise-free plant ``name`` on friction ``mu`` (``None``: nominal); ``plant.params`` is its nominal car."""
    from lmpcc.sim.factory import make_plant

    if name == "highfidelity":
        vehicle = VehicleParams()
        if mu is not None:
            # Model and plant share the road friction: the comparison is about structure, not a wrong mu.
            vehicle = config.replace(vehicle, tyre=config.replace(vehicle.tyre, mu=float(mu)))
        return make_plant("double_track", noise=False, vehicle=vehicle, mu=mu)
    if name == "commonroad":
        if mu is not None:
            raise ValueError(
                f"mu = {mu!r} is invalid for plant 'commonroad': its tyre data fix the friction; "
                "omit --mu or use --plant highfidelity"
            )
        return make_plant("commonroad_mb", noise=False)
    raise ValueError(f"plant = {name!r} is invalid: allowed {', '.join(PLANTS)} or all")


class _Driver:
    """PI yaw-rate steering with model feed-forward, and PI speed control on the rear drive force."""

    def __init__(self, params: VehicleParams, speed: float, dt: float):
        self.p = params
        self.speed = speed
        self.dt = dt
        g_r = speed / (params.L * (1.0 + params.understeer_gradient * speed**2 / params.L))
        # Integral action dominates: delta converges with rate ki * dr/ddelta ~ 2.5 1/s at any speed.
        self.ki_r = 2.5 / g_r
        self.kp_r = 0.1 / g_r
        self.kp_v = 0.8 * params.mass
        self.ki_v = 0.4 * params.mass
        self.i_r = 0.0
        self.i_v = 0.0
        self.delta_ff = 0.0
        self.r_target = 0.0
        self.saturated = False

    def resistance(self, vx: float) -> float:
        p = self.p
        return 0.5 * p.air_density * p.drag_area * vx * vx + p.rolling_resistance * p.mass * GRAVITY

    def command(self, truth: Any, delta_programme: float | None = None) -> tuple[float, float, float]:
        lim = self.p.limits
        if delta_programme is None:
            e_r = self.r_target - truth.r
            raw = self.delta_ff + self.kp_r * e_r + self.ki_r * self.i_r
            delta = float(np.clip(raw, -lim.steer_max, lim.steer_max))
            self.saturated = abs(raw) >= lim.steer_max
            if not self.saturated:  # anti-windup
                self.i_r += e_r * self.dt
        else:
            delta = float(delta_programme)
        e_v = self.speed - truth.vx
        fy_drag = abs(truth.fy_front * math.sin(truth.delta))
        fx = self.resistance(truth.vx) + fy_drag + self.kp_v * e_v + self.ki_v * self.i_v
        fx_max = lim.fx_rear_drive_max
        if -self.p.mass * GRAVITY < fx < fx_max:
            self.i_v += e_v * self.dt
        return delta, 0.0, float(np.clip(fx, -0.5 * self.p.mass * GRAVITY, fx_max))


# ----------------------------------------------------------------------------------------------------
# steady state
def _nominal_delta(params: VehicleParams, tyre: str, speed: float, ay: float) -> float | None:
    try:
        return steady_state_for_lateral_acceleration(params, speed, ay, tyre=tyre).delta
    except ValueError:
        return None


def _nominal_limit(params: VehicleParams, tyre: str, speed: float) -> float:
    """Largest a_y [m/s^2] with a nominal steady state at ``speed`` (bisection, 1e-3 m/s^2)."""
    lo, hi = 0.0, 1.6 * params.tyre.mu * GRAVITY
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        if _nominal_delta(params, tyre, speed, mid) is None:
            hi = mid
        else:
            lo = mid
    return lo


def _hold_level(plant: Any, driver: _Driver, target: SteadyStateTarget, hold: float,
                s: CompareSettings) -> dict[str, Any]:
    """Drive one level; return the averaged truth over the window, or the reason it was not reached."""
    from lmpcc.sim.plant import ActuatorCommand, PlantFailure

    ff = _nominal_delta(driver.p, s.tyre, target.speed, target.ay)
    if ff is not None:
        # Keep the learned integral part: only the feed-forward changes between levels.
        driver.delta_ff = ff
    driver.r_target = target.yaw_rate
    n = int(round(hold / s.control_dt))
    n_avg = max(1, int(round(s.average_time / s.control_dt)))
    rows: list[Any] = []
    sat = 0
    try:
        for k in range(n):
            truth = plant.true_state()
            cmd = driver.command(truth)
            plant.step(ActuatorCommand(*cmd), s.control_dt)
            if k >= n - n_avg:
                rows.append(plant.true_state())
                sat += driver.saturated
    except PlantFailure as exc:
        return {"reached": False, "reason": f"plant failure: {exc.reason}"}
    ay = np.array([t.ay for t in rows])
    r = np.array([t.r for t in rows])
    tol = max(s.ay_tolerance * target.ay, 0.05)
    if sat:
        return {"reached": False, "reason": "steering saturated (front axle at its limit)", "ay": float(ay.mean())}
    if abs(ay.mean() - target.ay) > tol:
        return {"reached": False, "reason": f"a_y = {ay.mean():.3f} m/s^2 not within {tol:.3f} of target",
                "ay": float(ay.mean())}
    if np.ptp(r) > max(0.05 * abs(target.yaw_rate), 0.005):
        return {"reached": False, "reason": "yaw rate not steady", "ay": float(ay.mean())}
    return {"reached": True, "reason": "", "rows": rows}


def _plant_point(rows: Sequence[Any], model: SingleTrack, params: VehicleParams, tyre: str,
                 ay_target: float) -> dict[str, Any]:
    """Averages of the plant's steady state and the nominal comparisons (see the module docstring)."""
    x = np.array([[t.X, t.Y, t.psi, t.vx, t.vy, t.r] for t in rows])
    u = np.array([[t.delta, t.fx_front, t.fx_rear] for t in rows])
    ax = np.array([t.ax for t in rows])
    a_f, a_r = model.slip_angles(x, u[:, 0])
    # The same-state forces are the learning targets: evaluated per sample with the measured a_x.
    f_model = model.axle_forces(x, u, ax=ax)
    m = lambda v: float(np.mean(v))
    pt: dict[str, Any] = {
        "ay_target": float(ay_target),
        "ay": m([t.ay for t in rows]),
        "vx": m(x[:, 3]),
        "vy": m(x[:, 4]),
        "delta": m(u[:, 0]),
        "r": m(x[:, 5]),
        "beta": m(np.arctan2(x[:, 4], x[:, 3])),
        "alpha_front": m(a_f),
        "alpha_rear": m(a_r),
        "fy_front": m([t.fy_front for t in rows]),
        "fy_rear": m([t.fy_rear for t in rows]),
        "fy_front_model": m(f_model.fy_front),
        "fy_rear_model": m(f_model.fy_rear),
    }
    pt["ay_g"] = pt["ay"] / GRAVITY
    try:
        nom = steady_state(params, pt["vx"], pt["delta"], tyre=tyre)
        pt.update(r_nominal=nom.r, ay_nominal=nom.ay, alpha_front_nominal=nom.alpha_front,
                  alpha_rear_nominal=nom.alpha_rear, fy_front_nominal=nom.fy_front, fy_rear_nominal=nom.fy_rear)
    except ValueError:
        # Beyond the nominal model's grip at this steering angle: no same-input comparison.
        pt.update(r_nominal=math.nan, ay_nominal=math.nan, alpha_front_nominal=math.nan,
                  alpha_rear_nominal=math.nan, fy_front_nominal=math.nan, fy_rear_nominal=math.nan)
    d_ay = _nominal_delta(params, tyre, pt["vx"], pt["ay"])
    pt["delta_nominal_for_ay"] = math.nan if d_ay is None else d_ay
    pt["r_diff_pct"] = _pct(pt["r_nominal"], pt["r"])
    for a in ("front", "rear"):
        plant_f = pt[f"fy_{a}"]
        pt[f"fy_{a}_diff"] = pt[f"fy_{a}_nominal"] - plant_f
        pt[f"fy_{a}_diff_pct"] = _pct(pt[f"fy_{a}_nominal"], plant_f)
        pt[f"fy_{a}_model_diff"] = pt[f"fy_{a}_model"] - plant_f
        pt[f"fy_{a}_model_diff_pct"] = _pct(pt[f"fy_{a}_model"], plant_f)
    return pt


def _pct(nominal: float, plant: float) -> float:
    if not (math.isfinite(nominal) and math.isfinite(plant)) or abs(plant) < 1e-12:
        return math.nan
    return 100.0 * (nominal - plant) / abs(plant)


def _steady_sweep(plant: Any, params: VehicleParams, s: CompareSettings, mu: float,
                  progress: Callable[[Any], Any]) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]]:
    """Drive the ladder on the plant; return (reached points, attempts, limit info)."""
    from lmpcc.sim.plant import PlantInitialState

    model = SingleTrack(params, tyre=s.tyre)
    if s.ay_levels is not None:
        ladder = ConstantSpeedCircle(s.speed, tuple(s.ay_levels), s.hold_time, s.average_time)
    else:
        ladder = ConstantSpeedCircle.up_to_limit(s.speed, mu, step_g=s.ay_step_g, max_fraction=s.max_ay_g,
                                                 hold_time=s.hold_time, average_time=s.average_time)
    points: list[dict[str, Any]] = []
    attempts: list[dict[str, Any]] = []
    plant.reset(PlantInitialState(vx=s.speed))
    driver = _Driver(params, s.speed, s.control_dt)
    failed: dict[str, Any] | None = None
    first = True
    for target in progress(ladder.targets()):
        res = _hold_level(plant, driver, target, s.hold_time * (1.5 if first else 1.0), s)
        first = False
        attempts.append({"ay_target": target.ay, "reached": res["reached"], "reason": res["reason"]})
        if not res["reached"]:
            failed = {"ay_target": target.ay, "reason": res["reason"]}
            break
        points.append(_plant_point(res["rows"], model, params, s.tyre, target.ay))
        last_rows = res["rows"]
        last_integral = driver.i_r
    if failed is not None and points and s.refine > 0:
        lo, hi = points[-1]["ay_target"], failed["ay_target"]
        for _ in range(s.refine):
            mid = 0.5 * (lo + hi)
            t_end = last_rows[-1]
            plant.reset(PlantInitialState(vx=t_end.vx, vy=t_end.vy, r=t_end.r, delta=t_end.delta,
                                          fx_rear=t_end.fx_rear))
            driver = _Driver(params, s.speed, s.control_dt)
            driver.i_r = last_integral
            driver.delta_ff = float(points[-1]["delta"]) - driver.ki_r * last_integral
            target = SteadyStateTarget(s.speed, mid)
            res = _hold_level(plant, driver, target, s.hold_time, s)
            attempts.append({"ay_target": mid, "reached": res["reached"], "reason": res["reason"]})
            if res["reached"]:
                points.append(_plant_point(res["rows"], model, params, s.tyre, mid))
                last_rows, last_integral = res["rows"], driver.i_r
                lo = mid
            else:
                failed = {"ay_target": mid, "reason": res["reason"]}
                hi = mid
    ay_max = max((p["ay"] for p in points), default=math.nan)
    limit = {
        "ay_max": ay_max,
        "ay_max_g": ay_max / GRAVITY,
        "ay_failed": None if failed is None else failed["ay_target"],
        "reason": "" if failed is None else failed["reason"],
        "ay_nominal_max": _nominal_limit(params, s.tyre, s.speed),
    }
    return points, attempts, limit


# ----------------------------------------------------------------------------------------------------
# step steer
def step_response_metrics(t: np.ndarray, r: np.ndarray, ay: np.ndarray, manoeuvre: StepSteer) -> dict[str, float]:
    """Yaw-rate response metrics of a step steer (module docstring) from samples t [s], r [rad/s], a_y.

    The steady values are the means over the last 0.5 s; crossings are interpolated linearly.
    """
    tail = t >= t[-1] - 0.5
    r_ss = float(np.mean(r[tail]))
    k_peak = int(np.argmax(np.abs(r)))
    r_peak = float(r[k_peak])

    def crossing(level: float) -> float:
        idx = np.nonzero((np.abs(r) >= abs(level)) & (t >= manoeuvre.t_step))[0]
        if idx.size == 0:
            return math.nan
        k = int(idx[0])
        if k == 0:
            return float(t[0])
        # Linear interpolation between the samples that bracket the crossing.
        r0, r1 = abs(r[k - 1]), abs(r[k])
        return float(t[k - 1] + (abs(level) - r0) / (r1 - r0) * (t[k] - t[k - 1])) if r1 != r0 else float(t[k])

    t10, t90 = crossing(0.1 * r_ss), crossing(0.9 * r_ss)
    overshoot = 100.0 * (abs(r_peak) / abs(r_ss) - 1.0) if r_ss != 0 else math.nan
    # A monotone response has no distinct peak: its "peak" is wherever noise puts the maximum.
    has_peak = math.isfinite(overshoot) and overshoot >= 0.5
    return {
        "r_steady": r_ss,
        "r_peak": r_peak,
        "overshoot_pct": overshoot,
        "rise_time": t90 - t10,
        "response_time": t90 - manoeuvre.t_half,
        "peak_time": float(t[k_peak]) - manoeuvre.t_half if has_peak else math.nan,
        "ay_steady": float(np.mean(ay[tail])),
    }


def _step_nominal(params: VehicleParams, tyre: str, manoeuvre: StepSteer, dt: float) -> dict[str, np.ndarray]:
    model = SingleTrack(params, tyre=tyre)
    driver = _Driver(params, manoeuvre.speed, dt)
    x = np.array([0.0, 0.0, 0.0, manoeuvre.speed, 0.0, 0.0])
    t = manoeuvre.times(dt)
    out = {k: np.zeros(t.size) for k in ("r", "ay", "delta", "vx")}
    ax = 0.0
    for k, tk in enumerate(t):
        u = np.array([manoeuvre.steer(tk), 0.0, 0.0])
        f = model.axle_forces(x, u, ax=ax)
        truth = _Row(vx=x[3], r=x[5], fy_front=float(f.fy_front), delta=u[0])
        u[:] = driver.command(truth, delta_programme=u[0])
        ay = float(model.lateral_acceleration(x, u, ax=ax))
        out["r"][k], out["ay"][k], out["delta"][k], out["vx"][k] = x[5], ay, u[0], x[3]
        ax_new = float(model.longitudinal_acceleration(x, u, ax=ax))
        x = np.asarray(model.step(x, u, None, dt, substeps=2, ax=ax), dtype=float)
        ax = ax_new
    out["t"] = t
    return out


@dataclass
class _Row:
    vx: float
    r: float
    fy_front: float
    delta: float


def _step_plant(plant: Any, params: VehicleParams, manoeuvre: StepSteer, dt: float) -> tuple[dict[str, np.ndarray], str | None]:
    from lmpcc.sim.plant import ActuatorCommand, PlantFailure, PlantInitialState

    plant.reset(PlantInitialState(vx=manoeuvre.speed))
    driver = _Driver(params, manoeuvre.speed, dt)
    t = manoeuvre.times(dt)
    out = {k: np.full(t.size, np.nan) for k in ("r", "ay", "delta", "vx")}
    failure = None
    try:
        for k, tk in enumerate(t):
            truth = plant.true_state()
            out["r"][k], out["ay"][k], out["delta"][k], out["vx"][k] = truth.r, truth.ay, truth.delta, truth.vx
            if k == t.size - 1:
                break
            cmd = driver.command(truth, delta_programme=manoeuvre.steer(tk))
            plant.step(ActuatorCommand(*cmd), dt)
    except PlantFailure as exc:
        failure = str(exc)
    out["t"] = t
    return out, failure


# ----------------------------------------------------------------------------------------------------
# one plant
def _agreement(points: list[dict[str, Any]], s: CompareSettings, mu: float) -> dict[str, Any]:
    lin = [p for p in points if p["ay_target"] <= s.linear_ay_g * mu * GRAVITY + 1e-9]
    keys = {"r": "r_diff_pct", "fy_front": "fy_front_diff_pct", "fy_rear": "fy_rear_diff_pct",
            "fy_front_model": "fy_front_model_diff_pct", "fy_rear_model": "fy_rear_model_diff_pct"}

    def worst(key: str) -> float:
        vals = [abs(p[key]) for p in lin if math.isfinite(p[key])]
        return max(vals) if vals else math.nan

    first = None
    for p in points:
        bad_f = max(abs(p["fy_front_model_diff_pct"]), abs(p["fy_rear_model_diff_pct"])) > s.fy_threshold_pct
        bad_r = (not math.isfinite(p["r_diff_pct"])) or abs(p["r_diff_pct"]) > s.r_threshold_pct
        if bad_f or bad_r:
            first = p["ay"]
            break
    worst_all = {"fy_front_model": math.nan, "fy_rear_model": math.nan}
    worst_at = {"fy_front_model": None, "fy_rear_model": None}
    for p in points:
        for k in worst_all:
            v = p[f"{k}_diff_pct"]
            if math.isfinite(v) and not abs(v) <= abs(worst_all[k]):
                worst_all[k], worst_at[k] = v, p["ay"]
    return {
        "max_abs_pct_all": {k: abs(v) for k, v in worst_all.items()},
        "max_abs_pct_all_at_ay": worst_at,
        "linear_ay_max": s.linear_ay_g * mu * GRAVITY,
        "max_abs_pct_linear": {k: worst(v) for k, v in keys.items()},
        "first_divergence_ay": first,
        "thresholds_pct": {"r": s.r_threshold_pct, "fy_model": s.fy_threshold_pct},
    }


def _compare_plant(name: str, s: CompareSettings, progress_enabled: bool) -> dict[str, Any]:
    from tqdm import tqdm

    t0 = time.perf_counter()
    plant = _make_plant(name, s.mu)
    params: VehicleParams = plant.params
    mu = float(params.tyre.mu)

    def progress(items: Sequence[Any]) -> Any:
        return tqdm(items, desc=f"{name}: steady state", unit="level", disable=not progress_enabled, leave=False)

    points, attempts, limit = _steady_sweep(plant, params, s, mu, progress)
    amp = _nominal_delta(params, s.tyre, s.speed, min(s.step_ay, 0.9 * limit["ay_nominal_max"]))
    if amp is None:
        raise ValueError(f"step_ay = {s.step_ay!r} m/s^2 has no nominal steady state at {s.speed:g} m/s")
    step = StepSteer(s.speed, amp, t_step=0.5, ramp_time=s.step_ramp, duration=s.step_duration)
    nom = _step_nominal(params, s.tyre, step, s.control_dt)
    pl, failure = _step_plant(plant, params, step, s.control_dt)
    m_nom = step_response_metrics(nom["t"], nom["r"], nom["ay"], step)
    ok = np.isfinite(pl["r"])
    m_pl = step_response_metrics(pl["t"][ok], pl["r"][ok], pl["ay"][ok], step) if failure is None else \
        {k: math.nan for k in m_nom}
    return {
        "vehicle": config.to_dict(params),
        "mu": mu,
        "limit": limit,
        "steady_state": points,
        "attempts": attempts,
        "step_steer": {
            "amplitude": amp,
            "nominal": m_nom,
            "plant": m_pl,
            "diff_pct": {k: _pct(m_nom[k], m_pl[k]) for k in m_nom if k != "overshoot_pct"},
            "overshoot_diff_pp": m_nom["overshoot_pct"] - m_pl["overshoot_pct"],
            "failure": failure,
        },
        "agreement": _agreement(points, s, mu),
        "wall_time": time.perf_counter() - t0,
        "_traces": {"nominal": nom, "plant": pl},
        "_params": params,
    }


# ----------------------------------------------------------------------------------------------------
# report
def _f(v: float | None, fmt: str) -> str:
    if v is not None and math.isfinite(v):
        return format(v, fmt)
    width = re.match(r"[+\- ]?(\d*)", fmt).group(1)
    return "n/a".rjust(int(width) if width else 0)


def format_report(summary: dict[str, Any]) -> str:
    """The human-readable tables of a :func:`compare_models` summary."""
    lines: list[str] = []
    deg = 180.0 / math.pi
    lines.append(f"compare-models at {summary['speed_kmh']:.1f} km/h ({summary['speed']:.2f} m/s), "
                 f"nominal tyre: {summary['tyre']}")
    for name, res in summary["plants"].items():
        lim = res["limit"]
        lines.append("")
        lines.append(f"== plant: {name} (mu = {res['mu']:g}) ==")
        failed = "" if lim["ay_failed"] is None else \
            f"; {lim['ay_failed']:.2f} m/s^2 not reached: {lim['reason']}"
        lines.append(f"limit: plant a_y max {_f(lim['ay_max'], '.2f')} m/s^2 ({_f(lim['ay_max_g'], '.2f')} g){failed}; "
                     f"nominal model a_y max {lim['ay_nominal_max']:.2f} m/s^2")
        lines.append("")
        lines.append("steady state, same speed and steering angle (nominal vs plant):")
        hdr = (f"{'ay[g]':>6} {'ay_pl':>6} {'ay_nom':>6} {'delta':>6} | {'r_pl':>6} {'r_nom':>6} {'dr%':>6} | "
               f"{'aF_pl':>6} {'aF_nom':>6} {'aR_pl':>6} {'aR_nom':>6} | {'dNom/ay':>7}")
        lines.append(hdr)
        lines.append(f"{'':>6} {'m/s2':>6} {'m/s2':>6} {'deg':>6} | {'deg/s':>6} {'deg/s':>6} {'':>6} | "
                     f"{'deg':>6} {'deg':>6} {'deg':>6} {'deg':>6} | {'deg':>7}")
        for p in res["steady_state"]:
            lines.append(
                f"{p['ay_g']:6.2f} {p['ay']:6.2f} {_f(p['ay_nominal'], '6.2f')} {p['delta'] * deg:6.2f} | "
                f"{p['r'] * deg:6.2f} {_f(p['r_nominal'] * deg, '6.2f')} {_f(p['r_diff_pct'], '+6.1f')} | "
                f"{p['alpha_front'] * deg:6.2f} {_f(p['alpha_front_nominal'] * deg, '6.2f')} "
                f"{p['alpha_rear'] * deg:6.2f} {_f(p['alpha_rear_nominal'] * deg, '6.2f')} | "
                f"{_f(p['delta_nominal_for_ay'] * deg, '7.2f')}"
            )
        lines.append("(dNom/ay: steering the nominal model needs for the plant's a_y)")
        lines.append("")
        lines.append("axle lateral forces [N]: nominal at the same input, and nominal tyre at the plant's state:")
        lines.append(f"{'ay[g]':>6} {'axle':>5} {'plant':>8} | {'nominal':>8} {'diff':>7} {'%':>6} | "
                     f"{'at state':>8} {'diff':>7} {'%':>6}")
        for p in res["steady_state"]:
            for a in ("front", "rear"):
                lines.append(
                    f"{p['ay_g']:6.2f} {a:>5} {p[f'fy_{a}']:8.0f} | {_f(p[f'fy_{a}_nominal'], '8.0f')} "
                    f"{_f(p[f'fy_{a}_diff'], '+7.0f')} {_f(p[f'fy_{a}_diff_pct'], '+6.1f')} | "
                    f"{p[f'fy_{a}_model']:8.0f} {p[f'fy_{a}_model_diff']:+7.0f} {_f(p[f'fy_{a}_model_diff_pct'], '+6.1f')}"
                )
        st = res["step_steer"]
        lines.append("")
        lines.append(f"step steer: delta = {st['amplitude'] * deg:.2f} deg (nominal steady a_y "
                     f"{st['nominal']['ay_steady']:.2f} m/s^2)" + (f"; plant failed: {st['failure']}" if st["failure"] else ""))
        lines.append(f"{'metric':>16} {'nominal':>9} {'plant':>9} {'diff%':>7}")
        rows = (("r steady [deg/s]", "r_steady", deg), ("r peak [deg/s]", "r_peak", deg),
                ("overshoot [%]", "overshoot_pct", 1.0), ("rise 10-90 [s]", "rise_time", 1.0),
                ("response [s]", "response_time", 1.0), ("peak time [s]", "peak_time", 1.0),
                ("ay steady [m/s2]", "ay_steady", 1.0))
        for label, key, sc in rows:
            diff = f"{_f(st['overshoot_diff_pp'], '+5.1f')}pp" if key == "overshoot_pct" else \
                _f(st["diff_pct"][key], "+7.1f")
            lines.append(f"{label:>16} {_f(st['nominal'][key] * sc, '9.3f')} {_f(st['plant'][key] * sc, '9.3f')} "
                         f"{diff:>7}")
        ag = res["agreement"]
        w = ag["max_abs_pct_linear"]
        lines.append("")
        lines.append(
            f"agreement up to {ag['linear_ay_max']:.2f} m/s^2: max |diff| yaw rate {_f(w['r'], '.1f')} %, "
            f"F_yF {_f(w['fy_front'], '.1f')} % / {_f(w['fy_front_model'], '.1f')} % (same input / same state), "
            f"F_yR {_f(w['fy_rear'], '.1f')} % / {_f(w['fy_rear_model'], '.1f')} %"
        )
        wa, wat = ag["max_abs_pct_all"], ag["max_abs_pct_all_at_ay"]
        lines.append(
            f"largest same-state force difference: F_yF {_f(wa['fy_front_model'], '.1f')} % at a_y = "
            f"{_f(wat['fy_front_model'] or math.nan, '.2f')}, F_yR {_f(wa['fy_rear_model'], '.1f')} % at a_y = "
            f"{_f(wat['fy_rear_model'] or math.nan, '.2f')} m/s^2"
        )
        fd = ag["first_divergence_ay"]
        lines.append(
            "diverges (same-state force > {fy:g} % or yaw rate > {r:g} %) from a_y = {a} m/s^2".format(
                fy=ag["thresholds_pct"]["fy_model"], r=ag["thresholds_pct"]["r"],
                a="(never, up to the limit)" if fd is None else f"{fd:.2f}")
        )
    return "\n".join(lines)


def _figure(results: dict[str, Any], s: CompareSettings, path: Path) -> Path:
    from lmpcc.plotting import new_figure, plot_force_vs_slip, save_figure

    names = list(results)
    fig, axes = new_figure(len(names), 5, width=3.6, height=3.2)
    axes = np.atleast_2d(axes)
    deg = 180.0 / math.pi
    for row, name in zip(axes, names):
        res = results[name]
        params: VehicleParams = res["_params"]
        pts = res["steady_state"]
        a_grid = np.linspace(0.0, math.radians(14.0), 200)
        for k, (axle, fz, ca_) in enumerate((("front", params.static_load_front, params.tyre.c_alpha_front),
                                             ("rear", params.static_load_rear, params.tyre.c_alpha_rear))):
            ax = row[k]
            form = tyres.fiala_smooth if s.tyre == "smooth" else tyres.fiala
            fy = form(a_grid, fz, 0.0, ca_, params.tyre.mu, params.tyre.fx_derating)
            plot_force_vs_slip(ax, a_grid, fy, label=f"nominal Fiala ({s.tyre}), static load", color="tab:blue")
            if pts:
                plot_force_vs_slip(ax, [p[f"alpha_{axle}"] for p in pts], [p[f"fy_{axle}"] for p in pts],
                                   curve=False, label=f"{name} steady state", color="tab:red")
                plot_force_vs_slip(ax, [p[f"alpha_{axle}_nominal"] for p in pts],
                                   [p[f"fy_{axle}_nominal"] for p in pts], curve=False, marker="x",
                                   label="nominal, same input", color="tab:blue")
            ax.set_title(f"{name}: {axle} axle")
            ax.legend(fontsize=6)
        ax = row[2]
        if pts:
            ay = np.array([p["ay"] for p in pts])
            ax.plot(ay, [p["r"] * deg for p in pts], "o-", color="tab:red", label=f"{name}")
            ax.plot(ay, [p["r_nominal"] * deg for p in pts], "x--", color="tab:blue", label="nominal, same steering")
        ax.set_xlabel("a_y [m/s^2]")
        ax.set_ylabel("yaw rate [deg/s]")
        ax.set_title("yaw rate vs a_y")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6)
        ax = row[3]
        if pts:
            ax.plot(ay, [p["delta"] * deg for p in pts], "o-", color="tab:red", label=name)
            ax.plot(ay, [p["delta_nominal_for_ay"] * deg for p in pts], "x--", color="tab:blue", label="nominal")
        ax.set_xlabel("a_y [m/s^2]")
        ax.set_ylabel("road-wheel angle [deg]")
        ax.set_title("steering vs a_y")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6)
        ax = row[4]
        tr = res["_traces"]
        ax.plot(tr["nominal"]["t"], tr["nominal"]["r"] * deg, color="tab:blue", label="nominal")
        ax.plot(tr["plant"]["t"], tr["plant"]["r"] * deg, color="tab:red", label=name)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("yaw rate [deg/s]")
        ax.set_title("step steer")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6)
    return save_figure(fig, path)


def compare_models(
    speed: float,
    plants: Sequence[str] = ("highfidelity",),
    out: str | Path | None = DEFAULT_OUT,
    *,
    progress: bool = True,
    **settings: Any,
) -> dict[str, Any]:
    """Run the comparison at ``speed`` [m/s] for each plant; write the figure and summary to ``out``.

    ``settings`` are :class:`CompareSettings` fields (``mu``, ``ay_levels``, ``hold_time``, ...).
    Returns the summary (the content of ``summary.json``) with the printed tables under ``"report"``.
    ``out=None`` writes nothing. ``out`` is checked and locked before the comparison and replaced as a whole
    (:class:`lmpcc.output_folder.OutputFolder`): it must be new, empty or an earlier comparison's.
    """
    if out is None:
        return _compare_models(speed, plants, None, progress, settings)
    from lmpcc.output_folder import OutputFolder

    with OutputFolder(out, "compare-models") as folder:
        return _compare_models(speed, plants, folder, progress, settings)


def _compare_models(speed: float, plants: Sequence[str], folder: Any, progress: bool,
                    settings: dict[str, Any]) -> dict[str, Any]:
    s = CompareSettings(speed=float(speed), **settings)
    plants = tuple(plants)
    if not plants:
        raise ValueError("plants = () is invalid: give at least one of " + ", ".join(PLANTS))
    for p in plants:
        if p not in PLANTS:
            raise ValueError(f"plant = {p!r} is invalid: allowed {', '.join(PLANTS)} or all")
    results = {name: _compare_plant(name, s, progress) for name in plants}
    summary: dict[str, Any] = {
        "command": "compare-models",
        "speed": s.speed,
        "speed_kmh": s.speed * 3.6,
        "mu": s.mu,
        "tyre": s.tyre,
        "settings": asdict(s),
        "figure": FIGURE_NAME if folder is not None else None,
        "plants": {n: {k: v for k, v in r.items() if not k.startswith("_")} for n, r in results.items()},
    }
    summary["report"] = format_report(summary)
    if folder is not None:
        summary["files"] = [FIGURE_NAME, "summary.json"]
        with folder.replace() as tmp:  # the old comparison's files are replaced together, or not at all
            _figure(results, s, tmp / FIGURE_NAME)
            write_json(tmp / "summary.json", summary)
    return summary
