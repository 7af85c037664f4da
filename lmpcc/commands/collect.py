"""``lmpcc collect``: drive the paper's training and test manoeuvres and write a data folder of run logs.

Example::

    lmpcc collect --out data/paper                       # the paper's 5 runs, baseline MPCC, high-fidelity plant
    lmpcc collect --runs dlc:55 dlc:65 dlc-ca:58 --plant commonroad --seeds 0,1 --out data/more

The collection, its folder and summary.json's keys are :mod:`lmpcc.study.collect`'s.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from lmpcc.commands.arguments import add_plant_and_solver_arguments
from lmpcc.simulation import CONTROLLERS, PLANTS, SimulationSpec
from lmpcc.study.collect import COLLECT_MAX_FAILURES, PAPER_RUNS, collect, format_table, parse_runs

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "collect",
        help="drive the paper's training and test manoeuvres (or --runs) and write a data folder of run logs",
        description=__doc__.split("\n\n")[0] + " Keys of summary.json in lmpcc.study.collect.",
    )
    p.add_argument("--runs", nargs="+", default=None, metavar="SCENARIO:KMH",
                   help="manoeuvres (default: the paper's dlc:55 dlc:80 dlc-ca:55 dlc:60 dlc-ca:60)")
    p.add_argument("--controller", choices=CONTROLLERS, default="mpcc", help="controller (default: the baseline mpcc)")
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    p.add_argument("--seeds", default="0", help="sensor-noise seeds, comma-separated (default 0)")
    p.add_argument("--noise-stream", choices=("run", "seed"), default="run",
                   help="run: every run its own sensor-noise stream from its seed, manoeuvre and speed (default); "
                        "seed: every run of a seed the same stream")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing Dask cluster (tcp://HOST:8786) instead of local processes")
    p.add_argument("--force", action="store_true", help="redo runs that are already in the folder")
    p.add_argument("--ts", type=float, default=0.05, help="controller sampling time [s] (default: 0.05)")
    add_plant_and_solver_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="data folder")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lmpcc.commands.arguments import sensors_from_args, vehicle_from_args
    from lmpcc.study.sweep import parse_seeds

    runs = parse_runs(args.runs) if args.runs is not None else PAPER_RUNS
    base = SimulationSpec(
        controller=args.controller,
        plant=args.plant,
        ts=args.ts,
        mu=args.mu,
        solver=args.solver,
        detection_range=None,
        sensors=sensors_from_args(args),
        estimator=args.estimator,
        codegen=args.codegen,
        max_failures=COLLECT_MAX_FAILURES if args.max_failures is None else args.max_failures,
        vehicle=vehicle_from_args(args),
        time_budget_ms=args.time_budget,
    )
    if args.detection_range is not None:
        base = replace(base, scenario="dlc-ca", detection_range=args.detection_range)
        if any(k.scenario != "dlc-ca" for k in runs):
            raise ValueError("--detection-range is invalid here: it applies to dlc-ca only, and --runs has dlc runs")
    import sys

    from lmpcc import interrupt

    with interrupt.stop_on_signals():
        summary = collect(args.out, runs, base=base, seeds=parse_seeds(args.seeds), jobs=args.jobs,
                          scheduler=args.scheduler, force=args.force, progress=not args.no_progress,
                          noise_stream=args.noise_stream,
                          log=lambda text: print(f"lmpcc collect: {text}", file=sys.stderr, flush=True))
    print(format_table(summary))
    n, done = len(summary["runs"]), summary["n_complete"]
    if summary["complete"]:
        print(f"lmpcc collect: wrote {args.out} ({n} runs) in {summary['wall_time']:.0f} s")
        return 0
    print(f"lmpcc collect: INCOMPLETE: {done} of {n} runs complete in {args.out} ({summary['stopped']}); "
          "rerun the same command to continue", file=sys.stderr)
    return interrupt.exit_code() or 1
