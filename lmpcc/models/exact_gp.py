"""ExactGP: the Gaussian-likelihood baseline, with gpytorch's exact inference underneath.

    log p(y) = -1/2 (y - m)^T K_y^-1 (y - m) - 1/2 log|K_y| - n/2 log(2 pi),     K_y = K + sigma_n^2 I

computed by ``gpytorch.mlls.ExactMarginalLogLikelihood`` (which returns it divided by n; here times n, the
total) under ``max_cholesky_size`` large enough that gpytorch always uses a Cholesky factorisation (no
iterative solver). Predictions use the export form a = K_y^-1 (y - m), C = K_y^-1 (observation variance
sigma_n^2), which equals gpytorch's exact predictive distribution (:meth:`ExactGP.gpytorch_predict`).
"""

from __future__ import annotations

import gpytorch
import torch

from lmpcc.models.base import Prediction, ProbabilisticModel
from lmpcc.models.kernels import cross_kernel, default_kernel, kernel_spec, prior_diag, prior_mean_values
from lmpcc.models.laplace_gp import _dense, mean_terms, parameter_key
from lmpcc.models.likelihoods import GaussianLikelihood
from lmpcc.models.posterior import Posterior
from lmpcc.models.transforms import Standardize, as_transform, check_inputs, check_training_data

__all__ = ["ExactGP"]

_EXACT = 10**9  # max_cholesky_size: always Cholesky


class _GpytorchExactGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, mean_module, covar_module) -> None:
        super().__init__(x, y, likelihood)
        self.mean_module = mean_module
        self.covar_module = covar_module

    def forward(self, x):
        m = self.mean_module(x)
        if m.ndim == 0 or m.shape[-1] != x.shape[0]:
            m = m.expand(x.shape[0])
        return gpytorch.distributions.MultivariateNormal(m, self.covar_module(x))


class ExactGP(ProbabilisticModel):
    """Exact GP regression with Gaussian noise.

    Args:
        train_x: (n, d) inputs; train_y: (n,) targets (physical units).
        likelihood: a gpytorch ``GaussianLikelihood`` (default :class:`lmpcc.models.GaussianLikelihood`,
            noise 0.1 in model units).
        covar_module: default ``ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=d))``.
        mean_module: default ``ZeroMean``.
        transform: ``None``, ``"standardize"`` or a :class:`Standardize`.
    """

    def __init__(
        self,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        likelihood: gpytorch.likelihoods.GaussianLikelihood | None = None,
        covar_module: gpytorch.kernels.Kernel | None = None,
        mean_module: gpytorch.means.Mean | None = None,
        transform: Standardize | str | None = None,
    ) -> None:
        super().__init__()
        x, y = check_training_data(train_x, train_y)
        likelihood = likelihood if likelihood is not None else GaussianLikelihood()
        if not isinstance(likelihood, gpytorch.likelihoods.GaussianLikelihood):
            raise ValueError(
                f"ExactGP.likelihood must be a GaussianLikelihood; got {type(likelihood).__name__} "
                "(use LaplaceGP for a Student-t, logistic, contaminated or other non-Gaussian likelihood)"
            )
        self.transform = as_transform(transform, x, y)
        self.register_buffer("train_x", x)
        self.register_buffer("train_y", y)
        xs = self.transform.transform_inputs(x)
        ys = self.transform.transform_outputs(y)
        covar_module = covar_module if covar_module is not None else default_kernel(x.shape[1])
        mean_module = mean_module if mean_module is not None else gpytorch.means.ZeroMean()
        self.gp = _GpytorchExactGP(xs, ys, likelihood, mean_module, covar_module)
        self.mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, self.gp)
        self.double()
        self._key = None

    @property
    def likelihood(self) -> gpytorch.likelihoods.GaussianLikelihood:
        return self.gp.likelihood

    @property
    def covar_module(self) -> gpytorch.kernels.Kernel:
        return self.gp.covar_module

    @property
    def mean_module(self) -> gpytorch.means.Mean:
        return self.gp.mean_module

    @property
    def input_dim(self) -> int:
        return int(self.train_x.shape[1])

    @property
    def num_data(self) -> int:
        return int(self.train_x.shape[0])

    def log_marginal_likelihood(self) -> torch.Tensor:
        """Total exact log marginal likelihood of the physical targets (gpytorch's value times n)."""
        xs = self.gp.train_inputs[0]
        was = self.gp.training
        self.gp.train()
        try:
            with gpytorch.settings.max_cholesky_size(_EXACT):
                out = self.gp(xs)
                val = self.mll(out, self.gp.train_targets) * self.num_data
        finally:
            self.gp.train(was)
        return val + self.transform.log_jacobian(self.num_data)

    def train(self, mode: bool = True) -> ExactGP:
        super().train(mode)
        self._key = None
        return self

    def _terms(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(a, C) = (K_y^-1 (y - m), K_y^-1) by Cholesky; cached in eval mode."""
        key = parameter_key(self)
        if self._key is not None and self._key[0] == key:
            return self._key[1]
        with torch.no_grad():
            xs = self.gp.train_inputs[0]
            ys = self.gp.train_targets
            K = _dense(self.covar_module(xs))
            m = self.mean_module(xs).reshape(-1).expand(xs.shape[0])
            noise = self.likelihood.noise.reshape(())
            Ky = K + noise * torch.eye(xs.shape[0], dtype=K.dtype)
            L = torch.linalg.cholesky(Ky)
            a = torch.cholesky_solve((ys - m)[:, None], L)[:, 0]
            C = torch.cholesky_inverse(L)
        if not self.training:
            self._key = (key, (a, C))
        return a, C

    def predict(self, x: torch.Tensor) -> Prediction:
        """Exact predictive moments at physical inputs ``x`` (q, d) in physical units.

        Evaluated in the a/C form of :meth:`posterior` with the Posterior's kernel formula
        (:func:`~lmpcc.models.kernels.cross_kernel`), so ``predict`` and ``posterior()`` agree to round-off;
        it equals gpytorch's exact predictive distribution (see :meth:`gpytorch_predict`).
        """
        xq = check_inputs(x, self.input_dim)
        a, C = self._terms()
        with torch.no_grad():
            zq = self.transform.transform_inputs(xq)
            xs = self.gp.train_inputs[0]
            Ks = cross_kernel(self.covar_module, xs, zq)
            kss = prior_diag(self.covar_module, zq)
            mean = prior_mean_values(self.mean_module, zq) + Ks.T @ a
            var = (kss - ((C @ Ks) * Ks).sum(0)).clamp_min(0.0)
            noise = self.likelihood.noise.reshape(()).detach()
        t = self.transform
        return t.untransform_prediction(mean, var, var + noise)

    def loo_mean(self) -> torch.Tensor:
        """Exact leave-one-out means E[f_i | y_-i] at the training inputs (physical units), at the current
        hyperparameters: y_i - [K_y^-1 (y - m)]_i / [K_y^-1]_ii (Rasmussen and Williams 2006, eq. 5.12)."""
        a, C = self._terms()
        with torch.no_grad():
            return self.transform.untransform_mean(self.gp.train_targets - a / torch.diagonal(C))

    def gpytorch_predict(self, x: torch.Tensor) -> Prediction:
        """The same moments through gpytorch's exact prediction strategy (Cholesky, no fast_pred_var)."""
        xq = check_inputs(x, self.input_dim)
        zq = self.transform.transform_inputs(xq)
        was = self.gp.training
        self.gp.train()  # drops gpytorch's prediction cache
        self.gp.eval()
        try:
            with torch.no_grad(), gpytorch.settings.max_cholesky_size(_EXACT), gpytorch.settings.fast_pred_var(False):
                post = self.gp(zq)
                mean = post.mean
                var = post.variance.clamp_min(0.0)
        finally:
            self.gp.train(was)
        noise = self.likelihood.noise.reshape(()).detach()
        t = self.transform
        return t.untransform_prediction(mean, var, var + noise)

    def log_predictive_density(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Per-point log N(y_i* | mean, observed variance) at physical (x, y)."""
        yq = torch.as_tensor(y, dtype=torch.float64).reshape(-1)
        p = self.predict(x)
        if yq.shape[0] != p.mean.shape[0]:
            raise ValueError(f"y has {yq.shape[0]} values but x has {p.mean.shape[0]} rows")
        v = p.observed_variance
        return -0.5 * (torch.log(2 * torch.pi * v) + (yq - p.mean) ** 2 / v)

    def posterior(self) -> Posterior:
        """a = K_y^-1 (y - m), C = K_y^-1 (numpy), with the transforms and sigma_n^2."""
        a, C = self._terms()
        xs = self.gp.train_inputs[0]
        noise = float(self.likelihood.noise.detach().reshape(()))
        return Posterior(
            inputs=xs.detach().cpu().numpy(),
            a=a.cpu().numpy(),
            C=C.cpu().numpy(),
            kernel=kernel_spec(self.covar_module, self.input_dim),
            **mean_terms(self.mean_module, self.input_dim),
            observation_variance=noise,
            **self.transform.numpy_terms(self.input_dim),
            meta={"model": "ExactGP", "likelihood": type(self.likelihood).__name__, "noise": noise},
        )
