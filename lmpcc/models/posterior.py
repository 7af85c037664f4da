"""Frozen posteriors: the compact prediction terms of a trained model, the single source for export.

Every model in :mod:`lmpcc.models` predicts, after training, with one vector ``a`` and one matrix ``C``
(``shared/reference/laplace-student-t.md`` §6):

    mu(z)      = m + k_u(z)^T a
    sigma_f^2  = s * (k(z, z) - k_u(z)^T C k_u(z))          latent variance (s = variance_scale)
    sigma_y^2  = sigma_f^2 + observation_variance             observed variance

with ``k_u(z) = K(U, z)`` over the training or inducing inputs ``U``. All of it lives in the model's
*standardised* coordinates; the stored affine transforms map physical inputs in and outputs out:

    z_std = (z - input_shift) / input_scale,     y = output_shift + output_scale * y_std,
    variances scale by output_scale^2.

The kernel is evaluated by :func:`kernel_matrix` over an ``ops`` namespace (numpy, or casadi for the
MPC export), so the formula exists once. :class:`Posterior` holds numpy arrays only: it knows nothing
of torch or casadi, and it is what gets serialised next to a trained model.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

__all__ = ["KernelSpec", "Posterior", "kernel_matrix", "SUPPORTED_KERNELS", "NUMPY_OPS"]

SUPPORTED_KERNELS = ("rbf", "matern12", "matern32", "matern52")

NUMPY_OPS = SimpleNamespace(exp=np.exp, sqrt=np.sqrt)

_D2_EPS = 1e-12
"""Added under the square root of the scaled distance: the derivative of sqrt at 0 is infinite, which
gives NaN gradients in CasADi when a query coincides with a training input (reference §6)."""


@dataclass(frozen=True)
class KernelSpec:
    """A scaled stationary kernel ``outputscale * k(|z - z'| / lengthscale)`` (ARD lengthscales).

    Attributes:
        kind: one of ``rbf``, ``matern12``, ``matern32``, ``matern52``.
        lengthscale: (d,) per-input lengthscales (standardised units).
        outputscale: signal variance s_f^2.
    """

    kind: str
    lengthscale: np.ndarray
    outputscale: float

    def __post_init__(self) -> None:
        if self.kind not in SUPPORTED_KERNELS:
            raise ValueError(
                f"KernelSpec.kind = {self.kind!r} is invalid: allowed {', '.join(SUPPORTED_KERNELS)}"
            )
        ls = np.asarray(self.lengthscale, dtype=float).reshape(-1)
        if ls.size == 0 or not np.all(np.isfinite(ls)) or np.any(ls <= 0):
            raise ValueError(f"KernelSpec.lengthscale = {ls!r} is invalid: need positive finite values")
        object.__setattr__(self, "lengthscale", ls)
        if not (math.isfinite(self.outputscale) and self.outputscale > 0):
            raise ValueError(f"KernelSpec.outputscale = {self.outputscale!r} is invalid: allowed (0, inf)")

    @property
    def input_dim(self) -> int:
        return int(self.lengthscale.size)


def _profile(kind: str, d2: Any, ops: Any) -> Any:
    """Unit-variance kernel value as a function of the squared scaled distance ``d2``."""
    if kind == "rbf":
        return ops.exp(-0.5 * d2)
    d = ops.sqrt(d2 + _D2_EPS)
    if kind == "matern12":
        return ops.exp(-d)
    if kind == "matern32":
        s3 = math.sqrt(3.0) * d
        return (1.0 + s3) * ops.exp(-s3)
    if kind == "matern52":
        s5 = math.sqrt(5.0) * d
        return (1.0 + s5 + 5.0 / 3.0 * d2) * ops.exp(-s5)
    raise ValueError(f"kernel kind {kind!r} is not supported")  # guarded by KernelSpec


def kernel_matrix(spec: KernelSpec, U: np.ndarray, z: Any, ops: Any = NUMPY_OPS) -> Any:
    """K(U, z) for inputs ``U`` (M, d) and queries.

    With numpy ``z`` of shape (q, d) the result is (M, q). With a casadi column ``z`` (d x 1, SX or MX) and
    ``ops`` = casadi, the result is an (M x 1) casadi expression: ``U`` is a constant so each row is an
    explicit function of z.
    """
    ls = spec.lengthscale
    if ops is NUMPY_OPS:
        zq = np.atleast_2d(np.asarray(z, dtype=float))
        diff = (U[:, None, :] - zq[None, :, :]) / ls
        d2 = np.sum(diff * diff, axis=-1)
        return spec.outputscale * _profile(spec.kind, d2, ops)
    # symbolic path: z is a (d x 1) casadi column; build d2 as an (M x 1) column.
    Us = U / ls
    zs = z / ls.reshape(-1, 1)
    d2 = ops.sum2((ops.repmat(zs.T, U.shape[0], 1) - Us) ** 2)
    return spec.outputscale * _profile(spec.kind, d2, ops)


@dataclass(frozen=True)
class Posterior:
    """Precomputed prediction terms of one trained single-output model (numpy, float64).

    Attributes:
        inputs: (M, d) training or inducing inputs ``U``, standardised.
        a: (M,) mean weights.
        C: (M, M) symmetric variance matrix (may be indefinite for Laplace with W < 0).
        kernel: the covariance function.
        mean_constant: prior mean m in standardised output units (a constant mean; 0 for none).
        observation_variance: added to the latent variance for y (Student-t: sigma^2 nu/(nu-2);
            Gaussian: sigma_n^2); ``inf`` when it does not exist (Student-t with nu <= 2).
        variance_scale: multiplies the latent variance (true Student-t process: (nu+beta-2)/(nu+n-2)).
        input_shift, input_scale: (d,) affine input standardisation.
        output_shift, output_scale: affine output standardisation.
        meta: free-form description (model class, likelihood, output name, versions).
    """

    inputs: np.ndarray
    a: np.ndarray
    C: np.ndarray
    kernel: KernelSpec
    mean_constant: float = 0.0
    observation_variance: float = 0.0
    variance_scale: float = 1.0
    input_shift: np.ndarray | None = None
    input_scale: np.ndarray | None = None
    output_shift: float = 0.0
    output_scale: float = 1.0
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        U = np.atleast_2d(np.asarray(self.inputs, dtype=float))
        M, d = U.shape
        a = np.asarray(self.a, dtype=float).reshape(-1)
        C = np.asarray(self.C, dtype=float)
        if a.shape != (M,):
            raise ValueError(f"Posterior.a has shape {a.shape}; expected ({M},) to match inputs {U.shape}")
        if C.shape != (M, M):
            raise ValueError(f"Posterior.C has shape {C.shape}; expected ({M}, {M})")
        if d != self.kernel.input_dim:
            raise ValueError(
                f"Posterior.inputs have {d} columns but the kernel has {self.kernel.input_dim} lengthscales"
            )
        shift = np.zeros(d) if self.input_shift is None else np.asarray(self.input_shift, float).reshape(-1)
        scale = np.ones(d) if self.input_scale is None else np.asarray(self.input_scale, float).reshape(-1)
        if shift.shape != (d,) or scale.shape != (d,) or np.any(scale <= 0):
            raise ValueError(f"Posterior.input_shift/input_scale must be ({d},) with positive scales")
        for name, arr in (("inputs", U), ("a", a), ("C", C)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Posterior.{name} contains NaN or inf")
        for k, v in (("inputs", U), ("a", a), ("C", 0.5 * (C + C.T)), ("input_shift", shift), ("input_scale", scale)):
            object.__setattr__(self, k, v)

    # ---- evaluation (numpy) ----------------------------------------------------------------
    @property
    def input_dim(self) -> int:
        return int(self.inputs.shape[1])

    def standardise(self, z: np.ndarray) -> np.ndarray:
        return (np.atleast_2d(np.asarray(z, dtype=float)) - self.input_shift) / self.input_scale

    def mean(self, z: np.ndarray) -> np.ndarray:
        """Posterior mean at physical inputs ``z`` (q, d), in physical output units. O(M) per point."""
        zs = self._check(z)
        Ku = kernel_matrix(self.kernel, self.inputs, zs)
        return self.output_shift + self.output_scale * (self.mean_constant + Ku.T @ self.a)

    def variance(self, z: np.ndarray, observed: bool = False) -> np.ndarray:
        """Latent (or, with ``observed``, observation) variance at ``z``, physical units. O(M^2) per point.

        Negative values from round-off (or from an indefinite C) are clamped at 0.
        """
        zs = self._check(z)
        Ku = kernel_matrix(self.kernel, self.inputs, zs)
        kss = self.kernel.outputscale * np.ones(zs.shape[0])
        # (C K) o K summed over rows: a BLAS matrix product, ~20x faster than a 3-operand einsum
        var = self.variance_scale * (kss - np.sum((self.C @ Ku) * Ku, axis=0))
        var = np.maximum(var, 0.0)
        if observed:
            var = var + self.observation_variance
        return self.output_scale**2 * var

    def _check(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        if z.ndim == 1:
            if z.size != self.input_dim:
                raise ValueError(f"query has {z.size} values; this posterior takes {self.input_dim} inputs")
            z = z[None, :]
        if z.ndim != 2 or z.shape[1] != self.input_dim:
            raise ValueError(f"query has shape {z.shape}; expected (q, {self.input_dim})")
        if not np.all(np.isfinite(z)):
            raise ValueError("query contains NaN or inf")
        return self.standardise(z)

    # ---- persistence as plain data ----------------------------------------------------------
    def to_state(self) -> dict[str, Any]:
        """Plain dict of arrays and scalars (for ``torch.save``/``numpy.savez`` or JSON)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "kernel"}
        d["kernel"] = {
            "kind": self.kernel.kind,
            "lengthscale": self.kernel.lengthscale,
            "outputscale": self.kernel.outputscale,
        }
        return d

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "Posterior":
        st = dict(state)
        k = st.pop("kernel")
        return cls(kernel=KernelSpec(k["kind"], np.asarray(k["lengthscale"]), float(k["outputscale"])), **st)
