"""``lmpcc evaluate-models``: test a trained mismatch model (``lmpcc train``) on run logs.

The test logs go through the same targets and features as the training logs (the vehicle parameters,
feature spec and target options stored in the model directory). Per channel, over the m test rows with a
finite target y_i and the model's predictive mean mu_i and observed variance s_i^2 (Var[y*], the latent
variance plus the observation variance; Student-t: sigma^2 nu / (nu - 2)):

- ``rmse``: sqrt(mean (y_i - mu_i)^2), in the channel's unit (N or rad/s);
- ``rms_nominal``: sqrt(mean y_i^2), the error of the nominal model (no learned correction);
- ``rmse_reduction_pct``: 100 (1 - rmse / rms_nominal);
- ``mpld``: mean log predictive density (1/m) sum log N(y_i; mu_i, s_i^2) [nats], the Gaussian-equivalent
  density the MPC's variance propagation uses;
- ``mpld_likelihood``: the same with the model's own predictive, int p(y_i | f) N(f; mu_i, v_i) df, for
  models with a Student-t likelihood (STP, svgp-t; Gauss-Hermite quadrature); null otherwise;
- ``coverage_2sigma``: fraction of |y_i - mu_i| <= 2 s_i (0.954 for a calibrated Gaussian);
- ``mean_std``: mean predicted standard deviation s_i;
- ``n``: m.

With ``--signals true`` the test targets and features come from a simulated plant's ``true_*`` columns, so
the metrics measure how well the learned mean matches the real, noise-free mismatch; the default
``measured`` scores against the noisy targets a controller would see.

``summary.json`` (in ``--out``, default ``<model>/evaluation``) holds ``command``, ``model_dir``, ``model``,
``logs``, ``split``, ``signals``, ``dataset`` (:meth:`MismatchDataset.summary`) and ``channels.<name>`` with the keys above.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.targets import TARGET_NAMES
from lmpcc.experiments.train import MismatchModel, add_common_arguments, load_dataset
from lmpcc.io import write_json

if TYPE_CHECKING:
    import torch

__all__ = ["evaluate", "format_table", "register", "run"]

_UNITS = {"dfy_front": "N", "dfy_rear": "N", "dr": "rad/s"}


def _likelihood_lpd(model: torch.nn.Module, y: np.ndarray, mean: np.ndarray, var: np.ndarray) -> float | None:
    """Mean log predictive density under the model's Student-t likelihood (physical units), or None."""
    import torch

    lik = getattr(model, "likelihood", None)
    if lik is None or not hasattr(lik, "deg_free") or not hasattr(lik, "log_predictive_density"):
        return None
    t = model.transform
    with torch.no_grad():
        ys = t.transform_outputs(torch.as_tensor(y, dtype=torch.float64))
        ms = t.transform_outputs(torch.as_tensor(mean, dtype=torch.float64))
        vs = torch.as_tensor(var, dtype=torch.float64) / t.output_scale**2
        lpd = lik.log_predictive_density(ys, ms, vs.clamp_min(1e-300))
    return float(lpd.mean()) - math.log(float(t.output_scale))


def evaluate(model: MismatchModel, dataset: MismatchDataset) -> dict[str, dict[str, Any]]:
    """Per-channel test metrics (module docstring) of ``model`` on ``dataset``."""
    out: dict[str, dict[str, Any]] = {}
    for name in model.channels:
        z, y = dataset.channel(name)
        if y.size == 0:
            raise ValueError(f"evaluate-models: channel {name!r} has no finite target in the test logs")
        pred = model.predict(z)[name]
        mu, s2 = pred["mean"], pred["observed_variance"]
        err = y - mu
        rmse = float(np.sqrt(np.mean(err**2)))
        rms0 = float(np.sqrt(np.mean(y**2)))
        finite = np.isfinite(s2) & (s2 > 0)
        lpd = -0.5 * (np.log(2 * np.pi * s2[finite]) + err[finite] ** 2 / s2[finite])
        sd = np.sqrt(np.where(np.isfinite(s2), s2, np.inf))
        out[name] = {
            "unit": _UNITS[name],
            "n": int(y.size),
            "rmse": rmse,
            "rms_nominal": rms0,
            "rmse_reduction_pct": 100.0 * (1.0 - rmse / rms0) if rms0 > 0 else math.nan,
            "mpld": float(lpd.mean()) if finite.all() else math.nan,
            "mpld_likelihood": _likelihood_lpd(model.models[name], y, mu, pred["variance"]),
            "coverage_2sigma": float(np.mean(np.abs(err) <= 2.0 * sd)),
            "mean_std": float(np.mean(sd)) if finite.all() else math.inf,
        }
    return out


def format_table(metrics: dict[str, dict[str, Any]]) -> str:
    """The metrics as a fixed-width text table, one row per channel."""
    head = f"{'channel':10s} {'unit':>5s} {'n':>6s} {'RMSE':>11s} {'RMS nominal':>11s} {'reduction':>9s} " \
           f"{'MPLD':>9s} {'MPLD lik':>9s} {'2σ cover':>8s}"
    lines = [head, "-" * len(head)]
    for name, m in metrics.items():
        lik = m["mpld_likelihood"]
        lines.append(
            f"{name:10s} {m['unit']:>5s} {m['n']:6d} {m['rmse']:11.4g} {m['rms_nominal']:11.4g} "
            f"{m['rmse_reduction_pct']:8.1f}% {m['mpld']:9.3f} {'-' if lik is None else f'{lik:9.3f}':>9s} "
            f"{m['coverage_2sigma']:8.3f}"
        )
    return "\n".join(lines)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate-models",
        help="test RMSE, mean predictive log density and 2-sigma coverage of a trained mismatch model",
        description="Evaluate a model directory written by 'lmpcc train' on run logs; prints a table per "
        "channel and writes summary.json (keys in lmpcc.experiments.evaluate_models).",
    )
    p.add_argument("--model", required=True, metavar="DIR", help="model directory written by 'lmpcc train'")
    add_common_arguments(p)
    p.add_argument("--out", metavar="DIR", help="output directory (default <model>/evaluation)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lmpcc.experiments.checks import check_input_dir, check_output_dir

    wall0 = time.perf_counter()
    check_input_dir(args.model, "--model")
    model = MismatchModel.load(args.model)
    out = Path(args.out) if args.out else Path(args.model) / "evaluation"
    check_output_dir(out)
    ds, paths = load_dataset(args, model.params, model.feature_spec, model.target_options, "test")
    metrics = evaluate(model, ds)
    print(f"lmpcc evaluate-models: {model.spec.model} ({model.spec.kernel}) from {args.model} on {len(ds)} rows "
          f"of {len(set(ds.run.tolist()))} run(s) ({args.signals} signals)")
    print(format_table(metrics))
    write_json(out / "summary.json", {
        "command": "evaluate-models",
        "model_dir": str(args.model),
        "model": model.spec.model,
        "kernel": model.spec.kernel,
        "logs": [str(p) for p in paths],
        "split": args.split,
        "signals": args.signals,
        "dataset": ds.summary(),
        "channels": metrics,
        "channel_order": [c for c in TARGET_NAMES if c in metrics],
        "wall_time": time.perf_counter() - wall0,
    })
    print(f"lmpcc evaluate-models: wrote {out / 'summary.json'}")
    return 0
