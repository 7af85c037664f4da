"""SparseStudentT: the robust (Student-t likelihood) GP for large logs, as a stochastic variational GP.

The paper's STP (:class:`lmpcc.models.LaplaceGP` + :class:`StudentTLikelihood`) costs O(n^3) per Newton
iteration, which limits it to a dictionary of about a thousand points. This model keeps the same
observation model p(y | f) = t_nu(y; f, sigma^2) and replaces the Laplace approximation by a whitened
SVGP over M inducing inputs (reference ``laplace-student-t.md`` §8: the ELBO has no Newton step, so the
negative curvature of the Student-t needs no special handling):

    ELBO = sum_i E_{N(f_i | mu_i, s_i^2)}[log t_nu(y_i; f_i, sigma^2)] - KL(q(v) || N(0, I)),

with the expectation by 20-point Gauss-Hermite quadrature and minibatch estimates for training
(:func:`lmpcc.models.sparse.train_minibatch`), O(b M^2 + M^3) per step. q(v) is initialised by EM
(iteratively re-weighted) sweeps of the scale-mixture form of the Student-t, so outliers carry little weight
from the first step. Prediction: mean and latent variance from q(f); observed variance adds
sigma^2 nu / (nu - 2) (``inf`` for nu <= 2).
"""

from __future__ import annotations

import gpytorch
import torch

from lmpcc.models.likelihoods import StudentTLikelihood
from lmpcc.models.sparse import SVGP
from lmpcc.models.transforms import Standardize

__all__ = ["SparseStudentT"]


class SparseStudentT(SVGP):
    """SVGP with a Student-t likelihood (default ``StudentTLikelihood(deg_free=4, noise=0.1)``).

    Args: as :class:`lmpcc.models.SVGP`; ``likelihood`` must be a Student-t likelihood (lmpcc or gpytorch).
    """

    _name = "SparseStudentT"

    def __init__(
        self,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        likelihood: gpytorch.likelihoods.StudentTLikelihood | None = None,
        covar_module: gpytorch.kernels.Kernel | None = None,
        mean_module: gpytorch.means.Mean | None = None,
        transform: Standardize | str | None = None,
        **kwargs,
    ) -> None:
        likelihood = likelihood if likelihood is not None else StudentTLikelihood()
        if not isinstance(likelihood, gpytorch.likelihoods.StudentTLikelihood):
            raise ValueError(
                f"SparseStudentT.likelihood must be a StudentTLikelihood; got {type(likelihood).__name__} "
                "(use SVGP or SparseGP for Gaussian noise)"
            )
        super().__init__(train_x, train_y, likelihood, covar_module, mean_module, transform, **kwargs)
