"""The linearised export: a per-stage first-order model of a posterior's mean and variance in the features.

For q mean outputs and the first q_v of them with a variance, around an expansion point z_k (one per MPC
stage, refreshed from the plan before every solve):

    mean_k(z) = mu_k + J_k (z - z_k),     var_k(z) = v_k exp(b_k tanh(G_k (z - z_k) / b_k)),

mu_k, v_k the exact mean and variance at z_k, J_k and G_k = d log var / d z their Jacobians there, and
b_k = clip(log(v_max / v_k), 0.05, 1). The variance model is positive, equals v_k at z_k, has the exact
first derivative there (d var / dz = v_k G_k) and stays within v_k e^(+-b_k) far from it: never above the
output's prior variance v_max (the largest a posterior variance can be), so one step of an optimiser
cannot inflate it without bound. An NLP that holds this model sees affine terms in z only.

The per-stage parameter vector is

    p_k = [z_k (d), mu_k (q), vec J_k (q d, column-major), log v_k (q_v), vec G_k (q_v d), b_k (q_v)]

and :meth:`Linearisation.parameters` computes the rows of all stages in one vectorised evaluation. The
Jacobians come from (``jacobian``)

- ``"analytic"`` (default): the stationary kernels' closed-form slopes (:mod:`lmpcc.export.kernel_slopes`),
  O(M^2 n_v + M d n) per refresh; a kernel without one falls back to ``"fd"``;
- ``"fd"``: forward differences (relative step 1e-6 of each feature's scale) on the posteriors' own numpy
  ``mean``/``variance`` -- any kernel the posterior evaluates, about d times the cost;
- ``"casadi"``: the CasADi Jacobian of an exact closed form (``exact``, e.g. :func:`stack_closed_form`);
  exact and slowest, the reference of the tests, and the only source for a bare function
  (:func:`linearised`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from lmpcc.export.kernel_slopes import AnalyticTerms, analytic_ok
from lmpcc.models.posterior import kernel_diag

__all__ = ["JACOBIANS", "Linearisation", "linearised", "prior_variance"]

JACOBIANS = ("analytic", "fd", "casadi")
_VAR_BOUND = (0.05, 1.0)  # range of b_k in var = v exp(b_k tanh(G dz / b_k))
_VAR_FLOOR = 1e-12  # below it log(var) is taken at the floor


def prior_variance(post: Any, observed: bool) -> float:
    """The variance far from all data, s_v k(z, z) (+ the observation variance), physical units
    (k(z, z) of a stationary kernel, evaluated at the first training input)."""
    kzz = float(np.max(kernel_diag(post.kernel, np.asarray(post.inputs, dtype=float)[:1])))
    lat = post.variance_scale * kzz
    obs = post.observation_variance if observed and np.isfinite(post.observation_variance) else 0.0
    return float(post.output_scale**2 * (lat + obs))


class Linearisation:
    """The per-stage first-order model of the module docstring, for q outputs over d features.

    Args:
        posteriors: one frozen posterior per mean output (None: that output's mean is 0), all over the same
            features z (d).
        n_var: the leading outputs whose variance is linearised (0: mean only); each needs a posterior
            unless the exact function gives the variances (``jacobian="casadi"``).
        observed: add the posteriors' observation variance (the caller converts it first) instead of the
            latent sigma^2_f alone.
        n_var_stages: rows whose variance is needed (an MPC's N_prob stages); later rows repeat the
            variance of the last of them.
        jacobian: ``"analytic"``, ``"fd"`` or ``"casadi"`` (module docstring).
        exact: CasADi ``z -> (mean (q), var (>= n_var))``; required for ``jacobian="casadi"``.
        feature_scale: (d,) typical magnitude of each feature (the finite-difference step is 1e-6 of it).
        variance_order: 1: the variance is first order in z; 0: frozen at the expansion point.
    """

    def __init__(
        self,
        posteriors: Sequence[Any],
        *,
        n_var: int = 0,
        observed: bool = False,
        n_var_stages: int | None = None,
        jacobian: str = "analytic",
        exact: ca.Function | None = None,
        feature_scale: np.ndarray | None = None,
        variance_order: int = 1,
    ) -> None:
        self.posteriors = list(posteriors)
        if jacobian not in JACOBIANS:
            raise ValueError(f"Linearisation: jacobian = {jacobian!r} is invalid: allowed {', '.join(JACOBIANS)}")
        if jacobian == "casadi" and exact is None:
            raise ValueError("Linearisation: jacobian = 'casadi' needs the exact closed form (exact=...)")
        if isinstance(n_var, bool) or not isinstance(n_var, int) or not 0 <= n_var <= len(self.posteriors):
            raise ValueError(f"Linearisation: n_var = {n_var!r} is invalid: expected 0..{len(self.posteriors)}")
        if n_var and jacobian != "casadi" and any(p is None for p in self.posteriors[:n_var]):
            raise ValueError(f"Linearisation: the variance of the first {n_var} outputs needs a posterior of each")
        if variance_order not in (0, 1):
            raise ValueError(f"Linearisation: variance_order = {variance_order!r} is invalid: allowed 0, 1")
        dims = {int(p.input_dim) for p in self.posteriors if p is not None}
        if exact is not None:
            dims.add(int(exact.numel_in(0)))
        if len(dims) != 1:
            raise ValueError(f"Linearisation: the outputs take different numbers of features {sorted(dims)}")
        self.d = dims.pop()
        self.n_mean = len(self.posteriors)
        self.n_var = n_var
        self.observed = bool(observed)
        self.n_var_stages = n_var_stages
        known = [p for p in self.posteriors if p is not None]
        if jacobian == "analytic" and not all(analytic_ok(p) for p in known):
            jacobian = "fd"  # a kernel without an analytic slope here
        if jacobian != "casadi" and not known:
            raise ValueError("Linearisation: no posterior to linearise (give posteriors or jacobian='casadi')")
        self.jacobian = jacobian
        self.exact = exact
        self.scale = np.ones(self.d) if feature_scale is None else np.maximum(np.abs(feature_scale), 1e-9)
        self.variance_order = variance_order
        self.var_max = np.array([
            prior_variance(p, self.observed) if p is not None else np.inf for p in self.posteriors[:n_var]
        ])
        """Prior (largest) variance of each linearised output, the ceiling of its variance model."""
        self._exact_maps: dict[int, ca.Function] = {}
        self._analytic: dict[int, AnalyticTerms] = {}  # prepared per output on first use

    @property
    def n_params(self) -> int:
        """Length of a stage's parameter vector p_k."""
        d, q, nv = self.d, self.n_mean, self.n_var
        return d + q + q * d + (2 * nv + nv * d if nv else 0)

    # ------------------------------------------------------------------------------------------------
    # the symbolic model
    def split(self, p: Any) -> dict[str, Any]:
        """Views of a parameter vector p (numeric or symbolic): ``z0``, ``mean``, ``mean_jac`` (q x d) and,
        with a variance, ``log_var``, ``var_jac`` (q_v x d), ``b``."""
        d, q, nv = self.d, self.n_mean, self.n_var
        out = {"z0": p[0:d], "mean": p[d : d + q], "mean_jac": _matrix(p[d + q : d + q + q * d], q, d)}
        if nv:
            o = d + q + q * d
            out["log_var"] = p[o : o + nv]
            out["var_jac"] = _matrix(p[o + nv : o + nv + nv * d], nv, d)
            out["b"] = p[o + nv + nv * d : o + 2 * nv + nv * d]
        return out

    def symbolic(self, z: Any, p: Any) -> tuple[Any, Any]:
        """(mean (q), var (q_v) or None) of the model at features ``z`` (d x 1) with parameters ``p``."""
        v = self.split(p)
        dz = z - v["z0"]
        mean = v["mean"] + ca.mtimes(v["mean_jac"], dz)
        if not self.n_var:
            return mean, None
        b = v["b"]
        return mean, ca.exp(v["log_var"] + b * ca.tanh(ca.mtimes(v["var_jac"], dz) / b))

    def function(self, name: str = "linearised") -> ca.Function:
        """``name(z, p) -> (mean[, var])``."""
        z, p = ca.SX.sym("z", self.d), ca.SX.sym("p", self.n_params)
        mean, var = self.symbolic(z, p)
        return ca.Function(name, [z, p], [mean] + ([var] if var is not None else []))

    # ------------------------------------------------------------------------------------------------
    # the numeric refresh
    def parameters(self, Z: np.ndarray) -> np.ndarray:
        """(n, n_params) parameter rows at expansion points Z (n, d) (or one point (d,))."""
        Z = np.atleast_2d(np.asarray(Z, dtype=float))
        n = Z.shape[0]
        nv = n if self.n_var_stages is None else min(n, max(1, int(self.n_var_stages)))
        t = self.taylor(Z, nv if self.n_var else 0)
        rows = [Z, t["mean"], t["mean_jac"].reshape(n, -1, order="F")]
        if self.n_var:
            var = np.maximum(t["var"], _VAR_FLOOR)
            G = t["var_jac"] / var[:, :, None] * float(self.variance_order)
            lv, Gf = np.log(var), G.reshape(nv, -1, order="F")
            b = np.clip(np.log(self.var_max[None, :] / var), *_VAR_BOUND)
            if nv < n:  # rows past n_var_stages: the last variance row's values
                lv = np.vstack([lv, np.repeat(lv[-1:], n - nv, axis=0)])
                Gf = np.vstack([Gf, np.zeros((n - nv, Gf.shape[1]))])
                b = np.vstack([b, np.repeat(b[-1:], n - nv, axis=0)])
            rows += [lv, Gf, b]
        return np.hstack(rows)

    def taylor(self, Z: np.ndarray, n_var: int | None = None) -> dict[str, np.ndarray]:
        """Means (n, q), mean Jacobians (n, q, d), variances (n, q_v) and their Jacobians (n, q_v, d) at
        features Z (n, d); the variance parts only for the first ``n_var`` rows (default all)."""
        Z = np.atleast_2d(np.asarray(Z, dtype=float))
        n, d = Z.shape
        if d != self.d:
            raise ValueError(f"Linearisation.taylor: Z has {d} features, the model takes {self.d}")
        nv = n if n_var is None else max(0, min(int(n_var), n))
        if self.jacobian == "casadi":
            return self._taylor_casadi(Z, nv)
        if self.jacobian == "analytic":
            return self._taylor_analytic(Z, nv)
        return self._taylor_fd(Z, nv)

    def _mean_var(self, Z: np.ndarray, with_var: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Exact means (n, q) and variances (n, q_v) at features Z (n, d)."""
        n = Z.shape[0]
        mean = np.zeros((n, self.n_mean))
        for i, post in enumerate(self.posteriors):
            if post is not None:
                mean[:, i] = post.mean(Z)
        if not with_var:
            return mean, None
        var = np.zeros((n, self.n_var))
        for i in range(self.n_var):
            var[:, i] = self.posteriors[i].variance(Z, observed=self.observed)
        return mean, var

    def _taylor_fd(self, Z: np.ndarray, nv: int) -> dict[str, np.ndarray]:
        n, d = Z.shape
        h = 1e-6 * self.scale
        # all points at once: Z, then Z + h_j e_j for each feature j
        pts = np.concatenate([Z] + [Z + h[j] * np.eye(d)[j] for j in range(d)], axis=0)
        mean_all, _ = self._mean_var(pts, False)
        mean = mean_all[:n]
        Jm = np.stack([(mean_all[(j + 1) * n : (j + 2) * n] - mean) / h[j] for j in range(d)], axis=-1)
        out = {"mean": mean, "mean_jac": Jm}
        if self.n_var and nv > 0:
            vpts = np.concatenate([Z[:nv]] + [Z[:nv] + h[j] * np.eye(d)[j] for j in range(d)], axis=0)
            _, var_all = self._mean_var(vpts, True)
            var = var_all[:nv]
            Jv = np.stack([(var_all[(j + 1) * nv : (j + 2) * nv] - var) / h[j] for j in range(d)], axis=-1)
            out["var"], out["var_jac"] = var, Jv
        return out

    def _taylor_analytic(self, Z: np.ndarray, nv: int) -> dict[str, np.ndarray]:
        n, d = Z.shape
        out = {"mean": np.zeros((n, self.n_mean)), "mean_jac": np.zeros((n, self.n_mean, d))}
        if self.n_var and nv > 0:
            out["var"], out["var_jac"] = np.zeros((nv, self.n_var)), np.zeros((nv, self.n_var, d))
        for i, post in enumerate(self.posteriors):
            if post is None:
                continue
            want = bool(self.n_var) and nv > 0 and i < self.n_var
            terms = self._analytic.get(i)
            if terms is None:
                terms = self._analytic[i] = AnalyticTerms(post)
            t = terms(Z, nv if want else 0, self.observed)
            out["mean"][:, i], out["mean_jac"][:, i, :] = t["mean"], t["mean_jac"]
            if want:
                out["var"][:, i], out["var_jac"][:, i, :] = t["var"], t["var_jac"]
        return out

    def _taylor_casadi(self, Z: np.ndarray, nv: int) -> dict[str, np.ndarray]:
        n, d = Z.shape
        q, n_var = self.n_mean, self.n_var
        fn = self._exact_maps.get(n)
        if fn is None:
            z = ca.SX.sym("z", d)
            outs = self.exact(z)
            outs = outs if isinstance(outs, (list, tuple)) else [outs]
            m = ca.reshape(outs[0], q, 1)
            v = ca.reshape(outs[1], -1, 1)[0:n_var] if len(outs) > 1 else ca.SX(0, 1)
            fn = ca.Function("taylor", [z], [m, ca.jacobian(m, z), v, ca.jacobian(v, z)]).map(n)
            self._exact_maps[n] = fn
        m, Jm, v, Jv = (np.asarray(a, dtype=float) for a in fn(Z.T))
        out = {"mean": m.T, "mean_jac": Jm.reshape(q, n, d).transpose(1, 0, 2)}
        if n_var and nv > 0:
            out["var"] = v.T[:nv]
            out["var_jac"] = Jv.reshape(n_var, n, d).transpose(1, 0, 2)[:nv]
        return out


def _matrix(v: Any, rows: int, cols: int) -> Any:
    """The column-major (rows x cols) matrix of a vector view (CasADi or numpy)."""
    if isinstance(v, np.ndarray):
        return v.reshape(rows, cols, order="F")
    return ca.reshape(v, rows, cols)


def linearised(exact: ca.Function, *, variance_order: int = 1) -> Linearisation:
    """The linearisation of an exact closed form ``exact(z) -> (mean (q)[, var (q)])`` (from
    :func:`lmpcc.export.closed_form` / :func:`lmpcc.export.stack_closed_form`), its Jacobians from CasADi;
    every output with a variance has it linearised (no prior variance known: b_k = 1)."""
    if not isinstance(exact, ca.Function):
        raise ValueError(f"linearised: exact = {exact!r} is invalid: expected a casadi.Function")
    q = int(exact.numel_out(0))
    n_var = min(q, int(exact.numel_out(1))) if exact.n_out() > 1 else 0
    return Linearisation([None] * q, n_var=n_var, jacobian="casadi", exact=exact, variance_order=variance_order)
