"""Closed-loop run logs: one documented column schema, Parquet files with run metadata, JSON summaries.

A run log has one row per controller step k (sampling time T_s). Row k holds what the controller saw
at t_k (the measurement), what it commanded over [t_k, t_k + T_s), its predicted horizon, the solver
statistics, and the plant's true state at t_k. The columns, their units and dtypes are
:data:`LOG_COLUMNS`; a file with a missing, extra or mistyped column is refused with a
:class:`LogSchemaError` that names the columns.

Column groups (units SI; angles in rad, forces in N):

- ``t`` [s], ``step`` [-]: sample time and index.
- ``true_*``: the plant's true state at t_k (position, heading, velocities in the body frame,
  accelerations, the road-wheel angle after the actuator, axle forces, sideslip beta = atan2(v_y, v_x)).
- ``meas_*``: the sensor signals (:class:`lmpcc.sim.Measurement`; noisy, with outliers).
- ``est_*``: the state estimate the controller received (:mod:`lmpcc.estimation`: v_x, v_y, r from the
  estimator, the INS pose); schema version 2 added these.
- ``cmd_*``: the :class:`ActuatorCommand` sent to the plant (held over the step).
- ``predicted`` (list<float64>): the controller's predicted horizon, row-major flattened
  (N+1, n_x); ``predicted_nx`` gives n_x (0 and an empty list when the controller predicts nothing).
  Reshape a row with :func:`predicted_horizon`; the state names are in the metadata
  (``predicted_states``).
- ``model_fy_front``, ``model_fy_rear`` [N]: the controller model's axle lateral forces at the
  measured state and the applied command (learned mean included); ``model_r_next`` [rad/s]: its
  one-step prediction of the yaw rate at t_{k+1}. NaN when the controller has no model. The
  mismatch metrics compare them with the measurements (``lmpcc.control.metrics``).
- ``status`` (string), ``solve_time`` [s], ``iterations`` [-], ``fallback`` (bool): solver outcome.

The Parquet file carries the run metadata as JSON under the key ``lmpcc`` (scenario, controller,
plant, speed, versions, ``schema_version``); :func:`read_log` returns it beside the frame.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from lmpcc.io import atomic_path, write_json

__all__ = [
    "LOG_COLUMNS",
    "SCHEMA_VERSION",
    "Column",
    "LogSchemaError",
    "RunLog",
    "arrow_schema",
    "column_names",
    "empty_log",
    "predicted_horizon",
    "read_log",
    "read_summary",
    "validate_log",
    "write_log",
    "write_summary",
]

SCHEMA_VERSION = 2
"""Version of :data:`LOG_COLUMNS`; bump it whenever a column is added, removed or changes meaning."""

METADATA_KEY = b"lmpcc"


@dataclass(frozen=True)
class Column:
    """One log column: its name, arrow dtype (``float64``, ``int64``, ``bool``, ``string`` or
    ``list<float64>``), unit and meaning."""

    name: str
    dtype: str
    unit: str
    description: str


def _c(name: str, dtype: str, unit: str, description: str) -> Column:
    return Column(name, dtype, unit, description)


_STATE_DOC = {
    "X": ("m", "global x position of the CG"),
    "Y": ("m", "global y position of the CG (positive to the left)"),
    "psi": ("rad", "heading (yaw angle)"),
    "vx": ("m/s", "longitudinal velocity in the body frame"),
    "vy": ("m/s", "lateral velocity in the body frame"),
    "r": ("rad/s", "yaw rate"),
    "ax": ("m/s^2", "longitudinal acceleration in the body frame"),
    "ay": ("m/s^2", "lateral acceleration in the body frame"),
    "delta": ("rad", "road-wheel steering angle"),
    "fx_front": ("N", "front-axle longitudinal force"),
    "fx_rear": ("N", "rear-axle longitudinal force"),
    "fy_front": ("N", "front-axle lateral force"),
    "fy_rear": ("N", "rear-axle lateral force"),
}

MEASURED_SIGNALS: tuple[str, ...] = tuple(_STATE_DOC)
"""Fields of a Measurement (besides ``t``), logged as ``meas_<name>``."""

TRUE_SIGNALS: tuple[str, ...] = tuple(_STATE_DOC) + ("beta",)
"""True plant signals, logged as ``true_<name>``."""

ESTIMATED_STATES: tuple[str, ...] = ("X", "Y", "psi", "vx", "vy", "r")
"""States of the estimate the controller received (:mod:`lmpcc.estimation`), logged as ``est_<name>``."""

COMMAND_SIGNALS: tuple[str, ...] = ("delta", "fx_front", "fx_rear")
"""Fields of an ActuatorCommand, logged as ``cmd_<name>``."""

LOG_COLUMNS: tuple[Column, ...] = (
    (
        _c("t", "float64", "s", "time of the controller step"),
        _c("step", "int64", "-", "controller step index k"),
    )
    + tuple(_c(f"true_{n}", "float64", u, f"plant true {d}") for n, (u, d) in _STATE_DOC.items())
    + (_c("true_beta", "float64", "rad", "plant true sideslip angle atan2(v_y, v_x)"),)
    + tuple(_c(f"meas_{n}", "float64", u, f"measured {d}") for n, (u, d) in _STATE_DOC.items())
    + tuple(
        _c(f"est_{n}", "float64", _STATE_DOC[n][0], f"estimated {_STATE_DOC[n][1]} (what the controller got)")
        for n in ESTIMATED_STATES
    )
    + (
        _c("cmd_delta", "float64", "rad", "commanded road-wheel angle"),
        _c("cmd_fx_front", "float64", "N", "commanded front-axle longitudinal force"),
        _c("cmd_fx_rear", "float64", "N", "commanded rear-axle longitudinal force"),
        _c("predicted", "list<float64>", "SI", "predicted horizon (N+1, n_x), row-major flattened"),
        _c("predicted_nx", "int64", "-", "number of predicted states n_x (0: no prediction)"),
        _c("model_fy_front", "float64", "N", "controller model's front lateral force at the measured state"),
        _c("model_fy_rear", "float64", "N", "controller model's rear lateral force at the measured state"),
        _c("model_r_next", "float64", "rad/s", "controller model's one-step yaw-rate prediction for t_{k+1}"),
        _c("status", "string", "-", "solver status text"),
        _c("solve_time", "float64", "s", "wall time of the controller call"),
        _c("iterations", "int64", "-", "solver iterations (0 if not iterative)"),
        _c("fallback", "bool", "-", "true when the command is a fallback (failed solve)"),
    )
)
"""The log schema, in file order."""

_ARROW_TYPES = {
    "float64": pa.float64(),
    "int64": pa.int64(),
    "bool": pa.bool_(),
    "string": pa.string(),
    "list<float64>": pa.list_(pa.float64()),
}


class LogSchemaError(ValueError):
    """A log frame or file does not match :data:`LOG_COLUMNS` (the message names the columns)."""


@dataclass
class RunLog:
    """A validated log frame with its run metadata."""

    frame: pd.DataFrame
    metadata: dict[str, Any] = field(default_factory=dict)


def column_names() -> list[str]:
    """Names of :data:`LOG_COLUMNS` in file order."""
    return [c.name for c in LOG_COLUMNS]


def arrow_schema(metadata: Mapping[str, Any] | None = None) -> pa.Schema:
    """The arrow schema of a log; ``metadata`` (JSON-serialisable) is attached under ``lmpcc``."""
    schema = pa.schema([pa.field(c.name, _ARROW_TYPES[c.dtype], nullable=True) for c in LOG_COLUMNS])
    if metadata is not None:
        schema = schema.with_metadata({METADATA_KEY: _metadata_json(metadata)})
    return schema


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _metadata_json(metadata: Mapping[str, Any]) -> bytes:
    data = _plain(dict(metadata))
    data.setdefault("schema_version", SCHEMA_VERSION)
    try:
        return json.dumps(data, sort_keys=True).encode("utf-8")
    except TypeError as exc:
        raise ValueError(f"log metadata is not JSON-serialisable: {exc}") from None


def empty_log() -> pd.DataFrame:
    """A zero-row frame with every log column at its dtype."""
    return arrow_schema().empty_table().to_pandas()


def _check_columns(names: list[str], where: str) -> None:
    expected = column_names()
    missing = [n for n in expected if n not in names]
    extra = [n for n in names if n not in expected]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing column(s) {', '.join(missing)}")
        if extra:
            parts.append(f"unexpected column(s) {', '.join(extra)}")
        raise LogSchemaError(f"{where}: {'; '.join(parts)} (schema version {SCHEMA_VERSION})")


def validate_log(frame: pd.DataFrame) -> pa.Table:
    """Check ``frame`` against :data:`LOG_COLUMNS` and return it as an arrow table in schema order.

    Raises :class:`LogSchemaError` naming missing or unexpected columns, or a column whose values
    cannot be represented at its dtype (e.g. text in a float column, NaN in an integer column).
    """
    if not isinstance(frame, pd.DataFrame):
        raise LogSchemaError(f"log: expected a pandas DataFrame, got {type(frame).__name__}")
    _check_columns([str(c) for c in frame.columns], "log frame")
    arrays = []
    for col in LOG_COLUMNS:
        values = frame[col.name]
        try:
            if col.dtype == "list<float64>":
                data = [np.asarray(v, dtype=np.float64).ravel().tolist() for v in values]
                arr = pa.array(data, type=_ARROW_TYPES[col.dtype])
            elif col.dtype == "string":
                arr = pa.array([str(v) for v in values], type=pa.string())
            elif col.dtype == "bool":
                if values.isna().any():
                    raise TypeError("missing values")
                arr = pa.array(values.to_numpy(dtype=bool), type=pa.bool_())
            elif col.dtype == "int64":
                if values.isna().any():
                    raise TypeError("missing values")
                num = values.to_numpy()
                if num.dtype.kind == "f" and not np.all(num == np.round(num)):
                    raise TypeError("non-integer values")
                arr = pa.array(num.astype(np.int64), type=pa.int64())
            else:
                arr = pa.array(values.to_numpy(dtype=np.float64), type=pa.float64())
        except (TypeError, ValueError, pa.ArrowInvalid) as exc:
            raise LogSchemaError(
                f"log column {col.name!r}: values cannot be stored as {col.dtype} ({exc})"
            ) from None
        arrays.append(arr)
    return pa.Table.from_arrays(arrays, schema=arrow_schema())


def write_log(path: str | Path, frame: pd.DataFrame, metadata: Mapping[str, Any]) -> Path:
    """Validate ``frame`` and write it to ``path`` (Parquet) atomically with ``metadata``.

    ``metadata`` should name the scenario, controller, plant, speed and software versions; it is
    stored as JSON together with ``schema_version``.
    """
    table = validate_log(frame)
    table = table.replace_schema_metadata({METADATA_KEY: _metadata_json(metadata)})
    path = Path(path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path


def read_log(path: str | Path) -> RunLog:
    """Read a log written by :func:`write_log`; refuses files whose columns or dtypes differ."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"log file {str(path)!r} does not exist")
    table = pq.read_table(path)
    _check_columns(table.schema.names, f"log file {str(path)!r}")
    for col in LOG_COLUMNS:
        got = table.schema.field(col.name).type
        if got != _ARROW_TYPES[col.dtype]:
            raise LogSchemaError(
                f"log file {str(path)!r}: column {col.name!r} has type {got}, expected {col.dtype}"
            )
    raw = (table.schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise LogSchemaError(f"log file {str(path)!r} has no lmpcc metadata (not written by write_log)")
    metadata = json.loads(raw.decode("utf-8"))
    version = metadata.get("schema_version")
    if version != SCHEMA_VERSION:
        raise LogSchemaError(
            f"log file {str(path)!r} has schema version {version!r}; "
            f"this lmpcc reads version {SCHEMA_VERSION}"
        )
    frame = table.select(column_names()).to_pandas()
    frame["predicted"] = [np.asarray(v, dtype=np.float64) for v in frame["predicted"]]
    return RunLog(frame=frame, metadata=metadata)


def predicted_horizon(frame: pd.DataFrame, row: int) -> np.ndarray:
    """The predicted horizon of log row ``row`` as an (N+1, n_x) array ((0, 0) without prediction)."""
    nx = int(frame["predicted_nx"].iloc[row])
    flat = np.asarray(frame["predicted"].iloc[row], dtype=np.float64)
    if nx == 0:
        return np.zeros((0, 0))
    if flat.size % nx:
        raise LogSchemaError(f"log row {row}: predicted has {flat.size} values, not a multiple of n_x = {nx}")
    return flat.reshape(-1, nx)


def write_summary(path: str | Path, summary: Mapping[str, Any]) -> Path:
    """Write a run summary as JSON atomically (non-finite numbers become null)."""
    return write_json(path, dict(summary))


def read_summary(path: str | Path) -> dict[str, Any]:
    """Read a summary written by :func:`write_summary`."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"summary file {str(path)!r} does not exist")
    return json.loads(path.read_text())
