"""The one door for learned terms: a hook that gives the MPC the mismatch mean and variance at a stage.

A :class:`LearnedHook` is a CasADi function of the stage's body state x6 = [X, Y, psi, v_x, v_y, r], its
actuator values u3 = [delta, F_x,F, F_x,R] and (optionally) a per-stage parameter vector p_k:

    (x6, u3[, p_k]) -> (mean [dF_yF, dF_yR, dr] in N, N, rad/s,  var [sigma^2_FyF, sigma^2_FyR] in N^2)

with ``parameters(X, U) -> (N, n_params)`` evaluated by the controller on the shifted previous plan before
every solve. Two implementations of the same door:

- :func:`closed_form_hook` -- exact: the posterior mean/variance composed with the feature map z(x, u), no
  parameters. Cost in the NLP O(M d) (mean) and O(M^2) (variance) per stage and per derivative.
- :func:`linearised_hook` -- real time: per stage k the first-order model of
  :mod:`lmpcc.export.linearised` in the features, composed with the exact (nonlinear) feature map
  z = z(x, u); its parameters are the linearisation's rows at the features of the plan's stages
  (:class:`StageFeatures`), all stages in one vectorised evaluation.

Shapes (N stages, d features): ``parameters`` maps the plan's states (N, 10) and inputs (N, 4) of
:mod:`lmpcc.control.mpcc` to (N, n_params), n_params = d + 3 + 3 d + 2 + 2 d + 2 with a variance.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lmpcc.export.linearised import Linearisation

__all__ = [
    "CHANNELS",
    "N_VAR",
    "LearnedHook",
    "StageFeatures",
    "channel_linearisation",
    "closed_form_hook",
    "linearised_hook",
    "refuse_callback",
]

CHANNELS = ("dfy_front", "dfy_rear", "dr")
"""Mismatch channels in the order of the hook's mean output."""
N_VAR = 2
"""Variances of the hook: the two lateral-force channels."""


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


# ----------------------------------------------------------------------------------------------------
# implementations
def closed_form_hook(function: ca.Function, variance: bool = True) -> LearnedHook:
    """The exact door: ``function`` ``(x6, u3) -> (mean (3), var (>= 2))``, e.g. the closed-form posteriors
    composed with the features (:func:`lmpcc.control.learned.learned_hook`); the first two variances (the
    force channels) are used when ``variance``."""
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


def channel_linearisation(posteriors: Mapping[str, Any], *, variance: bool = True, **options: Any) -> Linearisation:
    """The :class:`~lmpcc.export.linearised.Linearisation` of ``{channel: Posterior}`` (a subset of
    :data:`CHANNELS`; a missing channel has zero mean) with the two force variances when ``variance``;
    ``options`` are the linearisation's (``observed``, ``n_var_stages``, ``jacobian``, ``exact``,
    ``feature_scale``, ``variance_order``)."""
    unknown = [c for c in posteriors if c not in CHANNELS]
    if unknown:
        raise ValueError(f"channel_linearisation: channels {unknown} are invalid: allowed {', '.join(CHANNELS)}")
    if variance and not all(c in posteriors for c in CHANNELS[:N_VAR]):
        raise ValueError(
            "channel_linearisation: variance = True needs models of both force channels "
            f"({', '.join(CHANNELS[:N_VAR])}); have {', '.join(posteriors) or 'none'}"
        )
    return Linearisation([posteriors.get(c) for c in CHANNELS], n_var=N_VAR if variance else 0, **options)


@dataclass(frozen=True)
class StageFeatures:
    """``parameters(X, U)`` of the linearised door: the features z(x6, u3) of the plan's stages (the body
    state X[:, 0:6] and the actuator states X[:, 7:10]), then the linearisation's rows there."""

    linearisation: Linearisation
    features: Callable[[np.ndarray, np.ndarray], np.ndarray]
    """numpy feature map ``features(x6 (n, 6), u3 (n, 3)) -> z (n, d)``."""

    def __call__(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        x6, u3 = X[:, 0:6], X[:, 7:10]
        Z = np.atleast_2d(np.asarray(self.features(x6, u3), dtype=float))
        return self.linearisation.parameters(Z)


def linearised_hook(
    linearisation: Linearisation,
    features: ca.Function,
    numpy_features: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> LearnedHook:
    """The real-time door (module docstring): the linearisation's model over the exact CasADi feature map
    ``features`` ``(x6, u3) -> z``, its per-stage parameters from the same map in numpy."""
    if not isinstance(linearisation, Linearisation):
        raise ValueError(f"linearised_hook: linearisation = {linearisation!r} is invalid: expected Linearisation")
    if linearisation.n_mean != len(CHANNELS) or linearisation.n_var not in (0, N_VAR):
        raise ValueError(
            f"linearised_hook: the linearisation has {linearisation.n_mean} means and {linearisation.n_var} "
            f"variances, expected {len(CHANNELS)} and 0 or {N_VAR} (channel_linearisation)"
        )
    x6, u3 = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    p = ca.SX.sym("p", linearisation.n_params)
    z = ca.reshape(features(x6, u3), linearisation.d, 1)
    mean, var = linearisation.symbolic(z, p)
    fn = ca.Function("learned_linearised", [x6, u3, p], [mean] + ([var] if var is not None else []))
    return LearnedHook(fn, linearisation.n_params, StageFeatures(linearisation, numpy_features),
                       linearisation.n_var, export="linearised")


def refuse_callback() -> None:
    """Raise the error for the torch-callback door (:class:`lmpcc.export.TorchCallback`)."""
    raise ValueError(
        "export = 'callback' is invalid for the MPCC: the NLP is an SX graph whose exact Hessian "
        "(IPOPT, sqp/RTI) needs second derivatives the torch callback does not provide (CasADi: "
        "'Hessian generation failed'), and a Python call per stage and iteration is far from real time. "
        "Use export = 'linearised' (real time; the per-stage Taylor model refreshed from the plan) or "
        "'closed_form' (exact posterior in the NLP); a model without a closed form can be linearised "
        "through its numpy/torch predictor with lmpcc.export.Linearisation."
    )
