"""Kernels: the project default and the conversion of gpytorch kernels to a numpy :class:`KernelSpec`.

The default is the paper's ARD Matern 5/2 kernel ``ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=d))``:

    k(z, z') = s_f^2 (1 + sqrt5 d + 5 d^2 / 3) exp(-sqrt5 d),     d = || (z - z') / l ||.

:func:`kernel_spec` turns ``ScaleKernel(MaternKernel(nu in {0.5, 1.5, 2.5}) | RBFKernel)`` (ARD or a shared
lengthscale; a bare base kernel has s_f^2 = 1) into the export description used by
:class:`~lmpcc.models.posterior.Posterior`; any other structure raises a ``ValueError`` naming it.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import gpytorch
import numpy as np
import torch

from lmpcc.models.posterior import KernelSpec

__all__ = ["StationaryGram", "cross_kernel", "default_kernel", "kernel_spec"]

_MATERN_KIND = {0.5: "matern12", 1.5: "matern32", 2.5: "matern52"}


def default_kernel(input_dim: int, nu: float = 2.5) -> gpytorch.kernels.ScaleKernel:
    """``ScaleKernel(MaternKernel(nu, ard_num_dims=input_dim))`` in float64 (gpytorch initial values)."""
    if int(input_dim) < 1:
        raise ValueError(f"default_kernel: input_dim = {input_dim!r} is invalid: allowed integers >= 1")
    if float(nu) not in _MATERN_KIND:
        raise ValueError(f"default_kernel: nu = {nu!r} is invalid: allowed 0.5, 1.5, 2.5")
    k = gpytorch.kernels.ScaleKernel(gpytorch.kernels.MaternKernel(nu=float(nu), ard_num_dims=int(input_dim)))
    return k.double()


def _check_plain(k: gpytorch.kernels.Kernel, what: str) -> None:
    if getattr(k, "active_dims", None) is not None:
        raise ValueError(f"kernel_spec: {what} uses active_dims, which the export does not support")
    if len(getattr(k, "batch_shape", torch.Size())) != 0:
        raise ValueError(f"kernel_spec: {what} has batch_shape {tuple(k.batch_shape)}; only unbatched kernels")


def kernel_spec(covar_module: gpytorch.kernels.Kernel, input_dim: int) -> KernelSpec:
    """KernelSpec of a supported gpytorch kernel for inputs of dimension ``input_dim``.

    Raises:
        ValueError: for an unsupported kernel class or structure (the message names it).
    """
    outputscale = 1.0
    k = covar_module
    if isinstance(k, gpytorch.kernels.ScaleKernel):
        _check_plain(k, "ScaleKernel")
        outputscale = float(k.outputscale.detach().reshape(()))
        k = k.base_kernel
    if isinstance(k, gpytorch.kernels.MaternKernel):
        nu = float(k.nu)
        if nu not in _MATERN_KIND:
            raise ValueError(f"kernel_spec: MaternKernel nu = {nu} is unsupported: allowed 0.5, 1.5, 2.5")
        kind = _MATERN_KIND[nu]
    elif type(k) is gpytorch.kernels.RBFKernel:
        kind = "rbf"
    else:
        raise ValueError(
            f"kernel_spec: {type(covar_module).__name__}"
            + (f"({type(k).__name__})" if k is not covar_module else "")
            + " is unsupported: use ScaleKernel(MaternKernel(nu=0.5|1.5|2.5)) or ScaleKernel(RBFKernel),"
            " optionally with ard_num_dims"
        )
    _check_plain(k, type(k).__name__)
    ls = k.lengthscale.detach().reshape(-1).cpu().numpy().astype(float)
    if ls.size == 1:
        ls = np.full(int(input_dim), float(ls[0]))
    if ls.size != int(input_dim):
        raise ValueError(
            f"kernel_spec: the kernel has {ls.size} lengthscales but the inputs have {input_dim} dimensions"
        )
    return KernelSpec(kind=kind, lengthscale=ls, outputscale=outputscale)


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


_TORCH_OPS = SimpleNamespace(exp=torch.exp, sqrt=torch.sqrt)


def cross_kernel(covar_module: gpytorch.kernels.Kernel, U: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """K(U, z) (M, q) for prediction, evaluated with the same formula as the frozen Posterior.

    :func:`lmpcc.models.posterior.kernel_matrix` uses explicit differences and a 1e-12 floor under the
    square root of the Matérn distance (for CasADi derivatives at d = 0); gpytorch forms |u|^2 + |z|^2 -
    2 u.z. The two differ by ~1e-12 s_f^2 per entry, which a large ||a||_1 (high signal-to-noise fits)
    amplifies past 1e-10. Predicting with the Posterior's formula keeps ``predict`` and ``posterior()``
    equal to round-off. Kernels :func:`kernel_spec` does not describe fall back to gpytorch. No gradient.
    """
    from lmpcc.models.posterior import _profile

    try:
        spec = kernel_spec(covar_module, U.shape[1])
    except ValueError:
        with torch.no_grad():
            k = covar_module(U, z)
            return k.to_dense() if hasattr(k, "to_dense") else k
    ls = torch.as_tensor(spec.lengthscale, dtype=torch.float64)
    Us, zs = U.detach() / ls, z.detach() / ls
    out = torch.empty(U.shape[0], z.shape[0], dtype=torch.float64)
    step = max(1, int(4_000_000 // max(1, U.shape[0] * U.shape[1])))
    for i in range(0, z.shape[0], step):
        diff = Us[:, None, :] - zs[None, i : i + step, :]
        out[:, i : i + step] = spec.outputscale * _profile(spec.kind, (diff * diff).sum(-1), _TORCH_OPS)
    return out
