"""Run-log schema: exact Parquet round trip, metadata, and clear refusals of malformed logs."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lmpcc.data import log as L


def _frame(n: int = 5, nx: int = 3, horizon: int = 4) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    data: dict[str, object] = {}
    for col in L.LOG_COLUMNS:
        if col.dtype == "float64":
            data[col.name] = 0.1 * rng.normal(size=n)
        elif col.dtype == "int64":
            data[col.name] = np.arange(n, dtype=np.int64) * 3
        elif col.dtype == "bool":
            data[col.name] = np.arange(n) % 2 == 0
        elif col.dtype == "string":
            data[col.name] = [f"status-{i}" for i in range(n)]
    data["t"] = np.arange(n) * 0.05  # a valid log has strictly increasing time
    data["predicted_nx"] = np.full(n, nx, dtype=np.int64)
    data["predicted"] = [rng.normal(size=(horizon + 1) * nx) for _ in range(n)]
    data["model_fy_front"] = np.full(n, np.nan)
    return pd.DataFrame(data)[L.column_names()]


def test_schema_round_trips_exactly(tmp_path):
    frame = _frame()
    meta = {
        "scenario": "dlc",
        "controller": "pursuit",
        "plant": "highfidelity",
        "speed_kmh": 55.0,
        "versions": {"lmpcc": "0.1.0"},
        "predicted_states": ["X", "Y", "psi"],
    }
    path = L.write_log(tmp_path / "log.parquet", frame, meta)
    back = L.read_log(path)
    assert list(back.frame.columns) == L.column_names()
    for col in L.LOG_COLUMNS:
        if col.dtype == "list<float64>":
            for a, b in zip(frame[col.name], back.frame[col.name]):
                np.testing.assert_array_equal(np.asarray(a), b)
        elif col.dtype == "float64":
            np.testing.assert_array_equal(frame[col.name].to_numpy(), back.frame[col.name].to_numpy())
        else:
            assert frame[col.name].tolist() == back.frame[col.name].tolist()
    assert back.metadata == {**meta, "schema_version": L.SCHEMA_VERSION}
    # The stored arrow schema is the documented one, column for column.
    assert pq.read_schema(path).remove_metadata().equals(L.arrow_schema())
    horizon = L.predicted_horizon(back.frame, 2)
    assert horizon.shape == (5, 3)
    np.testing.assert_array_equal(horizon.ravel(), frame["predicted"].iloc[2])
    # No temporary files left behind by the atomic write.
    assert [p.name for p in tmp_path.iterdir()] == ["log.parquet"]


def test_empty_log_round_trips(tmp_path):
    path = L.write_log(tmp_path / "empty.parquet", L.empty_log(), {"scenario": "dlc"})
    back = L.read_log(path)
    assert len(back.frame) == 0 and list(back.frame.columns) == L.column_names()


def test_missing_and_extra_columns_are_named(tmp_path):
    frame = _frame().drop(columns=["cmd_delta"])
    frame["surprise"] = 1.0
    with pytest.raises(
        L.LogSchemaError, match="missing column\\(s\\) cmd_delta.*unexpected column\\(s\\) surprise"
    ):
        L.write_log(tmp_path / "bad.parquet", frame, {})
    # A file written by someone else with a column too few is refused on reading.
    table = pa.Table.from_pandas(_frame().drop(columns=["solve_time"]), preserve_index=False)
    pq.write_table(table, tmp_path / "foreign.parquet")
    with pytest.raises(L.LogSchemaError, match="missing column\\(s\\) solve_time"):
        L.read_log(tmp_path / "foreign.parquet")


def test_wrong_dtypes_and_metadata_are_refused(tmp_path):
    frame = _frame()
    frame["iterations"] = [1.5] * len(frame)
    with pytest.raises(L.LogSchemaError, match="'iterations'.*int64"):
        L.validate_log(frame)
    frame = _frame()
    frame["t"] = ["a"] * len(frame)
    with pytest.raises(L.LogSchemaError, match="'t'"):
        L.validate_log(frame)
    # Right columns but no lmpcc metadata: not one of our logs.
    pq.write_table(L.validate_log(_frame()), tmp_path / "nometa.parquet")
    with pytest.raises(L.LogSchemaError, match="no lmpcc metadata"):
        L.read_log(tmp_path / "nometa.parquet")
    with pytest.raises(FileNotFoundError):
        L.read_log(tmp_path / "absent.parquet")


def test_summary_json_round_trip(tmp_path):
    summary = {"passed": False, "peak_sideslip": np.float64(0.1), "x_first": float("nan"), "speeds": [1, 2]}
    L.write_summary(tmp_path / "summary.json", summary)
    assert L.read_summary(tmp_path / "summary.json") == {
        "passed": False,
        "peak_sideslip": 0.1,
        "x_first": None,
        "speeds": [1, 2],
    }
