"""The L-MPCC: the MPCC with a trained mismatch model behind its learned door.

``build_lmpcc(model, vehicle, mpcc_params, options)`` takes a model directory written by ``lmpcc train``
(or a loaded ``MismatchModel``), checks that it fits the controller
(:func:`lmpcc.control.learned.compatibility.check_compatibility`), and returns an
:class:`~lmpcc.control.controller.MPCCController` whose prediction model is the nominal single-track model
plus the learned mean, with the propagated-variance cost (:mod:`lmpcc.control.learned.terms`). An
exact-GP model gives the L-MPCC+GP, the paper's STP the L-MPCC+STP; any other trained kind works the same
way. The options (export, variance conversion, weights) are :class:`LMPCCOptions`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc import config
from lmpcc.control.learned.compatibility import check_compatibility, model_digest
from lmpcc.control.learned.hook import CHANNELS, N_VAR
from lmpcc.control.learned.options import LMPCCOptions
from lmpcc.control.learned.terms import converted_posteriors, learned_hook, sigma_weights

__all__ = ["build_lmpcc"]


def _load_checked(model: Any, vehicle: Any, estimator: str | None) -> tuple[Any, str | None, Path | None]:
    """(MismatchModel, digest, directory) of a model directory or an in-memory model, checked against the
    controller's vehicle and estimator."""
    from lmpcc.learn import MismatchModel

    if isinstance(model, (str, Path)):
        model_dir = Path(model)
        meta_file = model_dir / "model.json"
        if not meta_file.is_file():
            raise FileNotFoundError(f"--model: {str(model_dir)!r} has no model.json (a directory written by lmpcc train)")
        meta = json.loads(meta_file.read_text())
        check_compatibility(meta, vehicle, estimator=estimator, source=str(model_dir))
        digest = model_digest(model_dir)
        return MismatchModel.load(model_dir), digest, model_dir
    if isinstance(model, MismatchModel):
        meta = {
            "params": config.to_dict(model.params),
            "features": model.feature_spec.to_dict(),
            "target_options": dataclasses.asdict(model.target_options),
        }
        check_compatibility(meta, vehicle, estimator=estimator, source="in-memory model")
        return model, None, None
    raise ValueError(f"build_lmpcc: model = {model!r} is invalid: expected a model directory or a MismatchModel")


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
        model: a model directory (``lmpcc train --out``) or a loaded ``MismatchModel``.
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
    from lmpcc.export import prior_variance
    from lmpcc.vehicle.single_track import SingleTrack

    options = LMPCCOptions() if options is None else options
    model, digest, model_dir = _load_checked(model, vehicle, estimator)
    params = config.replace(params, friction_circle=options.friction_circle)
    hook = learned_hook(model, options, params.n_prob)
    if hook.n_var:
        posts, observed = converted_posteriors(model, options.variance, options.nu_floor)
        var_max = np.array([prior_variance(posts[c], observed) for c in CHANNELS[:N_VAR]])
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
