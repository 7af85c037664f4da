"""The untrained model a :class:`~lmpcc.learn.spec.TrainSpec` names, on one channel's standardised data."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from lmpcc.learn.spec import TrainSpec

if TYPE_CHECKING:  # torch and gpytorch load on first use: ``lmpcc --help`` and other commands stay fast
    import gpytorch
    import torch

__all__ = ["build_model"]


def _kernel(expr: str, d: int, feature_names: Sequence[str] | None = None) -> gpytorch.kernels.Kernel:
    """The gpytorch kernel of a ``--kernel`` expression over the feature columns (default names f0, f1, ...)."""
    from lmpcc.models.kernel_expr import build as build_kernel

    names = tuple(feature_names) if feature_names is not None else tuple(f"f{i}" for i in range(d))
    if len(names) != d:
        raise ValueError(f"build_model: {len(names)} feature names for {d} input columns")
    return build_kernel(expr, names)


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
