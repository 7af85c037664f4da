"""The L-MPCC: the MPCC with a trained :class:`~lmpcc.learn.mismatch_model.MismatchModel` behind its learned door.

``build_lmpcc(model_dir, vehicle, mpcc_params, options)`` loads a model directory written by
``lmpcc train``, checks that it fits the controller (:func:`check_compatibility`), and returns an
:class:`~lmpcc.control.controller.MPCCController` whose prediction model is the nominal single-track model
plus the learned mean, with the propagated-variance cost. An exact-GP model gives the L-MPCC+GP, the
paper's STP the L-MPCC+STP; any other trained kind works the same way.

Exports (``LMPCCOptions.export``, :mod:`lmpcc.control.learned`):

- ``linearised`` (default, real time): per stage a first-order model in the features around the shifted
  plan, its parameters refreshed each step for all stages in one vectorised evaluation;
- ``closed_form``: the exact posterior mean and variance inside the NLP (slow at M = 300);
- ``callback``: refused with an error naming the alternatives (:func:`lmpcc.control.learned.refuse_callback`).

Variance Sigma_d fed to the propagation (``LMPCCOptions.variance``), the conversion of the learned
predictive distribution to a Gaussian variance:

- ``latent`` (default): sigma^2_f*(z), the posterior variance of the mismatch function itself. It is
  finite for every likelihood (the Student-t nu may run to its bound 2, where sigma^2 nu/(nu-2) explodes),
  it is what varies with z (large away from the training data: the cost can push the plan away from
  regions the model does not know), and it is the uncertainty of the *plant's* forces -- the observation
  term is the sensors' noise and outliers, which do not act on the vehicle;
- ``capped``: sigma^2_f* + sigma^2 nu_c/(nu_c - 2) with nu_c = max(nu, ``nu_floor``) (default 4, so the
  noise term is at most 2 sigma^2): the paper's "variance and degrees of freedom transformed into a
  Gaussian variance", kept finite;
- ``observed``: sigma^2_f* + the posterior's observation variance as trained (refused when infinite);
- ``none``: no variance cost (mean only).

Measured (``benchmarks/lmpcc.py``, DLC-CA at 55 km/h on the high-fidelity plant, tiny models trained on three
baseline runs with ``--n-dict 100``, a shared 2-core machine; controller call incl. parameters, median/p95/max):
baseline RTI 14.9/35.2/74.9 ms (solve 11.4 ms median); L-MPCC+STP linearised RTI 30.9/65.4/140.9 ms (solve
20.8 ms, learned + Sigma parameters 2.9 ms median; passed, no fallback; max variance cost 0.08 q_obs, at
most 0.007 of the obstacle cost while prioritised). With this tiny exact GP the L-MPCC+GP left the course
on the fast path (4 fallbacks) and passed with IPOPT. Closed form: 5-10x slower on RTI, 11.7 s per IPOPT
solve (M = 100).

Compatibility (:class:`ModelCompatibilityError`, a ``ValueError`` naming the field and both values): the
model's vehicle parameters must equal the controller's (the MPC's nominal model is the one the targets
were computed against), its features must be known feature names (and equal an expected spec when one
is given), its target options must agree with how the MPC predicts (``load_transfer``: the loads from the
nominal a_x; ``substeps``: one RK4 step per stage; ``input_profile``), and its estimator / state-source mode
must equal the controller's when both sides record one (skipped when either side does not).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc import config

__all__ = [
    "EXPORT_CHOICES",
    "VARIANCE_MODES",
    "LMPCCOptions",
    "ModelCompatibilityError",
    "build_lmpcc",
    "check_compatibility",
    "converted_posteriors",
    "learned_hook",
    "model_digest",
    "sigma_weights",
]

EXPORT_CHOICES = ("linearised", "closed_form", "callback")
VARIANCE_MODES = ("latent", "capped", "observed", "none")
TARGET_FIELDS_CHECKED = ("load_transfer", "substeps", "input_profile")
"""Target options that define what the learned mismatch means to the MPC's prediction."""


class ModelCompatibilityError(ValueError):
    """A trained model does not fit the controller it is loaded into.

    Attributes:
        field: the differing field (dotted path, e.g. ``params.tyre.mu``).
        model_value, controller_value: the two values.
    """

    def __init__(self, field: str, model_value: Any, controller_value: Any, source: str = "") -> None:
        where = f" ({source})" if source else ""
        super().__init__(
            f"model{where} is incompatible with the controller: {field} = {model_value!r} in the model, "
            f"{controller_value!r} in the controller"
        )
        self.field = field
        self.model_value = model_value
        self.controller_value = controller_value


@dataclass(frozen=True)
class LMPCCOptions:
    """How the learned model enters the MPCC.

    Attributes:
        export: ``linearised`` | ``closed_form`` (``callback`` is refused) -- see the module docstring.
        variance: Gaussian conversion of the learned variance: ``latent`` | ``capped`` | ``observed`` | ``none``.
        nu_floor: nu_c = max(nu, nu_floor) of the ``capped`` conversion (> 2) [-].
        jacobian: the linearised export's Jacobians: ``analytic`` (vectorised kernel slopes, default), ``fd``
            (vectorised forward differences) or ``casadi`` (:mod:`lmpcc.control.learned`).
        friction_circle: add the soft friction circle with the learned lateral forces (vehicle-mpcc.md §2).
        variance_order: the linearised variance is first order in z (1) or frozen at the plan (0).
        sigma_budget: sets q_sigma_vy and q_sigma_r (unless ``q_sigma`` is given) so that the variance cost
            of a plan through the model's most uncertain region -- both force variances at their prior
            (largest) value over all N_prob stages, propagated with A = I and the B of vehicle-mpcc.md §8 --
            is ``sigma_budget`` x q_obs, half from each term: the variance cost then stays below the
            obstacle cost at the inflated obstacle boundary (q_obs e_Obs^2 = q_obs) [-].
        q_sigma: explicit (q_sigma_vy [s^2/m^2], q_sigma_r [s^2/rad^2]) instead of the budget rule.
    """

    export: str = "linearised"
    variance: str = "latent"
    nu_floor: float = 4.0
    jacobian: str = "analytic"
    friction_circle: bool = True
    variance_order: int = 1
    sigma_budget: float = 0.2
    q_sigma: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        o = type(self).__name__
        for name, allowed in (("export", EXPORT_CHOICES), ("variance", VARIANCE_MODES), ("jacobian", ("analytic", "fd", "casadi"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{o}.{name} = {getattr(self, name)!r} is invalid: allowed {', '.join(allowed)}")
        config.check_range(o, "nu_floor", self.nu_floor, 2.0, 1e3)
        if self.variance_order not in (0, 1):
            raise ValueError(f"{o}.variance_order = {self.variance_order!r} is invalid: allowed 0, 1")
        config.check_range(o, "sigma_budget", self.sigma_budget, 0.0, 1e3, low_open=False)
        if self.q_sigma is not None:
            q = tuple(float(v) for v in self.q_sigma)
            if len(q) != 2 or min(q) < 0 or not all(math.isfinite(v) for v in q):
                raise ValueError(f"{o}.q_sigma = {self.q_sigma!r} is invalid: expected two finite weights >= 0")
            object.__setattr__(self, "q_sigma", q)
        if not isinstance(self.friction_circle, bool):
            raise ValueError(f"{o}.friction_circle = {self.friction_circle!r} is invalid: expected true or false")


# ----------------------------------------------------------------------------------------------------
def model_digest(model_dir: str | Path) -> str:
    """``sha256:<hex>`` over the bytes of the directory's ``model.json`` and ``model.pt``."""
    d = Path(model_dir)
    h = hashlib.sha256()
    for name in ("model.json", "model.pt"):
        f = d / name
        if not f.is_file():
            raise FileNotFoundError(f"model directory {str(d)!r} has no {name} (not written by lmpcc train)")
        h.update(name.encode())
        h.update(f.read_bytes())
    return "sha256:" + h.hexdigest()


def _first_difference(a: Any, b: Any, path: str) -> tuple[str, Any, Any] | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return (f"{path}.{k}", a.get(k, "<absent>"), b.get(k, "<absent>"))
            diff = _first_difference(a[k], b[k], f"{path}.{k}")
            if diff is not None:
                return diff
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return (path, a, b)
        for i, (x, y) in enumerate(zip(a, b)):
            diff = _first_difference(x, y, f"{path}[{i}]")
            if diff is not None:
                return diff
        return None
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if not math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0):
            return (path, a, b)
        return None
    return None if a == b else (path, a, b)


def check_compatibility(
    meta: dict[str, Any],
    vehicle: Any,
    *,
    features: Any = None,
    target_options: Any = None,
    estimator: str | None = None,
    source: str = "",
) -> None:
    """Raise :class:`ModelCompatibilityError` unless the model metadata ``meta`` (``model.json``) fits a
    controller with vehicle parameters ``vehicle``, optionally an expected
    :class:`~lmpcc.data.features.FeatureSpec` ``features``, the controller's
    :class:`~lmpcc.data.targets.TargetOptions` (default: the MPC's own, ``TargetOptions()``) and estimator
    mode (module docstring for what is compared)."""
    from lmpcc.data.features import FeatureSpec
    from lmpcc.data.targets import TargetOptions

    diff = _first_difference(meta.get("params"), config.to_dict(vehicle), "params")
    if diff is not None:
        raise ModelCompatibilityError(*diff, source=source)
    try:
        fspec = FeatureSpec.from_dict(meta.get("features"))
    except ValueError as exc:
        raise ModelCompatibilityError("features", meta.get("features"), "known feature names", source) from exc
    if features is not None and tuple(fspec.names) != tuple(features.names):
        raise ModelCompatibilityError("features.names", list(fspec.names), list(features.names), source)
    want = dataclasses.asdict(TargetOptions() if target_options is None else target_options)
    have = meta.get("target_options") or {}
    for name in TARGET_FIELDS_CHECKED:
        if have.get(name, "<absent>") != want[name]:
            raise ModelCompatibilityError(f"target_options.{name}", have.get(name, "<absent>"), want[name], source)
    model_est = meta.get("estimator", meta.get("state_source"))
    if isinstance(model_est, dict):
        model_est = model_est.get("mode")
    if model_est is not None and estimator is not None and model_est != estimator:
        raise ModelCompatibilityError("estimator", model_est, estimator, source)


# ----------------------------------------------------------------------------------------------------
def converted_posteriors(model: Any, mode: str, nu_floor: float = 4.0) -> tuple[dict[str, Any], bool]:
    """(``{channel: Posterior}``, observed) with the observation variance converted for ``mode``
    (module docstring); ``observed`` says whether the posteriors' observation variance is to be added."""
    posts = model.posteriors()
    if mode in ("latent", "none"):
        return posts, False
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


def learned_hook(model: Any, options: LMPCCOptions, n_prob: int) -> Any:
    """The :class:`~lmpcc.control.learned.LearnedHook` of a :class:`MismatchModel` for ``options``."""
    import casadi as ca

    from lmpcc.control.learned import (
        CHANNELS,
        LinearisedRefresh,
        closed_form_hook,
        linearised_hook,
        refuse_callback,
    )
    from lmpcc.data.features import feature_function, features
    from lmpcc.export import stack_closed_form

    if options.export == "callback":
        refuse_callback()
    variance = options.variance != "none"
    posts, observed = converted_posteriors(model, options.variance, options.nu_floor)
    if variance and not all(c in posts for c in CHANNELS[:2]):
        raise ValueError(
            f"variance = {options.variance!r} needs models of {CHANNELS[0]} and {CHANNELS[1]}; the model has "
            f"{', '.join(posts)} (train those channels or use variance = 'none')"
        )
    d = model.feature_spec.dim
    names = list(posts)
    stacked = stack_closed_form(posts, observed=observed)
    z = ca.SX.sym("z", d)
    mean_p, var_p = stacked(z)
    mean = ca.vertcat(*[mean_p[names.index(c)] if c in names else 0 for c in CHANNELS])
    var = ca.vertcat(*[var_p[names.index(c)] if c in names else 0 for c in CHANNELS[:2]])
    exact_z = ca.Function("learned_exact", [z], [mean, var], ["z"], ["mean", "var"])
    feat = feature_function(model.params, model.feature_spec)
    if options.export == "closed_form":
        x6, u3 = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
        m, v = exact_z(feat(x6, u3))
        return closed_form_hook(ca.Function("learned", [x6, u3], [m, v]), variance=variance)
    params, spec = model.params, model.feature_spec
    first = next(iter(posts.values()))
    refresh = LinearisedRefresh(
        posts,
        lambda x6, u3: features(x6, u3, params, spec),
        d,
        variance=variance,
        observed=observed,
        n_var_stages=n_prob,
        jacobian=options.jacobian,
        exact=exact_z,
        feature_scale=np.asarray(first.input_scale, dtype=float),
        variance_order=options.variance_order,
    )
    return linearised_hook(refresh, feat)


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


def build_lmpcc(
    model: Any,
    vehicle: Any,
    params: Any,
    options: LMPCCOptions | None = None,
    *,
    estimator: str | None = None,
    name: str | None = None,
) -> Any:
    """The L-MPCC controller (module docstring).

    Args:
        model: a model directory (``lmpcc train --out``) or a loaded :class:`MismatchModel`.
        vehicle: the controller's nominal :class:`~lmpcc.vehicle.params.VehicleParams` (the plant's).
        params: :class:`~lmpcc.control.params.MPCCParams` (``friction_circle`` is set from ``options``).
        options: :class:`LMPCCOptions`.
        estimator: the closed loop's estimator mode, checked against the model's when both are known.
        name: controller label (default ``lmpcc-<kind>``).

    Returns:
        an :class:`MPCCController` with ``model_digest``, ``model_dir``, ``model_kind`` and
        ``lmpcc_options`` attributes (the digest is None for an in-memory model).
    """
    from lmpcc.control.controller import MPCCController
    from lmpcc.learn.mismatch_model import MismatchModel
    from lmpcc.vehicle.single_track import SingleTrack

    options = LMPCCOptions() if options is None else options
    digest = model_dir = None
    if isinstance(model, (str, Path)):
        import json

        model_dir = Path(model)
        meta_file = model_dir / "model.json"
        if not meta_file.is_file():
            raise FileNotFoundError(f"--model: {str(model_dir)!r} has no model.json (a directory written by lmpcc train)")
        meta = json.loads(meta_file.read_text())
        check_compatibility(meta, vehicle, estimator=estimator, source=str(model_dir))
        digest = model_digest(model_dir)
        model = MismatchModel.load(model_dir)
    elif isinstance(model, MismatchModel):
        meta = {
            "params": config.to_dict(model.params),
            "features": model.feature_spec.to_dict(),
            "target_options": dataclasses.asdict(model.target_options),
        }
        check_compatibility(meta, vehicle, estimator=estimator, source="in-memory model")
    else:
        raise ValueError(f"build_lmpcc: model = {model!r} is invalid: expected a model directory or a MismatchModel")
    params = config.replace(params, friction_circle=options.friction_circle)
    hook = learned_hook(model, options, params.n_prob)
    if hook.n_var:
        from lmpcc.control.learned import CHANNELS, prior_variance

        posts, observed = converted_posteriors(model, options.variance, options.nu_floor)
        var_max = np.array([prior_variance(posts[c], observed) for c in CHANNELS[:2]])
        q_vy, q_r = options.q_sigma or sigma_weights(var_max, vehicle, params, options.sigma_budget)
        params = config.replace(params, weights=config.replace(params.weights, q_sigma_vy=q_vy, q_sigma_r=q_r))
    ctrl = MPCCController(
        SingleTrack(vehicle, tyre="smooth"), params, learned=hook, name=name or f"lmpcc-{model.spec.model}"
    )
    ctrl.model_digest = digest
    ctrl.model_dir = None if model_dir is None else str(model_dir)
    ctrl.model_kind = model.spec.model
    ctrl.lmpcc_options = options
    return ctrl
