"""Frozen posteriors: the compact prediction terms of a trained model, the single source for export.

Every model in :mod:`lmpcc.models` predicts, after training, with one vector ``a`` and one matrix ``C``
(``shared/reference/laplace-student-t.md`` §6):

    mu(z)      = m(z) + k_u(z)^T a                          m(z) = c + w^T z (Zero/Constant/LinearMean)
    sigma_f^2  = s * (k(z, z) - k_u(z)^T C k_u(z))          latent variance (s = variance_scale)
    sigma_y^2  = sigma_f^2 + observation_variance             observed variance

with ``k_u(z) = K(U, z)`` over the training or inducing inputs ``U``. All of it lives in the model's
*standardised* coordinates; the stored affine transforms map physical inputs in and outputs out:

    z_std = (z - input_shift) / input_scale,     y = output_shift + output_scale * y_std,
    variances scale by output_scale^2.

The kernel is a frozen :class:`KernelSpec` tree (any composition of the gpytorch kernels of
:mod:`lmpcc.models.kernel_forms`, whose registry holds each class's formula once); :func:`kernel_matrix`
and :func:`kernel_diag` evaluate it over numpy or, for the MPC export, casadi (``ops=casadi``). :class:`Posterior` holds numpy arrays only: it knows nothing
of torch or casadi, and it is what gets serialised next to a trained model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lmpcc.models.kernel_forms import (
    NUMPY_OPS,
    KernelSpec,
    NumpyCross,
    NumpyDiag,
    SymbolicCross,
    SymbolicDiag,
    evaluate,
    stationary_spec,
    supported_kernels,
)

__all__ = [
    "KernelSpec",
    "NUMPY_OPS",
    "Posterior",
    "SUPPORTED_KERNELS",
    "kernel_diag",
    "kernel_matrix",
    "prior_mean",
    "stationary_spec",
]

SUPPORTED_KERNELS = supported_kernels()

_CHUNK = 2_000_000
"""Entries of one K(U, Z) block in numpy evaluation (q is split so that M q stays below this)."""


def kernel_matrix(spec: KernelSpec, U: np.ndarray, z: Any, ops: Any = NUMPY_OPS) -> Any:
    """K(U, z) for inputs ``U`` (M, d) and queries, by the kernel registry (:mod:`lmpcc.models.kernel_forms`).

    With numpy ``z`` of shape (q, d) the result is (M, q). With a casadi column ``z`` (d x 1, SX or MX) and
    ``ops`` = casadi, the result is an (M x 1) casadi expression: ``U`` is a constant so each row is an
    explicit function of z.
    """
    U = np.atleast_2d(np.asarray(U, dtype=float))
    if ops is NUMPY_OPS:
        zq = np.atleast_2d(np.asarray(z, dtype=float))
        step = max(1, _CHUNK // max(1, U.shape[0] * max(1, U.shape[1])))
        if zq.shape[0] <= step:
            return evaluate(spec, NumpyCross(U, zq))
        return np.hstack([evaluate(spec, NumpyCross(U, zq[i : i + step])) for i in range(0, zq.shape[0], step)])
    return evaluate(spec, SymbolicCross(U, z, ops))


def kernel_diag(spec: KernelSpec, z: Any, ops: Any = NUMPY_OPS) -> Any:
    """k(z, z): (q,) for numpy queries (q, d); a casadi scalar for a casadi column ``z`` with ``ops`` = casadi."""
    if ops is NUMPY_OPS:
        zq = np.atleast_2d(np.asarray(z, dtype=float))
        return np.broadcast_to(evaluate(spec, NumpyDiag(zq)), (zq.shape[0],)).astype(float)
    return evaluate(spec, SymbolicDiag(z, ops))


def prior_mean(mean_constant: float, mean_weights: np.ndarray | None, z: Any, ops: Any = NUMPY_OPS) -> Any:
    """m(z) = c + w^T z (standardised z): (q,) for numpy (q, d), a casadi scalar for a casadi column."""
    if mean_weights is None:
        return mean_constant if ops is not NUMPY_OPS else np.full(np.atleast_2d(z).shape[0], float(mean_constant))
    if ops is NUMPY_OPS:
        return float(mean_constant) + np.atleast_2d(np.asarray(z, dtype=float)) @ mean_weights
    return float(mean_constant) + ops.dot(ops.DM(mean_weights), z)


@dataclass(frozen=True)
class Posterior:
    """Precomputed prediction terms of one trained single-output model (numpy, float64).

    Attributes:
        inputs: (M, d) training or inducing inputs ``U``, standardised.
        a: (M,) mean weights.
        C: (M, M) symmetric variance matrix (may be indefinite for Laplace with W < 0).
        kernel: the frozen covariance function (a :class:`KernelSpec` tree).
        mean_constant: constant c of the prior mean m(z) = c + w^T z, standardised output units.
        mean_weights: (d,) w of a ``LinearMean`` over the standardised inputs; ``None`` for a constant mean.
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
    mean_weights: np.ndarray | None = None

    def __post_init__(self) -> None:
        U = np.atleast_2d(np.asarray(self.inputs, dtype=float))
        M, d = U.shape
        a = np.asarray(self.a, dtype=float).reshape(-1)
        C = np.asarray(self.C, dtype=float)
        if not isinstance(self.kernel, KernelSpec):
            raise ValueError(f"Posterior.kernel must be a KernelSpec; got {type(self.kernel).__name__}")
        if a.shape != (M,):
            raise ValueError(f"Posterior.a has shape {a.shape}; expected ({M},) to match inputs {U.shape}")
        if C.shape != (M, M):
            raise ValueError(f"Posterior.C has shape {C.shape}; expected ({M}, {M})")
        if self.kernel.input_dim and d != self.kernel.input_dim:
            raise ValueError(
                f"Posterior.inputs have {d} columns but the kernel was frozen for {self.kernel.input_dim} inputs"
            )
        if not self.kernel.input_dim:
            object.__setattr__(self, "kernel", KernelSpec(self.kernel.type, self.kernel.params, self.kernel.children,
                                                          self.kernel.active_dims, input_dim=d))
        shift = np.zeros(d) if self.input_shift is None else np.asarray(self.input_shift, float).reshape(-1)
        scale = np.ones(d) if self.input_scale is None else np.asarray(self.input_scale, float).reshape(-1)
        if shift.shape != (d,) or scale.shape != (d,) or np.any(scale <= 0):
            raise ValueError(f"Posterior.input_shift/input_scale must be ({d},) with positive scales")
        for name, arr in (("inputs", U), ("a", a), ("C", C)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Posterior.{name} contains NaN or inf")
        if self.mean_weights is not None:
            w = np.asarray(self.mean_weights, dtype=float).reshape(-1)
            if w.shape != (d,) or not np.all(np.isfinite(w)):
                raise ValueError(f"Posterior.mean_weights must be ({d},) finite values; got shape {w.shape}")
            object.__setattr__(self, "mean_weights", w)
        for k, v in (("inputs", U), ("a", a), ("C", 0.5 * (C + C.T)), ("input_shift", shift), ("input_scale", scale)):
            object.__setattr__(self, k, v)

    # ---- evaluation (numpy) ----------------------------------------------------------------
    @property
    def input_dim(self) -> int:
        return int(self.inputs.shape[1])

    def standardise(self, z: np.ndarray) -> np.ndarray:
        return (np.atleast_2d(np.asarray(z, dtype=float)) - self.input_shift) / self.input_scale

    def prior_mean(self, zs: Any, ops: Any = NUMPY_OPS) -> Any:
        """m(z_std) in standardised output units (numpy (q,) or a casadi scalar with ``ops`` = casadi)."""
        return prior_mean(self.mean_constant, self.mean_weights, zs, ops)

    def mean(self, z: np.ndarray) -> np.ndarray:
        """Posterior mean at physical inputs ``z`` (q, d), in physical output units. O(M) per point."""
        zs = self._check(z)
        Ku = kernel_matrix(self.kernel, self.inputs, zs)
        return self.output_shift + self.output_scale * (self.prior_mean(zs) + Ku.T @ self.a)

    def variance(self, z: np.ndarray, observed: bool = False) -> np.ndarray:
        """Latent (or, with ``observed``, observation) variance at ``z``, physical units. O(M^2) per point.

        Negative values from round-off (or from an indefinite C) are clamped at 0.
        """
        zs = self._check(z)
        Ku = kernel_matrix(self.kernel, self.inputs, zs)
        kss = kernel_diag(self.kernel, zs)
        # (C K) o K summed over rows: a BLAS matrix product instead of a 3-operand einsum (docs/results.md)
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
        """Plain dict of arrays and scalars (for ``torch.save``/``numpy.savez`` or JSON); the kernel as a tree."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "kernel"}
        d["kernel"] = self.kernel.to_state()
        return d

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "Posterior":
        """Inverse of :meth:`to_state` (also reads the single-kernel form of lmpcc <= 0.1)."""
        st = dict(state)
        k = st.pop("kernel")
        if st.get("mean_weights") is not None:
            st["mean_weights"] = np.asarray(st["mean_weights"], dtype=float)
        return cls(kernel=KernelSpec.from_state(k), **st)
