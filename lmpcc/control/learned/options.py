"""How a trained mismatch model enters the MPCC: the export of its terms and the Gaussian variance.

Exports (``LMPCCOptions.export``, :mod:`lmpcc.control.learned.hook`):

- ``linearised`` (default, real time): per stage a first-order model in the features around the shifted
  plan, its parameters refreshed each step for all stages in one vectorised evaluation;
- ``closed_form``: the exact posterior mean and variance inside the NLP (its cost grows with M);
- ``callback``: refused with an error naming the alternatives (:func:`lmpcc.control.learned.refuse_callback`).

Variance Sigma_d fed to the propagation (``LMPCCOptions.variance``), the conversion of the learned
predictive distribution to a Gaussian variance:

- ``latent`` (default): sigma^2_f*(z), the posterior variance of the mismatch function itself. It is
  finite for every likelihood (the Student-t nu may run to its bound 2, where sigma^2 nu/(nu-2) explodes)
  and it is what varies with z (large away from the training data: the cost can push the plan away from
  regions the model does not know). It leaves out the plant's unexplained share of the noise, so its band
  under-covers the true mismatch;
- ``calibrated``: sigma^2_f*(z) + sigma^2_p, the latent variance plus the part of the likelihood's noise
  that acts on the plant (:mod:`lmpcc.learn.calibration`: from the held-out training residuals less the
  sensors' noise in the targets), the band that covers the true mismatch. sigma^2_p is the same at every z,
  so it says nothing about where the model is unsure; the plan can lower its cost only through the
  dynamics (A), and near the critical speed the closed loop is worse with it: it is not the default
  (``docs/fitting.md``, "Variance", has the closed-loop measurement);
- ``capped``: sigma^2_f* + sigma^2 nu_c/(nu_c - 2) with nu_c = max(nu, ``nu_floor``) (default 4, so the
  noise term is at most 2 sigma^2): the paper's "variance and degrees of freedom transformed into a
  Gaussian variance", kept finite;
- ``observed``: sigma^2_f* + the posterior's observation variance as trained (refused when infinite);
- ``none``: no variance cost (mean only).

The learned mean (``LMPCCOptions.mean``): ``learned`` (default) adds the model's posterior mean to the
nominal model; ``zero`` leaves the nominal model as it is and keeps only the variance cost -- the
"variance only" ablation of the study (:mod:`lmpcc.study.ablation`), with ``variance="none"`` its "mean only"
counterpart. The two together would leave nothing learned and are refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lmpcc import config

__all__ = ["EXPORT_CHOICES", "MEAN_MODES", "VARIANCE_MODES", "LMPCCOptions"]

EXPORT_CHOICES = ("linearised", "closed_form", "callback")
VARIANCE_MODES = ("latent", "calibrated", "capped", "observed", "none")
MEAN_MODES = ("learned", "zero")


@dataclass(frozen=True)
class LMPCCOptions:
    """How the learned model enters the MPCC.

    Attributes:
        export: ``linearised`` | ``closed_form`` (``callback`` is refused) -- see the module docstring.
        variance: Gaussian conversion of the learned variance: ``latent`` | ``calibrated`` | ``capped`` |
            ``observed`` | ``none``.
        nu_floor: nu_c = max(nu, nu_floor) of the ``capped`` conversion (> 2) [-].
        jacobian: the linearised export's Jacobians: ``analytic`` (vectorised kernel slopes, default), ``fd``
            (vectorised forward differences) or ``casadi`` (:mod:`lmpcc.export.linearised`).
        friction_circle: add the soft friction circle with the learned lateral forces (vehicle-mpcc.md §2).
        variance_order: the linearised variance is first order in z (1) or frozen at the plan (0).
        sigma_budget: sets q_sigma_vy and q_sigma_r (unless ``q_sigma`` is given) so that the variance cost
            of a plan through the model's most uncertain region -- both force variances at their prior
            (largest) value over all N_prob stages, propagated with A = I and the B of vehicle-mpcc.md §8 --
            is ``sigma_budget`` x q_obs, half from each term: the variance cost then stays below the
            obstacle cost at the inflated obstacle boundary (q_obs e_Obs^2 = q_obs) [-].
        q_sigma: explicit (q_sigma_vy [s^2/m^2], q_sigma_r [s^2/rad^2]) instead of the budget rule.
        mean: ``learned`` | ``zero`` (the variance cost only) -- see the module docstring.
    """

    export: str = "linearised"
    variance: str = "latent"
    nu_floor: float = 4.0
    jacobian: str = "analytic"
    friction_circle: bool = True
    variance_order: int = 1
    sigma_budget: float = 0.2
    q_sigma: tuple[float, float] | None = None
    mean: str = "learned"

    def __post_init__(self) -> None:
        o = type(self).__name__
        for name, allowed in (("export", EXPORT_CHOICES), ("variance", VARIANCE_MODES),
                              ("jacobian", ("analytic", "fd", "casadi")), ("mean", MEAN_MODES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{o}.{name} = {getattr(self, name)!r} is invalid: allowed {', '.join(allowed)}")
        if self.mean == "zero" and self.variance == "none":
            raise ValueError(f"{o}.mean = 'zero' is invalid with variance = 'none': nothing learned would be left "
                             "(use the baseline MPCC)")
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
