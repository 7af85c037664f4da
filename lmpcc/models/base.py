"""The interface every lmpcc probabilistic model shares, so that a user swaps models without changing code.

A model is a ``torch.nn.Module`` that owns its training data, a gpytorch kernel, an optional mean, a
likelihood and an optional :class:`~lmpcc.models.transforms.Standardize` transform. It offers:

- ``log_marginal_likelihood()``: the total (not per-point) exact or approximate log evidence, a scalar
  tensor differentiable in every hyperparameter; the objective of :func:`lmpcc.models.fit`;
- ``predict(x)``: a :class:`Prediction` at physical inputs, in physical output units (eval mode, cached);
- ``posterior()``: the frozen :class:`~lmpcc.models.posterior.Posterior` (a, C, inputs, kernel) used by
  the CasADi export.

``train()`` drops cached prediction terms; ``eval()`` computes them on first use.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from lmpcc.models.posterior import Posterior

__all__ = ["Prediction", "ProbabilisticModel"]


@dataclass(frozen=True)
class Prediction:
    """Predictive moments at q query points (physical output units).

    Attributes:
        mean: (q,) posterior mean of f (= E[y]).
        variance: (q,) latent variance Var[f*].
        observed_variance: (q,) Var[y*] = Var[f*] + observation variance (Student-t: sigma^2 nu/(nu-2),
            ``inf`` for nu <= 2).
    """

    mean: torch.Tensor
    variance: torch.Tensor
    observed_variance: torch.Tensor

    @property
    def stddev(self) -> torch.Tensor:
        return self.variance.clamp_min(0).sqrt()

    def confidence_region(self, z: float = 2.0, observed: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """mean -/+ z standard deviations (of y when ``observed``, else of f)."""
        sd = (self.observed_variance if observed else self.variance).clamp_min(0).sqrt()
        return self.mean - z * sd, self.mean + z * sd


class ProbabilisticModel(torch.nn.Module, abc.ABC):
    """Abstract base of all single-output models in :mod:`lmpcc.models`."""

    @abc.abstractmethod
    def log_marginal_likelihood(self) -> torch.Tensor:
        """Total log marginal likelihood (exact, approximate or ELBO) as a differentiable scalar."""

    @abc.abstractmethod
    def predict(self, x: torch.Tensor) -> Prediction:
        """Predictive moments at physical inputs ``x`` (q, d)."""

    @abc.abstractmethod
    def posterior(self) -> "Posterior":
        """The frozen prediction terms for export."""
