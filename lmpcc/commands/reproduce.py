"""``lmpcc reproduce``: the paper's study in one command, as a graph of cached stages.

Example::

    lmpcc reproduce --quick --out results/quick                       # the full study's questions, minutes
    lmpcc reproduce --seeds 0,1,2 --out results/full                    # the full study (IPOPT)
    lmpcc reproduce --plant commonroad --out results/commonroad      # trained on the commonroad plant
    lmpcc reproduce --vehicle bmw320i --out results/hf-bmw            # the high-fidelity plant as the BMW
    lmpcc reproduce --plant commonroad --models results/hf-bmw --out results/transfer

The study (stages, outputs, summary.json's keys) is :mod:`lmpcc.study.reproduce`'s, its settings
:mod:`lmpcc.study.settings`'. SIGINT / SIGTERM stop the study after the run(s) in flight (exit 130 / 143) and a
rerun of the same command continues.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from lmpcc.commands.arguments import add_vehicle_argument, arg_type, vehicle_from_args
from lmpcc.simulation.spec import PLANTS, SOLVER_CHOICES
from lmpcc.study.reference import DEFAULT_REFERENCE
from lmpcc.study.reproduce import reproduce
from lmpcc.study.settings import FULL, QUICK, StudySettings
from lmpcc.study.sweep import parse_seeds, parse_speeds

__all__ = ["parse_window", "register", "run", "settings_from_args"]


def parse_window(text: str) -> tuple[float, float]:
    """``"64:74"`` -> (64.0, 74.0) [km/h]."""
    try:
        lo, hi = (float(p) for p in text.split(":"))
    except ValueError:
        raise ValueError(f"--window = {text!r} is invalid: expected LOW:HIGH in km/h, e.g. 64:74") from None
    if not lo < hi:
        raise ValueError(f"--window = {text!r} is invalid: expected LOW < HIGH")
    return lo, hi


def settings_from_args(args: argparse.Namespace) -> StudySettings:
    """:data:`FULL` or :data:`QUICK` with the command line's overrides."""
    base = QUICK if args.quick else FULL
    changes: dict[str, Any] = {"plant": args.plant}
    if args.seeds is not None:
        changes["seeds"] = tuple(parse_seeds(args.seeds))
    if args.solver is not None:
        changes["solver"] = args.solver
    if getattr(args, "collect_solver", None) is not None:
        changes["collect_solver"] = args.collect_solver
    if args.speeds is not None and args.window is not None:
        raise ValueError("--speeds and --window are exclusive: a grid to bisect, or a window to search")
    if args.speeds is not None:  # the grid search, as the full study's
        changes.update(sweep_speeds_kmh=tuple(args.speeds), window_kmh=None, start_kmh=())
    if args.window is not None:
        lo, hi = args.window
        changes.update(window_kmh=(lo, hi), start_kmh=tuple((k, v) for k, v in base.start_kmh if lo <= v <= hi))
    if args.resolution is not None:
        changes["resolution_kmh"] = args.resolution
    if args.vehicle is not None:
        changes["vehicle"] = vehicle_from_args(args)
    if getattr(args, "no_ablations", False):
        changes["ablations"] = False
    for name in ("t_max", "n_dict", "max_iter"):
        if getattr(args, name, None) is not None:
            changes[name] = getattr(args, name)
    return dataclasses.replace(base, **changes)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="the paper's study in one command: collect, train GP + STP, evaluate, closed loop, sweeps, report",
        description=("Run the paper's study as cached stages in --out and write fig1.png, mismatch.png, "
                     "limits.png, results.md/.csv, report.md and summary.json (keys in "
                     "lmpcc.study.reproduce). A rerun reuses every stage still valid; an interrupted "
                     "study resumes."),
    )
    p.add_argument("--out", type=Path, required=True, help="study folder")
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    add_vehicle_argument(p)
    p.add_argument("--models", type=Path, default=None, metavar="FROM_DIR",
                   help="use the GP and STP of another study (its --out, or a folder with gp/ and stp/) "
                        "instead of training: e.g. high-fidelity models on --plant commonroad")
    p.add_argument("--quick", action="store_true",
                   help="the full study's questions with the fewest runs (lmpcc.study.settings.QUICK): 3 seeds, "
                        "rti, the DLC-CA limits searched at 1 km/h inside 64-74 km/h, the closed loops and "
                        "ablations at the critical speed; no DLC sweeps, oracle or 65 km/h case")
    p.add_argument("--seeds", default=None, help="sensor-noise seeds of the sweeps, e.g. 0,1,2 (default: 0,1,2)")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default=None,
                   help="MPCC solver of the sweeps and closed-loop runs (default rti, the fast path; ipopt: the paper's solver)")
    p.add_argument("--collect-solver", choices=SOLVER_CHOICES, default=None,
                   help="solver of the baseline MPCC that collects the training and test logs (default ipopt)")
    p.add_argument("--speeds", type=arg_type(parse_speeds), default=None, metavar="GRID",
                   help="the sweeps' speed grid in km/h, bisected, e.g. 60:75:5 or 60,65,70 (default 60:75:5; "
                        "replaces --quick's window)")
    p.add_argument("--window", type=arg_type(parse_window), default=None, metavar="LOW:HIGH",
                   help="search each DLC-CA limit inside this window in km/h instead of bisecting a grid "
                        "(--quick: 64:74)")
    p.add_argument("--resolution", type=float, default=None, metavar="KMH",
                   help="bisection resolution of the sweeps in km/h (default 1)")
    p.add_argument("--n-dict", type=int, default=None, metavar="N",
                   help="dictionary points per channel of the GP and the STP (default 300)")
    p.add_argument("--max-iter", type=int, default=None, metavar="N",
                   help="optimiser iterations of the model fits (default 100)")
    p.add_argument("--t-max", type=float, default=None, metavar="S",
                   help="end every run after S simulated seconds: a smoke test of the whole pipeline in about a "
                        "minute (e.g. --quick --speeds 65 --t-max 2 --n-dict 20 --max-iter 5); its numbers mean "
                        "nothing (default: each run drives the whole course)")
    p.add_argument("--no-ablations", action="store_true",
                   help="leave out the closed loops of each L-MPCC with its mean only and its variance cost only")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the closed-loop runs on an existing Dask cluster (tcp://HOST:8786)")
    p.add_argument("--redo", nargs="+", default=[], metavar="STAGE",
                   help="redo these stages even when cached (e.g. train-stp; '*' for all); their runs "
                        "stay cached")
    p.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE, metavar="FILE",
                   help="the Markdown file whose full-study verdict block report.md compares with "
                        "(default: docs/results.md)")
    p.add_argument("--no-progress", action="store_true",
                   help="hide the progress lines (runs done / total, time left); the stage lines stay")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lmpcc import interrupt

    settings = settings_from_args(args)
    summary = reproduce(args.out, settings, quick=args.quick, models_from=args.models, jobs=args.jobs,
                        scheduler=args.scheduler, redo=args.redo, progress=not args.no_progress,
                        reference=args.reference)
    if not summary["complete"]:
        print(f"lmpcc reproduce: stopped ({summary['reason']}); rerun the same command to resume", file=sys.stderr)
        return interrupt.exit_code() or 1  # not a signal: a stage could not complete (a lost cluster)
    print((args.out / "results.md").read_text())
    print(f"lmpcc reproduce: wrote {args.out} in {summary['wall_time']:.0f} s")
    return 0
