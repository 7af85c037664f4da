"""Does a trained model fit the controller it is loaded into?

:class:`ModelCompatibilityError` (a ``ValueError`` naming the field and both values): the model's vehicle
parameters must equal the controller's (the MPC's nominal model is the one the targets were computed
against), its features must be known feature names (and equal an expected spec when one is given), its
target options must agree with how the MPC predicts (``load_transfer``: the loads from the nominal a_x;
``substeps``: one RK4 step per stage; ``input_profile``), and its estimator / state-source mode must equal
the controller's when both sides record one (skipped when either side does not).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

from lmpcc import config

__all__ = ["TARGET_FIELDS_CHECKED", "ModelCompatibilityError", "check_compatibility", "model_digest"]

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

    diff = config.first_difference(meta.get("params"), config.to_dict(vehicle), "params")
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
