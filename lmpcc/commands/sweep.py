"""``lmpcc sweep``: the highest entry speed at which each controller passes a scenario.

Example::

    lmpcc sweep --scenario dlc dlc-ca --controller mpcc oracle --speeds 50:80:5 --bisect --out runs/sweep

The sweep, its run cache and summary.json's keys are :mod:`lmpcc.study.sweep`'s. SIGINT / SIGTERM stop the
workers, write the partial summary (``complete`` false) and exit 130 / 143; runs that could not run (a
cluster that lost its workers) exit 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lmpcc.commands.arguments import (
    add_model_arguments,
    add_plant_and_solver_arguments,
    arg_type,
    sensors_from_args,
    vehicle_from_args,
)
from lmpcc.simulation import CONTROLLERS, PLANTS, SCENARIOS, SimulationSpec
from lmpcc.study.sweep import MAX_RUNS_WITHOUT_YES, format_table, parse_seeds, parse_speeds, run_sweep

__all__ = ["base_spec", "register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="highest entry speed each controller passes, over a speed range (parallel runs)",
        description=(
            "Run a speed range for each scenario and controller in parallel processes (or on a Dask cluster, "
            "--scheduler) and report the highest passing speed (table.txt and summary.json in --out; keys in "
            "lmpcc.study.sweep). Runs already complete in --out with the same spec are reused."
        ),
    )
    p.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=["dlc"], help="course(s)")
    p.add_argument("--controller", nargs="+", choices=CONTROLLERS, default=["mpcc"], help="controller(s)")
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    p.add_argument(
        "--speeds",
        type=arg_type(parse_speeds),
        default=parse_speeds("50:80:5"),
        help="entry speeds [km/h]: LOW:HIGH:STEP (inclusive) or a comma list (default: 50:80:5)",
    )
    p.add_argument(
        "--bisect", action="store_true", help="refine the limit between the last pass and first failure"
    )
    p.add_argument("--resolution", type=float, default=1.0, help="bisection resolution [km/h] (default: 1)")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes, >= 1 (default: all cores)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run on an existing Dask cluster, e.g. tcp://HOST:8786 ('dask scheduler', 'dask worker ADDRESS'); "
        "results come back here and are written to --out (default: local processes)",
    )
    p.add_argument("--figures", action="store_true",
                   help="draw every run's run.png (default: none; drawing takes about as long as a run's solves)")
    p.add_argument("--force", action="store_true", help="redo runs already complete in --out")
    p.add_argument("--yes", action="store_true", help=f"run grids of more than {MAX_RUNS_WITHOUT_YES} runs")
    seed = p.add_mutually_exclusive_group()
    seed.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default: 0)")
    seed.add_argument(
        "--seeds",
        type=arg_type(parse_seeds),
        default=None,
        help="several sensor-noise seeds, e.g. 0,1,2 or 0:4: every speed runs at each, the limit is "
        "reported per seed and as min / median / max",
    )
    p.add_argument("--t-max", type=float, default=None, help="simulated-time limit per run [s]")
    add_plant_and_solver_arguments(p)
    add_model_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def base_spec(args: argparse.Namespace) -> SimulationSpec:
    """Every run's settings from the options; its scenario and controller are the grid's first (the
    obstacle course when ``--detection-range`` is given, the L-MPCC when ``--model`` is), the others are
    replaced run by run."""
    scenario = "dlc-ca" if args.detection_range is not None and "dlc-ca" in args.scenario else args.scenario[0]
    return SimulationSpec(
        scenario=scenario,
        controller="lmpcc" if args.model is not None else args.controller[0],
        plant=args.plant,
        t_max=args.t_max,
        mu=args.mu,
        solver=args.solver,
        detection_range=args.detection_range,
        sensors=sensors_from_args(args),
        estimator=args.estimator,
        model=None if args.model is None else str(args.model),
        export=args.export,
        variance=args.variance,
        codegen=args.codegen,
        figure=args.figures,
        max_failures=args.max_failures,
        vehicle=vehicle_from_args(args),
        time_budget_ms=args.time_budget,
    )


def run(args: argparse.Namespace) -> int:
    from lmpcc import interrupt

    with interrupt.stop_on_signals():
        summary = run_sweep(
            base_spec(args),
            args.speeds,
            scenarios=args.scenario,
            controllers=args.controller,
            seeds=args.seeds if args.seeds is not None else args.seed,
            bisect=args.bisect,
            resolution=args.resolution,
            jobs=args.jobs,
            out=args.out,
            progress=not args.no_progress,
            scheduler=args.scheduler,
            force=args.force,
            yes=args.yes,
            log=lambda text: print(f"lmpcc sweep: {text}", file=sys.stderr, flush=True),
        )
        print(format_table(summary))
        print(f"wrote {args.out / 'summary.json'}")
    if not summary["complete"]:
        if interrupt.requested() is None:  # not stopped by a signal: runs could not run (a lost cluster)
            print(f"lmpcc sweep: incomplete: {summary['stopped']}", file=sys.stderr)
            return 1
        return interrupt.exit_code() or 130
    return 0
