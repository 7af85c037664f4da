"""Logs -> trained model folder in one call: what ``lmpcc train`` does, without the command line.

::

    from lmpcc.learn import TrainSpec, train_from_logs

    model = train_from_logs(["data/paper"], TrainSpec(model="stp"), split="paper", out="models/stp")
    model.predict(model.train_set.features[:5])

With ``out`` the model folder (:mod:`lmpcc.learn.model_folder`) and its ``summary.json`` are built beside
``out`` and replace it together, so an interrupt, an error or a full disk leave the old folder as it was;
``out`` must be new, empty or a model folder an earlier ``train`` wrote (a file merely called
``model.json`` does not make one; :class:`lmpcc.output_folder.OutputFolder`). It is checked and locked before
any data are read.

``summary.json`` keys: ``command`` (``train``), ``model``, ``likelihood``, ``kernel``, ``features``, ``n_dict``,
``dictionary``, ``logs``, ``split``, ``signals``, ``dataset`` (:meth:`MismatchDataset.summary`),
``channels.<name>`` (the channel's fit record, :mod:`lmpcc.learn.training`), ``failed_channels``, ``wall_time``
[s] and ``files`` (what it wrote).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.features import DEFAULT_FEATURES, FeatureSpec
from lmpcc.data.targets import TargetOptions
from lmpcc.io import write_json
from lmpcc.learn.logs import collect_logs, load_dataset, vehicle_for_logs
from lmpcc.learn.mismatch_model import MismatchModel
from lmpcc.learn.spec import TrainSpec
from lmpcc.learn.training import train
from lmpcc.vehicle.params import VehicleParams

__all__ = ["train_from_logs", "training_summary"]


def train_from_logs(
    logs: Sequence[str | Path],
    spec: TrainSpec | None = None,
    *,
    split: str = "all",
    signals: str = "measured",
    vehicle: str | Path | VehicleParams | None = None,
    features: Sequence[str] = DEFAULT_FEATURES,
    target_options: TargetOptions | None = None,
    out: str | Path | None = None,
    progress: bool = False,
    log: Any = print,
) -> MismatchModel:
    """Train ``spec`` (default :class:`TrainSpec`'s paper STP) on the run logs ``logs`` (files or folders of
    ``*.parquet``) and, with ``out``, write the model folder and summary.json there (module docstring).

    ``split="paper"`` trains on the paper's training runs only; ``signals="true"`` on the simulated plant's
    noise-free channels; ``vehicle`` (a name, a vehicle file or :class:`VehicleParams`) must be the car the
    logs record (default: theirs); ``features`` are the names of the feature vector z; ``target_options``
    how the targets are computed. ``log`` receives the data set's line and one line per fitted channel."""
    wall0 = time.perf_counter()
    spec = TrainSpec() if spec is None else spec
    fspec = FeatureSpec(tuple(features))
    from lmpcc.models.kernel_expr import parse as parse_kernel

    try:  # the kernel's feature names against the chosen features, before any data are read
        parse_kernel(spec.kernel, fspec.names)
    except ValueError as err:
        raise ValueError(f"train_from_logs: kernel = {spec.kernel!r} does not fit the features: {err}") from None
    options = TargetOptions() if target_options is None else target_options
    paths = collect_logs(logs)
    params = vehicle_for_logs(vehicle, paths)
    if out is None:
        return _fit(paths, spec, params, fspec, options, split, signals, progress, log)[0]
    from lmpcc.output_folder import OutputFolder

    with OutputFolder(out, "train") as folder:
        model, ds = _fit(paths, spec, params, fspec, options, split, signals, progress, log)
        summary = training_summary(model, ds, paths, split=split, signals=signals,
                                   wall_time=time.perf_counter() - wall0)
        with folder.replace() as tmp:
            model._write(tmp)
            write_json(tmp / "summary.json", summary)
    return model


def _fit(paths: list[Path], spec: TrainSpec, params: VehicleParams, fspec: FeatureSpec, options: TargetOptions,
         split: str, signals: str, progress: bool, log: Any) -> tuple[MismatchModel, MismatchDataset]:
    ds = load_dataset(paths, params, fspec, options, signals=signals, split=split, part="train")
    log(f"lmpcc train: {spec.model} ({spec.kernel}, likelihood {spec.likelihood}) on {len(ds)} rows of "
        f"{len(set(ds.run.tolist()))} run(s) from {len(paths)} log file(s); dropped {ds.dropped}")
    from lmpcc.learn.calibration import sensor_noise_of

    sensor = sensor_noise_of(paths, params, options, ds, signals=signals, seed=spec.seed)
    return train(ds, spec, params, options, log=log, progress=progress, sensor_noise=sensor), ds


def training_summary(model: MismatchModel, dataset: MismatchDataset, paths: Sequence[Path], *, split: str,
                     signals: str, wall_time: float) -> dict[str, Any]:
    """``summary.json`` of a model folder (module docstring)."""
    spec = model.spec
    return {
        "command": "train",
        "model": spec.model,
        "likelihood": spec.likelihood,
        "kernel": spec.kernel,
        "features": list(model.feature_spec.names),
        "n_dict": spec.n_dict,
        "dictionary": spec.dictionary,
        "logs": [str(p) for p in paths],
        "split": split,
        "signals": signals,
        "dataset": dataset.summary(),
        "channels": model.records,
        "wall_time": wall_time,
        "files": {"model": "model.pt", "model_json": "model.json", "train_set": "train.parquet",
                  **{f"{c}_posterior": f"{c}.posterior.json" for c in model.channels}, "summary": "summary.json"},
        "failed_channels": [name for name, rec in model.records.items() if rec.get("failed")],
    }
