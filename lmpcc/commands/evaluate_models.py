"""``lmpcc evaluate-models``: test a trained mismatch model (``lmpcc train``) on run logs, against the truth.

The metrics (true-mismatch RMS at the state estimate beside the measured-target RMS, predictive density,
coverage), the figures and summary.json's keys are :mod:`lmpcc.learn.evaluation`'s. ``--out`` (default
``<model>/evaluation``) is replaced as a whole and must be new, empty or an earlier evaluation's; logs that
record another vehicle than the model's are refused.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from lmpcc.commands.arguments import add_log_arguments
from lmpcc.data.targets import STATE_SOURCES
from lmpcc.io import write_json
from lmpcc.learn import MismatchModel, collect_logs
from lmpcc.learn.evaluation import (
    check_logs_vehicle,
    evaluate_logs,
    evaluation_summary,
    format_number,
    format_table,
    plot_runs,
)

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate-models",
        help="test RMSE, mean predictive log density and 2-sigma coverage of a trained mismatch model",
        description="Evaluate a model directory written by 'lmpcc train' on run logs; prints a table per "
        "channel and writes summary.json (keys in lmpcc.learn.evaluation).",
    )
    p.add_argument("--model", required=True, metavar="DIR", help="model directory written by 'lmpcc train'")
    add_log_arguments(p)
    p.add_argument("--state", choices=STATE_SOURCES, default="smoothed",
                   help="state estimate of the evaluation targets and features (the same for every model): "
                        "smoothed (default), logged (the causal estimate the controller had), measured")
    p.add_argument("--no-figures", action="store_true", help="skip the per-run mismatch figures")
    p.add_argument("--out", metavar="DIR", help="output directory (default <model>/evaluation)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lmpcc.output_folder import OutputFolder
    from lmpcc.path_checks import check_input_dir

    wall0 = time.perf_counter()
    check_input_dir(args.model, "--model")
    model = MismatchModel.load(args.model)
    out = Path(args.out) if args.out else Path(args.model) / "evaluation"
    paths = collect_logs(args.logs)
    check_logs_vehicle(model, paths)
    with OutputFolder(out, "evaluate-models") as folder:
        return _run(args, model, paths, folder, out, wall0)


def _run(args: argparse.Namespace, model: MismatchModel, paths: list[Path], folder: Any, out: Path,
         wall0: float) -> int:
    metrics, ds = evaluate_logs(model, paths, state=args.state, split=args.split, signals=args.signals)
    print(f"lmpcc evaluate-models: {model.spec.model} ({model.spec.kernel}) from {args.model} on {len(ds)} rows "
          f"of {len(set(ds.run.tolist()))} run(s) ({args.signals} signals)")
    print(format_table(metrics))
    at_truth = {c: m["at_true_state"] for c, m in metrics.items() if m.get("at_true_state")}
    if at_truth:
        f = format_number
        print("at the plant's true state (the learned function, without the estimate's error): " + ", ".join(
            f"{c} {f(v['rms_nominal'], '.4g')} -> {f(v['rmse'], '.4g')} ({f(v['reduction_pct'], '.1f')} %)"
            for c, v in at_truth.items()))
    with folder.replace() as tmp:  # the old evaluation's files are replaced together, or not at all
        figures = [] if args.no_figures else plot_runs(model, ds, tmp)
        write_json(tmp / "summary.json", evaluation_summary(
            model, args.model, paths, ds, metrics, figures, split=args.split, signals=args.signals, state=args.state,
            wall_time=time.perf_counter() - wall0))
    print(f"lmpcc evaluate-models: wrote {out / 'summary.json'}")
    return 0
