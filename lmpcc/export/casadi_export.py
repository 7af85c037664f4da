"""Trained models -> CasADi, for the MPC.

Three forms, all built from a frozen :class:`~lmpcc.models.posterior.Posterior` (the single source of
the prediction terms) except the callback, which wraps any predictor:

- :func:`closed_form`: the exact posterior mean and variance as a CasADi expression of the features,
  differentiable to any order and code-generable. Cost per call: O(M d) for the mean, O(M^2) for the
  variance (M training or inducing inputs).
- the linearised form (:mod:`lmpcc.export.linearised`): a first-order model around an expansion point whose
  coefficients are *parameters*: the MPC refreshes them each step at the stages of the previous plan and the
  NLP sees only affine terms (the real-time path, peers.md §11).
- :class:`TorchCallback`: a ``casadi.Callback`` around a torch predictor with a Jacobian from autograd, for
  models without a closed form. It cannot be code-generated and costs a Python call per evaluation; it
  is the fallback, not the real-time path.

Any kernel tree the frozen posterior holds (sums, products and scales of the registry's kernels with
``active_dims``, :mod:`lmpcc.models.kernel_forms`) and its Zero/Constant/Linear mean are exported by the same
formulas that the numpy posterior and the models' ``predict`` evaluate.

Feature vectors are physical (un-standardised) columns; the posterior's transforms are applied inside.
Multi-output sets (the three mismatch channels) are stacked by :func:`stack_closed_form`.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from lmpcc.models.posterior import Posterior, kernel_diag, kernel_matrix

__all__ = [
    "closed_form",
    "stack_closed_form",
    "TorchCallback",
    "smooth_floor",
]


def smooth_floor(var: ca.SX | ca.MX, eps: float = 1e-9):
    """Smooth max(var, 0): 0.5 (var + sqrt(var^2 + eps^2)); keeps the NLP differentiable (reference §6)."""
    return 0.5 * (var + ca.sqrt(var * var + eps * eps))


def _symbolic_terms(post: Posterior, z, observed: bool, floor_eps: float):
    zs = (z - post.input_shift.reshape(-1, 1)) / post.input_scale.reshape(-1, 1)
    ku = kernel_matrix(post.kernel, post.inputs, zs, ops=ca)
    mean = post.output_shift + post.output_scale * (post.prior_mean(zs, ops=ca) + ca.dot(ku, ca.DM(post.a)))
    quad = ca.dot(ku, ca.mtimes(ca.DM(post.C), ku))
    var = post.variance_scale * (kernel_diag(post.kernel, zs, ops=ca) - quad)
    var = smooth_floor(var, floor_eps)
    if observed:
        var = var + post.observation_variance
    return mean, post.output_scale**2 * var


def closed_form(
    post: Posterior,
    name: str = "gp",
    *,
    kind: str = "SX",
    observed: bool = True,
    floor_eps: float = 1e-9,
) -> ca.Function:
    """``Function name(z[d]) -> (mean, var)``: the posterior mean and (observed or latent) variance.

    Args:
        post: the frozen posterior.
        kind: ``"SX"`` (expanded scalar graph; fastest for small M) or ``"MX"``.
        observed: add the observation variance (Student-t: sigma^2 nu/(nu-2)); else latent only.
        floor_eps: width of the smooth floor that keeps the variance >= 0 without a kink.
    """
    if kind not in ("SX", "MX"):
        raise ValueError(f"kind = {kind!r} is invalid: allowed 'SX' or 'MX'")
    if observed and not np.isfinite(post.observation_variance):
        raise ValueError(
            "observed variance is infinite for this posterior (Student-t with nu <= 2); "
            "export with observed=False or train with nu > 2"
        )
    sym = ca.SX if kind == "SX" else ca.MX
    z = sym.sym("z", post.input_dim)
    mean, var = _symbolic_terms(post, z, observed, floor_eps)
    return ca.Function(name, [z], [mean, var], ["z"], ["mean", "var"])


def stack_closed_form(
    posts: Mapping[str, Posterior] | Sequence[Posterior],
    name: str = "mismatch",
    *,
    feature_maps: Sequence[Sequence[int]] | None = None,
    kind: str = "SX",
    observed: bool = True,
) -> ca.Function:
    """One function ``z[d] -> (mean[p], var[p])`` for p independent outputs (e.g. dFyF, dFyR, dr).

    ``feature_maps[i]`` selects the columns of the shared feature vector that output i uses (default:
    all ``d`` columns for every output, which requires equal input dimensions).
    """
    items = list(posts.values()) if isinstance(posts, Mapping) else list(posts)
    if not items:
        raise ValueError("stack_closed_form needs at least one posterior")
    if feature_maps is None:
        dims = {p.input_dim for p in items}
        if len(dims) != 1:
            raise ValueError(f"posteriors have different input dimensions {sorted(dims)}; give feature_maps")
        d = dims.pop()
        feature_maps = [list(range(d)) for _ in items]
    if len(feature_maps) != len(items):
        raise ValueError(f"feature_maps has {len(feature_maps)} entries for {len(items)} posteriors")
    d = 1 + max(max(m) for m in feature_maps)
    sym = ca.SX if kind == "SX" else ca.MX
    z = sym.sym("z", d)
    means, vars_ = [], []
    for post, cols in zip(items, feature_maps):
        if len(cols) != post.input_dim:
            raise ValueError(f"feature map {list(cols)} has {len(cols)} columns; posterior takes {post.input_dim}")
        m, v = _symbolic_terms(post, z[list(cols)], observed, 1e-9)
        means.append(m)
        vars_.append(v)
    return ca.Function(name, [z], [ca.vertcat(*means), ca.vertcat(*vars_)], ["z"], ["mean", "var"])


class TorchCallback(ca.Callback):
    """CasADi callback ``z[d] -> mean[p]`` around a torch function, with an autograd Jacobian.

    ``fn`` maps a float64 tensor (d,) to a tensor (p,). The Jacobian is a second callback, so IPOPT can
    use exact first derivatives (its Hessian must then be approximated: ``hessian_approximation =
    'limited-memory'``). Keep a reference to the object while the Function is used (CasADi requirement).
    """

    def __init__(self, name: str, fn: Callable, d: int, p: int, opts: dict | None = None):
        ca.Callback.__init__(self)
        self._fn, self._d, self._p = fn, int(d), int(p)
        self._jac: TorchCallback._Jacobian | None = None
        self.construct(name, opts or {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._d, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self._p, 1)

    def eval(self, arg):
        import torch

        z = torch.as_tensor(np.asarray(arg[0], dtype=float).ravel(), dtype=torch.float64)
        with torch.no_grad():
            out = self._fn(z)
        return [ca.DM(np.asarray(out.detach().cpu().numpy(), dtype=float).reshape(self._p, 1))]

    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = TorchCallback._Jacobian(name, self._fn, self._d, self._p, opts)
        return self._jac

    class _Jacobian(ca.Callback):
        def __init__(self, name, fn, d, p, opts):
            ca.Callback.__init__(self)
            self._fn, self._d, self._p = fn, d, p
            self.construct(name, opts)

        def get_n_in(self):
            return 2  # (z, nominal output)

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(self._d, 1) if i == 0 else ca.Sparsity.dense(self._p, 1)

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(self._p, self._d)

        def eval(self, arg):
            import torch

            z = torch.as_tensor(np.asarray(arg[0], dtype=float).ravel(), dtype=torch.float64)
            J = torch.autograd.functional.jacobian(self._fn, z)
            return [ca.DM(np.asarray(J.detach().cpu().numpy(), dtype=float).reshape(self._p, self._d))]
