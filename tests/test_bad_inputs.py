"""Bad inputs of issues 11 and 20, each refused before any work with a named error (exit code 2 at the
command line).

Groups: output folders, sweep options, run logs, model folders, files on disk (umask, atomic model folder),
config files; issue 20: physical parameters of the car and the sensors, training data, parsers (the
vehicle logs of import-log are in test_import_log.py). ``BAD_INPUTS`` counts the cases per group (the
issues' closing notes report them).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import stat
import time
from pathlib import Path

import numpy as np
import pytest
from test_targets import known_mismatch, synthetic_log

from lmpcc.cli import main
from lmpcc.data import log as L
from lmpcc.data.log import write_log


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    paths = []
    for i, v in enumerate((55.0, 80.0)):
        log = synthetic_log(n_steps=60, speed=v / 3.6, mismatch=known_mismatch, noise=True, seed=i, speed_kmh=v)
        paths.append(write_log(root / f"dlc_{v:g}.parquet", log.frame, log.metadata))
    return paths


@pytest.fixture(scope="module")
def model_dir(logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "gp"
    assert main(["train", "--logs", str(logs[0]), "--model", "gp", "--n-dict", "20", "--max-iter", "3",
                 "--channels", "dfy_front", "dr", "--no-progress", "--out", str(out)]) == 0
    return out


def _err(capsys) -> str:
    return capsys.readouterr().err


# ---- group 1: output folders, checked before the first simulation or fit -----------------------------------
def _commands(tmp_path: Path, logs, model_dir, out: Path) -> dict[str, list[str]]:
    return {
        "simulate": ["simulate", "--speed", "40", "--controller", "pursuit", "--out", str(out)],
        "sweep": ["sweep", "--controller", "pursuit", "--speeds", "40", "--jobs", "1", "--out", str(out)],
        "train": ["train", "--logs", str(logs[0]), "--model", "gp", "--n-dict", "10", "--max-iter", "2",
                  "--out", str(out)],
        "evaluate-models": ["evaluate-models", "--model", str(model_dir), "--logs", str(logs[1]), "--out", str(out)],
        "compare-models": ["compare-models", "--speed", "40", "--plant", "highfidelity", "--out", str(out)],
    }


@pytest.mark.parametrize("where", ["file", "under_file"])
@pytest.mark.parametrize("command", ["simulate", "sweep", "train", "evaluate-models", "compare-models"])
def test_out_naming_a_file_is_refused_before_any_work(tmp_path, logs, model_dir, capsys, command, where):
    blocker = tmp_path / "blocker"
    blocker.write_text("not a folder")
    out = blocker if where == "file" else blocker / "sub" / "dir"
    argv = _commands(tmp_path, logs, model_dir, out)[command]
    t0 = time.perf_counter()
    assert main(argv) == 2
    err = _err(capsys)
    assert "--out" in err and str(blocker) in err and ("is a file" in err or "under the file" in err)
    assert time.perf_counter() - t0 < 5.0  # refused up front, not after a run or fit
    assert blocker.read_text() == "not a folder"


def test_train_refuses_a_folder_that_is_not_a_model_folder(tmp_path, logs, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["train", "--logs", str(logs[0]), "--model", "gp", "--out", str(tmp_path)]) == 2
    assert "not a model folder" in _err(capsys) and (tmp_path / "notes.txt").exists()


# ---- group 2: sweep and simulate options --------------------------------------------------------------------
SWEEP_BAD = [
    (["--jobs", "0"], "--jobs = 0 is invalid"),
    (["--jobs", "-2"], "--jobs = -2 is invalid"),
    (["--speeds", "11:180:0.001"], "169001 runs"),  # > 1000 runs without --yes
    (["--speeds", "10,40"], "10 km/h is invalid: allowed range (10, 180]"),  # the spec's own range
    (["--speeds", "40,200"], "200 km/h is invalid: allowed range (10, 180]"),  # the courses' limit
    (["--speeds", "80:50:5"], "--speeds = '80:50:5' is invalid: expected LOW:HIGH:STEP"),  # message kept
    (["--speeds", "40:50:1e-9"], "more than 1000000 speeds"),
    (["--speeds", "40,inf"], "inf km/h is invalid"),
    (["--detection-range", "25"], "detection_range = 25.0 is invalid for scenario 'dlc'"),  # as simulate
    (["--plant", "commonroad", "--mu", "0.8"], "mu = 0.8 is invalid for plant 'commonroad'"),
    (["--resolution", "0"], "resolution = 0.0 is invalid"),
    (["--resolution", "nan"], "resolution = nan is invalid"),
    (["--seeds", "a,b"], "--seeds = 'a,b' is invalid"),
]


@pytest.mark.parametrize("extra, message", SWEEP_BAD, ids=[" ".join(e) for e, _ in SWEEP_BAD])
def test_sweep_refuses_bad_options_before_any_run(tmp_path, capsys, extra, message):
    argv = ["sweep", "--controller", "pursuit", "--speeds", "40", "--out", str(tmp_path / "s"), "--no-progress"]
    t0 = time.perf_counter()
    try:
        code = main(argv + extra)
    except SystemExit as exc:  # argparse: the option's own message, exit 2
        code = exc.code
    assert code == 2
    assert message in _err(capsys)
    assert time.perf_counter() - t0 < 5.0
    assert not list((tmp_path / "s").glob("**/result.json"))


def test_big_grids_run_with_yes(monkeypatch):
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study import sweep

    monkeypatch.setattr(sweep, "MAX_RUNS_WITHOUT_YES", 2)
    with pytest.raises(ValueError, match="pass --yes"):
        sweep.run_sweep(SimulationSpec(controller="pursuit"), [40, 50, 60], jobs=1, progress=False)
    from lmpcc.study.cache import TaskOutput

    out = sweep.run_sweep(SimulationSpec(controller="pursuit"), [40, 50, 60], jobs=1, progress=False, yes=True,
                          task=lambda s: TaskOutput({"speed_kmh": s.speed_kmh, "passed": True, "status": "completed"}))
    assert out["runs_done"] == 3


SIMULATE_BAD = [
    (["--speed", "10"], "speed_kmh = 10.0 is invalid: allowed range (10, 180] km/h"),
    (["--speed", "200"], "speed_kmh = 200.0 is invalid: allowed range (10, 180] km/h"),
    (["--scenario", "dlc", "--detection-range", "25"], "detection_range = 25.0 is invalid for scenario 'dlc'"),
    (["--plant", "commonroad", "--mu", "0.8"], "mu = 0.8 is invalid for plant 'commonroad'"),
]


@pytest.mark.parametrize("extra, message", SIMULATE_BAD, ids=[" ".join(e) for e, _ in SIMULATE_BAD])
def test_simulate_refuses_options_like_sweep(tmp_path, capsys, extra, message):
    argv = ["simulate", "--controller", "pursuit", "--out", str(tmp_path)]
    if "--speed" not in extra:
        argv += ["--speed", "40"]
    assert main(argv + extra) == 2
    assert message in _err(capsys)


# ---- group 3: run logs --------------------------------------------------------------------------------------
def _valid() -> L.RunLog:
    return synthetic_log(n_steps=40, speed=15.0, noise=True, seed=3)


def _shuffled(f):
    return f.sample(frac=1.0, random_state=0).reset_index(drop=True)


def _duplicated(f):
    f.loc[10, "t"] = f.loc[9, "t"]
    return f


def _nan_time(f):
    f.loc[5, "t"] = math.nan
    return f


def _kmh(f):
    f["meas_vx"] *= 3.6
    f["true_vx"] *= 3.6
    return f


def _kmh_meas_only(f):
    f["meas_vx"] *= 3.6  # under the plausible bound, but in another unit than true_vx
    return f


def _degrees(f):
    f["true_delta"] = np.degrees(f["true_delta"]) + 5.0
    return f


def _switch_mid_run(f):
    f.loc[20:, ["true_vx", "meas_vx"]] *= 3.6  # the whole log switches unit at row 20
    return f


def _nan_stretch(f):
    f.loc[10:14, "meas_r"] = math.nan
    return f


def _inf_stretch(f):
    f.loc[3:4, "true_vy"] = math.inf
    return f


def _ms(f):
    f["t"] = f["t"] * 1000.0
    return f


LOG_BAD = [
    (_shuffled, L.LogTimeError, "decreases"),
    (_duplicated, L.LogTimeError, "duplicated at rows 9 and 10"),
    (_nan_time, L.LogTimeError, "not finite at row 5"),
    (_kmh, L.LogUnitError, "km/h instead of m/s?"),
    (_kmh_meas_only, L.LogUnitError, "mixed units (km/h and m/s)"),
    (_degrees, L.LogUnitError, "degrees instead of rad"),
    (_switch_mid_run, L.LogUnitError, "jumps from"),
    (_nan_stretch, L.LogNonFiniteError, "'meas_r' is not finite in rows 10 to 14"),
    (_inf_stretch, L.LogNonFiniteError, "'true_vy' is not finite in rows 3 to 4"),
    (_ms, L.LogUnitError, "expected t in seconds"),
]


@pytest.mark.parametrize("corrupt, error, message", LOG_BAD, ids=[c.__name__ for c, _, _ in LOG_BAD])
def test_bad_log_values_are_named_errors_on_read(tmp_path, corrupt, error, message):
    log = _valid()
    L.validate_values(log.frame, ts=0.05)  # the valid log passes
    frame = corrupt(log.frame.copy())
    path = write_log(tmp_path / "bad.parquet", frame, log.metadata)
    with pytest.raises(error, match=message.replace("(", r"\(").replace(")", r"\)")) as err:
        L.read_log(path)
    assert isinstance(err.value, L.LogValidationError) and isinstance(err.value, ValueError)
    assert L.read_log(path, validate=False).frame.shape == frame.shape


def test_a_single_gap_and_a_failed_last_command_are_allowed():
    f = _valid().frame.copy()
    f.loc[7, "meas_r"] = math.nan
    f.loc[len(f) - 1, ["cmd_delta", "cmd_fx_front", "cmd_fx_rear"]] = math.nan
    L.validate_values(f, ts=0.05)


def test_train_and_evaluate_refuse_a_shuffled_log(tmp_path, logs, model_dir, capsys):
    """Used to train on it and report dr RMS 9.11 rad/s with exit 0."""
    log = L.read_log(logs[0])
    bad = write_log(tmp_path / "shuffled.parquet", _shuffled(log.frame), log.metadata)
    assert main(["train", "--logs", str(bad), "--model", "gp", "--out", str(tmp_path / "m")]) == 2
    assert "LogTimeError" not in (err := _err(capsys)) and "time t decreases" in err
    assert not (tmp_path / "m" / "model.json").exists()
    assert main(["evaluate-models", "--model", str(model_dir), "--logs", str(bad), "--out", str(tmp_path / "e")]) == 2
    assert "time t decreases" in _err(capsys)


# ---- group 4: model folders ---------------------------------------------------------------------------------
def _edit_json(d: Path, edit) -> None:
    meta = json.loads((d / "model.json").read_text())
    edit(meta)
    (d / "model.json").write_text(json.dumps(meta))


def _extra(m):
    m["comment"] = "hi"


def _no_params(m):
    del m["params"]


def _params_type(m):
    m["params"] = [1, 2]


def _spec_unknown(m):
    m["spec"]["learning_rate"] = 0.1


def _spec_missing(m):
    del m["spec"]["kernel"]


def _spec_bad_value(m):
    m["spec"]["n_dict"] = -3


def _mass_inf(m):
    m["params"]["mass"] = 1e999  # json.dumps writes Infinity


def _nan_hyper(m):
    m["records"]["dr"]["hyperparameters"]["noise"] = float("nan")


def _null_hyper(m):
    m["records"]["dr"]["hyperparameters"]["lengthscale"][0] = None


def _model_file_path(m):
    m["model_file"] = "../../etc/passwd"


def _channel_unknown(m):
    m["channels"]["dz"] = m["channels"]["dr"]


def _rows_type(m):
    m["channels"]["dr"]["rows"] = "all"


def _version(m):
    m["version"] = 99


MODEL_BAD = [
    (_extra, "key 'comment' is unknown"),
    (_no_params, "key 'params' is missing"),
    (_params_type, "key 'params' = [1, 2] has the wrong type"),
    (_spec_unknown, "key 'spec.learning_rate' is unknown"),
    (_spec_missing, "key 'spec.kernel' is missing"),
    (_spec_bad_value, "key 'spec' is invalid: TrainSpec: n_dict = -3"),
    (_mass_inf, "model.json.params.mass = inf is invalid: expected a finite number"),
    (_nan_hyper, "model.json.records.dr.hyperparameters.noise = nan is invalid"),
    (_null_hyper, "key 'records.dr.hyperparameters.lengthscale' is not finite"),
    (_model_file_path, "key 'model_file' = '../../etc/passwd' is invalid"),
    (_channel_unknown, "key 'channels.dz' is unknown"),
    (_rows_type, "key 'channels.dr.rows' has the wrong type"),
    (_version, "key 'format' = 'lmpcc-mismatch-model' version 99 is invalid"),
]


@pytest.mark.parametrize("edit, message", MODEL_BAD, ids=[e.__name__ for e, _ in MODEL_BAD])
def test_model_json_is_checked_against_its_schema(tmp_path, model_dir, logs, capsys, edit, message):
    from lmpcc.learn import MismatchModel
    from lmpcc.models.persistence import ModelFileError

    d = tmp_path / "model"
    shutil.copytree(model_dir, d)
    _edit_json(d, edit)
    with pytest.raises(ModelFileError) as err:
        MismatchModel.load(d)
    assert message in str(err.value)
    assert main(["evaluate-models", "--model", str(d), "--logs", str(logs[1]), "--out", str(tmp_path / "e")]) == 2
    assert message in _err(capsys)


def test_non_finite_hyperparameters_in_the_model_file_are_refused(tmp_path, model_dir):
    import torch

    from lmpcc.learn import MismatchModel
    from lmpcc.models.persistence import ModelFileError
    from lmpcc.models.persistence import load as load_model
    from lmpcc.models.persistence import save as save_model

    d = tmp_path / "model"
    shutil.copytree(model_dir, d)
    multi = load_model(d / "model.pt")
    with torch.no_grad():
        multi["dr"].covar_module.raw_outputscale.fill_(float("nan"))
    save_model(multi, d / "model.pt")  # a valid digest over a NaN hyperparameter
    with pytest.raises(ModelFileError, match="raw_outputscale"):
        MismatchModel.load(d)


def test_invalid_model_json_text_is_a_model_file_error(tmp_path, model_dir):
    from lmpcc.learn import MismatchModel
    from lmpcc.models.persistence import ModelFileError

    d = tmp_path / "model"
    shutil.copytree(model_dir, d)
    (d / "model.json").write_text("{not json")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        MismatchModel.load(d)


# ---- group 5: files on disk ---------------------------------------------------------------------------------
def test_retraining_replaces_the_model_folder_as_a_whole(tmp_path, logs):
    out = tmp_path / "m"
    assert main(["train", "--logs", str(logs[0]), "--model", "gp", "--n-dict", "10", "--max-iter", "2",
                 "--channels", "dfy_front", "dr", "--no-progress", "--out", str(out)]) == 0
    # the old model's evaluation (evaluate-models' default place) describes the old model: it goes with it
    assert main(["evaluate-models", "--model", str(out), "--logs", str(logs[1]), "--no-figures"]) == 0
    assert (out / "evaluation" / "summary.json").exists()
    assert (out / "dfy_front.posterior.json").exists()
    assert main(["train", "--logs", str(logs[0]), "--model", "gp", "--n-dict", "10", "--max-iter", "2",
                 "--channels", "dr", "--no-progress", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["dr.posterior.json", "model.json", "model.pt", "summary.json",
                                                     "train.parquet"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".m.")]  # no temporary folder left


@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_output_files_follow_the_umask(tmp_path, mask):
    from lmpcc.simulation import SimulationSpec, simulate

    old = os.umask(mask)
    try:
        simulate(SimulationSpec(controller="pursuit", speed_kmh=40, t_max=0.5), tmp_path / "run", progress=False,
                 figure=False)
    finally:
        os.umask(old)
    for name in ("log.parquet", "summary.json"):
        assert stat.S_IMODE(os.stat(tmp_path / "run" / name).st_mode) == 0o666 & ~mask, name


# ---- group 6: config files ----------------------------------------------------------------------------------
CONFIG_BAD = [
    ("v.yaml", "mass: !!python/object:os.system ls\n", "cannot be parsed"),
    ("v.yaml", "mass: [1, 2\n", "cannot be parsed"),
    ("v.toml", "mass = \n", "cannot be parsed"),
    ("v.json", "[1, 2]", "expected a table of fields"),
    ("v.json", '{"mass": Infinity}', "VehicleParams.mass = inf is invalid"),
    ("missing.yaml", None, "no such file"),
]


@pytest.mark.parametrize("name, text, message", CONFIG_BAD, ids=[f"{n}:{m}" for n, _, m in CONFIG_BAD])
def test_bad_vehicle_files_are_one_line_errors(tmp_path, logs, capsys, name, text, message):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    assert main(["train", "--logs", str(logs[0]), "--vehicle", str(path), "--out", str(tmp_path / "m")]) == 2
    err = _err(capsys)
    assert message in err and "Traceback" not in err


# ---- group 7 (issue 20): physical parameters, plausible for a passenger car and consistent ----------------
from lmpcc.config import ImplausibleParameterError, InconsistentParametersError, NestingDepthError  # noqa: E402

PHYSICS_BAD = [  # (vehicle file, named error, message)
    ("mass = 5.0\n", ImplausibleParameterError, "VehicleParams.mass = 5.0 is implausible: allowed [300, 4500] kg"),
    ("mass = 1e6\n", ImplausibleParameterError, "VehicleParams.mass = 1000000.0 is implausible"),
    ("cg_height = 4.9\n", ImplausibleParameterError, "VehicleParams.cg_height = 4.9 is implausible: allowed [0.2, 1.5] m"),
    ("cg_height = 0.95\n", InconsistentParametersError, "cg_height = 0.95 m is inconsistent with the track 1.6 m"),
    ("l_f = 0.05\nl_r = 0.05\n", ImplausibleParameterError, "VehicleParams.l_f = 0.05 is implausible"),
    ("l_f = 0.4\nl_r = 0.9\n", ImplausibleParameterError, "l_f + l_r = 0.4 + 0.9 = 1.3 m is implausible: allowed wheelbase"),
    ("l_f = 0.5\nl_r = 2.5\n", InconsistentParametersError, "l_f / (l_f + l_r) = 0.5 / 3 = 0.167 is inconsistent"),
    ("length = 0.1\n", ImplausibleParameterError, "VehicleParams.length = 0.1 is implausible: allowed [2, 7.5] m"),
    ("length = 2.5\n", InconsistentParametersError, "length = 2.5 m is inconsistent with l_f + l_r = 2.7 m"),
    ("track_front = 2.0\nwidth = 1.8\n", InconsistentParametersError, "track_front = 2.0 m is inconsistent with width"),
    ("yaw_inertia = 1e-9\n", ImplausibleParameterError,
     "VehicleParams.yaw_inertia = 1e-09 is implausible: allowed [1440, 5760] kg m^2 (0.5-2 x m l_f l_r"),
    ("yaw_inertia = 1e7\n", ImplausibleParameterError, "VehicleParams.yaw_inertia = 10000000.0 is implausible"),
    ("wheel_radius = 1.9\n", ImplausibleParameterError, "VehicleParams.wheel_radius = 1.9 is implausible"),
    ("air_density = 1000.0\n", ImplausibleParameterError, "VehicleParams.air_density = 1000.0 is implausible"),
    ("drag_area = 100.0\n", ImplausibleParameterError, "VehicleParams.drag_area = 100.0 is implausible"),
    ("rolling_resistance = 0.9\n", ImplausibleParameterError, "VehicleParams.rolling_resistance = 0.9 is implausible"),
    ("[tyre]\nc_alpha_front = 1.0\n", ImplausibleParameterError, "FialaParams.c_alpha_front = 1.0 is implausible"),
    ("[tyre]\nc_alpha_rear = 2e4\n", InconsistentParametersError, "tyre.c_alpha_rear = 20000 N/rad is inconsistent"),
    ("[limits]\nsteer_max = 1.5\n", ImplausibleParameterError, "InputLimits.steer_max = 1.5 is implausible"),
]
SENSOR_BAD = [
    ("vy.sigma=1e30", "SensorParams.vy.sigma = 1e+30 is implausible: allowed [0, 5] m/s"),
    ("r.sigma=1e30", "SensorParams.r.sigma = 1e+30 is implausible: allowed [0, 1] rad/s"),
    ("fy_front.bias=1e30", "SensorParams.fy_front.bias = 1e+30 is implausible: allowed [-5000, 5000] N"),
    ("psi.sigma=1e6", "SensorParams.psi.sigma = 1000000.0 is implausible"),
]


def test_implausible_or_inconsistent_physics_is_named_before_any_run(tmp_path, logs, capsys):
    """Each used to run (a 4.9 m CG height, a 0.1 m car, a yaw inertia of 1e-9 kg m^2: failed solves and exit
    0) or to fail far from its cause (mass = 5 kg as an error about p_ky1). The presets stay valid."""
    from lmpcc.sim.vehicles import VEHICLES, vehicle_preset

    for name in VEHICLES:
        vehicle_preset(name)
    for i, (text, error, message) in enumerate(PHYSICS_BAD):
        car = tmp_path / f"car{i}.toml"
        car.write_text(text)
        with pytest.raises(error) as err:
            from lmpcc.vehicle.params import VehicleParams

            VehicleParams.load(car)
        assert message in str(err.value)
        t0 = time.perf_counter()
        argv = ["simulate", "--controller", "mpcc", "--speed", "40", "--vehicle", str(car), "--out", str(tmp_path / "s")]
        assert main(argv) == 2
        err = _err(capsys)
        assert message in err and "Traceback" not in err and time.perf_counter() - t0 < 5.0
    assert main(["train", "--logs", str(logs[0]), "--vehicle", str(tmp_path / "car0.toml"), "--out", str(tmp_path / "m")]) == 2
    assert "VehicleParams.mass = 5.0 is implausible" in _err(capsys)
    sensors = tmp_path / "sensors.toml"
    sensors.write_text("[ay]\nsigma = 1e30\n")
    assert main(["simulate", "--controller", "pursuit", "--speed", "40", "--sensors", str(sensors), "--out", str(tmp_path / "s")]) == 2
    assert "SensorParams.ay.sigma = 1e+30 is implausible" in _err(capsys)
    for item, message in SENSOR_BAD:
        assert main(["simulate", "--controller", "pursuit", "--speed", "40", "--sensor", item, "--out", str(tmp_path / "s")]) == 2
        assert message in _err(capsys)
    assert not (tmp_path / "s" / "log.parquet").exists()


# ---- group 8 (issue 20): training data ---------------------------------------------------------------------
def test_training_data_is_long_enough_and_counted_once(tmp_path, logs, capsys):
    """A 3-row log was fitted silently; a log given twice (the same path, a folder and a file in it) counted
    twice."""
    from lmpcc.data.dataset import DuplicateLogError, MismatchDataset
    from lmpcc.data.plausibility import LogTooShortError

    short = synthetic_log(n_steps=2, noise=True, seed=1)
    short_path = write_log(tmp_path / "short.parquet", short.frame, short.metadata)
    with pytest.raises(LogTooShortError, match="the log has 3 row.s.: at least 20 are needed"):
        MismatchDataset.from_logs([short_path])
    train = ["train", "--model", "gp", "--n-dict", "10", "--max-iter", "2", "--channels", "dfy_front", "--no-progress"]
    assert main(train + ["--logs", str(short_path), "--out", str(tmp_path / "m3")]) == 2
    assert "has 3 row(s): at least 20 are needed" in _err(capsys) and not (tmp_path / "m3" / "model.json").exists()
    folder = tmp_path / "logs"
    folder.mkdir()
    a = folder / "a.parquet"
    shutil.copy(logs[0], a)
    for argv in ([str(a), str(a)], [str(folder), str(a)], [str(a), str(tmp_path / "logs" / "." / "a.parquet")]):
        assert main(train + ["--logs", *argv, "--out", str(tmp_path / "m")]) == 0
        assert "used once" in _err(capsys)
        assert json.loads((tmp_path / "m" / "summary.json").read_text())["logs"] == [argv[0] if argv[0] != str(folder) else str(a)]
    shutil.copy(logs[0], folder / "b.parquet")  # the same rows under another name
    with pytest.raises(DuplicateLogError, match="holds the same rows as"):
        MismatchDataset.from_logs([a, folder / "b.parquet"])
    assert main(train + ["--logs", str(folder), "--out", str(tmp_path / "m2")]) == 2
    assert "holds the same rows as" in _err(capsys)
    from lmpcc.data.dataset import SamplingMismatchError

    fast = synthetic_log(n_steps=150, ts=0.02, noise=True, seed=2)
    fast_path = write_log(tmp_path / "fast.parquet", fast.frame, fast.metadata)
    with pytest.raises(SamplingMismatchError, match="is sampled every 0.02 s, .* every 0.05 s"):
        MismatchDataset.from_logs([logs[0], fast_path])


# ---- group 9 (issue 20): parsers with a nesting limit -------------------------------------------------------
D = 3000
NESTED = [
    ("deep.yaml", "mass: " + "[" * D + "1" + "]" * D + "\n"),
    ("block.yaml", "".join("  " * i + f"k{i}:\n" for i in range(D)) + "  " * D + "x: 1\n"),
    ("deep.toml", "mass = " + "[" * D + "1" + "]" * D + "\n"),
    ("tables.toml", "mass = " + "{a = " * D + "1" + "}" * D + "\n"),
    ("deep.json", '{"mass": ' + "[" * D + "1" + "]" * D + "}"),
    ("shallow.json", '{"mass": ' + "[" * 40 + "1" + "]" * 40 + "}"),  # parses, deeper than any parameter file
    ("self.yaml", "mass: &m [1, *m]\n"),  # contains itself
    ("laughs.yaml", "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(  # 10^9 values in ten lines
        f"{k}: &{k} [{', '.join([f'*{j}'] * 10)}]\n" for j, k in zip("abcdefgh", "bcdefghi"))),
]


def test_deep_nesting_is_a_named_error_not_a_recursion_error(tmp_path, logs, capsys):
    from lmpcc.config import load_mapping
    from lmpcc.models.kernel_expr import KernelDepthError, parse

    for name, text in NESTED:
        (tmp_path / name).write_text(text)
        with pytest.raises(NestingDepthError, match=r"(nests .*deep|contains itself|expands to 1.23e\+09 values).* at most"):
            load_mapping(tmp_path / name)
        assert main(["simulate", "--controller", "pursuit", "--speed", "40", "--vehicle", str(tmp_path / name),
                     "--out", str(tmp_path / "s")]) == 2
        assert "at most" in _err(capsys)
    assert main(["simulate", "--controller", "pursuit", "--speed", "40", "--sensors", str(tmp_path / "deep.yaml"),
                 "--out", str(tmp_path / "s")]) == 2
    assert "at most 32" in _err(capsys)
    feats = ("vx", "r")
    assert str(parse("(" * 32 + "matern52" + ")" * 32, feats)) == "matern52"
    for depth in (33, 3000):
        with pytest.raises(KernelDepthError, match="parentheses nest deeper than 32 levels at position 32"):
            parse("(" * depth + "matern52" + ")" * depth, feats)
    from lmpcc.models.kernel_expr import KernelSizeError

    assert parse(" + ".join(["rbf"] * 64), feats).op == "+"
    with pytest.raises(KernelSizeError, match="more than 64 kernels .the 65th at position 384.: at most 64 allowed"):
        parse(" + ".join(["rbf"] * 5000), feats)  # took seconds to build and hung the fit
    assert main(["train", "--logs", str(logs[0]), "--kernel", "(" * 3000 + "rbf" + ")" * 3000, "--out",
                 str(tmp_path / "m")]) == 2
    assert "--kernel: kernel expression" in (err := _err(capsys)) and "Traceback" not in err


BAD_INPUTS = {
    "output folders": 2 * 5 + 1,
    "sweep / simulate options": len(SWEEP_BAD) + 1 + len(SIMULATE_BAD) + 4,  # + Runner(jobs=0, -1, 1.5, True)
    "run logs": len(LOG_BAD) + 2,
    "model folders": len(MODEL_BAD) + 2,
    "files on disk": 1 + 2,
    "config files": len(CONFIG_BAD),
    "physical parameters": 183,  # test_finite_params.py: 61 float fields x (inf, -inf, nan)
    # issue 20
    "plausible physics": len(PHYSICS_BAD) + 1 + 1 + len(SENSOR_BAD),  # + train --vehicle, a sensor file
    "training data": 1 + 3 + 1 + 1,  # a 3-row log; a log twice (path, folder + file, spellings); a copy; two ts
    "parsers": len(NESTED) + 1 + 2 + 1,  # + a nested sensor file, kernels nested 33 and 3000 deep, 5000 kernels
}
"""Bad inputs tried per group (faults besides: interrupts, a killed parent, a lost worker, an unreachable
scheduler and one without workers, in test_interrupts.py / test_dask_sweep.py)."""


def test_bad_input_count():
    assert sum(BAD_INPUTS.values()) == 252 + 25 + 6 + 12
