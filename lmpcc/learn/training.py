"""Fit one probabilistic model per mismatch channel on a :class:`~lmpcc.data.dataset.MismatchDataset`.

Per channel a dictionary of at most ``spec.n_dict`` points by farthest-point subsampling in standardised z
(the sparse models: all rows, the dictionary as inducing inputs) -> the model of ``spec.model``
(:func:`lmpcc.learn.build.build_model`) -> hyperparameters by maximising its (approximate) log marginal
likelihood, or its log posterior under the priors, with :func:`lmpcc.models.fit` from each start of
``spec.init`` -> :class:`~lmpcc.learn.mismatch_model.MismatchModel`.

Each channel's record (``MismatchModel.records``, ``summary.json`` of ``lmpcc train``): ``n`` (training points
of the model), ``n_available`` (rows with a finite target), ``hyperparameters`` (kernel lengthscales and output
scale, likelihood noise / degrees of freedom, in standardised units), ``log_marginal_likelihood`` (total,
nats), ``fit_time`` [s], ``iterations``, ``converged`` (the optimiser met its stopping rule, not just
``max_iter``), ``failed`` (the fit raised, or the objective is not finite or the Laplace mode search fails at
the final hyperparameters), ``message``, ``note`` (``"≈ GP"`` when a Student-t nu ran to >= 1e3), ``flags``,
``trial_mode_failures`` (Laplace mode searches that failed at trial hyperparameters during the fit; the
optimiser rejects those points), ``starts``, ``log_posterior``, ``log_prior``, ``prior``, ``calibration`` (the calibrated variance's
terms, :class:`lmpcc.learn.calibration.ChannelCalibration`). A channel whose fit raised is left out of the
model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.targets import TARGET_UNITS, TargetOptions
from lmpcc.learn.build import build_model
from lmpcc.learn.mismatch_model import MismatchModel
from lmpcc.learn.spec import SPARSE_KINDS, TrainSpec
from lmpcc.vehicle.params import VehicleParams

if TYPE_CHECKING:  # torch and gpytorch load on first use
    import torch

__all__ = ["final_state_check", "hyperparameters", "train", "warm_start_from_gp"]


def train(dataset: MismatchDataset, spec: TrainSpec, params: VehicleParams, options: TargetOptions,
          *, log: Any = print, progress: bool = False,
          sensor_noise: dict[str, np.ndarray] | None = None) -> MismatchModel:
    """Fit one model per channel of ``spec.channels`` on ``dataset`` (module docstring) and calibrate its
    variance (:func:`lmpcc.learn.calibration.calibrate`).

    ``log`` receives one line per fitted channel; ``progress`` shows the optimiser's progress bar;
    ``sensor_noise``: samples of the targets' sensor noise per channel
    (:func:`lmpcc.learn.calibration.target_sensor_noise`; ``None``: unknown, the calibration then counts
    the whole held-out residual as the plant's)."""
    import torch

    if len(dataset) == 0:
        raise ValueError("train: the data set is empty (no log row has finite features and targets)")
    dicts = dataset.dictionary(spec.n_dict, spec.channels, method=spec.dictionary, seed=spec.seed)
    models, rows, records = {}, {}, {}
    from lmpcc.data.dataset import MIN_TRAIN_ROWS, TooFewRowsError

    for name in spec.channels:
        valid = np.flatnonzero(dataset.valid(name))
        if valid.size < MIN_TRAIN_ROWS:
            raise TooFewRowsError(f"train: channel {name!r} has {valid.size} finite target(s); at least "
                                  f"{MIN_TRAIN_ROWS} are needed")
        if spec.model in SPARSE_KINDS:
            idx, inducing = valid, dataset.features[dicts[name]]
        else:
            idx, inducing = np.sort(dicts[name]), None
        torch.manual_seed(spec.seed)
        model = build_model(spec, dataset.features[idx], dataset.target(name)[idx], inducing,
                            feature_names=dataset.spec.names)
        try:
            model, rec, warm, trial_failures = _fit_from_starts(spec, model, dataset, idx, name, inducing,
                                                                    progress)
        except (RuntimeError, ValueError, torch.linalg.LinAlgError) as exc:
            records[name] = {"n": int(idx.size), "n_available": int(valid.size), "converged": False,
                             "failed": True, "message": f"fit raised {type(exc).__name__}: {exc}", "note": ""}
            log(f"  {name:10s} FAILED: {records[name]['message']}")
            continue
        model.eval()
        models[name], rows[name] = model, idx
        records[name] = _channel_record(model, rec, warm, trial_failures, idx.size, valid.size, dataset.spec.names)
        log(_fit_line(name, idx.size, rec, warm, records[name]))
    if not models:
        raise ValueError("train: every channel's fit failed: " + "; ".join(r["message"] for r in records.values()))
    from lmpcc.learn.calibration import calibrate

    model = MismatchModel(models, spec, params, dataset.spec, options, dataset, rows, records)
    cal = calibrate(model, sensor_noise)
    if cal:
        log("  calibrated variance sigma_f^2 + sigma_p^2: " + ", ".join(
            f"{c} sigma_p = {c_.process_variance ** 0.5:.3g} {TARGET_UNITS[c]}" for c, c_ in cal.items())
            + ("" if sensor_noise is not None else " (no sensor model in the logs: the whole residual counted)"))
    return model


def _channel_record(model: torch.nn.Module, rec: Any, starts: dict[str, Any], trial_failures: int, n: int,
                    n_available: int, feature_names: Sequence[str]) -> dict[str, Any]:
    """A fitted channel's record (module docstring) from its fit record ``rec`` and its starts."""
    from lmpcc.models.flags import NU_GAUSSIAN, hyperparameter_flags

    failed, why = final_state_check(model)
    hyp = hyperparameters(model)
    nu = hyp.get("deg_free")
    note = "≈ GP" if nu is not None and float(nu) >= NU_GAUSSIAN else ""
    flags = hyperparameter_flags(model, feature_names)
    if flags:
        note = ", ".join(([note] if note else []) + [f for f in flags if f != "deg_free_gaussian"])
    return {
        "n": int(n),
        "n_available": int(n_available),
        "hyperparameters": hyp,
        "log_marginal_likelihood": float(rec.log_marginal_likelihood),
        "fit_time": float(rec.time),
        "iterations": int(rec.iterations),
        "converged": bool(rec.converged),
        "failed": failed,
        "message": str(rec.message) + (f"; {why}" if why else ""),
        "note": note,
        "flags": flags,
        "trial_mode_failures": trial_failures,
        "starts": starts,
        "log_posterior": float(rec.best_value) if rec.prior is not None else None,
        "log_prior": float(rec.log_prior),
        "prior": rec.prior,
    }


def _fit_line(name: str, n: int, rec: Any, starts: dict[str, Any], record: dict[str, Any]) -> str:
    """The line :func:`train` logs for a fitted channel."""
    state = "FAILED" if record["failed"] else ("converged" if rec.converged else "NOT converged")
    objective = (f"log ML = {rec.log_marginal_likelihood:12.3f}  log prior = {rec.log_prior:8.3f}"
                 if rec.prior is not None else f"log ML = {rec.best_value:12.3f}")
    note = record["note"]
    return (f"  {name:10s} n = {n:5d}  {objective}  start {starts['kept']}  "
            f"fit {rec.time:6.2f} s  ({rec.iterations} iterations, {state}: {record['message']})"
            f"{'  ' + note if note else ''}")


def _fit_from_starts(spec: TrainSpec, model: torch.nn.Module, dataset: Any, idx: np.ndarray, name: str,
                         inducing: np.ndarray | None, progress: bool) -> tuple[Any, Any, Any, int]:
    """Fit ``model`` from every start of ``spec.init`` and keep the one with the highest objective (the log
    posterior under ``spec.prior``, the log marginal likelihood without).

    Starts: ``"gp"`` (the exact GP's optimum on the same points; Student-t models), ``"default"`` (the fixed
    initial values), and ``spec.restarts`` seeded random draws around each (:func:`lmpcc.models.fit`). A
    start whose fit reaches no finite objective is recorded and skipped; the channel fails only when every
    start does. Returns (model, record, start record, trial mode-search failures)."""
    import warnings

    import torch

    from lmpcc.models import fit
    from lmpcc.models.laplace import LaplaceConvergenceWarning

    starts = ["default"]
    if spec.model in ("stp", "svgp-t"):
        starts = {"both": ["gp", "default"], "gp": ["gp"], "default": ["default"]}[spec.init]
    z, y = dataset.features[idx], dataset.target(name)[idx]
    best: tuple[Any, Any, int] | None = None
    tried: list[dict[str, Any]] = []
    failures = 0
    for k, start in enumerate(starts):
        m = model if k == 0 else build_model(spec, z, y, inducing, dataset.spec.names)
        entry: dict[str, Any] = {"start": start}
        # Mode-search failures at trial hyperparameters are part of the search (the objective rejects
        # them); they are counted, not printed. Only a failure at the final values fails the channel.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", LaplaceConvergenceWarning)
            try:
                if start == "gp":
                    entry.update(warm_start_from_gp(m, spec, z, y, dataset.spec.names))
                rec = fit(m, optimizer=spec.optimizer, max_iter=spec.max_iter, restarts=spec.restarts,
                          progress=progress, seed=spec.seed, prior=spec.prior)
            except (RuntimeError, torch.linalg.LinAlgError) as exc:
                rec = None
                entry.update(failed=True, message=f"{type(exc).__name__}: {exc}")
        failures += sum(issubclass(w.category, LaplaceConvergenceWarning) for w in caught)
        if rec is not None:
            entry.update(failed=False, objective=float(rec.best_value),
                         log_marginal_likelihood=float(rec.log_marginal_likelihood), log_prior=float(rec.log_prior))
            if best is None or (math.isfinite(rec.best_value) and rec.best_value > best[1].best_value):
                best = (m, rec, len(tried))
        tried.append(entry)
    if best is None:
        raise RuntimeError("every start failed: " + "; ".join(f"{e['start']}: {e['message']}" for e in tried))
    m, rec, k_best = best
    return m, rec, {"kept": tried[k_best]["start"], "starts": tried}, failures


def warm_start_from_gp(model: torch.nn.Module, spec: TrainSpec, z: np.ndarray, y: np.ndarray,
                       feature_names: Sequence[str] | None = None) -> dict[str, Any]:
    """Fit the exact GP on (z, y) and copy its kernel and noise into the Student-t ``model`` (see
    :attr:`TrainSpec.init`). Returns a small record of the GP fit."""
    import dataclasses

    import torch

    from lmpcc.models import fit

    gp = build_model(dataclasses.replace(spec, model="gp", likelihood=None), z, y, None, feature_names)
    rec = fit(gp, optimizer=spec.optimizer, max_iter=spec.max_iter, seed=spec.seed, progress=False, prior=spec.prior)
    with torch.no_grad():
        model.covar_module.load_state_dict(gp.covar_module.state_dict())
        mean_copied = False
        if hasattr(model, "mean_module") and hasattr(gp, "mean_module"):
            try:
                model.mean_module.load_state_dict(gp.mean_module.state_dict())
                mean_copied = True
            except RuntimeError:  # different mean classes: the model keeps its own (recorded below)
                mean_copied = False
        lik = model.likelihood
        gp_noise = float(gp.likelihood.noise.detach().reshape(-1)[0])
        if hasattr(lik, "deg_free"):
            nu = float(lik.deg_free.detach().reshape(-1)[0])
            lik.noise = gp_noise * (nu - 2.0) / nu
        else:  # the other families: Var[y | f] is proportional to noise; match it to the GP's noise
            from lmpcc.models.likelihoods import observation_variance

            lik.noise = gp_noise * float(lik.noise.detach().reshape(-1)[0]) / float(observation_variance(lik))
    return {"gp_log_marginal_likelihood": float(rec.best_value), "gp_noise": gp_noise, "gp_mean_copied": mean_copied}


def final_state_check(model: torch.nn.Module) -> tuple[bool, str]:
    """(failed, reason) of a fitted model at its final hyperparameters: the objective must be finite and,
    for Laplace models, the mode search must converge (its warning is turned into a failure here)."""
    import warnings

    import torch

    from lmpcc.models.laplace import LaplaceConvergenceWarning

    was_training = model.training
    model.train()
    try:
        with warnings.catch_warnings(record=True) as caught, torch.no_grad():
            warnings.simplefilter("always", LaplaceConvergenceWarning)
            value = float(model.log_marginal_likelihood())
    except (RuntimeError, ValueError, torch.linalg.LinAlgError) as exc:
        return True, f"objective at the final hyperparameters raised {type(exc).__name__}: {exc}"
    finally:
        model.train(was_training)
    mode = [w for w in caught if issubclass(w.category, LaplaceConvergenceWarning)]
    if mode:
        return True, f"Laplace mode search failed at the final hyperparameters: {mode[0].message}"
    if not math.isfinite(value):
        return True, f"log marginal likelihood at the final hyperparameters is {value}"
    return False, ""


def _scalar(v: Any) -> float:
    import torch

    return float(torch.as_tensor(v).detach().reshape(-1)[0])


def hyperparameters(model: torch.nn.Module) -> dict[str, Any]:
    """Kernel and noise hyperparameters of a fitted model (standardised units), JSON-ready."""
    from lmpcc.models.kernels import kernel_spec

    out: dict[str, Any] = {}
    cov = getattr(model, "covar_module", None)
    if cov is not None:
        ks = kernel_spec(cov, int(model.train_x.shape[1]))
        out["kernel"] = ks.kind
        if ks.kind in ("rbf", "matern12", "matern32", "matern52"):
            out["lengthscale"] = [float(v) for v in ks.children[0].params["lengthscale"]]
            out["outputscale"] = float(ks.params["outputscale"][0])
        else:
            out["kernel_tree"] = ks.to_state()
    lik = getattr(model, "likelihood", None)
    if lik is not None:
        out["likelihood"] = type(lik).__name__
        if hasattr(lik, "noise"):
            out["noise"] = _scalar(lik.noise)
        if hasattr(lik, "deg_free"):
            out["deg_free"] = _scalar(lik.deg_free)
        if hasattr(lik, "hyperparameter_values"):  # FactorizedLikelihood (logistic, contaminated, user classes)
            out.update(lik.hyperparameter_values())
    else:
        for name in ("noise", "nu"):
            if hasattr(model, name):
                out["deg_free" if name == "nu" else name] = _scalar(getattr(model, name))
    transform = getattr(model, "transform", None)
    if transform is not None:
        out["output_scale"] = float(transform.output_scale)
    return out
