"""The learned door of the MPCC: one hook type, its two implementations, and the L-MPCC built from a model.

- :class:`LearnedHook` -- what the formulation takes: ``(x6, u3[, p_k]) -> (mean, var)`` and
  ``parameters(X, U)``; :func:`closed_form_hook` (exact) and :func:`linearised_hook` (real time, the
  linearisation of :mod:`lmpcc.export.linearised`) are its implementations (:mod:`.hook`);
- :func:`learned_hook` -- a trained mismatch model as MPC terms (:mod:`.terms`), with
  :func:`converted_posteriors` and :func:`sigma_weights`;
- :func:`build_lmpcc` and :class:`LMPCCOptions` -- the L-MPCC controller (:mod:`.build`, :mod:`.options`),
  after :func:`check_compatibility` (:mod:`.compatibility`).
"""

from lmpcc.control.learned.build import build_lmpcc
from lmpcc.control.learned.compatibility import (
    ModelCompatibilityError,
    check_compatibility,
    model_digest,
)
from lmpcc.control.learned.hook import (
    CHANNELS,
    LearnedHook,
    StageFeatures,
    channel_linearisation,
    closed_form_hook,
    linearised_hook,
    refuse_callback,
)
from lmpcc.control.learned.options import EXPORT_CHOICES, MEAN_MODES, VARIANCE_MODES, LMPCCOptions
from lmpcc.control.learned.terms import converted_posteriors, exact_terms, learned_hook, sigma_weights, zero_mean

__all__ = [
    "CHANNELS",
    "EXPORT_CHOICES",
    "MEAN_MODES",
    "VARIANCE_MODES",
    "LMPCCOptions",
    "LearnedHook",
    "ModelCompatibilityError",
    "StageFeatures",
    "build_lmpcc",
    "channel_linearisation",
    "check_compatibility",
    "closed_form_hook",
    "converted_posteriors",
    "exact_terms",
    "learned_hook",
    "linearised_hook",
    "model_digest",
    "refuse_callback",
    "sigma_weights",
    "zero_mean",
]
