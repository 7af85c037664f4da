"""Hyperparameter priors for MAP-II fits: log p(theta) added to the log marginal likelihood.

:func:`lmpcc.models.fit` maximises the log posterior of the hyperparameters

    log p(theta | y) = log p(y | theta) + log p(theta) + const

when it is given a :class:`HyperPriors` (``prior=``), and the log marginal likelihood alone (ML-II) with
``prior=None``. Priors registered on the modules the gpytorch way (``lengthscale_prior=`` etc.) are always
added too, so a gpytorch user's own priors keep their meaning.

Why priors. Maximum likelihood over a Student-t likelihood has a degenerate corner: nu -> its lower bound
and the scale sigma^2 -> 0 explain every residual as an outlier, the latent function goes flat where it
has little support, and the evidence rewards it because the heavy tails buy the outliers back. GPML and
GPstuff practice puts weakly informative priors on every hyperparameter (GPstuff even fixes nu = 4 by
default). The defaults below are written once here, for the standardised space every lmpcc model works in
(inputs and targets z-scored by :class:`~lmpcc.models.transforms.Standardize`), so they do not depend on
the units of a channel:

=================  ================================================  ==========================================
hyperparameter      default prior                                      why
=================  ================================================  ==========================================
lengthscale l       flat (None)                                        ARD switches an input off by a long
                                                                      lengthscale; a prior that pulls it
                                                                      back makes irrelevant inputs relevant
output scale s_f^2  LogNormal(log 0.5, 1.0)                            targets have unit variance; the
                                                                      function carries a fraction of it
noise sigma^2       LogNormal(log 0.05, 1.5)                           the Gaussian noise variance or the
                                                                      Student-t squared scale; 1.5 wide so
                                                                      data with little noise can insist
nu - nu_min         Gamma(2, 0.1) (mean 20 above the bound)            Juarez & Steel (2010): density -> 0 at
                                                                      the bound, so nu -> 2 needs evidence
outlier weight eps  Beta(1, 9) (mean 0.1)                              contaminated Gaussian: few outliers
=================  ================================================  ==========================================

Each entry is a :class:`Prior1D`; ``None`` leaves that hyperparameter flat. The lengthscales are flat by
default because ARD switches an input off by a long lengthscale, and a prior that pulls it back makes an
irrelevant input relevant (the measurement is in docs/fitting.md). A hyperparameter is found by
its name on any submodule: ``lengthscale`` (every base kernel with one; ARD entries each), ``outputscale``
(``ScaleKernel``), ``noise`` and ``deg_free`` / ``nu`` (likelihoods, and the Student-t process itself),
``outlier_weight``. Other kernel parameters (periods, RQ alpha, linear variances) stay flat.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch

__all__ = ["PRIOR_CHOICES", "HyperPriors", "Prior1D", "log_prior", "resolve_prior"]

PRIOR_CHOICES: tuple[str, ...] = ("default", "none")
"""``lmpcc train --prior``: the default :class:`HyperPriors` (MAP-II) or none (ML-II)."""

_FAMILIES = ("lognormal", "gamma", "beta")


@dataclass(frozen=True)
class Prior1D:
    """A log density on one scalar hyperparameter (applied elementwise and summed).

    Attributes:
        family: ``"lognormal"`` (a = mu of log v, b = sigma of log v), ``"gamma"`` (a = shape, b = rate)
            or ``"beta"`` (a, b; for values in (0, 1)).
        a, b: the family's parameters (> 0; ``a`` of the log-normal may be any real).
        shift: the density is on ``v - shift`` (the Student-t nu above its lower bound).
    """

    family: str
    a: float
    b: float
    shift: float = 0.0

    def __post_init__(self) -> None:
        if self.family not in _FAMILIES:
            raise ValueError(f"Prior1D.family = {self.family!r} is invalid: allowed {', '.join(_FAMILIES)}")
        for name in ("a", "b", "shift"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(float(v))):
                raise ValueError(f"Prior1D.{name} = {v!r} is invalid: allowed finite numbers")
        if not self.b > 0 or (self.family != "lognormal" and not self.a > 0):
            raise ValueError(f"Prior1D({self.family}): a = {self.a!r}, b = {self.b!r} are invalid: allowed > 0")

    def log_prob(self, v: torch.Tensor) -> torch.Tensor:
        """Summed log density of the entries of ``v`` (``-inf`` outside the support)."""
        x = v.reshape(-1).to(torch.float64) - self.shift
        if bool((x <= 0).any()) or (self.family == "beta" and bool((x >= 1).any())):
            return torch.full((), -math.inf, dtype=torch.float64)
        a, b = float(self.a), float(self.b)
        if self.family == "lognormal":
            lx = torch.log(x)
            lp = -lx - math.log(b) - 0.5 * math.log(2 * math.pi) - 0.5 * ((lx - a) / b) ** 2
        elif self.family == "gamma":
            lp = a * math.log(b) - math.lgamma(a) + (a - 1.0) * torch.log(x) - b * x
        else:
            lp = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + (a - 1.0) * torch.log(x) + (
                b - 1.0) * torch.log1p(-x)
        return lp.sum()

    def describe(self) -> str:
        s = f"{self.family}({self.a:g}, {self.b:g})"
        return s if self.shift == 0 else f"{s} on v - {self.shift:g}"


@dataclass(frozen=True)
class HyperPriors:
    """Priors of a MAP-II fit, in the standardised space (module docstring for the defaults and reasons).

    ``deg_free``'s ``shift`` is taken from the model: the density is on nu minus nu's lower bound.
    """

    lengthscale: Prior1D | None = None
    outputscale: Prior1D | None = Prior1D("lognormal", math.log(0.5), 1.0)
    noise: Prior1D | None = Prior1D("lognormal", math.log(0.05), 1.5)
    deg_free: Prior1D | None = Prior1D("gamma", 2.0, 0.1)
    outlier_weight: Prior1D | None = Prior1D("beta", 1.0, 9.0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``{name: {family, a, b, shift} or None}``."""
        return {k: (None if v is None else asdict(v)) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HyperPriors:
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"HyperPriors: unknown key(s) {sorted(unknown)}; allowed {sorted(cls.__dataclass_fields__)}")
        return cls(**{k: (None if v is None else Prior1D(**v)) for k, v in data.items()})

    def describe(self) -> dict[str, str]:
        return {k: ("flat" if v is None else v.describe()) for k, v in self.__dict__.items()}

    def terms(self, model: torch.nn.Module) -> list[tuple[str, torch.Tensor]]:
        """(``module path.hyperparameter``, log density) of every hyperparameter this prior covers."""
        out: list[tuple[str, torch.Tensor]] = []
        for path, module in model.named_modules():
            for name, value, lower in _hyperparameters(module):
                prior = getattr(self, name)
                if prior is None:
                    continue
                if name == "deg_free":
                    prior = Prior1D(prior.family, prior.a, prior.b, shift=lower)
                out.append((f"{path}.{name}" if path else name, prior.log_prob(value)))
        return out

    def log_prob(self, model: torch.nn.Module) -> torch.Tensor:
        """Total log prior of ``model``'s trainable hyperparameters (0 when none is covered)."""
        total = torch.zeros((), dtype=torch.float64)
        for _, lp in self.terms(model):
            total = total + lp
        return total


def _trainable(module: torch.nn.Module, raw: str) -> bool:
    p = module._parameters.get(raw)
    return p is not None and p.requires_grad


def _lower(module: torch.nn.Module, raw: str) -> float:
    c = getattr(module, raw + "_constraint", None)
    return 0.0 if c is None else float(c.lower_bound.max())


def _hyperparameters(module: torch.nn.Module):
    """(role, constrained value, lower bound) of the prior-covered hyperparameters owned by ``module``."""
    if _trainable(module, "raw_lengthscale"):
        yield "lengthscale", module.lengthscale, 0.0
    if _trainable(module, "raw_outputscale"):
        yield "outputscale", module.outputscale, 0.0
    if _trainable(module, "raw_noise"):
        yield "noise", module.noise, 0.0
    if _trainable(module, "raw_deg_free"):
        yield "deg_free", module.deg_free, _lower(module, "raw_deg_free")
    if _trainable(module, "raw_nu") and hasattr(module, "nu"):
        yield "deg_free", module.nu, 2.0  # the Student-t process: nu = 2 + softplus(raw_nu)
    if _trainable(module, "raw_outlier_weight"):
        yield "outlier_weight", module.outlier_weight, 0.0


def log_prior(model: torch.nn.Module, prior: HyperPriors | None) -> torch.Tensor:
    """log p(theta) of ``model``: ``prior``'s terms plus every gpytorch prior registered on its modules."""
    total = torch.zeros((), dtype=torch.float64)
    if prior is not None:
        total = total + prior.log_prob(model)
    for module in model.modules():
        # gpytorch modules keep their own registered priors (``register_prior``); plain torch modules
        # (the lmpcc model wrappers) hold none, so each gpytorch module is asked for its own only
        own = getattr(module, "_priors", None)
        if not own:
            continue
        for p, closure, _ in own.values():
            total = total + p.log_prob(closure(module)).sum().to(torch.float64)
    return total


def resolve_prior(value: str | HyperPriors | None) -> HyperPriors | None:
    """``"default"`` -> :class:`HyperPriors`, ``"none"``/None -> None, a :class:`HyperPriors` as it is."""
    if value is None or isinstance(value, HyperPriors):
        return value
    if value == "default":
        return HyperPriors()
    if value == "none":
        return None
    raise ValueError(f"prior = {value!r} is invalid: allowed {', '.join(PRIOR_CHOICES)} or a HyperPriors")
