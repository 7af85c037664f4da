"""Independent multi-output models: one single-output model per mismatch component.

The vehicle mismatch has three components (paper eq. 1: ``d = [dF_yF, dF_yR, dr]``); each gets its own
model with its own hyperparameters, likelihood and transform (the components differ by orders of
magnitude in N and rad/s), on the same or on different input features. Outputs are independent:

    p(d_1, ..., d_k | z) = prod_j p(d_j | z),       log p(D) = sum_j log p(d_j)

so training maximises each evidence on its own (:meth:`IndependentMultiOutput.fit`) and the wrapper's
``log_marginal_likelihood()`` is their sum. ``predict`` and ``posterior`` return dicts keyed by output
name, in the order of the names; the dict of posteriors is what
:func:`lmpcc.export.casadi_export.stack_closed_form` takes.

Example::

    models = IndependentMultiOutput.from_data(
        z, D, names=["dFyF", "dFyR", "dr"],
        factory=lambda x, y: LaplaceGP(x, y, likelihood=StudentTLikelihood(), transform="standardize"))
    records = models.fit(max_iter=100, progress=False)      # {"dFyF": FitRecord, ...}
    pred = models.predict(z_test)["dr"].mean
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from lmpcc.models.base import Prediction, ProbabilisticModel
from lmpcc.models.fit import FitRecord, fit
from lmpcc.models.posterior import Posterior

__all__ = ["DEFAULT_OUTPUT_NAMES", "IndependentMultiOutput"]

DEFAULT_OUTPUT_NAMES = ("dFyF", "dFyR", "dr")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _check_names(names: Sequence[str]) -> list[str]:
    names = list(names)
    if not names:
        raise ValueError("IndependentMultiOutput: at least one output is needed")
    for n in names:
        if not isinstance(n, str) or not _NAME.match(n):
            raise ValueError(
                f"IndependentMultiOutput: output name {n!r} is invalid: allowed identifiers (letters, digits, _)"
            )
    reserved = [n for n in names if hasattr(torch.nn.ModuleDict(), n)]
    if reserved:
        raise ValueError(f"IndependentMultiOutput: output names {reserved} are reserved (torch.nn.Module attributes)")
    if len(set(names)) != len(names):
        raise ValueError(f"IndependentMultiOutput: output names {names} are not unique")
    return names


class IndependentMultiOutput(torch.nn.Module):
    """A named collection of independent single-output :class:`ProbabilisticModel` s.

    Args:
        models: ``{name: model}`` (order kept) or a sequence of models with ``names``.
        names: output names when ``models`` is a sequence (default ``DEFAULT_OUTPUT_NAMES`` for three).

    All models must take inputs of the same dimension (they may use different transforms).
    """

    def __init__(
        self,
        models: Mapping[str, ProbabilisticModel] | Sequence[ProbabilisticModel],
        names: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        if isinstance(models, Mapping):
            if names is not None and list(names) != list(models.keys()):
                raise ValueError("IndependentMultiOutput: names disagree with the keys of the models mapping")
            names, items = list(models.keys()), list(models.values())
        else:
            items = list(models)
            if names is None:
                if len(items) != len(DEFAULT_OUTPUT_NAMES):
                    raise ValueError(
                        f"IndependentMultiOutput: {len(items)} models need explicit names "
                        f"(the default {list(DEFAULT_OUTPUT_NAMES)} is for three)"
                    )
                names = DEFAULT_OUTPUT_NAMES
            if len(list(names)) != len(items):
                raise ValueError(f"IndependentMultiOutput: {len(items)} models but {len(list(names))} names")
        names = _check_names(names)
        dims = set()
        for n, m in zip(names, items):
            if not isinstance(m, ProbabilisticModel):
                raise ValueError(
                    f"IndependentMultiOutput: output {n!r} is a {type(m).__name__}, not a ProbabilisticModel"
                )
            dims.add(int(m.input_dim))
        if len(dims) != 1:
            raise ValueError(f"IndependentMultiOutput: the models take different input dimensions {sorted(dims)}")
        self.models = torch.nn.ModuleDict(dict(zip(names, items)))
        self._names = names

    @classmethod
    def from_data(
        cls,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        names: Sequence[str] | None = None,
        factory: Callable[[torch.Tensor, torch.Tensor], ProbabilisticModel] | None = None,
        **kwargs: Any,
    ) -> IndependentMultiOutput:
        """One model per column of ``train_y`` (n, k), built by ``factory(train_x, train_y[:, j])``.

        ``factory`` is a model class or any callable (default :class:`lmpcc.models.LaplaceGP`, i.e. the
        paper's STP, with ``kwargs`` passed on).
        """
        Y = torch.as_tensor(train_y, dtype=torch.float64)
        if Y.ndim != 2:
            raise ValueError(f"IndependentMultiOutput.from_data: train_y must have shape (n, k); got {tuple(Y.shape)}")
        k = Y.shape[1]
        if names is None:
            names = DEFAULT_OUTPUT_NAMES if k == len(DEFAULT_OUTPUT_NAMES) else [f"y{j}" for j in range(k)]
        names = _check_names(names)
        if len(names) != k:
            raise ValueError(f"IndependentMultiOutput.from_data: train_y has {k} columns but {len(names)} names")
        if factory is None:
            from lmpcc.models.laplace_gp import LaplaceGP

            factory = LaplaceGP
        return cls({n: factory(train_x, Y[:, j].clone(), **kwargs) for j, n in enumerate(names)})

    # ---- access -------------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return list(self._names)

    @property
    def input_dim(self) -> int:
        return int(next(iter(self.models.values())).input_dim)

    def __getitem__(self, name: str) -> ProbabilisticModel:
        if name not in self.models:
            raise KeyError(f"no output {name!r}; outputs are {self.names}")
        return self.models[name]

    def __len__(self) -> int:
        return len(self._names)

    def items(self):
        return [(n, self.models[n]) for n in self._names]

    # ---- the ProbabilisticModel operations, per output ----------------------------------------------
    def log_marginal_likelihood(self) -> torch.Tensor:
        """Sum of the outputs' log marginal likelihoods (independent outputs)."""
        return sum((m.log_marginal_likelihood() for _, m in self.items()), torch.zeros((), dtype=torch.float64))

    def fit(
        self,
        trainer: Callable[..., FitRecord] | Mapping[str, Callable[..., FitRecord]] | None = None,
        **fit_kwargs: Any,
    ) -> dict[str, FitRecord]:
        """Train every output on its own; returns ``{name: FitRecord}``.

        ``trainer`` is :func:`lmpcc.models.fit` by default (``fit_kwargs`` passed on); give another
        callable (e.g. :func:`lmpcc.models.sparse.train_minibatch`) or a dict of them per output. A failure
        names the output.
        """
        records: dict[str, FitRecord] = {}
        for name, model in self.items():
            tr = trainer.get(name, fit) if isinstance(trainer, Mapping) else (trainer or fit)
            try:
                records[name] = tr(model, **fit_kwargs)
            except (RuntimeError, ValueError) as err:
                kind = ValueError if isinstance(err, ValueError) else RuntimeError
                raise kind(f"IndependentMultiOutput.fit: output {name!r}: {err}") from err
        return records

    def predict(self, x: torch.Tensor) -> dict[str, Prediction]:
        """``{name: Prediction}`` at physical inputs ``x`` (q, d)."""
        return {name: m.predict(x) for name, m in self.items()}

    def predict_stacked(self, x: torch.Tensor) -> Prediction:
        """Predictions as one :class:`Prediction` with (q, k) tensors (columns in name order)."""
        preds = self.predict(x)
        return Prediction(
            mean=torch.stack([p.mean for p in preds.values()], -1),
            variance=torch.stack([p.variance for p in preds.values()], -1),
            observed_variance=torch.stack([p.observed_variance for p in preds.values()], -1),
        )

    def posterior(self) -> dict[str, Posterior]:
        """``{name: Posterior}`` (the output name is added to each posterior's ``meta``)."""
        out = {}
        for name, m in self.items():
            p = m.posterior()
            meta = dict(p.meta)
            meta["output"] = name
            out[name] = Posterior(**{**{k: getattr(p, k) for k in p.__dataclass_fields__}, "meta": meta})
        return out

    def extra_repr(self) -> str:
        return f"outputs={self.names}"


