"""``lmpcc compare-models``: nominal single-track model against the plants (being built)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare-models",
        help="compare the nominal single-track model with the plants in steady state and step steer",
        description="Compare the nominal single-track model with the plants in steady state and step steer.",
    )
    p.add_argument("--speed", type=float, required=True, help="test speed [km/h]")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    raise ValueError("compare-models needs the plants of lmpcc.sim, which are not available yet")
