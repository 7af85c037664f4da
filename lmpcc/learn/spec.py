"""What to train: :class:`TrainSpec`, the model kinds, likelihood families and starts it chooses from.

Models (:attr:`TrainSpec.model`, ``lmpcc train --model``):

- ``stp``: the paper's STP -- GP prior, Student-t likelihood, Laplace (:class:`lmpcc.models.LaplaceGP` +
  :class:`~lmpcc.models.StudentTLikelihood`, nu initialised at 4, sigma at 0.1 std(target)); dictionary.
  :attr:`TrainSpec.likelihood` swaps the likelihood of this Laplace model (:data:`LIKELIHOODS`: ``gaussian``,
  ``student-t`` (default), ``logistic``, ``contaminated``; ``docs/likelihoods.md``).
- ``gp``: exact GP with Gaussian noise (:class:`~lmpcc.models.ExactGP`); dictionary.
- ``tp``: Student-t process of Shah et al. (:class:`~lmpcc.models.student_t_process.StudentTProcess`); dictionary.
- ``sgpr``: collapsed sparse GP (VFE) on all training rows, the dictionary as inducing inputs.
- ``svgp-t``: sparse variational GP with a Student-t likelihood on all rows, the dictionary as inducing inputs.

The other models have a fixed likelihood (``gp``, ``sgpr``: gaussian; ``svgp-t``: student-t; ``tp``: none, its
noise is part of the Student-t process prior); another likelihood for them is refused with an error that names
the ``stp`` equivalent (GP prior + that likelihood + Laplace).

Kernel (:attr:`TrainSpec.kernel`): an expression over the feature names (:mod:`lmpcc.models.kernel_expr`), e.g.
``matern52`` (the paper's ARD Matern 5/2 with an output scale over all features, default), ``rbf``,
``"matern52[alpha_front,alpha_rear] + linear[r]"`` or ``"rbf[delta] * periodic[r] + constant"``: kernels
matern12/32/52, rbf, rq, periodic, linear, poly1..poly9, constant; ``+`` and ``*``, brackets select features
(default all), each summand gets one output scale. Every such kernel exports to CasADi.
"""

from __future__ import annotations

from dataclasses import dataclass

from lmpcc import config
from lmpcc.data.dataset import DICTIONARY_METHODS
from lmpcc.data.features import FEATURES
from lmpcc.data.targets import TARGET_NAMES

__all__ = ["INITS", "KERNELS", "LIKELIHOODS", "MODEL_KINDS", "SPARSE_KINDS", "TrainSpec"]


MODEL_KINDS: tuple[str, ...] = ("stp", "gp", "sgpr", "svgp-t", "tp")
"""Model kinds (module docstring)."""
LIKELIHOODS: tuple[str, ...] = ("gaussian", "student-t", "logistic", "contaminated")
"""Likelihood families of ``--likelihood`` (classes in :data:`lmpcc.models.likelihoods.LIKELIHOOD_FAMILIES`)."""
_MODEL_LIKELIHOODS: dict[str, tuple[tuple[str | None, ...], str | None]] = {
    "stp": (LIKELIHOODS, "student-t"),
    "gp": (("gaussian",), "gaussian"),
    "sgpr": (("gaussian",), "gaussian"),
    "svgp-t": (("student-t",), "student-t"),
    "tp": ((None,), None),
}
"""Per model kind: the likelihoods it can take and its default (``tp`` has none: the noise is in its prior)."""
KERNELS: tuple[str, ...] = ("matern52", "matern32", "rbf")
"""Named kernels (any kernel expression is accepted)."""
SPARSE_KINDS = ("sgpr", "svgp-t")
"""Kinds that train on all rows with the dictionary as inducing inputs."""
INITS: tuple[str, ...] = ("both", "gp", "default")
"""Starting points of the Student-t fits (:attr:`TrainSpec.init`)."""


@dataclass(frozen=True)
class TrainSpec:
    """What to train.

    Attributes:
        model: one of :data:`MODEL_KINDS`.
        kernel: a kernel expression (:mod:`lmpcc.models.kernel_expr`; e.g. one of :data:`KERNELS`).
        n_dict: dictionary size per channel (inducing inputs for the sparse models), 1..5000.
        channels: which mismatch channels get a model (default all three).
        max_iter: optimiser iterations per run; restarts: extra seeded random restarts around each start
            (default 0: the two starts of ``init="both"`` are the design; docs/fitting.md has the measurement).
        optimizer: ``"lbfgs"`` or ``"adam"``.
        seed: seed of the restarts and of the sparse models' initialisation.
        noise_fraction: initial noise standard deviation as a fraction of the target's std (paper: 0.1).
        deg_free: initial Student-t degrees of freedom (> 2; paper: 4).
        dictionary: ``"fps"`` (farthest-point, default) or ``"random"`` (:meth:`MismatchDataset.dictionary`).
        min_deg_free: lower bound of the Student-t likelihood's nu (>= 2). Near 2 the Gaussian-equivalent
            variance sigma^2 nu / (nu - 2) the MPC propagates grows without bound; e.g. 2.5 caps it at 5 sigma^2.
        init: starts of the Student-t models (``stp``, ``svgp-t``): ``"both"`` (default) fits from the exact
            GP's optimum on the same points (its kernel and mean copied, sigma^2 set so that the Student-t
            variance sigma^2 nu / (nu - 2) equals the GP's noise) and from the fixed initial values, and keeps
            the fit with the higher objective (log posterior under ``prior``); ``"gp"`` or ``"default"`` fit
            from that one start only. A start that reaches no finite objective is skipped.
        prior: ``"default"`` (MAP-II: :class:`lmpcc.models.priors.HyperPriors`, the weakly informative
            priors on output scale, noise and nu; lengthscales flat) or ``"none"`` (ML-II).
        likelihood: the observation model, one of :data:`LIKELIHOODS`; ``None`` (default) takes the model's own
            (``stp``, ``svgp-t``: student-t; ``gp``, ``sgpr``: gaussian; ``tp``: none) and is replaced by it. With
            ``model="stp"`` any family gives a LaplaceGP with that likelihood (noise initialised as for the
            Student-t, the contaminated Gaussian's outlier weight at 0.05 and variance ratio at 100); the other
            models take only their own.
    """

    model: str = "stp"
    kernel: str = "matern52"
    n_dict: int = 300
    channels: tuple[str, ...] = TARGET_NAMES
    max_iter: int = 100
    restarts: int = 0
    optimizer: str = "lbfgs"
    seed: int = 0
    noise_fraction: float = 0.1
    deg_free: float = 4.0
    min_deg_free: float = 2.0
    dictionary: str = "fps"
    init: str = "both"
    prior: str = "default"
    likelihood: str | None = None

    def __post_init__(self) -> None:
        o = type(self).__name__
        if self.model not in MODEL_KINDS:
            raise ValueError(f"{o}: model = {self.model!r} is invalid: allowed {', '.join(MODEL_KINDS)}")
        allowed, default = _MODEL_LIKELIHOODS[self.model]
        lik = default if self.likelihood is None else self.likelihood
        if lik is not None and lik not in LIKELIHOODS:
            raise ValueError(f"{o}: likelihood = {lik!r} is invalid: allowed {', '.join(LIKELIHOODS)}")
        if lik not in allowed:
            own = "none (the noise is part of the Student-t process prior)" if default is None else default
            raise ValueError(
                f"{o}: likelihood = {lik!r} is invalid for model = {self.model!r}, whose likelihood is {own}; "
                f"a GP prior with the {lik} likelihood under Laplace inference is model = 'stp', likelihood = {lik!r}"
            )
        object.__setattr__(self, "likelihood", lik)
        from lmpcc.models.kernel_expr import parse as parse_kernel

        try:
            parse_kernel(self.kernel, FEATURES)
        except ValueError as err:
            raise ValueError(f"{o}: kernel = {self.kernel!r} is invalid: {err}") from None
        for name, lo, hi in (("n_dict", 1, 5000), ("max_iter", 1, 100000), ("restarts", 0, 100)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"{o}: {name} = {v!r} is invalid: allowed integers {lo} to {hi}")
        chans = tuple(self.channels)
        object.__setattr__(self, "channels", chans)
        bad = [c for c in chans if c not in TARGET_NAMES]
        if bad or not chans or len(set(chans)) != len(chans):
            raise ValueError(f"{o}: channels = {chans!r} is invalid: a non-empty subset of {', '.join(TARGET_NAMES)}")
        if self.optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"{o}: optimizer = {self.optimizer!r} is invalid: allowed lbfgs, adam")
        config.check_range(o, "noise_fraction", self.noise_fraction, 0.0, 10.0)
        from lmpcc.models.priors import PRIOR_CHOICES

        if self.prior not in PRIOR_CHOICES:
            raise ValueError(f"{o}: prior = {self.prior!r} is invalid: allowed {', '.join(PRIOR_CHOICES)}")
        if self.init not in INITS:
            raise ValueError(f"{o}: init = {self.init!r} is invalid: allowed {', '.join(INITS)}")
        if self.dictionary not in DICTIONARY_METHODS:
            raise ValueError(
                f"{o}: dictionary = {self.dictionary!r} is invalid: allowed {', '.join(DICTIONARY_METHODS)}"
            )
        config.check_range(o, "min_deg_free", self.min_deg_free, 2.0, 100.0, low_open=False)
        config.check_range(o, "deg_free", self.deg_free, max(2.0, self.min_deg_free), 1000.0)
