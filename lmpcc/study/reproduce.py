"""The paper's study in one call, as a graph of cached stages (``lmpcc reproduce``).

::

    from lmpcc.study.reproduce import reproduce
    from lmpcc.study.settings import QUICK

    summary = reproduce("results/quick", QUICK, quick=True)

Stages (:mod:`lmpcc.study.paper_stages`; each keyed by a hash of its settings and its inputs' keys
(:mod:`lmpcc.study.stages`), reused when still valid, redone with ``redo``): collect, train (or import) and
evaluate the GP and the STP, a bisected sweep per controller and the oracle bound, the closed-loop runs at the
paper's 65 km/h and at the *critical speed* (the lowest speed at which the baseline fails at every seed: the
highest first-failing speed of its DLC-CA sweeps, pass/fail taken as monotone in speed as the bisection does)
with the ablations of each L-MPCC there, then the outputs below, rebuilt from the stage results every time
(seconds). The controllers and settings are :mod:`lmpcc.study.settings`' (``--quick``: :data:`QUICK`, the
same questions with fewer runs). SIGINT / SIGTERM stop the study after the run(s) in flight and a rerun of
the same call continues. Progress (runs done / total, time left; :mod:`lmpcc.study.progress`) goes to stderr.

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
  ``critical_status`` (``found``; ``above``: some seed passed every speed it tested; ``at or below``: the seed
  that sets it failed at every speed it tested; ``none``: :func:`lmpcc.study.settings.critical_speed_status`),
  ``headline_speed_kmh`` (65); ``claims_case`` (``critical``, or ``paper`` without a critical speed);
- ``closed_loop``: rows per (controller, ``case`` ``paper`` / ``critical``), the ablations' rows
  (``lmpcc-gp-mean``, ``lmpcc-gp-var``, ``lmpcc-stp-mean``, ``lmpcc-stp-var``) at the claims' case -- the
  columns of ``results.csv`` (:data:`lmpcc.study.report.RESULT_COLUMNS`);
- ``ablations``: per L-MPCC the reading of :func:`lmpcc.study.ablation.read_ablations` (``controller``,
  ``passed`` and ``peak_sideslip_rad`` of the whole / mean-only / variance-only controller, ``sideslip_share_pct``,
  ``source`` -- ``learned mean`` / ``variance cost`` / ``both together`` / ``either part`` / ``no gain`` /
  ``not run`` -- and ``reading``); empty without ablations;
- ``reference``: the comparison with the full study's verdicts in ``docs/results.md``
  (:func:`lmpcc.study.reference.compare`: ``file``, ``found``, ``error``, ``attrs``, ``same``,
  ``differences`` (per claim ``claim``, ``ours``, ``reference``), ``critical_speed_kmh``,
  ``reference_critical_speed_kmh``);
- ``scope``: ``left_out`` (what this study does not do that the full study does, as text;
  :func:`lmpcc.study.scope.left_out`) and ``edge_notes`` (where a window search could not place the critical
  speed or a limit);
- ``limits``: per controller and course ``limit_kmh_by_seed``, ``limit_kmh_min`` / ``_median`` / ``_max``
  (null: not available, or the lowest tested speed failed), ``lowest_tested_kmh``, ``available``,
  ``median_at_top`` (the median is the highest speed searched: a lower bound) and
  ``gap_closed_pct`` (the share of the baseline-to-oracle gap of the median limits the controller closes,
  100 (L - B) / (O - B); null for the baseline, the oracle, or without both medians);
- ``claims``: per claim ``number``, ``claim``, ``paper``, ``ours``, ``verdict`` (``holds`` / ``partly holds``
  / ``does not hold`` / ``not tested``), ``reason``; ``setup_differences`` (list of text);
- ``files``: the output file names.
"""

from __future__ import annotations

import math
import os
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
from lmpcc.study.settings import (
    ABLATIONS,
    BOUND,
    CONTROLLERS,
    FULL,
    MODEL_OF,
    MODELS,
    StudySettings,
    critical_speed_status,
    lmpcc_available,
)
from lmpcc.study.reference import DEFAULT_REFERENCE
from lmpcc.study.stages import StageGraph, StageIncomplete, StageResult

__all__ = ["planned_runs", "reproduce", "stage_names"]


def planned_runs(settings: StudySettings, labels: Sequence[str], *, imported: bool = False) -> dict[str, int]:
    """The runs each stage is expected to need before it starts (the progress display's plan;
    :mod:`lmpcc.study.progress`): the collected manoeuvres, per sweep its courses x seeds cells (the grid and
    about as many bisection steps as halve the grid's step to the resolution, or with a window three runs per
    cell: the start, one step, one bisection), and the closed loops' cases and ablations."""
    from lmpcc.data.dataset import PAPER_TEST_RUNS
    from lmpcc.study.collect import PAPER_RUNS

    s = settings
    cells = len(s.scenarios) * len(s.seeds)
    if s.window_kmh is not None:
        per_cell = 3
    else:
        grid = sorted(s.sweep_speeds_kmh)
        step = max([b - a for a, b in zip(grid, grid[1:])] or [s.resolution_kmh])
        per_cell = len(grid) + max(0, math.ceil(math.log2(max(step / s.resolution_kmh, 1.0))))
    sweeps = list(labels) + ([BOUND] if s.bound and s.plant == "highfidelity" else [])
    n_cases = 1 if not s.paper_case else 2
    n_closed = len(sweeps) * n_cases + (sum(1 for a, (p, _) in ABLATIONS.items() if p in labels)
                                        if s.ablations else 0)
    return {"collect": len(PAPER_TEST_RUNS if imported else PAPER_RUNS),
            **{f"sweep-{label}": cells * per_cell for label in sweeps}, "closed-loop": n_closed}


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
    reference: str | Path | None = DEFAULT_REFERENCE,
) -> dict[str, Any]:
    """Run (or resume) the study in ``out`` and write its outputs; returns ``summary.json``'s content.

    ``progress``: runs done / total and the time left on stderr (:mod:`lmpcc.study.progress`); the stage
    lines are written either way. ``reference``: the Markdown file whose full-study verdict block
    (:mod:`lmpcc.study.reference`) ``report.md`` compares itself with (default ``docs/results.md``; None: no
    comparison).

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
                          stop_after=stop_after, reference=reference)


def _reproduce(out: Path, settings: StudySettings, *, quick: bool, models_path: Path | None, jobs: int,
               scheduler: str | None, redo: Sequence[str], progress: bool, stop_after: str | None,
               reference: str | Path | None) -> dict[str, Any]:
    """:func:`reproduce` after its checks."""
    from lmpcc import interrupt
    from lmpcc.io import write_json
    from lmpcc.study.progress import StudyProgress

    wall0 = time.perf_counter()
    available = lmpcc_available()
    labels = [c for c in CONTROLLERS if c == "mpcc" or available]
    plan = planned_runs(settings, labels, imported=models_path is not None)
    display = StudyProgress(plan if stop_after is None else {"collect": plan["collect"]}, enabled=progress)
    graph = StageGraph(out, force=frozenset(redo), on_stage=display.on_stage)
    study = Study(out, settings, jobs, scheduler, display.write, graph, models_path, progress=display)
    try:
        with interrupt.stop_on_signals():
            try:
                done = _run_stages(study, labels, stop_after)
            finally:
                study.close()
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

    summary = build_outputs(_outputs_context(study, done, quick=quick, available=available, reference=reference))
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
    bound = [BOUND] if settings.bound and settings.plant == "highfidelity" else []
    sweeps: dict[str, StageResult] = {}
    for label in runnable + bound:
        deps = {"model": trained[MODEL_OF[label]]} if label in MODEL_OF else {}
        sweeps[label] = sweep_stage(study, label, deps)
    crit, status = critical_speed_status(sweeps["mpcc"].result)
    speeds = closed_loop_speeds(settings, crit)
    ablations = [a for a, (parent, _) in ABLATIONS.items() if parent in runnable] if settings.ablations else []
    claims_case = "critical" if "critical" in speeds else "paper"
    closed = closed_loop_stage(study, runnable + bound, speeds, {f"model-{k}": v for k, v in trained.items()},
                               ablations=ablations, ablation_case=claims_case)
    check_stop()
    return {**done, "runnable": runnable, "bound": bound, "sweeps": sweeps, "critical": crit,
            "critical_status": status, "ablations": ablations, "closed": closed}


def closed_loop_speeds(settings: StudySettings, critical: float | None) -> dict[str, float]:
    """The closed loops' cases (case -> km/h): the critical speed, and the paper's headline speed when the
    settings ask for it (``paper_case``) or there is no critical speed (then the claims are judged there)."""
    headline = float(settings.headline_kmh)
    speeds = {"paper": headline} if settings.paper_case or critical is None else {}
    if critical is not None and (critical != headline or "paper" not in speeds):
        speeds["critical"] = critical
    return speeds


def _outputs_context(study: Study, done: dict[str, Any], *, quick: bool, available: bool,
                     reference: str | Path | None) -> dict[str, Any]:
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
            **({} if done["bound"] else {BOUND: (
                f"not run: the oracle needs the double-track plant, not {settings.plant}" if settings.bound
                else "not run: this study leaves the bound out")}),
        },
        "bound": BOUND,
        "trained": {k: v.result for k, v in trained.items()},
        "model_folders": {k: (study.rel(v) if v is not None else None) for k, v in study.model_dirs.items()},
        "evaluated": {k: v.result for k, v in done["evaluated"].items()},
        "evaluated_folders": {k: v.folder for k, v in done["evaluated"].items()},
        "sweeps": {k: v.result for k, v in done["sweeps"].items()},
        "critical_speed_kmh": done["critical"],
        "critical_status": done["critical_status"],
        "ablations": list(done["ablations"]),
        "reference": reference,
        "headline_speed_kmh": float(settings.headline_kmh),
        "closed_loop": done["closed"].result,
    }


def _stages(study: Study) -> dict[str, Any]:
    return {r.name: {"key": r.key, "state": r.state, "folder": study.rel(r.folder), "wall_time": r.wall_time}
            for r in study.graph.history}
