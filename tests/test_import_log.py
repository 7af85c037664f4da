"""Own vehicle logs: a CSV with its column map becomes a run log that train and evaluate-models take; each
invalid log is refused with its named error."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from test_targets import PARAMS, known_mismatch, synthetic_log

from lmpcc.cli import main
from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.importer import (
    MissingColumnError,
    NonFiniteStretchError,
    TimeOrderError,
    UnitError,
    import_log,
    load_column_map,
)
from lmpcc.data.log import read_log

COLUMNS = {
    "t": "Time", "vx": "Speed", "vy": "VelLat", "r": "YawRate", "ax": "AccX", "ay": "AccY", "delta": "Steer",
    "fx_front": "FxF", "fx_rear": "FxR", "fy_front": "FyF", "fy_rear": "FyR",
}
UNITS = {"vx": "km/h", "r": "deg/s", "delta": "deg", "fy_front": "kN", "fy_rear": "kN", "t": "ms"}


_CACHE: dict = {}


def vehicle_csv(path, n_steps=80, dt=0.01, seed=0):
    """A vehicle logger's file: its own names and units, 100 Hz, no controller or truth columns."""
    key = (n_steps, dt, seed)
    if key not in _CACHE:
        _CACHE[key] = synthetic_log(n_steps=n_steps, ts=dt, mismatch=known_mismatch, noise=True, seed=seed,
                                    profile="hold").frame
    f = _CACHE[key]
    table = pd.DataFrame({
        "Time": 1e3 * f["t"], "Speed": 3.6 * f["meas_vx"], "VelLat": f["meas_vy"],
        "YawRate": np.degrees(f["meas_r"]), "AccX": f["meas_ax"], "AccY": f["meas_ay"],
        "Steer": np.degrees(f["meas_delta"]), "FxF": f["meas_fx_front"], "FxR": f["meas_fx_rear"],
        "FyF": 1e-3 * f["meas_fy_front"], "FyR": 1e-3 * f["meas_fy_rear"], "Other": 1.0,
    })
    table.to_csv(path, index=False)
    return table, f


def test_import_converts_units_resamples_and_feeds_the_data_set(tmp_path):
    table, f = vehicle_csv(tmp_path / "drive.csv", n_steps=200)
    log = import_log(tmp_path / "drive.csv", COLUMNS, UNITS, ts=0.05, metadata={"scenario": "dlc", "speed_kmh": 72.0})
    g = log.frame
    assert log.metadata["resampled_from_dt"] == pytest.approx(0.01)
    np.testing.assert_allclose(np.diff(g["t"]), 0.05, atol=1e-12)
    # SI inside: every 5th sample of the 100 Hz file, back in m/s, rad/s, rad, N
    np.testing.assert_allclose(g["meas_vx"], f["meas_vx"].to_numpy()[::5][: len(g)], rtol=1e-9)
    np.testing.assert_allclose(g["meas_r"], f["meas_r"].to_numpy()[::5][: len(g)], rtol=1e-9)
    np.testing.assert_allclose(g["meas_fy_front"], f["meas_fy_front"].to_numpy()[::5][: len(g)], rtol=1e-9)
    assert g["true_vx"].isna().all() and g["cmd_delta"].isna().all()
    assert np.isfinite(g["est_vy"]).all()  # the causal estimate a controller would have had
    ds = MismatchDataset.from_logs([log], PARAMS)
    assert len(ds) > 0.9 * len(g) and np.isfinite(ds.targets[:, :2]).all()
    assert np.isnan(ds.true_targets).all()  # no plant truth in a vehicle's log


def test_import_log_cli_then_train_and_evaluate(tmp_path):
    vehicle_csv(tmp_path / "a.csv", n_steps=200, seed=1)
    vehicle_csv(tmp_path / "b.csv", n_steps=200, seed=2)
    cmap = tmp_path / "map.toml"
    cmap.write_text("[columns]\n" + "".join(f'{k} = "{v}"\n' for k, v in COLUMNS.items())
                    + "[units]\n" + "".join(f'{k} = "{v}"\n' for k, v in UNITS.items()))
    for name in ("a", "b"):
        assert main(["import-log", str(tmp_path / f"{name}.csv"), "--columns", str(cmap), "--scenario", "dlc",
                     "--speed", "72", "--out", str(tmp_path / "own" / name)]) == 0
    assert read_log(tmp_path / "own" / "a" / "log.parquet").metadata["scenario"] == "dlc"
    assert main(["train", "--logs", str(tmp_path / "own" / "a"), "--model", "gp", "--n-dict", "30", "--max-iter",
                 "5", "--channels", "dfy_front", "--out", str(tmp_path / "model")]) == 0
    assert main(["evaluate-models", "--model", str(tmp_path / "model"), "--logs", str(tmp_path / "own" / "b"),
                 "--out", str(tmp_path / "eval"), "--no-figures"]) == 0


@pytest.mark.parametrize(
    "change, error, match",
    [
        (lambda t, c, u: c.pop("vy"), MissingColumnError, "'vy' has no column"),
        (lambda t, c, u: c.update(vy="Nope"), MissingColumnError, "'Nope'"),
        (lambda t, c, u: u.update(r="rpm"), UnitError, "units.r"),
        (lambda t, c, u: u.update(vx="m/s"), UnitError, "looks like km/h"),
        (lambda t, c, u: t.loc[10, "Time"].__class__ and t.__setitem__("Time", t["Time"].where(t.index != 10, t["Time"][9])),
         TimeOrderError, "repeated"),
        (lambda t, c, u: t.__setitem__("Time", t["Time"].where(t.index != 10, t["Time"][9] - 5.0)),
         TimeOrderError, "going back"),
        (lambda t, c, u: t.__setitem__("YawRate", t["YawRate"].where((t.index < 20) | (t.index > 25), np.nan)),
         NonFiniteStretchError, "'r' is NaN"),
    ],
    ids=["missing-signal", "missing-column", "bad-unit", "kmh-as-ms", "repeated-time", "time-back", "nan-stretch"],
)
def test_invalid_logs_raise_their_named_error(tmp_path, change, error, match):
    table, _ = vehicle_csv(tmp_path / "x.csv")
    cols, units = dict(COLUMNS), dict(UNITS)
    change(table, cols, units)
    table.to_csv(tmp_path / "x.csv", index=False)
    with pytest.raises(error, match=match):
        import_log(tmp_path / "x.csv", cols, units)


def test_column_map_file_is_checked(tmp_path):
    m = tmp_path / "m.toml"
    m.write_text('[columns]\nt = "Time"\nyaw = "YawRate"\n')
    with pytest.raises(ValueError, match="unknown signal.*yaw"):
        load_column_map(m)
    m.write_text('[cols]\nt = "Time"\n')
    with pytest.raises(ValueError, match="columns"):
        load_column_map(m)
    assert main(["import-log", str(tmp_path / "none.csv"), "--columns", str(m), "--out", str(tmp_path / "o")]) == 2
