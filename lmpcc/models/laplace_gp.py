"""LaplaceGP: a GP prior with a non-Gaussian likelihood under the Laplace approximation (the paper's "STP").

With a :class:`~lmpcc.models.likelihoods.StudentTLikelihood` this is the model the paper calls STP: GP prior
f ~ GP(m, k), Student-t observations y_i | f_i ~ t_nu(f_i, sigma^2), and a Gaussian approximation of
p(f | y) at its mode (GPML ``likT`` + ``infLaplace`` semantics, ARD Matern 5/2 by default). It is **not** the
Student-t process of Shah, Wilson & Ghahramani (2014), whose prior itself is multivariate t
(:class:`lmpcc.models.StudentTProcess`). With a Gaussian likelihood the Laplace approximation is exact and
LaplaceGP equals :class:`~lmpcc.models.exact_gp.ExactGP`.

Prediction at a standardised input z (k = K(X, z), reference §5):

    mean   = m(z) + k^T alpha,                 alpha = dlp(f_hat)
    var_f  = k(z, z) - k^T Z k,                Z = (K + W^-1)^-1 (indefinite when some W_i < 0)
    var_y  = var_f + Var[y | f]                (Student-t: sigma^2 nu/(nu - 2), ``inf`` for nu <= 2)

then mapped to physical units by the stored :class:`~lmpcc.models.transforms.Standardize`.

Example: train a mismatch model, then swap kernel and likelihood::

    import gpytorch
    from lmpcc.models import LaplaceGP, ExactGP, StudentTLikelihood, GaussianLikelihood, fit

    # x: (n, 3) [v_x, v_y, r] features, y: (n,) a mismatch target, e.g. the front lateral force error [N]
    stp = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=4.0), transform="standardize")
    record = fit(stp, optimizer="lbfgs", max_iter=100, progress=False)
    stp.eval()
    pred = stp.predict(x_test)                      # Prediction(mean, variance, observed_variance)
    post = stp.posterior()                          # numpy a/C form for the CasADi export

    rbf = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=3))
    gauss = LaplaceGP(x, y, likelihood=GaussianLikelihood(), covar_module=rbf, transform="standardize")
    baseline = ExactGP(x, y, transform="standardize")   # the same model through gpytorch's exact inference
"""

from __future__ import annotations

import logging
import math

import gpytorch
import torch

from lmpcc.models.base import Prediction, ProbabilisticModel
from lmpcc.models.kernels import (
    StationaryGram,
    cross_kernel,
    default_kernel,
    kernel_spec,
    mean_spec,
    prior_diag,
    prior_mean_values,
)
from lmpcc.models.laplace import LaplaceDiagnostics, LaplaceOptions, LaplaceResult, laplace_evidence
from lmpcc.models.likelihoods import StudentTLikelihood, log_predictive_density, observation_variance
from lmpcc.models.likelihoods import laplace_terms as likelihood_terms
from lmpcc.models.posterior import Posterior
from lmpcc.models.transforms import Standardize, as_transform, check_inputs, check_training_data

__all__ = ["LaplaceGP", "mean_terms", "parameter_key"]

log = logging.getLogger(__name__)


class _Key:
    """Snapshot of a module's parameter values and buffer identities, for prediction caches.

    Values rather than autograd versions, because gpytorch's setters write through ``.data`` (no version
    bump); buffers (training data, transform) are compared by identity and version.
    """

    def __init__(self, module: torch.nn.Module) -> None:
        ps = [p.detach().reshape(-1) for p in module.parameters()]
        self.values = torch.cat(ps).clone() if ps else torch.zeros(0)
        self.buffers = tuple((id(b), b._version, tuple(b.shape)) for b in module.buffers())

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, _Key)
            and self.buffers == other.buffers
            and self.values.shape == other.values.shape
            and bool(torch.equal(self.values, other.values))
        )


def parameter_key(module: torch.nn.Module) -> _Key:
    """A key that compares equal as long as no parameter value and no buffer of ``module`` changed."""
    return _Key(module)


def mean_terms(mean_module: gpytorch.means.Mean, input_dim: int) -> dict:
    """``mean_constant`` and ``mean_weights`` of the Posterior for a ZeroMean, ConstantMean or LinearMean
    (the mean registry of :mod:`lmpcc.models.kernel_forms`); other means raise ``ValueError`` naming them."""
    c, w = mean_spec(mean_module, input_dim)
    return {"mean_constant": c, "mean_weights": w}


def _dense(t) -> torch.Tensor:
    return t.to_dense() if hasattr(t, "to_dense") else t


class LaplaceGP(ProbabilisticModel):
    """GP regression with a Laplace approximation of a non-Gaussian likelihood (the paper's STP).

    Not the Shah et al. Student-t process: the prior is a GP; only the noise is Student-t.

    Args:
        train_x: (n, d) training inputs (physical units).
        train_y: (n,) targets (physical units).
        likelihood: :class:`StudentTLikelihood` (default ``StudentTLikelihood()``: nu = 4, sigma^2 = 0.1 in
            standardised units), a Gaussian, logistic or contaminated-Gaussian likelihood, or any
            :class:`~lmpcc.models.likelihoods.FactorizedLikelihood` (a user's ``log_prob``).
        covar_module: gpytorch kernel; default ``ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=d))``.
        mean_module: gpytorch mean; default ``ZeroMean`` (``ConstantMean`` is exportable too).
        transform: ``None`` (identity), ``"standardize"`` or a :class:`Standardize`.
        options: :class:`LaplaceOptions` (mode search, gradient, failure policy).

    Attributes:
        diagnostics: :class:`LaplaceDiagnostics` of the latest evidence evaluation (``None`` before).
    """

    def __init__(
        self,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        likelihood=None,
        covar_module: gpytorch.kernels.Kernel | None = None,
        mean_module: gpytorch.means.Mean | None = None,
        transform: Standardize | str | None = None,
        options: LaplaceOptions | None = None,
    ) -> None:
        super().__init__()
        x, y = check_training_data(train_x, train_y)
        if options is not None and not isinstance(options, LaplaceOptions):
            raise ValueError(f"LaplaceGP.options must be a LaplaceOptions; got {type(options).__name__}")
        self.options = options or LaplaceOptions()
        self.transform = as_transform(transform, x, y)
        self.register_buffer("train_x", x)
        self.register_buffer("train_y", y)
        self.likelihood = likelihood if likelihood is not None else StudentTLikelihood()
        self.covar_module = covar_module if covar_module is not None else default_kernel(x.shape[1])
        self.mean_module = mean_module if mean_module is not None else gpytorch.means.ZeroMean()
        self.double()
        self.diagnostics: LaplaceDiagnostics | None = None
        self._alpha_last: torch.Tensor | None = None
        self._memory = None  # the last converged mode (laplace.ModeMemory), for a predicted warm start
        self._last: tuple | None = None  # (parameter key, alpha, Z, x_std) of the latest evaluation
        self._cache: tuple | None = None

    # ---- data in model coordinates -----------------------------------------------------------
    @property
    def input_dim(self) -> int:
        return int(self.train_x.shape[1])

    @property
    def num_data(self) -> int:
        return int(self.train_x.shape[0])

    def _xy_std(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.transform.transform_inputs(self.train_x), self.transform.transform_outputs(self.train_y)

    def _prior(self, xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        K = _dense(self.covar_module(xs))
        m = self.mean_module(xs).reshape(-1)
        if m.numel() != xs.shape[0]:
            m = m.expand(xs.shape[0])
        return K, m

    # ---- evidence ----------------------------------------------------------------------------
    def laplace(self) -> LaplaceResult:
        """Run the Laplace approximation at the current hyperparameters (differentiable ``nlz``)."""
        xs, ys = self._xy_std()
        contraction = None
        if self.options.gradient == "analytic" and StationaryGram.supports(self.covar_module, xs):
            # closed-form kernel matrix and kernel-gradient contraction (no autograd through n^2 d terms)
            gram = StationaryGram(self.covar_module, xs)
            K = gram.K
            m = self.mean_module(xs).reshape(-1).expand(xs.shape[0])
            contraction = gram.contraction if torch.is_grad_enabled() else None
        else:
            K, m = self._prior(xs)
        res = laplace_evidence(
            K, m, ys, self.likelihood, self.options, alpha_init=self._alpha_last, kernel_contraction=contraction,
            memory=self._memory,
        )
        self._memory = res.extra.get("memory", self._memory)
        if res.Z is not None:
            # prediction at unchanged hyperparameters (e.g. right after fit) reuses this evaluation
            self._last = (parameter_key(self), res.alpha.detach(), res.Z.detach(), xs.detach())
        self.diagnostics = res.diagnostics
        if res.diagnostics.positive_definite and bool(torch.isfinite(res.alpha).all()):
            self._alpha_last = res.alpha.detach()
        return res

    def log_marginal_likelihood(self) -> torch.Tensor:
        """Approximate total log marginal likelihood of the physical targets (Laplace; ``-inf`` on failure).

        Equal to -nlZ of the standardised targets plus ``-n log(output_scale)``; differentiable in every
        kernel, likelihood and mean hyperparameter (exact gradient including the implicit terms).
        """
        res = self.laplace()
        return -res.nlz + self.transform.log_jacobian(self.num_data)

    # ---- prediction ----------------------------------------------------------------------------
    def train(self, mode: bool = True) -> LaplaceGP:
        super().train(mode)
        self._cache = None
        if not mode:
            self._memory = None  # only a fit's next evaluation uses it; it holds two n x n matrices
        return self

    def _terms(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(alpha, Z, x_std) at the current hyperparameters; cached in eval mode."""
        key = parameter_key(self)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        if self._last is not None and self._last[0] == key:
            terms = self._last[1:]
            if not self.training:
                self._cache = (key, terms)
            return terms
        with torch.no_grad():
            res = self.laplace()
            if res.Z is None:
                raise RuntimeError(
                    "LaplaceGP: no Laplace posterior at these hyperparameters (the mode search ended at a point "
                    f"that is not a maximum): {res.diagnostics}"
                )
            terms = (res.alpha.detach(), res.Z.detach(), self._xy_std()[0])
        if not self.training:
            self._cache = (parameter_key(self), terms)
        return terms

    def predict(self, x: torch.Tensor) -> Prediction:
        """Predictive moments at physical inputs ``x`` (q, d), in physical output units.

        ``observed_variance`` is ``inf`` for a Student-t likelihood with nu <= 2 (no finite variance).
        """
        xq = check_inputs(x, self.input_dim)
        alpha, Z, xs = self._terms()
        with torch.no_grad():
            zq = self.transform.transform_inputs(xq)
            Ks = cross_kernel(self.covar_module, xs, zq)  # (n, q), the Posterior's formula
            kss = prior_diag(self.covar_module, zq)
            mq = prior_mean_values(self.mean_module, zq)
            mean = mq + Ks.T @ alpha
            var = kss - ((Z @ Ks) * Ks).sum(0)
            n_neg = int((var < 0).sum())
            if n_neg:
                log.debug("LaplaceGP.predict: clamped %d negative latent variances (min %.3g)", n_neg, float(var.min()))
            var = var.clamp_min(0.0)
            obs = observation_variance(self.likelihood, allow_inf=True)
            t = self.transform
            return t.untransform_prediction(mean, var, var + obs)

    def loo_mean(self) -> torch.Tensor:
        """Approximate leave-one-out means E[f_i | y_-i] at the training inputs (physical units): LA-LOO.

        The Laplace posterior is Gaussian, q(f) = N(f_hat, Sigma) with Sigma = K - K (K + W^-1)^-1 K, and
        each likelihood term enters it as a Gaussian site of precision W_i and linear term W_i f_hat_i + g_i
        (g = dlog p / df at the mode = alpha). Removing site i from the marginal q(f_i) leaves the cavity

            mu_-i = f_hat_i - g_i Sigma_ii / (1 - W_i Sigma_ii),

        the approximate LOO mean of Vehtari et al. (2016, JMLR 17, "Bayesian leave-one-out cross-validation
        approximations for Gaussian latent variable models", LA-LOO). W_i < 0 (a Student-t outlier) is
        allowed; a point whose cavity precision 1/Sigma_ii - W_i is not positive gets NaN. With a Gaussian
        likelihood it is the exact LOO mean y_i - [K_y^-1 r]_i / [K_y^-1]_ii. No refit, O(n^2) after the
        cached posterior.
        """
        alpha, Z, xs = self._terms()
        with torch.no_grad():
            _, ys = self._xy_std()
            K, m = self._prior(xs)
            f = K @ alpha + m
            W = -likelihood_terms(self.likelihood, ys, f)[2]
            S = torch.diagonal(K) - ((K @ Z) * K).sum(1)
            denom = 1.0 - W * S
            ok = (S > 0) & (denom > 1e-12 * torch.clamp(W.abs() * S, min=1.0))
            mu = torch.where(ok, f - alpha * S / torch.where(ok, denom, torch.ones_like(denom)),
                             torch.full_like(f, math.nan))
            return self.transform.untransform_mean(mu)

    def log_predictive_density(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Per-point log p(y_i* | data) at physical (x, y): 20-point Gauss-Hermite over the latent Gaussian
        (in log space, so far outliers do not underflow), in physical units (Jacobian of the transform
        included). Gaussian likelihoods use the closed form."""
        yq = torch.as_tensor(y, dtype=torch.float64).reshape(-1)
        pred = self.predict(x)
        if yq.shape[0] != pred.mean.shape[0]:
            raise ValueError(f"y has {yq.shape[0]} values but x has {pred.mean.shape[0]} rows")
        t = self.transform
        s = t.output_scale
        mu, var = (pred.mean - t.output_shift) / s, pred.variance / s**2
        ys = t.transform_outputs(yq)
        with torch.no_grad():
            if isinstance(self.likelihood, gpytorch.likelihoods.GaussianLikelihood):
                v = var + self.likelihood.noise.reshape(())
                lp = -0.5 * (torch.log(2 * math.pi * v) + (ys - mu) ** 2 / v)
            else:
                lp = log_predictive_density(self.likelihood, ys, mu, var)
        return lp - torch.log(s)

    def posterior(self) -> Posterior:
        """Frozen a/C terms: a = alpha, C = (K + W^-1)^-1 (dense, possibly indefinite), with transforms."""
        alpha, Z, xs = self._terms()
        obs = float(observation_variance(self.likelihood, allow_inf=True).detach())
        lik = self.likelihood
        meta = {"model": "LaplaceGP", "likelihood": type(lik).__name__}
        if hasattr(lik, "hyperparameter_values"):  # FactorizedLikelihood: every named hyperparameter
            meta.update(lik.hyperparameter_values())
        else:
            if hasattr(lik, "deg_free"):
                meta["deg_free"] = float(lik.deg_free.detach().reshape(()))
            if hasattr(lik, "noise"):
                meta["noise"] = float(lik.noise.detach().reshape(()))
        if self.diagnostics is not None:
            meta["n_negative_w"] = self.diagnostics.n_negative_w
        return Posterior(
            inputs=xs.detach().cpu().numpy(),
            a=alpha.cpu().numpy(),
            C=Z.cpu().numpy(),
            kernel=kernel_spec(self.covar_module, self.input_dim),
            **mean_terms(self.mean_module, self.input_dim),
            observation_variance=obs if math.isfinite(obs) else math.inf,
            **self.transform.numpy_terms(self.input_dim),
            meta=meta,
        )
