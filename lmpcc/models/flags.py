"""Warnings about where a fit ended: hyperparameters at a bound, the noise at its floor, nu -> Gaussian.

A fit that ends on a constraint did not find an interior optimum: the bound, not the data, chose the
value. :func:`hyperparameter_flags` names each such case so that ``lmpcc train`` and ``lmpcc
evaluate-models`` can mark it in their tables and in ``summary.json``:

=========================  =================================================================================
flag                        condition (values in the model's standardised space)
=========================  =================================================================================
``deg_free_at_bound``       Student-t nu within ``BOUND_RTOL`` (relative) of its lower bound: every large
                            residual is an outlier, the heavy tails at their heaviest
``deg_free_gaussian``       nu >= :data:`NU_GAUSSIAN`: the Student-t is Gaussian in effect
``noise_at_floor``          the noise (variance or squared scale) within a factor ``1 + FLOOR_RTOL`` of its
                            constraint's lower bound
``<name>_at_bound``         any other constrained hyperparameter within ``BOUND_RTOL`` of a finite bound
``lengthscale_flat:<i>``    the lengthscale of input ``i`` (a feature name where known) >= :data:`FLAT_LENGTHSCALE`:
                            the kernel is flat along that input (it is irrelevant to the fit)
=========================  =================================================================================
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = ["BOUND_RTOL", "FLAT_LENGTHSCALE", "FLOOR_RTOL", "NU_GAUSSIAN", "hyperparameter_flags"]

NU_GAUSSIAN = 1e3
"""A Student-t nu at or above this is flagged ``deg_free_gaussian`` (reported as "≈ GP")."""
BOUND_RTOL = 0.02
"""Relative distance to a bound below which a hyperparameter counts as at the bound."""
FLOOR_RTOL = 1.0
"""The noise counts as at its floor below (1 + FLOOR_RTOL) x the floor."""
FLAT_LENGTHSCALE = 100.0
"""A lengthscale (standardised inputs: unit spread) at or above this makes the kernel flat along its input."""


def _near(v: float, bound: float, rtol: float) -> bool:
    return math.isfinite(bound) and abs(v - bound) <= rtol * max(1.0, abs(bound))


def hyperparameter_flags(model: torch.nn.Module, feature_names: Sequence[str] | None = None) -> list[str]:
    """The flags (module docstring) of ``model``'s trainable hyperparameters, sorted and unique."""
    flags: set[str] = set()
    for module in model.modules():
        for raw_name, p in module._parameters.items():
            if p is None or not p.requires_grad or not raw_name.startswith("raw_"):
                continue
            name = raw_name[4:]
            constraint = getattr(module, raw_name + "_constraint", None)
            if constraint is not None:
                value = constraint.transform(p.detach()).reshape(-1)
                lo = float(constraint.lower_bound.max())
                hi = float(constraint.upper_bound.min())
            elif name == "nu" and hasattr(module, "nu"):  # the Student-t process: nu = 2 + softplus(raw)
                value, lo, hi = torch.as_tensor(module.nu).detach().reshape(-1), 2.0, math.inf
            else:
                continue
            for i, v in enumerate(float(x) for x in value):
                if name in ("deg_free", "nu"):
                    if v >= NU_GAUSSIAN:
                        flags.add("deg_free_gaussian")
                    elif _near(v, lo, BOUND_RTOL):
                        flags.add("deg_free_at_bound")
                elif name == "noise":
                    if math.isfinite(lo) and lo > 0 and v <= (1.0 + FLOOR_RTOL) * lo:
                        flags.add("noise_at_floor")
                elif name == "lengthscale":
                    if v >= FLAT_LENGTHSCALE:
                        dims = getattr(module, "active_dims", None)
                        j = int(dims[i]) if dims is not None and i < len(dims) else i
                        label = feature_names[j] if feature_names is not None and j < len(feature_names) else str(j)
                        flags.add(f"lengthscale_flat:{label}")
                    elif _near(v, hi, BOUND_RTOL) or (lo > 0 and _near(v, lo, BOUND_RTOL)):
                        flags.add("lengthscale_at_bound")
                elif _near(v, lo, BOUND_RTOL) and lo != 0.0 or _near(v, hi, BOUND_RTOL):
                    flags.add(f"{name}_at_bound")
    return sorted(flags)
