"""Closed loop on the real double-track plant: timing, logging, endings, fallbacks, failures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmpcc.control.closed_loop import FaultInjector, run
from lmpcc.control.controller import ControlResult
from lmpcc.control.pursuit import PursuitController, PursuitParams
from lmpcc.data import log as L
from lmpcc.scenarios import get_scenario
from lmpcc.sim import ActuatorCommand, DoubleTrackPlant


@pytest.fixture(scope="module")
def plant():
    return DoubleTrackPlant()


class OpenLoop:
    """Test controller: a fixed command from step ``start`` on, the pursuit controller before."""

    name = "open_loop"

    def __init__(self, vehicle, start: int, command: ActuatorCommand):
        self.inner = PursuitController(vehicle)
        self.start, self.command, self.k = start, command, 0

    def reset(self, scenario, measurement):
        self.k = 0
        self.inner.reset(scenario, measurement)

    def solve(self, measurement, t):
        self.k += 1
        if self.k <= self.start:
            return self.inner.solve(measurement, t)
        return ControlResult(
            command=self.command,
            status="open",
            solve_time=0.0,
            iterations=0,
            predicted=np.zeros((0, 0)),
            fallback=False,
        )


def test_pursuit_passes_a_slow_dlc_and_the_log_is_complete(plant):
    sc = get_scenario("dlc", 35 / 3.6, plant.params)
    res = run(PursuitController(plant.params), plant, sc, ts=0.05, progress=False)
    assert res.status == "completed" and res.passed, res.track
    log = res.log
    L.validate_log(log)
    # One row per controller step at T_s, the plant sampled every check_dt for the track check.
    np.testing.assert_allclose(np.diff(log["t"]), 0.05, atol=1e-9)
    np.testing.assert_allclose(np.diff(res.trajectory["t"]), 0.01, atol=1e-9)
    assert len(res.trajectory) == 5 * len(log) + 1
    # It stopped right after x_end: the last logged state is before it, the final plant state beyond.
    assert log["true_X"].iloc[-1] < sc.x_end <= res.trajectory["X"].iloc[-1]
    # The controller saw noisy measurements, not the truth.
    assert np.std(log["meas_vx"] - log["true_vx"]) > 0.01
    assert log["fallback"].sum() == 0 and (log["status"] == "ok").all()
    assert res.metadata["scenario"] == "dlc" and res.metadata["status"] == "completed"
    summary = res.summary()
    assert summary["passed"] is True and summary["n_steps"] == len(log) and summary["track"]["passed"] is True


def test_injected_solver_failures_are_flagged_and_the_run_continues(plant):
    sc = get_scenario("dlc", 35 / 3.6, plant.params)
    ctrl = FaultInjector(PursuitController(plant.params), fail_steps=[40, 41, 42])
    res = run(ctrl, plant, sc, progress=False, t_max=3.0)
    log = res.log
    assert res.status == "timeout" and len(log) == 60
    assert log.index[log["fallback"]].tolist() == [40, 41, 42]
    assert (log.loc[40:42, "status"] == "injected_failure").all()
    # A fallback holds the last good command.
    for k in (40, 41, 42):
        assert log.loc[k, "cmd_delta"] == log.loc[39, "cmd_delta"]
        assert log.loc[k, "cmd_fx_rear"] == log.loc[39, "cmd_fx_rear"]


def test_terminal_controller_failure_ends_the_run_failed(plant):
    sc = get_scenario("dlc-ca", 40 / 3.6, plant.params)
    ctrl = FaultInjector(PursuitController(plant.params), fail_steps=[5], mode="raise")
    res = run(ctrl, plant, sc, progress=False)
    assert res.status == "failed" and not res.passed
    assert "injected controller failure at step 5" in res.reason
    assert len(res.log) == 6 and res.log["status"].iloc[-1].startswith("failed")
    assert math.isnan(res.log["cmd_delta"].iloc[-1])
    assert res.t_end == pytest.approx(5 * 0.05)
    L.validate_log(res.log)


def test_plant_failure_ends_the_run_with_loss_of_control(plant):
    sc = get_scenario("dlc", 90 / 3.6, plant.params)
    # Locked rear axle with some steering at 90 km/h: the car spins.
    ctrl = OpenLoop(plant.params, start=10, command=ActuatorCommand(0.15, 0.0, -6000.0))
    res = run(ctrl, plant, sc, progress=False)
    assert res.status == "loss_of_control" and not res.passed
    assert "spin" in res.reason and res.summary()["status"] == "loss_of_control"
    t_fail = float(res.reason.split("t = ")[1].split(" s")[0])
    assert 0.5 < t_fail < 3.0 and res.t_end == pytest.approx(t_fail, abs=1e-6)
    # The log holds the steps before the failure; the trajectory reaches the failing time.
    assert res.log["t"].iloc[-1] < t_fail <= res.log["t"].iloc[-1] + 0.05 + 1e-9
    assert np.abs(res.trajectory["vy"] / res.trajectory["vx"]).max() > 0.3
    L.validate_log(res.log)


def test_bad_arguments_are_named(plant):
    sc = get_scenario("dlc", 50 / 3.6, plant.params)
    with pytest.raises(ValueError, match="not a multiple of check_dt"):
        run(PursuitController(plant.params), plant, sc, ts=0.05, check_dt=0.03, progress=False)
    with pytest.raises(ValueError, match="t_max"):
        run(PursuitController(plant.params), plant, sc, t_max=-1.0, progress=False)
    with pytest.raises(ValueError, match="FaultInjector.mode"):
        FaultInjector(PursuitController(plant.params), [1], mode="explode")
    with pytest.raises(ValueError, match="PursuitParams.lookahead_min"):
        PursuitParams(lookahead_min=-1.0)


# --- oracle prediction model ------------------------------------------------------------------------


def _cornering_and_braking_state(plant):
    from lmpcc.sim import PlantInitialState

    plant.reset(PlantInitialState(vx=20.0))
    for k in range(40):
        plant.step(ActuatorCommand(0.04 + 0.001 * k, -1500.0, 800.0), 0.05)
    truth = plant.true_state()
    return truth, truth.state[:6], truth.state[[10, 11, 12]]


def test_oracle_predicts_the_plant_better_than_the_single_track(plant):
    import casadi as ca

    from lmpcc.control.oracle import OracleModel, OracleOptions
    from lmpcc.vehicle.single_track import SingleTrack

    truth, x6, u3 = _cornering_and_braking_state(plant)
    plant_xdot = np.asarray(plant.model.rhs(truth.state, np.array(truth.command)))[:6]
    oracle = OracleModel(plant.config)
    nominal = SingleTrack(plant.params)
    for model in (oracle, OracleModel(plant.config, OracleOptions(newton_steps=2, load_passes=2))):
        xdot = model.rhs(x6, u3, None, float(truth.ax))
        err = np.abs(xdot - plant_xdot)[3:]
        err_st = np.abs(nominal.rhs(x6, u3, None, float(truth.ax)) - plant_xdot)[3:]
        # v_y_dot and r_dot (the lateral dynamics the mismatch models learn) are several times closer.
        assert err[1] < 0.3 * err_st[1] and err[2] < 0.3 * err_st[2], (err, err_st)
        fyf, fyr = model.lateral_forces(x6, u3, float(truth.ax))
        assert fyf == pytest.approx(truth.fy_front, rel=0.01) and fyr == pytest.approx(
            truth.fy_rear, rel=0.01
        )
    # The same function serves CasADi symbols (what the MPCC builds its NLP from).
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    f = ca.Function("f", [xs, us], [oracle.rhs(xs, us, None, None)])
    np.testing.assert_allclose(np.asarray(f(x6, u3)).ravel(), oracle.rhs(x6, u3), rtol=1e-12)
    # The mismatch d enters exactly as in the single-track model (forces in the derivative, dr per stage).
    d = np.array([300.0, -200.0, 0.01])
    np.testing.assert_allclose(
        oracle.rhs(x6, u3, d) - oracle.rhs(x6, u3),
        nominal.rhs(x6, u3, d) - nominal.rhs(x6, u3),
        rtol=1e-9,
        atol=1e-12,
    )
    np.testing.assert_array_equal(oracle.stage_correction(d), nominal.stage_correction(d))
    fzf, fzr = oracle.normal_loads(-2.0)
    assert fzf + fzr == pytest.approx(plant.params.mass * 9.81)
    assert fzf == pytest.approx(nominal.normal_loads(-2.0)[0])


def test_oracle_axle_forces_track_the_plant_in_a_slalom(plant):
    from lmpcc.control.oracle import OracleModel
    from lmpcc.sim import PlantInitialState
    from lmpcc.vehicle.single_track import SingleTrack

    oracle, nominal = OracleModel(plant.config), SingleTrack(plant.params)
    plant.reset(PlantInitialState(vx=28.0))
    err_o, err_st = [], []
    for k in range(60):
        plant.step(ActuatorCommand(0.06 * math.sin(math.pi * 0.05 * k), 0.0, 600.0), 0.05)
        tr = plant.true_state()
        x6, u3 = tr.state[:6], tr.state[[10, 11, 12]]
        for model, err in ((oracle, err_o), (nominal, err_st)):
            f, r = model.lateral_forces(x6, u3, tr.ax)
            err.append((tr.fy_front - float(f), tr.fy_rear - float(r)))
    rms_o = np.sqrt(np.mean(np.square(err_o), axis=0))
    rms_st = np.sqrt(np.mean(np.square(err_st), axis=0))
    assert np.all(rms_o < 0.25 * rms_st), (rms_o, rms_st)


def test_oracle_mpcc_runs_in_the_loop_and_refuses_other_plants(plant):
    from lmpcc.control.oracle import OracleOptions, oracle_controller
    from lmpcc.control.params import MPCCParams

    with pytest.raises(ValueError, match="double-track"):
        oracle_controller(object())
    with pytest.raises(ValueError, match="OracleOptions.newton_steps"):
        OracleOptions(newton_steps=-1)
    sc = get_scenario("dlc", 50 / 3.6, plant.params)
    ctrl = oracle_controller(plant, params=MPCCParams(horizon=10, n_prob=5))
    res = run(ctrl, plant, sc, t_max=0.25, progress=False)
    log = res.log
    assert res.status == "timeout" and len(log) == 5
    assert (~log["fallback"]).all() and log["predicted_nx"].iloc[0] == 10
    # The controller's model is the oracle: its force prediction is logged for the mismatch metric.
    assert np.all(np.isfinite(log["model_fy_front"])) and np.all(np.isfinite(log["model_r_next"]))
    assert res.metadata["controller"] == "oracle"
