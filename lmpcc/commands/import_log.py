"""``lmpcc import-log``: a vehicle's own log (CSV / Parquet + a column map) as a run log for train / evaluate.

Example::

    lmpcc import-log drive.csv --columns map.toml --scenario dlc-ca --speed 60 --out data/own/ca60

The minimal column set, the units accepted and the checks are in :mod:`lmpcc.data.importer` (the physical
plausibility checks, shared with ``train``, in :mod:`lmpcc.data.plausibility`). ``--out`` and the column map
are checked before the log is read, and the log is checked whole before anything is written. ``--vehicle``
names the car the checks compare the log with (its mass, geometry, ``steer_max``); it is recorded in the
log, so ``train`` uses the same car. Output in ``--out``: ``log.parquet`` (the :mod:`lmpcc.data.log`
schema; plant-truth and controller columns NaN, ``est_*`` from the causal estimator) and ``summary.json``
with ``command``, ``source``, ``columns``, ``units``, ``signs``, ``vehicle`` (null: the sedan, as train
assumes), ``n_rows``, ``duration`` [s], ``ts`` [s], ``resampled_from_dt`` [s] (null when the log was
already at ``ts``), ``scenario``, ``speed_kmh``, ``checks`` (what each plausibility check found), ``files``. The folder is replaced as a whole and must
be new, empty or an earlier ``import-log``'s (:class:`lmpcc.output_folder.OutputFolder`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from lmpcc.data.importer import import_log, load_column_map
from lmpcc.data.log import write_log, write_summary
from lmpcc.path_checks import check_input_file

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "import-log",
        help="import a vehicle's own log (CSV/Parquet + column map) as a run log for train / evaluate-models",
        description=__doc__.split("\n\n")[0] + " Minimal columns and units: lmpcc.data.importer.",
    )
    p.add_argument("file", type=Path, help="the vehicle log (.csv or .parquet)")
    p.add_argument("--columns", type=Path, required=True, metavar="MAP",
                   help="column map (TOML/YAML/JSON): [columns] signal = file column, [units] signal = unit, "
                        "[signs] signal = -1 where the logger's axis is reversed")
    p.add_argument("--scenario", default="", help="manoeuvre name recorded in the metadata (e.g. dlc-ca, for --split paper)")
    p.add_argument("--speed", type=float, default=None, help="entry speed [km/h] recorded in the metadata")
    p.add_argument("--ts", type=float, default=0.05, help="controller sampling time to resample to [s] (default 0.05)")
    p.add_argument("--max-nan-run", type=int, default=2,
                   help="longest run of NaN samples (and of samples missing from the time column) filled in by "
                        "interpolation (default 2)")
    p.add_argument("--max-nan-fraction", type=float, default=0.05,
                   help="largest share of a signal's samples that may be missing (default 0.05)")
    p.add_argument("--vehicle", metavar="NAME|FILE", default=None,
                   help="the logged car (sedan, ford_escort, bmw320i, vw_vanagon or a vehicle file) for the checks "
                        "and recorded in the log for train (default: the sedan, as train assumes)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lmpcc.output_folder import OutputFolder
    from lmpcc.sim.vehicles import resolve_vehicle

    # everything that can be checked without reading the log, first
    if args.max_nan_run < 0:
        raise ValueError(f"--max-nan-run = {args.max_nan_run!r} is invalid: must be >= 0")
    if not 0.0 <= args.max_nan_fraction <= 1.0:
        raise ValueError(f"--max-nan-fraction = {args.max_nan_fraction!r} is invalid: allowed [0, 1]")
    from lmpcc.io import file_kind

    with OutputFolder(args.out, "import-log") as folder:  # --out first: a folder we may not write stops all
        for option, path in (("file", args.file), ("--columns", args.columns)):
            kind = file_kind(path)
            if kind not in ("file", "missing"):  # a FIFO would block the read for good
                raise ValueError(f"{option} = {str(path)!r} is invalid: not a regular file (it is {kind})")
        check_input_file(args.file, "import-log FILE")
        cmap = load_column_map(args.columns)
        params = resolve_vehicle(args.vehicle, "--vehicle")
        return _run(args, folder, cmap, params)


def _run(args: argparse.Namespace, folder: Any, cmap: Any, params: Any) -> int:
    meta = {"scenario": args.scenario, "speed_kmh": args.speed}
    log = import_log(args.file, cmap.columns, cmap.units, signs=cmap.signs, ts=args.ts, max_nan_run=args.max_nan_run,
                     max_nan_fraction=args.max_nan_fraction, params=params, metadata=meta)
    columns, units = cmap.columns, cmap.units
    t = log.frame["t"].to_numpy()
    summary = {
        "command": "import-log",
        "source": str(args.file),
        "columns": columns,
        "units": units,
        "signs": cmap.signs,
        "vehicle": args.vehicle,
        "n_rows": len(log.frame),
        "duration": float(t[-1] - t[0]) if len(t) else 0.0,
        "ts": args.ts,
        "resampled_from_dt": log.metadata.get("resampled_from_dt"),
        "scenario": args.scenario,
        "speed_kmh": args.speed,
        "checks": log.metadata.get("checks", {}),
        "files": ["log.parquet", "summary.json"],
    }
    with folder.replace() as tmp:  # the old import's files are replaced together, or not at all
        write_log(tmp / "log.parquet", log.frame, log.metadata)
        write_summary(tmp / "summary.json", summary)
    src_dt = summary["resampled_from_dt"]
    note = "" if src_dt is None else f", resampled from {src_dt:.4g} s"
    print(f"lmpcc import-log: {len(log.frame)} rows ({summary['duration']:.2f} s at {args.ts:g} s{note}) "
          f"-> {args.out / 'log.parquet'}")
    return 0
