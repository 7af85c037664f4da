"""The paper's study in one call, as a graph of cached stages (``lmpcc reproduce``).

::

    from lmpcc.study.reproduce import reproduce
    from lmpcc.study.settings import QUICK

    summary = reproduce("results/quick", QUICK, quick=True)

Stages (:mod:`lmpcc.study.paper_stages`; each keyed by a hash of its settings and its inputs' keys
(:mod:`lmpcc.study.stages`), reused when still valid, redone with ``redo``): collect, train (or import) and
evaluate the GP and the STP, a bisected sweep per controller and the oracle bound, the closed-loop runs at the
paper's 65 km/h and at the *critical speed* (the lowest speed at which the baseline fails at every seed: the
highest first-failing speed of its DLC-CA sweeps, pass/fail taken as monotone in speed as the bisection does),
then the outputs below, rebuilt from the stage results every time (seconds). The controllers and settings are
:mod:`lmpcc.study.settings`'. SIGINT / SIGTERM stop the study after the run(s) in flight and a rerun of the
same call continues.

Outputs in ``out``: ``fig1.png`` (the paper's Fig. 1 at the critical speed), ``mismatch.png``,
``limits.png``, ``results.md``, ``results.csv`` (:mod:`lmpcc.study.report`), ``report.md`` (the paper's claims
1-6 against our numbers), written by :mod:`lmpcc.study.outputs`, and ``summary.json`` with the keys:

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
  ``results.csv`` (:data:`lmpcc.study.report.RESULT_COLUMNS`);
- ``limits``: per controller and course ``limit_kmh_by_seed``, ``limit_kmh_min`` / ``_median`` / ``_max``
  (null: not available, or the lowest tested speed failed), ``lowest_tested_kmh``, ``available`` and
  ``gap_closed_pct`` (the share of the baseline-to-oracle gap of the median limits the controller closes,
  100 (L - B) / (O - B); null for the baseline, the oracle, or without both medians);
- ``claims``: per claim ``number``, ``claim``, ``paper``, ``ours``, ``verdict`` (``holds`` / ``partly holds``
  / ``does not hold`` / ``not tested``), ``reason``; ``setup_differences`` (list of text);
- ``files``: the output file names.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lmpcc.study.paper_stages import (
    Study,
    check_stop,
    closed_loop_stage,
    collect_stage,
    evaluate_stage,
    import_stage,
    sweep_stage,
    train_stage,
)
from lmpcc.study.settings import BOUND, CONTROLLERS, FULL, MODEL_OF, MODELS, StudySettings, critical_speed, lmpcc_available
from lmpcc.study.stages import StageGraph, StageIncomplete, StageResult

__all__ = ["reproduce", "stage_names"]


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
    (:class:`lmpcc.output_folder.OutputFolder`)."""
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
    from lmpcc.output_folder import OutputFolder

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
    try:
        with interrupt.stop_on_signals():
            done = _run_stages(study, labels, stop_after)
    except StageIncomplete as exc:
        display.close()
        summary = {"command": "reproduce", "complete": False,
                   "interrupted": interrupt.signal_name(interrupt.requested()) or None, "reason": str(exc),
                   "stages": _stages(study), "wall_time": time.perf_counter() - wall0}
        write_json(out / "summary.json", summary)
        return summary
    if stop_after == "evaluate":
        display.close()
        return {"complete": False, "stopped_after": "evaluate", "stages": _stages(study),
                "evaluation": {k: v.result.get("metrics") for k, v in done["evaluated"].items()},
                "wall_time": time.perf_counter() - wall0}
    display.write("lmpcc reproduce: writing figures, results and report")
    from lmpcc.study.outputs import build_outputs

    summary = build_outputs(_outputs_context(study, done, quick=quick, available=available))
    display.close()
    summary.update({"command": "reproduce", "complete": True, "interrupted": None, "stages": _stages(study),
                    "wall_time": time.perf_counter() - wall0})
    write_json(out / "summary.json", summary)
    return summary


def _run_stages(study: Study, labels: list[str], stop_after: str | None) -> dict[str, Any]:
    """Every stage of the study in order (only collect, train / import and evaluate with
    ``stop_after="evaluate"``); returns their results by role."""
    settings = study.settings
    collected = collect_stage(study)
    trained = {k: (import_stage(study, k) if study.models_from is not None else train_stage(study, k, collected))
               for k in MODELS}
    for k, st in trained.items():
        study.model_dirs[k] = None if st.result.get("failed") else st.path(st.result["model"])
    evaluated = {k: evaluate_stage(study, k, trained[k], collected) for k in MODELS}
    done: dict[str, Any] = {"trained": trained, "evaluated": evaluated}
    if stop_after == "evaluate":
        return done
    runnable = [c for c in labels if c not in MODEL_OF or study.model_dirs.get(MODEL_OF[c]) is not None]
    # the oracle predicts with the double-track plant's own physics: no bound on another plant
    bound = [BOUND] if settings.plant == "highfidelity" else []
    sweeps: dict[str, StageResult] = {}
    for label in runnable + bound:
        deps = {"model": trained[MODEL_OF[label]]} if label in MODEL_OF else {}
        sweeps[label] = sweep_stage(study, label, deps)
    crit = critical_speed(sweeps["mpcc"].result)
    speeds = {"paper": float(settings.headline_kmh)}
    if crit is not None and crit != settings.headline_kmh:
        speeds["critical"] = crit
    closed = closed_loop_stage(study, runnable + bound, speeds, {f"model-{k}": v for k, v in trained.items()})
    check_stop()
    return {**done, "runnable": runnable, "bound": bound, "sweeps": sweeps, "critical": crit, "closed": closed}


def _outputs_context(study: Study, done: dict[str, Any], *, quick: bool, available: bool) -> dict[str, Any]:
    """What :func:`lmpcc.study.outputs.build_outputs` reads: the stage results and the study's settings."""
    from lmpcc.sim.vehicles import vehicle_label

    settings, trained, runnable = study.settings, done["trained"], done["runnable"]
    return {
        "out": study.out,
        "quick": quick,
        "settings": settings,
        "plant": settings.plant,
        "vehicle": vehicle_label(settings.vehicle),
        "models_from": None if study.models_from is None else str(study.models_from),
        "lmpcc_available": available,
        "controllers": list(CONTROLLERS) + [BOUND],
        "runnable": runnable,
        "unavailable": {
            **{c: ("not available in this build" if not available
                   else f"not run: {trained[MODEL_OF[c]].result.get('error') or 'its model failed to train'}")
               for c in CONTROLLERS if c not in runnable},
            **({} if done["bound"] else {BOUND: f"not run: the oracle needs the double-track plant, not {settings.plant}"}),
        },
        "bound": BOUND,
        "trained": {k: v.result for k, v in trained.items()},
        "model_folders": {k: (study.rel(v) if v is not None else None) for k, v in study.model_dirs.items()},
        "evaluated": {k: v.result for k, v in done["evaluated"].items()},
        "evaluated_folders": {k: v.folder for k, v in done["evaluated"].items()},
        "sweeps": {k: v.result for k, v in done["sweeps"].items()},
        "critical_speed_kmh": done["critical"],
        "headline_speed_kmh": float(settings.headline_kmh),
        "closed_loop": done["closed"].result,
    }


def _stages(study: Study) -> dict[str, Any]:
    return {r.name: {"key": r.key, "state": r.state, "folder": study.rel(r.folder), "wall_time": r.wall_time}
            for r in study.graph.history}
