"""State estimation: the kinematic filter and smoother against the plant's truth, robust to the gyro's
outliers, with no tyre model; the closed loop feeds the estimate to the controller and reports its error."""

from __future__ import annotations

import numpy as np
import pytest

from lmpcc.control.closed_loop import run
from lmpcc.control.pursuit import PursuitController
from lmpcc.estimation import EstimatorParams, KinematicFilter, StateEstimator, filter_signals, smooth
from lmpcc.scenarios import get_scenario
from lmpcc.sim import SensorParams
from lmpcc.sim.factory import make_plant


@pytest.fixture(scope="module")
def lane_change():
    """A short closed-loop double lane change on the high-fidelity plant with the test-vehicle sensors."""
    plant = make_plant("double_track", seed=3)
    scenario = get_scenario("dlc", 50 / 3.6, plant.params)
    ctrl = PursuitController(plant.params, ts=0.05)
    return run(ctrl, plant, scenario, progress=False, estimator="kf")


def _rms(e):
    return float(np.sqrt(np.mean(np.square(e))))


def test_closed_loop_estimate_tracks_the_plant(lane_change):
    f = lane_change.log
    est = lane_change.summary()["estimator"]
    assert est["mode"] == "kf"
    # v_y: below the 0.03 m/s the learning pipeline needs; the raw INS is no better
    assert est["vy_rms"] < 0.03 and est["vy_max"] < 0.1
    assert est["vy_rms"] == pytest.approx(_rms(f["est_vy"] - f["true_vy"]))
    assert est["r_rms"] < 0.01
    assert _rms(f["est_vx"] - f["true_vx"]) < 0.5 * _rms(f["meas_vx"] - f["true_vx"])  # the wheel speed is filtered
    assert lane_change.metadata["sensors"]["vy"]["correlation_time"] > 0


def test_smoother_beats_the_filter_and_removes_gyro_outliers(lane_change):
    f = lane_change.log
    t = f["t"].to_numpy()
    sig = [f[f"meas_{n}"].to_numpy() for n in ("vx", "vy", "r", "ax", "ay")]
    r_true = f["true_r"].to_numpy()
    # add gyro outliers of 8 sigma on every 15th sample
    r_bad = sig[2].copy()
    r_bad[7::15] += 8 * 0.005 * np.where(np.arange(len(r_bad[7::15])) % 2, 1, -1)
    sm = smooth(t, sig[0], sig[1], r_bad, sig[3], sig[4])
    fi = filter_signals(t, sig[0], sig[1], r_bad, sig[3], sig[4])
    assert sm["rejected"] >= 0.8 * len(r_bad[7::15])
    assert _rms(sm["r"] - r_true) < 0.006
    injected = np.arange(7, len(r_bad), 15)
    assert np.max(np.abs(sm["r"] - r_true)[injected]) < 0.02  # the 0.04 rad/s outliers are gone
    assert _rms(sm["vy"] - f["true_vy"]) <= _rms(fi["vy"] - f["true_vy"]) + 1e-4
    assert np.max(np.abs(sm["r"] - r_true)) < np.max(np.abs(r_bad - r_true))


def test_step_filter_equals_the_batch_filter(lane_change):
    f = lane_change.log.iloc[:60]
    cols = [f[c].to_numpy() for c in ("t", "meas_vx", "meas_vy", "meas_r", "meas_ax", "meas_ay")]
    batch = filter_signals(*cols)
    kf = KinematicFilter()
    steps = np.array([kf.update(*(c[k] for c in cols)) for k in range(len(f))])
    np.testing.assert_allclose(steps[:, 1], batch["vy"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(steps[:, 2], batch["r"], rtol=0, atol=1e-12)


def test_modes_and_bad_input():
    class Truth:
        vx, vy, r = 20.0, 0.3, 0.2

    from lmpcc.sim.plant import Measurement

    m = Measurement(0.0, 0, 0, 0, 19.9, 0.25, 0.21, 0, 0, 0, 0, 0, 0, 0)
    assert StateEstimator("ideal").estimate(m, Truth()).vy == 0.3
    assert StateEstimator("raw").estimate(m, Truth()).vy == 0.25
    assert StateEstimator("kf").estimate(m).vy == pytest.approx(0.25)
    with pytest.raises(ValueError, match="mode"):
        StateEstimator("ekf2")
    with pytest.raises(ValueError, match="gate"):
        EstimatorParams(gate=0.5)
    with pytest.raises(ValueError, match="strictly increasing"):
        smooth([0.0, 0.05, 0.05], [1, 1, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0])
    kf = KinematicFilter()
    kf.update(0.0, 20, 0, 0, 0, 0)
    with pytest.raises(ValueError, match="not after"):
        kf.update(0.0, 20, 0, 0, 0, 0)


def test_estimator_uses_no_tyre_model():
    """The estimate follows the kinematics whatever the tyres: a plant with a 30 % weaker front tyre gives
    the same filter equations (only the sensors enter)."""
    import inspect

    import lmpcc.estimation.kinematic as k

    src = inspect.getsource(k)
    assert "fiala" not in src.lower() and "SingleTrack" not in src and "tyres" not in src
    assert SensorParams().vy.outlier_prob == 0.0
