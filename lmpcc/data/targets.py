"""Model-mismatch targets from a run log: what the learned models must add to the nominal single-track model.

The targets are the "algebraic difference between the measurements and the nominal model predictions"
(paper; definitions per ``shared/reference/vehicle-mpcc.md`` §9). For log row k with the state estimate
x_hat_k = [X, Y, psi, v_x, v_y, r]_meas,k and the measured actuator values u_k = [delta, F_x,F, F_x,R]_meas,k:

    dF_y,F,k = F_y,F,meas,k - F_y,F,model(alpha_F(x_hat_k, delta_k), F_z,F(a_x,k), F_x,F,k)      [N]
    dF_y,R,k = F_y,R,meas,k - F_y,R,model(alpha_R(x_hat_k),          F_z,R(a_x,k), F_x,R,k)      [N]
    dr_k     = r_meas,k+1   - r_hat_k+1|k                                                       [rad/s]

- F_y,model is :meth:`lmpcc.vehicle.single_track.SingleTrack.lateral_forces` of ``SingleTrack(params,
  tyre="smooth")``, i.e. exactly the tyre function the MPC optimises with, so that the learned mean corrects
  the model the optimiser actually sees. The normal loads use the measured a_x (longitudinal load transfer).
- r_hat_k+1|k is the yaw rate after one RK4 step of the *nominal* model (d = 0) of length
  T_k = t_k+1 - t_k from x_hat_k, with a_x held at a_x,k. The actuator values over the step follow
  ``input_profile``: ``"linear"`` (default) interpolates delta and F_x linearly from the measurement at k to
  the one at k+1 -- the MPC's own discretisation, whose states delta, F_x move with constant rates over a
  stage; ``"hold"`` keeps u_k constant (zero-order hold).

Optional pre-filter (``state_median``): training is offline, so the state estimate may be smoothed
non-causally. A centred running median over ``state_median`` samples of the measured v_x, v_y and r
(per log, NaN-aware) reduces the errors-in-variables effect of a noisy v_y: a slip-angle error n_alpha
enters the features *and* the force targets (as -C_alpha n_alpha, several hundred newtons for
sigma_vy = 0.05 m/s), so a model fitted on raw estimates partly learns the estimator noise. The force
and yaw-rate measurements themselves are not filtered (outliers are the likelihood's job). Default 1
(off), which is the paper's raw-data definition.

A row gets NaN targets when an input it needs is not finite, v_x is below ``min_speed`` (slip angles
are meaningless at standstill) or a_x would make a normal load non-positive; dr is also NaN in the last
row and where the next row is not the next controller step (a gap). The data-set builder drops NaN rows
and counts them.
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
    "TARGET_NAMES",
    "TargetOptions",
    "compute_targets",
    "measured_inputs",
    "measured_state",
    "smooth_state",
    "target_summary",
]

TARGET_NAMES: tuple[str, ...] = MISMATCH_NAMES
"""Target channels, in the order of the model mismatch d = [dF_y,F, dF_y,R, dr]: ``dfy_front`` [N],
``dfy_rear`` [N], ``dr`` [rad/s]."""

INPUT_PROFILES: tuple[str, ...] = ("linear", "hold")

_STATE_COLUMNS = ("meas_X", "meas_Y", "meas_psi", "meas_vx", "meas_vy", "meas_r")
_INPUT_COLUMNS = ("meas_delta", "meas_fx_front", "meas_fx_rear")


@dataclass(frozen=True)
class TargetOptions:
    """How the targets are computed.

    Attributes:
        input_profile: actuator values over the one-step yaw-rate prediction: ``"linear"`` (measured
            values interpolated from k to k+1, as the MPC's rate inputs do) or ``"hold"`` (u_k held).
        load_transfer: use the measured a_x for the normal loads (False: static loads).
        min_speed: rows with measured v_x below this [m/s] get NaN targets.
        substeps: RK4 sub-steps of the one-step prediction (the MPC uses 1).
        state_median: window (odd number of samples, 1 = off) of the centred running median applied to
            the measured v_x, v_y, r before targets and features (module docstring).
    """

    input_profile: str = "linear"
    load_transfer: bool = True
    min_speed: float = 1.0
    substeps: int = 1
    state_median: int = 1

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
        w = self.state_median
        if isinstance(w, bool) or not isinstance(w, int) or not 1 <= w <= 101 or w % 2 == 0:
            raise ValueError(f"{o}: state_median = {w!r} is invalid: allowed odd integers 1 to 101")


_FILTERED = ("meas_vx", "meas_vy", "meas_r")


def smooth_state(frame: pd.DataFrame, window: int) -> pd.DataFrame:
    """A copy of ``frame`` with the centred running median of ``window`` samples on the measured v_x, v_y, r
    (NaN-aware: a window's finite values; ``window`` 1 returns the frame unchanged)."""
    if window <= 1:
        return frame
    _columns(frame, _FILTERED, "smooth_state")
    out = frame.copy()
    for c in _FILTERED:
        out[c] = frame[c].astype(float).rolling(window, center=True, min_periods=1).median().to_numpy()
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
    """Measured actuator values u (n, 3) = [delta [rad], F_x,F [N], F_x,R [N]] of each log row."""
    return _columns(frame, _INPUT_COLUMNS, "measured_inputs")


def compute_targets(
    frame: pd.DataFrame, params: VehicleParams | None = None, options: TargetOptions | None = None
) -> pd.DataFrame:
    """The three mismatch targets of every row of a run log (module docstring for the maths).

    Args:
        frame: run-log frame with the ``meas_*`` columns and ``t``, ``step`` of :mod:`lmpcc.data.log`.
        params: the nominal vehicle parameters the MPC uses (default ``VehicleParams()``).
        options: :class:`TargetOptions` (default: linear input profile, load transfer on).

    Returns:
        Frame with the frame's index and the columns ``dfy_front`` [N], ``dfy_rear`` [N], ``dr`` [rad/s]
        (the targets) and ``fy_front_model``, ``fy_rear_model`` [N], ``r_next_model`` [rad/s] (the nominal
        predictions they are measured against); NaN where undefined (module docstring).
    """
    where = "compute_targets"
    params = VehicleParams() if params is None else params
    options = TargetOptions() if options is None else options
    if not isinstance(options, TargetOptions):
        raise ValueError(f"{where}: options = {options!r} is invalid: expected TargetOptions")
    model = SingleTrack(params, tyre="smooth", load_transfer=options.load_transfer)
    frame = smooth_state(frame, options.state_median)
    x = measured_state(frame)
    u = measured_inputs(frame)
    other = _columns(frame, ("meas_fy_front", "meas_fy_rear", "meas_ax", "t", "step"), where)
    fy_meas, ax, t, step = other[:, 0:2], other[:, 2], other[:, 3], other[:, 4]
    n = len(x)

    lo, hi = model.ax_range()
    ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(u), axis=1) & (x[:, 3] >= options.min_speed)
    if options.load_transfer:
        ok &= np.isfinite(ax) & (ax > lo) & (ax < hi)
    ax_used = np.where(ok, ax, 0.0) if options.load_transfer else None

    fy_model = np.full((n, 2), np.nan)
    if ok.any():
        f, r_ = model.lateral_forces(x[ok], u[ok], None if ax_used is None else ax_used[ok])
        fy_model[ok, 0], fy_model[ok, 1] = f, r_
    dfy = fy_meas - fy_model  # NaN propagates from either side

    # One-step prediction k -> k+1 needs row k valid, row k+1's inputs and yaw rate, a positive step.
    r_next_model = np.full(n, np.nan)
    dr = np.full(n, np.nan)
    if n >= 2:
        dt = t[1:] - t[:-1]
        nxt = (
            ok[:-1]
            & np.isfinite(dt)
            & (dt > 0.0)
            & (step[1:] == step[:-1] + 1)
            & np.isfinite(x[1:, R])
        )
        if options.input_profile == "linear":
            nxt &= np.all(np.isfinite(u[1:]), axis=1)
        idx = np.flatnonzero(nxt)
        if idx.size:
            h = dt[idx]
            u0 = u[idx]
            rate = (u[idx + 1] - u0) / h[:, None] if options.input_profile == "linear" else np.zeros_like(u0)
            axk = None if ax_used is None else ax_used[idx]
            r_pred = _predict_yaw_rate(model, x[idx], u0, rate, h, axk, options.substeps)
            r_next_model[idx] = r_pred
            dr[idx] = x[idx + 1, R] - r_pred

    return pd.DataFrame(
        {
            TARGET_NAMES[0]: dfy[:, 0],
            TARGET_NAMES[1]: dfy[:, 1],
            TARGET_NAMES[2]: dr,
            "fy_front_model": fy_model[:, 0],
            "fy_rear_model": fy_model[:, 1],
            "r_next_model": r_next_model,
        },
        index=frame.index,
    )


def _predict_yaw_rate(
    model: SingleTrack,
    x0: np.ndarray,
    u0: np.ndarray,
    rate: np.ndarray,
    h: np.ndarray,
    ax: np.ndarray | None,
    substeps: int,
) -> np.ndarray:
    """Yaw rate after one nominal RK4 step per row, inputs moving with constant ``rate`` over the step.

    The augmented state [x (6), u (3)] with derivative [f(x, u, 0, a_x), rate] is integrated over a unit
    time tau in [0, 1] (time t = tau h), so rows of different step lengths h share one vectorised RK4;
    with a zero rate this is exactly :meth:`SingleTrack.step` with u held.
    """
    hh = h[:, None]

    def f(z: np.ndarray, _: Any) -> np.ndarray:
        xdot = model.rhs(z[:, :6], z[:, 6:], None, ax)
        return np.concatenate([xdot, rate], axis=1) * hh

    z1 = rk4_step(f, np.concatenate([x0, u0], axis=1), None, 1.0, substeps)
    return z1[:, R]


def target_summary(targets: pd.DataFrame) -> dict[str, dict[str, float]]:
    """Count, mean, RMS and standard deviation of each target channel (finite values only)."""
    out: dict[str, dict[str, float]] = {}
    for name in TARGET_NAMES:
        v = targets[name].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        out[name] = {
            "n": int(v.size),
            "mean": float(v.mean()) if v.size else math.nan,
            "rms": float(np.sqrt(np.mean(v * v))) if v.size else math.nan,
            "std": float(v.std()) if v.size else math.nan,
        }
    return out
