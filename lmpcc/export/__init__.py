"""Export of trained models to CasADi: closed form, linearised (per-stage first-order model) and torch callback."""

from lmpcc.export.casadi_export import TorchCallback, closed_form, smooth_floor, stack_closed_form
from lmpcc.export.linearised import Linearisation, linearised, prior_variance

__all__ = [
    "Linearisation",
    "TorchCallback",
    "closed_form",
    "linearised",
    "prior_variance",
    "smooth_floor",
    "stack_closed_form",
]
