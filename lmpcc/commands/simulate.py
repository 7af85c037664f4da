"""``lmpcc simulate``: one closed-loop run of a controller on a plant through a scenario.

Example::

    lmpcc simulate --scenario dlc-ca --speed 60 --controller mpcc --plant highfidelity --out runs/ca60

The run and its folder (log.parquet, controller.arrow, summary.json, run.png; summary.json's keys) are
:mod:`lmpcc.simulation.runs`'.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from lmpcc.commands.arguments import (
    add_model_arguments,
    add_plant_and_solver_arguments,
    sensors_from_args,
    vehicle_from_args,
)
from lmpcc.simulation import CONTROLLERS, PLANTS, SCENARIOS, SimulationSpec, simulate

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="one closed-loop run of a controller on a plant through a scenario",
        description=(
            "Simulate one closed-loop run and write log.parquet, summary.json (keys in "
            "lmpcc.simulation.runs) and run.png to --out."
        ),
    )
    p.add_argument("--scenario", choices=SCENARIOS, default="dlc", help="course (default: dlc)")
    p.add_argument("--speed", type=float, required=True, help="entry speed [km/h]")
    p.add_argument("--controller", choices=CONTROLLERS, default="mpcc", help="controller (default: mpcc)")
    add_model_arguments(p)
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default: 0)")
    p.add_argument("--noise-stream", choices=("seed", "run"), default="seed",
                   help="seed: the seed's own noise stream, the same at every manoeuvre and speed (default); "
                        "run: a stream per seed, manoeuvre and speed, as lmpcc collect draws it")
    p.add_argument(
        "--t-max", type=float, default=None, help="simulated-time limit [s] (default: from the course)"
    )
    p.add_argument("--ts", type=float, default=0.05, help="controller sampling time [s] (default: 0.05)")
    add_plant_and_solver_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    spec = SimulationSpec(
        scenario=args.scenario,
        speed_kmh=args.speed,
        controller=args.controller,
        plant=args.plant,
        seed=args.seed,
        noise_stream=args.noise_stream,
        t_max=args.t_max,
        ts=args.ts,
        mu=args.mu,
        solver=args.solver,
        detection_range=args.detection_range,
        model=None if args.model is None else str(args.model),
        export=args.export,
        variance=args.variance,
        sensors=sensors_from_args(args),
        estimator=args.estimator,
        codegen=args.codegen,
        max_failures=args.max_failures,
        vehicle=vehicle_from_args(args),
        time_budget_ms=args.time_budget,
    )
    from lmpcc import interrupt
    from lmpcc.control.codegen import CodegenError

    try:
        with interrupt.stop_on_signals():
            summary = simulate(spec, args.out, progress=not args.no_progress)
    except CodegenError as exc:  # --codegen without a (working) compiler: one line, not a traceback
        print(f"lmpcc simulate: error: {exc}", file=sys.stderr)
        return 2
    m = summary["metrics"]
    tr = summary["track"]
    where = (
        ""
        if tr["passed"]
        else f"; left at x = {tr['x_first']} m ({tr['kind']} {tr['boundary']!r}, {tr['side']})"
    )
    print(
        f"{spec.controller} / {spec.plant} / {spec.scenario} @ {spec.speed_kmh:g} km/h: "
        f"{'PASSED' if summary['passed'] else 'FAILED'} [{summary['status']}: {summary['reason']}{where}]\n"
        f"  peak |beta| {math.degrees(m['peak_sideslip'] or 0.0):.2f} deg, peak |a_y| "
        f"{m['peak_lateral_acceleration'] or 0.0:.2f} m/s^2, "
        f"RMS e_con {m['rms_contouring_error'] or 0.0:.3f} m, "
        f"solve median/p95/max {1e3 * (m['solve_time_median'] or 0.0):.1f}/"
        f"{1e3 * (m['solve_time_p95'] or 0.0):.1f}/{1e3 * (m['solve_time_max'] or 0.0):.1f} ms, "
        f"fallbacks {m['n_fallbacks']}\n"
        f"  state estimate ({spec.estimator}): v_y RMS {1e3 * (summary['state_estimate']['vy_rms'] or 0.0):.1f} "
        f"mm/s (max {1e3 * (summary['state_estimate']['vy_max'] or 0.0):.1f}), r RMS "
        f"{1e3 * (summary['state_estimate']['r_rms'] or 0.0):.1f} mrad/s\n  wrote {args.out}"
    )
    if summary["status"] == "interrupted":
        return interrupt.exit_code() or 130
    return 0
