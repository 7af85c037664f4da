"""Runner tasks (:mod:`lmpcc.study.runner`): top-level functions ``spec -> TaskOutput`` that any worker can run."""

from __future__ import annotations

import tempfile
from pathlib import Path

from lmpcc.simulation.runs import simulate_run, write_run
from lmpcc.simulation.spec import SimulationSpec
from lmpcc.study.cache import TaskOutput

__all__ = ["simulate_task"]


def simulate_task(spec: SimulationSpec) -> TaskOutput:
    """One closed-loop run (:func:`lmpcc.simulation.runs.simulate_run`) as a runner task: the run is written to
    a temporary folder on whichever machine runs it, and its files come back as bytes with the summary."""
    with tempfile.TemporaryDirectory(prefix="lmpcc-run-") as tmp:
        run = simulate_run(spec, progress=False)
        write_run(Path(tmp), run, spec, figure=True)
        files = {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir()) if p.is_file()}
    return TaskOutput(result=run.summary, files=files)
