"""Kernels: the project default, freezing gpytorch kernel trees for export, and the fast Gram matrix.

The default is the paper's ARD Matern 5/2 kernel ``ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=d))``:

    k(z, z') = s_f^2 (1 + sqrt5 d + 5 d^2 / 3) exp(-sqrt5 d),     d = || (z - z') / l ||.

:func:`kernel_spec` freezes any tree of the gpytorch kernels in the registry of
:mod:`lmpcc.models.kernel_forms` (ScaleKernel, AdditiveKernel / ProductKernel, active_dims, over Matern,
RBF, RQ, Linear, Periodic, Polynomial and Constant kernels) into the :class:`KernelSpec` that the frozen
:class:`~lmpcc.models.posterior.Posterior` and the CasADi export evaluate; :func:`mean_spec` does the same
for ZeroMean / ConstantMean / LinearMean. Any other class raises a ``ValueError`` naming it and the
supported ones. :func:`cross_kernel`, :func:`prior_diag` and :func:`prior_mean_values` evaluate the frozen
forms for the models' ``predict``, so prediction and export agree to round-off; kernels outside the
registry fall back to gpytorch there (they predict, but cannot be exported).

:class:`StationaryGram` is the training-side fast path for a single scaled stationary kernel; every other
kernel (composites included) is evaluated by gpytorch during training, with the same values.
"""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import torch

from lmpcc.models.kernel_forms import KernelSpec, freeze_kernel, freeze_mean
from lmpcc.models.posterior import kernel_diag, kernel_matrix, prior_mean

__all__ = [
    "StationaryGram",
    "cross_kernel",
    "default_kernel",
    "kernel_spec",
    "mean_spec",
    "prior_diag",
    "prior_mean_values",
]

_MATERN_KIND = {0.5: "matern12", 1.5: "matern32", 2.5: "matern52"}


def default_kernel(input_dim: int, nu: float = 2.5) -> gpytorch.kernels.ScaleKernel:
    """``ScaleKernel(MaternKernel(nu, ard_num_dims=input_dim))`` in float64 (gpytorch initial values)."""
    if int(input_dim) < 1:
        raise ValueError(f"default_kernel: input_dim = {input_dim!r} is invalid: allowed integers >= 1")
    if float(nu) not in _MATERN_KIND:
        raise ValueError(f"default_kernel: nu = {nu!r} is invalid: allowed 0.5, 1.5, 2.5")
    k = gpytorch.kernels.ScaleKernel(gpytorch.kernels.MaternKernel(nu=float(nu), ard_num_dims=int(input_dim)))
    return k.double()


def _is_kernel_class(module, name: str) -> bool:
    return type(module) is getattr(gpytorch.kernels, name, None)


def _is_mean_class(module, name: str) -> bool:
    return type(module) is getattr(gpytorch.means, name, None)


def kernel_spec(covar_module: gpytorch.kernels.Kernel, input_dim: int) -> KernelSpec:
    """The frozen :class:`KernelSpec` tree of a gpytorch kernel for inputs of ``input_dim`` columns.

    Raises:
        ValueError: for a class outside the registry (the message names it and the supported ones), a
            batched kernel, Matern nu other than 1/2, 3/2, 5/2, or parameters that do not fit the inputs.
    """
    if not isinstance(covar_module, gpytorch.kernels.Kernel):
        raise ValueError(f"kernel_spec: {type(covar_module).__name__} is not a gpytorch kernel")
    return freeze_kernel(covar_module, int(input_dim), _is_kernel_class)


def mean_spec(mean_module: gpytorch.means.Mean, input_dim: int) -> tuple[float, np.ndarray | None]:
    """(constant, linear weights or None) of a ZeroMean / ConstantMean / LinearMean; ``ValueError`` otherwise."""
    return freeze_mean(mean_module, int(input_dim), _is_mean_class)


class StationaryGram:
    """K(X, X) of a supported kernel with a cheap analytic contraction gradient.

    For ``ScaleKernel(MaternKernel | RBFKernel)`` (or a bare base kernel), K = s_f^2 p(d2) with
    d2_ab = sum_j (z_aj - z_bj)^2, z = x / l. The Laplace gradient needs d/dtheta sum(K o M) for a fixed
    (detached) matrix M; with G = s_f^2 M o p'(d2),

        d/d s_f^2 = sum(M o p(d2)),
        d/d l_j   = -(2 / l_j) sum_ab G_ab (z_aj - z_bj)^2
                  = -(2 / l_j) [ (z_j^2)^T (G 1 + G^T 1) - 2 z_j^T G z_j ],

    O(n^2 d) with matrix products, instead of autograd through the kernel's n^2 x d graph.
    :meth:`contraction` returns a scalar, linear in the constrained hyperparameters with those
    coefficients, so that autograd carries the gradient on to the raw parameters through the constraints.
    """

    def __init__(self, covar_module: gpytorch.kernels.Kernel, x: torch.Tensor) -> None:
        k = covar_module
        self.scale_module = None
        if isinstance(k, gpytorch.kernels.ScaleKernel):
            self.scale_module = k
            k = k.base_kernel
        if isinstance(k, gpytorch.kernels.MaternKernel):
            self.kind = _MATERN_KIND[float(k.nu)]
        else:
            self.kind = "rbf"
        self.base = k
        with torch.no_grad():
            ls = k.lengthscale.detach().reshape(-1)
            self.ls = ls
            z = x / ls
            sq = (z * z).sum(1)
            d2 = torch.mm(z, z.T).mul_(-2.0).add_(sq[:, None]).add_(sq).clamp_min_(0.0)
            d2.diagonal().zero_()
            self.z = z
            self.d2 = d2
            self.os = (
                self.scale_module.outputscale.detach().reshape(()) if self.scale_module is not None else None
            )
            self.p, self.dp = _profile_and_slope(self.kind, d2)
            self.K = self.p * self.os if self.os is not None else self.p.clone()

    @staticmethod
    def supports(covar_module: gpytorch.kernels.Kernel, x: torch.Tensor) -> bool:
        k = covar_module
        if isinstance(k, gpytorch.kernels.ScaleKernel):
            if k.active_dims is not None or len(k.batch_shape) or k.outputscale.numel() != 1:
                return False
            k = k.base_kernel
        if isinstance(k, gpytorch.kernels.MaternKernel):
            if float(k.nu) not in _MATERN_KIND:
                return False
        elif type(k) is not gpytorch.kernels.RBFKernel:
            return False
        if k.active_dims is not None or len(k.batch_shape):
            return False
        return k.lengthscale.numel() in (1, x.shape[1])

    def contraction(self, M: torch.Tensor) -> torch.Tensor:
        """A scalar whose gradient in the kernel hyperparameters equals that of sum(K(theta) o M)."""
        parts = []
        with torch.no_grad():
            s = self.os if self.os is not None else torch.ones((), dtype=M.dtype)
            G = torch.mul(M, self.dp).mul_(s)
            r = G.sum(1) + G.sum(0)
            z2 = self.z * self.z
            quad = ((G @ self.z) * self.z).sum(0)  # z_j^T G z_j per column j
            per_column = z2.T @ r - 2.0 * quad
            if self.ls.numel() == 1:  # one shared lengthscale: sum over the input columns
                per_column = per_column.sum().reshape(1)
            gl = -(2.0 / self.ls) * per_column
            g_os = torch.dot(M.reshape(-1), self.p.reshape(-1))
        ls_t = self.base.lengthscale.reshape(-1)
        parts.append((ls_t * gl).sum())
        if self.scale_module is not None:
            parts.append(self.scale_module.outputscale.reshape(()) * g_os)
        return sum(parts)


def _profile_and_slope(kind: str, d2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit-variance kernel profile p(d2) and dp/d(d2) (0 where d2 = 0, whose weight (z_a - z_b)^2 is 0)."""
    if kind == "rbf":
        p = torch.exp(-0.5 * d2)
        return p, -0.5 * p
    d = d2.sqrt()
    if kind == "matern12":
        e = torch.exp(-d)
        slope = torch.where(d > 0, -e / (2.0 * d.clamp_min(1e-300)), torch.zeros_like(d))
        return e, slope
    if kind == "matern32":
        s3 = math.sqrt(3.0) * d
        e = torch.exp(-s3)
        return (1.0 + s3) * e, -1.5 * e
    s5 = d.mul_(math.sqrt(5.0))  # in place: d itself is not needed again
    e = torch.neg(s5).exp_()
    a = s5.add_(1.0)  # 1 + sqrt5 d, in place
    p = torch.add(a, d2, alpha=5.0 / 3.0).mul_(e)
    return p, a.mul_(e).mul_(-5.0 / 6.0)


def _frozen(covar_module, d: int) -> KernelSpec | None:
    try:
        return kernel_spec(covar_module, d)
    except ValueError:
        return None


def cross_kernel(covar_module: gpytorch.kernels.Kernel, U: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """K(U, z) (M, q) for prediction, evaluated by the frozen form the Posterior and the export use.

    gpytorch forms distances as |u|^2 + |z|^2 - 2 u.z and the frozen forms from explicit differences (with a
    1e-12 floor under the Matern square root, for CasADi derivatives); the two differ by ~1e-12 s_f^2 per
    entry, which a large ||a||_1 amplifies past 1e-10. Predicting with the frozen form keeps ``predict`` and
    ``posterior()`` equal to round-off. Kernels outside the registry fall back to gpytorch. No gradient.
    """
    spec = _frozen(covar_module, U.shape[1])
    if spec is None:
        with torch.no_grad():
            k = covar_module(U, z)
            return k.to_dense() if hasattr(k, "to_dense") else k
    K = kernel_matrix(spec, U.detach().cpu().numpy(), z.detach().cpu().numpy())
    return torch.from_numpy(np.ascontiguousarray(K, dtype=np.float64))


def prior_diag(covar_module: gpytorch.kernels.Kernel, z: torch.Tensor) -> torch.Tensor:
    """k(z, z) (q,) by the frozen form (gpytorch for kernels outside the registry). No gradient."""
    spec = _frozen(covar_module, z.shape[1])
    if spec is None:
        with torch.no_grad():
            k = covar_module(z, z, diag=True)
            return (k.to_dense() if hasattr(k, "to_dense") else k).reshape(-1)
    return torch.from_numpy(np.ascontiguousarray(kernel_diag(spec, z.detach().cpu().numpy()), dtype=np.float64))


def prior_mean_values(mean_module: gpytorch.means.Mean, z: torch.Tensor) -> torch.Tensor:
    """m(z) (q,) by the frozen affine form (gpytorch for means outside the registry). No gradient."""
    try:
        c, w = mean_spec(mean_module, z.shape[1])
    except ValueError:
        with torch.no_grad():
            m = mean_module(z).reshape(-1)
            return m if m.numel() == z.shape[0] else m.expand(z.shape[0])
    return torch.from_numpy(np.ascontiguousarray(prior_mean(c, w, z.detach().cpu().numpy()), dtype=np.float64))
