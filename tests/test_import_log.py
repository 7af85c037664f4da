"""Own vehicle logs: a CSV with its column map becomes a run log that train and evaluate-models take; each
invalid log is refused with its named error before anything is written.

Issue 20 (bad input, round 3) classes, one test each: a signal in another unit (per signal, on simulated
logs exported with the wrong unit), sign conventions, made-up rows, unreadable files, and the agreement
between import-log and train (a log import-log writes is one train takes)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from test_targets import PARAMS, known_mismatch, synthetic_log

from lmpcc.cli import main
from lmpcc.data import plausibility as P
from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.importer import (
    DuplicateColumnError,
    LogFileError,
    MissingColumnError,
    NonFiniteStretchError,
    NonNumericError,
    SparseSignalError,
    TimeOrderError,
    UnitError,
    import_log,
    load_column_map,
)
from lmpcc.data.log import read_log, write_log

COLUMNS = {
    "t": "Time", "vx": "Speed", "vy": "VelLat", "r": "YawRate", "ax": "AccX", "ay": "AccY", "delta": "Steer",
    "fx_front": "FxF", "fx_rear": "FxR", "fy_front": "FyF", "fy_rear": "FyR",
}
UNITS = {"vx": "km/h", "r": "deg/s", "delta": "deg", "fy_front": "kN", "fy_rear": "kN", "t": "ms"}


_CACHE: dict = {}


def vehicle_csv(path, n_steps=200, dt=0.01, seed=0):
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
        (lambda t, c, u: u.update(vx="m/s"), P.SignalUnitError, "vx .column 'Speed'. looks like km/h"),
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


# ---- issue 20: a signal in another unit, on simulated logs ------------------------------------------------
SIGNALS = ("t", "vx", "vy", "r", "ax", "ay", "delta", "fx_front", "fx_rear", "fy_front", "fy_rear", "X", "Y", "psi")
SI_MAP = {s: s for s in SIGNALS}


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """Two simulated logs in SI: the nominal model's (100 Hz, a steering sweep and a brake pulse) and a
    closed-loop run of the pursuit controller on the double-track plant through the DLC (20 Hz)."""
    from lmpcc.simulation import SimulationSpec, simulate

    run = tmp_path_factory.mktemp("run")
    simulate(SimulationSpec(controller="pursuit", speed_kmh=60, t_max=9.5), run, progress=False, figure=False)
    synthetic = synthetic_log(n_steps=1000, ts=0.01, mismatch=known_mismatch, noise=True, seed=0, profile="hold").frame
    return {"synthetic": synthetic, "closed loop": read_log(run / "log.parquet").frame}


def export(frame, path, **factors):
    """The log's sensor signals as a logger's CSV, each signal times ``factors[signal]``."""
    table = pd.DataFrame({s: frame["t"] if s == "t" else frame[f"meas_{s}"] for s in SIGNALS})
    for s, k in factors.items():
        table[s] = table[s] * k
    table.to_csv(path, index=False)
    return path


DEG = 180.0 / np.pi
WRONG_UNIT = [  # (signal, factor the file's values carry, declared units, named error, message)
    ("vx", 3.6, {}, P.SignalUnitError, "vx .column 'vx'. looks like km/h, not m/s"),
    ("vx", 1.0, {"vx": "km/h"}, P.SignalUnitError, "vx .column 'vx'. looks like m/s, not km/h"),
    ("r", DEG, {}, P.SignalUnitError, "yaw rate r .column 'r'. looks like deg/s, not rad/s: .r.max = .* rad/s, but"),
    ("delta", DEG, {}, P.SignalUnitError, "steering angle delta .column 'delta'. looks like deg, not rad"),
    ("psi", DEG, {}, P.SignalUnitError, "heading psi .column 'psi'. looks like deg, not rad"),
    ("ay", 1 / 9.80665, {}, P.SignalUnitError, "lateral acceleration ay .column 'ay'. looks like g"),
    ("fy_front", 1e-3, {}, P.SignalUnitError, "front lateral force fy_front .column 'fy_front'. looks like kN, not N"),
    ("fy_rear", 1e-3, {}, P.SignalUnitError, "rear lateral force fy_rear .column 'fy_rear'. looks like kN, not N"),
    ("fx_rear", 1e-3, {}, P.SignalUnitError, "rear longitudinal force fx_rear .column 'fx_rear'. looks like kN"),
    ("fx_front", 1e-3, {}, P.SignalUnitError, "front longitudinal force fx_front .column 'fx_front'. looks like kN"),
    ("t", 1e3, {}, P.SamplingError, "time t advances by .* s per row .* looks like ms declared as s"),
    ("t", 1.0, {"t": "ms"}, P.SamplingError, "looks like s declared as ms"),
]
CASES = [(src, *c) for src in ("synthetic", "closed loop") for c in WRONG_UNIT
         if not (src == "closed loop" and c[0].startswith("fx_"))]  # the pursuit controller holds its speed


@pytest.mark.parametrize("source, signal, factor, units, error, message", CASES,
                         ids=[f"{c[0]}:{c[1]}x{c[2]:.3g}{'/' + ','.join(c[3].values()) if c[3] else ''}" for c in CASES])
def test_a_signal_in_another_unit_is_named_before_anything_is_written(simulated, tmp_path, source, signal, factor,
                                                                      units, error, message):
    frame = simulated[source]
    ok = import_log(export(frame, tmp_path / "ok.csv"), SI_MAP)  # the log in SI imports ...
    assert len(ok.frame) > 20 and "factor" in ok.metadata["checks"]["lateral kinematics"]
    bad = export(frame, tmp_path / "drive.csv", **{signal: factor})
    with pytest.raises(error, match=message):  # ... the same log in another unit does not
        import_log(bad, SI_MAP, units)
    cmap = tmp_path / "map.toml"
    cmap.write_text("[columns]\n" + "".join(f'{k} = "{v}"\n' for k, v in SI_MAP.items())
                    + ("[units]\n" + "".join(f'{k} = "{v}"\n' for k, v in units.items()) if units else ""))
    assert main(["import-log", str(bad), "--columns", str(cmap), "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out" / "log.parquet").exists()


FOREIGN = [  # a signal that no unit explains: named by the relation it breaks, or by its range
    ({"fy_rear": 0.0}, P.PhysicsMismatchError, "F_y,R = .* does not hold: over .* windows its two sides are unrelated"),
    ("swap ax ay", P.PhysicsMismatchError, "a_y = r v_x \\+ dv_y/dt does not hold: .* unrelated"),
    ({"vx": 2.23694}, P.PhysicsMismatchError, "a_y = r v_x \\+ dv_y/dt is off by a factor 0.4.* which no unit of"),
    ({"delta": 15.0}, P.SignalRangeError, "delta .column 'delta'. reaches .* the road-wheel angle, not the steering-wheel"),
]


@pytest.mark.parametrize("change, error, message", FOREIGN, ids=["dead bearing", "ax-ay swapped", "mph", "steering wheel"])
def test_a_dead_swapped_or_foreign_signal_is_refused(simulated, tmp_path, change, error, message):
    frame = simulated["synthetic"]
    if change == "swap ax ay":
        path = export(frame, tmp_path / "d.csv")
        pd.read_csv(path).rename(columns={"ax": "ay", "ay": "ax"}).to_csv(path, index=False)
    else:
        path = export(frame, tmp_path / "d.csv", **change)
    with pytest.raises(error, match=message):
        import_log(path, SI_MAP)


def test_train_runs_the_same_checks_on_a_log_it_reads(simulated, tmp_path, capsys):
    """A run log (not imported) with the yaw rate in deg/s, below the 10 "rad/s" that reading a log refuses:
    train refuses it as import-log would."""
    log = synthetic_log(n_steps=80, amplitude=0.02, mismatch=known_mismatch, noise=True, seed=1)
    frame = log.frame.copy()
    frame["meas_r"], frame["true_r"] = np.degrees(frame["meas_r"]), np.degrees(frame["true_r"])
    path = write_log(tmp_path / "deg.parquet", frame, log.metadata)
    with pytest.raises(P.SignalUnitError, match="yaw rate r looks like deg/s"):
        MismatchDataset.from_logs([path], PARAMS)
    assert main(["train", "--logs", str(path), "--model", "gp", "--out", str(tmp_path / "m")]) == 2
    assert "looks like deg/s" in capsys.readouterr().err and not (tmp_path / "m" / "model.json").exists()


def test_a_unit_switch_in_the_file_is_named(simulated, tmp_path):
    frame = simulated["synthetic"]
    for signal, k, unit in (("vx", 3.6, "km/h"), ("r", DEG, "deg/s"), ("fy_front", 1e-3, "kN")):
        table = pd.read_csv(export(frame, tmp_path / "d.csv"))
        table.loc[len(table) // 2:, signal] *= k
        table.to_csv(tmp_path / "d.csv", index=False)
        with pytest.raises(P.UnitSwitchError, match=f"{signal} .column '{signal}'. switches unit near t = .*the {unit} factor"):
            import_log(tmp_path / "d.csv", SI_MAP)


# ---- sign conventions ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("signals, message", [
    (("vx",), "vx .column 'vx'. is negative in .* allowed vx > 0.*set signs.vx = -1"),
    (("r",), "yaw rate r .column 'r'. has the opposite sign convention.*set signs.r = -1"),
    (("ay",), "lateral acceleration ay .column 'ay'. has the opposite sign convention"),
    (("delta",), "steering angle delta .column 'delta'. has the opposite sign convention"),
    (("fy_front", "fy_rear"), "fy_front .column 'fy_front'. and rear lateral force fy_rear .* have the opposite sign"),
])
def test_a_sign_convention_is_named_and_signs_in_the_map_fix_it(simulated, tmp_path, signals, message):
    bad = export(simulated["synthetic"], tmp_path / "d.csv", **{s: -1.0 for s in signals})
    with pytest.raises(P.SignalSignError, match=message):
        import_log(bad, SI_MAP)
    cmap = tmp_path / "map.toml"
    cmap.write_text("[columns]\n" + "".join(f'{k} = "{v}"\n' for k, v in SI_MAP.items())
                    + "[signs]\n" + "".join(f"{s} = -1\n" for s in signals))
    assert main(["import-log", str(bad), "--columns", str(cmap), "--out", str(tmp_path / "o")]) == 0
    fixed = read_log(tmp_path / "o" / "log.parquet").frame
    np.testing.assert_allclose(fixed["meas_vx"], simulated["synthetic"]["meas_vx"].to_numpy()[::5], rtol=1e-9)


# ---- made-up rows ------------------------------------------------------------------------------------------
def _every_other_nan(t):
    t.loc[1::2, "vy"] = np.nan
    return t


def _dropout(t):
    t.loc[len(t) // 2:, "t"] += 100.0
    return t


def _slow(t):
    return t.iloc[::4]


def _ms(t):
    t["t"] *= 1e3
    return t


MADE_UP = [
    (_every_other_nan, SparseSignalError, "'vy' .column 'vy'. is NaN/inf in 500 of 1001 samples .50%.*allowed 5%"),
    (_dropout, P.SamplingError, "time t jumps from 4.99 to 105 s at row 500, a gap of 100 s .10000 missing samples"),
    (_slow, P.SamplingError, "samples every 0.04 s .*more coarsely than ts = 0.02 s: resampling would make up 50%"),
    (_ms, P.SamplingError, "advances by 10 s per row"),  # a 10 s drive read as 10,000 s of 500,000 made-up rows
]


@pytest.mark.parametrize("edit, error, message", MADE_UP, ids=[e.__name__ for e, _, _ in MADE_UP])
def test_rows_that_resampling_would_make_up_are_refused(simulated, tmp_path, edit, error, message):
    table = edit(pd.read_csv(export(simulated["synthetic"], tmp_path / "d.csv")))
    table.to_csv(tmp_path / "d.csv", index=False)
    with pytest.raises(error, match=message):
        import_log(tmp_path / "d.csv", SI_MAP, ts=0.02)


def test_two_signals_on_one_column_are_refused_before_the_file_is_read(tmp_path):
    (tmp_path / "d.csv").write_bytes(b"\x00binary")  # never read
    cols = dict(COLUMNS, fy_rear="FyF")
    with pytest.raises(DuplicateColumnError, match="'fy_front' and 'fy_rear' are both mapped to column 'FyF'"):
        import_log(tmp_path / "d.csv", cols)


# ---- unreadable files --------------------------------------------------------------------------------------
def _write(path, content):
    (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    return path


def test_unreadable_files_are_named_errors_and_out_is_checked_first(tmp_path, capsys):
    table, _ = vehicle_csv(tmp_path / "drive.csv")
    cases = [
        (_write(tmp_path / "empty.csv", ""), LogFileError, "is empty"),
        (_write(tmp_path / "bin.csv", bytes(range(256)) * 8), LogFileError, "is a binary file"),
        (_write(tmp_path / "ragged.csv", "Time,Speed\n1,2\n3,4,5,6\n"), LogFileError, "cannot be parsed as CSV"),
    ]
    text = table.astype({"Speed": object})
    text.loc[17, "Speed"] = "n.a."
    text.to_csv(tmp_path / "text.csv", index=False)
    cases.append((tmp_path / "text.csv", NonNumericError, "column 'Speed' .vx. holds text 'n.a.' at row 17"))
    table.to_parquet(tmp_path / "drive.parquet")
    raw = (tmp_path / "drive.parquet").read_bytes()
    cases.append((_write(tmp_path / "cut.parquet", raw[: len(raw) // 2]), LogFileError,
                  "'.*cut.parquet' is not a readable Parquet file .* truncated or another format"))
    for path, error, message in cases:
        with pytest.raises(error, match=message):
            import_log(path, COLUMNS, UNITS)
    cmap = tmp_path / "map.toml"
    cmap.write_text("[columns]\n" + "".join(f'{k} = "{v}"\n' for k, v in COLUMNS.items())
                    + "[units]\n" + "".join(f'{k} = "{v}"\n' for k, v in UNITS.items()))
    (tmp_path / "blocker").write_text("x")
    # --out is checked before the (binary) log is read
    assert main(["import-log", str(tmp_path / "bin.csv"), "--columns", str(cmap), "--out",
                 str(tmp_path / "blocker" / "o")]) == 2
    assert "--out" in capsys.readouterr().err
    # train names a truncated log file itself
    assert main(["train", "--logs", str(tmp_path / "cut.parquet"), "--out", str(tmp_path / "m")]) == 2
    assert "is not a readable Parquet file" in capsys.readouterr().err


def test_date_time_columns_and_european_csv_are_read(tmp_path):
    table, f = vehicle_csv(tmp_path / "drive.csv")
    stamps = pd.Timestamp("2024-05-01 10:00:00") + pd.to_timedelta(table["Time"], unit="ms")
    units = {k: v for k, v in UNITS.items() if k != "t"}
    for name, frame in (("iso.csv", table.assign(Time=stamps.astype(str))), ("stamp.parquet", table.assign(Time=stamps))):
        (frame.to_csv(tmp_path / name, index=False) if name.endswith(".csv") else frame.to_parquet(tmp_path / name))
        log = import_log(tmp_path / name, COLUMNS, units)
        assert log.metadata["time"] == "date-time"
        np.testing.assert_allclose(log.frame["meas_vx"], f["meas_vx"].to_numpy()[::5][: len(log.frame)], rtol=1e-6)
    table.to_csv(tmp_path / "eu.csv", sep=";", decimal=",", index=False)
    eu = import_log(tmp_path / "eu.csv", COLUMNS, UNITS)
    np.testing.assert_allclose(eu.frame["meas_r"], f["meas_r"].to_numpy()[::5][: len(eu.frame)], rtol=1e-6)
    with pytest.raises(UnitError, match="units.t = 'ms' is invalid for column 'Time': it holds date-times"):
        import_log(tmp_path / "iso.csv", COLUMNS, UNITS)


# ---- import-log and train agree --------------------------------------------------------------------------
def test_every_log_import_log_writes_is_one_train_takes(simulated, tmp_path):
    """Borderline inputs import-log accepts (short NaN runs, a short dropout, a log at the controller's own
    rate) become logs that the data set of train accepts; the rest is refused by import-log itself."""
    base = pd.read_csv(export(simulated["closed loop"], tmp_path / "d.csv"))
    edits = {
        "two NaN rows": lambda t: t.loc[60:61, "r"].__setitem__(slice(None), np.nan) or t,
        "a NaN row in every signal": lambda t: t.loc[90, ["vx", "vy", "ay", "fy_rear"]].__setitem__(slice(None), np.nan) or t,
        "two rows missing": lambda t: t.drop(index=[100, 101]),
        "three rows missing": lambda t: t.drop(index=[100, 101, 102]),
        "as logged": lambda t: t,
    }
    written = 0
    for name, edit in edits.items():
        t = edit(base.copy())
        t.to_csv(tmp_path / "e.csv", index=False)
        try:
            log = import_log(tmp_path / "e.csv", SI_MAP)
        except ValueError:
            assert name == "three rows missing"
            continue
        path = write_log(tmp_path / f"{written}.parquet", log.frame, log.metadata)
        ds = MismatchDataset.from_logs([path], PARAMS)
        assert len(ds) > 0.9 * len(log.frame), name
        written += 1
    assert written == 4
