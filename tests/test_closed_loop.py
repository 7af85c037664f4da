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
        return ControlResult(command=self.command, status="open", solve_time=0.0, iterations=0,
                             predicted=np.zeros((0, 0)), fallback=False)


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
    assert "spin" in res.reason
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
