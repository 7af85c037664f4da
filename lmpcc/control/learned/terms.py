"""The one place where a trained mismatch model becomes MPC terms: posteriors, hook and variance weights.

:func:`learned_hook` turns a :class:`~lmpcc.learn.MismatchModel` into the
:class:`~lmpcc.control.learned.hook.LearnedHook` of the chosen export (:mod:`lmpcc.control.learned.options`):
the model's frozen posteriors with their observation variance converted to the Gaussian variance the
propagation takes (:func:`converted_posteriors`), stacked in the channel order of the hook
(:func:`exact_terms`) and composed with the model's own feature map. :func:`sigma_weights` sets the
variance cost's weights from the posteriors' prior variances.

With ``LMPCCOptions(mean="zero")`` the posteriors' means are set to zero (:func:`zero_mean`) before either
export is built: the nominal model is then left as it is and only the variance cost is learned.

The mean alone in the exact form is ``learned_hook(model, LMPCCOptions(export="closed_form",
variance="none"))``; ``variance="observed"`` adds the observed force variances.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any

import casadi as ca
import numpy as np

from lmpcc.control.learned.hook import (
    CHANNELS,
    N_VAR,
    LearnedHook,
    channel_linearisation,
    closed_form_hook,
    linearised_hook,
    refuse_callback,
)
from lmpcc.control.learned.options import LMPCCOptions

__all__ = ["UncalibratedModelWarning", "calibrated_posteriors", "converted_posteriors", "exact_terms", "learned_hook", "sigma_weights", "zero_mean"]


def converted_posteriors(model: Any, mode: str, nu_floor: float = 4.0) -> tuple[dict[str, Any], bool]:
    """(``{channel: Posterior}``, observed) with the observation variance converted for ``mode``
    (:mod:`lmpcc.control.learned.options`); ``observed`` says whether the posteriors' observation variance
    is to be added."""
    posts = model.posteriors()
    if mode in ("latent", "none"):
        return posts, False
    if mode == "calibrated":
        return calibrated_posteriors(model, posts)
    if mode == "observed":
        bad = [c for c, p in posts.items() if not math.isfinite(p.observation_variance)]
        if bad:
            raise ValueError(
                f"variance = 'observed' is invalid for this model: channels {bad} have an infinite observation "
                "variance (Student-t nu <= 2); use 'latent' or 'capped'"
            )
        return posts, True
    out = {}
    for c, p in posts.items():
        nu = p.meta.get("deg_free")
        noise = p.meta.get("noise")
        if nu is not None and noise is not None:
            nu_c = max(float(nu), float(nu_floor))
            obs = float(noise) * nu_c / (nu_c - 2.0)
        elif math.isfinite(p.observation_variance):
            obs = p.observation_variance  # Gaussian likelihood: sigma_n^2
        else:
            raise ValueError(f"variance = 'capped': channel {c!r} records neither nu and sigma^2 nor a finite noise")
        out[c] = dataclasses.replace(p, observation_variance=obs)
    return out, True


def calibrated_posteriors(model: Any, posts: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """The posteriors with their observation variance replaced by the calibration's sigma^2_p
    (:mod:`lmpcc.learn.calibration`): sigma^2_f* + sigma^2_p is then what the propagation takes. A model
    without calibration (a folder written before it existed) keeps the latent variance, with one
    :class:`UncalibratedModelWarning` that says so."""
    missing = [c for c in posts if model.process_variance(c) is None]
    if missing:
        warnings.warn(
            f"variance = 'calibrated': the model has no calibration for {', '.join(missing)} (its folder was "
            "written before lmpcc calibrated variances); the MPC uses the latent variance. Retrain it, or pass "
            "variance='latent' to say so", UncalibratedModelWarning, stacklevel=3)
        return posts, False
    return {c: dataclasses.replace(p, observation_variance=model.process_variance(c)) for c, p in posts.items()}, True


class UncalibratedModelWarning(UserWarning):
    """A model without a calibrated variance was given to ``variance="calibrated"``."""


def zero_mean(posts: dict[str, Any]) -> dict[str, Any]:
    """The posteriors with a mean of zero everywhere and their variance unchanged: the mean is
    shift + scale (m(z) + k(z)^T a), so a = 0, m = 0 (no constant, no linear weights) and shift = 0 zero it,
    while the variance depends on the kernel, C, the scales and the observation term only."""
    return {c: dataclasses.replace(p, a=np.zeros_like(p.a), mean_constant=0.0, mean_weights=None, output_shift=0.0)
            for c, p in posts.items()}


def exact_terms(posts: dict[str, Any], observed: bool, d: int) -> ca.Function:
    """``learned_exact(z[d]) -> (mean (3), var (2))``: the stacked closed-form posteriors in the order of
    :data:`CHANNELS` (a channel without a posterior: 0)."""
    from lmpcc.export import stack_closed_form

    names = list(posts)
    stacked = stack_closed_form(posts, observed=observed)
    z = ca.SX.sym("z", d)
    mean_p, var_p = stacked(z)
    mean = ca.vertcat(*[mean_p[names.index(c)] if c in names else 0 for c in CHANNELS])
    var = ca.vertcat(*[var_p[names.index(c)] if c in names else 0 for c in CHANNELS[:N_VAR]])
    return ca.Function("learned_exact", [z], [mean, var], ["z"], ["mean", "var"])


def learned_hook(model: Any, options: LMPCCOptions | None = None, n_prob: int | None = None) -> LearnedHook:
    """The :class:`LearnedHook` of a trained ``MismatchModel`` for ``options`` (default
    :class:`LMPCCOptions`); ``n_prob``: the stages whose variance the linearised export refreshes (the
    MPC's N_prob; None: all)."""
    from lmpcc.data.features import feature_function, features

    options = LMPCCOptions() if options is None else options
    if options.export == "callback":
        refuse_callback()
    variance = options.variance != "none"
    posts, observed = converted_posteriors(model, options.variance, options.nu_floor)
    if options.mean == "zero":
        posts = zero_mean(posts)
    if variance and not all(c in posts for c in CHANNELS[:N_VAR]):
        raise ValueError(
            f"variance = {options.variance!r} needs models of {CHANNELS[0]} and {CHANNELS[1]}; the model has "
            f"{', '.join(posts)} (train those channels or use variance = 'none')"
        )
    exact_z = exact_terms(posts, observed, model.feature_spec.dim)
    feat = feature_function(model.params, model.feature_spec)
    if options.export == "closed_form":
        x6, u3 = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
        m, v = exact_z(feat(x6, u3))
        return closed_form_hook(ca.Function("learned", [x6, u3], [m, v]), variance=variance)
    params, spec = model.params, model.feature_spec
    first = next(iter(posts.values()))
    lin = channel_linearisation(
        posts,
        variance=variance,
        observed=observed,
        n_var_stages=n_prob,
        jacobian=options.jacobian,
        exact=exact_z,
        feature_scale=np.asarray(first.input_scale, dtype=float),
        variance_order=options.variance_order,
    )
    return linearised_hook(lin, feat, lambda x6, u3: features(x6, u3, params, spec))


def sigma_weights(var_max: np.ndarray, vehicle: Any, params: Any, budget: float) -> tuple[float, float]:
    """(q_sigma_vy, q_sigma_r) of the budget rule (:class:`LMPCCOptions`).

    With A = I and B = T_s [[1/m, 1/m], [l_f/I_zz, -l_r/I_zz]] (delta = 0), Sigma_j = j B diag(v) B^T, so
    sum_{j=1..N_prob} Sigma_j[0,0] = n (T_s/m)^2 (v_F + v_R) and Sigma_j[1,1] = n T_s^2 (l_f^2 v_F + l_r^2 v_R) / I_zz^2
    with n = N_prob (N_prob + 1) / 2; each weight makes its sum worth budget q_obs / 2.
    """
    n = params.n_prob * (params.n_prob + 1) / 2.0
    ts, m, izz = params.ts, vehicle.mass, vehicle.yaw_inertia
    vf, vr = float(var_max[0]), float(var_max[1])
    s_vy = n * (ts / m) ** 2 * (vf + vr)
    s_r = n * ts**2 * (vehicle.l_f**2 * vf + vehicle.l_r**2 * vr) / izz**2
    target = 0.5 * budget * params.weights.q_obs
    return float(target / max(s_vy, 1e-30)), float(target / max(s_r, 1e-30))
