"""Import a vehicle's own log (CSV or Parquet) as an lmpcc run log that ``train`` and ``evaluate-models`` take.

Only the signals a test vehicle records are needed -- no controller columns. The minimal column set
(:data:`REQUIRED`; SI names of :mod:`lmpcc.data.log`'s ``meas_*`` channels):

| signal | meaning | units accepted |
|---|---|---|
| ``t`` | time | s, ms |
| ``vx`` | longitudinal velocity (wheel speed or INS) | m/s, km/h |
| ``vy`` | lateral velocity of a GNSS-aided INS | m/s, km/h |
| ``r`` | yaw rate (gyro) | rad/s, deg/s |
| ``ax``, ``ay`` | body accelerations | m/s^2, g |
| ``delta`` | road-wheel steering angle | rad, deg |
| ``fx_front``, ``fx_rear`` | axle longitudinal forces | N, kN |
| ``fy_front``, ``fy_rear`` | axle lateral forces (force-sensing bearings) | N, kN |

Optional: ``X``, ``Y`` [m], ``psi`` [rad, deg] (the INS pose; neither targets nor features use it, so it is
0 when absent).

The column map (TOML / YAML / JSON) names the file's column for each signal and, where it is not SI, its
unit::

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

Checks, each a :class:`LogImportError` subclass naming the signal and what is wrong: a signal without a
column, or a column missing from the file (:class:`MissingColumnError`); a unit that is not allowed
(:class:`UnitError`); a v_x that looks like km/h given as m/s (|v_x| above 70 m/s, :class:`UnitError`);
time that is not strictly increasing -- repeated or going back (:class:`TimeOrderError`); a stretch of more
than ``max_nan_run`` consecutive non-finite samples in a required signal (:class:`NonFiniteStretchError`).

The log is resampled to the controller's sampling time ``ts`` (linear interpolation) when its own rate
differs, because the yaw-rate target is a one-step error of that step length. The state estimate the
controller would have had (``est_*``) is filled in by the causal filter of :mod:`lmpcc.estimation`; the
plant-truth (``true_*``) and controller columns are NaN.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from lmpcc import config
from lmpcc.data import log as runlog

__all__ = [
    "OPTIONAL",
    "REQUIRED",
    "UNITS",
    "LogImportError",
    "MissingColumnError",
    "NonFiniteStretchError",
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

_KIND = {
    "t": "time", "vx": "speed", "vy": "speed", "r": "rate", "ax": "accel", "ay": "accel", "delta": "angle",
    "psi": "angle", "fx_front": "force", "fx_rear": "force", "fy_front": "force", "fy_rear": "force",
    "X": "length", "Y": "length",
}
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3},
    "speed": {"m/s": 1.0, "km/h": 1.0 / 3.6},
    "rate": {"rad/s": 1.0, "deg/s": math.pi / 180.0},
    "accel": {"m/s^2": 1.0, "g": 9.80665},
    "angle": {"rad": 1.0, "deg": math.pi / 180.0},
    "force": {"N": 1.0, "kN": 1e3},
    "length": {"m": 1.0},
}
"""Allowed units per kind of signal, with their factor to SI."""

MAX_SPEED = 70.0
"""|v_x| above this [m/s] (252 km/h) in a column declared m/s is taken for km/h."""


class LogImportError(ValueError):
    """A vehicle log or its column map is not usable (the message names the signal)."""


class MissingColumnError(LogImportError):
    """A required signal has no column in the map, or the mapped column is not in the file."""


class UnitError(LogImportError):
    """A unit that is not allowed, or values that do not fit the declared unit."""


class TimeOrderError(LogImportError):
    """Time is repeated or goes back."""


class NonFiniteStretchError(LogImportError):
    """A required signal is NaN / inf for longer than allowed."""


def load_column_map(path: str | Path) -> tuple[dict[str, str], dict[str, str]]:
    """``(columns, units)`` of a column-map file (module docstring); unknown signals are refused."""
    data = config.load_mapping(path)
    if not isinstance(data, dict) or "columns" not in data:
        raise LogImportError(f"column map {str(path)!r}: expected a [columns] table (signal = file column)")
    unknown = sorted(set(data) - {"columns", "units"})
    if unknown:
        raise LogImportError(f"column map {str(path)!r}: unknown table(s) {', '.join(unknown)}; allowed columns, units")
    columns, units = dict(data["columns"]), dict(data.get("units", {}))
    known = set(REQUIRED) | set(OPTIONAL)
    for table, entries in (("columns", columns), ("units", units)):
        bad = sorted(set(entries) - known)
        if bad:
            raise LogImportError(
                f"column map {str(path)!r}: [{table}] has unknown signal(s) {', '.join(bad)}; "
                f"allowed {', '.join(REQUIRED + OPTIONAL)}"
            )
        for k, v in entries.items():
            if not isinstance(v, str):
                raise LogImportError(f"column map {str(path)!r}: {table}.{k} = {v!r} is invalid: expected a string")
    return columns, units


def _read_table(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise FileNotFoundError(f"import-log: {str(path)!r} does not exist or is not a file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return pd.read_csv(path)
    if suffix in (".parquet", ".pq"):
        return pd.read_parquet(path)
    raise LogImportError(f"import-log: {str(path)!r} has suffix {suffix!r}; allowed .csv, .parquet")


def _longest_nonfinite_run(v: np.ndarray) -> tuple[int, int]:
    """(length, start index) of the longest run of non-finite values."""
    bad = ~np.isfinite(v)
    best, start, run, run_start = 0, -1, 0, 0
    for i, b in enumerate(bad):
        if b:
            if run == 0:
                run_start = i
            run += 1
            if run > best:
                best, start = run, run_start
        else:
            run = 0
    return best, start


def import_log(
    path: str | Path,
    columns: dict[str, str],
    units: dict[str, str] | None = None,
    *,
    ts: float = 0.05,
    max_nan_run: int = 2,
    metadata: dict[str, Any] | None = None,
) -> runlog.RunLog:
    """Read a vehicle log, check it (module docstring) and return it as a :class:`RunLog` at ``ts``."""
    path = Path(path)
    units = dict(units or {})
    config.check_range("import_log", "ts", ts, 0.0, 1.0, unit="s")
    table = _read_table(path)
    for sig in REQUIRED:
        if sig not in columns:
            raise MissingColumnError(f"import-log: signal {sig!r} has no column in the column map (required: {', '.join(REQUIRED)})")
    values: dict[str, np.ndarray] = {}
    for sig, col in columns.items():
        if col not in table.columns:
            raise MissingColumnError(
                f"import-log: signal {sig!r} maps to column {col!r}, which {str(path)!r} does not have "
                f"(it has {', '.join(map(str, table.columns[:20]))}{' ...' if len(table.columns) > 20 else ''})"
            )
        kind = _KIND[sig]
        unit = units.get(sig, next(iter(UNITS[kind])))
        if unit not in UNITS[kind]:
            raise UnitError(f"import-log: units.{sig} = {unit!r} is invalid: allowed {', '.join(UNITS[kind])}")
        try:
            raw = pd.to_numeric(table[col], errors="coerce").to_numpy(dtype=float)
        except (TypeError, ValueError):
            raise LogImportError(f"import-log: column {col!r} ({sig}) is not numeric") from None
        values[sig] = raw * UNITS[kind][unit]
    t = values["t"]
    if len(t) < 3:
        raise LogImportError(f"import-log: {str(path)!r} has {len(t)} rows; at least 3 are needed")
    if not np.all(np.isfinite(t)):
        k = int(np.argmax(~np.isfinite(t)))
        raise NonFiniteStretchError(f"import-log: time is not finite at row {k}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        what = "repeated" if dt[k] == 0 else "going back"
        raise TimeOrderError(
            f"import-log: time is {what} at row {k + 1} (t = {t[k]!r} then {t[k + 1]!r} s): "
            "time must increase strictly"
        )
    for sig in REQUIRED[1:]:
        n_bad, start = _longest_nonfinite_run(values[sig])
        if n_bad > max_nan_run:
            raise NonFiniteStretchError(
                f"import-log: signal {sig!r} is NaN/inf for {n_bad} consecutive samples from t = {t[start]:.3f} s "
                f"(allowed {max_nan_run})"
            )
    vmax = float(np.nanmax(np.abs(values["vx"])))
    if units.get("vx", "m/s") == "m/s" and vmax > MAX_SPEED:
        raise UnitError(
            f"import-log: vx reaches {vmax:.1f} m/s ({3.6 * vmax:.0f} km/h), which looks like km/h given as m/s: "
            "set units.vx = \"km/h\" in the column map"
        )
    # Resample to the controller's step when the log's own rate differs (the dr target is per step).
    median_dt = float(np.median(dt))
    resampled = abs(median_dt - ts) > 0.01 * ts or float(np.max(np.abs(dt - ts))) > 0.01 * ts
    if resampled:
        grid = t[0] + ts * np.arange(int(math.floor((t[-1] - t[0]) / ts + 1e-9)) + 1)
        values = {k: (grid if k == "t" else _interp(grid, t, v)) for k, v in values.items()}
        t = grid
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
    _fill_estimate(frame)
    frame = frame[runlog.column_names()]
    runlog.validate_log(frame)
    meta = {
        "scenario": "",
        "controller": "vehicle log",
        "plant": "vehicle",
        "source": str(path),
        "columns": dict(columns),
        "units": units,
        "ts": ts,
        "resampled_from_dt": median_dt if resampled else None,
        "imported": True,
    }
    meta.update(metadata or {})
    return runlog.RunLog(frame=frame, metadata=meta)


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
