"""Observation models for Laplace inference: any factorised likelihood, with derivatives in the latent f.

Every class is a gpytorch likelihood (so it also serves gpytorch's variational machinery) that additionally
exposes what the Laplace engine (:mod:`lmpcc.models.laplace`) needs per training point:

    laplace_terms(y, f) -> (lp, dlp, d2lp, d3lp)      log p(y_i | f_i) and its first three derivatives in f_i,
    em_weights(y, f)    -> w > 0                       positive curvature surrogate (EM / scale mixture),
    gaussian_equivalent_variance()                     variance of the Gaussian start of the mode search,
    observation_variance()                             Var[y | f] (the term added to the latent variance).

Families (formulas, curvature signs and variances in ``docs/likelihoods.md``):

- :class:`GaussianLikelihood`, :class:`StudentTLikelihood`: hand-written terms (the fast path of the paper's STP);
- :class:`LogisticLikelihood` (GPML ``likSech2``): smooth and log-concave, W > 0 everywhere;
- :class:`ContaminatedGaussianLikelihood` (GPML ``likMix`` of two Gaussians with a shared mean): an inlier
  Gaussian and a broad outlier Gaussian; W < 0 is possible, as for the Student-t;
- any user class derived from :class:`FactorizedLikelihood` that defines only an elementwise ``log_prob(y, f)``;
  its terms come from autograd (:func:`autograd_laplace_terms`).

The double exponential (Laplace) likelihood is deliberately not offered: its log density -|y - f|/b is
piecewise linear, so W = 0 everywhere except at r = 0, where it is a Dirac mass. The Laplace approximation then
has the prior's curvature only (the posterior covariance ignores the data) and the mode search has no Newton
direction; expectation propagation or variational inference suit it, the Laplace approximation does not.

The terms are written with torch operations on the constrained hyperparameters, so autograd gives their
derivatives with respect to the likelihood's own hyperparameters (used by the exact Laplace gradient).

Student-t (reference ``laplace-student-t.md`` §1), r = y - f, a = r^2 + nu sigma^2:

    lp   = lnG((nu+1)/2) - lnG(nu/2) - 1/2 ln(nu pi sigma^2) - (nu+1)/2 ln(1 + r^2/(nu sigma^2))
    dlp  = (nu+1) r / a
    d2lp = (nu+1)(r^2 - nu sigma^2) / a^2            (W = -d2lp < 0 where r^2 > nu sigma^2)
    d3lp = 2 (nu+1) r (r^2 - 3 nu sigma^2) / a^3
    w    = (nu+1) / a  (EM weight)

``noise`` is sigma^2, the *squared scale*, not a variance: Var[y | f] = sigma^2 nu / (nu - 2), which exists
only for nu > 2. The project default constrains nu > 2; ``min_deg_free=1`` allows GPML's range nu > 1
(the mean exists), and then :meth:`StudentTLikelihood.observation_variance` raises for nu <= 2.
For the Gaussian, the logistic and the inlier component of the contaminated Gaussian ``noise`` is a variance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gpytorch
import numpy as np
import torch
from gpytorch.constraints import GreaterThan, Interval

__all__ = [
    "ContaminatedGaussianLikelihood",
    "FactorizedLikelihood",
    "GaussianLikelihood",
    "LIKELIHOOD_FAMILIES",
    "LogisticLikelihood",
    "NoVarianceError",
    "StudentTLikelihood",
    "autograd_laplace_terms",
    "em_weights",
    "gaussian_equivalent_variance",
    "laplace_terms",
    "likelihood_key",
    "log_density",
    "log_predictive_density",
    "observation_variance",
    "register_likelihood",
    "registered_likelihood",
    "registered_name",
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


# ---- any factorised likelihood through autograd ----------------------------------------------------
def autograd_laplace_terms(log_prob, y: torch.Tensor, f: torch.Tensor, order: int = 3):
    """(lp, dlp, d2lp, d3lp) of an elementwise log density ``log_prob(y, f)`` by autograd in f.

    Because point i's log density depends on f_i only, the derivative of ``sum(lp)`` in f is the vector of the
    per-point derivatives, and likewise for the higher orders: ``order`` reverse passes over n points, no
    Jacobian. When gradients are enabled (``torch.is_grad_enabled()``) every returned term keeps its graph
    (``create_graph``), so the terms stay differentiable in the likelihood's hyperparameters -- the exact
    Laplace gradient (:func:`lmpcc.models.laplace.laplace_evidence`) needs d lp/d phi, d dlp/d phi and
    d d2lp/d phi -- and in ``f`` itself when ``f`` carries a graph (the one-Newton-step gradient, reference
    §4.1, differentiates W(f)). Under ``torch.no_grad()`` the terms are returned detached.

    Args:
        log_prob: callable (y, f) -> per-point log p(y_i | f_i), the broadcast shape of y and f.
        y, f: targets and latent values (any broadcastable shapes; float64).
        order: highest derivative computed (0..3); the higher ones are returned as zeros.

    Raises:
        ValueError: ``log_prob`` does not return one value per point.
    """
    if order not in (0, 1, 2, 3):
        raise ValueError(f"autograd_laplace_terms: order = {order!r} is invalid: allowed 0, 1, 2, 3")
    graph = torch.is_grad_enabled()
    shape = torch.broadcast_shapes(y.shape, f.shape)
    with torch.enable_grad():
        if graph and f.requires_grad:
            fv = f if tuple(f.shape) == tuple(shape) else f.expand(shape)
        else:
            fv = f.detach().expand(shape).clone().requires_grad_(True)
        lp = log_prob(y, fv)
        if not isinstance(lp, torch.Tensor) or tuple(lp.shape) != tuple(shape):
            got = tuple(lp.shape) if isinstance(lp, torch.Tensor) else type(lp).__name__
            raise ValueError(
                f"log_prob(y, f) must return one log density per point, shape {tuple(shape)}; got {got} "
                "(do not sum over the points)"
            )
        terms = [lp]
        current = lp
        for k in range(order):
            g = None
            if current.requires_grad:
                (g,) = torch.autograd.grad(
                    current.sum(), fv, create_graph=graph or k < order - 1, allow_unused=True
                )
            if g is None:  # the previous term does not depend on f (e.g. the Gaussian's constant curvature)
                g = torch.zeros(shape, dtype=lp.dtype)
            terms.append(g)
            current = g
    while len(terms) < 4:
        terms.append(torch.zeros(shape, dtype=lp.dtype))
    if not graph:
        terms = [t.detach() for t in terms]
    return tuple(terms)


_LIKELIHOODS: dict[str, type] = {}


def likelihood_key(cls: type) -> str:
    """The name a likelihood class is saved and registered under: ``module.QualifiedName``."""
    return f"{cls.__module__}.{cls.__qualname__}"


def register_likelihood(cls: type, name: str | None = None) -> type:
    """Register a likelihood class so that :func:`lmpcc.models.load` can rebuild models that use it.

    Subclasses of :class:`FactorizedLikelihood` register themselves when they are defined; call this for a
    likelihood of another base (it must define ``laplace_terms``). Loading looks the saved name up here and
    calls ``cls(**likelihood.constructor_settings())`` with the recorded settings, so a file never brings its
    own code: the class must be defined (imported) in the loading process. A later registration under the
    same name replaces the earlier one (e.g. a class defined again in a notebook). Usable as a decorator.
    """
    if not isinstance(cls, type) or not issubclass(cls, gpytorch.likelihoods.Likelihood):
        raise TypeError(f"register_likelihood: {cls!r} is not a gpytorch Likelihood class")
    if not callable(getattr(cls, "laplace_terms", None)):
        raise TypeError(f"register_likelihood: {cls.__name__} defines no laplace_terms(y, f) (or log_prob)")
    _LIKELIHOODS[name or likelihood_key(cls)] = cls
    return cls


def registered_likelihood(name: str) -> type | None:
    """The class registered under ``name`` (:func:`likelihood_key`), or None."""
    return _LIKELIHOODS.get(name)


def registered_name(cls: type) -> str | None:
    """The name ``cls`` is registered under (its :func:`likelihood_key` unless registered otherwise), or None."""
    key = likelihood_key(cls)
    if _LIKELIHOODS.get(key) is cls:
        return key
    return next((k for k, c in _LIKELIHOODS.items() if c is cls), None)


_PLAIN = (bool, int, float, str, type(None))


def check_plain_settings(value, where: str) -> None:
    """Raise ``ValueError`` naming ``where`` unless ``value`` is plain data (what a model file may hold)."""
    _check_plain(value, where)


def _check_plain(value, where: str) -> None:
    if isinstance(value, _PLAIN):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
        return
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        for k, v in value.items():
            _check_plain(v, f"{where}.{k}")
        return
    raise ValueError(
        f"{where} = {value!r} is invalid: constructor settings must be plain data (bool, int, float, str, None, "
        "lists and dicts of them), so that loading a model file never runs code from it"
    )


class _FactorizedDistribution(torch.distributions.Distribution):
    """p(y | f) of a :class:`FactorizedLikelihood` as a torch distribution (log_prob only), for gpytorch."""

    arg_constraints: dict = {}
    has_rsample = False

    def __init__(self, likelihood: FactorizedLikelihood, f: torch.Tensor) -> None:
        self._lik = likelihood
        self.f = f
        super().__init__(batch_shape=f.shape, validate_args=False)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return self._lik.log_prob(value, self.f)


class FactorizedLikelihood(gpytorch.likelihoods.Likelihood):
    """Base of a factorised likelihood p(y | f) = prod_i p(y_i | f_i) given by its elementwise log density.

    A subclass defines ``log_prob(y, f)`` -- the per-point log p(y_i | f_i) in torch operations (float64),
    without summing -- and declares its hyperparameters with :meth:`register_hyperparameter` (a ``raw_<name>``
    parameter with a gpytorch constraint, an optional ``<name>_prior``, attribute access ``self.<name>`` with a
    validating setter). Everything else is derived:

    - :meth:`laplace_terms`: lp and its first three derivatives in f by autograd
      (:func:`autograd_laplace_terms`), differentiable in the hyperparameters, so mode finding, the exact
      marginal-likelihood gradient, prediction, persistence and the CasADi export work unchanged;
    - :meth:`em_weights`: a positive curvature surrogate for the first phase of the mode search, W floored at
      1e-6 max|W|; for a declared symmetric location family (``symmetric_location = True``: p depends on
      (y - f)^2 only) the scale-mixture / IRLS weight dlp / r, which majorises -lp for Gaussian scale
      mixtures (EM, monotone in the log posterior) and equals W at r = 0;
    - :meth:`observation_variance`: Var[y | f] by quadrature of exp(log_prob(y, 0)) over y in (-inf, inf)
      (:meth:`numerical_moments`), which assumes a location family on the real line (p(y | f) = p0(y - f),
      so the variance does not depend on f) and checks that the density integrates to 1. Override it when
      the closed form is known (exact, differentiable, no quadrature) or the family is not a location family;
    - :meth:`gaussian_equivalent_variance`: the observation variance when it exists, else 1 / W at r = 0.

    A subclass may override :meth:`laplace_terms` with hand-written derivatives (faster); :meth:`autograd_terms`
    stays available to check them. Subclasses register themselves for persistence under
    :func:`likelihood_key` (``module.QualifiedName``); :meth:`constructor_settings` returns the constructor
    arguments (plain data) needed to rebuild one, the parameter values and constraint bounds are restored
    from the saved state.

    Example (a hyperbolic-secant likelihood, Var[y | f] = s^2)::

        class HyperbolicSecant(FactorizedLikelihood):
            def __init__(self, scale: float = 0.3, scale_prior=None):
                super().__init__()
                self.register_hyperparameter("scale", scale, GreaterThan(1e-4), prior=scale_prior)
            def log_prob(self, y, f):
                u = 0.5 * math.pi * (y - f) / self.scale
                return -torch.logsumexp(torch.stack([u, -u]), 0) - torch.log(self.scale)

    Write log-sum-exps with ``torch.logsumexp``: the double backward of ``torch.logaddexp`` overflows to NaN
    for far-apart arguments (an outlier), that of ``logsumexp`` does not.
    """

    symmetric_location: bool = False
    """Declare that p(y | f) depends on (y - f)^2 only (selects the IRLS weights dlp / r in :meth:`em_weights`)."""

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        register_likelihood(cls)

    def __init__(self) -> None:
        super().__init__()
        self._hyper_names: dict[str, str] = {}
        self._moment_cache: tuple | None = None

    # ---- hyperparameters ------------------------------------------------------------------------
    def register_hyperparameter(
        self,
        name: str,
        value: float,
        constraint: Interval,
        prior: gpytorch.priors.Prior | None = None,
        learn: bool = True,
    ) -> None:
        """Declare a scalar hyperparameter gpytorch-style: ``raw_<name>`` (float64 parameter of shape (1,)) with
        ``constraint`` (registered as ``raw_<name>_constraint``), the optional prior registered as
        ``<name>_prior``, the initial ``value`` validated against the constraint; ``learn=False`` fixes it
        (``requires_grad`` False; it stays a parameter so that priors and persistence see it).
        ``self.<name>`` then reads the constrained value and ``self.<name> = v`` sets it."""
        owner = type(self).__name__
        taken = name in self._hyper_names or hasattr(type(self), f"raw_{name}")
        if not (isinstance(name, str) and name.isidentifier()) or taken:
            raise ValueError(f"{owner}.register_hyperparameter: name = {name!r} is invalid or already used")
        if not isinstance(constraint, Interval):
            raise ValueError(
                f"{owner}.{name}: constraint must be a gpytorch constraint; got {type(constraint).__name__}"
            )
        self.register_parameter(f"raw_{name}", torch.nn.Parameter(torch.zeros(1, dtype=torch.float64)))
        self.register_constraint(f"raw_{name}", constraint)
        self._hyper_names[name] = f"raw_{name}"
        if prior is not None:
            self.register_prior(
                f"{name}_prior", prior, lambda m, _n=name: m.hyperparameter(_n),
                lambda m, v, _n=name: m.set_hyperparameter(_n, v),
            )
        self.set_hyperparameter(name, value)
        getattr(self, f"raw_{name}").requires_grad_(bool(learn))

    @property
    def hyperparameter_names(self) -> tuple[str, ...]:
        return tuple(self._hyper_names)

    def hyperparameter(self, name: str) -> torch.Tensor:
        """The constrained value of hyperparameter ``name`` (shape (1,), differentiable in ``raw_<name>``)."""
        raw = self._hyper_names.get(name)
        if raw is None:
            raise AttributeError(
                f"{type(self).__name__} has no hyperparameter {name!r}; it has {list(self._hyper_names)}"
            )
        return getattr(self, f"{raw}_constraint").transform(getattr(self, raw))

    def hyperparameter_bounds(self, name: str) -> tuple[float, float]:
        c = getattr(self, f"{self._hyper_names[name]}_constraint")
        return float(c.lower_bound.max()), float(c.upper_bound.min())

    def set_hyperparameter(self, name: str, value) -> None:
        """Set hyperparameter ``name`` to ``value``, strictly inside its constraint (else ``ValueError``)."""
        if name not in self._hyper_names:
            raise AttributeError(
                f"{type(self).__name__} has no hyperparameter {name!r}; it has {list(self._hyper_names)}"
            )
        t = torch.as_tensor(value, dtype=torch.float64).detach()
        lo, hi = self.hyperparameter_bounds(name)
        ok = t.numel() == 1 and bool(torch.isfinite(t).all()) and lo < float(t.reshape(())) < hi
        if not ok:
            raise ValueError(f"{type(self).__name__}.{name} = {value!r} is invalid: allowed ({lo:g}, {hi:g})")
        raw = getattr(self, self._hyper_names[name])
        c = getattr(self, f"{self._hyper_names[name]}_constraint")
        with torch.no_grad():
            raw.copy_(c.inverse_transform(t.reshape(1)).to(raw.dtype))

    def hyperparameter_values(self) -> dict[str, float]:
        """``{name: value}`` of every hyperparameter (floats, for reports)."""
        return {n: float(self.hyperparameter(n).detach().reshape(())) for n in self._hyper_names}

    def __getattr__(self, name: str):
        hyper = self.__dict__.get("_hyper_names")
        if hyper is not None and name in hyper:
            return self.hyperparameter(name)
        return super().__getattr__(name)

    def __setattr__(self, name: str, value) -> None:
        hyper = self.__dict__.get("_hyper_names")
        if hyper is not None and name in hyper:
            self.set_hyperparameter(name, value)
        else:
            super().__setattr__(name, value)

    def constructor_settings(self) -> dict:
        """Constructor arguments (plain data) that rebuild this likelihood's structure for :func:`lmpcc.models.load`
        (default none: ``cls()``). Parameter values, trainability and constraint bounds come from the saved state."""
        return {}

    # ---- the density --------------------------------------------------------------------------------
    def log_prob(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """Per-point log p(y_i | f_i) (broadcast shape of y and f); point i may depend on f_i only."""
        raise NotImplementedError(f"{type(self).__name__} must define log_prob(y, f)")

    def log_density(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        return self.log_prob(y, f)

    def forward(self, function_samples: torch.Tensor, *args, **kwargs) -> torch.distributions.Distribution:
        """gpytorch: p(y | f) at latent samples (its ``log_prob`` is :meth:`log_prob`; no sampling)."""
        return _FactorizedDistribution(self, function_samples)

    def expected_log_prob(self, observations: torch.Tensor, function_dist, *args, **kwargs) -> torch.Tensor:
        """E_q(f)[log p(y | f)] per point by 20-point Gauss-Hermite quadrature (gpytorch's variational ELBO)."""
        x, w = np.polynomial.hermite.hermgauss(20)
        mean, var = function_dist.mean, function_dist.variance
        x = torch.as_tensor(x, dtype=mean.dtype)
        w = torch.as_tensor(w / math.sqrt(math.pi), dtype=mean.dtype)
        f = mean[..., None] + math.sqrt(2.0) * var.clamp_min(0).sqrt()[..., None] * x
        return (self.log_prob(observations[..., None], f) * w).sum(-1)

    # ---- Laplace terms --------------------------------------------------------------------------------
    def autograd_terms(self, y: torch.Tensor, f: torch.Tensor, order: int = 3):
        """(lp, dlp, d2lp, d3lp) of :meth:`log_prob` by autograd (:func:`autograd_laplace_terms`)."""
        return autograd_laplace_terms(self.log_prob, y, f, order)

    def laplace_terms(self, y: torch.Tensor, f: torch.Tensor):
        """Per-point (lp, dlp, d2lp, d3lp) of log p(y_i | f_i) in f_i (autograd unless overridden)."""
        return self.autograd_terms(y, f)

    def _uses_autograd(self) -> bool:
        return type(self).laplace_terms is FactorizedLikelihood.laplace_terms

    def search_terms(self, y: torch.Tensor, f: torch.Tensor):
        """(lp, dlp, d2lp, 0) without graphs: what the mode search evaluates (it never needs d3lp)."""
        with torch.no_grad():
            if self._uses_autograd():
                return self.autograd_terms(y, f, order=2)
            return self.laplace_terms(y, f)

    def em_weights(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """Positive curvature surrogate (class docstring): dlp / r for a symmetric location family, else W;
        floored at 1e-6 max|.| so that every weight is positive."""
        _, dlp, d2lp, _ = self.search_terms(y, f)
        w = -d2lp
        if self.symmetric_location:
            r = (y - f).expand_as(dlp)
            small = r.abs() <= 1e-8 * (1.0 + y.abs().expand_as(dlp))
            w = torch.where(small, w, dlp / torch.where(small, torch.ones_like(r), r))
        top = float(w.abs().max()) if w.numel() else 1.0
        return w.clamp_min(1e-6 * top if top > 0 else 1e-12)

    # ---- variances ------------------------------------------------------------------------------------
    def numerical_moments(self) -> tuple[float, float]:
        """(E[y | f = 0], Var[y | f = 0]) by double-exponential quadrature of exp(log_prob(y, 0)) over the real line.

        The substitution y = s sinh(pi/2 sinh t) (s = 1/(sqrt(2 pi) p(0 | 0)), the standard deviation of a
        Gaussian of the same peak) turns the integral over (-inf, inf) into a rapidly decaying one that the
        trapezoidal rule integrates to ~1e-12 for smooth densities with Gaussian to algebraic tails; the step is
        halved (1/8 ... 1/128) until two successive rules agree to 1e-10. Cached per hyperparameter value.

        Raises:
            ValueError: the density does not integrate to 1 (``log_prob`` is not normalised in y, or y is not
                real-valued: override :meth:`observation_variance`).
            NoVarianceError: the second moment does not converge (heavy tails: e.g. a Cauchy likelihood).
        """
        key = tuple(float(v) for p in self.parameters() for v in p.detach().reshape(-1).tolist())
        if self._moment_cache is not None and self._moment_cache[0] == key:
            out = self._moment_cache[1]
            if isinstance(out, Exception):
                raise out
            return out
        try:
            out = self._quadrature()
        except (ValueError, NoVarianceError) as err:
            self._moment_cache = (key, err)
            raise
        self._moment_cache = (key, out)
        return out

    def _quadrature(self) -> tuple[float, float]:
        owner = type(self).__name__
        with torch.no_grad():
            def lp(y: torch.Tensor) -> torch.Tensor:
                v = self.log_prob(y, torch.zeros_like(y)).to(torch.float64)
                if bool(torch.isnan(v).any()):
                    raise ValueError(f"{owner}.log_prob(y, 0) returned NaN at y = {float(y[torch.isnan(v)][0]):g}")
                return v

            peak = float(lp(torch.zeros(1, dtype=torch.float64))[0])
            s = math.exp(-peak) / math.sqrt(2.0 * math.pi) if math.isfinite(peak) else 1.0
            if not (math.isfinite(s) and s > 0):
                s = 1.0

            def moments(h: float, T: float = 4.5) -> tuple[torch.Tensor, torch.Tensor]:
                t = torch.arange(-T, T + 0.5 * h, h, dtype=torch.float64)
                u = 0.5 * math.pi * torch.sinh(t)
                y = s * torch.sinh(u)
                dy = s * 0.5 * math.pi * torch.cosh(t) * torch.cosh(u)
                p = torch.exp(lp(y))
                terms = torch.stack([p, p * y, p * y * y]) * dy * h
                return terms.sum(1), terms[:, [0, -1]].abs().max(1).values

            prev, _ = moments(1.0 / 8.0)
            converged = False
            for level in range(4, 8):  # step 1/16 ... 1/128: each halving must agree with the previous one
                fine, tail = moments(2.0**-level)
                if abs(float(fine[2]) - float(prev[2])) <= 1e-10 * max(abs(float(fine[2])), 1e-300) and \
                        abs(float(fine[0]) - float(prev[0])) <= 1e-10:
                    converged = True
                    break
                prev = fine
        m0, m1, m2 = (float(v) for v in fine)
        if not (math.isfinite(m0) and abs(m0 - 1.0) < 1e-6):
            raise ValueError(
                f"{owner}.log_prob is not a normalised density in y: the integral of exp(log_prob(y, 0)) over y is "
                f"{m0:.9g}, not 1; normalise it, or override observation_variance() for a non-real-valued y"
            )
        ok = converged and all(math.isfinite(float(v)) for v in fine) and float(tail[2]) <= 1e-10 * max(m2, 1e-300)
        if not ok:
            raise NoVarianceError(
                f"{owner}: the variance of y | f = 0 does not converge by quadrature (tails too heavy for a finite "
                "variance, e.g. a Cauchy or a Student-t with nu <= 2); override observation_variance()"
            )
        mean = m1 / m0
        return mean, m2 / m0 - mean * mean

    def observation_variance(self, allow_inf: bool = False) -> torch.Tensor:
        """Var[y | f] (default: :meth:`numerical_moments`, a location family assumed; override for a closed form).

        ``allow_inf`` returns ``inf`` instead of raising :class:`NoVarianceError` when the variance does not exist.
        """
        try:
            _, var = self.numerical_moments()
        except NoVarianceError:
            if allow_inf:
                return torch.full((), math.inf, dtype=torch.float64)
            raise
        return torch.tensor(var, dtype=torch.float64)

    def gaussian_equivalent_variance(self) -> torch.Tensor:
        """Noise of the Gaussian start of the mode search: Var[y | f] when finite, else 1 / W at y = f = 0
        (also when the numerical variance does not apply, e.g. a count likelihood: training still works,
        prediction of the observed variance then needs :meth:`observation_variance` overridden)."""
        try:
            v = self.observation_variance(allow_inf=True)
        except ValueError:
            v = torch.tensor(math.inf)
        if math.isfinite(float(v)):
            return v
        zero = torch.zeros(1, dtype=torch.float64)
        W0 = -float(self.search_terms(zero, zero)[2][0])
        return torch.tensor(1.0 / W0 if W0 > 0 and math.isfinite(W0) else 1.0, dtype=torch.float64)

    def log_predictive_density(
        self, y: torch.Tensor, mean: torch.Tensor, variance: torch.Tensor, points: int = 20
    ) -> torch.Tensor:
        """log int p(y | f) N(f | mean, variance) df by Gauss-Hermite quadrature in log space (per point)."""
        return log_predictive_density(self, y, mean, variance, points)


def _logsumexp2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """log(e^a + e^b) through ``torch.logsumexp``, whose higher derivatives stay finite for far-apart arguments
    (the double backward of ``torch.logaddexp`` overflows to NaN there)."""
    a, b = torch.broadcast_tensors(a, b)
    return torch.logsumexp(torch.stack([a, b]), 0)


def _logistic_tau(v: torch.Tensor) -> torch.Tensor:
    return math.pi / (2.0 * torch.sqrt(3.0 * v))


class LogisticLikelihood(FactorizedLikelihood):
    """Logistic observations (GPML ``likSech2``): p(y | f) = tau / 2 sech^2(tau (y - f)), tau = pi / (2 sqrt(3 v)).

    ``noise`` = v is the **variance** Var[y | f] (as for :class:`GaussianLikelihood`); GPML's ``likSech2`` is
    parametrised by the standard deviation sn (``hyp = log sn``), so v = sn^2 (:meth:`from_gpml`, :meth:`to_gpml`).
    With r = y - f and x = tau r:

        lp   = log(tau / 2) - 2 log cosh x
        dlp  = 2 tau tanh x
        d2lp = -2 tau^2 sech^2 x           (W = -d2lp > 0 everywhere: log-concave, a unique mode)
        d3lp = -4 tau^3 sech^2 x tanh x

    The tails are exponential, so an outlier's pull dlp saturates at 2 tau (bounded influence, unlike the
    Gaussian) while the posterior stays unimodal (unlike the Student-t). The EM weights are W itself: with W > 0
    the first phase of the mode search is already Newton's method.

    Args:
        noise: initial variance v (> ``min_noise``), model output units.
        min_noise: lower bound of v (default 1e-6, as the Student-t's); ignored when ``noise_constraint`` is given.
        noise_constraint: gpytorch constraint (default ``GreaterThan(min_noise)``).
        noise_prior: optional gpytorch prior on v, registered as ``noise_prior``.
    """

    symmetric_location = True

    def __init__(
        self,
        noise: float = 0.1,
        *,
        min_noise: float = 1e-6,
        noise_constraint: Interval | None = None,
        noise_prior: gpytorch.priors.Prior | None = None,
    ) -> None:
        super().__init__()
        if noise_constraint is None:
            if not (math.isfinite(min_noise) and min_noise >= 0.0):
                raise ValueError(f"LogisticLikelihood.min_noise = {min_noise!r} is invalid: allowed [0, inf)")
            noise_constraint = GreaterThan(float(min_noise))
        self.register_hyperparameter("noise", noise, noise_constraint, prior=noise_prior)

    @property
    def noise(self) -> torch.Tensor:
        """Var[y | f] (shape (1,))."""
        return self.hyperparameter("noise")

    @noise.setter
    def noise(self, value) -> None:
        self.set_hyperparameter("noise", value)

    def to_gpml(self) -> np.ndarray:
        """GPML ``likSech2`` hyperparameter ``[log sn]`` (sn the standard deviation)."""
        return np.array([0.5 * math.log(float(self.noise.detach().reshape(())))])

    @classmethod
    def from_gpml(cls, hyp: Sequence[float], **kwargs) -> LogisticLikelihood:
        """New likelihood from GPML ``likSech2`` ``[log sn]``: noise = sn^2."""
        h = np.asarray(hyp, dtype=float).reshape(-1)
        if h.shape != (1,) or not np.all(np.isfinite(h)):
            raise ValueError(f"GPML likSech2 hyperparameters must be 1 finite number [log sn]; got {hyp!r}")
        return cls(noise=math.exp(2.0 * h[0]), **kwargs)

    def log_prob(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        tau = _logistic_tau(self.noise)
        x = tau * (y - f)
        # log cosh x = logsumexp(x, -x) - log 2: smooth under autograd at x = 0, no overflow for large |x|
        return torch.log(tau) + math.log(2.0) - 2.0 * _logsumexp2(x, -x)

    def laplace_terms(self, y: torch.Tensor, f: torch.Tensor):
        tau = _logistic_tau(self.noise)
        x = tau * (y - f)
        lp = torch.log(tau) + math.log(2.0) - 2.0 * _logsumexp2(x, -x)
        t = torch.tanh(x)
        e = torch.exp(-2.0 * x.abs())
        sech2 = 4.0 * e / (1.0 + e) ** 2  # = 1 - tanh^2 without the cancellation at large |x|
        return lp, 2.0 * tau * t, -2.0 * tau * tau * sech2, -4.0 * tau**3 * sech2 * t

    def em_weights(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """W itself (> 0): the likelihood is log-concave, so no surrogate is needed. Floored at 1e-300."""
        with torch.no_grad():
            return (-self.laplace_terms(y, f)[2]).clamp_min(1e-300)

    def observation_variance(self, allow_inf: bool = False) -> torch.Tensor:
        """Var[y | f] = noise."""
        return self.noise.reshape(())

    def gaussian_equivalent_variance(self) -> torch.Tensor:
        return self.noise.reshape(())


class ContaminatedGaussianLikelihood(FactorizedLikelihood):
    """Two-component Gaussian mixture with a shared mean (GPML ``likMix`` of two ``likGauss``):

        p(y | f) = (1 - eps) N(y; f, v) + eps N(y; f, kappa v)

    with ``noise`` = v the inlier variance, ``outlier_weight`` = eps the outlier probability and
    ``outlier_ratio`` = kappa > 1 the variance ratio of the broad (outlier) component. With r = y - f,
    a1 = 1/v, a2 = 1/(kappa v), rho_k the posterior responsibilities of the components at r (rho1 + rho2 = 1),
    w = rho1 a1 + rho2 a2 and D = a1 - a2:

        lp   = log[(1 - eps) N(r; 0, v) + eps N(r; 0, kappa v)]
        dlp  = r w
        d2lp = -w + r^2 rho1 rho2 D^2                        (W = -d2lp < 0 is possible, as for the Student-t)
        d3lp = -3 r rho1 rho2 D^2 + r^3 rho1 rho2 (rho2 - rho1) D^3

    (derivatives of a log-sum-exp: the mean, variance and third cumulant of the per-component slopes). The EM
    weight w = E[1 / v_k | r] > 0 is the classical mixture EM weight and W = w - r^2 Var[1/v_k | r] <= w.
    Var[y | f] = (1 - eps + eps kappa) v.

    Args:
        noise: initial inlier variance v; ``min_noise`` its lower bound (default 1e-6, ``GreaterThan``).
        outlier_weight: initial eps, inside ``outlier_weight_bounds`` (default (1e-4, 0.5), an ``Interval``:
            above 1/2 the roles of the components would swap).
        outlier_ratio: initial kappa (> ``min_outlier_ratio`` = 1 + ratio_margin; ``GreaterThan``: at kappa = 1 the
            mixture is one Gaussian and eps is not identified).
        learn_weight: ``False`` fixes eps at its value (``requires_grad`` False; recorded for persistence).
        learn_ratio: ``False`` fixes kappa likewise.
        noise_prior, outlier_weight_prior, outlier_ratio_prior: optional gpytorch priors, registered as
            ``noise_prior``, ``outlier_weight_prior`` and ``outlier_ratio_prior``.
        noise_constraint, outlier_weight_constraint, outlier_ratio_constraint: gpytorch constraints overriding
            the defaults.
    """

    symmetric_location = True

    def __init__(
        self,
        noise: float = 0.1,
        outlier_weight: float = 0.05,
        outlier_ratio: float = 100.0,
        *,
        learn_weight: bool = True,
        learn_ratio: bool = True,
        min_noise: float = 1e-6,
        outlier_weight_bounds: tuple[float, float] = (1e-4, 0.5),
        ratio_margin: float = 1e-3,
        noise_constraint: Interval | None = None,
        outlier_weight_constraint: Interval | None = None,
        outlier_ratio_constraint: Interval | None = None,
        noise_prior: gpytorch.priors.Prior | None = None,
        outlier_weight_prior: gpytorch.priors.Prior | None = None,
        outlier_ratio_prior: gpytorch.priors.Prior | None = None,
    ) -> None:
        super().__init__()
        o = "ContaminatedGaussianLikelihood"
        if noise_constraint is None:
            if not (math.isfinite(min_noise) and min_noise >= 0.0):
                raise ValueError(f"{o}.min_noise = {min_noise!r} is invalid: allowed [0, inf)")
            noise_constraint = GreaterThan(float(min_noise))
        if outlier_weight_constraint is None:
            lo, hi = (float(b) for b in outlier_weight_bounds)
            if not (0.0 <= lo < hi <= 1.0):
                raise ValueError(
                    f"{o}.outlier_weight_bounds = {outlier_weight_bounds!r} is invalid: allowed 0 <= lo < hi <= 1"
                )
            outlier_weight_constraint = Interval(lo, hi)
        if outlier_ratio_constraint is None:
            if not (math.isfinite(ratio_margin) and ratio_margin >= 0.0):
                raise ValueError(f"{o}.ratio_margin = {ratio_margin!r} is invalid: allowed [0, inf)")
            outlier_ratio_constraint = GreaterThan(1.0 + float(ratio_margin))
        self._learn = {"learn_weight": bool(learn_weight), "learn_ratio": bool(learn_ratio)}
        self.register_hyperparameter("noise", noise, noise_constraint, prior=noise_prior)
        self.register_hyperparameter("outlier_weight", outlier_weight, outlier_weight_constraint,
                                     prior=outlier_weight_prior, learn=learn_weight)
        self.register_hyperparameter("outlier_ratio", outlier_ratio, outlier_ratio_constraint,
                                     prior=outlier_ratio_prior, learn=learn_ratio)

    @property
    def noise(self) -> torch.Tensor:
        """Inlier variance v (shape (1,))."""
        return self.hyperparameter("noise")

    @noise.setter
    def noise(self, value) -> None:
        self.set_hyperparameter("noise", value)

    @property
    def outlier_weight(self) -> torch.Tensor:
        """Outlier probability eps (shape (1,))."""
        return self.hyperparameter("outlier_weight")

    @outlier_weight.setter
    def outlier_weight(self, value) -> None:
        self.set_hyperparameter("outlier_weight", value)

    @property
    def outlier_ratio(self) -> torch.Tensor:
        """Variance ratio kappa of the outlier component (shape (1,))."""
        return self.hyperparameter("outlier_ratio")

    @outlier_ratio.setter
    def outlier_ratio(self, value) -> None:
        self.set_hyperparameter("outlier_ratio", value)

    def constructor_settings(self) -> dict:
        return dict(self._learn)

    def _components(self, y: torch.Tensor, f: torch.Tensor):
        v = self.noise.reshape(())
        eps = self.outlier_weight.reshape(())
        kappa = self.outlier_ratio.reshape(())
        r = y - f
        r2 = r * r
        half_log = 0.5 * math.log(2.0 * math.pi)
        l1 = torch.log1p(-eps) - half_log - 0.5 * torch.log(v) - 0.5 * r2 / v
        l2 = torch.log(eps) - half_log - 0.5 * torch.log(kappa * v) - 0.5 * r2 / (kappa * v)
        return r, v, kappa, l1, l2

    def log_prob(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        _, _, _, l1, l2 = self._components(y, f)
        return _logsumexp2(l1, l2)

    def laplace_terms(self, y: torch.Tensor, f: torch.Tensor):
        r, v, kappa, l1, l2 = self._components(y, f)
        lp = _logsumexp2(l1, l2)
        z = l1 - l2
        rho1, rho2 = torch.sigmoid(z), torch.sigmoid(-z)
        a1, a2 = 1.0 / v, 1.0 / (kappa * v)
        D = a1 - a2
        w = rho1 * a1 + rho2 * a2
        pq = rho1 * rho2
        dlp = r * w
        d2lp = -w + r * r * pq * D * D
        d3lp = -3.0 * r * pq * D * D + r**3 * pq * (rho2 - rho1) * D**3
        return lp, dlp, d2lp, d3lp

    def em_weights(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """w = rho1 / v + rho2 / (kappa v) = E[1 / v_k | r] > 0 (mixture EM; = dlp / r)."""
        with torch.no_grad():
            _, v, kappa, l1, l2 = self._components(y, f)
            z = l1 - l2
            return torch.sigmoid(z) / v + torch.sigmoid(-z) / (kappa * v)

    def observation_variance(self, allow_inf: bool = False) -> torch.Tensor:
        """Var[y | f] = (1 - eps + eps kappa) v."""
        eps = self.outlier_weight.reshape(())
        return (1.0 - eps + eps * self.outlier_ratio.reshape(())) * self.noise.reshape(())

    def gaussian_equivalent_variance(self) -> torch.Tensor:
        return self.observation_variance()


LIKELIHOOD_FAMILIES: dict[str, type] = {
    "gaussian": GaussianLikelihood,
    "student-t": StudentTLikelihood,
    "logistic": LogisticLikelihood,
    "contaminated": ContaminatedGaussianLikelihood,
}
"""Names of the likelihood families (``lmpcc train --likelihood``) and their classes."""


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
        f"likelihood {type(likelihood).__name__} is not supported by Laplace inference: use one of "
        "lmpcc.models.likelihoods (Gaussian, StudentT, Logistic, ContaminatedGaussian), derive from "
        "lmpcc.models.FactorizedLikelihood and define log_prob(y, f), or define laplace_terms(y, f)"
    )


def log_density(likelihood, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Per-point log p(y | f) (no derivatives: for quadratures over f)."""
    if hasattr(likelihood, "log_density"):
        return likelihood.log_density(y, f)
    return laplace_terms(likelihood, y, f)[0]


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
    lp = log_density(likelihood, y[..., None], f)
    return torch.logsumexp(lp + logw, dim=-1)
