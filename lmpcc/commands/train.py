"""``lmpcc train``: fit one probabilistic model per mismatch channel from run logs and save it.

Pipeline (:func:`lmpcc.learn.pipeline.train_from_logs`): logs -> :class:`~lmpcc.data.dataset.MismatchDataset`
(targets dF_y,F, dF_y,R, dr and features z, :mod:`lmpcc.data`) -> per channel a dictionary of at most
``--n-dict`` points -> one model per channel (:mod:`lmpcc.learn.training`; the kinds, likelihoods and kernel
expressions in :mod:`lmpcc.learn.spec`) -> the model folder (:mod:`lmpcc.learn.model_folder`) and its
summary.json (keys in :mod:`lmpcc.learn.pipeline`).

A failed channel makes ``train`` exit 1 unless ``--allow-failed``. ``--out`` must be new, empty or a model
folder an earlier ``train`` wrote; the model folder and its summary.json replace it together, so Ctrl-C (exit
130, SIGTERM 143), an error or a full disk leave the old folder as it was.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from lmpcc.commands.arguments import add_log_arguments
from lmpcc.data.dataset import DICTIONARY_METHODS
from lmpcc.data.features import DEFAULT_FEATURES, FEATURES, FeatureSpec
from lmpcc.data.targets import INPUT_PROFILES, STATE_SOURCES, TARGET_NAMES, TargetOptions
from lmpcc.learn import INITS, LIKELIHOODS, MODEL_KINDS, TrainSpec, train_from_logs

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train",
        help="fit one probabilistic model per mismatch channel (dF_yF, dF_yR, dr) from run logs",
        description=__doc__.split("\n\n")[0] + " Writes the model directory and summary.json "
        "(see lmpcc.learn.pipeline).",
    )
    add_log_arguments(p)
    p.add_argument("--model", choices=MODEL_KINDS, default="stp",
                   help="stp: GP + Student-t likelihood + Laplace (paper); gp: exact GP; tp: Student-t process; "
                        "sgpr: sparse GP (VFE); svgp-t: sparse variational Student-t (default stp)")
    p.add_argument("--likelihood", choices=LIKELIHOODS, default=None,
                   help="observation model: with --model stp a GP + that likelihood + Laplace (default student-t, the "
                        "paper's STP); logistic and contaminated are robust alternatives (docs/likelihoods.md); "
                        "--model gp/sgpr take only gaussian, svgp-t only student-t")
    p.add_argument("--kernel", default="matern52", metavar="EXPR",
                   help="kernel expression over the feature names (default matern52, the paper's ARD Matern 5/2 "
                        "with an output scale): kernels matern12, matern32, matern52, rbf, rq, periodic, linear, "
                        "poly1..poly9, constant; '+' and '*' and parentheses; [a,b] selects features (default all); "
                        "each summand gets one output scale, e.g. "
                        "\"matern52[alpha_front,alpha_rear] + linear[r]\"")
    p.add_argument("--n-dict", type=int, default=300, help="dictionary / inducing points per channel (default 300)")
    p.add_argument("--prior", choices=("default", "none"), default="default",
                   help="hyperparameter priors: default (MAP-II: weakly informative priors on the output scale, "
                        "noise and Student-t nu in the standardised space, lengthscales flat; lmpcc.models.priors) or "
                        "none (ML-II: the log marginal likelihood alone)")
    p.add_argument("--init", choices=INITS, default="both",
                   help="Student-t models' starts: both (default: the exact GP's optimum and the fixed initial values, "
                        "keeping the higher log posterior), gp, or default (the fixed values only)")
    p.add_argument("--dictionary", choices=DICTIONARY_METHODS, default="fps",
                   help="dictionary selection: fps (farthest-point in standardised z, default) or random")
    p.add_argument("--channels", nargs="+", choices=TARGET_NAMES, default=list(TARGET_NAMES),
                   help="mismatch channels to model (default all)")
    p.add_argument("--features", nargs="+", choices=FEATURES, default=list(DEFAULT_FEATURES),
                   help=f"feature vector z (default {' '.join(DEFAULT_FEATURES)})")
    p.add_argument("--input-profile", choices=INPUT_PROFILES, default="linear",
                   help="actuator values over the one-step yaw-rate prediction of the dr target (default linear)")
    p.add_argument("--state", choices=STATE_SOURCES, default="smoothed",
                   help="state estimate of targets and features: smoothed (robust RTS smoother over the log's "
                        "sensors, default), logged (the causal estimate the controller had), measured (raw sensors)")
    p.add_argument("--vehicle", metavar="NAME|FILE",
                   help="nominal vehicle of the targets: a name (sedan, ford_escort, bmw320i, vw_vanagon) or a "
                        "vehicle file (TOML/YAML/JSON); default: the one the logs record (lmpcc simulate / collect "
                        "logs do), else the sedan")
    p.add_argument("--deg-free", type=float, default=4.0, help="initial Student-t degrees of freedom (default 4)")
    p.add_argument("--min-deg-free", type=float, default=2.0,
                   help="lower bound of the Student-t nu (default 2; >2 bounds the Gaussian-equivalent variance)")
    p.add_argument("--max-iter", type=int, default=100, help="optimiser iterations per run (default 100)")
    p.add_argument("--restarts", type=int, default=0, help="random restarts of the hyperparameters (default 0)")
    p.add_argument("--optimizer", choices=("lbfgs", "adam"), default="lbfgs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", metavar="DIR", help="model directory (default out/train/<model>)")
    p.add_argument("--no-progress", action="store_true", help="hide the optimiser's progress bar")
    p.add_argument("--allow-failed", action="store_true",
                   help="exit 0 even when a channel's fit or Laplace mode search failed (it is marked in summary.json)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    wall0 = time.perf_counter()
    from lmpcc.models.kernel_expr import parse as parse_kernel

    try:  # the kernel's feature names against the chosen features, before any data are read
        parse_kernel(args.kernel, FeatureSpec(tuple(args.features)).names)
    except ValueError as err:
        raise ValueError(f"--kernel: {err}") from None
    spec = TrainSpec(model=args.model, kernel=args.kernel, n_dict=args.n_dict, channels=tuple(args.channels),
                     max_iter=args.max_iter, restarts=args.restarts, optimizer=args.optimizer, seed=args.seed,
                     deg_free=args.deg_free, min_deg_free=args.min_deg_free, dictionary=args.dictionary,
                     init=args.init, prior=args.prior, likelihood=args.likelihood)
    out = Path(args.out) if args.out else Path("out") / "train" / args.model
    model = train_from_logs(args.logs, spec, split=args.split, signals=args.signals, vehicle=args.vehicle,
                            features=args.features,
                            target_options=TargetOptions(input_profile=args.input_profile, state=args.state),
                            out=out, progress=not args.no_progress and sys.stderr.isatty(), log=print)
    print(f"lmpcc train: wrote {out} (summary.json, model.json) in {time.perf_counter() - wall0:.1f} s")
    failed = [name for name, rec in model.records.items() if rec.get("failed")]
    if failed and not args.allow_failed:
        print(f"lmpcc train: channel(s) {', '.join(failed)} failed (see summary.json); exit 1 "
              "(--allow-failed keeps the model and exits 0)", file=sys.stderr)
        return 1
    return 0
