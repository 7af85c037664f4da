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

Values are validated on read (:func:`validate_values`, also public for importers of foreign logs); each
failure is a :class:`LogValidationError` (a ``ValueError``) of a named kind:

- :class:`LogSchemaError`: missing, extra or mistyped columns;
- :class:`LogTimeError` (:func:`validate_time`): ``t`` not finite, repeated or decreasing; ``step`` not
  increasing;
- :class:`LogUnitError` (:func:`validate_units`): values beyond what the SI unit allows
  (:data:`PLAUSIBLE`: a speed above 120 "m/s" is km/h, a wheel angle above pi/2 "rad" is degrees), measured
  and true values of a signal in a unit ratio (3.6, 180/pi), a jump by such a factor inside a column, or a
  sampling interval that disagrees with the metadata's ``ts``;
- :class:`LogNonFiniteError` (:func:`validate_finite`): a stretch of two or more consecutive NaN / inf
  rows in a ``true_*``, ``meas_*`` or ``cmd_*`` column (a single gap, and the command of the step at
  which a controller gave up, are allowed).

A file that is not a readable Parquet file (truncated, another format) is a :class:`LogFileError` naming the
file, raised by :func:`read_log` and :func:`read_log_metadata` before any value is read.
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
    "LogFileError",
    "LogNonFiniteError",
    "LogSchemaError",
    "LogTimeError",
    "LogUnitError",
    "LogValidationError",
    "PLAUSIBLE",
    "RunLog",
    "arrow_schema",
    "column_names",
    "empty_log",
    "predicted_horizon",
    "read_log",
    "read_log_metadata",
    "read_parquet_table",
    "read_summary",
    "validate_finite",
    "validate_log",
    "validate_time",
    "validate_units",
    "validate_values",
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


class LogValidationError(ValueError):
    """A log cannot be used; the subclass says why, the message names the column, rows and values."""


class LogFileError(LogValidationError):
    """A file cannot be read as a log at all: empty, truncated, binary or another format (the message names
    the file and what the reader found)."""


class LogSchemaError(LogValidationError):
    """A log frame or file does not match :data:`LOG_COLUMNS` (the message names the columns)."""


class LogTimeError(LogValidationError):
    """The time column is not finite and strictly increasing (or ``step`` is not increasing)."""


class LogUnitError(LogValidationError):
    """Values are not in the column's SI unit (km/h for m/s, degrees for rad, ms for s) or mix units."""


class LogNonFiniteError(LogValidationError):
    """A stretch of non-finite values in a signal column."""


PLAUSIBLE: dict[str, float] = {
    "vx": 120.0,
    "vy": 120.0,
    "r": 10.0,
    "delta": math.pi / 2,
    "beta": math.pi,
    "ax": 100.0,
    "ay": 100.0,
}
"""Largest magnitude of each signal (``true_``, ``meas_``, ``cmd_`` columns) in its SI unit [m/s, rad/s,
rad, m/s^2]: beyond it the value is taken for another unit (km/h, deg/s, degrees)."""

_UNIT_FACTORS = {"vx": (3.6, "km/h"), "vy": (3.6, "km/h"), "r": (180 / math.pi, "deg/s"),
                 "delta": (180 / math.pi, "degrees")}
_SI = {"vx": "m/s", "vy": "m/s", "r": "rad/s", "delta": "rad", "beta": "rad", "ax": "m/s^2", "ay": "m/s^2"}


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


def _numeric(frame: pd.DataFrame, name: str) -> np.ndarray | None:
    if name not in frame.columns:
        return None
    try:
        return frame[name].to_numpy(dtype=np.float64)
    except (TypeError, ValueError):
        raise LogSchemaError(f"log column {name!r}: values are not numbers") from None


def validate_time(frame: pd.DataFrame, where: str = "log") -> None:
    """``t`` finite and strictly increasing, ``step`` (if present) strictly increasing; else
    :class:`LogTimeError` naming the first offending rows and their values."""
    t = _numeric(frame, "t")
    if t is None:
        raise LogSchemaError(f"{where}: missing column t")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise LogTimeError(f"{where}: time t is not finite at row {int(bad[0])} (t = {t[bad[0]]!r}); "
                           f"{bad.size} row(s) in all")
    dt = np.diff(t)
    rep = np.flatnonzero(dt == 0)
    if rep.size:
        k = int(rep[0])
        raise LogTimeError(f"{where}: time t is duplicated at rows {k} and {k + 1} (t = {t[k]:g} s); "
                           f"{rep.size} repeat(s) in all: expected strictly increasing time")
    back = np.flatnonzero(dt < 0)
    if back.size:
        k = int(back[0])
        raise LogTimeError(f"{where}: time t decreases at row {k + 1} (t = {t[k + 1]:g} s after {t[k]:g} s); "
                           f"{back.size} decrease(s) in all: expected strictly increasing time (shuffled rows?)")
    step = _numeric(frame, "step")
    if step is not None and step.size > 1:
        ds = np.diff(step)
        bad = np.flatnonzero(~(ds > 0))
        if bad.size:
            k = int(bad[0])
            raise LogTimeError(f"{where}: step does not increase at row {k + 1} ({step[k + 1]:g} after {step[k]:g})")


def _level_changes(x: np.ndarray, k: int, factor: float, window: int = 5) -> bool:
    """Whether the median magnitude over ``window`` rows after row k differs from the one up to row k by
    ``factor`` (either way, within 25 %)."""
    before = np.abs(x[max(0, k - window + 1) : k + 1])
    after = np.abs(x[k + 1 : k + 1 + window])
    before, after = before[np.isfinite(before)], after[np.isfinite(after)]
    if before.size < 2 or after.size < 2:
        return True  # too short to tell: keep the jump
    lo, hi = float(np.median(before)), float(np.median(after))
    if lo <= 0 or hi <= 0:
        return False
    ratio = hi / lo
    return abs(ratio / factor - 1) < 0.25 or abs(ratio * factor - 1) < 0.25


def validate_units(frame: pd.DataFrame, where: str = "log", ts: float | None = None) -> None:
    """Each signal within :data:`PLAUSIBLE` of its SI unit, measured and true values of one signal in the
    same unit, no jump by a unit factor inside a column, and (with ``ts``) the sampling interval of the
    metadata; else :class:`LogUnitError` naming the column, the row and the unit suspected."""
    _check_plausible_values(frame, where)
    _check_unit_factors(frame, where)
    t = _numeric(frame, "t")
    _check_speed_against_positions(frame, t, where)
    if ts is not None and len(frame) > 2:
        _check_time_unit(t, ts, where)


def _check_plausible_values(frame: pd.DataFrame, where: str) -> None:
    """Each ``true_*``, ``meas_*`` and ``cmd_*`` signal within :data:`PLAUSIBLE` of its SI unit."""
    for sig, limit in PLAUSIBLE.items():
        for prefix in ("true_", "meas_", "cmd_"):
            x = _numeric(frame, prefix + sig)
            if x is None:
                continue
            with np.errstate(invalid="ignore"):
                over = np.flatnonzero(np.isfinite(x) & (np.abs(x) > limit))
            if over.size:
                k = int(over[0])
                other = _UNIT_FACTORS.get(sig, (None, "another unit"))[1]
                raise LogUnitError(
                    f"{where}: column {prefix + sig!r} = {x[k]:g} at row {k} is invalid: |value| <= {limit:g} "
                    f"{_SI[sig]} expected ({over.size} row(s) beyond); {other} instead of {_SI[sig]}?"
                )


def _check_unit_factors(frame: pd.DataFrame, where: str) -> None:
    """Measured and true values of a signal not a unit factor apart, and no jump by a unit factor inside a
    column that persists (a unit switch)."""
    for sig, (factor, other) in _UNIT_FACTORS.items():
        true, meas = _numeric(frame, "true_" + sig), _numeric(frame, "meas_" + sig)
        if true is None or meas is None:
            continue
        scale = {"vx": 2.0, "vy": 2.0, "r": 0.05, "delta": 0.01}[sig]
        ok = np.isfinite(true) & np.isfinite(meas) & (np.abs(true) > scale)
        if ok.sum() >= 5:
            ratio = float(np.median(np.abs(meas[ok] / true[ok])))
            for f in (factor, 1 / factor):
                if abs(ratio / f - 1) < 0.1:
                    raise LogUnitError(
                        f"{where}: columns 'meas_{sig}' and 'true_{sig}' differ by a factor {ratio:.3g} (median over "
                        f"{int(ok.sum())} rows): mixed units ({other} and {_SI[sig]}); expected both in {_SI[sig]}"
                    )
        for prefix, x in (("true_", true), ("meas_", meas)):
            a, b = x[:-1], x[1:]
            with np.errstate(invalid="ignore", divide="ignore"):
                r = np.abs(b / a)
                # a unit switch scales the value, so it keeps its sign (a steering angle crossing zero
                # on its way back to centre is not one)
                jump = (np.abs(a) > scale) & (np.abs(b - a) > 2 * scale) & (a * b > 0) & (
                    (np.abs(r / factor - 1) < 0.05) | (np.abs(r * factor - 1) < 0.05))
            # A unit switch persists; a single sensor outlier (a gyro spike of 15 sigma) does not: keep the
            # jumps after which the level stays changed by the factor over the next rows.
            hits = [int(k) for k in np.flatnonzero(jump) if _level_changes(x, int(k), factor)]
            if hits:
                k = hits[0]
                raise LogUnitError(
                    f"{where}: column {prefix + sig!r} jumps from {a[k]:g} to {b[k]:g} between rows {k} and {k + 1}: "
                    f"a factor {r[k]:.3g}, mixed units ({other} and {_SI[sig]}); expected {_SI[sig]} throughout"
                )


def _check_speed_against_positions(frame: pd.DataFrame, t: np.ndarray | None, where: str) -> None:
    """The speed of the velocity columns matches the speed of the positions over time (true and measured)."""
    for prefix in ("true_", "meas_"):
        cols = [_numeric(frame, prefix + n) for n in ("X", "Y", "vx", "vy")]
        if t is None or any(c is None for c in cols) or len(frame) < 5:
            continue
        X, Y, vx, vy = cols
        # over windows of about one second: position noise averages out, the chord stays close to the arc
        dt = float(np.median(np.diff(t)))
        k = int(min(max(1, round(1.0 / dt)) if dt > 0 else 1, len(frame) - 1))
        with np.errstate(invalid="ignore", divide="ignore"):
            v_pos = np.hypot(X[k:] - X[:-k], Y[k:] - Y[:-k]) / (t[k:] - t[:-k])
            speed = np.hypot(vx, vy)
            csum = np.concatenate(([0.0], np.cumsum(np.where(np.isfinite(speed), speed, 0.0))))
            v_body = (csum[k + 1:] - csum[1:-k]) / k
        ok = np.isfinite(v_pos) & np.isfinite(v_body)
        if ok.sum() < 5 or np.median(v_pos[ok]) < 1.0:
            continue
        ratio = float(np.median(v_body[ok]) / np.median(v_pos[ok]))
        if not 0.7 <= ratio <= 1.4:
            hint = " (km/h instead of m/s?)" if abs(ratio / 3.6 - 1) < 0.15 else ""
            raise LogUnitError(
                f"{where}: columns {prefix}vx/{prefix}vy give {ratio:.3g} x the speed of the positions "
                f"{prefix}X/{prefix}Y over time t{hint}: expected m/s, m and s throughout"
            )


def _check_time_unit(t: np.ndarray | None, ts: float, where: str) -> None:
    """The median step of t is within a factor 2 of the metadata's ``ts`` (t in seconds)."""
    if t is not None and np.all(np.isfinite(t)):
        dt = float(np.median(np.diff(t)))
        if not (0.5 * ts <= dt <= 2.0 * ts):
            raise LogUnitError(
                f"{where}: time t advances by {dt:g} per row (median) but the metadata's ts = {ts:g} s: "
                "expected t in seconds"
            )


def validate_finite(frame: pd.DataFrame, where: str = "log", min_stretch: int = 2) -> None:
    """No stretch of ``min_stretch`` or more consecutive non-finite rows in a ``true_*``, ``meas_*`` or
    ``cmd_*`` column; else :class:`LogNonFiniteError` naming the column, the rows and the times. A
    ``true_*`` or ``cmd_*`` column that is NaN throughout is a signal the log does not have (a vehicle's
    own log has no plant truth and, imported, no controller commands), not a gap."""
    t = _numeric(frame, "t")
    for name in frame.columns:
        if not str(name).startswith(("true_", "meas_", "cmd_")):
            continue
        x = _numeric(frame, str(name))
        bad = ~np.isfinite(x)
        if bad.sum() < min_stretch:
            continue
        if bad.all() and str(name).startswith(("true_", "cmd_")):
            continue
        # lengths of the runs of consecutive non-finite rows
        edges = np.diff(np.concatenate(([0], bad.astype(np.int8), [0])))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        longest = int(np.argmax(ends - starts))
        if ends[longest] - starts[longest] >= min_stretch:
            a, b = int(starts[longest]), int(ends[longest]) - 1
            when = f" (t = {t[a]:g} to {t[b]:g} s)" if t is not None else ""
            raise LogNonFiniteError(
                f"{where}: column {name!r} is not finite in rows {a} to {b}{when}, {b - a + 1} consecutive rows "
                f"({int(bad.sum())} in all): expected finite values, at most a single-row gap"
            )


def validate_values(frame: pd.DataFrame, where: str = "log", ts: float | None = None) -> None:
    """:func:`validate_time`, :func:`validate_finite` and :func:`validate_units` in turn."""
    validate_time(frame, where)
    validate_finite(frame, where)
    validate_units(frame, where, ts)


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


def read_parquet_table(path: str | Path, where: str | None = None, *, schema_only: bool = False) -> Any:
    """The arrow table (or with ``schema_only`` its schema) of a Parquet file; a file that pyarrow cannot
    read (truncated, not Parquet) is a :class:`LogFileError` naming it, with pyarrow's reason."""
    path = Path(path)
    where = where or f"log file {str(path)!r}"
    try:
        return pq.read_schema(path) if schema_only else pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        reason = str(exc).replace(f"'{path}'", "the file").replace(str(path), "the file").strip()
        size = path.stat().st_size if path.exists() else 0
        raise LogFileError(
            f"{where} is not a readable Parquet file ({size} bytes; truncated or another format?): {reason}"
        ) from None


def read_log(path: str | Path, *, validate: bool = True) -> RunLog:
    """Read a log written by :func:`write_log`; refuses files whose columns or dtypes differ and (with
    ``validate``) whose values fail :func:`validate_values`."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"log file {str(path)!r} does not exist")
    table = read_parquet_table(path)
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
    if validate:
        ts = metadata.get("ts")
        validate_values(frame, f"log file {str(path)!r}", float(ts) if isinstance(ts, (int, float)) else None)
    return RunLog(frame=frame, metadata=metadata)


def read_log_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata of a log written by :func:`write_log`, without reading its rows."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"log file {str(path)!r} does not exist")
    raw = (read_parquet_table(path, schema_only=True).metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise LogSchemaError(f"log file {str(path)!r} has no lmpcc metadata (not written by write_log)")
    return json.loads(raw.decode("utf-8"))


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
