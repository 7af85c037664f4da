"""The one door for learned terms: a hook that gives the MPC the mismatch mean and variance at a stage.

A :class:`LearnedHook` is a CasADi function of the stage's body state x6 = [X, Y, psi, v_x, v_y, r], its
actuator values u3 = [delta, F_x,F, F_x,R] and (optionally) a per-stage parameter vector p_k:

    (x6, u3[, p_k]) -> (mean [dF_yF, dF_yR, dr] in N, N, rad/s,  var [sigma^2_FyF, sigma^2_FyR] in N^2)

with ``parameters(X, U) -> (N, n_params)`` evaluated by the controller on the shifted previous plan before
every solve. Two implementations of the same door:

- :func:`closed_form_hook` -- exact: the posterior mean/variance composed with the feature map z(x, u), no
  parameters. Cost in the NLP O(M d) (mean) and O(M^2) (variance) per stage and per derivative.
- :func:`linearised_hook` -- real time: per stage k a first-order model in the features,

      mean_k(z) = mu_k + J_k (z - z_k),     var_k(z) = v_k exp(b_k tanh(G_k (z - z_k) / b_k)),

  z = z(x, u) the exact (nonlinear) feature map, z_k the features of the shifted plan at stage k,
  mu_k, v_k the exact mean and variance there and J_k, G_k = d log var / d z their Jacobians. The
  variance model is positive, equals v_k at z_k, has the exact first derivative there
  (d var / dz = v_k G_k) and stays within v_k e^(+-b_k), b_k = clip(log(v_max / v_k), 0.05, 1), far
  from it: never above the channel's prior variance v_max (the largest a posterior variance can be;
  an unbounded exponential let a real-time iteration's step blow the propagated Sigma up by 20x). The
  NLP sees affine terms in z only.
  The parameters of all stages are computed in one vectorised evaluation over the stacked stage features
  (:class:`LinearisedRefresh`), with the Jacobians

  - ``jacobian="analytic"`` (default): for the stationary kernels k = s phi(d2), d2 = |(z_s - u)/l|^2 of
    the posteriors, dk/dz_s = s phi'(d2) 2 (z_s - u)/l^2, so with K = k(U, Z) (M x n) and any weights
    W (M x n) the sum sum_i W_i dk_i/dz is two BLAS products; the mean uses W = a, the latent
    variance s_v (s - k^T C k) uses W = -2 s_v C K. O(M^2 N_prob + M d N) per refresh;
  - ``jacobian="fd"``: forward differences (relative step 1e-6 of each feature's scale) on the
    posteriors' own numpy ``mean``/``variance`` -- any kernel the posterior evaluates, ~d x slower;
  - ``jacobian="casadi"``: the CasADi Jacobian of the exported closed form (exact, slowest; the reference
    of the tests).

  A kernel kind without an analytic slope here falls back to ``fd``.

Shapes (N stages, d features): ``parameters`` maps the plan's states (N, 10) and inputs (N, 4) of
:mod:`lmpcc.control.mpcc` to (N, n_params), n_params = d + 3 + 3 d + 2 + 2 d + 2.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

__all__ = [
    "CHANNELS",
    "EXPORTS",
    "LearnedHook",
    "LinearisedRefresh",
    "closed_form_hook",
    "combine_hooks",
    "linearised_hook",
    "prior_variance",
]

CHANNELS = ("dfy_front", "dfy_rear", "dr")
"""Mismatch channels in the order of the hook's mean output."""
EXPORTS = ("linearised", "closed_form")
"""Implementations of the learned door a controller can be built with (``callback``: see
:func:`refuse_callback`)."""
N_VAR = 2  # variances of the two force channels
JACOBIANS = ("analytic", "fd", "casadi")
_VAR_BOUND = (0.05, 1.0)  # range of b_k in var = v exp(b_k tanh(G dz / b_k))
_VAR_FLOOR = 1e-12  # [N^2]: below it log(var) is taken at the floor


@dataclass(frozen=True)
class LearnedHook:
    """Learned mismatch mean (and optionally variance) at a stage (module docstring).

    Attributes:
        function: inputs ``(x6, u3)`` or ``(x6, u3, p)``; outputs ``mean`` (3) and, when ``n_var`` > 0,
            ``var`` (``n_var``).
        n_params: length of p_k (0 for a closed form).
        parameters: ``parameters(states (N, 10), inputs (N, 4)) -> (N, n_params)``; required when
            n_params > 0.
        n_var: number of variance outputs (0: mean only; 2: the two lateral-force channels).
        export: label of the implementation (``closed_form``, ``linearised``, ``custom``).
    """

    function: ca.Function
    n_params: int = 0
    parameters: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    n_var: int = 0
    export: str = "custom"

    def __post_init__(self) -> None:
        o = "LearnedHook"
        fn = self.function
        if not isinstance(fn, ca.Function):
            raise ValueError(f"{o}.function = {fn!r} is invalid: expected a casadi.Function")
        n = self.n_params
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"{o}.n_params = {n!r} is invalid: expected an integer >= 0")
        n_in = 3 if n > 0 else 2
        if fn.n_in() != n_in:
            raise ValueError(f"{o}.function has {fn.n_in()} inputs, expected {n_in} (x6, u3{', p' if n else ''})")
        sizes = [fn.numel_in(i) for i in range(n_in)]
        want = [6, 3] + ([n] if n else [])
        if sizes != want:
            raise ValueError(f"{o}.function input sizes {sizes} are invalid: expected {want}")
        if self.n_var not in (0, N_VAR):
            raise ValueError(f"{o}.n_var = {self.n_var!r} is invalid: allowed 0 or {N_VAR}")
        if fn.n_out() < (2 if self.n_var else 1) or fn.numel_out(0) != 3:
            raise ValueError(f"{o}.function must return the 3 means first{' and the variances second' if self.n_var else ''}")
        if self.n_var and fn.numel_out(1) != self.n_var:
            raise ValueError(f"{o}.function returns {fn.numel_out(1)} variances, expected n_var = {self.n_var}")
        if n > 0 and not callable(self.parameters):
            raise ValueError(f"{o}.parameters is invalid: a callable is required when n_params > 0")

    def evaluate(self, x6: Any, u3: Any, p: Any = None) -> tuple[Any, Any]:
        """(mean (3), var (n_var) or None) at (x6, u3[, p]); numeric or symbolic."""
        args = [x6, u3] + ([np.zeros(0) if p is None else p] if self.n_params else [])
        out = self.function(*args)
        out = out if isinstance(out, (list, tuple)) else [out]
        mean = ca.reshape(out[0], 3, 1)
        var = ca.reshape(out[1], self.n_var, 1) if self.n_var else None
        return mean, var

    def stage_parameters(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """(N, n_params) parameters at the plan's states (N, 10) and inputs (N, 4); (N, 0) for none."""
        N = int(np.asarray(X).shape[0])
        if self.n_params == 0:
            return np.zeros((N, 0))
        p = np.asarray(self.parameters(X, U), dtype=float)
        if p.shape != (N, self.n_params) or not np.all(np.isfinite(p)):
            raise ValueError(
                f"LearnedHook.parameters returned shape {p.shape} (finite: {bool(np.all(np.isfinite(p)))}), "
                f"expected ({N}, {self.n_params}) finite values"
            )
        return p


def combine_hooks(mismatch: Any = None, uncertainty: Any = None) -> LearnedHook | None:
    """One :class:`LearnedHook` from the older pair of hooks (a mean hook and a variance hook, each with
    ``function``, ``n_params`` and ``parameters``); p_k = [p_mean, p_var]."""
    if mismatch is None and uncertainty is None:
        return None
    if isinstance(mismatch, LearnedHook) and uncertainty is None:
        return mismatch
    nm = mismatch.n_params if mismatch is not None else 0
    nv = uncertainty.n_params if uncertainty is not None else 0
    x6, u3, p = ca.SX.sym("x", 6), ca.SX.sym("u", 3), ca.SX.sym("p", nm + nv)

    def call(h: Any, pp: Any) -> Any:
        out = h.function(*([x6, u3] + ([pp] if h.n_params else [])))
        return out[0] if isinstance(out, (list, tuple)) else out

    mean = ca.reshape(call(mismatch, p[:nm]), 3, 1) if mismatch is not None else ca.SX.zeros(3, 1)
    outs = [mean]
    if uncertainty is not None:
        outs.append(ca.reshape(call(uncertainty, p[nm:]), N_VAR, 1))
    inputs = [x6, u3] + ([p] if nm + nv else [])
    fn = ca.Function("learned", inputs, outs)

    def parameters(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        parts = []
        for h in (mismatch, uncertainty):
            if h is not None and h.n_params:
                parts.append(np.asarray(h.parameters(X, U), dtype=float))
        return np.hstack(parts) if parts else np.zeros((len(X), 0))

    return LearnedHook(fn, nm + nv, parameters if nm + nv else None, N_VAR if uncertainty is not None else 0)


# ----------------------------------------------------------------------------------------------------
# implementations
def closed_form_hook(function: ca.Function, variance: bool = True) -> LearnedHook:
    """The exact door: ``function`` ``(x6, u3) -> (mean (3), var (>= 2))``, e.g.
    ``MismatchModel.casadi_function`` (closed-form posteriors composed with the features); the first
    two variances (the force channels) are used when ``variance``."""
    x6, u3 = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    out = function(x6, u3)
    out = out if isinstance(out, (list, tuple)) else [out]
    outs = [ca.reshape(out[0], 3, 1)]
    if variance:
        if len(out) < 2:
            raise ValueError("closed_form_hook: the function has no variance output (pass variance=False)")
        outs.append(ca.reshape(out[1], -1, 1)[0:N_VAR])
    fn = ca.Function("learned_closed_form", [x6, u3], outs)
    return LearnedHook(fn, 0, None, N_VAR if variance else 0, export="closed_form")


def _n_params(d: int, variance: bool) -> int:
    return d + 3 + 3 * d + ((2 * N_VAR + N_VAR * d) if variance else 0)


def _linearised_symbolic(features: ca.Function, d: int, variance: bool) -> ca.Function:
    x6, u3 = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    p = ca.SX.sym("p", _n_params(d, variance))
    z = ca.reshape(features(x6, u3), d, 1)
    z0, mu0 = p[0:d], p[d : d + 3]
    J = ca.reshape(p[d + 3 : d + 3 + 3 * d], 3, d)
    dz = z - z0
    outs = [mu0 + ca.mtimes(J, dz)]
    if variance:
        o = d + 3 + 3 * d
        lv0 = p[o : o + N_VAR]
        G = ca.reshape(p[o + N_VAR : o + N_VAR + N_VAR * d], N_VAR, d)
        b = p[o + N_VAR + N_VAR * d : o + 2 * N_VAR + N_VAR * d]
        outs.append(ca.exp(lv0 + b * ca.tanh(ca.mtimes(G, dz) / b)))
    return ca.Function("learned_linearised", [x6, u3, p], outs)


class LinearisedRefresh:
    """The per-stage parameters of :func:`linearised_hook`, for all stages in one evaluation.

    Args:
        posteriors: ``{channel: Posterior}`` for a subset of :data:`CHANNELS` (missing channels: zero mean
            and zero variance); each takes the same features z (d).
        features: numpy feature map ``features(x6 (n, 6), u3 (n, 3)) -> z (n, d)``.
        variance: also linearise the two force variances.
        observed: the variance to use -- ``False``: latent sigma^2_f (default of :func:`linearised_hook`),
            ``True``: the posterior's own observation variance added (the caller converts it first).
        n_var_stages: stages whose variance is needed (the N_prob stages that propagate Sigma); later stages
            get the variance of the last of them.
        jacobian: ``"analytic"``, ``"fd"`` or ``"casadi"`` (module docstring; ``exact`` required for casadi).
        exact: CasADi ``z -> (mean (3), var (2))`` for ``jacobian="casadi"``.
        feature_scale: (d,) typical magnitude of each feature (the step is 1e-6 of it); default 1.
        variance_order: 1 (default): the variance is first order in z; 0: frozen at the expansion point
            (Sigma then depends on the plan only through A_k, B_k).
    """

    def __init__(
        self,
        posteriors: Mapping[str, Any],
        features: Callable[[np.ndarray, np.ndarray], np.ndarray],
        d: int,
        *,
        variance: bool = True,
        observed: bool = False,
        n_var_stages: int | None = None,
        jacobian: str = "analytic",
        exact: ca.Function | None = None,
        feature_scale: np.ndarray | None = None,
        variance_order: int = 1,
    ) -> None:
        unknown = [c for c in posteriors if c not in CHANNELS]
        if unknown:
            raise ValueError(f"LinearisedRefresh: channels {unknown} are invalid: allowed {', '.join(CHANNELS)}")
        if jacobian not in JACOBIANS:
            raise ValueError(f"LinearisedRefresh: jacobian = {jacobian!r} is invalid: allowed {', '.join(JACOBIANS)}")
        if jacobian == "casadi" and exact is None:
            raise ValueError("LinearisedRefresh: jacobian = 'casadi' needs the exact closed form (exact=...)")
        if variance and not all(c in posteriors for c in CHANNELS[:2]):
            raise ValueError(
                "LinearisedRefresh: variance = True needs models of both force channels "
                f"({', '.join(CHANNELS[:2])}); have {', '.join(posteriors) or 'none'}"
            )
        self.posteriors = dict(posteriors)
        self.features = features
        self.d = int(d)
        self.variance = bool(variance)
        self.observed = bool(observed)
        self.n_var_stages = n_var_stages
        if jacobian == "analytic" and not all(_analytic_ok(p) for p in self.posteriors.values()):
            jacobian = "fd"  # a kernel without an analytic slope here
        self.jacobian = jacobian
        self.exact = exact
        self.scale = np.ones(self.d) if feature_scale is None else np.maximum(np.abs(feature_scale), 1e-9)
        self.n_params = _n_params(self.d, self.variance)
        if variance_order not in (0, 1):
            raise ValueError(f"LinearisedRefresh: variance_order = {variance_order!r} is invalid: allowed 0, 1")
        self.variance_order = variance_order
        self.var_max = np.array(
            [prior_variance(self.posteriors[c], self.observed) if c in self.posteriors else 1.0 for c in CHANNELS[:N_VAR]]
        )
        """Prior (largest) variance of each force channel [N^2], the ceiling of the linearised variance."""
        self._exact_maps: dict[int, ca.Function] = {}
        self._analytic: dict[str, AnalyticTerms] = {}  # prepared per channel on first use

    def _mean_var(self, Z: np.ndarray, with_var: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Exact means (n, 3) and force variances (n, 2) at features Z (n, d)."""
        n = Z.shape[0]
        mean = np.zeros((n, 3))
        for i, c in enumerate(CHANNELS):
            post = self.posteriors.get(c)
            if post is not None:
                mean[:, i] = post.mean(Z)
        if not with_var:
            return mean, None
        var = np.zeros((n, N_VAR))
        for i, c in enumerate(CHANNELS[:N_VAR]):
            var[:, i] = self.posteriors[c].variance(Z, observed=self.observed)
        return mean, var

    def taylor(self, Z: np.ndarray, n_var: int | None = None) -> dict[str, np.ndarray]:
        """Means (n, 3), mean Jacobians (n, 3, d), variances (n, 2) and their Jacobians (n, 2, d) at
        features Z (n, d); the variance parts only for the first ``n_var`` rows (default all)."""
        Z = np.atleast_2d(np.asarray(Z, dtype=float))
        n, d = Z.shape
        if d != self.d:
            raise ValueError(f"LinearisedRefresh.taylor: Z has {d} features, the model takes {self.d}")
        nv = n if n_var is None else max(0, min(int(n_var), n))
        if self.jacobian == "casadi":
            return self._taylor_casadi(Z, nv)
        if self.jacobian == "analytic":
            return self._taylor_analytic(Z, nv)
        h = 1e-6 * self.scale
        # all points at once: Z, then Z + h_j e_j for each feature j
        pts = np.concatenate([Z] + [Z + h[j] * np.eye(d)[j] for j in range(d)], axis=0)
        mean_all, _ = self._mean_var(pts, False)
        mean = mean_all[:n]
        Jm = np.stack([(mean_all[(j + 1) * n : (j + 2) * n] - mean) / h[j] for j in range(d)], axis=-1)
        out = {"mean": mean, "mean_jac": Jm}
        if self.variance and nv > 0:
            vpts = np.concatenate([Z[:nv]] + [Z[:nv] + h[j] * np.eye(d)[j] for j in range(d)], axis=0)
            _, var_all = self._mean_var(vpts, True)
            var = var_all[:nv]
            Jv = np.stack([(var_all[(j + 1) * nv : (j + 2) * nv] - var) / h[j] for j in range(d)], axis=-1)
            out["var"], out["var_jac"] = var, Jv
        return out

    def _taylor_analytic(self, Z: np.ndarray, nv: int) -> dict[str, np.ndarray]:
        n, d = Z.shape
        out = {"mean": np.zeros((n, 3)), "mean_jac": np.zeros((n, 3, d))}
        if self.variance and nv > 0:
            out["var"], out["var_jac"] = np.zeros((nv, N_VAR)), np.zeros((nv, N_VAR, d))
        for i, c in enumerate(CHANNELS):
            post = self.posteriors.get(c)
            if post is None:
                continue
            want = self.variance and nv > 0 and i < N_VAR
            terms = self._analytic.get(c)
            if terms is None:
                terms = self._analytic[c] = AnalyticTerms(post)
            t = terms(Z, nv if want else 0, self.observed)
            out["mean"][:, i], out["mean_jac"][:, i, :] = t["mean"], t["mean_jac"]
            if want:
                out["var"][:, i], out["var_jac"][:, i, :] = t["var"], t["var_jac"]
        return out

    def _taylor_casadi(self, Z: np.ndarray, nv: int) -> dict[str, np.ndarray]:
        n, d = Z.shape
        fn = self._exact_maps.get(n)
        if fn is None:
            z = ca.SX.sym("z", d)
            m, v = self.exact(z)
            m, v = ca.reshape(m, 3, 1), ca.reshape(v, -1, 1)[0:N_VAR]
            fn = ca.Function("taylor", [z], [m, ca.jacobian(m, z), v, ca.jacobian(v, z)]).map(n)
            self._exact_maps[n] = fn
        m, Jm, v, Jv = (np.asarray(a, dtype=float) for a in fn(Z.T))
        out = {"mean": m.T, "mean_jac": Jm.reshape(3, n, d).transpose(1, 0, 2)}
        if self.variance and nv > 0:
            out["var"] = v.T[:nv]
            out["var_jac"] = Jv.reshape(N_VAR, n, d).transpose(1, 0, 2)[:nv]
        return out

    def from_features(self, Z: np.ndarray) -> np.ndarray:
        """(n, n_params) parameter rows at stage features Z (n, d)."""
        n = Z.shape[0]
        nv = n if self.n_var_stages is None else min(n, max(1, int(self.n_var_stages)))
        t = self.taylor(Z, nv if self.variance else 0)
        rows = [Z, t["mean"], t["mean_jac"].reshape(n, -1, order="F")]
        if self.variance:
            var = np.maximum(t["var"], _VAR_FLOOR)
            G = t["var_jac"] / var[:, :, None] * float(self.variance_order)
            lv, Gf = np.log(var), G.reshape(nv, -1, order="F")
            b = np.clip(np.log(self.var_max[None, :] / var), *_VAR_BOUND)
            if nv < n:  # stages past N_prob: the last propagated stage's values (unused by the NLP)
                lv = np.vstack([lv, np.repeat(lv[-1:], n - nv, axis=0)])
                Gf = np.vstack([Gf, np.zeros((n - nv, Gf.shape[1]))])
                b = np.vstack([b, np.repeat(b[-1:], n - nv, axis=0)])
            rows += [lv, Gf, b]
        return np.hstack(rows)

    def __call__(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """(N, n_params) at the plan's augmented states X (N, 10) (body state and actuator states)."""
        X = np.asarray(X, dtype=float)
        x6, u3 = X[:, 0:6], X[:, 7:10]
        Z = np.atleast_2d(np.asarray(self.features(x6, u3), dtype=float))
        return self.from_features(Z)


def _profile_slope(kind: str, d2: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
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


def prior_variance(post: Any, observed: bool) -> float:
    """The variance far from all data, s_v k(z, z) (+ the observation variance), physical units [N^2]
    (k(z, z) of a stationary kernel, evaluated at the first training input)."""
    from lmpcc.models.posterior import kernel_diag

    kzz = float(np.max(kernel_diag(post.kernel, np.asarray(post.inputs, dtype=float)[:1])))
    lat = post.variance_scale * kzz
    obs = post.observation_variance if observed and np.isfinite(post.observation_variance) else 0.0
    return float(post.output_scale**2 * (lat + obs))


_NU_KIND = {0.5: "matern12", 1.5: "matern32", 2.5: "matern52"}


def _stationary(kernel: Any) -> tuple[str, np.ndarray, float] | None:
    """(kind, lengthscale (d,), outputscale) of a ``ScaleKernel(MaternKernel | RBFKernel)`` over all inputs
    (the kernels whose slope :func:`_profile_slope` knows), else None."""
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


def _analytic_ok(post: Any) -> bool:
    """True when the posterior's kernel is one :func:`_profile_slope` knows and it reproduces the
    posterior's own kernel values (checked at a few points)."""
    try:
        from lmpcc.models.kernel_forms import D2_EPS
        from lmpcc.models.posterior import kernel_matrix

        st = _stationary(post.kernel)
        if st is None:
            return False
        kind, ls, outputscale = st
        U = np.asarray(post.inputs, dtype=float)[:5]
        zq = U[:3] + 0.3
        d2 = np.sum(((U[:, None, :] - zq[None, :, :]) / ls) ** 2, axis=-1)
        mine = outputscale * _profile_slope(kind, d2, D2_EPS)[0]
        return bool(np.allclose(mine, kernel_matrix(post.kernel, U, zq), rtol=1e-10, atol=1e-14))
    except Exception:  # noqa: BLE001 -- any unknown kernel structure: use finite differences
        return False


class AnalyticTerms:
    """Mean, variance and their feature gradients of one posterior with a stationary kernel
    (:func:`_stationary`), in closed form, with everything that does not depend on the query features
    prepared once (the refresh runs every control step).

    With u_i the M training inputs and z the standardised query, d2_i = sum_j (u_ij - z_j)^2 / l_j^2,
    k_i = s phi(d2_i), and dk_i/dz = 2 s phi'(d2_i) (z - u_i) / l^2 (divided by the input scale for the
    physical z). Mean m = mu_0 + w.z + k^T a; variance s_v (s - k^T C k) (+ the observation variance).
    """

    def __init__(self, post: Any) -> None:
        from lmpcc.models.kernel_forms import D2_EPS

        st = _stationary(post.kernel)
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
        phi, dphi = _profile_slope(self.kind, d2, self.eps)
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


def linearised_hook(
    refresh: LinearisedRefresh,
    features: ca.Function,
) -> LearnedHook:
    """The real-time door (module docstring): the symbolic first-order model over the exact CasADi feature
    map ``features`` ``(x6, u3) -> z``, with ``refresh`` computing its per-stage parameters."""
    if not isinstance(refresh, LinearisedRefresh):
        raise ValueError(f"linearised_hook: refresh = {refresh!r} is invalid: expected LinearisedRefresh")
    fn = _linearised_symbolic(features, refresh.d, refresh.variance)
    return LearnedHook(fn, refresh.n_params, refresh, N_VAR if refresh.variance else 0, export="linearised")


def refuse_callback() -> None:
    """Raise the error for the torch-callback door (:class:`lmpcc.export.TorchCallback`)."""
    raise ValueError(
        "export = 'callback' is invalid for the MPCC: the NLP is an SX graph whose exact Hessian "
        "(IPOPT, sqp/RTI) needs second derivatives the torch callback does not provide (CasADi: "
        "'Hessian generation failed'), and a Python call per stage and iteration is far from real time. "
        "Use export = 'linearised' (real time; the per-stage Taylor model refreshed from the plan) or "
        "'closed_form' (exact posterior in the NLP); a model without a closed form can be linearised "
        "through its numpy/torch predictor with LinearisedRefresh."
    )
