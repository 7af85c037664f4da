"""Observation models for Laplace inference: Gaussian and Student-t, with derivatives in the latent f.

Both classes are gpytorch likelihoods (so they also serve gpytorch's exact and variational machinery) that
additionally expose what the Laplace engine (:mod:`lmpcc.models.laplace`) needs per training point:

    laplace_terms(y, f) -> (lp, dlp, d2lp, d3lp)      log p(y_i | f_i) and its derivatives in f_i,
    em_weights(y, f)    -> w > 0                       positive curvature surrogate (EM / scale mixture),
    gaussian_equivalent_variance()                     variance of the Gaussian start,
    observation_variance()                             Var[y | f] (the term added to the latent variance).

The terms are written with torch operations on the constrained hyperparameters, so autograd gives their
derivatives with respect to the likelihood's own hyperparameters (used by the analytic Laplace gradient).

Student-t (reference ``laplace-student-t.md`` §1), r = y - f, a = r^2 + nu sigma^2:

    lp   = lnG((nu+1)/2) - lnG(nu/2) - 1/2 ln(nu pi sigma^2) - (nu+1)/2 ln(1 + r^2/(nu sigma^2))
    dlp  = (nu+1) r / a
    d2lp = (nu+1)(r^2 - nu sigma^2) / a^2            (W = -d2lp < 0 where r^2 > nu sigma^2)
    d3lp = 2 (nu+1) r (r^2 - 3 nu sigma^2) / a^3
    w    = (nu+1) / a  (EM weight)

``noise`` is sigma^2, the *squared scale*, not a variance: Var[y | f] = sigma^2 nu / (nu - 2), which exists
only for nu > 2. The project default constrains nu > 2; ``min_deg_free=1`` allows GPML's range nu > 1
(the mean exists), and then :meth:`StudentTLikelihood.observation_variance` raises for nu <= 2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gpytorch
import numpy as np
import torch
from gpytorch.constraints import GreaterThan, Interval

__all__ = [
    "GaussianLikelihood",
    "NoVarianceError",
    "StudentTLikelihood",
    "em_weights",
    "gaussian_equivalent_variance",
    "laplace_terms",
    "log_predictive_density",
    "observation_variance",
]

_LOG_PI = math.log(math.pi)


class NoVarianceError(ValueError):
    """Raised when an observation variance is requested that does not exist (Student-t with nu <= 2)."""


def _student_t_terms(nu: torch.Tensor, s2: torch.Tensor, y: torch.Tensor, f: torch.Tensor):
    r = y - f
    r2 = r * r
    ns2 = nu * s2
    a = r2 + ns2
    lp = (
        torch.lgamma(0.5 * (nu + 1.0))
        - torch.lgamma(0.5 * nu)
        - 0.5 * (torch.log(ns2) + _LOG_PI)
        - 0.5 * (nu + 1.0) * torch.log1p(r2 / ns2)
    )
    dlp = (nu + 1.0) * r / a
    d2lp = (nu + 1.0) * (r2 - ns2) / (a * a)
    d3lp = 2.0 * (nu + 1.0) * r * (r2 - 3.0 * ns2) / (a * a * a)
    return lp, dlp, d2lp, d3lp


def _gaussian_terms(s2: torch.Tensor, y: torch.Tensor, f: torch.Tensor):
    r = y - f
    lp = -0.5 * (torch.log(2.0 * math.pi * s2) + r * r / s2)
    dlp = r / s2
    d2lp = -torch.ones_like(r) / s2
    d3lp = torch.zeros_like(r)
    return lp, dlp, d2lp, d3lp


class StudentTLikelihood(gpytorch.likelihoods.StudentTLikelihood):
    """Student-t observation model p(y | f) = t_nu(y; f, sigma^2) with trainable nu and sigma^2.

    Args:
        deg_free: initial degrees of freedom nu (> ``min_deg_free``).
        noise: initial squared scale sigma^2 (> 0), in the model's (standardised) output units.
        min_deg_free: lower bound of nu (default 2, the project rule: a finite observation variance;
            must be >= 1). Ignored when ``deg_free_constraint`` is given.
        deg_free_margin: the constraint is ``nu > min_deg_free + deg_free_margin`` so that a raw parameter
            driven to -inf cannot reach the bound in floating point (nu = 2 exactly has no variance).
        min_noise: lower bound of sigma^2 (default 1e-6, in the model's output units: with standardised
            targets a scale of 1e-3 of the target's spread). Like gpytorch's Gaussian noise floor 1e-4, it
            keeps the optimiser out of the sigma^2 -> 0 region where W ~ 1/sigma^2 makes the factorisations
            meaningless; lower it for unstandardised targets with a small spread.
        deg_free_constraint, noise_constraint: gpytorch constraints overriding the defaults
            ``GreaterThan(min_deg_free + deg_free_margin)`` and ``GreaterThan(min_noise)``.

    Attributes ``deg_free`` (nu) and ``noise`` (sigma^2) are gpytorch properties with setters.
    """

    def __init__(
        self,
        deg_free: float = 4.0,
        noise: float = 0.1,
        *,
        min_deg_free: float = 2.0,
        deg_free_margin: float = 1e-3,
        min_noise: float = 1e-6,
        deg_free_constraint: Interval | None = None,
        noise_constraint: Interval | None = None,
        deg_free_prior=None,
        noise_prior=None,
    ) -> None:
        if deg_free_constraint is None:
            if not (math.isfinite(min_deg_free) and min_deg_free >= 1.0):
                raise ValueError(
                    f"StudentTLikelihood.min_deg_free = {min_deg_free!r} is invalid: allowed [1, inf)"
                )
            if not (math.isfinite(deg_free_margin) and deg_free_margin >= 0.0):
                raise ValueError(
                    f"StudentTLikelihood.deg_free_margin = {deg_free_margin!r} is invalid: allowed [0, inf)"
                )
            deg_free_constraint = GreaterThan(float(min_deg_free) + float(deg_free_margin))
        if noise_constraint is None:
            if not (math.isfinite(min_noise) and min_noise >= 0.0):
                raise ValueError(f"StudentTLikelihood.min_noise = {min_noise!r} is invalid: allowed [0, inf)")
            noise_constraint = GreaterThan(float(min_noise))
        super().__init__(
            deg_free_prior=deg_free_prior,
            deg_free_constraint=deg_free_constraint,
            noise_prior=noise_prior,
            noise_constraint=noise_constraint,
        )
        self.raw_deg_free.data = self.raw_deg_free.data.to(torch.float64)
        self.raw_noise.data = self.raw_noise.data.to(torch.float64)
        self.set_hyperparameters(deg_free=deg_free, noise=noise)

    # ---- hyperparameters -----------------------------------------------------------------
    @property
    def min_deg_free(self) -> float:
        return float(self.raw_deg_free_constraint.lower_bound.max())

    def set_hyperparameters(self, deg_free: float | None = None, noise: float | None = None) -> StudentTLikelihood:
        """Set nu and/or sigma^2, validated against the constraints."""
        if deg_free is not None:
            lo = self.min_deg_free
            if not (math.isfinite(float(deg_free)) and float(deg_free) > lo):
                raise ValueError(
                    f"StudentTLikelihood.deg_free = {deg_free!r} is invalid: allowed ({lo:g}, inf)"
                )
            self.deg_free = torch.tensor([float(deg_free)], dtype=torch.float64)
        if noise is not None:
            lo = float(self.raw_noise_constraint.lower_bound.max())
            if not (math.isfinite(float(noise)) and float(noise) > max(lo, 0.0)):
                raise ValueError(
                    f"StudentTLikelihood.noise = {noise!r} is invalid: allowed ({max(lo, 0.0):g}, inf) (sigma^2)"
                )
            self.noise = torch.tensor([float(noise)], dtype=torch.float64)
        return self

    def to_gpml(self) -> np.ndarray:
        """GPML ``likT`` hyperparameters ``[log(nu - 1), log sigma]``."""
        nu = float(self.deg_free.detach().reshape(()))
        s2 = float(self.noise.detach().reshape(()))
        return np.array([math.log(nu - 1.0), 0.5 * math.log(s2)])

    def set_gpml(self, hyp: Sequence[float]) -> StudentTLikelihood:
        """Set nu = 1 + exp(hyp[0]), sigma^2 = exp(2 hyp[1]) (GPML ``likT``)."""
        h = np.asarray(hyp, dtype=float).reshape(-1)
        if h.shape != (2,) or not np.all(np.isfinite(h)):
            raise ValueError(f"GPML likT hyperparameters must be 2 finite numbers [log(nu-1), log sigma]; got {hyp!r}")
        return self.set_hyperparameters(deg_free=1.0 + math.exp(h[0]), noise=math.exp(2.0 * h[1]))

    @classmethod
    def from_gpml(cls, hyp: Sequence[float], **kwargs) -> StudentTLikelihood:
        """New likelihood from GPML ``[log(nu - 1), log sigma]`` (``min_deg_free`` etc. via kwargs)."""
        lik = cls(**kwargs)
        return lik.set_gpml(hyp)

    # ---- Laplace terms -------------------------------------------------------------------
    def _nu_s2(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.deg_free.reshape(()), self.noise.reshape(())

    def laplace_terms(self, y: torch.Tensor, f: torch.Tensor):
        """Per-point (lp, dlp, d2lp, d3lp) of log p(y_i | f_i) in f_i, each (n,)."""
        nu, s2 = self._nu_s2()
        return _student_t_terms(nu, s2, y, f)

    def log_density(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """Per-point log p(y_i | f_i)."""
        return self.laplace_terms(y, f)[0]

    def em_weights(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """EM / scale-mixture weights (nu+1)/(nu sigma^2 + r^2) = W + 2 dlp^2/(nu+1) > 0."""
        nu, s2 = self._nu_s2()
        r = y - f
        return (nu + 1.0) / (r * r + nu * s2)

    def gaussian_equivalent_variance(self) -> torch.Tensor:
        """sigma^2 nu/(nu-2) for nu > 2, else sigma^2: the noise of the Gaussian start of the mode search."""
        nu, s2 = self._nu_s2()
        if float(nu.detach()) > 2.0:
            return s2 * nu / (nu - 2.0)
        return s2

    def observation_variance(self, allow_inf: bool = False) -> torch.Tensor:
        """Var[y | f] = sigma^2 nu/(nu - 2).

        Raises :class:`NoVarianceError` for nu <= 2 (the variance is infinite) unless ``allow_inf``, which
        returns ``inf`` instead.
        """
        nu, s2 = self._nu_s2()
        if not float(nu.detach()) > 2.0:
            if allow_inf:
                return torch.full((), math.inf, dtype=s2.dtype)
            raise NoVarianceError(
                f"StudentTLikelihood.deg_free = {float(nu.detach()):g}: the observation variance sigma^2 nu/(nu-2) "
                "needs nu > 2 (it is infinite for 1 < nu <= 2); constrain min_deg_free=2 or use allow_inf=True"
            )
        return s2 * nu / (nu - 2.0)

    def log_predictive_density(
        self, y: torch.Tensor, mean: torch.Tensor, variance: torch.Tensor, points: int = 20
    ) -> torch.Tensor:
        """log int t(y | f) N(f | mean, variance) df by Gauss-Hermite quadrature in log space (per point)."""
        return log_predictive_density(self, y, mean, variance, points)


class GaussianLikelihood(gpytorch.likelihoods.GaussianLikelihood):
    """gpytorch's Gaussian likelihood (noise = sigma_n^2, a variance) with the Laplace-engine terms.

    Args:
        noise: initial noise variance sigma_n^2 (model output units).
        noise_constraint: gpytorch constraint (default gpytorch's ``GreaterThan(1e-4)``).
    """

    def __init__(self, noise: float = 0.1, *, noise_constraint: Interval | None = None, noise_prior=None) -> None:
        super().__init__(noise_constraint=noise_constraint, noise_prior=noise_prior)
        self.noise_covar.raw_noise.data = self.noise_covar.raw_noise.data.to(torch.float64)
        lo = float(self.noise_covar.raw_noise_constraint.lower_bound.max())
        if not (math.isfinite(float(noise)) and float(noise) > lo):
            raise ValueError(f"GaussianLikelihood.noise = {noise!r} is invalid: allowed ({lo:g}, inf)")
        self.noise = torch.tensor([float(noise)], dtype=torch.float64)

    def laplace_terms(self, y: torch.Tensor, f: torch.Tensor):
        return _gaussian_terms(self.noise.reshape(()), y, f)

    def log_density(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        return self.laplace_terms(y, f)[0]

    def em_weights(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        return torch.ones_like(y) / self.noise.reshape(())

    def gaussian_equivalent_variance(self) -> torch.Tensor:
        return self.noise.reshape(())

    def observation_variance(self, allow_inf: bool = False) -> torch.Tensor:
        return self.noise.reshape(())


# ---- dispatch, so that plain gpytorch likelihoods work too ----------------------------------
def laplace_terms(likelihood, y: torch.Tensor, f: torch.Tensor):
    """(lp, dlp, d2lp, d3lp) for lmpcc and plain gpytorch Gaussian / Student-t likelihoods."""
    if hasattr(likelihood, "laplace_terms"):
        return likelihood.laplace_terms(y, f)
    if isinstance(likelihood, gpytorch.likelihoods.GaussianLikelihood):
        return _gaussian_terms(likelihood.noise.reshape(()).to(f.dtype), y, f)
    if isinstance(likelihood, gpytorch.likelihoods.StudentTLikelihood):
        return _student_t_terms(
            likelihood.deg_free.reshape(()).to(f.dtype), likelihood.noise.reshape(()).to(f.dtype), y, f
        )
    raise TypeError(
        f"likelihood {type(likelihood).__name__} is not supported by Laplace inference: use "
        "lmpcc.models.StudentTLikelihood or GaussianLikelihood (or one defining laplace_terms)"
    )


def em_weights(likelihood, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Positive curvature surrogate; for an unknown likelihood falls back to max(W, 1e-6 max W)."""
    if hasattr(likelihood, "em_weights"):
        return likelihood.em_weights(y, f)
    if isinstance(likelihood, gpytorch.likelihoods.GaussianLikelihood):
        return torch.ones_like(y) / likelihood.noise.reshape(()).to(y.dtype)
    if isinstance(likelihood, gpytorch.likelihoods.StudentTLikelihood):
        nu = likelihood.deg_free.reshape(()).to(y.dtype)
        s2 = likelihood.noise.reshape(()).to(y.dtype)
        r = y - f
        return (nu + 1.0) / (r * r + nu * s2)
    W = -laplace_terms(likelihood, y, f)[2]
    return W.clamp_min(1e-6 * float(W.abs().max()))


def gaussian_equivalent_variance(likelihood) -> torch.Tensor:
    if hasattr(likelihood, "gaussian_equivalent_variance"):
        return likelihood.gaussian_equivalent_variance()
    if isinstance(likelihood, gpytorch.likelihoods.GaussianLikelihood):
        return likelihood.noise.reshape(())
    if isinstance(likelihood, gpytorch.likelihoods.StudentTLikelihood):
        nu = likelihood.deg_free.reshape(())
        s2 = likelihood.noise.reshape(())
        return s2 * nu / (nu - 2.0) if float(nu.detach()) > 2 else s2
    raise TypeError(f"likelihood {type(likelihood).__name__} has no Gaussian-equivalent variance")


def observation_variance(likelihood, allow_inf: bool = False) -> torch.Tensor:
    """Var[y | f] of a supported likelihood (Student-t: sigma^2 nu/(nu-2); see the class methods)."""
    if hasattr(likelihood, "observation_variance"):
        return likelihood.observation_variance(allow_inf=allow_inf)
    if isinstance(likelihood, gpytorch.likelihoods.GaussianLikelihood):
        return likelihood.noise.reshape(())
    if isinstance(likelihood, gpytorch.likelihoods.StudentTLikelihood):
        nu = likelihood.deg_free.reshape(())
        s2 = likelihood.noise.reshape(())
        if not float(nu.detach()) > 2:
            if allow_inf:
                return torch.full((), math.inf, dtype=s2.dtype)
            raise NoVarianceError(f"StudentTLikelihood.deg_free = {float(nu.detach()):g}: the variance needs nu > 2")
        return s2 * nu / (nu - 2.0)
    raise TypeError(f"likelihood {type(likelihood).__name__} has no observation variance")


def log_predictive_density(likelihood, y: torch.Tensor, mean: torch.Tensor, variance: torch.Tensor, points: int = 20):
    """log int p(y | f) N(f | mean, variance) df per point: ``points``-point Gauss-Hermite in log space
    (log-sum-exp, so a far outlier does not underflow to -inf as a quadrature of probabilities would)."""
    x, w = np.polynomial.hermite.hermgauss(points)
    x = torch.as_tensor(x, dtype=mean.dtype)
    logw = torch.as_tensor(np.log(w) - 0.5 * math.log(math.pi), dtype=mean.dtype)
    f = mean[..., None] + math.sqrt(2.0) * variance.clamp_min(0).sqrt()[..., None] * x
    lp = laplace_terms(likelihood, y[..., None], f)[0]
    return torch.logsumexp(lp + logw, dim=-1)
