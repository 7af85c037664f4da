"""Closed-form feature gradients of a posterior with a stationary kernel, for the linearisation's refresh.

For the stationary kernels k = s phi(d2), d2 = |(z_s - u)/l|^2 of the posteriors,
dk/dz_s = s phi'(d2) 2 (z_s - u)/l^2, so with K = k(U, Z) (M x n) and any weights W (M x n) the sum
sum_i W_i dk_i/dz is two BLAS products: the mean uses W = a, the latent variance s_v (s - k^T C k) uses
W = -2 s_v C K. Cost O(M^2 n_v + M d n) for n query points of which n_v need the variance.

Only a ``ScaleKernel`` over one Matern (nu = 1/2, 3/2, 5/2) or RBF kernel over all inputs has a slope here
(:func:`analytic_ok`); any other kernel tree is differentiated by finite differences
(:class:`lmpcc.export.linearised.Linearisation`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["AnalyticTerms", "analytic_ok", "profile_slope", "stationary_kernel"]

_NU_KIND = {0.5: "matern12", 1.5: "matern32", 2.5: "matern52"}


def profile_slope(kind: str, d2: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit kernel phi(d2) and its slope d phi / d d2 for a squared scaled distance d2 (>= 0); the Matern
    forms take the distance as sqrt(d2 + eps), as :func:`lmpcc.models.posterior.kernel_matrix` does."""
    if kind == "rbf":
        phi = np.exp(-0.5 * d2)
        return phi, -0.5 * phi
    r = np.sqrt(d2 + eps)
    if kind == "matern12":
        e = np.exp(-r)
        return e, -e / (2.0 * r)
    if kind == "matern32":
        s3 = np.sqrt(3.0) * r
        e = np.exp(-s3)
        return (1.0 + s3) * e, -1.5 * e
    if kind == "matern52":
        s5 = np.sqrt(5.0) * r
        e = np.exp(-s5)
        # d/dd2 of (1 + sqrt5 r + 5/3 d2) e^{-sqrt5 r} with dr/dd2 = 1 / (2 r)
        return (1.0 + s5 + 5.0 / 3.0 * d2) * e, e * (5.0 / 3.0 - 2.5 - 5.0 * np.sqrt(5.0) / 6.0 * d2 / r)
    raise ValueError(f"no analytic kernel slope for kind {kind!r}")


def stationary_kernel(kernel: Any) -> tuple[str, np.ndarray, float] | None:
    """(kind, lengthscale (d,), outputscale) of a ``ScaleKernel(MaternKernel | RBFKernel)`` over all inputs
    (the kernels whose slope :func:`profile_slope` knows), else None."""
    try:
        if kernel.type != "ScaleKernel" or len(kernel.children) != 1 or kernel.active_dims is not None:
            return None
        base = kernel.children[0]
        if base.active_dims is not None:
            return None
        if base.type == "RBFKernel":
            kind = "rbf"
        elif base.type == "MaternKernel":
            kind = _NU_KIND.get(float(base.params["nu"]))
            if kind is None:
                return None
        else:
            return None
        d = int(kernel.input_dim)
        ls = np.broadcast_to(np.asarray(base.params["lengthscale"], dtype=float).reshape(-1), (d,)).copy()
        return kind, ls, float(np.asarray(kernel.params["outputscale"], dtype=float).reshape(-1)[0])
    except (AttributeError, KeyError, TypeError, ValueError):
        return None


def analytic_ok(post: Any) -> bool:
    """True when the posterior's kernel is one :func:`profile_slope` knows and it reproduces the
    posterior's own kernel values (checked at a few points)."""
    try:
        from lmpcc.models.kernel_forms import D2_EPS
        from lmpcc.models.posterior import kernel_matrix

        st = stationary_kernel(post.kernel)
        if st is None:
            return False
        kind, ls, outputscale = st
        U = np.asarray(post.inputs, dtype=float)[:5]
        zq = U[:3] + 0.3
        d2 = np.sum(((U[:, None, :] - zq[None, :, :]) / ls) ** 2, axis=-1)
        mine = outputscale * profile_slope(kind, d2, D2_EPS)[0]
        return bool(np.allclose(mine, kernel_matrix(post.kernel, U, zq), rtol=1e-10, atol=1e-14))
    except Exception:  # noqa: BLE001 -- any unknown kernel structure: use finite differences
        return False


class AnalyticTerms:
    """Mean, variance and their feature gradients of one posterior with a stationary kernel
    (:func:`stationary_kernel`), in closed form, with everything that does not depend on the query features
    prepared once (the refresh runs every control step).

    With u_i the M training inputs and z the standardised query, d2_i = sum_j (u_ij - z_j)^2 / l_j^2,
    k_i = s phi(d2_i), and dk_i/dz = 2 s phi'(d2_i) (z - u_i) / l^2 (divided by the input scale for the
    physical z). Mean m = mu_0 + w.z + k^T a; variance s_v (s - k^T C k) (+ the observation variance).
    """

    def __init__(self, post: Any) -> None:
        from lmpcc.models.kernel_forms import D2_EPS

        st = stationary_kernel(post.kernel)
        if st is None:
            raise ValueError("AnalyticTerms: the posterior's kernel is not a ScaleKernel over one Matern / RBF kernel")
        self.kind, ls, self.outputscale = st
        self.eps = D2_EPS
        self.ls2 = ls**2
        self.scale = np.asarray(post.input_scale, dtype=float)
        self.shift = np.asarray(post.input_shift, dtype=float)
        self.U = np.ascontiguousarray(np.asarray(post.inputs, dtype=float))
        self.U_ls2 = self.U / self.ls2
        self.U_norm = np.sum(self.U * self.U_ls2, axis=1)
        self.a = np.asarray(post.a, dtype=float)
        self.C = np.ascontiguousarray(np.asarray(post.C, dtype=float))
        w = getattr(post, "mean_weights", None)
        self.w = None if w is None else np.asarray(w, dtype=float)
        self.mean_constant = float(post.mean_constant)
        self.output_shift, self.output_scale = float(post.output_shift), float(post.output_scale)
        self.variance_scale = float(post.variance_scale)
        self.observation_variance = float(post.observation_variance)

    def __call__(self, Z: np.ndarray, nv: int, observed: bool) -> dict[str, np.ndarray]:
        """Mean (n,), its gradient (n, d) and, for the first ``nv`` rows, the variance and its gradient, in
        physical units, at physical features Z (n, d)."""
        zs = (Z - self.shift) / self.scale
        d2 = self.U_norm[:, None] + np.sum(zs * zs / self.ls2, axis=1)[None, :] - 2.0 * (self.U_ls2 @ zs.T)
        np.maximum(d2, 0.0, out=d2)
        phi, dphi = profile_slope(self.kind, d2, self.eps)
        K, dK = self.outputscale * phi, self.outputscale * dphi  # (M, n)

        def weighted_grad(Wt: np.ndarray, cols: slice) -> np.ndarray:
            """sum_i W_i dk_i/dz at the rows ``cols`` of Z, physical z (n, d)."""
            Wd = Wt * dK[:, cols]
            return 2.0 * (np.sum(Wd, axis=0)[:, None] * zs[cols] - Wd.T @ self.U) / self.ls2 / self.scale

        w = self.w
        prior = self.mean_constant + (zs @ w if w is not None else 0.0)
        out = {
            "mean": self.output_shift + self.output_scale * (prior + K.T @ self.a),
            "mean_jac": self.output_scale * (weighted_grad(self.a[:, None], slice(None))
                                             + (w / self.scale if w is not None else 0.0)),
        }
        if nv > 0:
            Kv = K[:, :nv]
            CK = self.C @ Kv
            lat = self.variance_scale * (self.outputscale - np.sum(Kv * CK, axis=0))
            var = np.maximum(lat, 0.0) + (self.observation_variance if observed else 0.0)
            s2 = self.output_scale**2
            out["var"] = s2 * var
            out["var_jac"] = s2 * self.variance_scale * weighted_grad(-2.0 * CK, slice(0, nv))
        return out
