"""A trained mismatch model scored on run logs, against the truth: the library of ``lmpcc evaluate-models``.

The test logs go through the same features as the training logs (the vehicle parameters and feature spec
stored in the model directory). The targets are computed with the *evaluation* options (``--state``,
default the smoothed estimate; input profile and loads as the model's), the same whatever the model's own
options, so the reduction columns of different models compare. Per channel, over the m test rows with a
finite target y_i, the model's predictive mean mu_i and observed variance s_i^2 (Var[y*], the latent
variance plus the observation variance; Student-t: sigma^2 nu / (nu - 2)), and, for simulated logs, the
**true mismatch** y*_i at the state estimate (:func:`lmpcc.data.targets.true_mismatch`: the plant's true
force / yaw rate minus the nominal model at the estimate, the error the controller's model makes):

- ``rms_nominal_true``, ``rmse_true``, ``reduction_true_pct``: sqrt(mean y*^2) (the nominal model's error),
  sqrt(mean (y* - mu)^2) (the corrected model's error) and 100 (1 - rmse_true / rms_nominal_true) -- the
  headline; null without truth;
- ``rms_nominal``, ``rmse``, ``rmse_reduction_pct``: the same against the measured targets y (noisy:
  bearing noise and outliers, estimator error);
- ``mpld``: mean log predictive density (1/m) sum log N(y_i; mu_i, s_i^2) [nats], the Gaussian-equivalent
  density the MPC's variance propagation uses; ``mpld_likelihood``: the same with the model's own
  predictive (non-Gaussian likelihoods: Student-t, logistic, contaminated, ...; Gauss-Hermite); null otherwise;
- ``coverage_2sigma``: fraction of |y_i - mu_i| <= 2 s_i; ``coverage_2sigma_true``: the same for y*;
  ``coverage_2sigma_true_latent``: the same for y* with the latent standard deviation sigma_f*(z) alone (the
  variance the L-MPCC propagates by default);
  ``coverage_2sigma_true_calibrated``: the same for y* with the calibrated variance sigma^2_f* + sigma^2_p
  (:mod:`lmpcc.learn.calibration`; ``LMPCCOptions.variance = "calibrated"``; null for a model without
  calibration) -- the one that should be near 0.95; ``coverage_2sigma_calibrated``: the calibrated band against the measured targets (below
  ``coverage_2sigma_true_calibrated``: the sensors' noise is left out of it on purpose);
- ``mean_std``: mean predicted standard deviation s_i; ``n``: m;
- ``fit``: the channel's fit record from training (``converged``, ``message``, ``failed``, ``note``);
- ``at_true_state``: ``rms_nominal``, ``rmse``, ``reduction_pct`` with features *and* mismatch taken at the
  plant's true state (``--signals true``'s data set): the error of the learned *function*, free of the
  state estimate's error (simulated logs only; null otherwise). The gap between this and the headline is
  what the estimate's own error costs (it shifts the features and the nominal force alike, and no model
  of z can remove it).

Figures (:func:`plot_runs`): ``mismatch_<run>.png`` per test run: per channel the measured target, the true
mismatch and the predicted mean with its 2 sigma band over time.

``summary.json`` of ``lmpcc evaluate-models`` (:func:`evaluation_summary`; in ``--out``, default
``<model>/evaluation``) holds ``command``, ``model_dir``, ``model``,
``kernel``, ``logs``, ``split``, ``signals``, ``state``, ``dataset`` (:meth:`MismatchDataset.summary`),
``channels.<name>`` with the keys above, ``channel_order``, ``figures``, ``files`` and ``wall_time`` [s].
The folder is replaced as a whole and must be new, empty or an earlier evaluation's
(:class:`lmpcc.output_folder.OutputFolder`); logs that record another vehicle than the model's are
refused.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.targets import TARGET_NAMES, TARGET_UNITS
from lmpcc.learn.logs import load_dataset
from lmpcc.learn.mismatch_model import MismatchModel

if TYPE_CHECKING:
    import torch

__all__ = ["check_logs_vehicle", "evaluate", "evaluate_logs", "evaluation_summary", "fit_status", "format_number",
           "format_table", "plot_runs"]

_UNITS = TARGET_UNITS


def _likelihood_lpd(model: torch.nn.Module, y: np.ndarray, mean: np.ndarray, var: np.ndarray) -> float | None:
    """Mean log predictive density under the model's own non-Gaussian likelihood (Student-t, logistic,
    contaminated, a user's; physical units), or None."""
    import torch

    lik = getattr(model, "likelihood", None)
    if lik is None or not hasattr(lik, "log_predictive_density"):
        return None
    t = model.transform
    with torch.no_grad():
        ys = t.transform_outputs(torch.as_tensor(y, dtype=torch.float64))
        ms = t.transform_outputs(torch.as_tensor(mean, dtype=torch.float64))
        vs = torch.as_tensor(var, dtype=torch.float64) / t.output_scale**2
        lpd = lik.log_predictive_density(ys, ms, vs.clamp_min(1e-300))
    return float(lpd.mean()) - math.log(float(t.output_scale))


def _rms(v: np.ndarray) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v * v))) if v.size else None


def _reduction(rmse: float | None, rms0: float | None) -> float | None:
    if rmse is None or rms0 is None or rms0 <= 0:
        return None
    return 100.0 * (1.0 - rmse / rms0)


def evaluate(
    model: MismatchModel, dataset: MismatchDataset, true_state: MismatchDataset | None = None
) -> dict[str, dict[str, Any]]:
    """Per-channel test metrics (module docstring) of ``model`` on ``dataset``; ``true_state``: the same runs
    built from the plant's true signals, for ``at_true_state``."""
    out: dict[str, dict[str, Any]] = {}
    for name in model.channels:
        ok = dataset.valid(name)
        z, y = dataset.features[ok], dataset.target(name)[ok]
        yt = dataset.true_target(name)[ok]
        if y.size == 0:
            raise ValueError(f"evaluate-models: channel {name!r} has no finite target in the test logs")
        pred = model.predict(z)[name]
        mu, s2 = pred["mean"], pred["observed_variance"]
        err = y - mu
        finite = np.isfinite(s2) & (s2 > 0)
        lpd = -0.5 * (np.log(2 * np.pi * s2[finite]) + err[finite] ** 2 / s2[finite])
        sd = np.sqrt(np.where(np.isfinite(s2), s2, np.inf))
        has_truth = np.isfinite(yt)
        rms0_true = _rms(yt) if has_truth.any() else None
        rmse_true = _rms(yt - mu) if has_truth.any() else None
        rms0, rmse = _rms(y), _rms(err)
        out[name] = {
            "unit": _UNITS[name],
            "n": int(y.size),
            "n_true": int(has_truth.sum()),
            "rms_nominal_true": rms0_true,
            "rmse_true": rmse_true,
            "reduction_true_pct": _reduction(rmse_true, rms0_true),
            "rms_nominal": rms0,
            "rmse": rmse,
            "rmse_reduction_pct": _reduction(rmse, rms0),
            "mpld": float(lpd.mean()) if finite.all() else math.nan,
            "mpld_likelihood": _likelihood_lpd(model.models[name], y, mu, pred["variance"]),
            "coverage_2sigma": float(np.mean(np.abs(err) <= 2.0 * sd)),
            "coverage_2sigma_true": float(np.mean(np.abs(yt - mu)[has_truth] <= 2.0 * sd[has_truth]))
            if has_truth.any()
            else None,
            "coverage_2sigma_true_latent": _coverage(yt - mu, pred["variance"], has_truth),
            "coverage_2sigma_true_calibrated": _coverage(yt - mu, pred.get("calibrated_variance"), has_truth),
            "coverage_2sigma_calibrated": _coverage(err, pred.get("calibrated_variance"), np.isfinite(err)),
            "mean_std": float(np.mean(sd)) if finite.all() else math.inf,
            "fit": fit_status(model.records.get(name, {})),
            "at_true_state": _at_true_state(model, true_state, name),
        }
    return out


def _coverage(err: np.ndarray, var: np.ndarray | None, rows: np.ndarray) -> float | None:
    """Fraction of ``rows`` with |err| <= 2 sqrt(var); None without rows or variance."""
    if var is None or not rows.any():
        return None
    return float(np.mean(np.abs(err)[rows] <= 2.0 * np.sqrt(np.maximum(var, 0.0))[rows]))


def _at_true_state(model: MismatchModel, ds: MismatchDataset | None, name: str) -> dict[str, Any] | None:
    if ds is None or len(ds) == 0:
        return None
    z, y = ds.channel(name)
    if y.size == 0:
        return None
    mu = model.predict(z)[name]["mean"]
    rms0, rmse = _rms(y), _rms(y - mu)
    return {"rms_nominal": rms0, "rmse": rmse, "reduction_pct": _reduction(rmse, rms0), "n": int(y.size)}


def fit_status(record: dict[str, Any]) -> dict[str, Any]:
    """``converged``, ``message``, ``failed`` (the fit or the mode search did not converge), ``note`` (e.g.
    ``"≈ GP"`` for a Student-t nu that ran away, and the flags) and ``flags``
    (:func:`lmpcc.models.flags.hyperparameter_flags`: hyperparameters at a bound, the noise at its floor)
    of a channel's training record."""
    converged = record.get("converged")
    message = str(record.get("message", ""))
    failed = bool(record.get("failed", converged is False))
    note = record.get("note") or ""
    flags = list(record.get("flags") or [])
    return {"converged": converged, "message": message, "failed": failed, "note": note, "flags": flags}


def format_number(v: float | None, spec: str) -> str:
    """``v`` in ``spec``, or ``-`` when it is missing or not finite."""
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def format_table(metrics: dict[str, dict[str, Any]]) -> str:
    """The metrics as a fixed-width text table, one row per channel: against the true mismatch (headline)
    and against the measured targets; "2σ cover" is the observed band against the measured targets, "2σ cal."
    the calibrated band against the true mismatch (``-`` without truth or calibration)."""
    head = (
        f"{'channel':10s} {'unit':>5s} {'n':>6s} | {'true: nominal':>13s} {'learned':>9s} {'reduction':>9s} | "
        f"{'meas: nominal':>13s} {'learned':>9s} {'reduction':>9s} | {'MPLD':>8s} {'2σ cover':>8s} "
        f"{'2σ cal.':>7s} {'fit':>12s}"
    )
    lines = [head, "-" * len(head)]
    fmt = format_number
    for name, m in metrics.items():
        fit = m.get("fit") or {}
        flag = "FAILED" if fit.get("failed") else ("ok" if fit.get("converged") else "not conv.")
        if fit.get("note"):
            flag += f" {fit['note']}"
        lines.append(
            f"{name:10s} {m['unit']:>5s} {m['n']:6d} | {fmt(m['rms_nominal_true'], '13.4g')} "
            f"{fmt(m['rmse_true'], '9.4g')} {fmt(m['reduction_true_pct'], '8.1f')}% | "
            f"{fmt(m['rms_nominal'], '13.4g')} {fmt(m['rmse'], '9.4g')} {fmt(m['rmse_reduction_pct'], '8.1f')}% | "
            f"{fmt(m['mpld'], '8.3f')} {fmt(m['coverage_2sigma'], '8.3f')} "
            f"{fmt(m.get('coverage_2sigma_true_calibrated'), '7.3f')} {flag:>12s}"
        )
    return "\n".join(lines)


def plot_runs(model: MismatchModel, dataset: MismatchDataset, out: Path) -> list[str]:
    """One figure per run of ``dataset``: per channel, measured target, true mismatch and the predicted mean
    with its 2 sigma band over time. Returns the file names written in ``out``."""
    from lmpcc.plotting import new_figure, save_figure

    names: list[str] = []
    for info in dataset.runs:
        rows = dataset.run == info.run
        if not rows.any():
            continue
        sub = dataset.subset(rows)
        pred = model.predict(sub.features)
        fig, axes = new_figure(len(model.channels), 1, width=9.0, height=2.6, sharex=True)
        axes = np.atleast_1d(axes)
        for ax, name in zip(axes, model.channels):
            scale = 1e-3 if _UNITS[name] == "N" else 1.0
            unit = "kN" if _UNITS[name] == "N" else "rad/s"
            t = sub.t
            mu = pred[name]["mean"] * scale
            # the latent band: with a Student-t nu near 2 the observation variance (what the coverage
            # columns use) spans kilonewtons and would hide everything else
            sd = np.sqrt(pred[name]["variance"]) * scale
            ax.fill_between(t, mu - 2 * sd, mu + 2 * sd, color="tab:blue", alpha=0.2, label="mean ± 2σ (latent)")
            y = sub.target(name) * scale
            ax.plot(t, y, ".", color="0.55", ms=3, label="measured target")
            truth = sub.true_target(name) * scale
            if np.isfinite(truth).any():
                ax.plot(t, truth, "-", color="k", lw=1.2, label="true mismatch")
            ax.plot(t, mu, "-", color="tab:blue", lw=1.5, label=f"{model.spec.model} mean")
            vals = np.concatenate([v[np.isfinite(v)] for v in (y, truth, mu)])
            if vals.size:
                lo, hi = np.percentile(vals, [0.5, 99.5])
                pad = 0.15 * max(hi - lo, 1e-9)
                ax.set_ylim(lo - pad, hi + pad)  # a few bearing outliers fall outside, on purpose
            ax.set_ylabel(f"{name} [{unit}]")
            ax.grid(True, alpha=0.3)
        axes[0].legend(loc="upper left", ncol=4, fontsize=8)
        axes[0].set_title(f"{info.scenario} {info.speed_kmh:g} km/h ({info.controller}, {info.plant})")
        axes[-1].set_xlabel("t [s]")
        stem = f"mismatch_{info.scenario}_{info.speed_kmh:g}kmh_run{info.run}.png"
        save_figure(fig, out / stem)
        names.append(stem)
    return names


def check_logs_vehicle(model: MismatchModel, paths: list[Path]) -> None:
    """Refuse logs that record another nominal vehicle than the model's: a model is the mismatch of one car's
    nominal model, and its features and targets on another car's logs mean nothing (``train`` and
    ``simulate`` refuse the same). Logs that record no vehicle (imported ones) are taken as they are."""
    from lmpcc import config
    from lmpcc.data.log import read_log_metadata

    mine = config.to_dict(model.params)
    for path in paths:
        data = read_log_metadata(path).get("vehicle_params")
        if data is None:
            continue
        diff = config.first_difference(mine, data, "params")
        if diff is not None:
            key, have, logged = diff
            raise ValueError(
                f"--logs: {str(path)!r} records another vehicle than the model: {key} = {logged!r} in the log, "
                f"{have!r} in the model; evaluate a model on logs of the car it was trained for")


def evaluate_logs(model: MismatchModel, paths: Sequence[Path], *, state: str = "smoothed", split: str = "all",
                  signals: str = "measured") -> tuple[dict[str, dict[str, Any]], MismatchDataset]:
    """The per-channel metrics (:func:`evaluate`) of ``model`` on the logs ``paths`` and the test data set.

    Targets and features at the evaluation ``state`` (the same for every model, so their reductions
    compare), the model's other target options; ``split="paper"`` keeps the paper's test runs. Logs of a
    simulated plant are also read at its true state for ``at_true_state``."""
    options = dataclasses.replace(model.target_options, state=state)
    args = (model.params, model.feature_spec, options)
    ds = load_dataset(paths, *args, signals=signals, split=split, part="test")
    truth = None
    if signals == "measured" and np.isfinite(ds.true_targets).any():
        truth = load_dataset(paths, *args, signals="true", split=split, part="test")
    return evaluate(model, ds, truth), ds


def evaluation_summary(model: MismatchModel, model_dir: str | Path, paths: Sequence[Path], dataset: MismatchDataset,
                       metrics: dict[str, Any], figures: list[str], *, split: str, signals: str, state: str,
                       wall_time: float) -> dict[str, Any]:
    """``summary.json`` of an evaluation folder (module docstring)."""
    return {
        "command": "evaluate-models",
        "model_dir": str(model_dir),
        "model": model.spec.model,
        "kernel": model.spec.kernel,
        "logs": [str(p) for p in paths],
        "split": split,
        "signals": signals,
        "state": state,
        "dataset": dataset.summary(),
        "figures": figures,
        "channels": metrics,
        "channel_order": [c for c in TARGET_NAMES if c in metrics],
        "wall_time": wall_time,
        "files": ["summary.json", *figures],
    }
