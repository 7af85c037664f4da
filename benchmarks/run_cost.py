"""Where a closed-loop run's wall time goes: imports, NLP build, solves, metrics, figure, in one process.

Run from the repository root (about 2-4 minutes; not part of the tests)::

    PYTHONPATH=. python benchmarks/run_cost.py --out /tmp/run_cost
    PYTHONPATH=. python benchmarks/run_cost.py --out /tmp/run_cost --no-codegen --no-reuse   # the old path

Set-up: ``lmpcc simulate``'s run (:func:`lmpcc.simulation.simulate`, the library's own code path) of DLC-CA
with the fast path (``rti``), sensor seed 0, for the baseline MPCC and the L-MPCC+STP
(``tests/data/closed_loop/stp``), at each of ``--speeds`` (default 65 then 64 km/h) one after the other in
this process, so the second run shows what reusing the built controller saves
(:mod:`lmpcc.simulation.controller_pool`). The parts are timed by wrapping the functions the run calls; the
run itself is unchanged. Then the last speed runs once more with a controller built afresh
(``reuse=False``) and its commands and true states are compared bit for bit with the reused run's.

Threads are pinned to one before numpy and CasADi are imported. The machine may be shared: the load
average before and after is recorded; compare parts within one process rather than across machines.

``summary.json`` (in ``--out``) keys:
    config        speeds_kmh, codegen ("auto" | true | false), reuse, figure, scenario, solver, seed
    imports_s     importing lmpcc.simulation and the control stack (casadi, torch, the NLP code) [s]
    load          1-minute load average before and after
    runs          per controller (``mpcc``, ``lmpcc``) a list, one per speed, of: speed_kmh, status, passed,
                  steps, total_s (the whole ``simulate`` call), plant_and_scenario_s, controller_s (the
                  controller's construction: the L-MPCC's model load and export; 0 when reused),
                  nlp_build_s (the first reset: the NLP, its derivatives and solver, with codegen the compile
                  or the cached library's load; a reused controller's reset is only the run's start),
                  reused (the controller came from the pool), control_steps_s (every controller call:
                  projection, parameters, solve, diagnostics), solver_s (the solver calls alone, the log's
                  solve_time), plant_and_log_s (the rest of the closed loop: plant integration, track check,
                  log rows), metrics_s, figure_s, write_s (log.parquet, controller.arrow, summary.json),
                  other_s (total minus the parts above)
    check         per controller: speed_kmh, identical (the reused run's commands and true states equal a
                  fresh controller's, bit for bit), max_abs_command_diff, fresh_nlp_build_s
"""

from __future__ import annotations

import os
import sys
import time

# benchmarks/lmpcc.py is named like the package: keep this folder off the import path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STP = ROOT / "tests" / "data" / "closed_loop" / "stp"


class _Timer:
    """Accumulated wall time per part name, and wrappers that feed it."""

    def __init__(self) -> None:
        self.parts: dict[str, float] = {}

    def add(self, name: str, dt: float) -> None:
        self.parts[name] = self.parts.get(name, 0.0) + dt

    def wrap(self, module: Any, attr: str, name: str) -> None:
        fn = getattr(module, attr)

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.add(name, time.perf_counter() - t0)

        setattr(module, attr, timed)


class _TimedController:
    """A controller whose reset (the first one builds the NLP) and steps are timed; the rest passes through."""

    def __init__(self, controller: Any, timer: _Timer) -> None:
        self.__dict__["_inner"], self.__dict__["_timer"], self.__dict__["fresh"] = controller, timer, True

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._inner, name, value)

    def reset(self, scenario: Any, measurement: Any) -> None:
        t0 = time.perf_counter()
        self._inner.reset(scenario, measurement)
        self._timer.add("nlp_build_s", time.perf_counter() - t0)
        self._timer.parts["reused"] = not self.__dict__["fresh"]
        self.__dict__["fresh"] = False

    def solve(self, measurement: Any, t: float) -> Any:
        t0 = time.perf_counter()
        try:
            return self._inner.solve(measurement, t)
        finally:
            self._timer.add("control_steps_s", time.perf_counter() - t0)


def _instrument(timer: _Timer) -> None:
    """Wrap the functions a :func:`lmpcc.simulation.simulate` run calls (module docstring)."""
    import lmpcc.control.closed_loop as closed_loop
    import lmpcc.control.metrics as metrics
    import lmpcc.data.log as runlog
    import lmpcc.scenarios as scenarios
    import lmpcc.simulation.plot as plot
    import lmpcc.simulation.runs as runs

    for module, attr, name in ((runs, "make_plant", "plant_and_scenario_s"),
                               (scenarios, "get_scenario", "plant_and_scenario_s"),
                               (closed_loop, "run", "closed_loop_s"),
                               (metrics, "scenario_metrics", "metrics_s"),
                               (plot, "plot_run", "figure_s"),
                               (runlog, "write_log", "write_s"),
                               (runlog, "write_summary", "write_s")):
        timer.wrap(module, attr, name)
    import lmpcc.control.diagnostics as diagnostics

    timer.wrap(diagnostics, "write_controller_log", "write_s")
    build = runs.make_controller

    def make_controller(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        ctrl = build(*args, **kwargs)
        timer.add("controller_s", time.perf_counter() - t0)
        return _TimedController(ctrl, timer)

    runs.make_controller = make_controller


def _run(spec: Any, out: Path, timer: _Timer, reuse: bool) -> tuple[dict[str, Any], Any]:
    """One timed :func:`simulate` into ``out``: (its row of ``runs``, its log)."""
    from lmpcc.data.log import read_log
    from lmpcc.simulation import simulate

    timer.parts = {}
    t0 = time.perf_counter()
    summary = simulate(spec, out, progress=False, reuse=reuse)
    total = time.perf_counter() - t0
    p = dict(timer.parts)
    log = read_log(out / "log.parquet").frame
    solver = float(log["solve_time"].sum())
    loop = p.get("closed_loop_s", 0.0)
    row = {"speed_kmh": spec.speed_kmh, "status": summary["status"], "passed": summary["passed"], "steps": len(log),
           "total_s": total, "plant_and_scenario_s": p.get("plant_and_scenario_s", 0.0),
           "controller_s": p.get("controller_s", 0.0), "nlp_build_s": p.get("nlp_build_s", 0.0),
           "reused": bool(p.get("reused", False)), "control_steps_s": p.get("control_steps_s", 0.0),
           "solver_s": solver,
           "plant_and_log_s": loop - p.get("nlp_build_s", 0.0) - p.get("control_steps_s", 0.0),
           "metrics_s": p.get("metrics_s", 0.0), "figure_s": p.get("figure_s", 0.0), "write_s": p.get("write_s", 0.0)}
    row["other_s"] = total - sum(row[k] for k in ("plant_and_scenario_s", "controller_s", "metrics_s", "figure_s",
                                                   "write_s")) - loop
    return row, log


def _compare(a: Any, b: Any) -> tuple[bool, float]:
    import numpy as np

    cols = ["cmd_delta", "cmd_fx_front", "cmd_fx_rear"] + [c for c in a.columns if c.startswith("true_")]
    if len(a) != len(b):
        return False, float("inf")
    same = all(np.array_equal(a[c].to_numpy(float), b[c].to_numpy(float), equal_nan=True) for c in cols) \
        and list(a["status"]) == list(b["status"])
    diff = max(float(np.max(np.abs(a[c].to_numpy(float) - b[c].to_numpy(float)))) for c in cols[:3])
    return same, diff


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder for summary.json")
    p.add_argument("--speeds", type=float, nargs="+", default=[65.0, 64.0], help="entry speeds [km/h], in order")
    p.add_argument("--controllers", nargs="+", choices=["mpcc", "lmpcc"], default=["mpcc", "lmpcc"])
    cg = p.add_mutually_exclusive_group()
    cg.add_argument("--codegen", dest="codegen", action="store_const", const=True, default="auto")
    cg.add_argument("--no-codegen", dest="codegen", action="store_const", const=False)
    p.add_argument("--no-reuse", action="store_true", help="build every run's controller afresh")
    p.add_argument("--no-figure", action="store_true", help="do not draw run.png")
    p.add_argument("--no-check", action="store_true", help="skip the fresh rerun of the last speed")
    args = p.parse_args(argv)

    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    import lmpcc.control.learned  # noqa: F401  (the L-MPCC's stack: torch, the exports)
    import lmpcc.simulation  # noqa: F401
    from lmpcc.simulation import SimulationSpec

    imports = time.perf_counter() - t0
    timer = _Timer()
    _instrument(timer)
    config = {"speeds_kmh": args.speeds, "codegen": args.codegen, "reuse": not args.no_reuse,
              "figure": not args.no_figure, "scenario": "dlc-ca", "solver": "rti", "seed": 0}
    result: dict[str, Any] = {"config": config, "imports_s": imports, "runs": {}, "check": {}}
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lmpcc-run-cost-") as tmp:
        for name in args.controllers:
            model = str(STP) if name == "lmpcc" else None
            logs = []
            for i, v in enumerate(args.speeds):
                spec = SimulationSpec(scenario="dlc-ca", speed_kmh=v, controller=name, model=model, solver="rti",
                                      codegen=args.codegen, figure=not args.no_figure)
                row, log = _run(spec, Path(tmp) / f"{name}-{i}", timer, reuse=not args.no_reuse)
                logs.append(log)
                result["runs"].setdefault(name, []).append(row)
                print(f"{name} {v:g} km/h: " + ", ".join(f"{k} {row[k]:.2f}" for k in row if k.endswith("_s")),
                      flush=True)
            if not args.no_check:
                row, log = _run(spec, Path(tmp) / f"{name}-fresh", timer, reuse=False)
                same, diff = _compare(logs[-1], log)
                result["check"][name] = {"speed_kmh": spec.speed_kmh, "identical": same,
                                         "max_abs_command_diff": diff, "fresh_nlp_build_s": row["nlp_build_s"]}
                print(f"{name} {spec.speed_kmh:g} km/h afresh: identical {same} (max |d cmd| {diff:.3g}), "
                      f"build {row['nlp_build_s']:.2f} s", flush=True)
    result["load"] = {"before": load0, "after": os.getloadavg()[0]}
    (args.out / "summary.json").write_text(json.dumps(result, indent=1) + "\n")
    print(f"imports {imports:.2f} s; load {load0:.2f} -> {result['load']['after']:.2f}; wrote {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
