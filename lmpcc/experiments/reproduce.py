"""``lmpcc reproduce``: the paper's study in one command, as a graph of cached stages.

Example::

    lmpcc reproduce --quick --out results/quick                       # < 10 min on 2 cores
    lmpcc reproduce --seeds 0,1,2 --out results/full                    # the full study (IPOPT)
    lmpcc reproduce --plant commonroad --out results/commonroad      # trained on the commonroad plant
    lmpcc reproduce --vehicle bmw320i --out results/hf-bmw            # the high-fidelity plant as the BMW
    lmpcc reproduce --plant commonroad --models results/hf-bmw --out results/transfer

Stages (:mod:`lmpcc.experiments.stages`; each keyed by a hash of its settings and its inputs' keys, reused
when still valid, redone with ``--redo NAME``):

1. ``collect``: the paper's training (DLC 55 / 80, DLC-CA 55 km/h) and test (DLC 60, DLC-CA 60 km/h) runs
   with the baseline MPCC (:func:`lmpcc.experiments.collect.collect`); with ``--models`` only the test runs;
2. ``train-gp``, ``train-stp``: the exact GP (L-MPCC+GP) and the paper's STP on the training runs
   (:func:`lmpcc.experiments.train.train`); with ``--models FROM`` instead ``import-gp``, ``import-stp``: the
   model folders of another study (or of a folder holding ``gp/`` and ``stp/``) copied in, keyed by content;
3. ``evaluate-gp``, ``evaluate-stp``: on the test runs, against the true mismatch at the state estimate
   (:func:`lmpcc.experiments.evaluate_models.evaluate`), with the predictions for ``mismatch.png``;
4. ``sweep-<controller>``: the bisected speed sweep on both courses over the seeds
   (:func:`lmpcc.experiments.sweep.run_sweep`) for each controller and the ``oracle`` bound;
5. ``closed-loop``: every controller on DLC-CA at the paper's 65 km/h and at the *critical speed* (the lowest
   speed at which the baseline fails at every seed: the highest first-failing speed of its DLC-CA sweeps,
   pass/fail taken as monotone in speed as the bisection does), seed = the first seed;
6. the outputs below, rebuilt from the stage results every time (seconds).

The controllers are data (:data:`CONTROLLERS`, :func:`controller_fields`): ``mpcc``, ``lmpcc-gp`` and
``lmpcc-stp``, the last two ``SimulationSpec(controller="lmpcc", model=<trained folder>)``. A build whose
``SimulationSpec`` has no ``model`` field (no L-MPCC) runs the study with the baseline and the oracle and
marks the L-MPCC rows "not available in this build" (:func:`lmpcc_available`). Closed-loop and sweep runs
live under ``<out>/runs/`` (one folder per run, keyed by its spec hash), so an interrupted stage resumes at
the run where it stopped; SIGINT / SIGTERM stop the study after the run(s) in flight (exit 130 / 143) and
a rerun of the same command continues.

Outputs in ``--out``: ``fig1.png`` (the paper's Fig. 1 at the critical speed), ``mismatch.png``,
``limits.png``, ``results.md``, ``results.csv`` (:mod:`lmpcc.experiments.report`), ``report.md`` (the
paper's claims 1-6 against our numbers) and ``summary.json`` with the keys:

- ``command``, ``complete`` (false when stopped by a signal; then only ``interrupted``, ``reason``, ``stages``
  and ``wall_time``),
  ``interrupted`` (signal name or null), ``quick``, ``settings`` (:class:`StudySettings`, SI except the
  ``*_kmh`` speeds), ``plant``, ``vehicle`` (the car's name, ``custom`` or null: the plant's own),
  ``models_from`` (null or the folder), ``lmpcc_available`` (bool),
  ``controllers`` (labels), ``bound`` (``oracle``), ``wall_time`` [s];
- ``stages``: per stage ``key`` (hex), ``state`` (``cached`` / ``done``), ``folder`` (relative),
  ``wall_time`` [s];
- ``models``: per model (``gp``, ``stp``) ``folder`` (relative to ``--out``), ``failed`` (training raised),
  ``error``; ``evaluation``: per model the per-channel metrics of ``evaluate-models`` (``rms_nominal_true``,
  ``rmse_true``, ``reduction_true_pct``, ``rms_nominal``, ``rmse``, ``rmse_reduction_pct``, ``mpld``,
  ``coverage_2sigma``, ... in N, N, rad/s);
- ``critical_speed_kmh`` (null when the baseline passed every tested speed at some seed),
  ``headline_speed_kmh`` (65); ``claims_case`` (``critical``, or ``paper`` without a critical speed);
- ``closed_loop``: rows per (controller, ``case`` ``paper`` / ``critical``) -- the columns of
  ``results.csv`` (:data:`lmpcc.experiments.report.RESULT_COLUMNS`);
- ``limits``: per controller and course ``limit_kmh_by_seed``, ``limit_kmh_min`` / ``_median`` / ``_max``
  (null: not available, or the lowest tested speed failed), ``lowest_tested_kmh``, ``available`` and
  ``gap_closed_pct`` (the share of the baseline-to-oracle gap of the median limits the controller closes,
  100 (L - B) / (O - B); null for the baseline, the oracle, or without both medians);
- ``claims``: per claim ``number``, ``claim``, ``paper``, ``ours``, ``verdict`` (``holds`` / ``partly holds``
  / ``does not hold`` / ``not tested``), ``reason``; ``setup_differences`` (list of text);
- ``files``: the output file names.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lmpcc.config import check_range
from lmpcc.experiments.simulate import PLANTS, SOLVER_CHOICES, SimulationSpec
from lmpcc.experiments.stages import StageGraph, StageIncomplete, StageResult

__all__ = [
    "BOUND",
    "CONTROLLERS",
    "FULL",
    "MODEL_OF",
    "QUICK",
    "StudySettings",
    "controller_fields",
    "critical_speed",
    "lmpcc_available",
    "register",
    "reproduce",
    "run",
    "sim_spec",
]

CONTROLLERS: tuple[str, ...] = ("mpcc", "lmpcc-gp", "lmpcc-stp")
"""The study's controllers (labels), in the order of every table and figure."""
BOUND = "oracle"
"""The MPCC that predicts with the plant's own physics: the bound in ``limits.png``."""
MODEL_OF: dict[str, str] = {"lmpcc-gp": "gp", "lmpcc-stp": "stp"}
"""The trained model (``lmpcc train --model``) behind each L-MPCC label."""
MODELS: tuple[str, ...] = ("gp", "stp")
SCENARIOS: tuple[str, ...] = ("dlc", "dlc-ca")
HEADLINE_SCENARIO = "dlc-ca"


def lmpcc_available() -> bool:
    """Whether this build's ``simulate`` can run the L-MPCC (``SimulationSpec`` has a ``model`` field)."""
    from lmpcc.experiments import simulate

    return "model" in {f.name for f in dataclasses.fields(SimulationSpec)} and "lmpcc" in simulate.CONTROLLERS


def controller_fields(label: str, models: Mapping[str, Path | str] | None = None) -> dict[str, Any]:
    """The :class:`SimulationSpec` fields of a controller label: ``mpcc`` / ``oracle`` as they are, an L-MPCC
    label the ``lmpcc`` controller with its trained model folder."""
    if label in ("mpcc", "oracle"):
        return {"controller": label}
    if label in MODEL_OF:
        if not lmpcc_available():
            raise ValueError(f"controller {label!r} is not available in this build (SimulationSpec has no 'model')")
        kind = MODEL_OF[label]
        if not models or kind not in models or models[kind] is None:
            raise ValueError(f"controller {label!r} needs the trained {kind!r} model, which is missing")
        return {"controller": "lmpcc", "model": str(Path(models[kind]).resolve())}
    raise ValueError(f"controller = {label!r} is invalid: allowed {', '.join(map(repr, CONTROLLERS + (BOUND,)))}")


@dataclass(frozen=True)
class StudySettings:
    """The study's settings (speeds in km/h as named, the rest SI).

    Attributes:
        plant: ``highfidelity`` or ``commonroad``.
        seeds: sensor-noise seeds of the sweeps (the closed-loop runs use the first).
        solver: MPCC solver of the sweeps and closed-loop runs (``ipopt`` | ``rti`` | ...).
        collect_solver: solver of the baseline MPCC that collects the training and test logs.
        headline_kmh: the paper's headline speed on DLC-CA (65 km/h).
        sweep_speeds_kmh: the sweeps' speed grid; refined by bisection to ``resolution_kmh``.
        resolution_kmh: bisection resolution [km/h].
        n_dict: dictionary points per channel of GP and STP.
        max_iter: optimiser iterations of the hyperparameter fits.
        detection_range: DLC-CA obstacle detection range [m] (None: the scenario's 15 m).
        estimator: the controllers' state (``kf`` | ``ideal`` | ``raw``).
        stp_min_deg_free: lower bound of the STP's Student-t nu (>= 2; :class:`TrainSpec.min_deg_free`).
        stp_init: starts of the STP's hyperparameter fit (:attr:`TrainSpec.init`). Default ``"both"``, as
            ``lmpcc train``: the GP's optimum and the fixed values, the higher log posterior kept
            (docs/fitting.md; docs/results.md has the four-seed measurement behind it).
        vehicle: the car (:attr:`lmpcc.experiments.simulate.SimulationSpec.vehicle`): None (the plant's own),
            a name of :data:`lmpcc.sim.vehicles.VEHICLES` or :class:`VehicleParams`. ``bmw320i`` on the
            high-fidelity plant trains models that fit the commonroad plant's controller (the transfer study).
        t_max: simulated-time limit of every run [s] (:attr:`SimulationSpec.t_max`); None: each run drives the
            whole course. A few seconds make a smoke test of the pipeline (every stage and output in about a
            minute) whose numbers mean nothing: the runs end in ``timeout`` on the run-up.
    """

    plant: str = "highfidelity"
    seeds: tuple[int, ...] = (0, 1, 2)
    solver: str = "ipopt"
    collect_solver: str = "ipopt"
    headline_kmh: float = 65.0
    sweep_speeds_kmh: tuple[float, ...] = (60.0, 65.0, 70.0, 75.0)
    resolution_kmh: float = 1.0
    n_dict: int = 300
    max_iter: int = 100
    detection_range: float | None = None
    estimator: str = "kf"
    stp_min_deg_free: float = 2.0
    stp_init: str = "both"
    vehicle: Any = None
    t_max: float | None = None

    def __post_init__(self) -> None:
        o = type(self).__name__
        if self.plant not in PLANTS:
            raise ValueError(f"{o}.plant = {self.plant!r} is invalid: allowed {', '.join(map(repr, PLANTS))}")
        try:  # the simulator's check of the car on this plant, with its message
            SimulationSpec(plant=self.plant, vehicle=self.vehicle)
        except ValueError as exc:
            raise ValueError(str(exc).replace("SimulationSpec.", f"{o}.")) from None
        for name in ("solver", "collect_solver"):
            if getattr(self, name) not in SOLVER_CHOICES:
                raise ValueError(f"{o}.{name} = {getattr(self, name)!r} is invalid: allowed "
                                 f"{', '.join(map(repr, SOLVER_CHOICES))}")
        seeds = tuple(sorted({int(s) for s in self.seeds}))
        if not seeds or seeds[0] < 0:
            raise ValueError(f"{o}.seeds = {self.seeds!r} is invalid: expected at least one integer >= 0")
        object.__setattr__(self, "seeds", seeds)
        speeds = tuple(sorted({float(v) for v in self.sweep_speeds_kmh}))
        if not speeds:
            raise ValueError(f"{o}.sweep_speeds_kmh = {self.sweep_speeds_kmh!r} is invalid: give at least one speed")
        object.__setattr__(self, "sweep_speeds_kmh", speeds)
        for v in speeds + (self.headline_kmh,):
            SimulationSpec(scenario="dlc-ca", speed_kmh=v)  # the simulator's speed range, with its message
        check_range(o, "resolution_kmh", self.resolution_kmh, 0.0, 100.0, unit="km/h")
        if isinstance(self.n_dict, bool) or not isinstance(self.n_dict, int) or not 2 <= self.n_dict <= 5000:
            raise ValueError(f"{o}.n_dict = {self.n_dict!r} is invalid: expected an integer in [2, 5000]")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or not 1 <= self.max_iter <= 10000:
            raise ValueError(f"{o}.max_iter = {self.max_iter!r} is invalid: expected an integer in [1, 10000]")
        if self.detection_range is not None:
            check_range(o, "detection_range", self.detection_range, 0.0, 1e4, unit="m")
        if self.t_max is not None:
            check_range(o, "t_max", self.t_max, 0.0, 1e4, unit="s")
        check_range(o, "stp_min_deg_free", self.stp_min_deg_free, 2.0, 1e3, low_open=False)
        from lmpcc.experiments.train import INITS

        if self.stp_init not in INITS:
            raise ValueError(f"{o}.stp_init = {self.stp_init!r} is invalid: allowed {', '.join(map(repr, INITS))}")


FULL = StudySettings()
"""The full study: three seeds, 5 km/h grid bisected to 1 km/h, IPOPT, 300-point dictionaries."""
QUICK = StudySettings(seeds=(0,), solver="rti", sweep_speeds_kmh=(55.0, 65.0), resolution_kmh=5.0)
"""``--quick``: one seed, the speeds 55 and 65 km/h bisected to 5 km/h (at most three runs per course and
controller) and the real-time-iteration solver for the sweeps and closed loops. The data and the models are the
full study's (IPOPT logs, 300-point dictionaries, 100 optimiser iterations): they cost 80 s and 20 s on two
cores, and smaller ones made the prediction worse. Measured on seed 0: 60-point models with 15 iterations raised
the RMS true front-force mismatch on the test runs by 176 % (GP) and 191 % (STP) where the full ones lower it
by 8 and 25 %; RTI-collected logs spin the car in the 80 km/h run, and models trained on that spin predicted
front-force mismatches of 3 kN at 60 km/h where the truth is 0.1 kN."""


def sim_spec(label: str, scenario: str, speed_kmh: float, seed: int, settings: StudySettings,
             models: Mapping[str, Path | str] | None = None) -> SimulationSpec:
    """The closed-loop run of controller ``label``; the same spec as the sweeps build for that run, so the
    two share cached runs."""
    return SimulationSpec(
        scenario=scenario,
        speed_kmh=float(speed_kmh),
        plant=settings.plant,
        vehicle=settings.vehicle,
        seed=int(seed),
        solver=settings.solver,
        detection_range=settings.detection_range if scenario == "dlc-ca" else None,
        estimator=settings.estimator,
        t_max=settings.t_max,
        **controller_fields(label, models),
    )


def critical_speed(sweep_summary: Mapping[str, Any], scenario: str = HEADLINE_SCENARIO,
                   controller: str = "mpcc") -> float | None:
    """The lowest speed at which ``controller`` fails at every seed of a sweep summary: the highest
    first-failing speed over the seeds (each seed fails from its first failure on, the bisection's
    monotonicity); None when some seed never failed or no result is there."""
    firsts = [r.get("first_fail_kmh") for r in sweep_summary.get("results", [])
              if r.get("scenario") == scenario and r.get("controller") == controller]
    if not firsts or any(v is None for v in firsts):
        return None
    return float(max(firsts))


# ---- stage functions ---------------------------------------------------------------------------------
@dataclass
class Study:
    """State shared by the stage functions of one :func:`reproduce` call."""

    out: Path
    settings: StudySettings
    jobs: int
    scheduler: str | None
    log: Callable[[str], None]
    graph: StageGraph
    models_from: Path | None = None
    model_dirs: dict[str, Path | None] = field(default_factory=dict)

    @property
    def runs(self) -> Path:
        return self.out / "runs"

    def rel(self, path: Path) -> str:
        return os.path.relpath(Path(path), self.out)


def _check_stop() -> None:
    from lmpcc import interrupt

    if interrupt.requested() is not None:
        raise StageIncomplete(f"stopped by {interrupt.signal_name(interrupt.requested())}")


def _collect_stage(study: Study) -> StageResult:
    from lmpcc.data.dataset import PAPER_TEST_RUNS
    from lmpcc.experiments.collect import PAPER_RUNS, collect

    s = study.settings
    runs = PAPER_TEST_RUNS if study.models_from is not None else PAPER_RUNS
    # The study collects at sensor seed 0, where the baseline's DLC 80 km/h run reaches the end with the
    # solver's default failure limit; `lmpcc collect`'s higher limit (COLLECT_MAX_FAILURES) would give the
    # same logs under another cache key and invalidate every study cached before it.
    base = SimulationSpec(plant=s.plant, solver=s.collect_solver, estimator=s.estimator, vehicle=s.vehicle,
                          t_max=s.t_max)
    specs = [dataclasses.replace(base, scenario=k.scenario, speed_kmh=k.speed_kmh, seed=0) for k in runs]
    work = study.runs / "collect"

    def fn(folder: Path) -> dict[str, Any]:
        summary = collect(work, runs, base=base, seeds=(0,), jobs=study.jobs, scheduler=study.scheduler,
                          progress=False, log=study.log)
        _check_stop()
        if not summary["complete"]:
            raise StageIncomplete("collect did not complete")
        logs = []
        for r in summary["runs"]:
            f = work / r["folder"] / "log.parquet" if r.get("folder") else None
            logs.append({**{k: r[k] for k in ("scenario", "speed_kmh", "seed", "status", "passed", "reason")},
                         "log": study.rel(f) if f is not None and f.is_file() else None})
        return {"runs": logs, "wall_time": summary["wall_time"]}

    return study.graph.stage("collect", {"specs": specs, **_key_extras(s)}, fn)


def _logs(study: Study, collected: StageResult, keys: Sequence[Any]) -> list[Path]:
    want = {(k.scenario, float(k.speed_kmh)) for k in keys}
    return [study.out / r["log"] for r in collected.result["runs"]
            if r["log"] and (r["scenario"], float(r["speed_kmh"])) in want]


def _train_stage(study: Study, kind: str, collected: StageResult) -> StageResult:
    from lmpcc.data.dataset import PAPER_TRAIN_RUNS
    from lmpcc.experiments.train import TrainSpec

    s = study.settings
    extra = {"min_deg_free": s.stp_min_deg_free, "init": s.stp_init} if kind == "stp" else {}
    spec = TrainSpec(model=kind, n_dict=s.n_dict, max_iter=s.max_iter, **extra)

    def fn(folder: Path) -> dict[str, Any]:
        from lmpcc.data.dataset import MismatchDataset
        from lmpcc.data.features import FeatureSpec
        from lmpcc.data.targets import TargetOptions
        from lmpcc.experiments.simulate import make_plant
        from lmpcc.experiments.train import train

        paths = _logs(study, collected, PAPER_TRAIN_RUNS)
        try:
            if not paths:
                raise ValueError("no training log was collected")
            # the nominal vehicle the study's controllers are given (commonroad: its BMW 320i)
            params, options = make_plant(s.plant, vehicle=s.vehicle).params, TargetOptions()
            ds = MismatchDataset.from_logs(paths, params, FeatureSpec(), options).select_runs(PAPER_TRAIN_RUNS)
            model = train(ds, spec, params, options, log=study.log)
        except (ValueError, RuntimeError) as exc:  # a failed fit is a row of the study, not a crash
            return {"failed": True, "error": f"{type(exc).__name__}: {exc}", "model": None, "records": {}}
        model.save(folder / "model")
        return {"failed": False, "error": None, "model": "model", "records": model.records, "n_rows": len(ds)}

    return study.graph.stage(f"train-{kind}", {"spec": asdict(spec), **_key_extras(s)}, fn,
                             deps={"collect": collected})


def _key_extras(s: StudySettings) -> dict[str, Any]:
    """What enters a stage's key only when it applies, so that stages cached before it existed keep their
    keys: the car when set, and the fast path's revision (:data:`lmpcc.control.params.RTI_REVISION`) when a
    solver is ``rti``."""
    from lmpcc.control.params import RTI_REVISION

    out: dict[str, Any] = {} if s.vehicle is None else {"vehicle": s.vehicle}
    if s.t_max is not None:
        out["t_max"] = s.t_max
    if "rti" in (s.solver, s.collect_solver):
        out["rti_revision"] = RTI_REVISION
    return out


def _find_model(source: Path, kind: str) -> Path:
    """The ``kind`` model folder in ``--models``: a study folder (its summary.json names them) or a folder
    holding ``<kind>/model.json``."""
    import json

    summary = source / "summary.json"
    if summary.is_file():
        try:
            folder = (json.loads(summary.read_text()).get("models") or {}).get(kind, {}).get("folder")
        except (ValueError, AttributeError):
            folder = None
        if folder and (source / folder / "model.json").is_file():
            return source / folder
    for cand in (source / kind, source / kind / "model"):
        if (cand / "model.json").is_file():
            return cand
    raise FileNotFoundError(f"--models = {str(source)!r}: no {kind!r} model (a study folder written by lmpcc "
                            f"reproduce, or a folder holding {kind}/model.json)")


def _import_stage(study: Study, kind: str) -> StageResult:
    from lmpcc.experiments.cache import content_digest

    assert study.models_from is not None
    src = _find_model(study.models_from, kind)

    s = study.settings

    def fn(folder: Path) -> dict[str, Any]:
        import json

        from lmpcc.control.learned import ModelCompatibilityError, check_compatibility
        from lmpcc.experiments.simulate import make_plant

        shutil.copytree(src, folder / "model")
        # a model is the nominal model's mismatch for one vehicle: on a plant with another vehicle its
        # L-MPCC cannot run (the controller would refuse it at every run); say so once, as the row's reason
        try:
            meta = json.loads((folder / "model" / "model.json").read_text())
            check_compatibility(meta, make_plant(s.plant, vehicle=s.vehicle).params, estimator=s.estimator,
                                source=str(src))
        except ModelCompatibilityError as exc:
            return {"failed": True, "error": f"the {kind} model does not fit the {s.plant} plant's controller "
                    f"({exc}); train on this plant instead (omit --models), or train on the high-fidelity plant "
                    "with this plant's car (--vehicle)", "model": "model", "source": str(src)}
        return {"failed": False, "error": None, "model": "model", "source": str(src)}

    return study.graph.stage(f"import-{kind}", {"digest": content_digest(src), "plant": s.plant,
                                                "estimator": s.estimator, **_key_extras(s)}, fn)


def _evaluate_stage(study: Study, kind: str, trained: StageResult, collected: StageResult) -> StageResult:
    from lmpcc.data.dataset import PAPER_TEST_RUNS

    def fn(folder: Path) -> dict[str, Any]:
        import numpy as np
        import pandas as pd

        from lmpcc.data.dataset import MismatchDataset
        from lmpcc.experiments.evaluate_models import evaluate
        from lmpcc.experiments.train import MismatchModel

        if trained.result.get("failed") or not trained.result.get("model"):
            return {"failed": True, "error": trained.result.get("error"), "metrics": {}, "predictions": None}
        model = MismatchModel.load(trained.path(trained.result["model"]))
        paths = _logs(study, collected, PAPER_TEST_RUNS)
        if not paths:
            return {"failed": True, "error": "no test log was collected", "metrics": {}, "predictions": None}
        args = (model.params, model.feature_spec, model.target_options)
        try:
            ds = MismatchDataset.from_logs(paths, *args).select_runs(PAPER_TEST_RUNS)
            truth = MismatchDataset.from_logs(paths, *args, signals="true").select_runs(PAPER_TEST_RUNS)
            metrics = evaluate(model, ds, truth)
        except (ValueError, RuntimeError, OSError) as exc:  # e.g. a log refused on reading: a row, not a crash
            return {"failed": True, "error": f"{type(exc).__name__}: {exc}", "metrics": {}, "predictions": None}
        pred = model.predict(ds.features)
        info = {r.run: r for r in ds.runs}
        frame = {"run": ds.run, "t": ds.t,
                 "scenario": [info[int(k)].scenario for k in ds.run],
                 "speed_kmh": [info[int(k)].speed_kmh for k in ds.run]}
        for name in model.channels:
            frame[f"{name}_target"] = ds.target(name)
            frame[f"{name}_true"] = ds.true_target(name)
            frame[f"{name}_mean"] = pred[name]["mean"]
            frame[f"{name}_var"] = pred[name]["variance"]
        pd.DataFrame(frame).to_parquet(folder / "predictions.parquet")
        return {"failed": False, "error": None, "metrics": metrics, "predictions": "predictions.parquet",
                "channels": list(model.channels), "n_rows": int(np.size(ds.t))}

    return study.graph.stage(f"evaluate-{kind}", {}, fn, deps={"model": trained, "collect": collected})


def _sweep_kwargs(study: Study, label: str) -> dict[str, Any]:
    """The :func:`run_sweep` arguments for ``label`` (its controller, and its model when the build's
    run_sweep takes one)."""
    from lmpcc.experiments.sweep import run_sweep

    fields = controller_fields(label, study.model_dirs)
    kwargs: dict[str, Any] = {"controllers": [fields["controller"]]}
    if "model" in fields:
        if "model" not in inspect.signature(run_sweep).parameters:
            raise ValueError(f"controller {label!r}: this build's run_sweep takes no model")
        kwargs["model"] = fields["model"]
    return kwargs


def _sweep_stage(study: Study, label: str, deps: Mapping[str, StageResult]) -> StageResult:
    from lmpcc.experiments.sweep import run_sweep

    s = study.settings
    kwargs = _sweep_kwargs(study, label)
    work = study.runs / f"sweep-{label}"
    params = {"scenarios": SCENARIOS, "speeds": s.sweep_speeds_kmh, "resolution": s.resolution_kmh,
              "seeds": s.seeds, "plant": s.plant, "solver": s.solver, "estimator": s.estimator,
              "detection_range": s.detection_range, **kwargs, **_key_extras(s)}

    def fn(folder: Path) -> dict[str, Any]:
        summary = run_sweep(SCENARIOS, speeds=s.sweep_speeds_kmh, plant=s.plant, vehicle=s.vehicle, bisect=True,
                            t_max=s.t_max,
                            resolution=s.resolution_kmh, jobs=study.jobs, seed=list(s.seeds), solver=s.solver,
                            detection_range=s.detection_range, estimator=s.estimator, out=work, progress=False,
                            scheduler=study.scheduler, log=study.log, **kwargs)
        _check_stop()
        if not summary["complete"]:
            raise StageIncomplete(f"sweep of {label} did not complete")
        keep = ("results", "limits", "runs_cached", "runs_done", "runs_error", "wall_time")
        return {"label": label, "folder": study.rel(work), **{k: summary[k] for k in keep}}

    return study.graph.stage(f"sweep-{label}", params, fn, deps=deps)


def _closed_loop_stage(study: Study, labels: Sequence[str], speeds: Mapping[str, float],
                       deps: Mapping[str, StageResult]) -> StageResult:
    from lmpcc.experiments import sweep as sweep_mod
    from lmpcc.experiments.cache import RunCache
    from lmpcc.experiments.report import closed_loop_row
    from lmpcc.experiments.runner import Runner
    from lmpcc.experiments.simulate import simulate_task

    s = study.settings
    seed = s.seeds[0]
    cases = [(label, case, speed) for label in labels for case, speed in speeds.items()]
    specs = [sim_spec(label, HEADLINE_SCENARIO, speed, seed, s, study.model_dirs) for label, _, speed in cases]

    def fn(folder: Path) -> dict[str, Any]:
        # a run the sweep of the same controller already made is taken from its cache
        rows: list[dict[str, Any] | None] = [None] * len(cases)
        todo = []
        for i, ((label, case, speed), spec) in enumerate(zip(cases, specs)):
            cache = RunCache(study.runs / f"sweep-{label}", layout=sweep_mod._layout)
            stored = cache.get(spec)
            if stored is not None:
                rows[i] = closed_loop_row(label, case, spec, stored, cache.folder(spec), study.out, "cached")
            else:
                todo.append(i)
        cache = RunCache(study.runs / "closed-loop", layout=sweep_mod._layout)
        with Runner(cache, jobs=study.jobs, scheduler=study.scheduler, log=study.log) as runner:
            records = runner.run([specs[i] for i in todo], simulate_task)
        for i, rec in zip(todo, records):
            label, case, _ = cases[i]
            if rec.state in ("interrupted", "not_run"):
                raise StageIncomplete("closed-loop runs stopped")
            rows[i] = closed_loop_row(label, case, specs[i], rec.result, rec.folder, study.out, rec.state, rec.error)
        _check_stop()
        return {"speeds_kmh": dict(speeds), "seed": seed, "rows": rows}

    return study.graph.stage("closed-loop", {"specs": specs, "cases": [c[:2] for c in cases], **_key_extras(s)}, fn,
                             deps=deps)


# ---- the study ---------------------------------------------------------------------------------------
class _Progress:
    """The study's one progress display: a bar over the stages (``enabled``), a line per stage."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.bar = None
        self.enabled = enabled
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="reproduce", unit="stage", file=sys.stderr)

    def write(self, text: str) -> None:
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)
        else:  # without the bar (--no-progress) the stage lines still say what happens
            print(text, file=sys.stderr, flush=True)

    def __call__(self, name: str, state: str, res: StageResult | None) -> None:
        if state == "running":
            if self.bar is not None:
                self.bar.set_postfix_str(f"{name} running")
            return
        took = f" in {res.wall_time:.0f} s" if res is not None and state == "done" else ""
        self.write(f"lmpcc reproduce: stage {name}: {state}{took}" + (f" ({res.key[:12]})" if res else ""))
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def stage_names(models_from: str | Path | None = None) -> tuple[str, ...]:
    """The names of the study's stages (what ``--redo`` takes, besides ``*``): with ``--models`` the models
    are imported (``import-gp``, ``import-stp``) instead of trained (``train-gp``, ``train-stp``)."""
    get = "import" if models_from is not None else "train"
    return ("collect", *(f"{get}-{k}" for k in MODELS), *(f"evaluate-{k}" for k in MODELS),
            *(f"sweep-{label}" for label in CONTROLLERS + (BOUND,)), "closed-loop")


def reproduce(
    out: str | Path,
    settings: StudySettings = FULL,
    *,
    quick: bool = False,
    models_from: str | Path | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    redo: Sequence[str] = (),
    progress: bool = True,
    stop_after: str | None = None,
) -> dict[str, Any]:
    """Run (or resume) the study in ``out`` and write its outputs; returns ``summary.json``'s content.

    ``stop_after="evaluate"`` runs only collect, train (or import) and evaluate and returns
    ``{"complete": False, "stopped_after": "evaluate", "stages", "evaluation"}`` without writing the outputs:
    for looking at a changed model setting before the closed-loop stages.

    Checked before any stage runs: ``jobs`` (an integer >= 1, None: all cores), ``redo`` (names of
    :func:`stage_names` or ``*``), ``models_from`` (a folder), and ``out``: its outputs (summary.json,
    results.md, ...) must be a study's, and no other process may be writing it
    (:class:`lmpcc.experiments.output.OutputFolder`)."""
    if stop_after not in (None, "evaluate"):
        raise ValueError(f"stop_after = {stop_after!r} is invalid: allowed None, 'evaluate'")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"--jobs = {jobs!r} is invalid: expected an integer >= 1 (default: all cores)")
    allowed = stage_names(models_from)
    unknown = [r for r in redo if r != "*" and r not in allowed]
    if unknown:
        also = (" (with --models the models are imported: import-gp, import-stp)"
                if any(r.startswith("train-") for r in unknown) and models_from is not None else "")
        raise ValueError(f"--redo {unknown[0]!r} is invalid: allowed {', '.join(allowed)} or '*'{also}")
    models_path = Path(models_from) if models_from is not None else None
    if models_path is not None and not models_path.is_dir():
        raise FileNotFoundError(f"--models = {str(models_path)!r} is not a folder")
    from lmpcc.experiments.output import OutputFolder

    with OutputFolder(out, "reproduce", whole=False) as folder:
        return _reproduce(folder.path, settings, quick=quick, models_path=models_path,
                          jobs=int(jobs or os.cpu_count() or 1), scheduler=scheduler, redo=redo, progress=progress,
                          stop_after=stop_after)


def _reproduce(out: Path, settings: StudySettings, *, quick: bool, models_path: Path | None, jobs: int,
               scheduler: str | None, redo: Sequence[str], progress: bool, stop_after: str | None) -> dict[str, Any]:
    """:func:`reproduce` after its checks."""
    from lmpcc import interrupt
    from lmpcc.io import write_json

    wall0 = time.perf_counter()
    available = lmpcc_available()
    labels = [c for c in CONTROLLERS if c == "mpcc" or available]
    n_stages = 1 + 2 * len(MODELS) + len(labels) + 1 + 1
    display = _Progress(n_stages, progress)
    graph = StageGraph(out, force=frozenset(redo), on_stage=display)
    study = Study(out, settings, jobs, scheduler, display.write, graph, models_path)
    summary: dict[str, Any]
    try:
        with interrupt.stop_on_signals():
            collected = _collect_stage(study)
            trained = {k: (_import_stage(study, k) if models_path is not None else _train_stage(study, k, collected))
                       for k in MODELS}
            for k, st in trained.items():
                study.model_dirs[k] = None if st.result.get("failed") else st.path(st.result["model"])
            evaluated = {k: _evaluate_stage(study, k, trained[k], collected) for k in MODELS}
            if stop_after == "evaluate":
                display.close()
                return {"complete": False, "stopped_after": "evaluate", "stages": _stages(study),
                        "evaluation": {k: v.result.get("metrics") for k, v in evaluated.items()},
                        "wall_time": time.perf_counter() - wall0}
            runnable = [c for c in labels if c not in MODEL_OF or study.model_dirs.get(MODEL_OF[c]) is not None]
            # the oracle predicts with the double-track plant's own physics: no bound on another plant
            bound = [BOUND] if settings.plant == "highfidelity" else []
            sweeps: dict[str, StageResult] = {}
            for label in runnable + bound:
                deps = {"model": trained[MODEL_OF[label]]} if label in MODEL_OF else {}
                sweeps[label] = _sweep_stage(study, label, deps)
            crit = critical_speed(sweeps["mpcc"].result)
            speeds = {"paper": float(settings.headline_kmh)}
            if crit is not None and crit != settings.headline_kmh:
                speeds["critical"] = crit
            closed = _closed_loop_stage(study, runnable + bound, speeds,
                                        {f"model-{k}": v for k, v in trained.items()})
            _check_stop()
    except StageIncomplete as exc:
        display.close()
        summary = {"command": "reproduce", "complete": False,
                   "interrupted": interrupt.signal_name(interrupt.requested()) or None, "reason": str(exc),
                   "stages": _stages(study), "wall_time": time.perf_counter() - wall0}
        write_json(out / "summary.json", summary)
        return summary
    display.write("lmpcc reproduce: writing figures, results and report")
    from lmpcc.experiments.report import build_outputs
    from lmpcc.sim.vehicles import vehicle_label

    context = {
        "out": out,
        "quick": quick,
        "settings": settings,
        "plant": settings.plant,
        "vehicle": vehicle_label(settings.vehicle),
        "models_from": None if models_path is None else str(models_path),
        "lmpcc_available": available,
        "controllers": list(CONTROLLERS) + [BOUND],
        "runnable": runnable,
        "unavailable": {
            **{c: ("not available in this build" if not available
                   else f"not run: {trained[MODEL_OF[c]].result.get('error') or 'its model failed to train'}")
               for c in CONTROLLERS if c not in runnable},
            **({} if bound else {BOUND: f"not run: the oracle needs the double-track plant, not {settings.plant}"}),
        },
        "bound": BOUND,
        "trained": {k: v.result for k, v in trained.items()},
        "model_folders": {k: (study.rel(v) if v is not None else None) for k, v in study.model_dirs.items()},
        "evaluated": {k: v.result for k, v in evaluated.items()},
        "evaluated_folders": {k: v.folder for k, v in evaluated.items()},
        "sweeps": {k: v.result for k, v in sweeps.items()},
        "critical_speed_kmh": crit,
        "headline_speed_kmh": float(settings.headline_kmh),
        "closed_loop": closed.result,
    }
    summary = build_outputs(context)
    display.close()
    summary.update({"command": "reproduce", "complete": True, "interrupted": None, "stages": _stages(study),
                    "wall_time": time.perf_counter() - wall0})
    write_json(out / "summary.json", summary)
    return summary


def _stages(study: Study) -> dict[str, Any]:
    return {r.name: {"key": r.key, "state": r.state, "folder": study.rel(r.folder), "wall_time": r.wall_time}
            for r in study.graph.history}


# ---- command line ------------------------------------------------------------------------------------
def settings_from_args(args: argparse.Namespace) -> StudySettings:
    """:data:`FULL` or :data:`QUICK` with the command line's overrides."""
    from lmpcc.experiments.sweep import parse_seeds

    base = QUICK if args.quick else FULL
    changes: dict[str, Any] = {"plant": args.plant}
    if args.seeds is not None:
        changes["seeds"] = tuple(parse_seeds(args.seeds))
    if args.solver is not None:
        changes["solver"] = args.solver
    if getattr(args, "collect_solver", None) is not None:
        changes["collect_solver"] = args.collect_solver
    if args.speeds is not None:
        changes["sweep_speeds_kmh"] = tuple(args.speeds)
    if args.resolution is not None:
        changes["resolution_kmh"] = args.resolution
    if args.vehicle is not None:
        from lmpcc.experiments.simulate import vehicle_from_args

        changes["vehicle"] = vehicle_from_args(args)
    for name in ("t_max", "n_dict", "max_iter"):
        if getattr(args, name, None) is not None:
            changes[name] = getattr(args, name)
    return dataclasses.replace(base, **changes)


def register(subparsers: argparse._SubParsersAction) -> None:
    from lmpcc.experiments.simulate import add_vehicle_argument
    from lmpcc.experiments.sweep import _arg_type, parse_speeds

    p = subparsers.add_parser(
        "reproduce",
        help="the paper's study in one command: collect, train GP + STP, evaluate, closed loop, sweeps, report",
        description=("Run the paper's study as cached stages in --out and write fig1.png, mismatch.png, "
                     "limits.png, results.md/.csv, report.md and summary.json (keys in "
                     "lmpcc.experiments.reproduce). A rerun reuses every stage still valid; an interrupted "
                     "study resumes."),
    )
    p.add_argument("--out", type=Path, required=True, help="study folder")
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    add_vehicle_argument(p)
    p.add_argument("--models", type=Path, default=None, metavar="FROM_DIR",
                   help="use the GP and STP of another study (its --out, or a folder with gp/ and stp/) "
                        "instead of training: e.g. high-fidelity models on --plant commonroad")
    p.add_argument("--quick", action="store_true",
                   help="reduced settings (1 seed, 55 and 65 km/h bisected to 5, rti solver for the sweeps and "
                        "closed loops; the full study's data and models): every output in minutes")
    p.add_argument("--seeds", default=None, help="sensor-noise seeds of the sweeps, e.g. 0,1,2 (default: 0,1,2; "
                                                 "--quick: 0)")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default=None,
                   help="MPCC solver of the sweeps and closed-loop runs (default ipopt; --quick: rti)")
    p.add_argument("--collect-solver", choices=SOLVER_CHOICES, default=None,
                   help="solver of the baseline MPCC that collects the training and test logs (default ipopt)")
    p.add_argument("--speeds", type=_arg_type(parse_speeds), default=None, metavar="GRID",
                   help="the sweeps' speed grid in km/h, e.g. 60:75:5 or 60,65,70 (default 60:75:5; --quick: 55,65)")
    p.add_argument("--resolution", type=float, default=None, metavar="KMH",
                   help="bisection resolution of the sweeps in km/h (default 1; --quick: 5)")
    p.add_argument("--n-dict", type=int, default=None, metavar="N",
                   help="dictionary points per channel of the GP and the STP (default 300)")
    p.add_argument("--max-iter", type=int, default=None, metavar="N",
                   help="optimiser iterations of the model fits (default 100)")
    p.add_argument("--t-max", type=float, default=None, metavar="S",
                   help="end every run after S simulated seconds: a smoke test of the whole pipeline in about a "
                        "minute (e.g. --quick --speeds 65 --t-max 2 --n-dict 20 --max-iter 5); its numbers mean "
                        "nothing (default: each run drives the whole course)")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the closed-loop runs on an existing Dask cluster (tcp://HOST:8786)")
    p.add_argument("--redo", nargs="+", default=[], metavar="STAGE",
                   help="redo these stages even when cached (e.g. train-stp; '*' for all); their runs "
                        "stay cached")
    p.add_argument("--no-progress", action="store_true", help="hide the progress display")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lmpcc import interrupt

    settings = settings_from_args(args)
    summary = reproduce(args.out, settings, quick=args.quick, models_from=args.models, jobs=args.jobs,
                        scheduler=args.scheduler, redo=args.redo, progress=not args.no_progress)
    if not summary["complete"]:
        print(f"lmpcc reproduce: stopped ({summary['reason']}); rerun the same command to resume", file=sys.stderr)
        return interrupt.exit_code() or 1  # not a signal: a stage could not complete (a lost cluster)
    print((args.out / "results.md").read_text())
    print(f"lmpcc reproduce: wrote {args.out} in {summary['wall_time']:.0f} s")
    return 0
