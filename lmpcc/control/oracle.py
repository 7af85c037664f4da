"""Oracle prediction model: the MPCC predicts with the plant's own physics.

**This is an oracle, not a controller one could build for a real car.** It gives the MPCC the exact
double-track equations, Magic Formula tyres, friction and load-transfer law of the simulated plant
(:mod:`lmpcc.sim.double_track`), so it bounds from above what any learned mismatch model can recover:
the gap between the baseline MPCC (single track, Fiala) and the oracle is the part of the
performance lost to model error; the rest is the horizon, the cost and the solver.

What it keeps of the plant, per wheel i (fl, fr, rl, rr), all through
:meth:`lmpcc.sim.double_track.DoubleTrack.evaluate` (the plant's function over the CasADi backend):
the wheel kinematics and slip angles, the quasi-static longitudinal *and lateral* load transfer with
the plant's roll-stiffness split, the PAC2002-type combined-slip tyre forces, the resistances and the
rigid-body equations. What it simplifies, because the MPCC's state has no room for them:

- **quasi-static wheels**: instead of integrating the wheel spin, each wheel sits at its spin
  equilibrium T_i = R_w F_x,i (plant torque law, open differential: half the axle force per wheel).
  The slip ratio starts from the linear tyre, kappa_i = F_x,i / K_x(F_z,i), and ``newton_steps``
  damped Newton steps on the torque balance refine it (each limited to ``max_slip_step``);
- **algebraic load transfer**: the plant lags the accelerations that shift the loads by 20 ms; here
  a_y starts from r v_x (steady cornering) and a_x from the argument (the MPCC passes the stage's
  value) or the actuator forces, and ``load_passes`` fixed-point passes update them from the tyre
  forces;
- **no actuator lag in the model**: delta and F_x are the MPCC's actuator states; the plant's 50 / 100 ms
  lags are inverted by the controller instead (``MPCCParams.steer_lag`` / ``fx_lag``, which
  :func:`lmpcc.simulation.controllers.make_controller` sets from the plant for the baseline and the
  oracle alike, so the gap between them is the vehicle model alone).

The mismatch argument d = [dF_yF, dF_yR, dr] enters as in the single-track model (front force along the
steered wheel, rear force; dr added to r at the end of each stage through :meth:`OracleModel.stage_correction`,
the ``"stage"`` placement of :mod:`lmpcc.vehicle.single_track`), so the oracle satisfies the same
:class:`lmpcc.control.ocp.dynamics.PredictionModel` protocol as :class:`lmpcc.vehicle.SingleTrack`:
``rhs(x6, u3, d, ax)``, ``normal_loads(ax)``, ``lateral_forces(x6, u3, ax)``,
``longitudinal_acceleration(x6, u3, d, ax)`` and ``params``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lmpcc.config import check_range
from lmpcc.sim import double_track as dtm
from lmpcc.sim.params import DoubleTrackParams
from lmpcc.vehicle import magic_formula as mf
from lmpcc.vehicle.backend import CASADI
from lmpcc.vehicle.params import VehicleParams
from lmpcc.vehicle.single_track import yaw_rate_stage_correction

__all__ = ["OracleModel", "OracleOptions", "oracle_controller"]


@dataclass(frozen=True)
class OracleOptions:
    """Numerical settings of :class:`OracleModel`.

    Attributes:
        newton_steps: damped Newton steps of each wheel's torque balance per load pass (0: the
            linear-tyre slip ratio only) [-].
        load_passes: fixed-point passes of the load transfer (a_x, a_y from the tyre forces; 0: a_y =
            r v_x) [-].

    The defaults keep the NLP affordable (every extra pass multiplies the size of the stage
    expression and its Hessian). One load pass matters: in a 0.5 Hz slalom at 100 km/h a_y differs
    from r v_x by 20 %, and without the pass the axle forces err by about 240 N RMS (the single
    track: about 180 N); with it by about 20 N. Newton steps change them by a few newtons.
        max_slip_step: largest slip-ratio change of one Newton step [-].
    """

    newton_steps: int = 0
    load_passes: int = 1
    max_slip_step: float = 0.05

    def __post_init__(self) -> None:
        o = type(self).__name__
        for name, hi in (("newton_steps", 10), ("load_passes", 5)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
                raise ValueError(f"{o}.{name} = {v!r} is invalid: expected an integer in [0, {hi}]")
        check_range(o, "max_slip_step", self.max_slip_step, 0.0, 1.0, high_open=False)


class OracleModel:
    """The plant's physics as an MPCC prediction model (see the module docstring: an oracle).

    Args:
        plant_config: the plant's :class:`DoubleTrackParams` (``plant.config`` of a DoubleTrackPlant).
        options: numerical settings.
    """

    def __init__(self, plant_config: DoubleTrackParams, options: OracleOptions | None = None) -> None:
        if not isinstance(plant_config, DoubleTrackParams):
            raise ValueError(
                f"OracleModel: plant_config = {plant_config!r} is invalid: expected DoubleTrackParams"
            )
        self.config = plant_config
        self.options = options or OracleOptions()
        self.plant_model = dtm.DoubleTrack(plant_config)
        self.params: VehicleParams = plant_config.vehicle
        self._fn = self._build()

    def __repr__(self) -> str:
        o = self.options
        return (
            f"OracleModel(mu={self.plant_model.mu:g}, newton_steps={o.newton_steps}, "
            f"load_passes={o.load_passes})"
        )

    # ------------------------------------------------------------------------------------------------
    def _wheel_kinematics(self, x6: Any, u3: Any) -> list[tuple[Any, Any]]:
        """(u_i, alpha_i) per wheel: wheel-centre speed along the wheel, slip angle (plant kinematics)."""
        v = self.params
        vx, vy, r, delta = x6[dtm.VX], x6[dtm.VY], x6[dtm.R], u3[0]
        pos = (
            (v.l_f, 0.5 * v.track_front),
            (v.l_f, -0.5 * v.track_front),
            (-v.l_r, 0.5 * v.track_rear),
            (-v.l_r, -0.5 * v.track_rear),
        )
        out = []
        for i, (xi, yi) in enumerate(pos):
            vxi, vyi = vx - r * yi, vy + r * xi
            if i < 2:
                uw = vxi * ca.cos(delta) + vyi * ca.sin(delta)
                ww = -vxi * ca.sin(delta) + vyi * ca.cos(delta)
            else:
                uw, ww = vxi, vyi
            out.append((uw, -ca.atan2(ww, ca.fmax(uw, self.config.alpha_speed_floor))))
        return out

    def _build(self) -> ca.Function:
        """CasADi function (x6, u3, ax_in, use_ax) -> [xdot6, fy_front, fy_rear, fz_front, fz_rear, ax]."""
        v, p, o = self.params, self.config, self.options
        model = self.plant_model
        x6, u3 = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
        ax_in, use_ax = ca.SX.sym("ax"), ca.SX.sym("use_ax")
        vx, r = x6[dtm.VX], x6[dtm.R]
        kin = self._wheel_kinematics(x6, u3)
        speeds = [k[0] for k in kin]
        floor = model.slip_speed_floor
        max_step = ca.vertcat(
            *[o.max_slip_step * ca.fmax(ca.fabs(s), floor) / v.wheel_radius for s in speeds]
        )
        # Static-load guess of a_x: actuator forces minus resistance.
        ax_guess = (u3[1] * ca.cos(u3[0]) + u3[2] - model.resistance(vx, CASADI)) / v.mass
        ax_lt = use_ax * ax_in + (1 - use_ax) * ax_guess
        ay_lt = r * vx
        axle = [u3[1], u3[1], u3[2], u3[2]]

        def linear_wheels(ax_: Any, ay_: Any) -> Any:
            # kappa = F_x / (G_xa(0, alpha) K_x(F_z)): the first Newton step of the torque balance from
            # free rolling, in closed form (dF_x/dkappa at kappa = 0 is G_xa(0, alpha) K_x), as wheel speeds.
            fz = model.normal_loads(ax_, ay_, CASADI)
            w = []
            for i, (spd, alpha) in enumerate(kin):
                tyre = model.tyre_front if i < 2 else model.tyre_rear
                g_xa = ca.cos(tyre.r_cx1 * ca.atan(tyre.r_bx1 * ca.tan(alpha)))
                kappa = 0.5 * axle[i] / (g_xa * mf.slip_stiffness(fz[i], tyre, CASADI))
                w.append((kappa * ca.fmax(ca.fabs(spd), floor) + spd) / v.wheel_radius)
            return ca.vertcat(*w)

        def full_state(w: Any, ax_: Any, ay_: Any) -> Any:
            return ca.vertcat(x6, w, u3, ax_, ay_)

        w_sym = ca.SX.sym("w", 4)
        ax_s, ay_s = ca.SX.sym("ax_s"), ca.SX.sym("ay_s")
        out_s = model.evaluate(full_state(w_sym, ax_s, ay_s), u3, CASADI)
        # Torque balance residual per wheel: F_x,i(omega_i) - T_i(omega_i) / R_w (the plant's torque law).
        res = ca.vertcat(
            *[
                out_s.fx[i]
                - 0.5
                * (ca.fmax(axle[i], 0.0) + ca.fmin(axle[i], 0.0) * ca.tanh(w_sym[i] / p.brake_omega_eps))
                for i in range(4)
            ]
        )
        slope = ca.diag(ca.jacobian(res, w_sym))
        newton = ca.Function("oracle_newton", [w_sym, ax_s, ay_s, x6, u3], [res, slope])

        def refine(w: Any, ax_: Any, ay_: Any) -> Any:
            for _ in range(o.newton_steps):
                rr, ss = newton(w, ax_, ay_, x6, u3)
                # dF_x/domega > 0 on the rising branch; a flat or falling branch gets the bounded step.
                w = w - ca.fmin(ca.fmax(rr / ca.fmax(ss, 1e-3), -max_step), max_step)
            return w

        omega = refine(linear_wheels(ax_lt, ay_lt), ax_lt, ay_lt)
        for _ in range(o.load_passes):
            out = model.evaluate(full_state(omega, ax_lt, ay_lt), u3, CASADI)
            ax_lt = use_ax * ax_in + (1 - use_ax) * out.ax
            ay_lt = out.ay
            omega = refine(linear_wheels(ax_lt, ay_lt) if o.newton_steps == 0 else omega, ax_lt, ay_lt)
        out = model.evaluate(full_state(omega, ax_lt, ay_lt), u3, CASADI)
        xdot = out.xdot[0:6]
        fz = out.fz
        return ca.Function(
            "oracle_body",
            [x6, u3, ax_in, use_ax],
            [xdot, out.fy_front, out.fy_rear, fz[0] + fz[1], fz[2] + fz[3], out.ax],
            ["x", "u", "ax", "use_ax"],
            ["xdot", "fy_front", "fy_rear", "fz_front", "fz_rear", "ax_out"],
        )

    # ------------------------------------------------------------------------------------------------
    def _call(self, x: Any, u: Any, ax: Any) -> tuple[Any, ...]:
        symbolic = any(isinstance(a, (ca.SX, ca.MX)) for a in (x, u, ax))
        if not symbolic:
            x = np.asarray(x, dtype=float).reshape(-1)
            u = np.asarray(u, dtype=float).reshape(-1)
            if x.shape != (6,) or u.shape != (3,) or not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
                raise ValueError(
                    f"OracleModel: x = {x!r}, u = {u!r} are invalid: expected 6 and 3 finite values"
                )
        use = 0.0 if ax is None else 1.0
        outs = self._fn(x, u, 0.0 if ax is None else ax, use)
        if symbolic:
            return tuple(outs)
        return tuple(
            np.asarray(o, dtype=float).reshape(-1) if i == 0 else float(o) for i, o in enumerate(outs)
        )

    def rhs(self, x: Any, u: Any, d: Any = None, ax: Any = None) -> Any:
        """[X_dot, Y_dot, psi_dot, v_x_dot, v_y_dot, r_dot] with the plant's physics plus mismatch d."""
        xdot = self._call(x, u, ax)[0]
        if d is None:
            return xdot
        v = self.params
        sym = isinstance(xdot, (ca.SX, ca.MX))
        cos, sin = (ca.cos, ca.sin) if sym else (math.cos, math.sin)
        delta, vx, vy = u[0], x[dtm.VX], x[dtm.VY]
        dff, dfr = d[0], d[1]
        extra = [
            0.0,
            0.0,
            0.0,
            -dff * sin(delta) / v.mass,
            (dff * cos(delta) + dfr) / v.mass,
            (dff * cos(delta) * v.l_f - dfr * v.l_r) / v.yaw_inertia,
        ]
        return xdot + (ca.vertcat(*extra) if sym else np.asarray(extra, dtype=float))

    def stage_correction(self, d: Any) -> Any:
        """``e_r dr`` added after each prediction step (as :meth:`SingleTrack.stage_correction`)."""
        return yaw_rate_stage_correction(d)

    def lateral_forces(self, x: Any, u: Any, ax: Any = None) -> tuple[Any, Any]:
        """Axle sums (F_y,F, F_y,R) [N] of the wheel-frame lateral forces (what the bearings measure)."""
        out = self._call(x, u, ax)
        return out[1], out[2]

    def normal_loads(self, ax: Any = None) -> tuple[Any, Any]:
        """(F_z,F, F_z,R) [N] at longitudinal acceleration ax (lateral transfer cancels per axle)."""
        a = 0.0 if ax is None else ax
        fl, fr, rl, rr = self.plant_model.normal_loads(
            a, 0.0, CASADI if isinstance(a, (ca.SX, ca.MX)) else None
        )
        return fl + fr, rl + rr

    def longitudinal_acceleration(self, x: Any, u: Any, d: Any = None, ax: Any = None) -> Any:
        """Body-frame specific force a_x [m/s^2] of the plant's tyre forces (d has no longitudinal part
        except through -dF_yF sin(delta))."""
        a = self._call(x, u, ax)[5]
        if d is not None:
            sym = isinstance(a, (ca.SX, ca.MX))
            a = a - d[0] * (ca.sin(u[0]) if sym else math.sin(float(u[0]))) / self.params.mass
        return a


def oracle_controller(
    plant: Any, *, ts: float = 0.05, params: Any = None, options: OracleOptions | None = None
):
    """An :class:`lmpcc.control.controller.MPCCController` predicting with :class:`OracleModel` of ``plant``.

    ``plant`` must expose its :class:`DoubleTrackParams` as ``plant.config`` (the double-track plant);
    the oracle of another plant would need that plant's equations.
    """
    from lmpcc.control.controller import MPCCController
    from lmpcc.control.params import MPCCParams

    config = getattr(plant, "config", None)
    if not isinstance(config, DoubleTrackParams):
        raise ValueError(
            f"oracle: plant {getattr(plant, 'name', plant)!r} is invalid: the oracle needs the double-track "
            "plant's physics (plant.config must be DoubleTrackParams)"
        )
    return MPCCController(OracleModel(config, options), params or MPCCParams(ts=ts), name="oracle")
