"""Closed-loop runs from a spec: what to run, the plant and controller it names, the run and its folder.

::

    from lmpcc.simulation import SimulationSpec, simulate

    summary = simulate(SimulationSpec(scenario="dlc-ca", speed_kmh=65, controller="lmpcc",
                                      model="models/stp", solver="rti"), out="runs/stp65")
    print(summary["passed"], summary["metrics"]["peak_sideslip"])

- :mod:`lmpcc.simulation.spec`: :class:`SimulationSpec` and the names it takes;
- :mod:`lmpcc.simulation.plants`: :func:`make_plant`;
- :mod:`lmpcc.simulation.controllers`: :func:`make_controller` and the fast path's sizing
  (:func:`fast_path_edge_slots`, :func:`mpcc_params`);
- :mod:`lmpcc.simulation.controller_pool`: the built controllers a process keeps per NLP structure, so the
  runs of a sweep build each structure once;
- :mod:`lmpcc.simulation.runs`: :func:`simulate` (summary, run folder), :func:`simulate_run` (in memory),
  :func:`write_run`; summary.json's keys (:func:`lmpcc.study.tasks.simulate_task` runs them for the study
  runner);
- :mod:`lmpcc.simulation.plot`: :func:`plot_run`.
"""

from lmpcc.simulation.controllers import fast_path_edge_slots, make_controller, mpcc_params
from lmpcc.simulation.plants import make_plant
from lmpcc.simulation.plot import plot_run
from lmpcc.simulation.runs import SimulatedRun, simulate, simulate_run, write_run
from lmpcc.simulation.spec import (
    CONTROLLERS,
    PLANTS,
    SCENARIOS,
    SOLVER_CHOICES,
    SPEED_RANGE_KMH,
    SimulationSpec,
    check_speed,
)

__all__ = [
    "CONTROLLERS",
    "PLANTS",
    "SCENARIOS",
    "SOLVER_CHOICES",
    "SPEED_RANGE_KMH",
    "SimulatedRun",
    "SimulationSpec",
    "check_speed",
    "fast_path_edge_slots",
    "make_controller",
    "make_plant",
    "mpcc_params",
    "plot_run",
    "simulate",
    "simulate_run",
    "write_run",
]
