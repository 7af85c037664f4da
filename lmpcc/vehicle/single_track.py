"""Nonlinear single-track (bicycle) prediction model of the paper, eq. (1), with the mismatch inputs.

State ``x = [X, Y, psi, v_x, v_y, r]`` (global position [m], heading [rad], body velocities [m/s], yaw
rate [rad/s]), input ``u = [delta, F_x,F, F_x,R]`` (road-wheel angle [rad], axle longitudinal forces
[N]) and mismatch ``d = [dF_y,F, dF_y,R, dr]`` ([N], [N], [rad/s]). With F_y,F' = F_y,F + dF_y,F and
F_y,R' = F_y,R + dF_y,R (``shared/reference/vehicle-mpcc.md`` §1-3):

    X_dot   = v_x cos psi - v_y sin psi
    Y_dot   = v_x sin psi + v_y cos psi
    psi_dot = r
    v_x_dot = (F_x,F cos delta - F_y,F' sin delta + F_x,R - F_drag) / m + (r + dr_c) v_y
    v_y_dot = (F_x,F sin delta + F_y,F' cos delta + F_y,R') / m - (r + dr_c) v_x
    r_dot   = (F_y,F' cos delta l_f - F_y,R' l_r + F_x,F sin delta l_f) / I_zz

Where the yaw-rate mismatch dr acts (``dr_placement``, ``shared/reference/vehicle-mpcc.md`` §9):

- ``"stage"`` (default, option (b)): dr is the one-step yaw-rate error of a controller step of length T_s,
  added to r at the end of the step, the Kabzan / Hewing form x_k+1 = Phi(x_k, u_k, dF) + e_r dr_k, with
  Phi the RK4 map of the equations above with dr_c = 0. This departs from eq. (1) on purpose: the
  one-step yaw-rate error is made by the r_dot equation (yaw moment of the longitudinal forces, load
  transfer, tyre moments), where eq. (1)'s dr does not enter, so only this placement lets a learned
  dr remove the error it was trained on. dr is then in rad/s *per step*; :meth:`SingleTrack.step`
  applies it once per call, whatever ``substeps``.
- ``"coupling"`` (option (a), the paper's eq. (1) as written): dr_c = dr in the coupling terms
  (r + dr) v; psi_dot, r_dot and the slip angles use r.

With dr = 0 both placements are the same model. The remaining relations:

    alpha_F = delta - atan2(v_y + l_f r, v_x),   alpha_R = -atan2(v_y - l_r r, v_x)
    F_z,F = m g l_r / L - m a_x h / L,           F_z,R = m g l_f / L + m a_x h / L
    F_y,i = Fiala(alpha_i, F_z,i, F_x,i)          (smooth or exact form, :mod:`lmpcc.vehicle.tyres`)
    F_drag = 1/2 rho C_dA v_x^2 + f_r m g

a_x is an argument (the MPC passes the previous stage's value, a log passes the measured one); ``None``
means static loads. The model is meant for forward driving (v_x > 0; the MPC bounds v_x >= 3 m/s).

Each equation is written once over :mod:`lmpcc.vehicle.backend`: numpy arrays with the vector in the last
axis (``(6,)`` or ``(N, 6)`` states, broadcasting against ``(3,)``/``(N, 3)`` inputs) and CasADi SX/MX/DM
columns go through the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from lmpcc.vehicle import tyres
from lmpcc.vehicle.backend import CASADI, NUMPY, Ops, is_casadi, ops_for
from lmpcc.vehicle.integrators import check_step, rk4_step
from lmpcc.vehicle.params import GRAVITY, VehicleParams

__all__ = [
    "DELTA",
    "DFYF",
    "DFYR",
    "DR",
    "DR_PLACEMENTS",
    "FXF",
    "FXR",
    "INPUT_NAMES",
    "MISMATCH_NAMES",
    "N_INPUT",
    "N_MISMATCH",
    "N_STATE",
    "PSI",
    "STATE_NAMES",
    "TYRE_FORMS",
    "VX",
    "VY",
    "AxleForces",
    "R",
    "SingleTrack",
    "SteadyState",
    "X",
    "Y",
    "steady_state",
    "steady_state_for_lateral_acceleration",
    "yaw_rate_stage_correction",
]

X, Y, PSI, VX, VY, R = range(6)
"""State indices."""
DELTA, FXF, FXR = range(3)
"""Input indices."""
DFYF, DFYR, DR = range(3)
"""Mismatch indices."""
N_STATE, N_INPUT, N_MISMATCH = 6, 3, 3
STATE_NAMES = ("X", "Y", "psi", "vx", "vy", "r")
INPUT_NAMES = ("delta", "fx_front", "fx_rear")
MISMATCH_NAMES = ("dfy_front", "dfy_rear", "dr")
TYRE_FORMS = ("smooth", "exact")
DR_PLACEMENTS = ("stage", "coupling")
"""Where the yaw-rate mismatch enters (module docstring)."""

_LAYOUT = {
    "x": (N_STATE, "[X, Y, psi, vx, vy, r]"),
    "u": (N_INPUT, "[delta, fx_front, fx_rear]"),
    "d": (N_MISMATCH, "[dfy_front, dfy_rear, dr]"),
}


class AxleForces(NamedTuple):
    """What the model's tyres see: slip angles [rad], normal loads [N] and lateral forces [N] per axle."""

    alpha_front: Any
    alpha_rear: Any
    fz_front: Any
    fz_rear: Any
    fy_front: Any
    fy_rear: Any


class SingleTrack:
    """Single-track model of eq. (1) over a numpy/CasADi backend.

    Args:
        params: vehicle parameters (the plant's nominal values); default :class:`VehicleParams()`.
        tyre: ``"smooth"`` (the optimiser's surrogate, default) or ``"exact"`` (piecewise Fiala).
        load_transfer: use the a_x argument for longitudinal load transfer; False always uses static loads.
        dr_placement: ``"stage"`` (dr added to r at the end of a step, default) or ``"coupling"`` (dr in
            eq. (1)'s coupling terms); module docstring.

    Numeric calls validate their arguments (shape, NaN/inf) and raise ``ValueError`` naming the argument.
    """

    def __init__(
        self,
        params: VehicleParams | None = None,
        tyre: str = "smooth",
        load_transfer: bool = True,
        dr_placement: str = "stage",
    ):
        params = VehicleParams() if params is None else params
        if not isinstance(params, VehicleParams):
            raise ValueError(f"SingleTrack: params = {params!r} is invalid: expected VehicleParams")
        if tyre not in TYRE_FORMS:
            raise ValueError(f"SingleTrack: tyre = {tyre!r} is invalid: allowed {', '.join(TYRE_FORMS)}")
        if not isinstance(load_transfer, bool):
            raise ValueError(
                f"SingleTrack: load_transfer = {load_transfer!r} is invalid: expected True or False"
            )
        if dr_placement not in DR_PLACEMENTS:
            raise ValueError(
                f"SingleTrack: dr_placement = {dr_placement!r} is invalid: allowed {', '.join(DR_PLACEMENTS)}"
            )
        self.params = params
        self.tyre = tyre
        self.load_transfer = load_transfer
        self.dr_placement = dr_placement

    def __repr__(self) -> str:
        return (
            f"SingleTrack(tyre={self.tyre!r}, load_transfer={self.load_transfer}, "
            f"dr_placement={self.dr_placement!r}, mass={self.params.mass:g})"
        )

    # ------------------------------------------------------------------------------------------------
    # argument handling
    def _prepare(self, where: str, ax: Any = None, **vectors: Any) -> tuple[Ops, dict[str, Any], Any]:
        """Pick the backend and coerce/validate the vectors named in ``_LAYOUT`` and the scalar ``ax``."""
        ops = ops_for(ax, *vectors.values())
        out: dict[str, Any] = {}
        if ops.symbolic:
            for name, value in vectors.items():
                out[name] = None if value is None else _as_casadi_column(where, name, value)
            if ax is not None:
                ax = _as_casadi_scalar(where, ax)
            return ops, out, ax
        batch = []
        for name, value in vectors.items():
            if value is None:
                out[name] = None
                continue
            n, layout = _LAYOUT[name]
            arr = _as_float_array(where, name, value)
            if arr.ndim == 0 or arr.shape[-1] != n:
                raise ValueError(
                    f"{where}: {name} has shape {arr.shape}, expected ({n},) or (N, {n}) {layout}"
                )
            _check_finite(where, name, arr)
            out[name] = arr
            batch.append(arr.shape[:-1])
        if ax is not None:
            ax = self._check_ax(where, ax)
            batch.append(ax.shape)
        try:
            np.broadcast_shapes(*batch)
        except ValueError:
            shapes = ", ".join(f"{k}: {np.shape(v)}" for k, v in out.items() if v is not None)
            raise ValueError(
                f"{where}: batch shapes do not broadcast ({shapes}, ax: {np.shape(ax)})"
            ) from None
        return ops, out, ax

    def ax_range(self) -> tuple[float, float]:
        """Open interval of a_x [m/s^2] with both normal loads positive: (-g l_f / h, g l_r / h)."""
        p = self.params
        if p.cg_height == 0.0:
            return -np.inf, np.inf
        return -GRAVITY * p.l_f / p.cg_height, GRAVITY * p.l_r / p.cg_height

    def _check_ax(self, where: str, ax: Any) -> np.ndarray:
        arr = _as_float_array(where, "ax", ax)
        _check_finite(where, "ax", arr)
        lo, hi = self.ax_range()
        if self.load_transfer and not np.all((arr > lo) & (arr < hi)):
            raise ValueError(
                f"{where}: ax = {ax!r} is invalid: allowed range ({lo:.4g}, {hi:.4g}) m/s^2 "
                "(a normal load would not be positive)"
            )
        return arr

    # ------------------------------------------------------------------------------------------------
    # the equations (written once; no validation below this line)
    def _loads(self, ax: Any) -> tuple[Any, Any]:
        p = self.params
        fz_f, fz_r = p.static_load_front, p.static_load_rear
        if ax is None or not self.load_transfer:
            return fz_f, fz_r
        shift = p.mass * ax * p.cg_height / p.L
        return fz_f - shift, fz_r + shift

    def _slip(self, vx: Any, vy: Any, r: Any, delta: Any, ops: Ops) -> tuple[Any, Any]:
        p = self.params
        alpha_f = delta - ops.atan2(vy + p.l_f * r, vx)
        alpha_r = -ops.atan2(vy - p.l_r * r, vx)
        return alpha_f, alpha_r

    def _tyre_force(self, alpha: Any, fz: Any, fx: Any, c_alpha: float, ops: Ops) -> Any:
        t = self.params.tyre
        if self.tyre == "smooth":
            return tyres.fiala_smooth(alpha, fz, fx, c_alpha, t.mu, t.fx_derating, t.smooth_eps, ops=ops)
        return tyres.fiala(alpha, fz, fx, c_alpha, t.mu, t.fx_derating, ops=ops)

    def _forces(self, x: Any, u: Any, ax: Any, ops: Ops) -> AxleForces:
        c = ops.component
        delta, fx_f, fx_r = c(u, DELTA), c(u, FXF), c(u, FXR)
        alpha_f, alpha_r = self._slip(c(x, VX), c(x, VY), c(x, R), delta, ops)
        fz_f, fz_r = self._loads(ax)
        t = self.params.tyre
        fy_f = self._tyre_force(alpha_f, fz_f, fx_f, t.c_alpha_front, ops)
        fy_r = self._tyre_force(alpha_r, fz_r, fx_r, t.c_alpha_rear, ops)
        return AxleForces(alpha_f, alpha_r, fz_f, fz_r, fy_f, fy_r)

    def _drag(self, vx: Any) -> Any:
        p = self.params
        return 0.5 * p.air_density * p.drag_area * vx * vx + p.rolling_resistance * p.mass * GRAVITY

    def _body_forces(self, x: Any, u: Any, d: Any, ax: Any, ops: Ops) -> tuple[Any, Any, Any]:
        """Sum of body-frame forces [N] and yaw moment [N m] of eq. (1), mismatch forces included."""
        p = self.params
        c = ops.component
        delta, fx_f, fx_r = c(u, DELTA), c(u, FXF), c(u, FXR)
        f = self._forces(x, u, ax, ops)
        fy_f, fy_r = f.fy_front, f.fy_rear
        if d is not None:
            fy_f = fy_f + c(d, DFYF)
            fy_r = fy_r + c(d, DFYR)
        sd, cd = ops.sin(delta), ops.cos(delta)
        force_x = fx_f * cd - fy_f * sd + fx_r - self._drag(c(x, VX))
        force_y = fx_f * sd + fy_f * cd + fy_r
        moment = fy_f * cd * p.l_f - fy_r * p.l_r + fx_f * sd * p.l_f
        return force_x, force_y, moment

    def _rhs(self, x: Any, u: Any, d: Any, ax: Any, ops: Ops) -> Any:
        p = self.params
        c = ops.component
        psi, vx, vy, r = c(x, PSI), c(x, VX), c(x, VY), c(x, R)
        force_x, force_y, moment = self._body_forces(x, u, d, ax, ops)
        r_coupling = r if d is None or self.dr_placement == "stage" else r + c(d, DR)
        sp, cp = ops.sin(psi), ops.cos(psi)
        return ops.stack(
            [
                vx * cp - vy * sp,
                vx * sp + vy * cp,
                r,
                force_x / p.mass + r_coupling * vy,
                force_y / p.mass - r_coupling * vx,
                moment / p.yaw_inertia,
            ]
        )

    # ------------------------------------------------------------------------------------------------
    # public API
    def rhs(self, x: Any, u: Any, d: Any = None, ax: Any = None) -> Any:
        """State derivative x_dot of eq. (1).

        Args:
            x: state ``(6,)`` / ``(N, 6)`` array or CasADi column.
            u: input ``[delta, F_x,F, F_x,R]``.
            d: mismatch ``[dF_y,F, dF_y,R, dr]``; ``None`` means zero (the nominal model).
            ax: longitudinal acceleration [m/s^2] for the load transfer; ``None`` means static loads.

        Returns:
            x_dot with the broadcast batch shape (numpy) or a 6x1 CasADi expression.
        """
        ops, v, ax = self._prepare("SingleTrack.rhs", ax, x=x, u=u, d=d)
        return self._rhs(v["x"], v["u"], v["d"], ax, ops)

    def slip_angles(self, x: Any, delta: Any) -> tuple[Any, Any]:
        """(alpha_F, alpha_R) [rad] at state ``x`` and road-wheel angle ``delta`` [rad]."""
        where = "SingleTrack.slip_angles"
        if is_casadi(x) or is_casadi(delta):
            ops = CASADI
            xx = _as_casadi_column(where, "x", x)
            if not is_casadi(delta):
                delta = _as_casadi_scalar(where, delta, "delta")
        else:
            ops, v, _ = self._prepare(where, None, x=x)
            xx = v["x"]
            delta = _as_float_array(where, "delta", delta)
            _check_finite(where, "delta", delta)
        c = ops.component
        return self._slip(c(xx, VX), c(xx, VY), c(xx, R), delta, ops)

    def normal_loads(self, ax: Any = None) -> tuple[Any, Any]:
        """(F_z,F, F_z,R) [N]: static loads shifted by m a_x h / L; ``ax=None`` (or no load transfer) is static."""
        if ax is not None:
            if is_casadi(ax):
                ax = _as_casadi_scalar("SingleTrack.normal_loads", ax)
            else:
                ax = self._check_ax("SingleTrack.normal_loads", ax)
        return self._loads(ax)

    def axle_forces(self, x: Any, u: Any, ax: Any = None) -> AxleForces:
        """Slip angles, normal loads and the model's lateral tyre forces (without mismatch)."""
        ops, v, ax = self._prepare("SingleTrack.axle_forces", ax, x=x, u=u)
        return self._forces(v["x"], v["u"], ax, ops)

    def lateral_forces(self, x: Any, u: Any, ax: Any = None) -> tuple[Any, Any]:
        """(F_y,F, F_y,R) [N] of the model's tyre (the form chosen at construction), without mismatch.

        These are the forces the mismatch targets dF_y = F_y,meas - F_y,model are computed against.
        """
        f = self.axle_forces(x, u, ax)
        return f.fy_front, f.fy_rear

    def longitudinal_acceleration(self, x: Any, u: Any, d: Any = None, ax: Any = None) -> Any:
        """Body-frame specific force a_x = sum F_x / m = v_x_dot - (r + dr) v_y [m/s^2].

        What an accelerometer measures; the MPC feeds stage k's value to stage k+1's load transfer.
        """
        ops, v, ax = self._prepare("SingleTrack.longitudinal_acceleration", ax, x=x, u=u, d=d)
        return self._body_forces(v["x"], v["u"], v["d"], ax, ops)[0] / self.params.mass

    def lateral_acceleration(self, x: Any, u: Any, d: Any = None, ax: Any = None) -> Any:
        """Body-frame specific force a_y = sum F_y / m = v_y_dot + (r + dr) v_x [m/s^2]."""
        ops, v, ax = self._prepare("SingleTrack.lateral_acceleration", ax, x=x, u=u, d=d)
        return self._body_forces(v["x"], v["u"], v["d"], ax, ops)[1] / self.params.mass

    def step(self, x: Any, u: Any, d: Any, dt: Any, substeps: int = 1, ax: Any = None) -> Any:
        """State after ``dt`` [s] of RK4 (``substeps`` sub-steps) with u, d (``None``: zero) and a_x held,
        plus :meth:`stage_correction` (the per-step dr of the ``"stage"`` placement)."""
        check_step(dt, substeps, "SingleTrack.step")
        ops, v, ax = self._prepare("SingleTrack.step", ax, x=x, u=u, d=d)
        dd = v["d"]
        x_next = rk4_step(lambda xx, uu: self._rhs(xx, uu, dd, ax, ops), v["x"], v["u"], dt, substeps)
        return self._add_correction(x_next, dd, ops)

    def stage_correction(self, d: Any) -> Any:
        """What a prediction step adds after integrating :meth:`rhs`: ``e_r dr`` for the ``"stage"``
        placement (zero for ``"coupling"`` or ``d = None``); a 6-vector (numpy) or 6x1 CasADi column.

        A discretisation that integrates ``rhs`` itself (the MPC's stage map) adds this to its result, so
        that every user of the model places dr the same way."""
        if self.dr_placement == "coupling":
            return ca.DM.zeros(N_STATE, 1) if is_casadi(d) else np.zeros(N_STATE)
        return yaw_rate_stage_correction(d)

    def _add_correction(self, x_next: Any, d: Any, ops: Ops) -> Any:
        if d is None or self.dr_placement == "coupling":
            return x_next
        if ops is CASADI:
            return x_next + ca.vertcat(ca.DM.zeros(R, 1), ops.component(d, DR))
        out = np.array(x_next, dtype=float, copy=True)
        out[..., R] = out[..., R] + np.asarray(d)[..., DR]
        return out

    def _symbols(self, kind: str, with_ax: bool) -> list[Any]:
        if kind not in ("SX", "MX"):
            raise ValueError(f"SingleTrack: kind = {kind!r} is invalid: allowed SX, MX")
        sym = ca.SX.sym if kind == "SX" else ca.MX.sym
        args = [sym("x", N_STATE), sym("u", N_INPUT), sym("d", N_MISMATCH)]
        if with_ax:
            args.append(sym("ax"))
        return args

    def casadi_function(self, kind: str = "SX", with_ax: bool = False) -> ca.Function:
        """``casadi.Function`` ``f(x, u, d) -> xdot`` (``f(x, u, d, ax)`` with ``with_ax``; else static loads)."""
        args = self._symbols(kind, with_ax)
        ax = args[3] if with_ax else None
        xdot = self._rhs(args[0], args[1], args[2], ax, ops_for(args[0]))
        names = ["x", "u", "d"] + (["ax"] if with_ax else [])
        return ca.Function("single_track_rhs", args, [xdot], names, ["xdot"])

    def discrete_function(
        self, dt: float, substeps: int = 1, kind: str = "SX", with_ax: bool = False
    ) -> ca.Function:
        """``casadi.Function`` ``F(x, u, d) -> x_next``: RK4 over ``dt`` [s] in ``substeps`` sub-steps."""
        check_step(dt, substeps, "SingleTrack.discrete_function")
        args = self._symbols(kind, with_ax)
        ax = args[3] if with_ax else None
        d = args[2]
        ops = ops_for(args[0])
        x_next = rk4_step(lambda xx, uu: self._rhs(xx, uu, d, ax, ops), args[0], args[1], float(dt), substeps)
        x_next = self._add_correction(x_next, d, ops)
        names = ["x", "u", "d"] + (["ax"] if with_ax else [])
        return ca.Function("single_track_rk4", args, [x_next], names, ["x_next"])


def yaw_rate_stage_correction(d: Any) -> Any:
    """``e_r dr``: the per-step correction of the ``"stage"`` placement of dr (module docstring), as a
    6-vector (numpy, batch in the leading axes) or a 6x1 CasADi column; zero for ``d = None``."""
    if is_casadi(d):
        col = _as_casadi_column("yaw_rate_stage_correction", "d", d)
        return ca.vertcat(ca.DM.zeros(R, 1), col[DR])
    if d is None:
        return np.zeros(N_STATE)
    dd = _as_float_array("yaw_rate_stage_correction", "d", d)
    out = np.zeros(dd.shape[:-1] + (N_STATE,))
    out[..., R] = dd[..., DR]
    return out


# ----------------------------------------------------------------------------------------------------
# argument coercion helpers
def _as_float_array(where: str, name: str, value: Any) -> np.ndarray:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {name} = {value!r} is invalid: expected real numbers") from None


def _check_finite(where: str, name: str, arr: np.ndarray) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(np.atleast_1d(arr)))[0].tolist()
        raise ValueError(f"{where}: {name} contains NaN or inf (first at index {bad}): {arr!r}")


def _as_casadi_column(where: str, name: str, value: Any) -> Any:
    n, layout = _LAYOUT[name]
    if isinstance(value, (list, tuple)):
        value = ca.vertcat(*value)
    elif not isinstance(value, (ca.SX, ca.MX, ca.DM)):
        arr = _as_float_array(where, name, value)
        if arr.shape != (n,):
            raise ValueError(f"{where}: {name} has shape {arr.shape}, expected ({n},) {layout}")
        _check_finite(where, name, arr)
        value = ca.DM(arr)
    shape = value.shape
    if shape == (1, n) and n != 1:
        value = value.T
    elif shape != (n, 1):
        raise ValueError(f"{where}: {name} has shape {shape}, expected a {n}x1 column {layout}")
    return value


def _as_casadi_scalar(where: str, value: Any, name: str = "ax") -> Any:
    if isinstance(value, (ca.SX, ca.MX, ca.DM)):
        if value.shape != (1, 1):
            raise ValueError(f"{where}: {name} has shape {value.shape}, expected a scalar")
        return value
    arr = _as_float_array(where, name, value)
    if arr.shape != ():
        raise ValueError(f"{where}: {name} has shape {arr.shape}, expected a scalar next to CasADi arguments")
    _check_finite(where, name, arr)
    return float(arr)


# ----------------------------------------------------------------------------------------------------
# steady-state cornering
@dataclass(frozen=True)
class SteadyState:
    """Steady cornering of the single-track model (all rates zero in the body frame).

    Attributes:
        vx: longitudinal speed [m/s] (the requested speed).
        vy: lateral speed [m/s].
        r: yaw rate [rad/s].
        delta: road-wheel angle [rad].
        fx_rear: rear drive force balancing drag and the front tyre's drag component [N].
        ay: lateral acceleration r v_x [m/s^2].
        beta: body sideslip atan(v_y / v_x) [rad].
        alpha_front, alpha_rear: slip angles [rad].
        fy_front, fy_rear: lateral axle forces [N].
        fz_front, fz_rear: normal loads [N].
    """

    vx: float
    vy: float
    r: float
    delta: float
    fx_rear: float
    ay: float
    beta: float
    alpha_front: float
    alpha_rear: float
    fy_front: float
    fy_rear: float
    fz_front: float
    fz_rear: float

    @property
    def state(self) -> np.ndarray:
        """The 6-state at the origin with zero heading."""
        return np.array([0.0, 0.0, 0.0, self.vx, self.vy, self.r])

    @property
    def input(self) -> np.ndarray:
        """``[delta, 0, fx_rear]``."""
        return np.array([self.delta, 0.0, self.fx_rear])


def _check_speed(where: str, speed: Any) -> float:
    try:
        v = float(speed)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: speed = {speed!r} is invalid: expected a number in m/s") from None
    if not (np.isfinite(v) and 0.5 <= v <= 150.0):
        raise ValueError(f"{where}: speed = {speed!r} is invalid: allowed range [0.5, 150] m/s")
    return v


def _solve_steady(
    where: str, model: SingleTrack, vx: float, delta: float | None, ay: float | None
) -> SteadyState:
    """Newton-type solve of v_x_dot = v_y_dot = r_dot = 0 (plus r v_x = a_y when delta is unknown)."""
    from scipy.optimize import root

    p = model.params
    k_us = p.understeer_gradient
    # Linear bicycle initial guess.
    if delta is None:
        r0 = ay / vx
        d0 = p.L * r0 / vx + k_us * ay
    else:
        d0 = delta
        r0 = (vx / p.L) / (1.0 + k_us * vx * vx / p.L) * delta
    vy0 = r0 * (p.l_r - p.mass * p.l_f * vx * vx / (p.L * p.tyre.c_alpha_rear))
    fx0 = float(model._drag(vx))
    scale = np.array([1.0, 0.1, 1e3, 0.01])

    def unpack(z: np.ndarray) -> tuple[float, float, float, float]:
        zz = z * scale[: len(z)]
        return zz[0], zz[1], zz[2], (zz[3] if delta is None else delta)

    def residual(z: np.ndarray) -> np.ndarray:
        vy, r, fx_r, dl = unpack(z)
        x = np.array([0.0, 0.0, 0.0, vx, vy, r])
        u = np.array([dl, 0.0, fx_r])
        # In steady cornering v_x_dot = 0, so the body-frame specific force is a_x = -r v_y.
        xd = model._rhs(x, u, None, -r * vy, NUMPY)
        res = [xd[VX], xd[VY], xd[R] * p.yaw_inertia / p.mass]
        if delta is None:
            res.append(r * vx - ay)
        return np.array(res)

    z0 = np.array([vy0, r0, fx0] + ([d0] if delta is None else [])) / scale[: 3 + (delta is None)]
    sol = root(residual, z0, method="hybr", options={"xtol": 1e-13})
    res = residual(sol.x)
    if not sol.success or not np.all(np.abs(res) < 1e-8):
        what = f"a_y = {ay!r} m/s^2" if delta is None else f"delta = {delta!r} rad"
        raise ValueError(
            f"{where}: no steady state at speed = {vx!r} m/s and {what} (beyond the model's grip or "
            f"not reachable; residual {np.max(np.abs(res)):.3g})"
        )
    vy, r, fx_r, dl = unpack(sol.x)
    x = np.array([0.0, 0.0, 0.0, vx, vy, r])
    f = model._forces(x, np.array([dl, 0.0, fx_r]), -r * vy, NUMPY)
    return SteadyState(
        vx=vx,
        vy=float(vy),
        r=float(r),
        delta=float(dl),
        fx_rear=float(fx_r),
        ay=float(r * vx),
        beta=float(np.arctan2(vy, vx)),
        alpha_front=float(f.alpha_front),
        alpha_rear=float(f.alpha_rear),
        fy_front=float(f.fy_front),
        fy_rear=float(f.fy_rear),
        fz_front=float(f.fz_front),
        fz_rear=float(f.fz_rear),
    )


def steady_state(
    params: VehicleParams, speed: float, delta: float, *, tyre: str = "smooth", load_transfer: bool = True
) -> SteadyState:
    """Steady cornering at longitudinal speed ``speed`` [m/s] and road-wheel angle ``delta`` [rad].

    Solves v_x_dot = v_y_dot = r_dot = 0 of eq. (1) (no mismatch, F_x,F = 0) for v_y, r and the rear
    drive force F_x,R that balances drag; with ``load_transfer`` the loads use a_x = -r v_y.
    Raises ``ValueError`` when no steady state is found (e.g. beyond the grip limit).
    """
    where = "steady_state"
    vx = _check_speed(where, speed)
    try:
        dl = float(delta)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: delta = {delta!r} is invalid: expected a number in rad") from None
    if not (np.isfinite(dl) and abs(dl) < 0.6):
        raise ValueError(f"{where}: delta = {delta!r} is invalid: allowed range (-0.6, 0.6) rad")
    return _solve_steady(where, SingleTrack(params, tyre=tyre, load_transfer=load_transfer), vx, dl, None)


def steady_state_for_lateral_acceleration(
    params: VehicleParams, speed: float, ay: float, *, tyre: str = "smooth", load_transfer: bool = True
) -> SteadyState:
    """Steady cornering at ``speed`` [m/s] with lateral acceleration r v_x = ``ay`` [m/s^2].

    Solves for v_y, r, F_x,R and the road-wheel angle delta; raises ``ValueError`` when the model cannot
    sustain ``ay`` (above roughly mu g).
    """
    where = "steady_state_for_lateral_acceleration"
    vx = _check_speed(where, speed)
    try:
        a = float(ay)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: ay = {ay!r} is invalid: expected a number in m/s^2") from None
    limit = 2.0 * params.tyre.mu * GRAVITY
    if not (np.isfinite(a) and abs(a) < limit):
        raise ValueError(f"{where}: ay = {ay!r} is invalid: allowed range (-{limit:g}, {limit:g}) m/s^2")
    return _solve_steady(where, SingleTrack(params, tyre=tyre, load_transfer=load_transfer), vx, None, a)
