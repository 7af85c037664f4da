"""commonroad multi-body adapter: BMW parameters, mild manoeuvre vs the nominal model, failures (kept short)."""

import logging
import math

import numpy as np
import pytest

from lmpcc.sim import ActuatorCommand, Plant, PlantFailure, PlantInitialState, SensorParams
from lmpcc.sim.commonroad import (
    CommonRoadParams,
    CommonRoadPlant,
    commonroad_parameters,
    commonroad_vehicle_params,
)
from lmpcc.vehicle.single_track import SingleTrack

V60 = 60 / 3.6


@pytest.fixture(scope="module")
def plant():
    return CommonRoadPlant(CommonRoadParams(sensors=SensorParams.noise_free()))


def test_bmw_vehicle_params():
    p = commonroad_parameters(2)
    v = commonroad_vehicle_params(2)
    assert v.mass == pytest.approx(1093.3, abs=0.1) and v.yaw_inertia == pytest.approx(1791.6, abs=0.1)
    assert (v.l_f, v.l_r) == pytest.approx((1.156, 1.423), abs=1e-3)
    assert (v.width, v.length, v.wheel_radius) == pytest.approx((1.61, 4.508, 0.344))
    # Fiala fitted to the model's MF at static load: C_alpha = |p_ky1| F_z, mu = p_dy1
    fz_f = p.m_s * 9.81 * p.b / (p.a + p.b) + p.m_uf * 9.81
    assert v.tyre.c_alpha_front == pytest.approx(21.92 * fz_f, rel=1e-9)
    assert v.tyre.mu == pytest.approx(1.0489)


def test_steering_rate_limit_is_raised_and_logged(caplog):
    with caplog.at_level(logging.INFO, logger="lmpcc.sim.commonroad"):
        pl = CommonRoadPlant(CommonRoadParams(sensors=SensorParams.noise_free()))
    assert pl.steering_rate_limit == (0.4, 1.0)
    assert pl.p.steering.v_max == 1.0 and pl.p.steering.v_min == -1.0
    assert any("steering-rate limit raised from 0.4 to 1" in r.getMessage() for r in caplog.records)
    assert isinstance(pl, Plant)


def test_mild_sinusoid_matches_the_nominal_model(plant):
    plant.reset(PlantInitialState(vx=V60))
    model = SingleTrack(plant.params, tyre="exact")
    x = np.array([0.0, 0.0, 0.0, V60, 0.0, 0.0])
    r_plant, r_model = [], []
    for k in range(40):
        delta = plant.true_state().delta
        x = model.step(x, np.array([delta, 0.0, 0.0]), None, 0.05, substeps=10)
        m = plant.step(ActuatorCommand(0.03 * math.sin(2 * math.pi * 0.5 * k * 0.05), 0.0, 0.0), 0.05)
        r_plant.append(m.r)
        r_model.append(x[5])
    r_plant, r_model = np.array(r_plant), np.array(r_model)
    assert np.corrcoef(r_plant, r_model)[0, 1] > 0.97
    assert np.max(r_plant) == pytest.approx(np.max(r_model), rel=0.15)
    assert r_plant[np.argmax(np.abs(r_model))] * np.max(r_model) > 0
    # the recomputed axle forces balance the lateral acceleration (no tyre force is missing)
    tr = plant.true_state()
    total = tr.fy_front * math.cos(tr.delta) + tr.fx_front * math.sin(tr.delta) + tr.fy_rear
    assert total == pytest.approx(plant.params.mass * tr.ay, rel=1e-6, abs=1e-3)
    assert abs(tr.vx - V60) < 0.3


def test_violent_manoeuvre_ends_in_plant_failure(plant):
    plant.reset(PlantInitialState(vx=25.0))
    with pytest.raises(PlantFailure) as info:
        for k in range(60):
            plant.step(ActuatorCommand(0.25 * math.sin(2 * math.pi * 0.7 * k * 0.05), 0.0, 0.0), 0.05)
    e = info.value
    assert 0.3 < e.t < 3.0
    assert e.reason.split(":")[0] in ("spin", "divergence", "model failure", "non-finite state")
    assert "vx" in e.state and "beta" in e.state
    with pytest.raises(PlantFailure):
        plant.step(ActuatorCommand(0.0, 0.0, 0.0), 0.05)


def test_braking_maps_to_a_deceleration(plant):
    plant.reset(PlantInitialState(vx=20.0))
    m = plant.step(ActuatorCommand(0.0, -3000.0, -1000.0), 0.5)
    # F = -4000 N after the 0.1 s force lag -> about -3.6 m/s^2 on 1093 kg
    assert m.ax == pytest.approx(-4000.0 / plant.params.mass, rel=0.1)
    assert m.fx_front + m.fx_rear == pytest.approx(-4000.0, rel=0.1)


def test_bad_configuration():
    with pytest.raises(ValueError, match="vehicle_id"):
        CommonRoadParams(vehicle_id=4)
    with pytest.raises(ValueError, match="CommonRoadParams.step"):
        CommonRoadParams(step=0.01)
