"""``lmpcc train``: fit one probabilistic model per mismatch channel from run logs and save it.

Pipeline: logs -> :class:`~lmpcc.data.dataset.MismatchDataset` (targets dF_y,F, dF_y,R, dr and features z,
:mod:`lmpcc.data`) -> per channel a dictionary of at most ``--n-dict`` points by farthest-point
subsampling in standardised z -> one model per channel, hyperparameters by maximising its (approximate)
log marginal likelihood with :func:`lmpcc.models.fit` -> a model directory.

Models (``--model``):

- ``stp``: the paper's STP -- GP prior, Student-t likelihood, Laplace (:class:`lmpcc.models.LaplaceGP` +
  :class:`~lmpcc.models.StudentTLikelihood`, nu initialised at 4, sigma at 0.1 std(target)); dictionary.
  ``--likelihood`` swaps the likelihood of this Laplace model (:data:`LIKELIHOODS`: ``gaussian``,
  ``student-t`` (default), ``logistic``, ``contaminated``; ``docs/likelihoods.md``).
- ``gp``: exact GP with Gaussian noise (:class:`~lmpcc.models.ExactGP`); dictionary.
- ``tp``: Student-t process of Shah et al. (:class:`~lmpcc.models.student_t_process.StudentTProcess`); dictionary.
- ``sgpr``: collapsed sparse GP (VFE) on all training rows, the dictionary as inducing inputs.
- ``svgp-t``: sparse variational GP with a Student-t likelihood on all rows, the dictionary as inducing inputs.

The other models have a fixed likelihood (``gp``, ``sgpr``: gaussian; ``svgp-t``: student-t; ``tp``: none, its
noise is part of the Student-t process prior); another ``--likelihood`` for them is refused with an error that
names the ``stp`` equivalent (GP prior + that likelihood + Laplace).

Kernel (``--kernel``): an expression over the feature names (:mod:`lmpcc.models.kernel_expr`), e.g.
``matern52`` (the paper's ARD Matern 5/2 with an output scale over all features, default), ``rbf``,
``"matern52[alpha_front,alpha_rear] + linear[vx]"`` or ``"rbf[vx] * periodic[r] + constant"``: kernels
matern12/32/52, rbf, rq, periodic, linear, poly1..poly9, constant; ``+`` and ``*``, brackets select features
(default all), each summand gets one output scale. Every such kernel exports to CasADi.

Model directory (``--out``):

- ``model.pt``: the fitted :class:`~lmpcc.models.IndependentMultiOutput` (one model per channel, named by
  channel) written by :func:`lmpcc.models.persistence.save` (training data, settings, state, digest);
- ``model.json``: format, model kind, kernel, feature names, vehicle parameters, target options, fit
  records, per channel the training rows (indices into ``train.parquet``) and file names, and ``digests``
  (SHA-256 of ``model.pt``, ``train.parquet`` and each posterior file). ``model.pt`` holds a copy of the rest
  of ``model.json``: :meth:`MismatchModel.load` refuses a folder whose ``model.json`` was edited (say
  ``spec.model``, ``params.mass`` or ``features.names``) or whose files come from another model, naming the
  key or file that differs (format version 2; folders of version 1 are read with the checks model.pt alone
  allows: model class and input size);
- ``train.parquet``: the training :class:`MismatchDataset` (all rows of the selected runs; provenance);
- ``<channel>.posterior.json``: the frozen :class:`~lmpcc.models.Posterior` (a, C, inputs, kernel, transform)
  for the CasADi export without torch;
- ``summary.json``: ``command``, ``model``, ``likelihood``, ``kernel``, ``features``, ``n_dict``, ``logs``, ``dataset``
  (:meth:`MismatchDataset.summary`) and ``channels.<name>`` with ``n`` (training points of the model),
  ``n_available`` (rows with a finite target), ``hyperparameters`` (kernel lengthscales and output scale,
  likelihood noise / degrees of freedom, in standardised units), ``log_marginal_likelihood`` (total, nats),
  ``fit_time`` [s], ``iterations``, ``converged`` (the optimiser met its stopping rule, not just
  ``--max-iter``), ``failed`` (the fit raised, or the objective is not finite or the Laplace mode search
  fails at the final hyperparameters), ``message``, ``note`` (``"≈ GP"`` when a Student-t nu ran to
  >= 1e3), ``trial_mode_failures`` (Laplace mode searches that failed at trial hyperparameters during the
  fit; the optimiser rejects those points); ``failed_channels``; ``wall_time`` [s]; ``files`` (what it wrote). A
  failed channel makes ``train`` exit 1 unless ``--allow-failed``; a channel whose fit raised is left out of the model.

``--out`` must be new, empty or a model folder an earlier ``train`` wrote (a file merely called ``model.json``
does not make one); the model folder and its summary.json are built beside it and replace it together, so
Ctrl-C (exit 130, SIGTERM 143), an error or a full disk leave the old folder as it was.

:class:`MismatchModel` loads a directory, predicts all channels at features z and builds the CasADi
function ``(x, u) -> (mean, var)`` of the three mismatches that the MPC's hooks take.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmpcc import config
from lmpcc.data.dataset import (
    DICTIONARY_METHODS,
    PAPER_TEST_RUNS,
    PAPER_TRAIN_RUNS,
    SIGNAL_SOURCES,
    MismatchDataset,
)
from lmpcc.data.features import DEFAULT_FEATURES, FEATURES, FeatureSpec, features
from lmpcc.data.targets import INPUT_PROFILES, STATE_SOURCES, TARGET_NAMES, TargetOptions
from lmpcc.io import write_json
from lmpcc.vehicle.params import VehicleParams

if TYPE_CHECKING:  # torch and gpytorch load on first use: ``lmpcc --help`` and other commands stay fast
    import gpytorch
    import torch

__all__ = [
    "KERNELS",
    "LIKELIHOODS",
    "MODEL_KINDS",
    "MismatchModel",
    "TrainSpec",
    "build_model",
    "check_model_json",
    "collect_logs",
    "hyperparameters",
    "register",
    "run",
    "train",
]

MODEL_KINDS: tuple[str, ...] = ("stp", "gp", "sgpr", "svgp-t", "tp")
LIKELIHOODS: tuple[str, ...] = ("gaussian", "student-t", "logistic", "contaminated")
"""Likelihood families of ``--likelihood`` (classes in :data:`lmpcc.models.likelihoods.LIKELIHOOD_FAMILIES`)."""
_MODEL_LIKELIHOODS: dict[str, tuple[tuple[str | None, ...], str | None]] = {
    "stp": (LIKELIHOODS, "student-t"),
    "gp": (("gaussian",), "gaussian"),
    "sgpr": (("gaussian",), "gaussian"),
    "svgp-t": (("student-t",), "student-t"),
    "tp": ((None,), None),
}
"""Per model kind: the likelihoods it can take and its default (``tp`` has none: the noise is in its prior)."""
KERNELS: tuple[str, ...] = ("matern52", "matern32", "rbf")
SPARSE_KINDS = ("sgpr", "svgp-t")
FORMAT = "lmpcc-mismatch-model"
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)
"""Versions of model.json this lmpcc reads: 2 binds model.json to model.pt (module docstring), 1 did not."""


@dataclass(frozen=True)
class TrainSpec:
    """What to train.

    Attributes:
        model: one of :data:`MODEL_KINDS`.
        kernel: a kernel expression (:mod:`lmpcc.models.kernel_expr`; e.g. one of :data:`KERNELS`).
        n_dict: dictionary size per channel (inducing inputs for the sparse models), 1..5000.
        channels: which mismatch channels get a model (default all three).
        max_iter: optimiser iterations per run; restarts: extra seeded random restarts around each start
            (default 0: the two starts of ``init="both"`` are the design; docs/fitting.md has the measurement).
        optimizer: ``"lbfgs"`` or ``"adam"``.
        seed: seed of the restarts and of the sparse models' initialisation.
        noise_fraction: initial noise standard deviation as a fraction of the target's std (paper: 0.1).
        deg_free: initial Student-t degrees of freedom (> 2; paper: 4).
        dictionary: ``"fps"`` (farthest-point, default) or ``"random"`` (:meth:`MismatchDataset.dictionary`).
        min_deg_free: lower bound of the Student-t likelihood's nu (>= 2). Near 2 the Gaussian-equivalent
            variance sigma^2 nu / (nu - 2) the MPC propagates grows without bound; e.g. 2.5 caps it at 5 sigma^2.
        init: starts of the Student-t models (``stp``, ``svgp-t``): ``"both"`` (default) fits from the exact
            GP's optimum on the same points (its kernel and mean copied, sigma^2 set so that the Student-t
            variance sigma^2 nu / (nu - 2) equals the GP's noise) and from the fixed initial values, and keeps
            the fit with the higher objective (log posterior under ``prior``); ``"gp"`` or ``"default"`` fit
            from that one start only. A start that reaches no finite objective is skipped.
        prior: ``"default"`` (MAP-II: :class:`lmpcc.models.priors.HyperPriors`, the weakly informative
            priors on output scale, noise and nu; lengthscales flat) or ``"none"`` (ML-II).
        likelihood: the observation model, one of :data:`LIKELIHOODS`; ``None`` (default) takes the model's own
            (``stp``, ``svgp-t``: student-t; ``gp``, ``sgpr``: gaussian; ``tp``: none) and is replaced by it. With
            ``model="stp"`` any family gives a LaplaceGP with that likelihood (noise initialised as for the
            Student-t, the contaminated Gaussian's outlier weight at 0.05 and variance ratio at 100); the other
            models take only their own.
    """

    model: str = "stp"
    kernel: str = "matern52"
    n_dict: int = 300
    channels: tuple[str, ...] = TARGET_NAMES
    max_iter: int = 100
    restarts: int = 0
    optimizer: str = "lbfgs"
    seed: int = 0
    noise_fraction: float = 0.1
    deg_free: float = 4.0
    min_deg_free: float = 2.0
    dictionary: str = "fps"
    init: str = "both"
    prior: str = "default"
    likelihood: str | None = None

    def __post_init__(self) -> None:
        o = type(self).__name__
        if self.model not in MODEL_KINDS:
            raise ValueError(f"{o}: model = {self.model!r} is invalid: allowed {', '.join(MODEL_KINDS)}")
        allowed, default = _MODEL_LIKELIHOODS[self.model]
        lik = default if self.likelihood is None else self.likelihood
        if lik is not None and lik not in LIKELIHOODS:
            raise ValueError(f"{o}: likelihood = {lik!r} is invalid: allowed {', '.join(LIKELIHOODS)}")
        if lik not in allowed:
            own = "none (the noise is part of the Student-t process prior)" if default is None else default
            raise ValueError(
                f"{o}: likelihood = {lik!r} is invalid for model = {self.model!r}, whose likelihood is {own}; "
                f"a GP prior with the {lik} likelihood under Laplace inference is model = 'stp', likelihood = {lik!r}"
            )
        object.__setattr__(self, "likelihood", lik)
        from lmpcc.models.kernel_expr import parse as parse_kernel

        try:
            parse_kernel(self.kernel, FEATURES)
        except ValueError as err:
            raise ValueError(f"{o}: kernel = {self.kernel!r} is invalid: {err}") from None
        for name, lo, hi in (("n_dict", 1, 5000), ("max_iter", 1, 100000), ("restarts", 0, 100)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"{o}: {name} = {v!r} is invalid: allowed integers {lo} to {hi}")
        chans = tuple(self.channels)
        object.__setattr__(self, "channels", chans)
        bad = [c for c in chans if c not in TARGET_NAMES]
        if bad or not chans or len(set(chans)) != len(chans):
            raise ValueError(f"{o}: channels = {chans!r} is invalid: a non-empty subset of {', '.join(TARGET_NAMES)}")
        if self.optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"{o}: optimizer = {self.optimizer!r} is invalid: allowed lbfgs, adam")
        config.check_range(o, "noise_fraction", self.noise_fraction, 0.0, 10.0)
        from lmpcc.models.priors import PRIOR_CHOICES

        if self.prior not in PRIOR_CHOICES:
            raise ValueError(f"{o}: prior = {self.prior!r} is invalid: allowed {', '.join(PRIOR_CHOICES)}")
        if self.init not in INITS:
            raise ValueError(f"{o}: init = {self.init!r} is invalid: allowed {', '.join(INITS)}")
        if self.dictionary not in DICTIONARY_METHODS:
            raise ValueError(
                f"{o}: dictionary = {self.dictionary!r} is invalid: allowed {', '.join(DICTIONARY_METHODS)}"
            )
        config.check_range(o, "min_deg_free", self.min_deg_free, 2.0, 100.0, low_open=False)
        config.check_range(o, "deg_free", self.deg_free, max(2.0, self.min_deg_free), 1000.0)


# ----------------------------------------------------------------------------------------------------
# models
def _kernel(expr: str, d: int, feature_names: Sequence[str] | None = None) -> gpytorch.kernels.Kernel:
    """The gpytorch kernel of a ``--kernel`` expression over the feature columns (default names f0, f1, ...)."""
    from lmpcc.models.kernel_expr import build as build_kernel

    names = tuple(feature_names) if feature_names is not None else tuple(f"f{i}" for i in range(d))
    if len(names) != d:
        raise ValueError(f"build_model: {len(names)} feature names for {d} input columns")
    return build_kernel(expr, names)


INITS: tuple[str, ...] = ("both", "gp", "default")
"""Starting points of the Student-t fits (:attr:`TrainSpec.init`)."""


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


def build_model(spec: TrainSpec, z: np.ndarray, y: np.ndarray, inducing: np.ndarray | None = None,
                feature_names: Sequence[str] | None = None) -> torch.nn.Module:
    """The untrained model of ``spec.model`` on inputs ``z`` (n, d) and targets ``y`` (n,), standardised.

    The noise starts at ``spec.noise_fraction`` of the target's standard deviation (variance
    noise_fraction^2 in standardised units); ``inducing`` (M, d) are the sparse models' inducing inputs;
    ``feature_names`` name the columns of z for the kernel expression ``spec.kernel``.
    """
    import torch

    from lmpcc.models import ExactGP, GaussianLikelihood, LaplaceGP, StudentTLikelihood

    x = torch.as_tensor(z, dtype=torch.float64)
    t = torch.as_tensor(y, dtype=torch.float64)
    d = x.shape[1]
    s2 = spec.noise_fraction**2
    kernel = _kernel(spec.kernel, d, feature_names)
    if spec.model == "stp":
        if spec.likelihood == "student-t":
            lik = StudentTLikelihood(deg_free=spec.deg_free, noise=s2, min_deg_free=spec.min_deg_free)
        else:
            from lmpcc.models.likelihoods import LIKELIHOOD_FAMILIES

            lik = LIKELIHOOD_FAMILIES[spec.likelihood](noise=s2)
        return LaplaceGP(x, t, likelihood=lik, covar_module=kernel, transform="standardize")
    if spec.model == "gp":
        return ExactGP(x, t, likelihood=GaussianLikelihood(noise=s2), covar_module=kernel, transform="standardize")
    if spec.model == "tp":
        from lmpcc.models.student_t_process import StudentTProcess

        return StudentTProcess(x, t, covar_module=kernel, transform="standardize", nu=spec.deg_free, noise=s2)
    z_ind = None if inducing is None else torch.as_tensor(inducing, dtype=torch.float64)
    m = int(min(spec.n_dict, x.shape[0])) if z_ind is None else int(z_ind.shape[0])
    if spec.model == "sgpr":
        from lmpcc.models.sparse import SparseGP

        return SparseGP(x, t, likelihood=GaussianLikelihood(noise=s2), covar_module=kernel, transform="standardize",
                        num_inducing=m, inducing_points=z_ind, seed=spec.seed)
    from lmpcc.models.sparse_student_t import SparseStudentT

    return SparseStudentT(x, t, likelihood=StudentTLikelihood(deg_free=spec.deg_free, noise=s2, min_deg_free=spec.min_deg_free),
                          covar_module=kernel,
                          transform="standardize", num_inducing=m, inducing_points=z_ind, seed=spec.seed)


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


# ----------------------------------------------------------------------------------------------------
# the trained set of channel models
@dataclass
class MismatchModel:
    """One trained model per mismatch channel and everything needed to evaluate it on new data.

    Attributes:
        models: ``{channel: model}`` (any :class:`lmpcc.models.ProbabilisticModel`), in eval mode.
        spec: the :class:`TrainSpec` used.
        params: nominal vehicle parameters of the targets and features.
        feature_spec: the features z the models take.
        target_options: how the targets were computed.
        train_set: the training data set; ``rows[channel]`` are each model's training rows in it.
    """

    models: dict[str, torch.nn.Module]
    spec: TrainSpec
    params: VehicleParams
    feature_spec: FeatureSpec
    target_options: TargetOptions
    train_set: MismatchDataset
    rows: dict[str, np.ndarray]
    records: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.models)

    def predict(self, z: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        """``{channel: {"mean", "variance", "observed_variance"}}`` (physical units) at features z (q, d)."""
        z = np.asarray(z, dtype=float)
        if z.ndim != 2 or z.shape[1] != self.feature_spec.dim:
            raise ValueError(
                f"MismatchModel.predict: z has shape {z.shape}, expected (q, {self.feature_spec.dim}) "
                f"[{', '.join(self.feature_spec.names)}]"
            )
        import torch

        out = {}
        for name, model in self.models.items():
            model.eval()
            p = model.predict(torch.as_tensor(z, dtype=torch.float64))
            out[name] = {
                "mean": p.mean.detach().numpy().astype(float),
                "variance": p.variance.detach().numpy().astype(float),
                "observed_variance": p.observed_variance.detach().numpy().astype(float),
            }
        return out

    def posteriors(self) -> dict[str, Any]:
        """``{channel: Posterior}``: the frozen terms of each model for the CasADi export."""
        for m in self.models.values():
            m.eval()
        return {name: m.posterior() for name, m in self.models.items()}

    def casadi_function(self, kind: str = "SX", observed: bool = True) -> Any:
        """``casadi.Function`` ``(x[6], u[3]) -> (mean[3], var[3])`` of ``[dF_yF, dF_yR, dr]``.

        The features z(x, u) (:func:`lmpcc.data.features.features`) composed with the stacked closed-form
        posterior means and variances; channels without a model contribute 0 mean and 0 variance. The mean
        output is what :class:`lmpcc.control.mpcc.MismatchHook` takes.
        """
        import casadi as ca

        from lmpcc.export import stack_closed_form

        sym = ca.SX.sym if kind == "SX" else ca.MX.sym
        x, u = sym("x", 6), sym("u", 3)
        z = features(x, u, self.params, self.feature_spec)
        posts = self.posteriors()
        stacked = stack_closed_form(posts, kind=kind, observed=observed)
        mean_p, var_p = stacked(z)
        means, vars_ = [], []
        for name in TARGET_NAMES:
            if name in posts:
                i = list(posts).index(name)
                means.append(mean_p[i])
                vars_.append(var_p[i])
            else:
                means.append(0)
                vars_.append(0)
        return ca.Function("learned_mismatch", [x, u], [ca.vertcat(*means), ca.vertcat(*vars_)], ["x", "u"],
                           ["mean", "var"])

    def mismatch_hook(self, kind: str = "SX") -> Any:
        """:class:`lmpcc.control.mpcc.MismatchHook` of the learned mean ``(x6, u3) -> [dF_yF, dF_yR, dr]``."""
        import casadi as ca

        from lmpcc.control.mpcc import MismatchHook

        fn = self.casadi_function(kind, observed=True)
        x, u = (ca.SX.sym if kind == "SX" else ca.MX.sym)("x", 6), (ca.SX.sym if kind == "SX" else ca.MX.sym)("u", 3)
        mean = ca.Function("learned_mismatch_mean", [x, u], [fn(x, u)[0]], ["x", "u"], ["d"])
        return MismatchHook(mean)

    def variance_hook(self, kind: str = "SX", observed: bool = True) -> Any:
        """:class:`lmpcc.control.mpcc.VarianceHook` ``(x6, u3) -> [sigma^2_FyF, sigma^2_FyR]`` [N^2]: the observed
        (Gaussian-equivalent, ``observed``) or latent predictive variances of the two force channels."""
        import casadi as ca

        from lmpcc.control.mpcc import VarianceHook

        missing = [c for c in TARGET_NAMES[:2] if c not in self.models]
        if missing:
            raise ValueError(f"MismatchModel.variance_hook: no model for {', '.join(missing)} (train those channels)")
        fn = self.casadi_function(kind, observed=observed)
        sym = ca.SX.sym if kind == "SX" else ca.MX.sym
        x, u = sym("x", 6), sym("u", 3)
        var = fn(x, u)[1]
        return VarianceHook(ca.Function("learned_force_variance", [x, u], [var[0:2]], ["x", "u"], ["var"]))

    # ---- files --------------------------------------------------------------------------------
    def save(self, out: str | Path) -> Path:
        """Write the model directory (module docstring) as a whole: it is built beside ``out`` and replaces
        it (:func:`lmpcc.io.atomic_dir`), so no file of an earlier model (another channel's posterior, an
        old evaluation) is left in it. ``out`` must be new, empty or a model folder: anything else is
        refused (:class:`lmpcc.experiments.output.ForeignFilesError`) and kept."""
        from lmpcc.experiments.output import OutputFolder

        with OutputFolder(out, "train", option="MismatchModel.save: out") as folder, folder.replace() as tmp:
            self._write(tmp)
        return Path(out)

    def _write(self, out: Path) -> None:
        """The folder's files; model.json last, with the digests of the others, and model.pt with a copy of
        model.json's content, so that each of the two vouches for the other (:meth:`load`)."""
        from lmpcc.io import plain_json
        from lmpcc.models import IndependentMultiOutput
        from lmpcc.models.persistence import save as save_model

        self.train_set.save(out / "train.parquet")
        chans: dict[str, Any] = {}
        posts = self.posteriors()
        for name in self.models:
            write_json(out / f"{name}.posterior.json", posts[name].to_state())
            chans[name] = {"rows": self.rows[name].tolist(), "posterior": f"{name}.posterior.json"}
        meta = plain_json({
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "model_file": "model.pt",
            "spec": asdict(self.spec),
            "params": config.to_dict(self.params),
            "features": self.feature_spec.to_dict(),
            "target_options": asdict(self.target_options),
            "channels": chans,
            "records": self.records,
        })
        save_model(IndependentMultiOutput(dict(self.models)), out / "model.pt", context={"model_json": meta})
        files = ["model.pt", "train.parquet", *(info["posterior"] for info in chans.values())]
        write_json(out / "model.json", {**meta, "digests": {f: _sha256(out / f) for f in files}})

    @classmethod
    def load(cls, path: str | Path) -> MismatchModel:
        """Read a model directory written by :meth:`save` (:func:`lmpcc.models.persistence.load`).

        ``model.json`` is checked against its schema first (:func:`check_model_json`) and the model's
        parameters must be finite: a bad file raises :class:`lmpcc.models.persistence.ModelFileError`
        naming the key."""
        from lmpcc.io import file_kind
        from lmpcc.models.persistence import CorruptModelFileError, ModelFileError

        path = Path(path)
        meta_file = path / "model.json"
        kind = file_kind(meta_file)
        if kind == "missing":
            raise FileNotFoundError(f"model directory {str(path)!r} has no model.json (not written by lmpcc train)")
        if kind != "file":
            raise ModelFileError(f"{str(meta_file)!r} is not a regular file: it is {kind}")
        if meta_file.stat().st_size > MAX_MODEL_JSON_BYTES:
            raise ModelFileError(f"{str(meta_file)!r} is invalid: {meta_file.stat().st_size} bytes, more than "
                                 f"{MAX_MODEL_JSON_BYTES} (not a model.json written by lmpcc train)")
        try:
            meta = json.loads(meta_file.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ModelFileError(f"{str(meta_file)!r} is not valid JSON: {exc}") from None
        spec, params, fspec, topt = check_model_json(meta, str(meta_file))
        from lmpcc.models import IndependentMultiOutput
        from lmpcc.models.persistence import load_with_context

        for name in ["train.parquet", meta["model_file"], *(i["posterior"] for i in meta["channels"].values())]:
            kind = file_kind(path / name)
            if kind not in ("file", "missing"):
                raise ModelFileError(f"{str(path / name)!r} is not a regular file: it is {kind}")
        train_set = MismatchDataset.load(path / "train.parquet")
        multi, context, _ = load_with_context(path / meta["model_file"], expected=IndependentMultiOutput)
        if meta["version"] >= 2:
            _check_bound(path, meta, context)
        else:
            _check_legacy(path, meta, spec, fspec, multi)
        if list(multi.names) != list(meta["channels"]):
            raise ModelFileError(
                f"{str(path)!r}: model.pt holds outputs {multi.names}, model.json key 'channels' lists "
                f"{list(meta['channels'])}"
            )
        models = {name: m.eval() for name, m in multi.items()}
        for name, m in models.items():
            for key, value in m.named_parameters():
                if not bool(value.isfinite().all()):
                    raise ModelFileError(f"{str(path)!r}: channel {name!r} parameter {key!r} is not finite")
            _check_likelihood(m, spec, f"{str(path)!r}: channel {name!r}")
        rows = {name: np.asarray(info["rows"], dtype=np.int64) for name, info in meta["channels"].items()}
        n = len(train_set)
        for name, r in rows.items():
            if r.size and (r.min() < 0 or r.max() >= n):
                raise ModelFileError(
                    f"{str(meta_file)!r}: key 'channels.{name}.rows' indexes rows outside train.parquet (0..{n - 1})"
                )
        return cls(models, spec, params, fspec, topt, train_set, rows, meta["records"])


def _check_likelihood(model: Any, spec: TrainSpec, where: str) -> None:
    """A loaded LaplaceGP's likelihood must be the family ``spec.likelihood`` names (model.json and model.pt agree)."""
    from lmpcc.models import LaplaceGP
    from lmpcc.models.likelihoods import LIKELIHOOD_FAMILIES
    from lmpcc.models.persistence import ModelFileError

    if isinstance(model, LaplaceGP) and spec.likelihood in LIKELIHOOD_FAMILIES:
        want = LIKELIHOOD_FAMILIES[spec.likelihood]
        if type(model.likelihood) is not want:
            raise ModelFileError(
                f"{where} has a {type(model.likelihood).__name__} but model.json key 'spec.likelihood' is "
                f"{spec.likelihood!r} ({want.__name__})"
            )


_OPTIONAL_SPEC_KEYS = {"likelihood", "prior"}
"""``spec`` keys that model.json files written before they existed lack (their default applies)."""


MAX_MODEL_JSON_BYTES = 256 << 20
"""A model.json larger than this is not one lmpcc wrote (a 5000-point dictionary is a few MB)."""


def _sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_bound(path: Path, meta: dict[str, Any], context: Any) -> None:
    """Version 2: every file has the digest model.json records, and model.json is the one model.pt was saved
    with; otherwise :class:`~lmpcc.models.persistence.CorruptModelFileError` naming the file or the key."""
    from lmpcc.control.learned.compatibility import first_difference as _first_difference
    from lmpcc.models.persistence import CorruptModelFileError

    files = {"train.parquet", meta["model_file"], *(info["posterior"] for info in meta["channels"].values())}
    if set(meta["digests"]) != files:
        raise CorruptModelFileError(
            f"{str(path / 'model.json')!r}: key 'digests' lists {sorted(meta['digests'])}, expected the model's "
            f"files {sorted(files)}: model.json was edited; retrain, or restore the model.json lmpcc train wrote")
    for name, want in meta["digests"].items():
        got = _sha256(path / name) if (path / name).is_file() else None
        if got != want:
            what = "is missing" if got is None else f"has SHA-256 {got[:12]}..., model.json records {str(want)[:12]}..."
            raise CorruptModelFileError(
                f"{str(path / name)!r} is not the file this model was saved with: it {what} (a file of another "
                "model, or an altered one); retrain, or restore the folder as lmpcc train wrote it")
    bound = context.get("model_json") if isinstance(context, dict) else None
    if not isinstance(bound, dict):
        raise CorruptModelFileError(f"{str(path / meta['model_file'])!r} holds no copy of model.json (not saved by "
                                    "lmpcc train with model.json format version 2)")
    mine = {k: v for k, v in meta.items() if k != "digests"}
    diff = _first_difference(mine, bound, "model.json")
    if diff is not None:
        key, have, saved = diff
        raise CorruptModelFileError(
            f"{str(path / 'model.json')!r}: {key[len('model.json.'):] or key} = {have!r} differs from what "
            f"{meta['model_file']} was saved with ({saved!r}): model.json was edited or belongs to another "
            "model; retrain, or restore the model.json lmpcc train wrote")


_MODEL_CLASSES = {"stp": "LaplaceGP", "gp": "ExactGP", "tp": "StudentTProcess", "sgpr": "SparseGP",
                  "svgp-t": "SparseStudentT"}


def _check_legacy(path: Path, meta: dict[str, Any], spec: TrainSpec, fspec: FeatureSpec, multi: Any) -> None:
    """Version 1 (model.json not bound to model.pt): what model.pt itself tells, its model class and input
    size, must agree with model.json."""
    from lmpcc.models.persistence import CorruptModelFileError

    for name, m in multi.items():
        if type(m).__name__ != _MODEL_CLASSES[spec.model]:
            raise CorruptModelFileError(
                f"{str(path / 'model.json')!r}: spec.model = {spec.model!r} but {meta['model_file']} holds a "
                f"{type(m).__name__} for channel {name!r} (expected {_MODEL_CLASSES[spec.model]})")
        if int(m.input_dim) != fspec.dim:
            raise CorruptModelFileError(
                f"{str(path / 'model.json')!r}: features lists {fspec.dim} names but {meta['model_file']}'s "
                f"channel {name!r} takes {int(m.input_dim)} inputs")


MODEL_JSON_KEYS: dict[str, type | tuple[type, ...]] = {
    "format": str,
    "version": int,
    "model_file": str,
    "spec": dict,
    "params": dict,
    "features": dict,
    "target_options": dict,
    "channels": dict,
    "records": dict,
}
"""The keys of ``model.json`` and their JSON types (every key required, no other allowed; version 2 adds
``digests``, :data:`MODEL_JSON_KEYS_V2`)."""

MODEL_JSON_KEYS_V2: dict[str, type | tuple[type, ...]] = {**MODEL_JSON_KEYS, "digests": dict}


def _finite_numbers(obj: Any, where: str) -> None:
    from lmpcc.models.persistence import ModelFileError

    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return
    if isinstance(obj, (int, float)):
        if not np.isfinite(obj):
            raise ModelFileError(f"{where} = {obj!r} is invalid: expected a finite number")
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite_numbers(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _finite_numbers(v, f"{where}[{i}]")


def check_model_json(meta: Any, where: str = "model.json") -> tuple[TrainSpec, VehicleParams, FeatureSpec, TargetOptions]:
    """Check ``model.json`` content against :data:`MODEL_JSON_KEYS` and the dataclasses it describes;
    return (spec, vehicle params, feature spec, target options). Raises
    :class:`lmpcc.models.persistence.ModelFileError` naming the key: unknown or missing keys, wrong
    types, non-finite numbers (hyperparameters included), an unsupported format or version."""
    from dataclasses import fields

    from lmpcc.models.persistence import ModelFileError

    def fail(key: str, what: str) -> ModelFileError:
        return ModelFileError(f"{where}: key {key!r} {what}")

    if not isinstance(meta, dict):
        raise ModelFileError(f"{where}: expected a JSON object, got {type(meta).__name__}")
    fmt, version = meta.get("format"), meta.get("version")
    if isinstance(fmt, str) and isinstance(version, int) and (fmt != FORMAT or version not in READ_VERSIONS):
        raise fail("format", f"= {fmt!r} version {version!r} is invalid: this lmpcc reads "
                   f"{FORMAT} versions {', '.join(map(str, READ_VERSIONS))}")
    keys = MODEL_JSON_KEYS_V2 if version == 2 else MODEL_JSON_KEYS
    unknown = sorted(set(meta) - set(keys))
    if unknown:
        raise fail(unknown[0], f"is unknown (allowed: {', '.join(keys)})")
    missing = [k for k in keys if k not in meta]
    if missing:
        raise fail(missing[0], "is missing")
    for key, tp in keys.items():
        if isinstance(meta[key], bool) or not isinstance(meta[key], tp):
            raise fail(key, f"= {meta[key]!r} has the wrong type: expected {tp.__name__}")
    if meta["format"] != FORMAT or meta["version"] not in READ_VERSIONS:
        raise fail("format", f"= {meta['format']!r} version {meta['version']!r} is invalid: this lmpcc reads "
                   f"{FORMAT} versions {', '.join(map(str, READ_VERSIONS))}")
    for name, digest in meta.get("digests", {}).items():
        if Path(name).name != name or name in ("", ".", "..") or not isinstance(digest, str):
            raise fail(f"digests.{name}", "is invalid: a file name in the model folder and its SHA-256 (hex)")
    if Path(meta["model_file"]).name != meta["model_file"] or meta["model_file"] in ("", ".", ".."):
        raise fail("model_file", f"= {meta['model_file']!r} is invalid: a file name in the model folder")
    _finite_numbers({k: meta[k] for k in ("spec", "params", "features", "target_options", "records")}, "model.json")

    def build(key: str, cls: type, data: dict) -> Any:
        names = {f.name for f in fields(cls)}
        extra = sorted(set(data) - names)
        if extra:
            raise fail(f"{key}.{extra[0]}", f"is unknown (allowed: {', '.join(sorted(names))})")
        absent = sorted(names - set(data) - (_OPTIONAL_SPEC_KEYS if cls is TrainSpec else set()))
        if absent:
            raise fail(f"{key}.{absent[0]}", "is missing")
        try:
            if cls is TrainSpec:
                # model folders from before MAP-II were fitted by ML-II
                data = {"prior": "none", **data, "channels": tuple(data.get("channels", TARGET_NAMES))}
                return TrainSpec(**data)
            if cls is VehicleParams:
                return config.from_dict(VehicleParams, data)
            if cls is FeatureSpec:
                return FeatureSpec.from_dict(data)
            return cls(**data)
        except (TypeError, ValueError, KeyError) as exc:
            raise fail(key, f"is invalid: {exc}") from None

    spec = build("spec", TrainSpec, meta["spec"])
    params = build("params", VehicleParams, meta["params"])
    fspec = build("features", FeatureSpec, meta["features"])
    topt = build("target_options", TargetOptions, meta["target_options"])
    for name, info in meta["channels"].items():
        key = f"channels.{name}"
        if name not in TARGET_NAMES:
            raise fail(key, f"is unknown (allowed: {', '.join(TARGET_NAMES)})")
        if not isinstance(info, dict) or set(info) != {"rows", "posterior"}:
            raise fail(key, "is invalid: expected {'rows': [...], 'posterior': FILE}")
        rows = info["rows"]
        if not isinstance(rows, list) or not all(isinstance(r, int) and not isinstance(r, bool) for r in rows):
            raise fail(f"{key}.rows", "has the wrong type: expected a list of integers")
        if not isinstance(info["posterior"], str):
            raise fail(f"{key}.posterior", "has the wrong type: expected a file name")
    if list(meta["channels"]) != list(spec.channels):
        raise fail("channels", f"lists {list(meta['channels'])} but 'spec.channels' is {list(spec.channels)}")
    for name, rec in meta["records"].items():
        if not isinstance(rec, dict):
            raise fail(f"records.{name}", "has the wrong type: expected an object")
        hp = rec.get("hyperparameters", {})
        if not isinstance(hp, dict):
            raise fail(f"records.{name}.hyperparameters", "has the wrong type: expected an object")
        for k, v in hp.items():
            vals = v if isinstance(v, list) else [v]
            if any(x is None for x in vals):  # write_json stores NaN / inf as null
                raise fail(f"records.{name}.hyperparameters.{k}", "is not finite (null)")
    return spec, params, fspec, topt


# ----------------------------------------------------------------------------------------------------
def train(dataset: MismatchDataset, spec: TrainSpec, params: VehicleParams, options: TargetOptions,
          *, log: Any = print, progress: bool = False) -> MismatchModel:
    """Fit one model per channel of ``spec.channels`` on ``dataset`` (module docstring).

    ``log`` receives one line per fitted channel; ``progress`` shows the optimiser's progress bar."""
    import torch

    from lmpcc.models.flags import NU_GAUSSIAN, hyperparameter_flags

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
        failed, why = final_state_check(model)
        hyp = hyperparameters(model)
        nu = hyp.get("deg_free")
        note = "≈ GP" if nu is not None and float(nu) >= NU_GAUSSIAN else ""
        flags = hyperparameter_flags(model, dataset.spec.names)
        if flags:
            note = ", ".join(([note] if note else []) + [f for f in flags if f != "deg_free_gaussian"])
        models[name], rows[name] = model, idx
        records[name] = {
            "n": int(idx.size),
            "n_available": int(valid.size),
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
            "starts": warm,
            "log_posterior": float(rec.best_value) if rec.prior is not None else None,
            "log_prior": float(rec.log_prior),
            "prior": rec.prior,
        }
        state = "FAILED" if failed else ("converged" if rec.converged else "NOT converged")
        objective = (f"log ML = {rec.log_marginal_likelihood:12.3f}  log prior = {rec.log_prior:8.3f}"
                     if rec.prior is not None else f"log ML = {rec.best_value:12.3f}")
        log(f"  {name:10s} n = {idx.size:5d}  {objective}  start {warm['kept']}  "
            f"fit {rec.time:6.2f} s  ({rec.iterations} iterations, {state}: {records[name]['message']})"
            f"{'  ' + note if note else ''}")
    if not models:
        raise ValueError("train: every channel's fit failed: " + "; ".join(r["message"] for r in records.values()))
    return MismatchModel(models, spec, params, dataset.spec, options, dataset, rows, records)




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


def collect_logs(paths: Sequence[str | Path]) -> list[Path]:
    """Log files from ``--logs`` arguments: files as given, directories searched for ``*.parquet``. Each must
    be a regular file: a FIFO or a link to a device is named as what it is (reading one would block or never
    end)."""
    from lmpcc.io import file_kind

    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.parquet") if not q.name.startswith("."))
            if not found:
                raise ValueError(f"--logs: directory {str(p)!r} holds no .parquet log")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"--logs: {str(p)!r} does not exist")
    for p in out:
        kind = file_kind(p)
        if kind != "file":
            raise ValueError(f"--logs: {str(p)!r} is not a regular file: it is {kind}")
    if not out:
        raise ValueError("--logs: give at least one run log")
    from lmpcc.data.dataset import unique_log_paths

    out, repeats = unique_log_paths(out)  # a log given twice would weigh double in the fit
    for again, first in repeats:
        what = "given twice" if str(again) == str(first) else f"the file {str(first)!r} again"
        print(f"lmpcc: --logs: {str(again)!r} is {what}; used once", file=sys.stderr)
    return out


def load_dataset(args: argparse.Namespace, params: VehicleParams, spec: FeatureSpec,
                 options: TargetOptions, part: str, paths: list[Path] | None = None) -> tuple[MismatchDataset, list[Path]]:
    """The data set of ``--logs`` (``--split paper``: the paper's ``part`` = train or test runs); ``paths``:
    the log files when the caller has collected them already."""
    paths = collect_logs(args.logs) if paths is None else paths
    ds = MismatchDataset.from_logs(paths, params, spec, options, signals=getattr(args, "signals", "measured"))
    if getattr(args, "split", "all") == "paper":
        ds = ds.select_runs(PAPER_TRAIN_RUNS if part == "train" else PAPER_TEST_RUNS)
    return ds, paths


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--logs", nargs="+", required=True, metavar="PATH",
                   help="run logs (Parquet, lmpcc.data.log schema) or directories searched for *.parquet")
    p.add_argument("--split", choices=("all", "paper"), default="all",
                   help="'all' uses every log; 'paper' keeps the paper's runs (train: DLC 55/80 + DLC-CA 55 km/h, "
                        "test: DLC 60 + DLC-CA 60 km/h) by the logs' scenario and speed metadata")
    p.add_argument("--signals", choices=SIGNAL_SOURCES, default="measured",
                   help="'measured': targets and features from the meas_* columns (what the controller sees); "
                        "'true': from the simulated plant's true_* columns (the noise-free mismatch)")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train",
        help="fit one probabilistic model per mismatch channel (dF_yF, dF_yR, dr) from run logs",
        description=__doc__.split("\n\n")[0] + " Writes the model directory and summary.json "
        "(see lmpcc.experiments.train).",
    )
    add_common_arguments(p)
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
                        "\"matern52[alpha_front,alpha_rear] + linear[vx]\"")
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


def logs_vehicle(paths: Sequence[Path]) -> VehicleParams | None:
    """The nominal vehicle the logs record (``vehicle_params`` in their metadata; None when none does).
    Logs that record different vehicles are refused: one model is the mismatch of one nominal model."""
    from lmpcc.data.log import read_log_metadata

    found: dict[str, VehicleParams] = {}
    for path in paths:
        data = read_log_metadata(path).get("vehicle_params")
        if data is not None:
            found[str(path)] = config.from_dict(VehicleParams, data, _where=f"{path}: vehicle_params")
    if not found:
        return None
    first_path, first = next(iter(found.items()))
    for path, params in found.items():
        if params != first:
            raise ValueError(
                f"--logs: {path!r} records another vehicle than {first_path!r} (mass {params.mass:g} vs "
                f"{first.mass:g} kg, ...): train one model per car"
            )
    return first


def vehicle_params(value: str | None, paths: Sequence[Path] = ()) -> VehicleParams:
    """``--vehicle`` (a name or a file) checked against the vehicle the logs record; without it the logs'
    vehicle, else the sedan."""
    from lmpcc.sim.vehicles import resolve_vehicle

    recorded = logs_vehicle(paths) if paths else None
    if value is None:
        return recorded if recorded is not None else VehicleParams()
    params = resolve_vehicle(value, "--vehicle")
    if recorded is not None and params != recorded:
        raise ValueError(
            f"--vehicle = {value!r} is invalid for these logs: they record another nominal vehicle (mass "
            f"{recorded.mass:g} kg, l_f {recorded.l_f:g} m; --vehicle has {params.mass:g} kg, {params.l_f:g} m); "
            "omit --vehicle to use theirs"
        )
    return params


def check_model_out(out: Path) -> Path:
    """``--out`` of ``train``: a new or empty folder, or a model folder an earlier ``train`` wrote (replaced as
    a whole by the new model); never a file or a folder holding anything else -- a file merely called
    ``model.json`` does not make a model folder (:func:`lmpcc.experiments.output.owned_names`)."""
    from lmpcc.experiments.output import OutputFolder

    folder = OutputFolder(out, "train")
    folder.check()
    return folder.path


def run(args: argparse.Namespace) -> int:
    wall0 = time.perf_counter()
    from lmpcc.models.kernel_expr import parse as parse_kernel

    try:  # the kernel's feature names against the chosen features, before any data are read
        parse_kernel(args.kernel, FeatureSpec(tuple(args.features)).names)
    except ValueError as err:
        raise ValueError(f"--kernel: {err}") from None
    spec = TrainSpec(model=args.model, kernel=args.kernel, n_dict=args.n_dict, channels=tuple(args.channels),
                     max_iter=args.max_iter, restarts=args.restarts, optimizer=args.optimizer, seed=args.seed,
                     deg_free=args.deg_free, min_deg_free=args.min_deg_free, dictionary=args.dictionary, init=args.init, prior=args.prior,
                     likelihood=args.likelihood)
    log_paths = collect_logs(args.logs)
    params = vehicle_params(args.vehicle, log_paths)
    fspec = FeatureSpec(tuple(args.features))
    options = TargetOptions(input_profile=args.input_profile, state=args.state)
    out = Path(args.out) if args.out else Path("out") / "train" / args.model
    from lmpcc.experiments.output import OutputFolder

    # checked (a new, empty or earlier train's folder) and locked before any data are read
    with OutputFolder(out, "train") as folder:
        return _run(args, spec, params, fspec, options, log_paths, folder, out, wall0)


def _run(args: argparse.Namespace, spec: TrainSpec, params: VehicleParams, fspec: FeatureSpec,
         options: TargetOptions, log_paths: list[Path], folder: Any, out: Path, wall0: float) -> int:
    """:func:`run` with its output folder held: fit, then write the model folder and summary.json together
    (built beside ``out`` and renamed into place: an interrupt, an error or a full disk leaves the old
    folder as it was)."""
    ds, paths = load_dataset(args, params, fspec, options, "train", log_paths)
    print(f"lmpcc train: {spec.model} ({spec.kernel}, likelihood {spec.likelihood}) on {len(ds)} rows of "
          f"{len(set(ds.run.tolist()))} run(s) "
          f"from {len(paths)} log file(s); "
          f"dropped {ds.dropped}")
    model = train(ds, spec, params, options, progress=not args.no_progress and sys.stderr.isatty())
    failed = [name for name, rec in model.records.items() if rec.get("failed")]
    summary = {
        "command": "train",
        "model": spec.model,
        "likelihood": spec.likelihood,
        "kernel": spec.kernel,
        "features": list(fspec.names),
        "n_dict": spec.n_dict,
        "dictionary": spec.dictionary,
        "logs": [str(p) for p in paths],
        "split": args.split,
        "signals": args.signals,
        "dataset": ds.summary(),
        "channels": model.records,
        "wall_time": time.perf_counter() - wall0,
        "files": {"model": "model.pt", "model_json": "model.json", "train_set": "train.parquet",
                  **{f"{c}_posterior": f"{c}.posterior.json" for c in model.channels}, "summary": "summary.json"},
    }
    summary["failed_channels"] = failed
    with folder.replace() as tmp:
        model._write(tmp)
        write_json(tmp / "summary.json", summary)
    print(f"lmpcc train: wrote {out} (summary.json, model.json) in {summary['wall_time']:.1f} s")
    if failed and not args.allow_failed:
        print(f"lmpcc train: channel(s) {', '.join(failed)} failed (see summary.json); exit 1 "
              "(--allow-failed keeps the model and exits 0)", file=sys.stderr)
        return 1
    return 0
