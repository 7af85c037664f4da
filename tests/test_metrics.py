"""Run metrics on hand-made logs whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from lmpcc.control.metrics import compute_metrics, mismatch_rms
from lmpcc.control.path import ReferencePath
from lmpcc.data import log as L
from lmpcc.scenarios import check_footprint, dlc, dlc_ca
from lmpcc.scenarios.geometry import polygon_distance


def _log(n: int, **columns) -> pd.DataFrame:
    data: dict[str, object] = {}
    for col in L.LOG_COLUMNS:
        if col.dtype == "float64":
            data[col.name] = np.zeros(n)
        elif col.dtype == "int64":
            data[col.name] = np.zeros(n, dtype=np.int64)
        elif col.dtype == "bool":
            data[col.name] = np.zeros(n, dtype=bool)
        elif col.dtype == "string":
            data[col.name] = ["ok"] * n
        else:
            data[col.name] = [np.zeros(0)] * n
    data["t"] = 0.05 * np.arange(n)
    data["step"] = np.arange(n)
    for k in ("model_fy_front", "model_fy_rear", "model_r_next"):
        data[k] = np.full(n, np.nan)
    data.update(columns)
    frame = pd.DataFrame(data)[L.column_names()]
    L.validate_log(frame)  # the hand-made log is a valid log
    return frame


def test_kinematic_metrics_of_a_straight_offset_run():
    n = 101
    X = np.linspace(0.0, 100.0, n)
    vx = np.where(X < 50.0, 20.0, 10.0)
    vy = np.where(np.arange(n) == 40, -2.0, 0.5)
    ay = np.sin(np.arange(n))
    ay[17] = -7.5
    solve = np.arange(1, n + 1) * 1e-3
    fallback = np.zeros(n, dtype=bool)
    fallback[[3, 4, 90]] = True
    log = _log(
        n,
        true_X=X,
        true_Y=np.full(n, 0.3),
        true_vx=vx,
        true_vy=vy,
        true_ay=ay,
        solve_time=solve,
        fallback=fallback,
    )
    path = ReferencePath([-50.0, 200.0], [0.0, 0.0])
    m = compute_metrics(log, status="completed", reference=path, dlc_span=(40.0, 70.0))
    assert m.rms_contouring_error == pytest.approx(0.3, abs=1e-9)
    assert m.max_contouring_error == pytest.approx(0.3, abs=1e-9)
    assert m.peak_sideslip == pytest.approx(math.atan2(2.0, 20.0))
    assert m.peak_lateral_acceleration == pytest.approx(7.5)
    assert m.solve_time_median == pytest.approx(0.051)
    assert m.solve_time_p95 == pytest.approx(np.percentile(solve, 95))
    assert m.solve_time_max == pytest.approx(0.101)
    assert m.n_fallbacks == 3 and m.n_steps == n
    inside = (X >= 40.0) & (X <= 70.0)
    assert m.mean_speed_dlc == pytest.approx(vx[inside].mean())
    assert m.x_reached == pytest.approx(100.0)
    # Without a track check a run cannot pass; without a model the mismatch is unknown (NaN).
    assert m.passed is False
    assert math.isnan(m.rms_mismatch_fy_front) and math.isnan(m.rms_mismatch_r)
    assert math.isnan(m.min_obstacle_clearance)


def test_mismatch_pairs_the_one_step_prediction_with_the_next_measurement():
    n = 50
    rng = np.random.default_rng(1)
    r = rng.normal(size=n)
    fy = rng.normal(size=n) * 1000.0
    err = np.where(np.arange(n) % 2 == 0, 200.0, -200.0)
    model_r = np.full(n, np.nan)
    model_r[:-1] = r[1:] - 0.01  # predicted r_{k+1} from row k, 0.01 rad/s too low
    model_r[10] = np.nan  # a step without a prediction is left out
    log = _log(
        n,
        meas_r=r,
        meas_fy_front=fy,
        model_fy_front=fy - err,
        meas_fy_rear=fy,
        model_fy_rear=fy + 50.0,
        model_r_next=model_r,
    )
    mm = mismatch_rms(log)
    assert mm["fy_front"] == pytest.approx(200.0)
    assert mm["fy_rear"] == pytest.approx(50.0)
    assert mm["r"] == pytest.approx(0.01)
    m = compute_metrics(log, status="completed")
    assert m.rms_mismatch_r == pytest.approx(0.01)
    assert m.medabs_mismatch_fy_front == pytest.approx(200.0) and m.medabs_mismatch_r == pytest.approx(0.01)
    # One gross outlier moves the RMS, not the median absolute mismatch.
    log.loc[7, "meas_fy_rear"] += 1e4
    m2 = compute_metrics(log, status="completed")
    assert m2.rms_mismatch_fy_rear > 1000.0 and m2.medabs_mismatch_fy_rear == pytest.approx(50.0)


def test_polygon_distance_and_footprint():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert polygon_distance(sq, sq + [3.0, 0.0]) == pytest.approx(2.0)
    assert polygon_distance(sq, sq + [0.5, 0.5]) == 0.0
    # Corner to corner along the diagonal: distance sqrt(2) * 0.5.
    assert polygon_distance(sq, sq + [1.5, 1.5]) == pytest.approx(math.sqrt(0.5))
    # A rotated square overlapping only through its corner is detected (no separating axis).
    diamond = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], dtype=float) * 0.75 + [1.5, 0.5]
    assert polygon_distance(sq, diamond) == 0.0
    assert polygon_distance(sq, diamond + [0.5, 0.0]) == pytest.approx(0.25)


def test_dlc_ca_clearance_and_failure_location_from_the_track_check():
    sc = dlc_ca(1.85, 15.0)
    o1 = sc.obstacles[0]
    # Straight along the lane-1 centreline: the car drives into O1 (failure at its rear face).
    X = np.linspace(sc.start.X, o1.x_min + 1.0, 400)
    traj = pd.DataFrame({"t": np.arange(X.size) * 0.01, "X": X, "Y": 0.0, "psi": 0.0, "vx": 15.0, "vy": 0.0})
    n = 20
    log = _log(n, true_X=np.linspace(X[0], X[-1], n))
    track = check_footprint(sc, X, np.zeros_like(X), np.zeros_like(X), 4.8, 1.85)
    m = compute_metrics(
        log,
        status="completed",
        track=track,
        trajectory=traj,
        obstacles=[o.corners() for o in sc.obstacles],
        length=4.8,
        width=1.85,
    )
    assert not m.passed and m.min_obstacle_clearance == 0.0
    assert m.boundary is not None and "O1" in m.boundary
    assert o1.x_min - 2.4 < m.x_first <= o1.x_min - 2.4 + np.diff(X)[0]
    # Stopping 3 m short of O1: clearance is the gap between the bumper and the obstacle face.
    stop = X <= o1.x_min - 2.4 - 3.0
    m2 = compute_metrics(
        log,
        status="completed",
        track=check_footprint(sc, X[stop], 0 * X[stop], 0 * X[stop], 4.8, 1.85),
        trajectory=traj[stop],
        obstacles=[o.corners() for o in sc.obstacles],
        length=4.8,
        width=1.85,
    )
    assert m2.min_obstacle_clearance == pytest.approx(o1.x_min - (X[stop].max() + 2.4), abs=1e-9)
    assert m2.passed


def test_contouring_error_along_the_dlc_reference_and_status_gates_passing():
    sc = dlc(1.85, 15.0)
    path = ReferencePath(sc.reference_x, sc.reference_y)
    theta = np.linspace(path.theta_start, path.theta_end, 300)
    X, Y = path.position(theta)
    psi = path.heading(theta)
    n = theta.size
    # 0.2 m left of the path everywhere: e_Con = +0.2 m (left is positive).
    log = _log(
        n, true_X=X - 0.2 * np.sin(psi), true_Y=Y + 0.2 * np.cos(psi), true_psi=psi, true_vx=np.full(n, 15.0)
    )
    # The first 5 m of the run-up are on the track, so the track check passes on them.
    first = X < sc.start.X + 5.0
    track = check_footprint(sc, X[first], Y[first], psi[first], 4.8, 1.85)
    m = compute_metrics(log, status="completed", track=track, reference=path)
    assert m.rms_contouring_error == pytest.approx(0.2, abs=1e-4)
    assert track.passed and m.passed and m.boundary is None and math.isnan(m.x_first)
    assert compute_metrics(log, status="loss_of_control", track=track).passed is False
    assert compute_metrics(log, status="timeout", track=track).passed is False
