"""The true Student-t process of Shah, Wilson & Ghahramani (2014), exact inference.

**Not the paper's "STP".** The L-MPCC paper's STP is a GP prior with a Student-t *likelihood* and Laplace
inference (:class:`lmpcc.models.LaplaceGP` with :class:`lmpcc.models.StudentTLikelihood`); its latent
posterior is Gaussian and each training point is down-weighted by its own residual. The model here puts a
multivariate-t *prior* on the whole target vector (reference ``laplace-student-t.md`` §7):

    y ~ MVT_n(nu, m, K_y),   K_y = K(X, X) + sigma_n^2 I   (covariance parameterisation, nu > 2)

so the noise is folded into the covariance (a t process plus independent noise is not a t process). With
r = y - m, alpha = K_y^{-1} r, beta = r^T alpha:

    log p(y) = lnG((nu+n)/2) - lnG(nu/2) - (n/2) ln((nu-2) pi) - 1/2 ln|K_y| - (nu+n)/2 ln(1 + beta/(nu-2))

and the predictive distribution is y* | y ~ MVT(nu + n, mu*, Cov*):

    mu*  = m* + K*^T alpha
    Cov* = (nu + beta - 2)/(nu + n - 2) * (K** - K*^T K_y^{-1} K*)      (K** with the noise diagonal for y*)

The mean is the GP mean; the variance is the GP variance times one scalar that depends on the training
data only through beta (it grows when the targets are less likely under the prior than expected). As
nu -> inf the model becomes the exact GP with noise sigma_n^2.

Parameterisation: nu = 2 + softplus(raw_nu) + 1e-6 (so the covariance exists), sigma_n^2 > 1e-8 via a
gpytorch ``GreaterThan`` constraint. All maths in float64, in the coordinates of the model's
:class:`~lmpcc.models.transforms.Standardize` transform; :meth:`StudentTProcess.log_marginal_likelihood`
adds the transform's log-Jacobian so it is the density of the targets as given.
"""

from __future__ import annotations

import math
from typing import Any

import gpytorch
import torch
from gpytorch.constraints import GreaterThan

from lmpcc.models.base import Prediction, ProbabilisticModel
from lmpcc.models.kernels import cross_kernel, default_kernel, kernel_spec, prior_diag, prior_mean_values
from lmpcc.models.laplace_gp import mean_terms, parameter_key
from lmpcc.models.posterior import Posterior
from lmpcc.models.transforms import Standardize, as_transform, check_inputs, check_training_data

__all__ = ["StudentTProcess", "mvt_log_density"]

_NU_EPS = 1e-6


# ---- helpers shared by the lmpcc baselines (student_t_process, sparse, sparse_student_t) -------------
def dense(k: Any) -> torch.Tensor:
    """A gpytorch lazy kernel result (or a tensor) as a dense tensor."""
    return k.to_dense() if hasattr(k, "to_dense") else k


def kernel_diag(kernel: gpytorch.kernels.Kernel, x: torch.Tensor) -> torch.Tensor:
    return dense(kernel(x, x, diag=True)).reshape(-1)


def mean_values(mean: gpytorch.means.Mean, x: torch.Tensor) -> torch.Tensor:
    m = mean(x).reshape(-1)
    return m if m.numel() == x.shape[0] else m.expand(x.shape[0])


def resolve_modules(owner: str, covar_module, mean_module, d: int):
    """The given gpytorch kernel and mean, or the defaults ScaleKernel(Matern 5/2 ARD) and ZeroMean."""
    if covar_module is None:
        covar_module = default_kernel(d)
    if not isinstance(covar_module, gpytorch.kernels.Kernel):
        raise ValueError(f"{owner}.covar_module = {covar_module!r} is invalid: expected a gpytorch.kernels.Kernel")
    if mean_module is None:
        mean_module = gpytorch.means.ZeroMean()
    if not isinstance(mean_module, gpytorch.means.Mean):
        raise ValueError(f"{owner}.mean_module = {mean_module!r} is invalid: expected a gpytorch.means.Mean")
    return covar_module, mean_module


def versions_meta() -> dict[str, str]:
    import lmpcc

    return {"lmpcc": str(lmpcc.__version__), "torch": str(torch.__version__), "gpytorch": str(gpytorch.__version__)}


# ---- the model ------------------------------------------------------------------------------------
def mvt_log_density(r: torch.Tensor, K_y: torch.Tensor, nu: torch.Tensor | float) -> torch.Tensor:
    """log MVT_n(r; nu, 0, K_y) in the covariance parameterisation (shape matrix (nu-2)/nu K_y), nu > 2.

    Differentiable in ``r``, ``K_y`` and ``nu`` (Cholesky of K_y; raises ``torch.linalg.LinAlgError`` when
    K_y is not positive definite).
    """
    nu = torch.as_tensor(nu, dtype=K_y.dtype)
    n = r.shape[0]
    L = torch.linalg.cholesky(K_y)
    v = torch.linalg.solve_triangular(L, r[:, None], upper=False)[:, 0]
    beta = v @ v
    logdet = 2.0 * torch.log(torch.diagonal(L)).sum()
    return (
        torch.lgamma(0.5 * (nu + n))
        - torch.lgamma(0.5 * nu)
        - 0.5 * n * torch.log((nu - 2.0) * math.pi)
        - 0.5 * logdet
        - 0.5 * (nu + n) * torch.log1p(beta / (nu - 2.0))
    )


class StudentTProcess(ProbabilisticModel):
    """Exact Student-t process regression (Shah et al. 2014); see the module docstring for the maths.

    Args:
        train_x: (n, d) training inputs (physical units).
        train_y: (n,) targets.
        covar_module: a gpytorch kernel on standardised inputs; default ``ScaleKernel(MaternKernel(nu=2.5,
            ard_num_dims=d))`` from :func:`lmpcc.models.kernels.default_kernel`.
        mean_module: gpytorch mean; default ``ZeroMean`` (``ConstantMean`` is exportable too).
        nu: initial degrees of freedom (> 2).
        noise: initial noise variance sigma_n^2 folded into K_y (standardised output units).
        learn_nu: train nu with the other hyperparameters (otherwise it stays fixed).
        transform: ``None`` (identity), ``"standardize"`` or a :class:`Standardize`.
        jitter: added to the diagonal of K_y for the factorisation (part of the model, so prediction and
            the Posterior include it in the noise).
    """

    def __init__(
        self,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        covar_module: gpytorch.kernels.Kernel | None = None,
        mean_module: gpytorch.means.Mean | None = None,
        transform: Standardize | str | None = None,
        *,
        nu: float = 5.0,
        noise: float = 0.1,
        learn_nu: bool = True,
        jitter: float = 1e-8,
    ) -> None:
        super().__init__()
        x, y = check_training_data(train_x, train_y)
        if not (math.isfinite(float(nu)) and float(nu) > 2.0 + _NU_EPS):
            raise ValueError(f"StudentTProcess.nu = {nu!r} is invalid: allowed (2, inf)")
        if not (math.isfinite(float(noise)) and float(noise) > 1e-8):
            raise ValueError(f"StudentTProcess.noise = {noise!r} is invalid: allowed (1e-8, inf) (sigma_n^2)")
        if not (math.isfinite(float(jitter)) and float(jitter) >= 0):
            raise ValueError(f"StudentTProcess.jitter = {jitter!r} is invalid: allowed [0, inf)")
        self.transform = as_transform(transform, x, y)
        self.register_buffer("train_x", x)
        self.register_buffer("train_y", y)
        self.covar_module, self.mean_module = resolve_modules("StudentTProcess", covar_module, mean_module, x.shape[1])
        self.jitter = float(jitter)
        self.raw_nu = torch.nn.Parameter(torch.zeros((), dtype=torch.float64), requires_grad=bool(learn_nu))
        self.raw_noise = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))
        self.register_constraint("raw_noise", GreaterThan(1e-8))
        self.nu = float(nu)
        self.noise = float(noise)
        self.double()
        self._cache: tuple | None = None

    # ---- hyperparameters -----------------------------------------------------------------
    def register_constraint(self, name: str, constraint) -> None:
        self.add_module(name + "_constraint", constraint)

    @property
    def nu(self) -> torch.Tensor:
        return 2.0 + torch.nn.functional.softplus(self.raw_nu) + _NU_EPS

    @nu.setter
    def nu(self, value: float) -> None:
        v = float(value) - 2.0 - _NU_EPS
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"StudentTProcess.nu = {value!r} is invalid: allowed (2, inf)")
        raw = v + math.log(-math.expm1(-v))  # inverse softplus, stable for large v
        with torch.no_grad():
            self.raw_nu.fill_(raw)
        self._cache = None

    @property
    def noise(self) -> torch.Tensor:
        return self.raw_noise_constraint.transform(self.raw_noise)

    @noise.setter
    def noise(self, value: float) -> None:
        if not (math.isfinite(float(value)) and float(value) > 1e-8):
            raise ValueError(f"StudentTProcess.noise = {value!r} is invalid: allowed (1e-8, inf)")
        with torch.no_grad():
            self.raw_noise.copy_(self.raw_noise_constraint.inverse_transform(torch.tensor(float(value), dtype=torch.float64)))
        self._cache = None

    @property
    def num_data(self) -> int:
        return int(self.train_x.shape[0])

    @property
    def input_dim(self) -> int:
        return int(self.train_x.shape[1])

    def train(self, mode: bool = True) -> StudentTProcess:
        self._cache = None
        return super().train(mode)

    # ---- evidence ------------------------------------------------------------------------
    def _std_data(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.transform.transform_inputs(self.train_x), self.transform.transform_outputs(self.train_y)

    def _K_y(self, xs: torch.Tensor) -> torch.Tensor:
        K = dense(self.covar_module(xs, xs))
        n = xs.shape[0]
        return K + (self.noise + self.jitter) * torch.eye(n, dtype=K.dtype)

    def log_marginal_likelihood(self) -> torch.Tensor:
        """Exact log p(y) of the targets (physical units), differentiable in nu, sigma_n^2, kernel and mean."""
        xs, ys = self._std_data()
        r = ys - mean_values(self.mean_module, xs)
        return mvt_log_density(r, self._K_y(xs), self.nu) + self.transform.log_jacobian(self.num_data)

    # ---- prediction ----------------------------------------------------------------------
    def _terms(self) -> dict[str, torch.Tensor]:
        key = parameter_key(self)
        if self._cache is None or self.training or self._cache[0] != key:
            with torch.no_grad():
                xs, ys = self._std_data()
                r = ys - mean_values(self.mean_module, xs)
                L = torch.linalg.cholesky(self._K_y(xs))
                a = torch.cholesky_solve(r[:, None], L)[:, 0]
                C = torch.cholesky_inverse(L)
                beta = r @ a
                nu = self.nu.detach()
                n = self.num_data
                scale = (nu + beta - 2.0) / (nu + n - 2.0)
                cache = {"xs": xs, "a": a, "C": 0.5 * (C + C.T), "beta": beta, "scale": scale,
                         "noise": self.noise.detach() + self.jitter}
            if not self.training:
                self._cache = (parameter_key(self), cache)
            return cache
        return self._cache[1]

    def predict(self, x: torch.Tensor) -> Prediction:
        """Mean, latent variance Cov*(f) and observed variance Cov*(y) at physical inputs ``x`` (q, d).

        Both variances carry the data-dependent factor (nu + beta - 2)/(nu + n - 2); they are the
        diagonal of the multivariate-t covariance (not of its shape matrix).
        """
        z = check_inputs(x, self.input_dim)
        t = self._terms()
        with torch.no_grad():
            zs = self.transform.transform_inputs(z)
            Ku = cross_kernel(self.covar_module, t["xs"], zs)
            mean = prior_mean_values(self.mean_module, zs) + Ku.T @ t["a"]
            kss = prior_diag(self.covar_module, zs)
            var = (t["scale"] * (kss - torch.einsum("iq,ij,jq->q", Ku, t["C"], Ku))).clamp_min(0.0)
            obs = var + t["scale"] * t["noise"]
            return self.transform.untransform_prediction(mean, var, obs)

    def loo_mean(self) -> torch.Tensor:
        """Exact leave-one-out means at the training inputs (physical units). The Student-t process's
        predictive mean is the GP's with K_y (Shah et al. 2014), so its LOO mean is
        y_i - [K_y^-1 r]_i / [K_y^-1]_ii as for the exact GP."""
        t = self._terms()
        with torch.no_grad():
            ys = self.transform.transform_outputs(self.train_y)
            return self.transform.untransform_mean(ys - t["a"] / torch.diagonal(t["C"]))

    def variance_scale(self) -> float:
        """The factor (nu + beta - 2)/(nu + n - 2) of the predictive covariance at the current state."""
        return float(self._terms()["scale"])

    def posterior(self) -> Posterior:
        """a = K_y^{-1}(y - m), C = K_y^{-1}, variance_scale (nu+beta-2)/(nu+n-2), noise times that scale."""
        t = self._terms()
        return Posterior(
            inputs=t["xs"].numpy().copy(),
            a=t["a"].numpy().copy(),
            C=t["C"].numpy().copy(),
            kernel=kernel_spec(self.covar_module, self.input_dim),
            **mean_terms(self.mean_module, self.input_dim),
            observation_variance=float(t["scale"] * t["noise"]),
            variance_scale=float(t["scale"]),
            **self.transform.numpy_terms(self.input_dim),
            meta={"model": "StudentTProcess", "nu": float(self.nu.detach()), "noise": float(self.noise.detach()),
                  "num_data": self.num_data, **versions_meta()},
        )

    def extra_repr(self) -> str:
        return f"n={self.num_data}, d={self.input_dim}, nu={float(self.nu.detach()):.4g}, noise={float(self.noise.detach()):.4g}"
