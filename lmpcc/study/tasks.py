"""Runner tasks (:mod:`lmpcc.study.runner`): top-level functions ``spec -> TaskOutput`` that any worker can run."""

from __future__ import annotations

import tempfile
from pathlib import Path

from lmpcc.simulation.runs import simulate_run, write_run
from lmpcc.simulation.spec import SimulationSpec
from lmpcc.study.cache import TaskOutput

__all__ = ["simulate_task", "simulate_task_without_figure"]


def simulate_task(spec: SimulationSpec, *, figure: bool | None = None) -> TaskOutput:
    """One closed-loop run (:func:`lmpcc.simulation.runs.simulate_run`) as a runner task: the run is written to
    a temporary folder on whichever machine runs it, and its files come back as bytes with the summary.
    ``figure``: draw ``run.png`` (None: as ``spec.figure`` says; seconds per run, so the study's sweeps and
    logs go without)."""
    with tempfile.TemporaryDirectory(prefix="lmpcc-run-") as tmp:
        run = simulate_run(spec, progress=False)
        write_run(Path(tmp), run, spec, figure=figure)
        files = {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir()) if p.is_file()}
    return TaskOutput(result=run.summary, files=files)


def simulate_task_without_figure(spec: SimulationSpec) -> TaskOutput:
    """:func:`simulate_task` without ``run.png``: the runs nobody looks at one by one (a study's sweeps and
    collected logs); the cache key is the spec's, so a run cached with its figure is reused as it is."""
    return simulate_task(spec, figure=False)
