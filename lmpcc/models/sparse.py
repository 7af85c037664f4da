"""Sparse Gaussian-process models over M inducing inputs Z: collapsed SGPR (VFE or FITC) and SVGP.

Notation: K_uu = K(Z, Z) + jitter I = L_u L_u^T, A = L_u^{-1} K_uf (M x n), Q_ff = A^T A (the Nystrom
approximation of K_ff), r = y - m(X).

**SparseGP** (``method="vfe"``: Titsias 2009; ``method="fitc"``: Snelson & Ghahramani 2006). Both are
N(y | m, Q_ff + D) with a diagonal D:

    VFE:  D = sigma_n^2 I,                             bound  log N(y | m, Q_ff + D) - tr(K_ff - Q_ff) / (2 sigma_n^2)
    FITC: D = diag(K_ff - Q_ff) + sigma_n^2 I,         evidence log N(y | m, Q_ff + D)

evaluated in O(n M^2) through B = I + A D^{-1} A^T = L_B L_B^T, c = L_B^{-1} A D^{-1} r:

    log N = -1/2 [ sum log D + 2 sum log diag L_B + r^T D^{-1} r - c^T c + n log 2 pi ].

The VFE value is a lower bound on the exact GP log marginal likelihood; with Z = X both equal it. The
predictive terms (reference §6), with Sigma_u = (K_uu + K_uf D^{-1} K_fu)^{-1} = L_u^{-T} B^{-1} L_u^{-1}:

    a = Sigma_u K_uf D^{-1} r = L_u^{-T} L_B^{-T} c,        C = K_uu^{-1} - Sigma_u = L_u^{-T} (I - B^{-1}) L_u^{-1},

observed variance + sigma_n^2.

**SVGP** (Hensman et al. 2013), whitened: u = m(Z) + L_u v, q(v) = N(m~, S~), S~ = L_S L_S^T. At inputs x,
with A_x = L_u^{-1} K_ux, q(f_x) = N(m(x) + A_x^T m~, k_xx - |A_x|^2 + |L_S^T A_x|^2) and

    ELBO = sum_i E_q[log p(y_i | f_i)] - KL(N(m~, S~) || N(0, I)),
    KL   = 1/2 [tr S~ + m~^T m~ - M - log|S~|],

estimated without bias from minibatches (sum scaled by n / b), so it scales to tens of thousands of points
(:func:`train_minibatch`). The expected log-likelihood is analytic for a Gaussian and a 20-point
Gauss-Hermite rule otherwise (any likelihood of :mod:`lmpcc.models.likelihoods`). Export form:
a = L_u^{-T} m~, C = L_u^{-T} (I - S~) L_u^{-1}.

All models keep Z in the standardised input coordinates of their transform; the default Z are k-means
centres of the (standardised) training inputs (:mod:`lmpcc.models.inducing`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import gpytorch
import numpy as np
import torch

from lmpcc.config import check_range
from lmpcc.models import likelihoods as lik_mod
from lmpcc.models.base import Prediction, ProbabilisticModel
from lmpcc.models.fit import FitRecord
from lmpcc.models.inducing import INDUCING_METHODS, select_inducing
from lmpcc.models.kernels import cross_kernel, kernel_spec, prior_diag, prior_mean_values
from lmpcc.models.laplace_gp import mean_terms, parameter_key
from lmpcc.models.likelihoods import GaussianLikelihood
from lmpcc.models.posterior import Posterior
from lmpcc.models.student_t_process import (
    dense,
    kernel_diag,
    mean_values,
    resolve_modules,
    versions_meta,
)
from lmpcc.models.transforms import Standardize, as_transform, check_inputs, check_training_data

__all__ = ["SPARSE_METHODS", "SVGP", "SparseGP", "train_minibatch"]

SPARSE_METHODS = ("vfe", "fitc")
_LOG_2PI = math.log(2.0 * math.pi)
_GH_POINTS = 20


class _InducingBase(ProbabilisticModel):
    """Data, transform, kernel, mean, likelihood and inducing inputs shared by the sparse models."""

    _name = "sparse"

    def __init__(self, train_x, train_y, likelihood, covar_module, mean_module, transform,
                 num_inducing, inducing_points, inducing_method, learn_inducing, jitter, seed) -> None:
        super().__init__()
        x, y = check_training_data(train_x, train_y)
        check_range(self._name, "jitter", float(jitter), 0.0, math.inf, low_open=False)
        self.transform = as_transform(transform, x, y)
        self.register_buffer("train_x", x)
        self.register_buffer("train_y", y)
        self.covar_module, self.mean_module = resolve_modules(self._name, covar_module, mean_module, x.shape[1])
        self.likelihood = likelihood
        self.jitter = float(jitter)
        xs = self.transform.transform_inputs(x)
        if inducing_points is not None:
            Z = torch.as_tensor(inducing_points, dtype=torch.float64)
            if Z.ndim != 2 or Z.shape[1] != x.shape[1] or Z.shape[0] < 1:
                raise ValueError(
                    f"{self._name}.inducing_points must have shape (M, {x.shape[1]}); got {tuple(Z.shape)}"
                )
            if not torch.isfinite(Z).all():
                raise ValueError(f"{self._name}.inducing_points contain NaN or inf")
            Z = self.transform.transform_inputs(Z)  # given in physical units
        else:
            if inducing_method not in INDUCING_METHODS:
                raise ValueError(
                    f"{self._name}.inducing_method = {inducing_method!r} is invalid: allowed {', '.join(INDUCING_METHODS)}"
                )
            if not isinstance(num_inducing, int) or isinstance(num_inducing, bool) or num_inducing < 1:
                raise ValueError(f"{self._name}.num_inducing = {num_inducing!r} is invalid: allowed integers >= 1")
            M = min(int(num_inducing), x.shape[0])
            kern = self.covar_module.double() if inducing_method == "greedy" else None
            Z = select_inducing(xs, M, inducing_method, kernel=kern, seed=seed)
        self.inducing_points = torch.nn.Parameter(Z.detach().clone(), requires_grad=bool(learn_inducing))
        self.double()
        self._cache = None

    @property
    def input_dim(self) -> int:
        return int(self.train_x.shape[1])

    @property
    def num_data(self) -> int:
        return int(self.train_x.shape[0])

    @property
    def num_inducing(self) -> int:
        return int(self.inducing_points.shape[0])

    def train(self, mode: bool = True):
        self._cache = None
        return super().train(mode)

    def _std_data(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.transform.transform_inputs(self.train_x), self.transform.transform_outputs(self.train_y)

    def _chol_uu(self) -> torch.Tensor:
        Z = self.inducing_points
        Kuu = dense(self.covar_module(Z, Z))
        return torch.linalg.cholesky(Kuu + self.jitter * torch.eye(Z.shape[0], dtype=Kuu.dtype))

    def _cached(self, build):
        # eval mode keeps the prediction terms until any parameter or buffer changes (parameter_key)
        key = parameter_key(self)
        if self._cache is None or self.training or self._cache[0] != key:
            with torch.no_grad():
                c = build()
            if not self.training:
                self._cache = (parameter_key(self), c)
            return c
        return self._cache[1]

    def _predict_from(self, x, a: torch.Tensor, C: torch.Tensor, obs: torch.Tensor) -> Prediction:
        xq = check_inputs(x, self.input_dim)
        with torch.no_grad():
            zq = self.transform.transform_inputs(xq)
            Z = self.inducing_points.detach()
            Ku = cross_kernel(self.covar_module, Z, zq)
            mean = prior_mean_values(self.mean_module, zq) + Ku.T @ a
            kss = prior_diag(self.covar_module, zq)
            var = (kss - ((C @ Ku) * Ku).sum(0)).clamp_min(0.0)
            t = self.transform
            return t.untransform_prediction(mean, var, var + obs)

    def _posterior_from(self, a, C, obs: float, meta: dict) -> Posterior:
        return Posterior(
            inputs=self.inducing_points.detach().numpy().copy(),
            a=a.numpy().copy(),
            C=C.numpy().copy(),
            kernel=kernel_spec(self.covar_module, self.input_dim),
            **mean_terms(self.mean_module, self.input_dim),
            observation_variance=obs,
            **self.transform.numpy_terms(self.input_dim),
            meta={"model": type(self).__name__, "likelihood": type(self.likelihood).__name__,
                  "num_inducing": self.num_inducing, "num_data": self.num_data, **meta, **versions_meta()},
        )


class SparseGP(_InducingBase):
    """Collapsed sparse GP regression with Gaussian noise: VFE (Titsias) or FITC, O(n M^2).

    Args:
        train_x, train_y: (n, d) inputs and (n,) targets in physical units.
        likelihood: a gpytorch ``GaussianLikelihood`` (default :class:`lmpcc.models.GaussianLikelihood`).
        covar_module: gpytorch kernel; default ``ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=d))``.
        mean_module: default ``ZeroMean``.
        transform: ``None``, ``"standardize"`` or a :class:`Standardize`.
        method: ``"vfe"`` (variational lower bound, default) or ``"fitc"``.
        num_inducing: M when the inducing inputs are chosen automatically (capped at n).
        inducing_points: (M, d) inducing inputs in physical units (overrides the automatic choice).
        inducing_method: ``"kmeans"``, ``"greedy"`` (pivoted Cholesky under the initial kernel) or ``"random"``.
        learn_inducing: optimise Z with the hyperparameters.
        jitter: added to K_uu (standardised units).
        seed: seed of the inducing-point selection.
    """

    _name = "SparseGP"

    def __init__(
        self,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        likelihood: gpytorch.likelihoods.GaussianLikelihood | None = None,
        covar_module: gpytorch.kernels.Kernel | None = None,
        mean_module: gpytorch.means.Mean | None = None,
        transform: Standardize | str | None = None,
        *,
        method: str = "vfe",
        num_inducing: int = 100,
        inducing_points: torch.Tensor | None = None,
        inducing_method: str = "kmeans",
        learn_inducing: bool = True,
        jitter: float = 1e-6,
        seed: int = 0,
    ) -> None:
        if method not in SPARSE_METHODS:
            raise ValueError(f"SparseGP.method = {method!r} is invalid: allowed {', '.join(SPARSE_METHODS)}")
        likelihood = likelihood if likelihood is not None else GaussianLikelihood()
        if not isinstance(likelihood, gpytorch.likelihoods.GaussianLikelihood):
            raise ValueError(
                f"SparseGP.likelihood must be a GaussianLikelihood; got {type(likelihood).__name__} "
                "(use SVGP or SparseStudentT for a Student-t likelihood)"
            )
        super().__init__(train_x, train_y, likelihood, covar_module, mean_module, transform, num_inducing,
                         inducing_points, inducing_method, learn_inducing, jitter, seed)
        self.method = method

    @property
    def noise(self) -> torch.Tensor:
        return self.likelihood.noise.reshape(())

    def _factors(self):
        xs, ys = self._std_data()
        r = ys - mean_values(self.mean_module, xs)
        Lu = self._chol_uu()
        Kuf = dense(self.covar_module(self.inducing_points, xs))
        A = torch.linalg.solve_triangular(Lu, Kuf, upper=False)
        kdiag = kernel_diag(self.covar_module, xs)
        resid = kdiag - (A * A).sum(0)  # diag(K_ff - Q_ff) >= 0 up to round-off
        s2 = self.noise
        D = s2 + resid.clamp_min(0.0) if self.method == "fitc" else s2.expand(xs.shape[0])
        AD = A / D
        M = A.shape[0]
        B = torch.eye(M, dtype=A.dtype) + AD @ A.T
        LB = torch.linalg.cholesky(B)
        c = torch.linalg.solve_triangular(LB, (AD @ r)[:, None], upper=False)[:, 0]
        return r, D, LB, c, Lu, resid, s2

    def log_marginal_likelihood(self) -> torch.Tensor:
        """VFE bound or FITC evidence of the physical targets (total, differentiable, includes Z)."""
        r, D, LB, c, _, resid, s2 = self._factors()
        n = r.shape[0]
        val = -0.5 * (torch.log(D).sum() + 2.0 * torch.log(torch.diagonal(LB)).sum()
                      + (r * r / D).sum() - c @ c + n * _LOG_2PI)
        if self.method == "vfe":
            val = val - 0.5 * resid.sum() / s2
        return val + self.transform.log_jacobian(self.num_data)

    def _terms(self):
        def build():
            _, _, LB, c, Lu, _, s2 = self._factors()
            M = Lu.shape[0]
            a = torch.linalg.solve_triangular(Lu.T, torch.linalg.solve_triangular(LB.T, c[:, None], upper=True),
                                              upper=True)[:, 0]
            Binv = torch.cholesky_inverse(LB)
            Luinv = torch.linalg.solve_triangular(Lu, torch.eye(M, dtype=Lu.dtype), upper=False)
            C = Luinv.T @ (torch.eye(M, dtype=Lu.dtype) - Binv) @ Luinv
            return a, 0.5 * (C + C.T), s2.detach().clone()
        return self._cached(build)

    def predict(self, x: torch.Tensor) -> Prediction:
        """Predictive moments at physical inputs ``x`` (q, d); observed variance adds sigma_n^2."""
        a, C, s2 = self._terms()
        return self._predict_from(x, a, C, s2)

    def posterior(self) -> Posterior:
        a, C, s2 = self._terms()
        return self._posterior_from(a, C, float(s2), {"method": self.method, "noise": float(s2)})


class SVGP(_InducingBase):
    """Stochastic variational GP (whitened, full-covariance q(u)) with any lmpcc likelihood.

    Args:
        train_x, train_y: (n, d) inputs and (n,) targets in physical units.
        likelihood: default :class:`lmpcc.models.GaussianLikelihood`; a :class:`StudentTLikelihood` gives
            a robust model (see :class:`lmpcc.models.SparseStudentT`).
        covar_module, mean_module, transform: as for :class:`SparseGP`.
        num_inducing, inducing_points, inducing_method, learn_inducing, jitter, seed: as for :class:`SparseGP`.
        init_variational: set q(u) to the optimum of the Gaussian (EM-weighted for a Student-t likelihood)
            problem at the initial hyperparameters, so training starts close to a good solution.

    ``log_marginal_likelihood()`` is the full-data ELBO (so :func:`lmpcc.models.fit` works for moderate n);
    :func:`train_minibatch` trains on minibatches for large n.
    """

    _name = "SVGP"

    def __init__(
        self,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        likelihood=None,
        covar_module: gpytorch.kernels.Kernel | None = None,
        mean_module: gpytorch.means.Mean | None = None,
        transform: Standardize | str | None = None,
        *,
        num_inducing: int = 100,
        inducing_points: torch.Tensor | None = None,
        inducing_method: str = "kmeans",
        learn_inducing: bool = True,
        jitter: float = 1e-6,
        seed: int = 0,
        init_variational: bool = True,
    ) -> None:
        likelihood = likelihood if likelihood is not None else GaussianLikelihood()
        if not isinstance(likelihood, gpytorch.likelihoods.Likelihood) or not (
            hasattr(likelihood, "log_density")
            or isinstance(likelihood, (gpytorch.likelihoods.GaussianLikelihood, gpytorch.likelihoods.StudentTLikelihood))
        ):
            raise ValueError(
                f"{self._name}.likelihood = {type(likelihood).__name__} is invalid: use an lmpcc or gpytorch "
                "GaussianLikelihood or StudentTLikelihood"
            )
        super().__init__(train_x, train_y, likelihood, covar_module, mean_module, transform, num_inducing,
                         inducing_points, inducing_method, learn_inducing, jitter, seed)
        M = self.num_inducing
        self.variational_mean = torch.nn.Parameter(torch.zeros(M, dtype=torch.float64))
        # lower-triangular L_S: strictly lower part as is, diagonal through exp (so log|S~| is exact)
        self.variational_chol = torch.nn.Parameter(torch.zeros(M, M, dtype=torch.float64))
        gh_x, gh_w = np.polynomial.hermite.hermgauss(_GH_POINTS)
        self.register_buffer("_gh_x", torch.as_tensor(gh_x * math.sqrt(2.0), dtype=torch.float64))
        self.register_buffer("_gh_logw", torch.as_tensor(np.log(gh_w) - 0.5 * math.log(math.pi), dtype=torch.float64))
        if init_variational:
            self.initialize_variational()

    # ---- variational distribution -------------------------------------------------------------
    def _LS(self) -> torch.Tensor:
        R = self.variational_chol
        return torch.tril(R, -1) + torch.diag(torch.exp(torch.diagonal(R)))

    def _set_variational(self, m: torch.Tensor, S: torch.Tensor) -> None:
        LS = torch.linalg.cholesky(0.5 * (S + S.T))
        with torch.no_grad():
            self.variational_mean.copy_(m)
            R = torch.tril(LS, -1) + torch.diag(torch.log(torch.diagonal(LS)))
            self.variational_chol.copy_(R)
        self._cache = None

    def initialize_variational(self, em_iterations: int = 5, chunk: int = 20000) -> None:
        """q(v) = the Gaussian optimum at the current hyperparameters (Titsias), in O(n M^2).

        With per-point precisions w_i (1/sigma^2 for a Gaussian): S~ = (I + A W A^T)^{-1},
        m~ = S~ A W r. For a likelihood with EM weights (Student-t) the weights are re-estimated from the
        residuals of the current mean ``em_iterations`` times (IRLS on the scale mixture), which keeps
        outliers from dragging the starting mean.
        """
        self._variational_sweeps(em_iterations, chunk, start_from_q=False)

    def update_variational(self, em_iterations: int = 1, chunk: int = 20000) -> bool:
        """Re-optimise q(v) in closed form at the current hyperparameters; returns whether it was accepted.

        Gaussian likelihood: the exact maximiser of the ELBO over q (the collapsed VFE solution).
        Otherwise: ``em_iterations`` sweeps with the expected EM weights E_q[(nu+1)/(nu sigma^2 + (y-f)^2)]
        under the current q(f) (variational EM on the scale mixture); accepted only if the full-data ELBO
        increases. O(n M^2).
        """
        return self._variational_sweeps(em_iterations, chunk, start_from_q=True)

    def _variational_sweeps(self, em_iterations: int, chunk: int, start_from_q: bool) -> bool:
        # one kernel evaluation and one triangular solve per call; every ELBO below reuses A
        self._cache = None
        with torch.no_grad():
            xs, ys = self._std_data()
            r = ys - mean_values(self.mean_module, xs)
            Lu = self._chol_uu()
            n, M = xs.shape[0], self.num_inducing
            A = torch.cat([torch.linalg.solve_triangular(Lu, dense(self.covar_module(self.inducing_points, xs[i:i + chunk])),
                                                         upper=False) for i in range(0, n, chunk)], 1)
            prior_var = kernel_diag(self.covar_module, xs) - (A * A).sum(0)
            gaussian = isinstance(self.likelihood, gpytorch.likelihoods.GaussianLikelihood)
            eye = torch.eye(M, dtype=torch.float64)

            def weights(mean_f: torch.Tensor, var_f: torch.Tensor) -> torch.Tensor:
                # E_q[w(f)] by Gauss-Hermite: positive, and small for points far from the current mean
                f = mean_f[:, None] + var_f.clamp_min(0).sqrt()[:, None] * self._gh_x
                w = lik_mod.em_weights(self.likelihood, r[:, None], f)
                return (w * torch.exp(self._gh_logw)).sum(-1)

            def elbo(mean_f, var_f, kl) -> float:
                return float(self._expected_log_lik(r, mean_f, var_f.clamp_min(1e-12)).sum() - kl)

            if gaussian:
                w = torch.ones(n, dtype=torch.float64) / self.likelihood.noise.reshape(()).detach()
                iters = 1
            elif start_from_q:
                SA = self._LS().T @ A
                mean_f, var_f = A.T @ self.variational_mean, prior_var + (SA * SA).sum(0)
                old_elbo = elbo(mean_f, var_f, self.kl_divergence())
                w = weights(mean_f, var_f)
                iters = max(1, int(em_iterations))
            else:
                w = torch.ones(n, dtype=torch.float64) / lik_mod.gaussian_equivalent_variance(self.likelihood).detach()
                iters = max(1, int(em_iterations))
            for _ in range(iters):
                LP = torch.linalg.cholesky(eye + (A * w) @ A.T)
                m = torch.cholesky_solve((A @ (w * r))[:, None], LP)[:, 0]
                if not gaussian:
                    SA = torch.linalg.solve_triangular(LP, A, upper=False)  # S = LP^-T LP^-1
                    mean_f, var_f = A.T @ m, prior_var + (SA * SA).sum(0)
                    w = weights(mean_f, var_f)
            if start_from_q and not gaussian:
                LPi = torch.linalg.solve_triangular(LP, eye, upper=False)
                kl = 0.5 * ((LPi * LPi).sum() + m @ m - M + 2.0 * torch.log(torch.diagonal(LP)).sum())
                if not elbo(mean_f, var_f, kl) > old_elbo:
                    return False
            self._set_variational(m, torch.cholesky_inverse(LP))
        return True

    # ---- ELBO -------------------------------------------------------------------------------
    def _q_f(self, xs: torch.Tensor, Lu: torch.Tensor, LS: torch.Tensor):
        Kux = dense(self.covar_module(self.inducing_points, xs))
        A = torch.linalg.solve_triangular(Lu, Kux, upper=False)
        mean = mean_values(self.mean_module, xs) + A.T @ self.variational_mean
        SA = LS.T @ A
        var = (kernel_diag(self.covar_module, xs) - (A * A).sum(0) + (SA * SA).sum(0)).clamp_min(1e-12)
        return mean, var

    def _expected_log_lik(self, y: torch.Tensor, mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        lik = self.likelihood
        if isinstance(lik, gpytorch.likelihoods.GaussianLikelihood):
            s2 = lik.noise.reshape(())
            return -0.5 * (_LOG_2PI + torch.log(s2) + ((y - mean) ** 2 + var) / s2)
        f = mean[:, None] + var.sqrt()[:, None] * self._gh_x
        lp = lik_mod.laplace_terms(lik, y[:, None], f)[0]
        return (lp * torch.exp(self._gh_logw)).sum(-1)

    def kl_divergence(self) -> torch.Tensor:
        LS = self._LS()
        m = self.variational_mean
        M = m.shape[0]
        return 0.5 * ((LS * LS).sum() + m @ m - M - 2.0 * torch.diagonal(self.variational_chol).sum())

    def elbo(self, index: torch.Tensor | None = None) -> torch.Tensor:
        """ELBO in standardised units: full data (``index=None``) or an unbiased minibatch estimate."""
        xs, ys = self._std_data()
        if index is not None:
            xs, ys = xs[index], ys[index]
        Lu = self._chol_uu()
        mean, var = self._q_f(xs, Lu, self._LS())
        ell = self._expected_log_lik(ys, mean, var).sum()
        return ell * (self.num_data / xs.shape[0]) - self.kl_divergence()

    def log_marginal_likelihood(self) -> torch.Tensor:
        """Full-data ELBO of the physical targets (a lower bound on log p(y)), differentiable."""
        return self.elbo() + self.transform.log_jacobian(self.num_data)

    # ---- prediction --------------------------------------------------------------------------
    def _terms(self):
        def build():
            Lu = self._chol_uu()
            M = Lu.shape[0]
            Luinv = torch.linalg.solve_triangular(Lu, torch.eye(M, dtype=Lu.dtype), upper=False)
            LS = self._LS()
            a = Luinv.T @ self.variational_mean
            C = Luinv.T @ (torch.eye(M, dtype=Lu.dtype) - LS @ LS.T) @ Luinv
            obs = lik_mod.observation_variance(self.likelihood, allow_inf=True).detach().reshape(())
            return a, 0.5 * (C + C.T), obs
        return self._cached(build)

    def predict(self, x: torch.Tensor) -> Prediction:
        """q(f) moments at ``x``; observed variance adds the likelihood's Var[y | f] (Student-t: sigma^2 nu/(nu-2))."""
        a, C, obs = self._terms()
        return self._predict_from(x, a, C, obs)

    def posterior(self) -> Posterior:
        a, C, obs = self._terms()
        meta = {"noise": float(self.likelihood.noise.detach().reshape(()))}
        if hasattr(self.likelihood, "deg_free"):
            meta["deg_free"] = float(self.likelihood.deg_free.detach().reshape(()))
        o = float(obs)
        return self._posterior_from(a, C, o if math.isfinite(o) else math.inf, meta)


def train_minibatch(
    model: SVGP,
    epochs: int = 20,
    batch_size: int = 1024,
    lr: float = 0.01,
    *,
    seed: int = 0,
    max_time: float | None = None,
    tol: float = 1e-4,
    patience: int = 3,
    progress: bool = False,
    variational_updates: bool = True,
) -> FitRecord:
    """Adam on minibatch ELBO estimates of an :class:`SVGP` (all trainable parameters).

    Each epoch visits every point once in a seeded random order. Training stops after ``epochs``, when
    ``max_time`` seconds have passed, or when the epoch-mean ELBO has improved by less than
    ``tol * max(1, |ELBO|)`` for ``patience`` epochs. With ``variational_updates`` (default) q(u) is
    re-optimised in closed form at the start of every epoch (:meth:`SVGP.update_variational`) and Adam
    moves only the hyperparameters and inducing inputs; otherwise Adam moves q(u) too (slower to converge
    under minibatch noise). A non-finite minibatch objective skips the step and
    halves the learning rate. Returns a :class:`~lmpcc.models.fit.FitRecord` whose ``history`` holds the
    epoch-mean ELBO (physical units) and ``best_value`` the final full-data ELBO.
    """
    if not isinstance(model, SVGP):
        raise ValueError(f"train_minibatch: model must be an SVGP; got {type(model).__name__}")
    check_range("train_minibatch", "epochs", epochs, 1, math.inf, low_open=False)
    check_range("train_minibatch", "batch_size", batch_size, 1, math.inf, low_open=False)
    check_range("train_minibatch", "lr", lr, 0.0, math.inf)
    variational = {id(model.variational_mean), id(model.variational_chol)}
    params = [p for p in model.parameters() if p.requires_grad
              and not (variational_updates and id(p) in variational)]
    if not params:
        raise ValueError("train_minibatch: the model has no trainable parameters")
    was_training = model.training
    model.train()
    opt = torch.optim.Adam(params, lr=float(lr))
    gen = torch.Generator().manual_seed(int(seed))
    n = model.num_data
    b = min(int(batch_size), n)
    jac = model.transform.log_jacobian(n)
    run = _MinibatchRun()
    t0 = time.perf_counter()
    try:
        from tqdm.auto import tqdm

        bar = tqdm(total=int(epochs), disable=not progress, desc="SVGP minibatch", leave=False)
        for epoch in range(1, int(epochs) + 1):
            run.epoch = epoch
            if variational_updates:
                model.update_variational()
            value = _minibatch_epoch(model, opt, torch.randperm(n, generator=gen), b, run) + jac
            run.history.append(value)
            bar.update(1)
            bar.set_postfix(elbo=f"{value:.6g}")
            if run.stalled(value, tol, patience) and epoch < int(epochs):
                run.converged = True
                run.message = f"epoch-mean ELBO did not improve by tol for {patience} epochs"
                break
            if max_time is not None and time.perf_counter() - t0 > max_time:
                run.message = f"max_time = {max_time:g} s reached"
                break
        bar.close()
    finally:
        model.train(was_training)
    if variational_updates:
        model.update_variational()
    with torch.no_grad():
        final = float(model.log_marginal_likelihood())
    return FitRecord(history=run.history, best_value=final, iterations=run.epoch, evaluations=run.evaluations,
                     time=time.perf_counter() - t0, restarts=0, restart_values=[final], best_restart=0,
                     converged=run.converged, rejected=run.rejected, optimizer="adam-minibatch",
                     message=run.message, histories=[run.history])


@dataclass
class _MinibatchRun:
    """What :func:`train_minibatch` carries from epoch to epoch: the epoch-mean ELBOs, the best one, the
    stalled epochs, the evaluation counts and why the run stopped."""

    history: list[float] = field(default_factory=list)
    best: float = -math.inf
    stall: int = 0
    evaluations: int = 0
    rejected: int = 0
    epoch: int = 0
    converged: bool = False
    message: str = "epochs reached"

    def stalled(self, value: float, tol: float, patience: int) -> bool:
        """Record the epoch-mean ELBO ``value``; True once ``patience`` epochs in a row have not improved the
        best by ``tol * max(1, |best|)``."""
        if not math.isfinite(self.best) or value > self.best + tol * max(1.0, abs(self.best)):
            self.best, self.stall = value, 0
            return False
        self.stall += 1
        return self.stall >= patience


def _minibatch_epoch(
    model: SVGP, opt: torch.optim.Optimizer, perm: torch.Tensor, b: int, run: _MinibatchRun
) -> float:
    """One Adam step per minibatch of ``b`` points in the order ``perm``; returns the mean of -loss (the
    minibatch ELBO estimates) over the accepted steps. A non-finite loss skips its step and halves the
    learning rate."""
    total, count = 0.0, 0
    for i in range(0, model.num_data, b):
        idx = perm[i:i + b]
        opt.zero_grad()
        run.evaluations += 1
        try:
            loss = -model.elbo(idx)
        except (RuntimeError, torch.linalg.LinAlgError):
            loss = torch.tensor(math.nan)
        if not torch.isfinite(loss):
            run.rejected += 1
            for g in opt.param_groups:
                g["lr"] *= 0.5
            continue
        loss.backward()
        opt.step()
        total += float(loss.detach())
        count += 1
    return -total / max(count, 1)
