"""Drive the paper's training and test manoeuvres and write a data folder of run logs.

::

    from lmpcc.study.collect import PAPER_RUNS, collect

    summary = collect("data/paper", PAPER_RUNS, seeds=(0, 1))

Every (manoeuvre, seed) is one :func:`lmpcc.simulation.runs.simulate` run with the baseline MPCC (or the
``base`` spec's controller), through the study runner (:mod:`lmpcc.study.runner`): in parallel worker
processes (``jobs``) or on an existing Dask cluster (``scheduler``), each run's folder keyed by a hash of its
full spec, so a rerun reuses the runs it has (``force`` redoes them) and an interrupted collection resumes. A
run that fails (leaves the track, loses control) is kept: its log up to the end is training data like any
other and its summary says how it ended; a run that raised is listed with status ``error``. The folder is
what ``lmpcc train --logs DIR --split paper`` and ``lmpcc evaluate-models --logs DIR --split paper`` take as
it is:

- ``<scenario>_<speed>kmh[_seed<k>]-<key>/log.parquet``, ``summary.json``, ``run.png`` per run;
- ``summary.json``: ``command``, ``plant``, ``vehicle`` (name or null), ``controller``, ``solver``, ``estimator``,
  ``sensors`` (the sensor settings), ``seeds``, ``noise_stream`` (``run``: a noise stream per run, the
  default; ``seed``: one per seed), ``runs`` (per run ``scenario``, ``speed_kmh``, ``seed``, ``sensor_seed``
  (the seed of its noise stream),
  ``folder``, ``status``, ``passed``, ``reason``, ``state_estimate`` (estimator error against the plant) and
  ``n_steps``, ``cached``), ``complete`` (false when stopped by a signal or when runs could not run),
  ``n_complete`` (runs with a result), ``stopped`` (the signal or why runs could not run; null),
  ``wall_time`` [s], ``files`` (``["summary.json"]``: what it wrote at the folder's top).

Default manoeuvres (:data:`PAPER_RUNS`): the paper's training set (DLC 55 and 80 km/h, DLC-CA 55 km/h) and
test set (DLC 60 km/h, DLC-CA 60 km/h).

The controller of a collection run gives up only after :data:`COLLECT_MAX_FAILURES` failed solves in a row
(a closed-loop study keeps the solver default, 5). At the limit the data after the first failures are the
high-slip data the models need: with the default a run at the limit can end on a few iteration limits where
the car would have driven on to the end of the course.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from lmpcc.data.dataset import PAPER_TEST_RUNS, PAPER_TRAIN_RUNS, RunKey
from lmpcc.io import write_json
from lmpcc.simulation.spec import SCENARIOS, SimulationSpec

__all__ = ["COLLECT_MAX_FAILURES", "PAPER_RUNS", "collect", "format_table", "parse_runs"]

COLLECT_MAX_FAILURES = 40
"""Failed MPCC solves in a row before a collection run's controller gives up (module docstring)."""
PAPER_RUNS: tuple[RunKey, ...] = PAPER_TRAIN_RUNS + PAPER_TEST_RUNS
"""The paper's training and test manoeuvres."""


def parse_runs(items: Sequence[str]) -> tuple[RunKey, ...]:
    """``SCENARIO:SPEED_KMH`` items (e.g. ``dlc-ca:60``) as :class:`RunKey`; a malformed item, unknown
    scenario or speed outside the simulator's range is a ValueError naming it."""
    out = []
    for item in items:
        scen, sep, speed = str(item).partition(":")
        if not sep:
            raise ValueError(f"--runs {item!r} is invalid: expected SCENARIO:SPEED_KMH, e.g. dlc-ca:60")
        if scen not in SCENARIOS:
            raise ValueError(f"--runs {item!r} is invalid: scenario {scen!r}; allowed {', '.join(SCENARIOS)}")
        try:
            v = float(speed)
        except ValueError:
            raise ValueError(f"--runs {item!r} is invalid: speed {speed!r} is not a number (km/h)") from None
        SimulationSpec(scenario=scen, speed_kmh=v)  # range check with its own message
        out.append(RunKey(scen, v))
    if not out:
        raise ValueError("--runs: give at least one SCENARIO:SPEED_KMH")
    return tuple(out)


def _layout(spec: SimulationSpec) -> str:
    return f"{spec.scenario}_{spec.speed_kmh:g}kmh_seed{spec.seed}"


def _row(rec: Any, out: Path) -> dict[str, Any]:
    spec = rec.spec
    row: dict[str, Any] = {"scenario": spec.scenario, "speed_kmh": spec.speed_kmh, "seed": spec.seed,
                           "sensor_seed": spec.sensor_seed,
                           "folder": os.path.relpath(rec.folder, out) if rec.folder is not None else None,
                           "cached": rec.state == "cached"}
    s = rec.result
    if not rec.complete or s is None:
        row.update(status="error" if rec.state == "error" else rec.state, passed=False,
                   reason=rec.error or rec.state, state_estimate=None, n_steps=0)
        return row
    row.update(
        status=s["status"],
        passed=bool(s["passed"]),
        reason=s["reason"],
        state_estimate=s.get("state_estimate"),
        n_steps=int((s.get("metrics") or {}).get("n_steps") or 0),
    )
    return row


def collect(
    out: str | Path,
    runs: Sequence[RunKey] = PAPER_RUNS,
    *,
    base: SimulationSpec | None = None,
    seeds: Sequence[int] = (0,),
    jobs: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = True,
    log: Any = None,
    figures: bool = True,
    tracker: Any = None,
    noise_stream: str = "run",
) -> dict[str, Any]:
    """Run every manoeuvre of ``runs`` at every seed with the settings of ``base`` (controller, plant,
    solver, sensors, estimator; its scenario, speed, seed and noise stream are replaced) and write the data folder
    ``out`` (module docstring). Returns the summary. ``figures``: a ``run.png`` per run; ``tracker``
    (:class:`lmpcc.study.progress.RunTracker`): told of the runs expected and of each as it ends.
    ``noise_stream``: ``"run"`` (default) gives every run its own sensor-noise stream, derived from its seed,
    manoeuvre and speed (:func:`lmpcc.sim.sensors.run_noise_seed`), as separate drives of a test vehicle
    have; ``"seed"`` gives every run of a seed the same stream, so that the test runs would repeat the
    training runs' noise draw for draw (docs/results.md, "Mismatch models over sensor seeds")."""
    from lmpcc.output_folder import OutputFolder
    from lmpcc.study.cache import RunCache
    from lmpcc.study.runner import Runner
    from lmpcc.study.tasks import simulate_task, simulate_task_without_figure

    base = SimulationSpec(max_failures=COLLECT_MAX_FAILURES) if base is None else base
    from lmpcc.sim.sensors import NOISE_STREAMS

    if noise_stream not in NOISE_STREAMS:
        raise ValueError(f"--noise-stream = {noise_stream!r} is invalid: allowed {', '.join(map(repr, NOISE_STREAMS))}")
    seeds = sorted({int(s) for s in seeds})
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds = {seeds!r} is invalid: expected integers >= 0")
    if jobs is not None and jobs < 1:
        raise ValueError(f"--jobs = {jobs!r} is invalid: must be >= 1")

    out = Path(out)
    specs = [replace(base, scenario=k.scenario, speed_kmh=k.speed_kmh, seed=s, noise_stream=noise_stream)
             for k in runs for s in seeds]
    wall0 = time.perf_counter()
    runner = Runner(RunCache(out, layout=_layout), jobs=int(jobs or os.cpu_count() or 1), scheduler=scheduler,
                    force=force, progress=progress, desc="collect", log=log, tracker=tracker)
    if tracker is not None:
        tracker.expect(len(specs))
    # the folder is checked (a summary.json there must be a collection's) and locked before any run
    with OutputFolder(out, "collect", whole=False):
        with runner:
            records = runner.run(specs, simulate_task if figures else simulate_task_without_figure)
        return _summary(out, base, seeds, records, runner, wall0, noise_stream)


def _summary(out: Path, base: SimulationSpec, seeds: list[int], records: list[Any], runner: Any,
             wall0: float, noise_stream: str) -> dict[str, Any]:
    """The collection's summary.json (module docstring), written to ``out``."""
    from lmpcc import interrupt
    from lmpcc.sim.vehicles import vehicle_label

    rows = [_row(rec, out) for rec in records]
    stopped = interrupt.signal_name(runner.interrupted) or runner.lost
    summary = {
        "command": "collect",
        "plant": base.plant,
        "vehicle": vehicle_label(base.vehicle),
        "controller": base.controller,
        "solver": base.solver,
        "estimator": base.estimator,
        "sensors": _sensor_dict(base),
        "seeds": seeds,
        "noise_stream": noise_stream,
        "runs": rows,
        "complete": all(r["status"] not in ("interrupted", "not_run") for r in rows),
        "n_complete": sum(1 for rec in records if rec.complete),
        "stopped": stopped,
        "wall_time": time.perf_counter() - wall0,
        "files": ["summary.json"],
    }
    write_json(out / "summary.json", summary)
    return summary


def _sensor_dict(spec: SimulationSpec) -> dict[str, Any]:
    from lmpcc.sim.sensors import SensorParams

    return (spec.sensors if spec.sensors is not None else SensorParams()).to_dict()


def format_table(summary: dict[str, Any]) -> str:
    """The collection as a text table: a line per run with its status and the state estimate's v_y error."""
    lines = [f"{'run':40s} {'status':16s} {'passed':>6s} {'v_y est. RMS':>13s}  reason", "-" * 90]
    for r in summary["runs"]:
        est = r.get("state_estimate") or {}
        vy = est.get("vy_rms")
        lines.append(
            f"{r['folder']!s:40s} {r['status']:16s} {r['passed']!s:>6s} "
            f"{'-' if vy is None else f'{1e3 * vy:9.1f} mm/s':>13s}  {r['reason']}"
        )
    return "\n".join(lines)
