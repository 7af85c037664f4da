"""``lmpcc compare-models``: where the nominal single-track model agrees with the plants, and where not.

The manoeuvres (steady-state circle, step steer), the figure and summary.json's keys are
:mod:`lmpcc.study.compare_models`'.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lmpcc.config import check_range
from lmpcc.study.compare_models import DEFAULT_OUT, FIGURE_NAME, PLANTS, compare_models

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare-models",
        help="compare the nominal single-track model with the plants (steady-state circle, step steer)",
        description=(
            "Drive the nominal single-track model and each plant through a constant-speed steady-state circle "
            "(a_y from 0.1 g up to the plant's limit, found by a closed-loop driver) and a step steer at the "
            "chosen speed; print where they agree and diverge (axle lateral forces, yaw rate, slip angles, "
            "step-steer yaw-rate peak, overshoot and rise time) and write a figure and summary.json."
        ),
    )
    p.add_argument("--speed", type=float, required=True, help="test speed [km/h]")
    p.add_argument("--plant", choices=(*PLANTS, "all"), default="highfidelity",
                   help="plant to compare with (default: highfidelity; commonroad is slow)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default: {DEFAULT_OUT})")
    p.add_argument("--mu", type=float, default=None, help="road friction for plant and model (default: nominal)")
    p.add_argument("--tyre", choices=("smooth", "exact"), default="smooth",
                   help="nominal Fiala form (default: smooth, the optimiser's)")
    p.add_argument("--ay-step", type=float, default=0.1, help="spacing of the steady-state levels [g] (default 0.1)")
    p.add_argument("--hold-time", type=float, default=3.0, help="time per steady-state level [s] (default 3)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_range("compare-models", "speed", args.speed, 10.0, 200.0, high_open=False, unit="km/h")
    plants = PLANTS if args.plant == "all" else (args.plant,)
    summary = compare_models(
        args.speed / 3.6, plants, args.out, progress=not args.no_progress, mu=args.mu, tyre=args.tyre,
        ay_step_g=args.ay_step, hold_time=args.hold_time,
    )
    print(summary["report"])
    print(f"\nwrote {Path(args.out) / FIGURE_NAME} and {Path(args.out) / 'summary.json'}")
    return 0


