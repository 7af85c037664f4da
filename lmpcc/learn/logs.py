"""Run logs as training and test data: which files, which car, which rows.

``--logs`` arguments name files or folders (searched for ``*.parquet``); the nominal vehicle is the one the
logs record (``vehicle_params`` in their metadata; logs of different cars are refused: one model is the
mismatch of one nominal model), and ``split="paper"`` keeps the paper's training or test runs by the logs'
scenario and speed metadata.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from lmpcc import config
from lmpcc.data.dataset import PAPER_TEST_RUNS, PAPER_TRAIN_RUNS, MismatchDataset
from lmpcc.data.features import FeatureSpec
from lmpcc.data.targets import TargetOptions
from lmpcc.vehicle.params import VehicleParams

__all__ = ["SPLITS", "collect_logs", "load_dataset", "logs_vehicle", "split_part", "vehicle_for_logs"]

SPLITS = ("all", "paper")
"""``all``: every log; ``paper``: the paper's runs (train: DLC 55/80 + DLC-CA 55 km/h, test: DLC 60 + DLC-CA 60)."""


def collect_logs(paths: Sequence[str | Path]) -> list[Path]:
    """Log files from ``--logs`` arguments: files as given, directories searched for ``*.parquet``, in the
    order of their paths whatever the order of the arguments. Each must be a regular file: a FIFO or a link
    to a device is named as what it is (reading one would block or never end).

    Why sorted: the data set's rows follow the logs' order, and so do a model's dictionary rows. The fit is
    not invariant to that order in floating point, so the same files must give the same rows in the same
    order (docs/results.md, "Round 5", has the measured difference)."""
    from lmpcc.io import file_kind

    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.parquet") if not q.name.startswith("."))
            if not found:
                raise ValueError(f"--logs: directory {str(p)!r} holds no .parquet log")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"--logs: {str(p)!r} does not exist")
    for p in out:
        kind = file_kind(p)
        if kind != "file":
            raise ValueError(f"--logs: {str(p)!r} is not a regular file: it is {kind}")
    if not out:
        raise ValueError("--logs: give at least one run log")
    from lmpcc.data.dataset import unique_log_paths

    # a log given twice would weigh double in the fit
    out, repeats = unique_log_paths(sorted(out, key=lambda q: str(q.resolve())))
    for again, first in repeats:
        what = "given twice" if str(again) == str(first) else f"the file {str(first)!r} again"
        print(f"lmpcc: --logs: {str(again)!r} is {what}; used once", file=sys.stderr)
    return out


def logs_vehicle(paths: Sequence[Path]) -> VehicleParams | None:
    """The nominal vehicle the logs record (``vehicle_params`` in their metadata; None when none does).
    Logs that record different vehicles are refused: one model is the mismatch of one nominal model."""
    from lmpcc.data.log import read_log_metadata

    found: dict[str, VehicleParams] = {}
    for path in paths:
        data = read_log_metadata(path).get("vehicle_params")
        if data is not None:
            found[str(path)] = config.from_dict(VehicleParams, data, _where=f"{path}: vehicle_params")
    if not found:
        return None
    first_path, first = next(iter(found.items()))
    for path, params in found.items():
        if params != first:
            raise ValueError(
                f"--logs: {path!r} records another vehicle than {first_path!r} (mass {params.mass:g} vs "
                f"{first.mass:g} kg, ...): train one model per car"
            )
    return first


def vehicle_for_logs(value: str | VehicleParams | None, paths: Sequence[Path] = ()) -> VehicleParams:
    """``--vehicle`` (a name, a file or :class:`VehicleParams`) checked against the vehicle the logs record;
    without it the logs' vehicle, else the sedan."""
    from lmpcc.sim.vehicles import resolve_vehicle

    recorded = logs_vehicle(paths) if paths else None
    if value is None:
        return recorded if recorded is not None else VehicleParams()
    params = resolve_vehicle(value, "--vehicle")
    if recorded is not None and params != recorded:
        raise ValueError(
            f"--vehicle = {value!r} is invalid for these logs: they record another nominal vehicle (mass "
            f"{recorded.mass:g} kg, l_f {recorded.l_f:g} m; --vehicle has {params.mass:g} kg, {params.l_f:g} m); "
            "omit --vehicle to use theirs"
        )
    return params


def load_dataset(paths: Sequence[Path], params: VehicleParams, spec: FeatureSpec, options: TargetOptions, *,
                 signals: str = "measured", split: str = "all", part: str = "train") -> MismatchDataset:
    """The data set of the logs ``paths`` (:func:`collect_logs`); ``split="paper"`` keeps the paper's ``part``
    (``train`` or ``test``) runs; ``signals``: ``measured`` (the meas_* columns, what the controller sees) or
    ``true`` (the simulated plant's true_* columns)."""
    return split_part(MismatchDataset.from_logs(list(paths), params, spec, options, signals=signals), split, part)


def split_part(ds: MismatchDataset, split: str, part: str = "train") -> MismatchDataset:
    """``ds`` itself for ``split="all"``; the paper's ``part`` (``train`` or ``test``) runs for ``"paper"``."""
    if split == "paper":
        return ds.select_runs(PAPER_TRAIN_RUNS if part == "train" else PAPER_TEST_RUNS)
    return ds
