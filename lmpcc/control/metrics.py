"""Metrics of a closed-loop run (vehicle-mpcc.md §10), computed from its log and plant trajectory.

Definitions (SI units; the log columns are documented in :mod:`lmpcc.data.log`):

- ``passed``: the run completed (reached x_end) and the footprint never left the track nor touched an
  obstacle. ``x_first`` [m], ``boundary``, ``side``: CG x at the first violation, what was hit
  (gate/edge/obstacle name) and on which side (``left``/``right``), from the track check.
- ``peak_sideslip`` [rad]: max |beta|, beta = atan2(v_y, v_x), of the true state.
- ``peak_lateral_acceleration`` [m/s^2]: max |a_y| of the true state.
- ``rms_contouring_error`` [m]: sqrt(mean e_Con^2) of the true CG against the reference path
  (e_Con as in :func:`lmpcc.control.path.contouring_lag`, at the projection of the CG).
- ``max_contouring_error`` [m]: max |e_Con|.
- ``min_obstacle_clearance`` [m]: smallest distance between the footprint rectangle and any obstacle
  polygon over the trajectory (:func:`lmpcc.scenarios.geometry.polygon_distance`; 0 when they touch;
  NaN without obstacles).
- ``solve_time_median`` / ``solve_time_p95`` / ``solve_time_max`` [s] over the controller steps.
- ``n_fallbacks``: controller steps whose command was a fallback (failed solve); ``n_steps``.
- ``mean_speed_dlc`` [m/s]: time average of v_x while the CG is inside the manoeuvre section
  (``dlc_span``: first gate entry to last gate exit).
- ``rms_mismatch_fy_front`` / ``rms_mismatch_fy_rear`` [N]: RMS of measured minus the controller
  model's axle lateral force; ``rms_mismatch_r`` [rad/s]: RMS of r_meas(t_{k+1}) minus the model's
  one-step prediction from t_k. NaN when the controller logs no model prediction.
  ``medabs_mismatch_fy_front`` / ``_fy_rear`` [N] / ``_r`` [rad/s]: the median absolute value of the
  same differences. The force bearings carry 5 % outliers and the gyro 1 % (the INS v_y, which enters
  the model's slip angles, has a Gauss-Markov error and no outliers), so the RMS of the measured
  differences is dominated by the outliers; the median shows the model error itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd

from lmpcc.scenarios.geometry import polygon_distance
from lmpcc.scenarios.track_check import footprint_corners

__all__ = [
    "RunMetrics",
    "compute_metrics",
    "dlc_span",
    "mismatch_rms",
    "mismatch_series",
    "scenario_metrics",
]


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of one run; see the module docstring for the definitions and units."""

    passed: bool
    status: str
    reason: str
    t_end: float
    x_reached: float
    x_first: float
    boundary: str | None
    side: str | None
    peak_sideslip: float
    peak_lateral_acceleration: float
    rms_contouring_error: float
    max_contouring_error: float
    min_obstacle_clearance: float
    solve_time_median: float
    solve_time_p95: float
    solve_time_max: float
    n_steps: int
    n_fallbacks: int
    mean_speed_dlc: float
    rms_mismatch_fy_front: float
    rms_mismatch_fy_rear: float
    rms_mismatch_r: float
    medabs_mismatch_fy_front: float = math.nan
    medabs_mismatch_fy_rear: float = math.nan
    medabs_mismatch_r: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-ready apart from NaN, which :func:`lmpcc.io.write_json` turns into null)."""
        return asdict(self)


def _rms(values: np.ndarray) -> float:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v * v))) if v.size else math.nan


def mismatch_series(log: pd.DataFrame) -> dict[str, np.ndarray]:
    """The measurement minus the controller model's prediction per channel (F_y,F, F_y,R [N]; r [rad/s]).

    The r channel pairs the model's one-step prediction made at row k with the measurement at row
    k + 1 (one value fewer); entries where either is missing are NaN.
    """
    return {
        "fy_front": log["meas_fy_front"].to_numpy(float) - log["model_fy_front"].to_numpy(float),
        "fy_rear": log["meas_fy_rear"].to_numpy(float) - log["model_fy_rear"].to_numpy(float),
        "r": log["meas_r"].to_numpy(float)[1:] - log["model_r_next"].to_numpy(float)[:-1],
    }


def mismatch_rms(log: pd.DataFrame) -> dict[str, float]:
    """RMS per channel of :func:`mismatch_series` (NaN entries left out)."""
    return {k: _rms(v) for k, v in mismatch_series(log).items()}


def _nan_stat(values: np.ndarray, fn) -> float:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(fn(v)) if v.size else math.nan


def compute_metrics(
    log: pd.DataFrame,
    *,
    status: str,
    reason: str = "",
    t_end: float | None = None,
    track: Any = None,
    trajectory: pd.DataFrame | None = None,
    reference: Any = None,
    obstacles: Sequence[np.ndarray] = (),
    dlc_span: tuple[float, float] | None = None,
    length: float = 4.8,
    width: float = 1.85,
) -> RunMetrics:
    """Metrics of one run.

    Args:
        log: the run log (:mod:`lmpcc.data.log` columns).
        status, reason, t_end: how the run ended (:data:`lmpcc.control.closed_loop.STATUSES`).
        track: the footprint check (``TrackCheck``: passed, x_first, boundary, side); None = not checked
            (the run then cannot pass).
        trajectory: dense true pose (t, X, Y, psi, vx, vy); default the log's true columns.
        reference: a :class:`lmpcc.control.path.ReferencePath` for the contouring error (None: NaN).
        obstacles: obstacle polygons, each an (n, 2) vertex array [m].
        dlc_span: (x_in, x_out) of the manoeuvre section for the mean speed [m].
        length, width: vehicle footprint [m].
    """
    traj = _pose_trajectory(log, trajectory)
    X, Y, psi = (traj[k].to_numpy(float) for k in ("X", "Y", "psi"))
    vx, vy = traj["vx"].to_numpy(float), traj["vy"].to_numpy(float)

    track_passed = bool(getattr(track, "passed", False)) if track is not None else False
    passed = status == "completed" and track_passed
    x_first = getattr(track, "x_first", None) if track is not None else None
    x_first = math.nan if x_first is None else float(x_first)

    beta = np.arctan2(vy, vx)
    peak_beta = _nan_stat(np.abs(beta), np.max)
    peak_ay = _nan_stat(np.abs(log["true_ay"].to_numpy(float)), np.max)
    rms_con, max_con = _contouring_errors(log, reference)
    clearance = _obstacle_clearance(X, Y, psi, obstacles, length, width)
    st = log["solve_time"].to_numpy(float) if len(log) else np.zeros(0)
    mean_speed = _mean_speed(X, vx, dlc_span)

    nan3 = {"fy_front": math.nan, "fy_rear": math.nan, "r": math.nan}
    mm = mismatch_rms(log) if len(log) else nan3
    med = {k: _nan_stat(np.abs(v), np.median) for k, v in mismatch_series(log).items()} if len(log) else nan3
    return RunMetrics(
        passed=passed,
        status=status,
        reason=reason,
        t_end=float(t_end) if t_end is not None else (float(log["t"].iloc[-1]) if len(log) else 0.0),
        x_reached=_nan_stat(X, np.max),
        x_first=x_first,
        boundary=(getattr(track, "boundary", "") or None) if track is not None else None,
        side=(getattr(track, "side", "") or None) if track is not None else None,
        peak_sideslip=peak_beta,
        peak_lateral_acceleration=peak_ay,
        rms_contouring_error=rms_con,
        max_contouring_error=max_con,
        min_obstacle_clearance=clearance,
        solve_time_median=_nan_stat(st, np.median),
        solve_time_p95=_nan_stat(st, lambda v: np.percentile(v, 95)),
        solve_time_max=_nan_stat(st, np.max),
        n_steps=len(log),
        n_fallbacks=int(log["fallback"].astype(bool).sum()) if len(log) else 0,
        mean_speed_dlc=mean_speed,
        rms_mismatch_fy_front=mm["fy_front"],
        rms_mismatch_fy_rear=mm["fy_rear"],
        rms_mismatch_r=mm["r"],
        medabs_mismatch_fy_front=med["fy_front"],
        medabs_mismatch_fy_rear=med["fy_rear"],
        medabs_mismatch_r=med["r"],
    )


def _pose_trajectory(log: pd.DataFrame, trajectory: pd.DataFrame | None) -> pd.DataFrame:
    """The dense true pose (default the log's true columns), rows without a pose left out."""
    if trajectory is None or len(trajectory) == 0:
        trajectory = pd.DataFrame(
            {k: log[f"true_{k}"].to_numpy(float) for k in ("X", "Y", "psi", "vx", "vy")}
        )
        trajectory["t"] = log["t"].to_numpy(float)
    return trajectory.dropna(subset=["X", "Y", "psi"])


def _contouring_errors(log: pd.DataFrame, reference: Any) -> tuple[float, float]:
    """(RMS, max |e_Con|) [m] of the log's true CG against ``reference`` (NaN without one); each
    projection starts from the previous one's path parameter."""
    if reference is None or not len(log):
        return math.nan, math.nan
    lx, ly = log["true_X"].to_numpy(float), log["true_Y"].to_numpy(float)
    e = []
    theta = None
    for x, y in zip(lx, ly):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        proj = reference.project(float(x), float(y), theta)
        theta = proj.theta
        e.append(proj.e_con)
    e_arr = np.asarray(e)
    return _rms(e_arr), _nan_stat(np.abs(e_arr), np.max)


def _obstacle_clearance(X: np.ndarray, Y: np.ndarray, psi: np.ndarray, obstacles: Sequence[np.ndarray],
                        length: float, width: float) -> float:
    """Smallest footprint-to-obstacle distance [m] over the trajectory (NaN without obstacles or poses)."""
    if not (len(obstacles) and X.size):
        return math.nan
    corners = footprint_corners(X, Y, psi, length, width)  # (n, 4, 2): all samples at once
    return float(min(np.min(polygon_distance(corners, np.asarray(o, float))) for o in obstacles))


def _mean_speed(X: np.ndarray, vx: np.ndarray, span: tuple[float, float] | None) -> float:
    """Mean v_x [m/s] over the samples whose CG x lies in ``span`` (NaN: no span or no sample inside)."""
    if span is None or not X.size:
        return math.nan
    inside = (X >= span[0]) & (X <= span[1])
    return float(np.mean(vx[inside])) if inside.any() else math.nan


def dlc_span(scenario: Any) -> tuple[float, float] | None:
    """(x_in, x_out) of the manoeuvre section: first lane entry to last lane exit [m] (None: no lanes)."""
    lanes = tuple(getattr(scenario, "lanes", ()) or ()) or tuple(getattr(scenario, "gates", ()) or ())
    if not lanes:
        return None
    return float(min(g.x_start for g in lanes)), float(max(g.x_end for g in lanes))


def scenario_metrics(
    result: Any, scenario: Any, *, length: float, width: float, reference: Any = None
) -> RunMetrics:
    """:func:`compute_metrics` of a :class:`lmpcc.control.closed_loop.RunResult` on ``scenario``.

    The contouring error is taken against ``reference`` (default: the shape-preserving arc-length
    spline through the scenario's reference waypoints, as the controllers build it); obstacles and the
    manoeuvre section come from the scenario.
    """
    from lmpcc.control.path import ReferencePath

    if reference is None:
        reference = ReferencePath(scenario.reference_x, scenario.reference_y, method="pchip")
    return compute_metrics(
        result.log,
        status=result.status,
        reason=result.reason,
        t_end=result.t_end,
        track=result.track,
        trajectory=result.trajectory,
        reference=reference,
        obstacles=[o.corners() for o in getattr(scenario, "obstacles", ())],
        dlc_span=dlc_span(scenario),
        length=length,
        width=width,
    )
