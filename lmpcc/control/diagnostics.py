"""Per-step controller diagnostics: what the MPC's model and cost said, beside the run log.

``controller.arrow`` (Arrow IPC / Feather, written by ``lmpcc simulate`` next to ``log.parquet``; not
Parquet, so that a folder of run logs given to ``lmpcc train --logs`` holds only run logs) has one row per
controller step, joined to the run log by ``step``:

- ``t`` [s], ``step`` [-];
- ``prioritisation`` [-]: lambda in [0, 1] of the collision-avoidance prioritisation; ``ttc`` [s] the time
  to collision it came from (inf: no obstacle ahead);
- ``cost_<term>`` [-] for every term of :data:`lmpcc.control.ocp.stage.COST_TERMS` (contouring, lag, velocity,
  steer_rate, fx_rate, obstacle, edge, slack, variance, v_theta, fx): the term's value summed over the
  horizon at the plan in use;
- ``learned_dfy_front``, ``learned_dfy_rear`` [N], ``learned_dr`` [rad/s] (list<float64>, N values each):
  the learned mismatch mean at each stage of the plan, as the NLP saw it (empty for the baseline);
- ``sigma2_vy`` [(m/s)^2], ``sigma2_r`` [(rad/s)^2] (list<float64>, N+1 values): the propagated variances
  of v_y and r along the plan (empty without a variance model);
- ``hook_time`` [s]: refresh of the learned parameters; ``wall_time`` [s]: the whole controller call
  (projection, parameters, solve, diagnostics); ``latency`` [s]: until the command was ready (without the
  diagnostics); ``solve_cpu_time`` [s].
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.feather as feather

from lmpcc.control.ocp.stage import COST_TERMS
from lmpcc.io import atomic_path

__all__ = ["COST_TERM_COLUMNS", "LIST_COLUMNS", "controller_row", "read_controller_log", "write_controller_log"]

_TERMS = COST_TERMS
COST_TERM_COLUMNS = tuple(f"cost_{t}" for t in _TERMS)
LIST_COLUMNS = ("learned_dfy_front", "learned_dfy_rear", "learned_dr", "sigma2_vy", "sigma2_r")
_SCALARS = ("t", "step", "prioritisation", "ttc") + COST_TERM_COLUMNS + ("hook_time", "wall_time", "latency", "solve_cpu_time")


def controller_row(result: Any, t: float, step: int) -> dict[str, Any]:
    """The diagnostics row of one controller result (a :class:`lmpcc.control.ControlResult` or anything
    with some of its fields; missing ones become NaN / empty)."""
    terms = getattr(result, "cost_terms", {}) or {}
    row: dict[str, Any] = {
        "t": float(t),
        "step": int(step),
        "prioritisation": float(getattr(result, "prioritisation", math.nan)),
        "ttc": float(getattr(result, "ttc", math.nan)),
    }
    for name, col in zip(_TERMS, COST_TERM_COLUMNS):
        row[col] = float(terms.get(name, math.nan))
    mean = np.asarray(getattr(result, "learned_mean", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    row["learned_dfy_front"], row["learned_dfy_rear"], row["learned_dr"] = (mean[:, i].tolist() for i in range(3))
    sig = np.asarray(getattr(result, "sigma", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    row["sigma2_vy"], row["sigma2_r"] = sig[:, 0].tolist(), sig[:, 2].tolist()
    for name in ("hook_time", "wall_time", "latency", "solve_cpu_time"):
        row[name] = float(getattr(result, name, math.nan))
    return row


def _schema() -> pa.Schema:
    fields = [pa.field(n, pa.int64() if n == "step" else pa.float64()) for n in _SCALARS]
    fields += [pa.field(n, pa.list_(pa.float64())) for n in LIST_COLUMNS]
    return pa.schema(fields)


def write_controller_log(path: str | Path, rows: list[dict[str, Any]]) -> Path:
    """Write the rows (:func:`controller_row`) to ``path`` (Arrow IPC) atomically."""
    schema = _schema()
    table = pa.Table.from_pylist([{n: r.get(n) for n in schema.names} for r in rows], schema=schema)
    path = Path(path)
    with atomic_path(path) as tmp:
        feather.write_feather(table, str(tmp))
    return path


def read_controller_log(path: str | Path) -> pd.DataFrame:
    """Read a file written by :func:`write_controller_log` (list columns as numpy arrays)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"controller log {str(path)!r} does not exist")
    frame = feather.read_table(str(path)).to_pandas()
    for name in LIST_COLUMNS:
        frame[name] = [np.asarray(v, dtype=float) for v in frame[name]]
    return frame
