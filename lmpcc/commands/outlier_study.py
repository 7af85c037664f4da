"""``lmpcc outlier-study``: how the learned means of the GP and the STP degrade as the bearings' outliers grow.

Example::

    lmpcc outlier-study --logs data/paper --split paper --rates 0,5,10,20 --out results/outliers
    lmpcc outlier-study --logs data/paper --models gp --likelihoods gaussian student-t logistic contaminated \
        --out results/outlier-likelihoods

The study (injected outliers, the variants, the scoring against the true mismatch) and summary.json's keys
are :mod:`lmpcc.study.outlier_study`'s.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from lmpcc.data.log import read_log
from lmpcc.data.targets import TARGET_NAMES
from lmpcc.io import write_json
from lmpcc.learn import INITS, LIKELIHOODS, MODEL_KINDS, collect_logs
from lmpcc.study.outlier_study import format_table, outlier_study, parse_rates, plot

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "outlier-study",
        help="true-mismatch RMS of GP and STP (and of likelihood families) as the bearing outlier rate grows "
             "(0, 5, 10, 20 %%)",
        description=__doc__.split("\n\n")[0] + " Keys of summary.json in lmpcc.study.outlier_study.",
    )
    p.add_argument("--logs", nargs="+", required=True, metavar="PATH", help="simulated run logs or folders")
    p.add_argument("--split", choices=("paper",), default="paper", help="train/test runs (the paper's)")
    p.add_argument("--rates", default="0,5,10,20", help="bearing outlier rates [%%] (default 0,5,10,20)")
    p.add_argument("--models", nargs="+", choices=MODEL_KINDS, default=["gp", "stp"], help="models (default gp stp)")
    p.add_argument("--likelihoods", nargs="+", choices=LIKELIHOODS, default=[], metavar="NAME",
                   help="likelihood families to compare, each a GP + that likelihood + Laplace "
                        f"({', '.join(LIKELIHOODS)}; default none); a family that repeats a model is trained once")
    p.add_argument("--channels", nargs="+", choices=TARGET_NAMES, default=list(TARGET_NAMES),
                   help="mismatch channels (default all)")
    p.add_argument("--n-dict", type=int, default=300, help="dictionary size per channel (default 300)")
    p.add_argument("--max-iter", type=int, default=100, help="optimiser iterations (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the injected noise (default 0)")
    p.add_argument("--init", choices=INITS, default="default",
                   help="Student-t start (as lmpcc train --init): default, gp or both")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lmpcc.output_folder import OutputFolder

    rates = parse_rates(args.rates)
    with OutputFolder(args.out, "outlier-study") as folder:
        return _run(args, rates, folder)


def _run(args: argparse.Namespace, rates: list[float], folder: Any) -> int:
    paths = collect_logs(args.logs)
    logs = [read_log(p) for p in paths]
    wall0 = time.perf_counter()
    print(f"lmpcc outlier-study: {len(logs)} logs, rates {[round(100 * r) for r in rates]} %, models {args.models}"
          + (f", likelihoods {args.likelihoods}" if args.likelihoods else ""))
    summary = outlier_study(logs, [str(p) for p in paths], rates=rates, models=args.models,
                            likelihoods=args.likelihoods, channels=args.channels, seed=args.seed,
                            init=args.init, n_dict=args.n_dict, max_iter=args.max_iter)
    summary = {"command": "outlier-study", "logs": [str(p) for p in paths], **summary,
               "figure": "outliers.png", "files": ["outliers.png", "summary.json"],
               "wall_time": time.perf_counter() - wall0}
    with folder.replace() as tmp:  # the old study's files are replaced together, or not at all
        plot(summary, tmp / "outliers.png")
        write_json(tmp / "summary.json", summary)
    print(format_table(summary))
    for kind, rise in summary["rise"].items():
        print(f"  rise {kind}: " + ", ".join(f"{c} {v:+.4g}" for c, v in rise.items()))
    print(f"lmpcc outlier-study: wrote {args.out}")
    return 0
