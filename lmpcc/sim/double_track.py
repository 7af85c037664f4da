"""Double-track (four-wheel) plant model: load transfer, Magic Formula tyres, wheel spin, actuators.

State (15) ``x = [X, Y, psi, v_x, v_y, r, w_fl, w_fr, w_rl, w_rr, delta, F_x,F, F_x,R, a_x,lt, a_y,lt]``
(pose [m, m, rad], body velocities [m/s], yaw rate [rad/s], wheel spin speeds [rad/s], actuator states:
road-wheel angle [rad] and axle longitudinal forces [N], and the lagged body accelerations that drive the
load transfer [m/s^2]); input (3) ``u = [delta_c, F_x,F,c, F_x,R,c]`` (the controller's command, held).

Wheels i in (fl, fr, rl, rr) sit at (x_i, y_i) = (l_f, +t_F/2), (l_f, -t_F/2), (-l_r, +t_R/2),
(-l_r, -t_R/2) from the CG (y to the left); the front wheels are steered by delta (no Ackermann, no toe).

Normal loads (quasi-static, roll centres on the ground, ``xi`` = front share of the roll stiffness)::

    F_z,F = m g l_r / L - m a_x,lt h / L,   F_z,R = m g l_f / L + m a_x,lt h / L
    F_z,fl/fr = F_z,F / 2 -/+ xi m a_y,lt h / t_F,   F_z,rl/rr = F_z,R / 2 -/+ (1 - xi) m a_y,lt h / t_R
    a_x,lt_dot = (a_x - a_x,lt) / tau_lt,  a_y,lt_dot = (a_y - a_y,lt) / tau_lt

Wheel kinematics and slips (wheel frame; ``v_min`` = slip speed floor, see below)::

    v_x,i = v_x - r y_i,  v_y,i = v_y + r x_i           (delta_i = delta front, 0 rear)
    u_i = v_x,i cos delta_i + v_y,i sin delta_i,   w_i = -v_x,i sin delta_i + v_y,i cos delta_i
    kappa_i = (omega_i R_w - u_i) / max(|u_i|, v_min),   alpha_i = -atan2(w_i, max(u_i, v_alpha))
    (F_x,i, F_y,i) = MagicFormula.combined(kappa_i, alpha_i, F_z,i, mu)

Wheel spin, torques from the actuator forces (open differential: half the axle force per wheel)::

    I_w omega_i_dot = T_i - R_w F_x,i,
    T_i = R_w / 2 (max(F_x,axle, 0) + min(F_x,axle, 0) tanh(omega_i / omega_eps))

so in steady rolling F_x,i = T_i / R_w and the axle force equals the actuator force; the brake part
opposes the wheel's rotation (the smooth sign keeps a locked wheel at rest instead of spinning it
backwards). Body (CG, body frame), with F_res = 1/2 rho C_dA v_x |v_x| + f_r m g tanh(v_x / 0.1 m/s)::

    [F_X,i; F_Y,i] = R(delta_i) [F_x,i; F_y,i]
    m (v_x_dot - r v_y) = sum F_X,i - F_res,   m (v_y_dot + r v_x) = sum F_Y,i
    I_zz r_dot = sum (x_i F_Y,i - y_i F_X,i),   a_x = (sum F_X,i - F_res) / m,  a_y = sum F_Y,i / m

Actuators: :mod:`lmpcc.sim.actuators` (first-order lags with rate and range limits).

Numerical robustness of the wheel-spin dynamics. The wheel mode is stiff: linearised, its eigenvalue is
``-R_w^2 K_x / (I_w max(|u|, v_min))`` (K_x = dF_x/dkappa, about 18 F_z), i.e. about -300 1/s at 20 m/s
but unbounded as the speed goes to zero with the textbook slip ratio. Rather than a semi-implicit wheel
update (which would make the right-hand side integrator-specific and useless to a symbolic model), the
slip denominator gets a speed floor v_min chosen from the step: :meth:`DoubleTrackParams.minimum_slip_speed_floor`
bounds |h lambda| <= 2 < 2.785 (the RK4 stability limit), about 6 m/s at h = 1 ms. Above v_min (every
manoeuvre of this project) the slip ratio is the standard one; below it the tyre is merely softer
longitudinally. The smoothed brake sign is bounded the same way (``brake_omega_eps``).

Everything is written once over :mod:`lmpcc.vehicle.backend`: numpy (vector in the last axis, so
``(N, 15)`` batches work) and CasADi symbols (an "oracle" MPC can predict with exactly this model).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from lmpcc.sim import actuators as act
from lmpcc.sim.params import DoubleTrackParams
from lmpcc.sim.plant import PlantInitialState
from lmpcc.vehicle import magic_formula as mf
from lmpcc.vehicle.backend import NUMPY, Ops, ops_for
from lmpcc.vehicle.integrators import check_step, rk4_step
from lmpcc.vehicle.params import GRAVITY

__all__ = [
    "AX_LT",
    "AY_LT",
    "DELTA",
    "FXF",
    "FXR",
    "INPUT_NAMES",
    "N_INPUT",
    "N_STATE",
    "OMEGA_FL",
    "OMEGA_FR",
    "OMEGA_RL",
    "OMEGA_RR",
    "PSI",
    "STATE_NAMES",
    "VX",
    "VY",
    "WHEELS",
    "DoubleTrack",
    "DoubleTrackOutputs",
    "R",
    "X",
    "Y",
]

STATE_NAMES = (
    "X", "Y", "psi", "vx", "vy", "r", "omega_fl", "omega_fr", "omega_rl", "omega_rr",
    "delta", "fx_front", "fx_rear", "ax_lt", "ay_lt",
)
INPUT_NAMES = ("delta_cmd", "fx_front_cmd", "fx_rear_cmd")
WHEELS = ("fl", "fr", "rl", "rr")
N_STATE, N_INPUT = len(STATE_NAMES), len(INPUT_NAMES)
(X, Y, PSI, VX, VY, R, OMEGA_FL, OMEGA_FR, OMEGA_RL, OMEGA_RR, DELTA, FXF, FXR, AX_LT, AY_LT) = range(N_STATE)

_RES_SIGN_SPEED = 0.1
"""Speed scale of the smooth sign of the rolling resistance [m/s]."""


class DoubleTrackOutputs(NamedTuple):
    """Everything the right-hand side computes; per-wheel entries are tuples in :data:`WHEELS` order.

    Attributes:
        xdot: state derivative.
        fz, kappa, alpha: normal loads [N], slip ratios [-], slip angles [rad].
        fx, fy: tyre forces in the wheel frames [N].
        ax, ay: body-frame accelerations (specific force at the CG) [m/s^2].
        fx_front, fx_rear, fy_front, fy_rear: axle sums of the wheel-frame forces [N] (what force-sensing
            wheel bearings report; both front wheels share the angle delta, so wheel and axle frames
            coincide).
    """

    xdot: Any
    fz: tuple
    kappa: tuple
    alpha: tuple
    fx: tuple
    fy: tuple
    ax: Any
    ay: Any
    fx_front: Any
    fx_rear: Any
    fy_front: Any
    fy_rear: Any


class DoubleTrack:
    """The double-track model of the module docstring over a numpy/CasADi backend."""

    def __init__(self, params: DoubleTrackParams | None = None):
        self.params = DoubleTrackParams() if params is None else params
        if not isinstance(self.params, DoubleTrackParams):
            raise ValueError(f"DoubleTrack: params = {params!r} is invalid: expected DoubleTrackParams")
        self.vehicle = self.params.vehicle
        self.mu = self.params.road_mu
        self.tyre_front, self.tyre_rear = self.params.tyres
        self.slip_speed_floor = self.params.resolved_slip_speed_floor()
        v = self.vehicle
        self._pos = (
            (v.l_f, 0.5 * v.track_front),
            (v.l_f, -0.5 * v.track_front),
            (-v.l_r, 0.5 * v.track_rear),
            (-v.l_r, -0.5 * v.track_rear),
        )

    def __repr__(self) -> str:
        return f"DoubleTrack(mass={self.vehicle.mass:g}, mu={self.mu:g}, step={self.params.step:g})"

    # ------------------------------------------------------------------------------------------------
    def normal_loads(self, ax: Any, ay: Any, ops: Ops | None = None) -> tuple[Any, Any, Any, Any]:
        """Quasi-static wheel loads (fl, fr, rl, rr) [N] at body accelerations a_x, a_y [m/s^2] (>= 0)."""
        o = ops if ops is not None else ops_for(ax, ay)
        v, p = self.vehicle, self.params
        m, h, L = v.mass, v.cg_height, v.L
        fz_f = m * GRAVITY * v.l_r / L - m * ax * h / L
        fz_r = m * GRAVITY * v.l_f / L + m * ax * h / L
        d_f = p.roll_stiffness_front * m * ay * h / v.track_front
        d_r = (1.0 - p.roll_stiffness_front) * m * ay * h / v.track_rear
        return (
            o.fmax(0.5 * fz_f - d_f, 0.0),
            o.fmax(0.5 * fz_f + d_f, 0.0),
            o.fmax(0.5 * fz_r - d_r, 0.0),
            o.fmax(0.5 * fz_r + d_r, 0.0),
        )

    def resistance(self, vx: Any, ops: Ops | None = None) -> Any:
        """Aerodynamic drag plus rolling resistance along the body x axis [N] (opposes v_x)."""
        o = ops if ops is not None else ops_for(vx)
        v = self.vehicle
        return 0.5 * v.air_density * v.drag_area * vx * o.fabs(vx) + v.rolling_resistance * v.mass * GRAVITY * o.tanh(
            vx / _RES_SIGN_SPEED
        )

    def evaluate(self, x: Any, u: Any, ops: Ops | None = None) -> DoubleTrackOutputs:
        """All model quantities at state ``x`` and held command ``u`` (module docstring)."""
        o = ops if ops is not None else ops_for(x, u)
        v, p = self.vehicle, self.params
        c = o.component
        vx, vy, r = c(x, VX), c(x, VY), c(x, R)
        psi = c(x, PSI)
        delta, fxf_a, fxr_a = c(x, DELTA), c(x, FXF), c(x, FXR)
        omegas = [c(x, OMEGA_FL + i) for i in range(4)]
        fz = self.normal_loads(c(x, AX_LT), c(x, AY_LT), o)
        cd, sd = o.cos(delta), o.sin(delta)
        kap, alp, fxw, fyw, fxb, fyb, torques = [], [], [], [], [], [], []
        for i, (xi, yi) in enumerate(self._pos):
            front = i < 2
            vxi = vx - r * yi
            vyi = vy + r * xi
            if front:
                uw = vxi * cd + vyi * sd
                ww = -vxi * sd + vyi * cd
            else:
                uw, ww = vxi, vyi
            kappa = (omegas[i] * v.wheel_radius - uw) / o.fmax(o.fabs(uw), self.slip_speed_floor)
            alpha = -o.atan2(ww, o.fmax(uw, p.alpha_speed_floor))
            tyre = self.tyre_front if front else self.tyre_rear
            fx_i, fy_i = mf.combined(kappa, alpha, fz[i], self.mu, tyre, o)
            if front:
                fxb.append(fx_i * cd - fy_i * sd)
                fyb.append(fx_i * sd + fy_i * cd)
            else:
                fxb.append(fx_i)
                fyb.append(fy_i)
            f_axle = fxf_a if front else fxr_a
            torques.append(
                0.5 * v.wheel_radius
                * (o.fmax(f_axle, 0.0) + o.fmin(f_axle, 0.0) * o.tanh(omegas[i] / p.brake_omega_eps))
            )
            kap.append(kappa)
            alp.append(alpha)
            fxw.append(fx_i)
            fyw.append(fy_i)
        sum_x = fxb[0] + fxb[1] + fxb[2] + fxb[3] - self.resistance(vx, o)
        sum_y = fyb[0] + fyb[1] + fyb[2] + fyb[3]
        mz = 0.0
        for (xi, yi), fX, fY in zip(self._pos, fxb, fyb):
            mz = mz + xi * fY - yi * fX
        ax = sum_x / v.mass
        ay = sum_y / v.mass
        d_dot, f_dot, r_dot_act = act.actuator_rates(
            delta, fxf_a, fxr_a, c(u, 0), c(u, 1), c(u, 2), v, self.mu, p.actuators, o
        )
        xdot = o.stack(
            [
                vx * o.cos(psi) - vy * o.sin(psi),
                vx * o.sin(psi) + vy * o.cos(psi),
                r,
                ax + r * vy,
                ay - r * vx,
                mz / v.yaw_inertia,
                *[(torques[i] - v.wheel_radius * fxw[i]) / p.wheel_inertia for i in range(4)],
                d_dot,
                f_dot,
                r_dot_act,
                (ax - c(x, AX_LT)) / p.load_transfer_tau,
                (ay - c(x, AY_LT)) / p.load_transfer_tau,
            ]
        )
        return DoubleTrackOutputs(
            xdot=xdot,
            fz=tuple(fz),
            kappa=tuple(kap),
            alpha=tuple(alp),
            fx=tuple(fxw),
            fy=tuple(fyw),
            ax=ax,
            ay=ay,
            fx_front=fxw[0] + fxw[1],
            fx_rear=fxw[2] + fxw[3],
            fy_front=fyw[0] + fyw[1],
            fy_rear=fyw[2] + fyw[3],
        )

    def rhs(self, x: Any, u: Any, ops: Ops | None = None) -> Any:
        """State derivative x_dot = f(x, u) (numpy arrays with the vector in the last axis, or CasADi)."""
        return self.evaluate(x, u, ops).xdot

    # ------------------------------------------------------------------------------------------------
    def initial_state(self, init: PlantInitialState | None = None) -> np.ndarray:
        """Full 15-state from a :class:`PlantInitialState`: free-rolling wheels, consistent accelerations.

        ``init.fx_rear = None`` sets the rear drive force to the resistance at v_x (cruise). The wheel
        speeds are then corrected by the slip ratio that transmits each wheel's share of the actuator
        forces (a few Newton steps on the tyre), so a run starts without a wheel-spin transient.
        """
        init = PlantInitialState() if init is None else init
        if not isinstance(init, PlantInitialState):
            raise ValueError(f"DoubleTrack.initial_state: init = {init!r} is invalid: expected PlantInitialState")
        v = self.vehicle
        fxr = float(self.resistance(init.vx, NUMPY)) if init.fx_rear is None else float(init.fx_rear)
        (d_lo, d_hi), (f_lo, f_hi), (r_lo, r_hi) = act.command_ranges(v, self.mu, self.params.actuators)
        delta = float(np.clip(init.delta, d_lo, d_hi))
        fxf = float(np.clip(init.fx_front, f_lo, f_hi))
        fxr = float(np.clip(fxr, r_lo, r_hi))
        x = np.zeros(N_STATE)
        x[[X, Y, PSI, VX, VY, R]] = [init.X, init.Y, init.psi, init.vx, init.vy, init.r]
        x[[DELTA, FXF, FXR]] = [delta, fxf, fxr]
        x[AY_LT] = init.r * init.vx
        speeds = []
        for i, (xi, yi) in enumerate(self._pos):
            vxi, vyi = init.vx - init.r * yi, init.vy + init.r * xi
            uw = vxi * np.cos(delta) + vyi * np.sin(delta) if i < 2 else vxi
            speeds.append(uw)
            x[OMEGA_FL + i] = max(uw, 0.0) / v.wheel_radius
        u = np.array([delta, fxf, fxr])
        # Settle the fast states (wheel slips, load-transfer accelerations) with the slow ones frozen.
        for _ in range(40):
            out = self.evaluate(x, u, NUMPY)
            x[AX_LT], x[AY_LT] = float(out.ax), float(out.ay)
            for i in range(4):
                tyre = self.tyre_front if i < 2 else self.tyre_rear
                target = (0.5 * (fxf if i < 2 else fxr)) if x[OMEGA_FL + i] > 0 else 0.0
                k_x = float(mf.slip_stiffness(out.fz[i], tyre))
                denom = max(abs(speeds[i]), self.slip_speed_floor)
                x[OMEGA_FL + i] += (target - float(out.fx[i])) / k_x * denom / v.wheel_radius
        return x

    # ------------------------------------------------------------------------------------------------
    def casadi_rhs(self, kind: str = "SX") -> ca.Function:
        """``f(x[15], u[3]) -> x_dot[15]`` as a CasADi function."""
        sym = getattr(ca, kind)
        x, u = sym.sym("x", N_STATE), sym.sym("u", N_INPUT)
        return ca.Function("double_track_rhs", [x, u], [self.rhs(x, u)], ["x", "u"], ["xdot"])

    def discrete_function(self, dt: float, substeps: int = 1, kind: str = "SX") -> ca.Function:
        """``F(x, u) -> x_next``: ``substeps`` RK4 steps over ``dt`` [s] with the command held (for an
        oracle predictor that uses the plant's own model). Keep ``dt / substeps`` <= ``params.step``:
        the wheel-spin mode is only RK4-stable at the plant's step (see the module docstring)."""
        check_step(dt, substeps, "DoubleTrack.discrete_function")
        if float(dt) / substeps > self.params.step * (1.0 + 1e-9):
            raise ValueError(
                f"DoubleTrack.discrete_function: dt / substeps = {float(dt) / substeps:g} s is invalid: must be "
                f"<= params.step = {self.params.step:g} s (RK4 stability of the wheel-spin mode)"
            )
        sym = getattr(ca, kind)
        x, u = sym.sym("x", N_STATE), sym.sym("u", N_INPUT)
        xn = rk4_step(lambda s, c: self.rhs(s, c), x, u, dt, substeps)
        return ca.Function("double_track_step", [x, u], [xn], ["x", "u"], ["x_next"])

    def casadi_outputs(self) -> ca.Function:
        """``g(x, u) -> [fz(4), kappa(4), alpha(4), fx(4), fy(4), ax, ay]`` (22-vector) as a CasADi function."""
        x, u = ca.SX.sym("x", N_STATE), ca.SX.sym("u", N_INPUT)
        out = self.evaluate(x, u)
        y = ca.vertcat(*out.fz, *out.kappa, *out.alpha, *out.fx, *out.fy, out.ax, out.ay)
        return ca.Function("double_track_outputs", [x, u], [y], ["x", "u"], ["y"])
