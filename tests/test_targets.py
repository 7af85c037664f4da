"""Mismatch targets and features: zero on the nominal model's own log, recovery of a known force error,
one feature function for numpy and CasADi.

``synthetic_log`` (also used by test_dataset.py and test_train_cli.py) simulates the nominal single-track
model -- optionally with a known additive mismatch d(x, u) and sensor noise with outliers -- and writes the
result as a run log of the :mod:`lmpcc.data.log` schema, through the public APIs only.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pandas as pd
import pytest

from lmpcc.data.features import DEFAULT_FEATURES, FeatureSpec, feature_function, features, features_from_log
from lmpcc.data.log import RunLog, column_names, validate_log
from lmpcc.data.targets import TARGET_NAMES, TargetOptions, compute_targets, estimated_frame
from lmpcc.vehicle.params import VehicleParams
from lmpcc.vehicle.single_track import SingleTrack

PARAMS = VehicleParams()
MEAS = TargetOptions(state="measured")  # the logged state as it is (the synthetic logs are exact)


def known_mismatch(x: np.ndarray, u: np.ndarray, ax: np.ndarray | float | None = None) -> np.ndarray:
    """A structural mismatch: front axle 12 % weaker than the model, a rear force growing with r [N]."""
    fy_f, _ = SingleTrack(PARAMS).lateral_forces(x, u, ax)
    d_f = -0.12 * fy_f
    d_r = 600.0 * np.tanh(np.asarray(x)[..., 5] / 0.2)
    return np.stack([d_f, d_r, np.zeros_like(d_f)], axis=-1)


def synthetic_log(
    n_steps: int = 120,
    ts: float = 0.05,
    speed: float = 20.0,
    *,
    amplitude: float = 0.06,
    mismatch=None,
    noise: bool = False,
    outlier_prob: float = 0.05,
    profile: str = "linear",
    substeps: int = 20,
    seed: int = 0,
    scenario: str = "dlc",
    speed_kmh: float | None = None,
    noisy: tuple[str, ...] = ("fy_front", "fy_rear", "r", "vx", "vy"),
) -> RunLog:
    """Simulate the nominal model (+ ``mismatch(x, u, ax)``) under a steering sweep and log it.

    The actuators reach their commands with ``profile`` ``"linear"`` (ramp from u_k to u_k+1 over the step,
    integrated with ``substeps`` midpoint-held RK4 sub-steps) or ``"hold"`` (u_k held, one RK4 step).
    a_x (loads and the logged accelerometer) is the nominal model's specific force at the step start with
    static loads inside, as the MPC computes it.
    Noise (on the channels in ``noisy``): sigma 150 N on F_y with ``outlier_prob`` outliers of +-(5-15) sigma,
    0.005 rad/s on r with a fifth of that rate, 0.05 m/s on v_x and 0.014 m/s on v_y (INS) without.
    """
    rng = np.random.default_rng(seed)
    model = SingleTrack(PARAMS)
    t = np.arange(n_steps + 1) * ts
    # Steering sweep with growing amplitude and frequency; a brake pulse and rear drive against drag.
    env = np.minimum(1.0, t / (0.6 * t[-1]))
    delta = amplitude * env * np.sin(2.0 * np.pi * (0.3 + 0.4 * t / t[-1]) * t)
    fx_f = np.where((t > 0.3 * t[-1]) & (t < 0.45 * t[-1]), -2500.0, 0.0)
    fx_r = np.full_like(t, 450.0)
    u = np.column_stack([delta, fx_f, fx_r])

    def dfun(xx, uu, axx):
        return None if mismatch is None else mismatch(xx, uu, axx)

    x = np.zeros((n_steps + 1, 6))
    x[0] = [0.0, 0.0, 0.0, speed, 0.0, 0.0]
    ax = np.zeros(n_steps + 1)
    for k in range(n_steps + 1):
        a = float(model.longitudinal_acceleration(x[k], u[k]))
        ax[k] = a
        if k == n_steps:
            break
        if profile == "hold":
            x[k + 1] = model.step(x[k], u[k], dfun(x[k], u[k], a), ts, 1, ax=a)
        else:
            xs = x[k]
            h = ts / substeps
            for j in range(substeps):
                um = u[k] + (j + 0.5) / substeps * (u[k + 1] - u[k])
                xs = model.step(xs, um, dfun(xs, um, a), h, 1, ax=a)
            x[k + 1] = xs
    fy_f, fy_r = model.lateral_forces(x, u, ax)
    if mismatch is not None:
        d = mismatch(x, u, ax)
        fy_f, fy_r = fy_f + d[:, 0], fy_r + d[:, 1]
    ay = np.array([float(model.lateral_acceleration(x[k], u[k], dfun(x[k], u[k], ax[k]), ax[k])) for k in range(len(t))])

    true = {"X": x[:, 0], "Y": x[:, 1], "psi": x[:, 2], "vx": x[:, 3], "vy": x[:, 4], "r": x[:, 5], "ax": ax,
            "ay": ay, "delta": delta, "fx_front": fx_f, "fx_rear": fx_r, "fy_front": fy_f, "fy_rear": fy_r}
    meas = {k: v.copy() for k, v in true.items()}
    if noise:
        # the test vehicle's sensors (lmpcc.sim.sensors defaults): bearings with outliers, a gyro with a few,
        # wheel speed and INS velocity without (the INS error drawn white here)
        rates = {"fy_front": outlier_prob, "fy_rear": outlier_prob, "r": outlier_prob / 5, "vx": 0.0, "vy": 0.0}
        for name, sigma in (("fy_front", 150.0), ("fy_rear", 150.0), ("r", 0.005), ("vx", 0.05), ("vy", 0.014)):
            if name not in noisy:
                continue
            e = sigma * rng.standard_normal(len(t))
            hit = rng.random(len(t)) < rates[name]
            e[hit] += rng.choice([-1.0, 1.0], hit.sum()) * rng.uniform(5.0, 15.0, hit.sum()) * sigma
            meas[name] = meas[name] + e
    n = len(t)
    frame = pd.DataFrame({"t": t, "step": np.arange(n)})
    for k, v in true.items():
        frame[f"true_{k}"] = v
    frame["true_beta"] = np.arctan2(x[:, 4], x[:, 3])
    for k, v in meas.items():
        frame[f"meas_{k}"] = v
    for k in ("X", "Y", "psi", "vx", "vy", "r"):
        frame[f"est_{k}"] = meas[k]
    frame["cmd_delta"], frame["cmd_fx_front"], frame["cmd_fx_rear"] = delta, fx_f, fx_r
    frame["predicted"] = [np.zeros(0)] * n
    frame["predicted_nx"] = 0
    for c in ("model_fy_front", "model_fy_rear", "model_r_next"):
        frame[c] = math.nan
    frame["status"], frame["solve_time"], frame["iterations"], frame["fallback"] = "synthetic", 0.0, 0, False
    frame = frame[column_names()]
    validate_log(frame)
    meta = {"scenario": scenario, "controller": "open-loop sweep", "plant": "single-track (synthetic)",
            "speed_kmh": speed * 3.6 if speed_kmh is None else speed_kmh, "ts": ts}
    return RunLog(frame=frame, metadata=meta)


# ----------------------------------------------------------------------------------------------------
def test_targets_vanish_on_the_nominal_models_own_log_hold_profile():
    log = synthetic_log(profile="hold")
    tg = compute_targets(log.frame, PARAMS, TargetOptions(input_profile="hold", state="measured"))
    assert list(tg.columns[:3]) == list(TARGET_NAMES)
    assert np.max(np.abs(tg["dfy_front"])) < 1e-6
    assert np.max(np.abs(tg["dfy_rear"])) < 1e-6
    dr = tg["dr"].to_numpy()
    assert np.isnan(dr[-1]) and np.all(np.isfinite(dr[:-1]))
    assert np.max(np.abs(dr[:-1])) < 1e-10
    # The manoeuvre is not trivial: the model forces and yaw rate are large.
    assert np.max(np.abs(tg["fy_front_model"])) > 3000.0
    assert np.max(np.abs(log.frame["meas_r"])) > 0.2


def test_targets_vanish_with_linear_inputs_up_to_the_rk4_error():
    log = synthetic_log(profile="linear")
    tg = compute_targets(log.frame, PARAMS, MEAS)  # default: linear profile
    assert np.max(np.abs(tg["dfy_front"])) < 1e-6
    assert np.nanmax(np.abs(tg["dr"])) < 1e-4
    # Holding u_k instead is visibly wrong on a steering ramp: the profile matters.
    held = compute_targets(log.frame, PARAMS, TargetOptions(input_profile="hold", state="measured"))
    assert np.nanmax(np.abs(held["dr"])) > 20 * np.nanmax(np.abs(tg["dr"]))


def test_targets_recover_a_known_additive_force_error_and_dr_is_what_is_left():
    log = synthetic_log(mismatch=known_mismatch)
    f = log.frame
    tg = compute_targets(f, PARAMS, MEAS)
    x = f[[f"meas_{n}" for n in ("X", "Y", "psi", "vx", "vy", "r")]].to_numpy()
    u = f[["meas_delta", "meas_fx_front", "meas_fx_rear"]].to_numpy()
    d = known_mismatch(x, u, f["meas_ax"].to_numpy())
    np.testing.assert_allclose(tg["dfy_front"], d[:, 0], atol=1e-6)
    np.testing.assert_allclose(tg["dfy_rear"], d[:, 1], atol=1e-6)
    assert np.max(np.abs(d[:, 0])) > 300.0 and np.max(np.abs(d[:, 1])) > 300.0
    # The log's only mismatch is in the forces: once the force targets are applied over the step (as the
    # MPC applies the learned means), no yaw-rate error is left for dr (up to the held-d / RK4 error).
    got = tg["dr"].to_numpy()[:-1]
    model = SingleTrack(PARAMS)
    ax = np.array([float(model.longitudinal_acceleration(x[k], u[k])) for k in range(len(x))])
    nominal_err = []
    for k in range(len(x) - 1):
        xs = x[k]
        for j in range(50):
            um = u[k] + (j + 0.5) / 50 * (u[k + 1] - u[k])
            xs = model.step(xs, um, None, 0.05 / 50, 1, ax=ax[k])
        nominal_err.append(x[k + 1, 5] - xs[5])
    nominal_err = np.array(nominal_err)
    assert np.max(np.abs(nominal_err)) > 5e-3  # the nominal model's own one-step yaw error is large
    # (what is left comes from holding d over the step while the log's force error moves with the state)
    assert np.sqrt(np.mean(got**2)) < 0.2 * np.sqrt(np.mean(nominal_err**2))


def test_dr_adds_where_the_model_adds_it():
    """(b) of vehicle-mpcc.md §9: with the targets as d, SingleTrack.step reproduces r_k+1 exactly."""
    log = synthetic_log(mismatch=known_mismatch, profile="hold")
    f = log.frame
    opts = TargetOptions(input_profile="hold", state="measured")
    tg = compute_targets(f, PARAMS, opts)
    x = f[[f"meas_{n}" for n in ("X", "Y", "psi", "vx", "vy", "r")]].to_numpy()
    u = f[["meas_delta", "meas_fx_front", "meas_fx_rear"]].to_numpy()
    model = SingleTrack(PARAMS)
    d = tg[list(TARGET_NAMES)].to_numpy()
    for k in (5, 40, 90):
        ax = float(model.longitudinal_acceleration(x[k], u[k]))
        without = model.step(x[k], u[k], np.r_[d[k, :2], 0.0], 0.05, ax=ax)
        with_dr = model.step(x[k], u[k], d[k], 0.05, ax=ax)
        assert with_dr[5] == pytest.approx(x[k + 1, 5], abs=1e-12)
        assert abs(without[5] - x[k + 1, 5]) == pytest.approx(abs(d[k, 2]), abs=1e-12)


def test_targets_nan_for_invalid_rows_and_gaps():
    f = synthetic_log(n_steps=20).frame.copy()
    f.loc[5, "meas_vy"] = np.nan
    f.loc[9, "meas_vx"] = 0.5  # below min_speed
    f.loc[14, "meas_fy_rear"] = np.nan
    f = f.drop(index=17)  # a gap: row 16's next row is step 18
    tg = compute_targets(f, PARAMS, MEAS)
    assert tg.index.equals(f.index)
    target_cols = ["dfy_front", "dfy_rear", "dr", "fy_front_model", "fy_rear_model", "r_next_model"]
    assert tg.loc[5, target_cols].isna().all() and tg.loc[9, target_cols].isna().all()
    assert np.isfinite(tg.loc[14, "dfy_front"]) and np.isnan(tg.loc[14, "dfy_rear"])
    # row 4 -> 5: r_5 is finite, so dr_4 is defined; row 16 -> 18 is a gap.
    assert np.isfinite(tg.loc[4, "dr"]) and np.isnan(tg.loc[16, "dr"]) and np.isfinite(tg.loc[15, "dr"])


def test_target_options_and_bad_logs_raise_clear_errors():
    with pytest.raises(ValueError, match="input_profile"):
        TargetOptions(input_profile="cubic")
    with pytest.raises(ValueError, match="min_speed"):
        TargetOptions(min_speed=-1.0)
    f = synthetic_log(n_steps=5).frame.drop(columns=["meas_fy_front"])
    with pytest.raises(ValueError, match="meas_fy_front"):
        compute_targets(f, PARAMS)


# ----------------------------------------------------------------------------------------------------
def test_features_same_function_for_numpy_and_casadi():
    rng = np.random.default_rng(1)
    x = np.column_stack([rng.normal(size=(6, 3)), 15 + 5 * rng.random(6), rng.normal(0, 0.5, 6), rng.normal(0, 0.3, 6)])
    u = np.column_stack([rng.normal(0, 0.1, 6), -1000 * rng.random(6), 1000 * rng.random(6)])
    z = features(x, u, PARAMS)
    assert z.shape == (6, len(DEFAULT_FEATURES))
    fn = feature_function(PARAMS)
    for i in range(6):
        np.testing.assert_allclose(np.asarray(fn(x[i], u[i])).ravel(), z[i], rtol=1e-13, atol=1e-13)
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    expr = features(xs, us, PARAMS, FeatureSpec(("alpha_rear", "vx", "beta")))
    assert expr.shape == (3, 1)
    f2 = ca.Function("f", [xs, us], [expr])
    np.testing.assert_allclose(np.asarray(f2(x[0], u[0])).ravel(), features(x[0], u[0], PARAMS, FeatureSpec(("alpha_rear", "vx", "beta"))))
    # Physical meaning of the default order [alpha_F, alpha_R, r, delta, FxF, FxR].
    a_f, a_r = SingleTrack(PARAMS).slip_angles(x, u[:, 0])
    np.testing.assert_allclose(z[:, 0], a_f)
    np.testing.assert_allclose(z[:, 1], a_r)
    np.testing.assert_allclose(z[:, 2:], np.column_stack([x[:, 5], u]))


def test_features_from_log_marks_nonfinite_rows():
    f = synthetic_log(n_steps=10).frame.copy()
    f.loc[3, "meas_delta"] = np.nan
    z = features_from_log(f, PARAMS)
    assert np.isnan(z[3]).all() and np.isfinite(np.delete(z, 3, axis=0)).all()


def test_feature_spec_validation():
    assert FeatureSpec().dim == 6
    with pytest.raises(ValueError, match="'slip'"):
        FeatureSpec(("vx", "slip"))
    with pytest.raises(ValueError, match="more than once"):
        FeatureSpec(("vx", "vx"))
    with pytest.raises(ValueError, match="shape"):
        features(np.zeros(5), np.zeros(3))


def test_smoothed_state_reduces_the_errors_in_variables_of_a_noisy_vy():
    log = synthetic_log(mismatch=known_mismatch, noise=True, noisy=("vy", "r"), seed=4)
    f = log.frame
    true_x = f[[f"true_{n}" for n in ("X", "Y", "psi", "vx", "vy", "r")]].to_numpy()
    true_u = f[["true_delta", "true_fx_front", "true_fx_rear"]].to_numpy()
    d = known_mismatch(true_x, true_u, f["true_ax"].to_numpy())
    err = {}
    for state in ("measured", "smoothed"):
        tg = compute_targets(f, PARAMS, TargetOptions(state=state))
        err[state] = float(np.sqrt(np.nanmean((tg["dfy_front"] - d[:, 0]) ** 2)))
        z = features_from_log(f, PARAMS, options=TargetOptions(state=state))
        assert np.isfinite(z).all()
        # the true mismatch at the estimate is reported beside the targets
        assert np.isfinite(tg["dfy_front_true"]).all()
    assert err["smoothed"] < 0.7 * err["measured"], err
    # The estimate replaces v_x, v_y, r only; the sensors' own values are kept beside it.
    est = estimated_frame(f)
    pd.testing.assert_series_equal(est["meas_fy_front"], f["meas_fy_front"])
    np.testing.assert_array_equal(est["raw_vy"], f["meas_vy"])
    assert not np.allclose(est["meas_vy"], f["meas_vy"])
    with pytest.raises(ValueError, match="state"):
        TargetOptions(state="kalman")


def test_true_mismatch_added_to_the_model_reproduces_the_plants_one_step_states():
    """On the high-fidelity plant (exact sensors, so the estimate is the truth): with d = [true dF_y, true dr]
    the prediction model's step lands on the plant's next yaw rate, and the force part alone removes most of
    the nominal model's one-step v_y error."""
    from lmpcc.control.closed_loop import run
    from lmpcc.control.pursuit import PursuitController
    from lmpcc.scenarios import get_scenario
    from lmpcc.sim.factory import make_plant

    plant = make_plant("double_track", noise=False)
    scenario = get_scenario("dlc", 55 / 3.6, plant.params)
    f = run(PursuitController(plant.params, ts=0.05), plant, scenario, progress=False, estimator="raw").log
    opts = TargetOptions(state="measured")
    tg = compute_targets(f, plant.params, opts)
    model = SingleTrack(plant.params)
    x = f[[f"meas_{n}" for n in ("X", "Y", "psi", "vx", "vy", "r")]].to_numpy()
    u = f[["meas_delta", "meas_fx_front", "meas_fx_rear"]].to_numpy()
    d_true = tg[["dfy_front_true", "dfy_rear_true", "dr_true"]].to_numpy()
    err_r_nom, err_r, err_vy_nom, err_vy = [], [], [], []
    busy = np.flatnonzero(np.abs(x[:-1, 5]) > 0.02)  # the lane changes, not the straight run-up
    for k in busy[::2]:
        ax = float(model.longitudinal_acceleration(x[k], u[k]))
        xs_nom, xs = x[k].copy(), x[k].copy()
        for j in range(20):  # the targets' linear actuator profile, finely sub-stepped
            um = u[k] + (j + 0.5) / 20 * (u[k + 1] - u[k])
            xs_nom = model.step(xs_nom, um, None, 0.05 / 20, ax=ax)
            xs = model.step(xs, um, np.r_[d_true[k, :2], 0.0], 0.05 / 20, ax=ax)
        xs[5] += d_true[k, 2]
        err_r_nom.append(x[k + 1, 5] - xs_nom[5])
        err_r.append(x[k + 1, 5] - xs[5])
        err_vy_nom.append(x[k + 1, 4] - xs_nom[4])
        err_vy.append(x[k + 1, 4] - xs[4] + 0.0)
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    assert rms(err_r_nom) > 2e-3  # the nominal model errs visibly on the plant
    assert rms(err_r) < 0.05 * rms(err_r_nom)  # true dF + true dr: the next yaw rate (up to sub-stepping)
    assert rms(err_vy) < 0.5 * rms(err_vy_nom)
