"""Actuator-lag compensation of the MPCC: the command inverts the plant's first-order lags."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmpcc.control.closed_loop import run
from lmpcc.control.controller import MPCCController, lag_compensated_command
from lmpcc.control.params import MPCCParams
from lmpcc.scenarios import get_scenario
from lmpcc.sim import actuator_lags
from lmpcc.simulation import make_controller, make_plant
from lmpcc.vehicle.single_track import SingleTrack


def _lag(a0: float, command: float, tau: float, ts: float, steps: int = 20000) -> float:
    """Explicit Euler of a' = (c - a) / tau, fine enough to be the exact lag to 1e-4."""
    a, h = a0, ts / steps
    for _ in range(steps):
        a += h * (command - a) / tau
    return a


@pytest.mark.parametrize("tau", [0.02, 0.05, 0.1])
def test_the_command_brings_the_lag_to_the_target_in_one_stage(tau):
    c = lag_compensated_command(0.12, 0.03, tau, 0.05)
    assert _lag(0.03, c, tau, 0.05) == pytest.approx(0.12, abs=1e-4)
    # overdriving: the command lies beyond the target in the direction of motion
    assert c > 0.12


def test_no_lag_sends_the_plan():
    assert lag_compensated_command(0.12, 0.03, 0.0, 0.05) == 0.12


@pytest.mark.parametrize("field", ["steer_lag", "fx_lag"])
def test_negative_lags_are_refused_by_name(field):
    with pytest.raises(ValueError, match=field):
        MPCCParams(**{field: -0.01})


def test_controllers_get_the_plant_lags():
    plant = make_plant("highfidelity")
    assert actuator_lags(plant) == (plant.config.actuators.steer_tau, plant.config.actuators.fx_tau)
    for name in ("mpcc", "oracle"):
        c = make_controller(name, plant)
        assert (c.params.steer_lag, c.params.fx_lag) == actuator_lags(plant)
    assert actuator_lags(object()) == (0.0, 0.0)


def test_compensated_steering_follows_the_plan_on_the_lagged_plant():
    """The plan's steering at t + T_s is where the plant's lagged steering arrives (within the rate limit)."""
    plant = make_plant("highfidelity")
    steer, fx = actuator_lags(plant)
    scenario = get_scenario("dlc", 50 / 3.6, plant.params)
    errors = {}
    for lag in (0.0, steer):
        ctrl = MPCCController(SingleTrack(plant.params, tyre="smooth"), MPCCParams(steer_lag=lag, fx_lag=fx))
        res = run(ctrl, plant, scenario, ts=0.05, t_max=7.5, progress=False)
        log = res.log
        nx = int(log["predicted_nx"][0])
        planned = np.array([np.asarray(p).reshape(-1, nx)[1, 7] for p in log["predicted"]])
        actual_next = np.asarray(log["true_delta"])[1:]
        errors[lag] = float(np.sqrt(np.mean((planned[:-1] - actual_next) ** 2)))
    # uncompensated, the 50 ms lag leaves the steering behind the plan; compensated it arrives
    assert errors[steer] < 0.3 * errors[0.0]
    assert math.degrees(errors[steer]) < 0.2
