"""Export of trained models to CasADi: closed form, linearised (per-stage Taylor) and torch callback."""

from lmpcc.export.casadi_export import (
    LinearisedModel,
    TorchCallback,
    closed_form,
    linearised,
    smooth_floor,
    stack_closed_form,
)

__all__ = ["closed_form", "stack_closed_form", "linearised", "LinearisedModel", "TorchCallback", "smooth_floor"]
