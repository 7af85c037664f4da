"""Model-mismatch targets from a run log: what the learned models must add to the nominal single-track model.

The targets are the "algebraic difference between the measurements and the nominal model predictions"
(paper; definitions per ``shared/reference/vehicle-mpcc.md`` §9). For log row k with the state estimate
x_hat_k = [X, Y, psi, v_x, v_y, r]_k (INS pose; v_x, v_y, r from :attr:`TargetOptions.state`) and the
measured actuator values u_k = [delta, F_x,F, F_x,R]_meas,k:

    dF_y,F,k = F_y,F,meas,k - F_y,F,model(alpha_F(x_hat_k, delta_k), F_z,F,k, F_x,F,k)        [N]
    dF_y,R,k = F_y,R,meas,k - F_y,R,model(alpha_R(x_hat_k),          F_z,R,k, F_x,R,k)        [N]
    dr_k     = r_hat_k+1 - Phi_r(x_hat_k, u_k, [dF_y,F,k, dF_y,R,k])                          [rad/s]

- F_y,model is :meth:`lmpcc.vehicle.single_track.SingleTrack.lateral_forces` of ``SingleTrack(params,
  tyre="smooth")``, exactly the tyre function the MPC optimises with, so that the learned mean corrects the
  model the optimiser actually sees.
- **Normal loads as the MPC computes them** (:func:`model_normal_loads`): F_z from the *nominal* model's
  longitudinal specific force at (x_hat_k, u_k) with static loads inside, the value
  :class:`lmpcc.control.ocp.dynamics.StageDynamics` holds over each stage. The measured a_x is not used: a
  learned dF_y is then added to a force evaluated at the loads it was learned at.
- **dr where the model adds it** (option (b) of §9, ``SingleTrack(dr_placement="stage")``): the MPC
  predicts x_k+1 = Phi(x_k, u_k, dF) + e_r dr_k, Phi one RK4 step of length T_k = t_k+1 - t_k with the
  force mismatch held over it. dr_k is the yaw-rate error that remains after the force targets are
  applied, so the model with d = [dF_y,F, dF_y,R, dr] reproduces r_hat_k+1 by construction, and
  d = [true dF, true dr] reproduces the plant's r_k+1 (:func:`true_mismatch`). The actuator values over
  the step follow ``input_profile``: ``"linear"`` (default) interpolates delta and F_x from the
  measurement at k to the one at k+1 -- the MPC's own discretisation, whose states delta, F_x move with
  constant rates over a stage; ``"hold"`` keeps u_k.

State estimate (:attr:`TargetOptions.state`): ``"smoothed"`` (default) runs the robust RTS smoother of
:mod:`lmpcc.estimation.kinematic` over the log's sensor signals (training is offline; the bearings'
outliers stay in the force targets, where the Student-t likelihood is meant to handle them, and out of the
features); ``"logged"`` takes the ``est_*`` columns (the causal estimate the controller had);
``"measured"`` the raw sensor channels (the INS v_y, the gyro with its outliers).

A row gets NaN targets when an input it needs is not finite, v_x is below ``min_speed`` (slip angles
are meaningless at standstill) or the model's a_x would make a normal load non-positive; dr is also NaN in
the last row and where the next row is not the next controller step (a gap). The data-set builder drops
NaN rows and counts them.

**True mismatch.** A simulated log also carries the plant's truth; :func:`true_mismatch` gives the
mismatch a perfect model would have to predict *at the state the controller has* (the estimate):
dF_y,true = F_y,true - F_y,model(x_hat), dr_true = r_true,k+1 - Phi_r(x_hat_k, u_k, dF_y,true,k). A model
is scored against it (``lmpcc evaluate-models``), not only against the noisy targets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from lmpcc.config import check_range
from lmpcc.vehicle.integrators import rk4_step
from lmpcc.vehicle.params import VehicleParams
from lmpcc.vehicle.single_track import MISMATCH_NAMES, R, SingleTrack

__all__ = [
    "INPUT_PROFILES",
    "STATE_SOURCES",
    "TARGET_NAMES",
    "TARGET_UNITS",
    "TRUE_TARGET_NAMES",
    "TargetOptions",
    "compute_targets",
    "estimated_frame",
    "measured_inputs",
    "measured_state",
    "model_normal_loads",
    "one_step_yaw_rate",
    "target_summary",
    "true_mismatch",
]

TARGET_NAMES: tuple[str, ...] = MISMATCH_NAMES
"""Target channels, in the order of the model mismatch d = [dF_y,F, dF_y,R, dr]: ``dfy_front`` [N],
``dfy_rear`` [N], ``dr`` [rad/s]."""

TARGET_UNITS: dict[str, str] = {"dfy_front": "N", "dfy_rear": "N", "dr": "rad/s"}
"""SI unit of each target channel."""

TRUE_TARGET_NAMES: tuple[str, ...] = tuple(f"{n}_true" for n in MISMATCH_NAMES)
"""Columns of :func:`true_mismatch`: the true mismatch at the estimate, per target channel."""

INPUT_PROFILES: tuple[str, ...] = ("linear", "hold")

_STATE_COLUMNS = ("meas_X", "meas_Y", "meas_psi", "meas_vx", "meas_vy", "meas_r")
_INPUT_COLUMNS = ("meas_delta", "meas_fx_front", "meas_fx_rear")


STATE_SOURCES: tuple[str, ...] = ("smoothed", "logged", "measured")
"""Where the state estimate x_hat of the targets and features comes from (module docstring)."""


@dataclass(frozen=True)
class TargetOptions:
    """How the targets are computed.

    Attributes:
        input_profile: actuator values over the one-step yaw-rate prediction: ``"linear"`` (measured
            values interpolated from k to k+1, as the MPC's rate inputs do) or ``"hold"`` (u_k held).
        load_transfer: normal loads from the nominal model's a_x, as the MPC computes them (False:
            static loads).
        min_speed: rows with estimated v_x below this [m/s] get NaN targets.
        substeps: RK4 sub-steps of the one-step prediction (the MPC uses 1).
        state: the state estimate (:data:`STATE_SOURCES`): ``"smoothed"`` (offline RTS smoother,
            default), ``"logged"`` (the logged causal estimate) or ``"measured"`` (raw sensors).
    """

    input_profile: str = "linear"
    load_transfer: bool = True
    min_speed: float = 1.0
    substeps: int = 1
    state: str = "smoothed"

    def __post_init__(self) -> None:
        o = type(self).__name__
        if self.input_profile not in INPUT_PROFILES:
            raise ValueError(
                f"{o}: input_profile = {self.input_profile!r} is invalid: allowed {', '.join(INPUT_PROFILES)}"
            )
        if not isinstance(self.load_transfer, bool):
            raise ValueError(f"{o}: load_transfer = {self.load_transfer!r} is invalid: expected True or False")
        check_range(o, "min_speed", self.min_speed, 0.0, 100.0, low_open=False, unit="m/s")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or not 1 <= self.substeps <= 100:
            raise ValueError(f"{o}: substeps = {self.substeps!r} is invalid: allowed integers 1 to 100")
        if self.state not in STATE_SOURCES:
            raise ValueError(f"{o}: state = {self.state!r} is invalid: allowed {', '.join(STATE_SOURCES)}")


_ESTIMATED = ("vx", "vy", "r")


def estimated_frame(frame: pd.DataFrame, options: TargetOptions | None = None) -> pd.DataFrame:
    """A copy of ``frame`` whose ``meas_vx``, ``meas_vy``, ``meas_r`` hold the state estimate of
    ``options.state`` (module docstring); the sensors' own values move to ``raw_vx``, ``raw_vy``,
    ``raw_r``. Features and targets read the estimate from there, so both see the same state."""
    options = TargetOptions() if options is None else options
    if options.state == "measured" or "raw_vx" in frame.columns:
        return frame
    out = frame.copy()
    for n in _ESTIMATED:
        out[f"raw_{n}"] = frame[f"meas_{n}"]
    if options.state == "logged":
        _columns(frame, tuple(f"est_{n}" for n in _ESTIMATED), "estimated_frame")
        for n in _ESTIMATED:
            out[f"meas_{n}"] = frame[f"est_{n}"]
        return out
    from lmpcc.estimation import smooth

    cols = _columns(frame, ("t", "meas_vx", "meas_vy", "meas_r", "meas_ax", "meas_ay"), "estimated_frame")
    if len(frame) == 0:
        return out
    est = smooth(*cols.T)
    for n in _ESTIMATED:
        out[f"meas_{n}"] = est[n]
    return out


def _columns(frame: pd.DataFrame, names: tuple[str, ...], where: str) -> np.ndarray:
    if not isinstance(frame, pd.DataFrame):
        raise ValueError(f"{where}: log = {type(frame).__name__} is invalid: expected a pandas DataFrame")
    missing = [n for n in names if n not in frame.columns]
    if missing:
        raise ValueError(f"{where}: the log has no column(s) {', '.join(missing)} (see lmpcc.data.log)")
    return np.column_stack([frame[n].to_numpy(dtype=float) for n in names]) if len(frame) else np.zeros((0, len(names)))


def measured_state(frame: pd.DataFrame) -> np.ndarray:
    """State estimate x_hat (n, 6) = measured [X, Y, psi, v_x, v_y, r] of each log row (SI units)."""
    return _columns(frame, _STATE_COLUMNS, "measured_state")


def measured_inputs(frame: pd.DataFrame) -> np.ndarray:
    """The measured actuator values u (n, 3) = [delta [rad], F_x,F [N], F_x,R [N]] of each log row."""
    return _columns(frame, _INPUT_COLUMNS, "measured_inputs")


def model_normal_loads(model: SingleTrack, x: np.ndarray, u: np.ndarray, load_transfer: bool = True):
    """(a_x or None, valid rows) as the MPC computes the loads: the nominal model's longitudinal specific
    force at (x, u) with static loads inside (None: static loads). Rows whose a_x would make a load
    non-positive are invalid."""
    n = len(x)
    if not load_transfer:
        return None, np.ones(n, dtype=bool)
    ax = np.zeros(n)
    ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(u), axis=1)
    if ok.any():
        ax[ok] = model.longitudinal_acceleration(x[ok], u[ok])
    lo, hi = model.ax_range()
    ok &= (ax > lo) & (ax < hi)
    return np.where(ok, ax, 0.0), ok


def compute_targets(
    frame: pd.DataFrame, params: VehicleParams | None = None, options: TargetOptions | None = None
) -> pd.DataFrame:
    """The three mismatch targets of every row of a run log (module docstring for the maths).

    Args:
        frame: run-log frame with the ``meas_*`` columns and ``t``, ``step`` of :mod:`lmpcc.data.log`
            (a frame from :func:`estimated_frame` is used as it is).
        params: the nominal vehicle parameters the MPC uses (default ``VehicleParams()``).
        options: :class:`TargetOptions` (default: smoothed state, linear input profile, model loads).

    Returns:
        Frame with the frame's index and the columns ``dfy_front`` [N], ``dfy_rear`` [N], ``dr`` [rad/s]
        (the targets); ``fy_front_model``, ``fy_rear_model`` [N] (the nominal forces they are measured
        against), ``r_next_model`` [rad/s] (the one-step yaw rate with the force targets applied);
        ``state_vx``, ``state_vy``, ``state_r`` (the estimate used); and, when the log has the plant's
        ``true_*`` columns, :data:`TRUE_TARGET_NAMES` (:func:`true_mismatch`). NaN where undefined.
    """
    where = "compute_targets"
    params = VehicleParams() if params is None else params
    options = TargetOptions() if options is None else options
    if not isinstance(options, TargetOptions):
        raise ValueError(f"{where}: options = {options!r} is invalid: expected TargetOptions")
    model = SingleTrack(params, tyre="smooth", load_transfer=options.load_transfer, dr_placement="stage")
    frame = estimated_frame(frame, options)
    x = measured_state(frame)
    u = measured_inputs(frame)
    fy_meas = _columns(frame, ("meas_fy_front", "meas_fy_rear"), where)
    _columns(frame, ("t", "step"), where)  # the one-step prediction needs them: a named error here
    n = len(x)

    ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(u), axis=1) & (x[:, 3] >= options.min_speed)
    ax_used, ok_ax = model_normal_loads(model, x, u, options.load_transfer)
    ok &= ok_ax

    fy_model = np.full((n, 2), np.nan)
    if ok.any():
        f, r_ = model.lateral_forces(x[ok], u[ok], None if ax_used is None else ax_used[ok])
        fy_model[ok, 0], fy_model[ok, 1] = f, r_
    dfy = fy_meas - fy_model  # NaN propagates from either side

    r_next_model = one_step_yaw_rate(model, frame, x, u, dfy, ax_used, ok, options)
    dr = np.full(n, np.nan)
    dr[:-1] = x[1:, R] - r_next_model[:-1]

    out = {
        TARGET_NAMES[0]: dfy[:, 0],
        TARGET_NAMES[1]: dfy[:, 1],
        TARGET_NAMES[2]: dr,
        "fy_front_model": fy_model[:, 0],
        "fy_rear_model": fy_model[:, 1],
        "r_next_model": r_next_model,
        "state_vx": x[:, 3],
        "state_vy": x[:, 4],
        "state_r": x[:, 5],
    }
    if all(f"true_{c}" in frame.columns for c in ("fy_front", "fy_rear", "r")):
        true_fy = _columns(frame, ("true_fy_front", "true_fy_rear"), where)
        dfy_true = true_fy - fy_model
        r_true = frame["true_r"].to_numpy(dtype=float)
        r_pred_true = one_step_yaw_rate(model, frame, x, u, dfy_true, ax_used, ok, options)
        dr_true = np.full(n, np.nan)
        dr_true[:-1] = r_true[1:] - r_pred_true[:-1]
        out.update(
            {TRUE_TARGET_NAMES[0]: dfy_true[:, 0], TRUE_TARGET_NAMES[1]: dfy_true[:, 1], TRUE_TARGET_NAMES[2]: dr_true}
        )
    return pd.DataFrame(out, index=frame.index)


def true_mismatch(
    frame: pd.DataFrame, params: VehicleParams | None = None, options: TargetOptions | None = None
) -> pd.DataFrame:
    """The true mismatch at the state estimate (module docstring): :data:`TRUE_TARGET_NAMES` columns of a
    simulated log (which has the plant's ``true_*`` columns)."""
    missing = [c for c in ("true_fy_front", "true_fy_rear", "true_r") if c not in frame.columns]
    if missing:
        raise ValueError(f"true_mismatch: the log has no column(s) {', '.join(missing)} (only simulated logs do)")
    return compute_targets(frame, params, options)[list(TRUE_TARGET_NAMES)]


def one_step_yaw_rate(
    model: SingleTrack,
    frame: pd.DataFrame,
    x: np.ndarray,
    u: np.ndarray,
    dfy: np.ndarray,
    ax: np.ndarray | None,
    ok: np.ndarray,
    options: TargetOptions,
) -> np.ndarray:
    """Phi_r(x_k, u_k, [dF_y,F,k, dF_y,R,k, 0]) per row k: the yaw rate at t_k+1 after one RK4 step of
    length t_k+1 - t_k with the force mismatch ``dfy`` (n, 2) and a_x held (NaN where the row, the next
    row's inputs, or the step are not usable; always NaN in the last row)."""
    n = len(x)
    r_next = np.full(n, np.nan)
    if n < 2:
        return r_next
    t = frame["t"].to_numpy(dtype=float)
    step = frame["step"].to_numpy(dtype=float)
    dt = t[1:] - t[:-1]
    nxt = (
        ok[:-1]
        & np.all(np.isfinite(dfy[:-1]), axis=1)
        & np.isfinite(dt)
        & (dt > 0.0)
        & (step[1:] == step[:-1] + 1)
    )
    if options.input_profile == "linear":
        nxt &= np.all(np.isfinite(u[1:]), axis=1)
    idx = np.flatnonzero(nxt)
    if idx.size:
        h = dt[idx]
        u0 = u[idx]
        rate = (u[idx + 1] - u0) / h[:, None] if options.input_profile == "linear" else np.zeros_like(u0)
        d = np.column_stack([dfy[idx], np.zeros(idx.size)])
        axk = None if ax is None else ax[idx]
        r_next[idx] = _predict_yaw_rate(model, x[idx], u0, rate, h, axk, options.substeps, d)
    return r_next


def _predict_yaw_rate(
    model: SingleTrack,
    x0: np.ndarray,
    u0: np.ndarray,
    rate: np.ndarray,
    h: np.ndarray,
    ax: np.ndarray | None,
    substeps: int,
    d: np.ndarray | None = None,
) -> np.ndarray:
    """Yaw rate after one RK4 step per row with mismatch ``d`` (n, 3) held (None: the nominal model),
    inputs moving with constant ``rate`` over the step.

    The augmented state [x (6), u (3)] with derivative [f(x, u, 0, a_x), rate] is integrated over a unit
    time tau in [0, 1] (time t = tau h), so rows of different step lengths h share one vectorised RK4;
    with a zero rate this is exactly :meth:`SingleTrack.step` with u held.
    """
    hh = h[:, None]

    def f(z: np.ndarray, _: Any) -> np.ndarray:
        xdot = model.rhs(z[:, :6], z[:, 6:], d, ax)
        return np.concatenate([xdot, rate], axis=1) * hh

    z1 = rk4_step(f, np.concatenate([x0, u0], axis=1), None, 1.0, substeps)
    return z1[:, R]


def target_summary(targets: pd.DataFrame) -> dict[str, dict[str, float]]:
    """Count, mean, RMS and standard deviation of each target channel (finite values only), and of the
    true mismatch channels when present."""
    out: dict[str, dict[str, float]] = {}
    for name in TARGET_NAMES + tuple(c for c in TRUE_TARGET_NAMES if c in targets.columns):
        v = targets[name].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        out[name] = {
            "n": int(v.size),
            "mean": float(v.mean()) if v.size else math.nan,
            "rms": float(np.sqrt(np.mean(v * v))) if v.size else math.nan,
            "std": float(v.std()) if v.size else math.nan,
        }
    return out
