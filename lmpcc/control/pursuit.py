"""Pure-pursuit steering with a PI speed loop: the model-free path-follower baseline.

A reference for what the MPCC gains over a classical geometric controller, and a controller that
needs no solver, so the closed loop, the logs and the metrics can be exercised quickly.

Steering (pure pursuit about the rear axle; Coulter 1992). With the rear-axle point
p_r = (X - l_r cos psi, Y - l_r sin psi), the path point p_t a look-ahead arc length
L_d = max(L_min, T_la v_x) ahead of the vehicle's projection on the path, and
alpha = atan2(p_t,y - p_r,y, p_t,x - p_r,x) - psi, the circle through p_r tangent to the heading and
through p_t needs

    delta = atan(2 L sin(alpha) / |p_t - p_r|),   L = l_f + l_r,

clipped to |delta| <= delta_max and rate-limited to delta_dot_max T_s per step.

Speed (PI on e_v = v_ref - v_x, with the resistances fed forward):

    F_x = m (k_p e_v + k_i integral(e_v) dt) + 1/2 rho C_dA v_x^2 + f_r m g

The integral is frozen while F_x saturates (anti-windup). Traction goes to the rear axle (the only
driven one, up to ``fx_rear_drive_max``); braking is split between the axles in proportion to their
static loads and bounded by ``brake_fraction * mu * F_z`` per axle.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from lmpcc.config import check_range
from lmpcc.control.path import ReferencePath
from lmpcc.vehicle.params import GRAVITY, VehicleParams

__all__ = ["PursuitController", "PursuitParams"]


@dataclass(frozen=True)
class PursuitParams:
    """Gains of :class:`PursuitController`.

    Attributes:
        lookahead_time: T_la, look-ahead distance per unit speed [s].
        lookahead_min: L_min, shortest look-ahead distance [m].
        speed_kp: k_p of the speed loop [1/s] (acceleration per speed error).
        speed_ki: k_i of the speed loop [1/s^2].
        v_ref: target speed [m/s]; ``None`` takes the scenario's ``v_ref``.
        path_source: which path to follow: ``"reference"`` (the scenario's reference waypoints),
            ``"lanes"`` (the centre line through the entry, middle and exit of each lane section; it
            avoids the obstacles of the collision-avoidance course, which block lanes) or ``"auto"``
            (``"lanes"`` when the scenario has obstacles, else ``"reference"``). Pure pursuit has no
            obstacle term, so only a collision-free path keeps it off the obstacles.
        path_method: interpolation of the path through its waypoints (``"pchip"``: no overshoot).
    """

    lookahead_time: float = 0.6
    lookahead_min: float = 5.0
    speed_kp: float = 1.0
    speed_ki: float = 0.2
    v_ref: float | None = None
    path_source: str = "auto"
    path_method: str = "pchip"

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "lookahead_time", self.lookahead_time, 0.0, 10.0, low_open=False, unit="s")
        check_range(o, "lookahead_min", self.lookahead_min, 0.0, 100.0, unit="m")
        check_range(o, "speed_kp", self.speed_kp, 0.0, 100.0, low_open=False, unit="1/s")
        check_range(o, "speed_ki", self.speed_ki, 0.0, 100.0, low_open=False, unit="1/s^2")
        if self.v_ref is not None:
            check_range(o, "v_ref", self.v_ref, 0.0, 100.0, unit="m/s")
        if self.path_source not in ("reference", "lanes", "auto"):
            raise ValueError(
                f"{o}.path_source = {self.path_source!r} is invalid: allowed 'reference', 'lanes', 'auto'"
            )
        if self.path_method not in ("cubic", "pchip"):
            raise ValueError(f"{o}.path_method = {self.path_method!r} is invalid: allowed 'cubic', 'pchip'")


class PursuitController:
    """Pure pursuit + PI speed controller behind the :class:`lmpcc.control` Controller protocol.

    Args:
        vehicle: vehicle parameters (geometry, mass, resistances, input limits).
        params: gains (:class:`PursuitParams`).
        ts: sampling time T_s [s], used for the steering-rate limit and the integrator.
    """

    name = "pursuit"
    state_names: tuple[str, ...] = ()

    def __init__(
        self, vehicle: VehicleParams | None = None, params: PursuitParams | None = None, ts: float = 0.05
    ) -> None:
        check_range("PursuitController", "ts", ts, 0.0, 1.0, unit="s")
        self.vehicle = vehicle or VehicleParams()
        self.params = params or PursuitParams()
        self.ts = float(ts)
        self.path: ReferencePath | None = None
        self._theta = 0.0
        self._integral = 0.0
        self._delta = 0.0
        self._v_ref = 0.0

    def reset(self, scenario, measurement) -> None:
        """Build the path to follow in ``scenario`` and anchor the controller at ``measurement``."""
        ref = self.waypoints(scenario)
        self.path = ReferencePath(ref[:, 0], ref[:, 1], method=self.params.path_method)
        self._theta = self.path.project(float(measurement.X), float(measurement.Y)).theta
        self._integral = 0.0
        self._delta = float(measurement.delta)
        self._v_ref = float(self.params.v_ref if self.params.v_ref is not None else scenario.v_ref)

    def waypoints(self, scenario) -> np.ndarray:
        """(n, 2) waypoints of the path the controller follows in ``scenario`` (see ``path_source``)."""
        source = self.params.path_source
        lanes = sorted(getattr(scenario, "lanes", ()) or (), key=lambda g: g.x_start)
        if source == "auto":
            source = "lanes" if (getattr(scenario, "obstacles", ()) and lanes) else "reference"
        if source == "reference":
            return np.asarray(scenario.reference, dtype=float).reshape(-1, 2)
        if not lanes:
            raise ValueError(
                f"PursuitParams.path_source = 'lanes' is invalid for scenario "
                f"{getattr(scenario, 'name', '?')!r}: it has no lane sections"
            )
        pts = [(float(scenario.start.X), lanes[0].y_centre)]
        for g in lanes:
            pts += [(g.x_start, g.y_centre), (g.x_centre, g.y_centre), (g.x_end, g.y_centre)]
        pts.append((max(float(scenario.x_end), lanes[-1].x_end + 1.0) + 10.0, lanes[-1].y_centre))
        pts = [p for i, p in enumerate(pts) if i == 0 or p[0] > pts[i - 1][0]]
        return np.asarray(pts, dtype=float)

    def solve(self, measurement, t: float | None = None):
        """One control step from ``measurement``; returns a ControlResult (never fails)."""
        from lmpcc.control.controller import ControlResult
        from lmpcc.sim.plant import ActuatorCommand

        if self.path is None:
            raise RuntimeError("PursuitController.solve called before reset(scenario, measurement)")
        start = time.perf_counter()
        veh, p, lim = self.vehicle, self.params, self.vehicle.limits
        X, Y, psi, vx = (
            float(measurement.X),
            float(measurement.Y),
            float(measurement.psi),
            float(measurement.vx),
        )
        self._theta = self.path.project(X, Y, self._theta).theta

        # Steering: pure pursuit about the rear axle.
        lookahead = max(p.lookahead_min, p.lookahead_time * max(vx, 0.0))
        tx, ty = self.path.position(self._theta + lookahead)
        xr, yr = X - veh.l_r * math.cos(psi), Y - veh.l_r * math.sin(psi)
        dist = max(math.hypot(float(tx) - xr, float(ty) - yr), 1e-6)
        alpha = math.atan2(float(ty) - yr, float(tx) - xr) - psi
        delta = math.atan(2.0 * veh.L * math.sin(alpha) / dist)
        step = lim.steer_rate_max * self.ts
        delta = min(max(delta, self._delta - step, -lim.steer_max), self._delta + step, lim.steer_max)
        self._delta = delta

        # Speed: PI with resistance feed-forward, anti-windup by conditional integration.
        err = self._v_ref - vx
        resist = 0.5 * veh.air_density * veh.drag_area * vx * vx + veh.rolling_resistance * veh.mass * GRAVITY
        integral = self._integral + err * self.ts
        force = veh.mass * (p.speed_kp * err + p.speed_ki * integral) + resist
        fzf, fzr = veh.static_load_front, veh.static_load_rear
        brake_f = lim.brake_fraction * veh.tyre.mu * fzf
        brake_r = lim.brake_fraction * veh.tyre.mu * fzr
        if force >= 0.0:
            fx_front, fx_rear = 0.0, min(force, lim.fx_rear_drive_max)
            saturated = force > lim.fx_rear_drive_max
        else:
            share = fzf / (fzf + fzr)
            fx_front = max(force * share, -brake_f)
            fx_rear = max(force * (1.0 - share), -brake_r)
            saturated = force * share < -brake_f or force * (1.0 - share) < -brake_r
        if not saturated:
            self._integral = integral

        return ControlResult(
            command=ActuatorCommand(delta=delta, fx_front=fx_front, fx_rear=fx_rear),
            status="ok",
            solve_time=time.perf_counter() - start,
            iterations=0,
            predicted=np.zeros((0, 0)),
            fallback=False,
        )
