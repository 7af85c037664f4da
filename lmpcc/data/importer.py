"""Import a vehicle's own log (CSV or Parquet) as an lmpcc run log that ``train`` and ``evaluate-models`` take.

Only the signals a test vehicle records are needed -- no controller columns. The minimal column set
(:data:`REQUIRED`; SI names of :mod:`lmpcc.data.log`'s ``meas_*`` channels):

| signal | meaning | units accepted |
|---|---|---|
| ``t`` | time (numbers, or date-times: a Parquet timestamp or ISO 8601 text) | s, ms, us, ns |
| ``vx`` | longitudinal velocity (wheel speed or INS) | m/s, km/h |
| ``vy`` | lateral velocity of a GNSS-aided INS | m/s, km/h |
| ``r`` | yaw rate (gyro) | rad/s, deg/s |
| ``ax``, ``ay`` | body accelerations | m/s^2, g |
| ``delta`` | road-wheel steering angle | rad, deg |
| ``fx_front``, ``fx_rear`` | axle longitudinal forces | N, kN |
| ``fy_front``, ``fy_rear`` | axle lateral forces (force-sensing bearings) | N, kN |

Optional: ``X``, ``Y`` [m], ``psi`` [rad, deg] (the INS pose; neither targets nor features use it, so it is
0 when absent; when present the checks compare it with the speeds and the yaw rate).

The column map (TOML / YAML / JSON) names the file's column for each signal, where it is not SI its unit,
and where the logger's axes differ from ISO 8855 (x forward, y left, z up) the sign::

    [columns]
    t = "Time"
    vx = "VelForward"
    vy = "VelLateral"
    r = "AngRateZ"
    ...
    [units]
    vx = "km/h"
    r = "deg/s"
    delta = "deg"
    [signs]
    r = -1

Checks, in this order and all before anything is written, each a :class:`LogImportError` subclass (or a
:class:`~lmpcc.data.plausibility.PlausibilityError`) naming the signal, what was found and what is allowed:

- the map: a signal without a column or a column missing from the file (:class:`MissingColumnError`), two
  signals on one column (:class:`DuplicateColumnError`), a unit that is not allowed (:class:`UnitError`);
- the file: empty, binary, not parseable, a truncated Parquet file (:class:`LogFileError`); text in a
  numeric column (:class:`NonNumericError`);
- time: not finite, repeated or going back (:class:`TimeOrderError`); sampled implausibly finely or
  coarsely -- time in ms declared as s -- or with a gap longer than ``max_nan_run`` samples
  (:class:`~lmpcc.data.plausibility.SamplingError`), or more coarsely than ``ts`` (resampling would make up
  rows; :class:`~lmpcc.data.plausibility.SamplingError`);
- missing samples: a stretch of more than ``max_nan_run`` consecutive non-finite samples
  (:class:`NonFiniteStretchError`) or more than ``max_nan_fraction`` of a signal's samples
  (:class:`SparseSignalError`: every other row NaN is half the log made up by interpolation);
- physics: :func:`lmpcc.data.plausibility.check_log` on the log as it would be written (units that the
  relations between the signals contradict, sign conventions, ranges against the car's ``steer_max`` and
  mass), and :func:`lmpcc.data.log.validate_values` -- exactly what ``train`` runs on the log it reads, so
  import-log never writes a log that training refuses.

Short stretches of missing samples (at most ``max_nan_run``) are filled by linear interpolation, and the log
is resampled to the controller's sampling time ``ts`` (linear interpolation) when its own rate is finer,
because the yaw-rate target is a one-step error of that step length. The state estimate the controller
would have had (``est_*``) is filled in by the causal filter of :mod:`lmpcc.estimation`; the plant-truth
(``true_*``) and controller columns are NaN.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from lmpcc import config
from lmpcc.data import log as runlog
from lmpcc.data import plausibility
from lmpcc.data.plausibility import KIND, UNITS
from lmpcc.vehicle.params import VehicleParams

__all__ = [
    "MAX_NAN_FRACTION",
    "OPTIONAL",
    "REQUIRED",
    "UNITS",
    "ColumnMap",
    "DuplicateColumnError",
    "LogFileError",
    "LogImportError",
    "MissingColumnError",
    "NonFiniteStretchError",
    "NonNumericError",
    "SparseSignalError",
    "TimeOrderError",
    "UnitError",
    "import_log",
    "load_column_map",
]

REQUIRED: tuple[str, ...] = (
    "t", "vx", "vy", "r", "ax", "ay", "delta", "fx_front", "fx_rear", "fy_front", "fy_rear",
)
"""Signals a vehicle log must have."""
OPTIONAL: tuple[str, ...] = ("X", "Y", "psi")
"""Signals a vehicle log may have (0 when absent)."""

MAX_NAN_FRACTION = 0.05
"""Largest share of a signal's samples that may be missing (and filled in by interpolation): isolated
dropouts are a logger's normal state, half a signal interpolated is made-up data."""

LogFileError = runlog.LogFileError


class LogImportError(ValueError):
    """A vehicle log or its column map is not usable (the message names the signal)."""


class MissingColumnError(LogImportError):
    """A required signal has no column in the map, or the mapped column is not in the file."""


class DuplicateColumnError(LogImportError):
    """Two signals are mapped to one file column."""


class UnitError(LogImportError):
    """A unit that is not allowed for its signal."""


class NonNumericError(LogImportError):
    """A signal's column holds text (or date-times) where numbers are expected."""


class TimeOrderError(LogImportError):
    """Time is not finite, repeated or goes back."""


class NonFiniteStretchError(LogImportError):
    """A signal is NaN / inf for longer than allowed."""


class SparseSignalError(LogImportError):
    """A signal is missing in more than :data:`MAX_NAN_FRACTION` of its samples."""


class ColumnMap(NamedTuple):
    """A column map: signal -> file column, signal -> unit (SI when absent), signal -> sign (+1 or -1)."""

    columns: dict[str, str]
    units: dict[str, str]
    signs: dict[str, int]


def load_column_map(path: str | Path) -> ColumnMap:
    """The :class:`ColumnMap` of a column-map file (module docstring); unknown tables and signals, values
    of the wrong type and two signals on one column are refused, naming them."""
    data = config.load_mapping(path)
    where = f"column map {str(path)!r}"
    if not isinstance(data, dict) or "columns" not in data:
        raise LogImportError(f"{where}: expected a [columns] table (signal = file column)")
    unknown = sorted(set(data) - {"columns", "units", "signs"})
    if unknown:
        raise LogImportError(f"{where}: unknown table(s) {', '.join(unknown)}; allowed columns, units, signs")
    tables = {k: data.get(k, {}) for k in ("columns", "units", "signs")}
    known = set(REQUIRED) | set(OPTIONAL)
    for table, entries in tables.items():
        if not isinstance(entries, dict):
            raise LogImportError(f"{where}: [{table}] = {entries!r} is invalid: expected a table (signal = value)")
        bad = sorted(set(entries) - known)
        if bad:
            raise LogImportError(
                f"{where}: [{table}] has unknown signal(s) {', '.join(bad)}; allowed {', '.join(REQUIRED + OPTIONAL)}"
            )
        for k, v in entries.items():
            if table == "signs":
                if isinstance(v, bool) or v not in (1, -1):
                    raise LogImportError(f"{where}: signs.{k} = {v!r} is invalid: allowed 1 or -1")
            elif not isinstance(v, str):
                raise LogImportError(f"{where}: {table}.{k} = {v!r} is invalid: expected a string")
    columns, units, signs = (dict(tables[k]) for k in ("columns", "units", "signs"))
    check_column_map(columns, units, signs, where)
    return ColumnMap(columns, units, {k: int(v) for k, v in signs.items()})


def check_column_map(columns: dict[str, str], units: dict[str, str], signs: dict[str, int] | None = None,
                     where: str = "import-log") -> None:
    """Every required signal mapped, no file column given to two signals, every unit allowed."""
    for sig in REQUIRED:
        if sig not in columns:
            raise MissingColumnError(f"{where}: signal {sig!r} has no column in the column map (required: {', '.join(REQUIRED)})")
    by_column: dict[str, list[str]] = {}
    for sig, col in columns.items():
        by_column.setdefault(col, []).append(sig)
    shared = {c: sigs for c, sigs in by_column.items() if len(sigs) > 1}
    if shared:
        c, sigs = next(iter(shared.items()))
        raise DuplicateColumnError(
            f"{where}: signals {' and '.join(map(repr, sigs))} are both mapped to column {c!r}: allowed one signal "
            "per column (the same values would stand for two measurements)"
        )
    for sig, unit in units.items():
        if sig not in KIND:
            raise UnitError(f"{where}: units has unknown signal {sig!r}; allowed {', '.join(REQUIRED + OPTIONAL)}")
        if unit not in UNITS[KIND[sig]]:
            raise UnitError(f"{where}: units.{sig} = {unit!r} is invalid: allowed {', '.join(UNITS[KIND[sig]])}")
    for sig, sign in (signs or {}).items():
        if sig not in KIND or sign not in (1, -1):
            raise LogImportError(f"{where}: signs.{sig} = {sign!r} is invalid: allowed 1 or -1 for a signal")


def _read_table(path: Path) -> pd.DataFrame:
    """The file as a frame; every way a file can be unreadable is a :class:`LogFileError` naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"import-log: {str(path)!r} does not exist or is not a file")
    suffix = path.suffix.lower()
    where = f"import-log: {str(path)!r}"
    if suffix == ".csv":
        with open(path, "rb") as fh:
            head = fh.read(65536)
        if not head.strip():
            raise LogFileError(f"{where} is empty: expected a CSV file with a header row and data rows")
        if b"\x00" in head:
            raise LogFileError(f"{where} is a binary file (it holds NUL bytes): expected a CSV text file")
        try:
            try:
                table = pd.read_csv(path)
                encoding = "utf-8"
            except UnicodeDecodeError:  # an 8-bit logger export ("°/s" in a header): every byte is latin-1
                encoding = "latin-1"
                table = pd.read_csv(path, encoding=encoding)
            if table.shape[1] == 1:  # a European export separates by ";" (or a tab), the decimal comma aside
                for sep in (";", "\t"):
                    if sep in str(table.columns[0]):
                        table = pd.read_csv(path, sep=sep, encoding=encoding)
                        text = [c for c in table.columns if not pd.api.types.is_numeric_dtype(table[c])]
                        if text and any(table[c].astype(str).str.fullmatch(r"-?\d+,\d*(e-?\d+)?").any() for c in text):
                            table = pd.read_csv(path, sep=sep, decimal=",", encoding=encoding)
                        return table
            return table
        except pd.errors.EmptyDataError:
            raise LogFileError(f"{where} has no columns: expected a CSV file with a header row and data rows") from None
        except (pd.errors.ParserError, ValueError) as exc:
            raise LogFileError(f"{where} cannot be parsed as CSV: {str(exc).strip()}") from None
    if suffix in (".parquet", ".pq"):
        return runlog.read_parquet_table(path, where).to_pandas()
    raise LogImportError(f"{where} has suffix {suffix!r}; allowed .csv, .parquet")


def _longest_nonfinite_run(v: np.ndarray) -> tuple[int, int]:
    """(length, start index) of the longest run of non-finite values."""
    bad = ~np.isfinite(v)
    if not bad.any():
        return 0, -1
    edges = np.diff(np.concatenate(([0], bad.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(ends - starts))
    return int(ends[k] - starts[k]), int(starts[k])


def _time_seconds(series: pd.Series, col: str, unit: str | None) -> tuple[np.ndarray, str]:
    """Time in s from a numeric column (in ``unit``) or a date-time column (Parquet timestamps, ISO 8601
    text), relative to the first sample for date-times; and how it was read."""
    text = not pd.api.types.is_numeric_dtype(series) and not pd.api.types.is_datetime64_any_dtype(series)
    if pd.api.types.is_datetime64_any_dtype(series) or (text and _looks_like_datetimes(series)):
        if unit not in (None, "s"):
            raise UnitError(
                f"import-log: units.t = {unit!r} is invalid for column {col!r}: it holds date-times, which carry "
                "their own unit; remove units.t"
            )
        stamps = pd.to_datetime(series, errors="coerce", utc=True, format="ISO8601") if text else series
        if getattr(stamps.dt, "tz", None) is not None:
            stamps = stamps.dt.tz_convert("UTC").dt.tz_localize(None)
        missing = stamps.isna().to_numpy()
        ns = stamps.to_numpy(dtype="datetime64[ns]").astype("int64").astype(float)
        ns[missing] = np.nan
        first = ns[~missing][0] if (~missing).any() else 0.0
        return (ns - first) * 1e-9, "date-time"
    values = _numeric(series, col, "t")
    return values * UNITS["time"][unit or "s"], unit or "s"


def _looks_like_datetimes(series: pd.Series) -> bool:
    """Whether a text column holds ISO 8601 date-times (its first 20 entries parse as such)."""
    sample = series.dropna().astype(str).head(20)
    if sample.empty or sample.str.fullmatch(r"\s*[-+]?[0-9.eE+-]+\s*").all():
        return False
    parsed = pd.to_datetime(sample, errors="coerce", utc=True, format="ISO8601")
    return bool(parsed.notna().all())


def _numeric(series: pd.Series, col: str, sig: str) -> np.ndarray:
    """A column as float; text or date-times in it are a :class:`NonNumericError` naming the row."""
    if pd.api.types.is_datetime64_any_dtype(series) or pd.api.types.is_timedelta64_dtype(series):
        raise NonNumericError(f"import-log: column {col!r} ({sig}) holds date-times: expected numbers")
    if pd.api.types.is_bool_dtype(series):
        raise NonNumericError(f"import-log: column {col!r} ({sig}) holds true/false values: expected numbers")
    if pd.api.types.is_numeric_dtype(series):
        return series.to_numpy(dtype=float)
    num = pd.to_numeric(series, errors="coerce")
    text = series.notna().to_numpy() & num.isna().to_numpy()
    if text.any():
        k = int(np.flatnonzero(text)[0])
        raise NonNumericError(
            f"import-log: column {col!r} ({sig}) holds text {str(series.iloc[k])!r} at row {k} ({int(text.sum())} "
            "such row(s)): expected numbers (empty, NaN or NA for a missing sample)"
        )
    return num.to_numpy(dtype=float)


def import_log(
    path: str | Path,
    columns: dict[str, str],
    units: dict[str, str] | None = None,
    *,
    signs: dict[str, int] | None = None,
    ts: float = 0.05,
    max_nan_run: int = 2,
    max_nan_fraction: float = MAX_NAN_FRACTION,
    params: VehicleParams | None = None,
    metadata: dict[str, Any] | None = None,
) -> runlog.RunLog:
    """Read a vehicle log, check it (module docstring) and return it as a :class:`RunLog` at ``ts``.

    ``params`` is the car the checks compare the log with (its mass, geometry, ``steer_max``) -- the one
    ``train`` will use: given, it is recorded in the metadata (``vehicle_params``); default the sedan, which
    train also uses for a log that records no vehicle. The metadata's ``checks`` reports what each
    plausibility check found."""
    path = Path(path)
    units = dict(units or {})
    signs = dict(signs or {})
    config.check_range("import_log", "ts", ts, 0.0, 1.0, unit="s")
    config.check_range("import_log", "max_nan_fraction", max_nan_fraction, 0.0, 1.0, low_open=False, high_open=False)
    if isinstance(max_nan_run, bool) or not isinstance(max_nan_run, int) or max_nan_run < 0:
        raise ValueError(f"import_log: max_nan_run = {max_nan_run!r} is invalid: expected an integer >= 0")
    check_column_map(columns, units, signs)
    vehicle = VehicleParams() if params is None else params
    t, time_read, values = _read_signals(path, columns, units, signs)
    _check_time(t, path)
    dt_log = _check_rate(t, path, ts, time_read, units, max_nan_run)
    _fill_gaps(values, t, columns, max_nan_run, max_nan_fraction)
    # Resample to the controller's step when the log's own rate is finer (the dr target is per step).
    dt = np.diff(t)
    resampled = abs(dt_log - ts) > 0.01 * ts or float(np.max(np.abs(dt - ts))) > 0.01 * ts
    if resampled:
        grid = t[0] + ts * np.arange(int(math.floor((t[-1] - t[0]) / ts + 1e-9)) + 1)
        values = {k: _interp(grid, t, v) for k, v in values.items()}
        t = grid
    frame = _log_frame(t, values)
    where = f"import-log: {str(path)!r}"
    declared = {s: units.get(s, next(iter(UNITS[KIND[s]]))) for s in columns if s != "t"}
    labels = {s: f"{plausibility.NAMES[s]} (column {c!r})" for s, c in columns.items()}
    # what train runs on the log it reads (lmpcc.data.dataset): the same checks, the same car
    report = plausibility.check_log(frame, vehicle, where=where, declared=declared, labels=labels, fix=_fix,
                                    flip=lambda sig: f"set signs.{sig} = {-signs.get(sig, 1)} in the column map")
    _fill_estimate(frame)
    frame = frame[runlog.column_names()]
    runlog.validate_log(frame)
    runlog.validate_values(frame, where, ts)
    meta = {
        "scenario": "",
        "controller": "vehicle log",
        "plant": "vehicle",
        "source": str(path),
        "columns": dict(columns),
        "units": units,
        "signs": signs,
        "time": time_read,
        "ts": ts,
        "resampled_from_dt": dt_log if resampled else None,
        "imported": True,
        "checks": report,
    }
    if params is not None:
        meta["vehicle_params"] = config.to_dict(params)
    meta.update(metadata or {})
    return runlog.RunLog(frame=frame, metadata=meta)


def _read_signals(
    path: Path, columns: dict[str, str], units: dict[str, str], signs: dict[str, int]
) -> tuple[np.ndarray, str, dict[str, np.ndarray]]:
    """The file's time [s], how it was read (``"date-time"`` or a unit), and each mapped signal in SI with
    the sign convention of ISO 8855 (the declared unit's factor and ``signs`` applied)."""
    table = _read_table(path)
    for sig, col in columns.items():
        if col not in table.columns:
            raise MissingColumnError(
                f"import-log: signal {sig!r} maps to column {col!r}, which {str(path)!r} does not have "
                f"(it has {', '.join(map(str, table.columns[:20]))}{' ...' if len(table.columns) > 20 else ''})"
            )
    t, time_read = _time_seconds(table[columns["t"]], columns["t"], units.get("t"))
    values: dict[str, np.ndarray] = {}
    for sig, col in columns.items():
        if sig == "t":
            continue
        unit = units.get(sig, next(iter(UNITS[KIND[sig]])))
        values[sig] = _numeric(table[col], col, sig) * UNITS[KIND[sig]][unit] * signs.get(sig, 1)
    return t, time_read, values


def _check_rate(t: np.ndarray, path: Path, ts: float, time_read: str, units: dict[str, str],
                max_nan_run: int) -> float:
    """The log's median sampling interval [s]; a gap, or a rate coarser than 1/ts, is an error."""
    dt_log = plausibility.check_sampling(
        t, where=f"import-log: {str(path)!r}", max_gap_samples=max_nan_run,
        unit="s" if time_read == "date-time" else units.get("t", "s"), fix=_fix)
    if dt_log > 1.01 * ts:
        raise plausibility.SamplingError(
            f"import-log: {str(path)!r} samples every {dt_log:g} s (median), more coarsely than ts = {ts:g} s: "
            f"resampling would make up {1 - ts / dt_log:.0%} of the rows; allowed a log at 1/ts = {1 / ts:g} Hz or "
            f"faster (or give --ts {dt_log:g})"
        )
    return dt_log


def _fill_gaps(values: dict[str, np.ndarray], t: np.ndarray, columns: dict[str, str], max_nan_run: int,
               max_nan_fraction: float) -> None:
    """Interpolate the isolated NaN/inf samples of each signal (in place); a stretch longer than
    ``max_nan_run`` or more than ``max_nan_fraction`` of a signal missing is an error."""
    for sig, v in values.items():
        n_bad, start = _longest_nonfinite_run(v)
        if n_bad > max_nan_run:
            raise NonFiniteStretchError(
                f"import-log: signal {sig!r} is NaN/inf for {n_bad} consecutive samples from t = {t[start]:.3f} s "
                f"(allowed {max_nan_run})"
            )
        n_nan = int(np.sum(~np.isfinite(v)))
        if n_nan > max_nan_fraction * len(v):
            first = int(np.flatnonzero(~np.isfinite(v))[0])
            raise SparseSignalError(
                f"import-log: signal {sig!r} (column {columns[sig]!r}) is NaN/inf in {n_nan} of {len(v)} samples "
                f"({n_nan / len(v):.0%}, the first at t = {t[first]:.3f} s): allowed {max_nan_fraction:.0%}; more "
                "would be made up by interpolation (a signal logged at a lower rate? resample it yourself)"
            )
        if n_nan:
            values[sig] = _interp(t, t, v)


def _log_frame(t: np.ndarray, values: dict[str, np.ndarray]) -> pd.DataFrame:
    """The run-log columns of an imported log: time from 0, the signals as ``meas_*`` (an absent optional
    one 0, others NaN), no controller: every other float column NaN."""
    n = len(t)
    frame = pd.DataFrame({"t": t - t[0], "step": np.arange(n, dtype=np.int64)})
    for c in runlog.LOG_COLUMNS:
        if c.name in frame.columns:
            continue
        if c.name.startswith("meas_"):
            sig = c.name[5:]
            frame[c.name] = values.get(sig, np.zeros(n) if sig in OPTIONAL else np.full(n, np.nan))
        elif c.dtype == "float64":
            frame[c.name] = np.nan
    frame["predicted"] = [np.zeros(0)] * n
    frame["predicted_nx"] = 0
    frame["status"] = "imported"
    frame["iterations"] = 0
    frame["fallback"] = False
    return frame


def _fix(sig: str, unit: str) -> str:
    return f"declare units.{sig} = \"{unit}\" in the column map"


def _check_time(t: np.ndarray, path: Path) -> None:
    if len(t) < plausibility.MIN_LOG_ROWS:
        raise plausibility.LogTooShortError(
            f"import-log: {str(path)!r} has {len(t)} data row(s): at least {plausibility.MIN_LOG_ROWS} are needed"
        )
    if not np.all(np.isfinite(t)):
        k = int(np.argmax(~np.isfinite(t)))
        raise TimeOrderError(f"import-log: time is not finite at row {k}: every row needs a time")
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        what = "repeated" if dt[k] == 0 else "going back"
        raise TimeOrderError(
            f"import-log: time is {what} at row {k + 1} (t = {t[k]!r} then {t[k + 1]!r} s): "
            "time must increase strictly"
        )


def _interp(grid: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    ok = np.isfinite(v)
    if ok.sum() < 2:
        return np.full(len(grid), np.nan)
    return np.interp(grid, t[ok], v[ok])


def _fill_estimate(frame: pd.DataFrame) -> None:
    """``est_*``: the causal filter's v_x, v_y, r (what a controller would have had), the pose as logged."""
    from lmpcc.estimation import filter_signals

    est = filter_signals(*(frame[c].to_numpy(dtype=float) for c in ("t", "meas_vx", "meas_vy", "meas_r", "meas_ax", "meas_ay")))
    for n in ("vx", "vy", "r"):
        frame[f"est_{n}"] = est[n]
    for n in ("X", "Y", "psi"):
        frame[f"est_{n}"] = frame[f"meas_{n}"]
