"""Kernels: the project default and the conversion of gpytorch kernels to a numpy :class:`KernelSpec`.

The default is the paper's ARD Matern 5/2 kernel ``ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=d))``:

    k(z, z') = s_f^2 (1 + sqrt5 d + 5 d^2 / 3) exp(-sqrt5 d),     d = || (z - z') / l ||.

:func:`kernel_spec` turns ``ScaleKernel(MaternKernel(nu in {0.5, 1.5, 2.5}) | RBFKernel)`` (ARD or a shared
lengthscale; a bare base kernel has s_f^2 = 1) into the export description used by
:class:`~lmpcc.models.posterior.Posterior`; any other structure raises a ``ValueError`` naming it.
"""

from __future__ import annotations

import gpytorch
import numpy as np
import torch

from lmpcc.models.posterior import KernelSpec

__all__ = ["default_kernel", "kernel_spec"]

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
