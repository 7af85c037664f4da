"""Named cars (``--vehicle``): the same car on both plants gives the same nominal model, the double-track
plant built around the BMW 320i behaves like that car, and runs, logs, training and studies carry it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_targets import known_mismatch, synthetic_log

from lmpcc.cli import main
from lmpcc.config import to_dict
from lmpcc.data.log import read_log_metadata, write_log
from lmpcc.sim import SensorParams
from lmpcc.sim.plant import ActuatorCommand, PlantInitialState
from lmpcc.sim.vehicles import VEHICLES, commonroad_id, resolve_vehicle, vehicle_label, vehicle_preset
from lmpcc.simulation import SimulationSpec, make_plant
from lmpcc.study.cache import spec_key
from lmpcc.study.settings import StudySettings
from lmpcc.vehicle import single_track as st
from lmpcc.vehicle.params import GRAVITY, VehicleParams

V60 = 60 / 3.6


def test_the_bmw_on_both_plants_has_one_nominal_model():
    hf = make_plant("highfidelity", vehicle="bmw320i")
    cr = make_plant("commonroad", vehicle="bmw320i")
    assert hf.params == cr.params == make_plant("commonroad").params
    assert hf.params.mass == pytest.approx(1093.3, abs=0.1) and hf.params != VehicleParams()
    assert make_plant("highfidelity").params == VehicleParams() == vehicle_preset("sedan")
    assert [commonroad_id(vehicle_preset(n)) for n in VEHICLES] == [None, 1, 2, 3]
    assert make_plant("commonroad", vehicle="vw_vanagon").config.vehicle_id == 3
    # --mu on the double-track plant sets the road and the car's nominal friction together
    wet = make_plant("highfidelity", vehicle="bmw320i", mu=0.6)
    assert wet.params.tyre.mu == 0.6 and wet.params.mass == hf.params.mass and wet.config.road_mu == 0.6


def test_bad_vehicles_are_refused_with_the_allowed_ones(tmp_path):
    with pytest.raises(ValueError, match=r"vehicle = 'sedan' is invalid for plant 'commonroad'.*bmw320i"):
        SimulationSpec(plant="commonroad", vehicle="sedan")
    with pytest.raises(ValueError, match=r"vehicle = 'bmw' is invalid: allowed None, 'sedan'"):
        SimulationSpec(vehicle="bmw")
    with pytest.raises(ValueError, match="no such file"):
        resolve_vehicle(str(tmp_path / "car.toml"), "--vehicle")
    with pytest.raises(ValueError, match="StudySettings.vehicle = 'sedan' is invalid for plant 'commonroad'"):
        StudySettings(plant="commonroad", vehicle="sedan")
    with pytest.raises(ValueError, match="drives its own cars only"):
        make_plant("commonroad", vehicle=VehicleParams(mass=1500.0))


def test_a_vehicle_file_is_a_car_and_keys_the_run_by_its_parameters(tmp_path):
    from lmpcc import config

    path = config.save(VehicleParams(mass=1500.0), tmp_path / "car.toml")
    car = resolve_vehicle(str(path))
    assert car.mass == 1500.0 and vehicle_label(car) == "custom" and vehicle_label(vehicle_preset("bmw320i")) == "bmw320i"
    assert make_plant("highfidelity", vehicle=car).params == car
    # a run of the default car keeps its old key; another car is another run
    assert spec_key(SimulationSpec(vehicle=None)) == spec_key(SimulationSpec())
    keys = {spec_key(SimulationSpec(vehicle=v)) for v in (None, "bmw320i", car)}
    assert len(keys) == 3


def _corner(plant, delta, t_end=8.0, ts=0.05):
    """Ramp the steering to ``delta`` over 1 s and hold it at 60 km/h; the final true state."""
    m = plant.params.mass
    plant.reset(PlantInitialState(vx=V60))
    for k in range(int(round(t_end / ts))):
        tr = plant.true_state()
        fxr = -m * tr.r * tr.vy + 3000.0 * (V60 - tr.vx) + 0.5 * 1.225 * plant.params.drag_area * tr.vx**2
        plant.step(ActuatorCommand(delta * min(1.0, k * ts), 0.0, fxr), ts)
    return plant.true_state()


@pytest.mark.parametrize("g", [0.2, 0.3])
def test_the_high_fidelity_bmw_corners_like_its_single_track_model_and_the_commonroad_bmw(g):
    """Linear-range steady cornering: the double-track plant built around the BMW agrees with the BMW's
    single-track model (bicycle theory with its Fiala axles) within 5 %, and with the independent commonroad
    multi-body BMW within 10 % in yaw rate."""
    plant = make_plant("highfidelity", vehicle="bmw320i", sensors=SensorParams.noise_free())
    car = plant.params
    ss = st.steady_state_for_lateral_acceleration(car, V60, g * GRAVITY, tyre="exact")
    tr = _corner(plant, ss.delta)
    nominal = st.steady_state(car, tr.vx, ss.delta, tyre="exact")
    assert tr.r == pytest.approx(nominal.r, rel=0.05)
    assert tr.fy_front == pytest.approx(nominal.fy_front, rel=0.05)
    assert abs(tr.ay / GRAVITY - g) < 0.03
    cr = _corner(make_plant("commonroad", sensors=SensorParams.noise_free()), ss.delta)
    assert cr.r == pytest.approx(tr.r, rel=0.10)


def test_logs_record_the_car_and_training_takes_it_from_them(tmp_path, capsys):
    bmw = vehicle_preset("bmw320i")
    paths = []
    for i, (scen, v) in enumerate([("dlc", 55.0), ("dlc", 80.0), ("dlc-ca", 55.0)]):
        log = synthetic_log(n_steps=60, speed=v / 3.6, mismatch=known_mismatch, noise=True, seed=i,
                            scenario=scen, speed_kmh=v)
        meta = {**log.metadata, "vehicle": "bmw320i", "vehicle_params": to_dict(bmw)}
        paths.append(write_log(tmp_path / f"{scen}_{v:g}.parquet", log.frame, meta))
    assert read_log_metadata(paths[0])["vehicle"] == "bmw320i"
    out = tmp_path / "model"
    args = ["train", "--logs", *map(str, paths), "--model", "gp", "--n-dict", "20", "--max-iter", "3",
            "--no-progress", "--out", str(out)]
    assert main(args) == 0
    meta = json.loads((out / "model.json").read_text())
    assert meta["params"]["mass"] == pytest.approx(bmw.mass)
    # the model fits the commonroad plant's controller, not the default car's
    from lmpcc.control.learned import ModelCompatibilityError, check_compatibility

    check_compatibility(meta, make_plant("commonroad").params, estimator="kf")
    with pytest.raises(ModelCompatibilityError, match=r"params\.\w+ = .* in the model"):
        check_compatibility(meta, make_plant("highfidelity").params, estimator="kf")
    # --vehicle against what the logs record is refused, naming both
    assert main([*args[:-1], str(tmp_path / "m2"), "--vehicle", "sedan"]) == 2
    err = capsys.readouterr().err
    assert "--vehicle = 'sedan' is invalid for these logs" in err and "1093" in err
    # logs of two cars cannot make one model
    log = synthetic_log(n_steps=60, seed=9)
    other = write_log(tmp_path / "sedan.parquet", log.frame, {**log.metadata, "vehicle_params": to_dict(VehicleParams())})
    assert main(["train", "--logs", str(paths[0]), str(other), "--model", "gp", "--out", str(tmp_path / "m3")]) == 2
    assert "records another vehicle" in capsys.readouterr().err


def test_a_run_records_its_car(tmp_path):
    from lmpcc.simulation import simulate

    spec = SimulationSpec(scenario="dlc", speed_kmh=40.0, controller="pursuit", vehicle="bmw320i", t_max=2.0)
    summary = simulate(spec, tmp_path / "run", progress=False, figure=False)
    assert summary["vehicle"] == "bmw320i"
    assert summary["vehicle_params"]["mass"] == pytest.approx(1093.3, abs=0.1)
    meta = read_log_metadata(tmp_path / "run" / "log.parquet")
    assert np.isclose(meta["vehicle_params"]["yaw_inertia"], vehicle_preset("bmw320i").yaw_inertia)
