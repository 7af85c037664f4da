"""Double-track plant: agreement with the nominal single-track model, limits, actuators, wheels, failures."""

import math

import casadi as ca
import numpy as np
import pytest

from lmpcc import config
from lmpcc.sim import (
    ActuatorCommand,
    ActuatorParams,
    DoubleTrack,
    DoubleTrackParams,
    DoubleTrackPlant,
    Measurement,
    Plant,
    PlantFailure,
    PlantInitialState,
    SensorParams,
)
from lmpcc.sim import double_track as dtm
from lmpcc.vehicle import single_track as st
from lmpcc.vehicle.params import GRAVITY, VehicleParams

V60 = 60 / 3.6
VEH = VehicleParams()


@pytest.fixture(scope="module")
def plant():
    return DoubleTrackPlant(DoubleTrackParams(sensors=SensorParams.noise_free()))


def corner(plant, delta, v=V60, t_end=8.0, ramp=1.0, ts=0.05):
    """Ramp the steering to ``delta`` and hold it with a speed controller; return the final truth."""
    plant.reset(PlantInitialState(vx=v))
    for k in range(int(round(t_end / ts))):
        tr = plant.true_state()
        # feed-forward of resistance and of the steady-state -m r v_y term, plus a speed P-term
        fxr = float(plant.model.resistance(tr.vx)) - VEH.mass * tr.r * tr.vy + 3000.0 * (v - tr.vx)
        plant.step(ActuatorCommand(delta * min(1.0, k * ts / ramp), 0.0, fxr), ts)
    return plant.true_state()


def test_satisfies_the_plant_protocol(plant):
    assert isinstance(plant, Plant)
    m = plant.reset(PlantInitialState(vx=15.0))
    assert isinstance(m, Measurement) and m.t == 0.0 and m.vx == pytest.approx(15.0)
    assert plant.params is plant.config.vehicle


@pytest.mark.parametrize("g", [0.15, 0.3])
def test_linear_range_agrees_with_single_track(plant, g):
    ss = st.steady_state_for_lateral_acceleration(VEH, V60, g * GRAVITY, tyre="exact")
    tr = corner(plant, ss.delta)
    nominal = st.steady_state(VEH, tr.vx, ss.delta, tyre="exact")
    assert tr.r == pytest.approx(nominal.r, rel=0.05)
    assert tr.fy_front == pytest.approx(nominal.fy_front, rel=0.05)
    assert tr.fy_rear == pytest.approx(nominal.fy_rear, rel=0.05)
    assert abs(tr.ay / GRAVITY - g) < 0.03


def test_near_the_limit_the_plant_differs_from_single_track(plant):
    ss = st.steady_state_for_lateral_acceleration(VEH, V60, 0.85 * GRAVITY, tyre="exact")
    tr = corner(plant, ss.delta)
    nominal = st.steady_state(VEH, tr.vx, ss.delta, tyre="exact")
    rel = max(abs(tr.fy_rear / nominal.fy_rear - 1), abs(tr.fy_front / nominal.fy_front - 1), abs(tr.r / nominal.r - 1))
    assert rel > 0.05
    # lateral load transfer unloads the inner wheels
    assert tr.fz[0] < tr.fz[1] and tr.fz[2] < tr.fz[3]


def test_casadi_and_numpy_engines_agree():
    cfg = DoubleTrackParams(sensors=SensorParams.noise_free())
    a, b = DoubleTrackPlant(cfg), DoubleTrackPlant(config.replace(cfg, engine="numpy"))
    for p in (a, b):
        p.reset(PlantInitialState(vx=18.0))
        p.step(ActuatorCommand(0.05, -1500.0, 800.0), 0.03)
    np.testing.assert_allclose(a.true_state().state, b.true_state().state, rtol=1e-10, atol=1e-9)
    assert a.true_state().fy_front == pytest.approx(b.true_state().fy_front, rel=1e-9)


def test_rhs_is_symbolic_and_batched():
    model = DoubleTrack()
    x0 = model.initial_state(PlantInitialState(vx=20.0, r=0.1, vy=-0.2, delta=0.03))
    u = np.array([0.05, -500.0, 300.0])
    f = model.casadi_rhs()
    np.testing.assert_allclose(np.array(f(x0, u)).ravel(), model.rhs(x0, u), rtol=1e-12, atol=1e-9)
    batch = np.stack([x0, x0 * 1.01])
    out = model.rhs(batch, u)
    assert out.shape == (2, dtm.N_STATE)
    np.testing.assert_allclose(out[0], model.rhs(x0, u))
    jac = ca.Function("J", [f.mx_in(0), f.mx_in(1)], [ca.jacobian(f(f.mx_in(0), f.mx_in(1)), f.mx_in(0))])
    assert np.all(np.isfinite(np.array(jac(x0, u))))


def test_discrete_function_matches_the_plant():
    cfg = DoubleTrackParams(sensors=SensorParams.noise_free())
    plant = DoubleTrackPlant(cfg)
    plant.reset(PlantInitialState(vx=20.0, r=0.05))
    x0 = plant.true_state().state.copy()
    u = np.array([0.04, -300.0, 600.0])
    plant.step(ActuatorCommand(*u), 0.05)
    F = plant.model.discrete_function(0.05, 50)
    np.testing.assert_allclose(np.array(F(x0, u)).ravel(), plant.true_state().state, rtol=1e-10, atol=1e-8)
    with pytest.raises(ValueError, match="params.step"):
        plant.model.discrete_function(0.05, 5)


def test_cruise_initial_state_is_an_equilibrium(plant):
    plant.reset(PlantInitialState(vx=20.0))
    x0 = plant.true_state().state.copy()
    plant.step(ActuatorCommand(0.0, 0.0, x0[dtm.FXR]), 0.5)
    x1 = plant.true_state().state
    assert x1[dtm.VX] == pytest.approx(20.0, abs=1e-3)
    np.testing.assert_allclose(x1[dtm.OMEGA_FL: dtm.OMEGA_RR + 1], x0[dtm.OMEGA_FL: dtm.OMEGA_RR + 1], rtol=1e-4)
    assert plant.true_state().X == pytest.approx(10.0, rel=1e-4)


def test_actuator_lags_rate_and_range_limits(plant):
    lim = VEH.limits
    plant.reset(PlantInitialState(vx=20.0))
    plant.step(ActuatorCommand(0.3, 0.0, 0.0), 0.1)
    # steering: rate-limited at 1 rad/s at first (the lag would ask for 6 rad/s)
    assert plant.true_state().delta == pytest.approx(lim.steer_rate_max * 0.1, rel=1e-6)
    plant.reset(PlantInitialState(vx=20.0))
    plant.step(ActuatorCommand(2.0, 0.0, 0.0), 3.0)
    assert plant.true_state().delta == pytest.approx(lim.steer_max, abs=1e-6)
    # small steering step: pure first-order lag tau = 0.05 s
    plant.reset(PlantInitialState(vx=20.0))
    plant.step(ActuatorCommand(0.01, 0.0, 0.0), 0.05)
    assert plant.true_state().delta == pytest.approx(0.01 * (1 - math.exp(-1)), rel=1e-3)
    # longitudinal force: lag tau = 0.1 s, and the front axle cannot drive
    plant.reset(PlantInitialState(vx=20.0, fx_rear=0.0))
    plant.step(ActuatorCommand(0.0, -2000.0, 1000.0), 0.1)
    s = plant.true_state().state
    assert s[dtm.FXF] == pytest.approx(-2000.0 * (1 - math.exp(-1)), rel=1e-3)
    assert s[dtm.FXR] == pytest.approx(1000.0 * (1 - math.exp(-1)), rel=1e-3)
    plant.reset(PlantInitialState(vx=20.0, fx_rear=0.0))
    plant.step(ActuatorCommand(0.0, 3000.0, 1e5), 2.0)
    s = plant.true_state().state
    assert s[dtm.FXF] == pytest.approx(0.0, abs=1e-6)
    assert s[dtm.FXR] == pytest.approx(lim.fx_rear_drive_max, rel=1e-6)
    # rate limit: a huge brake step ramps at fx_rate_max
    plant.reset(PlantInitialState(vx=20.0))
    plant.step(ActuatorCommand(0.0, -8000.0, 0.0), 0.02)
    assert plant.true_state().state[dtm.FXF] == pytest.approx(-lim.fx_rate_max * 0.02, rel=1e-6)


def test_wheel_forces_follow_the_commanded_axle_forces(plant):
    plant.reset(PlantInitialState(vx=20.0))
    plant.step(ActuatorCommand(0.0, -3000.0, -1000.0), 1.0)
    tr = plant.true_state()
    # F_x = T / R_w less the torque that decelerates the wheels' spin inertia (omega_dot = a_x / R_w)
    inertia = 2 * plant.config.wheel_inertia * tr.ax / VEH.wheel_radius**2
    assert tr.fx_front == pytest.approx(-3000.0 - inertia, rel=0.005)
    assert tr.fx_rear == pytest.approx(-1000.0 - inertia, rel=0.005)
    assert all(k < 0 for k in tr.kappa)
    assert tr.ax < -2.0


def test_hard_braking_to_standstill_is_robust_at_1ms():
    p = DoubleTrackPlant(DoubleTrackParams(sensors=SensorParams.noise_free(), actuators=ActuatorParams(brake_capacity_factor=1.5)))
    p.reset(PlantInitialState(vx=10.0))
    for _ in range(60):
        p.step(ActuatorCommand(0.0, -20000.0, -20000.0), 0.05)
    tr = p.true_state()
    assert np.all(np.isfinite(tr.state))
    assert abs(tr.vx) < 0.2 and abs(tr.vy) < 1e-6
    assert max(abs(w) for w in tr.omega) < 1.0
    assert 5.0 < tr.X < 8.0  # ~ v^2 / (2 mu g) = 5.1 m plus the brake build-up


def test_zero_order_hold_and_substeps_are_consistent():
    cfg = DoubleTrackParams(sensors=SensorParams.noise_free())
    a, b = DoubleTrackPlant(cfg), DoubleTrackPlant(cfg)
    cmd = ActuatorCommand(0.04, -500.0, 900.0)
    a.reset(PlantInitialState(vx=20.0))
    b.reset(PlantInitialState(vx=20.0))
    a.step(cmd, 0.05)
    for _ in range(5):
        b.step(cmd, 0.01)
    np.testing.assert_allclose(a.true_state().state, b.true_state().state, rtol=1e-12, atol=1e-9)
    assert a.time == pytest.approx(0.05) and b.time == pytest.approx(0.05)
    # a step that is not a multiple of the internal step is split into equal shorter sub-steps
    a.step(cmd, 0.0125)
    assert a.time == pytest.approx(0.0625)


def test_spin_raises_plant_failure_with_time_and_state():
    p = DoubleTrackPlant(DoubleTrackParams(sensors=SensorParams.noise_free()))
    p.reset(PlantInitialState(vx=25.0))
    with pytest.raises(PlantFailure) as info:
        for k in range(200):
            d = 0.2 * math.sin(2 * math.pi * 0.8 * k * 0.05)
            p.step(ActuatorCommand(d, 0.0, 4000.0), 0.05)
    e = info.value
    assert e.reason.startswith("spin") or e.reason.startswith("divergence")
    assert 0.0 < e.t <= p.time + 1e-12
    assert abs(e.state["beta"]) > 0.35 or abs(e.state["r"]) > 4.0
    assert "t = " in str(e) and "beta=" in str(e)
    with pytest.raises(PlantFailure):
        p.step(ActuatorCommand(0.0, 0.0, 0.0), 0.05)
    p.reset(PlantInitialState(vx=10.0))
    p.step(ActuatorCommand(0.0, 0.0, 0.0), 0.05)


def test_configurable_spin_threshold():
    p = DoubleTrackPlant(DoubleTrackParams(sensors=SensorParams.noise_free(), spin_beta=0.005))
    p.reset(PlantInitialState(vx=V60))
    with pytest.raises(PlantFailure, match="spin"):
        for _ in range(40):
            p.step(ActuatorCommand(0.1, 0.0, 300.0), 0.05)


def test_non_finite_state_raises_plant_failure(monkeypatch):
    p = DoubleTrackPlant(DoubleTrackParams(sensors=SensorParams.noise_free(), engine="numpy"))
    p.reset(PlantInitialState(vx=20.0))
    p.step(ActuatorCommand(0.0, 0.0, 200.0), 0.01)
    # inject a numerical blow-up in the model's right-hand side
    monkeypatch.setattr(p.model, "rhs", lambda x, u, ops=None: np.full(dtm.N_STATE, np.nan))
    with pytest.raises(PlantFailure, match="non-finite") as info:
        p.step(ActuatorCommand(0.0, 0.0, 200.0), 0.01)
    assert info.value.t == pytest.approx(0.011)
    assert info.value.state["vx"] != info.value.state["vx"]  # NaN recorded


def test_divergence_raises_plant_failure():
    p = DoubleTrackPlant(DoubleTrackParams(sensors=SensorParams.noise_free(), max_yaw_rate=0.05, spin_beta=1.5))
    p.reset(PlantInitialState(vx=20.0))
    with pytest.raises(PlantFailure, match="divergence") as info:
        p.step(ActuatorCommand(0.1, 0.0, 400.0), 1.0)
    assert 0.0 < info.value.t < 1.0
    assert p.time == pytest.approx(info.value.t)


def test_bad_input_gives_clear_errors(plant):
    plant.reset()
    with pytest.raises(ValueError, match="dt"):
        plant.step(ActuatorCommand(0.0, 0.0, 0.0), -0.1)
    with pytest.raises(ValueError, match="delta"):
        plant.step(ActuatorCommand(float("nan"), 0.0, 0.0), 0.05)
    with pytest.raises(ValueError, match="PlantInitialState.vx"):
        PlantInitialState(vx=-3.0)
    with pytest.raises(ValueError, match="DoubleTrackParams.step"):
        DoubleTrackParams(step=0.01)
    with pytest.raises(ValueError, match="slip_speed_floor"):
        DoubleTrackParams(slip_speed_floor=0.5)
    with pytest.raises(ValueError, match="engine"):
        DoubleTrackParams(engine="fortran")
    with pytest.raises(ValueError, match="ActuatorParams.steer_tau"):
        ActuatorParams(steer_tau=0.0)


def test_make_plant_by_name():
    from lmpcc.sim import PLANTS, CommonRoadPlant, make_plant

    p = make_plant("double_track", seed=3, mu=0.8)
    assert isinstance(p, DoubleTrackPlant) and p.config.road_mu == 0.8 and p.config.sensors.seed == 3
    clean = make_plant("double_track", noise=False, spin_beta=0.3)
    assert clean.config.sensors.fy_front.sigma == 0.0 and clean.config.spin_beta == 0.3
    assert isinstance(make_plant("commonroad_mb", noise=False), CommonRoadPlant)
    assert PLANTS == ("double_track", "commonroad_mb")
    with pytest.raises(ValueError, match="name"):
        make_plant("carsim")
    with pytest.raises(ValueError, match="mu"):
        make_plant("commonroad_mb", mu=0.8)


def test_params_round_trip_through_a_file(tmp_path):
    cfg = DoubleTrackParams(mu=0.8, roll_stiffness_front=0.6, sensors=SensorParams(seed=7))
    path = config.save(cfg, tmp_path / "plant.toml")
    back = config.load(DoubleTrackParams, path)
    assert back == cfg
    assert back.road_mu == 0.8 and back.tyres[0].fz_nominal == pytest.approx(VEH.static_load_front / 2)
