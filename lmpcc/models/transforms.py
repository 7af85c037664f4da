"""Affine standardisation of inputs and targets, stored with a model and undone at prediction.

A model works internally in standardised coordinates

    x_std = (x - input_shift) / input_scale,        y_std = (y - output_shift) / output_scale,

and reports predictions in physical units: mean = output_shift + output_scale * mean_std, variances times
output_scale^2. The shifts and scales are ``torch`` buffers, so they travel with ``state_dict()`` and
with :class:`~lmpcc.models.posterior.Posterior` (``input_shift``, ``input_scale``, ``output_shift``,
``output_scale``).

The density of physical targets is that of the standardised ones times the Jacobian of the map:
``log p(y) = log p(y_std) - n log(output_scale)``; :meth:`Standardize.log_jacobian` gives that constant
so that models report the log marginal likelihood of the data as given.
"""

from __future__ import annotations

import math

import torch

from lmpcc.models.base import Prediction

__all__ = ["Standardize", "as_transform", "check_inputs", "check_training_data"]


class Standardize(torch.nn.Module):
    """Per-column standardisation of inputs (n, d) and of a target vector (n,).

    Args:
        train_x: (n, d) inputs used to fit the input statistics (optional; see :meth:`fit`).
        train_y: (n,) targets used to fit the output statistics (optional).
        inputs: standardise inputs (otherwise shift 0, scale 1).
        outputs: standardise targets (otherwise shift 0, scale 1).
        min_scale: a column with standard deviation below this keeps scale 1 (constant inputs would
            otherwise divide by zero).

    Constructed without data, the transform is the identity until :meth:`fit` is called; models call
    ``fit`` with their training data when the transform is not yet fitted.
    """

    def __init__(
        self,
        train_x: torch.Tensor | None = None,
        train_y: torch.Tensor | None = None,
        *,
        inputs: bool = True,
        outputs: bool = True,
        min_scale: float = 1e-12,
    ) -> None:
        super().__init__()
        self.inputs = bool(inputs)
        self.outputs = bool(outputs)
        self.min_scale = float(min_scale)
        self.register_buffer("input_shift", torch.zeros(0, dtype=torch.float64))
        self.register_buffer("input_scale", torch.zeros(0, dtype=torch.float64))
        self.register_buffer("output_shift", torch.zeros((), dtype=torch.float64))
        self.register_buffer("output_scale", torch.ones((), dtype=torch.float64))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))
        if train_x is not None or train_y is not None:
            if train_x is None or train_y is None:
                raise ValueError("Standardize needs both train_x and train_y (or neither)")
            self.fit(train_x, train_y)

    # ---- fitting -----------------------------------------------------------------------
    def fit(self, train_x: torch.Tensor, train_y: torch.Tensor) -> Standardize:
        """Set the statistics from (n, d) inputs and (n,) targets (sample std with n - 1, or 1 for n = 1)."""
        x = torch.as_tensor(train_x, dtype=torch.float64)
        y = torch.as_tensor(train_y, dtype=torch.float64)
        if x.ndim != 2:
            raise ValueError(f"Standardize.fit: train_x must have shape (n, d); got {tuple(x.shape)}")
        if y.ndim != 1 or y.shape[0] != x.shape[0]:
            raise ValueError(
                f"Standardize.fit: train_y must have shape ({x.shape[0]},); got {tuple(y.shape)}"
            )
        if x.shape[0] == 0:
            raise ValueError("Standardize.fit: empty training data")
        if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
            raise ValueError("Standardize.fit: training data contain NaN or inf")
        d = x.shape[1]
        if self.inputs:
            shift = x.mean(0)
            scale = x.std(0, unbiased=True) if x.shape[0] > 1 else torch.ones(d, dtype=torch.float64)
            scale = torch.where(scale > self.min_scale, scale, torch.ones_like(scale))
        else:
            shift = torch.zeros(d, dtype=torch.float64)
            scale = torch.ones(d, dtype=torch.float64)
        if self.outputs:
            yshift = y.mean()
            yscale = y.std(unbiased=True) if y.shape[0] > 1 else torch.ones((), dtype=torch.float64)
            if not yscale > self.min_scale:
                yscale = torch.ones((), dtype=torch.float64)
        else:
            yshift = torch.zeros((), dtype=torch.float64)
            yscale = torch.ones((), dtype=torch.float64)
        self.input_shift = shift.detach().clone()
        self.input_scale = scale.detach().clone()
        self.output_shift = yshift.detach().clone()
        self.output_scale = yscale.detach().clone()
        self.fitted = torch.ones((), dtype=torch.bool)
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[override]
        # the input buffers are created empty; resize them so a saved state loads into a fresh transform
        for name in ("input_shift", "input_scale"):
            key = prefix + name
            if key in state_dict:
                setattr(self, name, torch.empty_like(state_dict[key]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted)

    def _check_x(self, x: torch.Tensor) -> None:
        if self.input_shift.numel() and x.shape[-1] != self.input_shift.numel():
            raise ValueError(
                f"inputs have {x.shape[-1]} columns; this transform was fitted on {self.input_shift.numel()}"
            )

    # ---- maps --------------------------------------------------------------------------
    def transform_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """Physical (q, d) -> standardised inputs."""
        if not self.input_shift.numel():
            return x
        self._check_x(x)
        return (x - self.input_shift) / self.input_scale

    def untransform_inputs(self, x_std: torch.Tensor) -> torch.Tensor:
        if not self.input_shift.numel():
            return x_std
        self._check_x(x_std)
        return x_std * self.input_scale + self.input_shift

    def transform_outputs(self, y: torch.Tensor) -> torch.Tensor:
        """Physical targets -> standardised targets."""
        return (y - self.output_shift) / self.output_scale

    def untransform_mean(self, mean_std: torch.Tensor) -> torch.Tensor:
        return self.output_shift + self.output_scale * mean_std

    def untransform_variance(self, var_std: torch.Tensor) -> torch.Tensor:
        return var_std * self.output_scale**2

    def untransform_prediction(
        self, mean: torch.Tensor, variance: torch.Tensor, observed_variance: torch.Tensor
    ) -> Prediction:
        """A :class:`~lmpcc.models.base.Prediction` in physical units from standardised moments."""
        return Prediction(
            mean=self.untransform_mean(mean),
            variance=self.untransform_variance(variance),
            observed_variance=self.untransform_variance(observed_variance),
        )

    def log_jacobian(self, n: int) -> float:
        """``-n log(output_scale)``: add to a standardised log density to get the physical one."""
        return -n * math.log(float(self.output_scale))

    def numpy_terms(self, d: int) -> dict:
        """Shifts and scales as numpy/float for :class:`~lmpcc.models.posterior.Posterior`."""
        import numpy as np

        if self.input_shift.numel():
            ish = self.input_shift.detach().cpu().numpy().astype(float)
            isc = self.input_scale.detach().cpu().numpy().astype(float)
        else:
            ish, isc = np.zeros(d), np.ones(d)
        return {
            "input_shift": ish,
            "input_scale": isc,
            "output_shift": float(self.output_shift),
            "output_scale": float(self.output_scale),
        }

    def extra_repr(self) -> str:
        return f"inputs={self.inputs}, outputs={self.outputs}, fitted={self.is_fitted}"


def as_transform(transform: Standardize | str | None, train_x: torch.Tensor, train_y: torch.Tensor) -> Standardize:
    """Resolve a model's ``transform`` argument to a fitted :class:`Standardize`.

    ``None`` (or ``"none"``) gives the identity; ``"standardize"`` standardises inputs and targets; an
    instance is used as is (fitted to the training data if it is not yet fitted).
    """
    if transform is None or (isinstance(transform, str) and transform.lower() == "none"):
        t = Standardize(inputs=False, outputs=False)
        t.fit(train_x, train_y)
        return t
    if isinstance(transform, str):
        if transform.lower() in ("standardize", "standardise"):
            return Standardize(train_x, train_y)
        raise ValueError(f"transform = {transform!r} is invalid: allowed None, 'none', 'standardize' or a Standardize")
    if not isinstance(transform, Standardize):
        raise ValueError(f"transform = {transform!r} is invalid: expected a lmpcc.models.transforms.Standardize")
    if not transform.is_fitted:
        transform.fit(train_x, train_y)
    return transform


def _as_float64(value, name: str) -> torch.Tensor:
    try:
        t = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name} could not be converted to a tensor: {err}") from None
    if t.dtype == torch.bool or t.is_complex():
        raise ValueError(f"{name} has dtype {t.dtype}; expected real numbers")
    return t.detach().to(torch.float64)


def _check_finite(t: torch.Tensor, name: str) -> None:
    bad = ~torch.isfinite(t)
    if bool(bad.any()):
        idx = torch.nonzero(bad)[0].tolist()
        raise ValueError(f"{name} contains {int(bad.sum())} NaN/inf value(s), the first at index {tuple(idx)}")


def check_training_data(train_x, train_y) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate and convert training data: ``train_x`` (n, d), ``train_y`` (n,), finite, n >= 1, float64.

    Raises ``ValueError`` saying what is wrong (shape mix-ups, empty data, NaN/inf, mismatched n).
    """
    x = _as_float64(train_x, "train_x")
    y = _as_float64(train_y, "train_y")
    if x.ndim != 2:
        hint = " (for one input use train_x[:, None])" if x.ndim == 1 else ""
        raise ValueError(f"train_x must have shape (n, d); got {tuple(x.shape)}{hint}")
    if y.ndim != 1:
        hint = " (use train_y.reshape(-1) for a single output)" if y.ndim == 2 and 1 in y.shape else ""
        raise ValueError(f"train_y must have shape (n,); got {tuple(y.shape)}{hint}")
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"train_x is empty: shape {tuple(x.shape)}; need at least one point and one input")
    if y.shape[0] != x.shape[0]:
        raise ValueError(f"train_x has {x.shape[0]} rows but train_y has {y.shape[0]} values")
    _check_finite(x, "train_x")
    _check_finite(y, "train_y")
    return x, y


def check_inputs(x, input_dim: int, name: str = "x") -> torch.Tensor:
    """Validate query inputs: shape (q, input_dim), finite; returns float64."""
    t = _as_float64(x, name)
    if t.ndim != 2 or t.shape[1] != input_dim:
        hint = " (for one input use x[:, None])" if t.ndim == 1 and input_dim == 1 else ""
        raise ValueError(f"{name} must have shape (q, {input_dim}); got {tuple(t.shape)}{hint}")
    _check_finite(t, name)
    return t
