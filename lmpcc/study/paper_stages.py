"""The stages of the paper's study (:mod:`lmpcc.study.reproduce`), each one cached stage of a
:class:`~lmpcc.study.stages.StageGraph`.

1. ``collect``: the paper's training (DLC 55 / 80, DLC-CA 55 km/h) and test (DLC 60, DLC-CA 60 km/h) runs
   with the baseline MPCC (:func:`lmpcc.study.collect.collect`); with ``--models`` only the test runs;
2. ``train-gp``, ``train-stp``: the exact GP (L-MPCC+GP) and the paper's STP on the training runs
   (:func:`lmpcc.learn.train`); with ``--models FROM`` instead ``import-gp``, ``import-stp``: the model folders
   of another study (or of a folder holding ``gp/`` and ``stp/``) copied in, keyed by content;
3. ``evaluate-gp``, ``evaluate-stp``: on the test runs, against the true mismatch at the state estimate
   (:func:`lmpcc.learn.evaluation.evaluate`), with the predictions for ``mismatch.png``;
4. ``sweep-<controller>``: the bisected speed sweep on the study's courses over the seeds
   (:func:`lmpcc.study.sweep.run_sweep`; the grid, or the window search of ``--quick``) for each controller
   and the ``oracle`` bound;
5. ``closed-loop``: every controller on DLC-CA at the paper's 65 km/h and at the *critical speed*, seed = the
   first seed, and the ablations (:data:`lmpcc.study.settings.ABLATIONS`) where the claims are judged; runs
   the sweep of the same controller made are taken from its cache.

The sweeps and the collected runs draw no ``run.png`` (nobody looks at them one by one); the closed loops do.

Closed-loop and sweep runs live under ``<out>/runs/`` (one folder per run, keyed by its spec hash), so an
interrupted stage resumes at the run where it stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lmpcc.simulation.spec import SimulationSpec
from lmpcc.study.settings import (
    HEADLINE_SCENARIO,
    StudySettings,
    controller_fields,
    sim_spec,
)
from lmpcc.study.stages import StageGraph, StageIncomplete, StageResult

__all__ = [
    "Study",
    "check_stop",
    "closed_loop_stage",
    "collect_stage",
    "evaluate_stage",
    "import_stage",
    "key_extras",
    "sweep_speeds",
    "sweep_stage",
    "train_stage",
]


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
    progress: Any = None
    """:class:`lmpcc.study.progress.StudyProgress` (its trackers count each stage's runs); None: none."""
    _cluster: Any = None

    def workers(self) -> str | None:
        """Where the stages' runs go: the user's ``scheduler``; else, with ``jobs`` > 1, one embedded cluster
        for the whole study, started on first need (its workers keep their imports and built controllers from
        stage to stage; :meth:`close` ends it); None: in this process."""
        if self.scheduler is not None or self.jobs == 1:
            return self.scheduler
        if self._cluster is None:
            from lmpcc.study.runner import start_local_cluster

            self._cluster = start_local_cluster(self.jobs)
            self.log(f"started {self.jobs} local worker process(es) for the study")
        return self._cluster.scheduler_address

    def close(self) -> None:
        """End the study's embedded cluster (its worker processes exit)."""
        cluster, self._cluster = self._cluster, None
        if cluster is not None:
            with contextlib.suppress(Exception):  # closing must not mask the study's result
                cluster.close(timeout=10)

    def tracker(self, stage: str) -> Any:
        """The run tracker of ``stage``, or None without a progress display."""
        return None if self.progress is None else self.progress.tracker(stage)

    @property
    def runs(self) -> Path:
        return self.out / "runs"

    def rel(self, path: Path) -> str:
        return os.path.relpath(Path(path), self.out)


def check_stop() -> None:
    """Raise :class:`StageIncomplete` when SIGINT / SIGTERM asked the study to stop."""
    from lmpcc import interrupt

    if interrupt.requested() is not None:
        raise StageIncomplete(f"stopped by {interrupt.signal_name(interrupt.requested())}")


def collect_stage(study: Study) -> StageResult:
    """The study's logs: the paper's runs (only the test runs when the models are imported) at sensor seed 0."""
    from lmpcc.data.dataset import PAPER_TEST_RUNS
    from lmpcc.study.collect import PAPER_RUNS, collect

    s = study.settings
    runs = PAPER_TEST_RUNS if study.models_from is not None else PAPER_RUNS
    # The study collects at sensor seed 0, where the baseline's DLC 80 km/h run reaches the end with the
    # solver's default failure limit; `lmpcc collect`'s higher limit (COLLECT_MAX_FAILURES) would give the
    # same logs under another cache key and invalidate every study cached before it.
    base = SimulationSpec(plant=s.plant, solver=s.collect_solver, estimator=s.estimator, vehicle=s.vehicle,
                          t_max=s.t_max)
    # every run its own noise stream (lmpcc.sim.sensors.run_noise_seed): the test runs must not repeat the
    # training runs' noise draw for draw
    stream = "run"
    specs = [dataclasses.replace(base, scenario=k.scenario, speed_kmh=k.speed_kmh, seed=0, noise_stream=stream)
             for k in runs]
    work = study.runs / "collect"

    def fn(folder: Path) -> dict[str, Any]:
        summary = collect(work, runs, base=base, seeds=(0,), jobs=study.jobs, scheduler=study.workers(),
                          noise_stream=stream, progress=False, log=study.log, figures=False,
                          tracker=study.tracker("collect"))
        check_stop()
        if not summary["complete"]:
            raise StageIncomplete("collect did not complete")
        logs = []
        for r in summary["runs"]:
            f = work / r["folder"] / "log.parquet" if r.get("folder") else None
            logs.append({**{k: r[k] for k in ("scenario", "speed_kmh", "seed", "status", "passed", "reason")},
                         "log": study.rel(f) if f is not None and f.is_file() else None})
        return {"runs": logs, "wall_time": summary["wall_time"]}

    return study.graph.stage("collect", {"specs": specs, **key_extras(s)}, fn)


def _logs_of(study: Study, collected: StageResult, keys: Sequence[Any]) -> list[Path]:
    """The collected logs of the runs ``keys`` (scenario, speed)."""
    want = {(k.scenario, float(k.speed_kmh)) for k in keys}
    return [study.out / r["log"] for r in collected.result["runs"]
            if r["log"] and (r["scenario"], float(r["speed_kmh"])) in want]


def train_stage(study: Study, kind: str, collected: StageResult) -> StageResult:
    """The ``kind`` model (``gp`` / ``stp``) trained on the collected training runs; a failed fit is a row."""
    from lmpcc.data.dataset import PAPER_TRAIN_RUNS
    from lmpcc.data.features import FeatureSpec
    from lmpcc.learn.spec import TrainSpec

    s = study.settings
    extra = {"min_deg_free": s.stp_min_deg_free, "init": s.stp_init} if kind == "stp" else {}
    spec = TrainSpec(model=kind, n_dict=s.n_dict, max_iter=s.max_iter, **extra)
    features = FeatureSpec()

    def fn(folder: Path) -> dict[str, Any]:
        from lmpcc.data.dataset import MismatchDataset
        from lmpcc.data.targets import TargetOptions
        from lmpcc.learn.calibration import sensor_noise_of
        from lmpcc.learn.training import train
        from lmpcc.simulation.plants import make_plant

        paths = _logs_of(study, collected, PAPER_TRAIN_RUNS)
        try:
            if not paths:
                raise ValueError("no training log was collected")
            # the nominal vehicle the study's controllers are given (commonroad: its BMW 320i)
            params, options = make_plant(s.plant, vehicle=s.vehicle).params, TargetOptions()
            ds = MismatchDataset.from_logs(paths, params, features, options).select_runs(PAPER_TRAIN_RUNS)
            sensor = sensor_noise_of(paths, params, options, ds, seed=spec.seed)
            model = train(ds, spec, params, options, log=study.log, sensor_noise=sensor)
        except (ValueError, RuntimeError) as exc:  # a failed fit is a row of the study, not a crash
            return {"failed": True, "error": f"{type(exc).__name__}: {exc}", "model": None, "records": {}}
        model.save(folder / "model")
        return {"failed": False, "error": None, "model": "model", "records": model.records, "n_rows": len(ds)}

    # "calibration": models from before the calibrated variance (lmpcc.learn.calibration) lack its record;
    # "features": the z the models are fitted on; a model cached for another z is not this stage's result
    return study.graph.stage(f"train-{kind}", {"spec": asdict(spec), "calibration": 1,
                                               "features": list(features.names), **key_extras(s)}, fn,
                             deps={"collect": collected})


def key_extras(s: StudySettings) -> dict[str, Any]:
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


def import_stage(study: Study, kind: str) -> StageResult:
    """The ``kind`` model of another study copied in, keyed by its content, checked against this plant."""
    from lmpcc.io import content_digest

    assert study.models_from is not None
    src = _find_model(study.models_from, kind)

    s = study.settings

    def fn(folder: Path) -> dict[str, Any]:
        import json

        from lmpcc.control.learned import ModelCompatibilityError, check_compatibility
        from lmpcc.simulation.plants import make_plant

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
                                                "estimator": s.estimator, **key_extras(s)}, fn)


def evaluate_stage(study: Study, kind: str, trained: StageResult, collected: StageResult) -> StageResult:
    """The ``kind`` model's metrics on the test runs, and its predictions for ``mismatch.png``."""
    from lmpcc.data.dataset import PAPER_TEST_RUNS

    def fn(folder: Path) -> dict[str, Any]:
        import numpy as np
        import pandas as pd

        from lmpcc.data.dataset import MismatchDataset
        from lmpcc.learn.evaluation import evaluate
        from lmpcc.learn.mismatch_model import MismatchModel

        if trained.result.get("failed") or not trained.result.get("model"):
            return {"failed": True, "error": trained.result.get("error"), "metrics": {}, "predictions": None}
        model = MismatchModel.load(trained.path(trained.result["model"]))
        paths = _logs_of(study, collected, PAPER_TEST_RUNS)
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


def sweep_speeds(s: StudySettings, label: str) -> tuple[float, ...]:
    """The speeds a sweep of ``label`` starts from: the grid, or with a window its start speed."""
    return s.sweep_speeds_kmh if s.window_kmh is None else (s.start_for(label),)


def sweep_stage(study: Study, label: str, deps: Mapping[str, StageResult]) -> StageResult:
    """The bisected sweep (or window search) of controller ``label`` on the study's courses over its seeds."""
    from lmpcc.study.sweep import run_sweep
    from lmpcc.study.tasks import simulate_task_without_figure

    s = study.settings
    fields = controller_fields(label, study.model_dirs)
    kwargs: dict[str, Any] = {"controllers": [fields["controller"]]}
    if "model" in fields:
        kwargs["model"] = fields["model"]
    work = study.runs / f"sweep-{label}"
    speeds = sweep_speeds(s, label)
    # the window enters the key only when set, so that the full study's sweeps keep their keys
    window = {} if s.window_kmh is None else {"window": s.window_kmh}
    params = {"scenarios": s.scenarios, "speeds": speeds, **window, "resolution": s.resolution_kmh,
              "seeds": s.seeds, "plant": s.plant, "solver": s.solver, "estimator": s.estimator,
              "detection_range": s.detection_range, **kwargs, **key_extras(s)}
    base = SimulationSpec(scenario=HEADLINE_SCENARIO, plant=s.plant, vehicle=s.vehicle, t_max=s.t_max,
                          solver=s.solver, detection_range=s.detection_range, estimator=s.estimator, **fields)

    def fn(folder: Path) -> dict[str, Any]:
        summary = run_sweep(base, speeds, scenarios=s.scenarios, controllers=[fields["controller"]],
                            seeds=list(s.seeds), bisect=True, resolution=s.resolution_kmh, jobs=study.jobs,
                            out=work, progress=False, scheduler=study.workers(), log=study.log,
                            task=simulate_task_without_figure, window=s.window_kmh,
                            tracker=study.tracker(f"sweep-{label}"))
        check_stop()
        if not summary["complete"]:
            raise StageIncomplete(f"sweep of {label} did not complete")
        keep = ("results", "limits", "runs_cached", "runs_done", "runs_error", "wall_time", "window_kmh")
        return {"label": label, "folder": study.rel(work), **{k: summary[k] for k in keep}}

    return study.graph.stage(f"sweep-{label}", params, fn, deps=deps)


def closed_loop_stage(study: Study, labels: Sequence[str], speeds: Mapping[str, float],
                       deps: Mapping[str, StageResult], ablations: Sequence[str] = (),
                       ablation_case: str | None = None) -> StageResult:
    """Every controller of ``labels`` on DLC-CA at each speed of ``speeds`` (case -> km/h), first seed; the
    ``ablations`` (labels of :data:`lmpcc.study.settings.ABLATIONS`) at the case ``ablation_case`` only."""
    from lmpcc.study import sweep as sweep_mod
    from lmpcc.study.cache import RunCache
    from lmpcc.study.report import closed_loop_row
    from lmpcc.study.runner import Runner
    from lmpcc.study.tasks import simulate_task

    s = study.settings
    seed = s.seeds[0]
    cases = [(label, case, speed) for label in labels for case, speed in speeds.items()]
    if ablation_case in speeds:
        cases += [(label, ablation_case, speeds[ablation_case]) for label in ablations]
    specs = [sim_spec(label, HEADLINE_SCENARIO, speed, seed, s, study.model_dirs) for label, _, speed in cases]

    def fn(folder: Path) -> dict[str, Any]:
        from lmpcc.study.runner import RunRecord

        tracker = study.tracker("closed-loop")
        if tracker is not None:
            tracker.expect(len(cases))
        # a run the sweep of the same controller already made is taken from its cache
        rows: list[dict[str, Any] | None] = [None] * len(cases)
        todo = []
        for i, ((label, case, speed), spec) in enumerate(zip(cases, specs)):
            cache = RunCache(study.runs / f"sweep-{label}", layout=sweep_mod._layout)
            stored = cache.get(spec)
            if stored is not None:
                rows[i] = closed_loop_row(label, case, spec, stored, cache.folder(spec), study.out, "cached")
                if tracker is not None:
                    tracker.record(RunRecord(spec, "", cache.folder(spec), "cached"))
            else:
                todo.append(i)
        cache = RunCache(study.runs / "closed-loop", layout=sweep_mod._layout)
        with Runner(cache, jobs=study.jobs, scheduler=study.workers(), log=study.log, tracker=tracker) as runner:
            records = runner.run([specs[i] for i in todo], simulate_task)
        for i, rec in zip(todo, records):
            label, case, _ = cases[i]
            if rec.state in ("interrupted", "not_run"):
                raise StageIncomplete("closed-loop runs stopped")
            rows[i] = closed_loop_row(label, case, specs[i], rec.result, rec.folder, study.out, rec.state, rec.error)
        check_stop()
        return {"speeds_kmh": dict(speeds), "seed": seed, "rows": rows}

    return study.graph.stage("closed-loop", {"specs": specs, "cases": [c[:2] for c in cases], **key_extras(s)}, fn,
                             deps=deps)
