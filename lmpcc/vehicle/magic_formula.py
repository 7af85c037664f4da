"""Pacejka Magic Formula tyre (simplified PAC2002) with load dependence and combined slip, per wheel.

This is the plant's tyre. It is deliberately richer than the prediction model's axle Fiala tyre
(:mod:`lmpcc.vehicle.tyres`): its peak friction and cornering stiffness are *degressive* in the normal load
(so lateral load transfer costs axle grip), its curve has a different shape past the linear range, and
longitudinal and lateral slip interact through PAC2002 cosine weighting functions.

Pure slip (no camber, no shifts, all scaling factors 1 except the road friction ``mu``), with
``dfz = (F_z - F_z0) / F_z0``:

Lateral, slip angle ``alpha`` [rad] (positive alpha gives positive F_y), ``a = tan(alpha)``::

    mu_y = mu (p_dy1 + p_dy2 dfz)                       peak friction, degressive in F_z
    D_y  = mu_y F_z
    K_y  = p_ky1 F_z0 sin(2 atan(F_z / (p_ky2 F_z0)))   cornering stiffness [N/rad], degressive in F_z
    B_y  = K_y / (C_y D_y)
    F_y0 = D_y sin(C_y atan(B_y a - E_y (B_y a - atan(B_y a))))

Longitudinal, slip ratio ``kappa`` [-] (positive when driving)::

    D_x  = mu (p_dx1 + p_dx2 dfz) F_z
    K_x  = p_kx1 F_z exp(p_kx3 dfz)                     slip stiffness [N per unit slip]
    B_x  = K_x / (C_x D_x)
    F_x0 = D_x sin(C_x atan(B_x kappa - E_x (B_x kappa - atan(B_x kappa))))

Combined slip (PAC2002 weighting, no shifts)::

    G_xa = cos(r_cx1 atan(r_bx1 cos(atan(r_bx2 kappa)) a))      F_x = G_xa F_x0
    G_yk = cos(r_cy1 atan(r_by1 cos(atan(r_by2 a)) kappa))      F_y = G_yk F_y0

The slope of F_y0 at alpha = 0 is exactly K_y (``B C D = K``) and its peak is exactly D_y; with
``p_dy1 = 1`` the peak at the nominal load is ``mu F_z``. :meth:`MagicFormulaParams.from_cornering_stiffness`
chooses ``p_ky1`` so that a wheel at its nominal load has a given cornering stiffness; :func:`sedan_tyres`
does this for both axles of a :class:`~lmpcc.vehicle.params.VehicleParams` so that at static load each
*axle* (two wheels) has the Fiala cornering stiffness of the prediction model. The default shape
(``C_y = 1.5``, ``E_y = 0.3``) puts the lateral peak of the sedan's tyres at the Fiala sliding angles
(12.3 deg front, 7.9 deg rear at mu = 1) and lets the force fall to about 0.85-0.9 of the peak at 35 deg
(sliding friction below peak friction, which the Fiala lacks). At small slip the two agree: the Fiala
curve bends away from the line quadratically (``-C^2 tan^2(alpha) / (3 F_y,max)``), the MF cubically,
so at a normalised Fiala slip ``|u| <= 0.05`` they differ by less than 5 %; at half the sliding angle
the MF gives about 9 % more force.

Every function takes an optional ``ops`` (:mod:`lmpcc.vehicle.backend`) and serves numpy arrays
(elementwise, broadcasting) and CasADi symbols alike. Normal loads are floored at
``fz_min_fraction * F_z0`` so that a lifted wheel gives a (vanishing) finite force, not 0/0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from lmpcc.config import check_range
from lmpcc.vehicle.backend import Ops, ops_for
from lmpcc.vehicle.params import VehicleParams

__all__ = [
    "MagicFormulaParams",
    "combined",
    "cornering_stiffness",
    "peak_lateral",
    "pure_lateral",
    "pure_longitudinal",
    "sedan_tyres",
    "slip_stiffness",
]


@dataclass(frozen=True)
class MagicFormulaParams:
    """Coefficients of one tyre (see the module docstring for the equations).

    Attributes:
        fz_nominal: nominal wheel load F_z0 [N].
        c_y: lateral shape factor C_y [-], in (0, 2).
        e_y: lateral curvature factor E_y [-], <= 1.
        p_dy1: lateral peak friction at nominal load, relative to the road ``mu`` [-].
        p_dy2: load dependence of the lateral peak friction [-] (negative: degressive).
        p_ky1: cornering stiffness factor [1/rad]: K_y(F_z0) = p_ky1 F_z0 sin(2 atan(1/p_ky2)).
        p_ky2: load at which K_y peaks, in units of F_z0 (times pi/4 rad of the sine argument) [-].
        c_x: longitudinal shape factor C_x [-], in (0, 2).
        e_x: longitudinal curvature factor E_x [-], <= 1.
        p_dx1: longitudinal peak friction at nominal load, relative to ``mu`` [-].
        p_dx2: load dependence of the longitudinal peak friction [-].
        p_kx1: longitudinal slip stiffness per unit load [-] (K_x / F_z at nominal load).
        p_kx3: exponential load dependence of K_x / F_z [-].
        r_bx1, r_bx2, r_cx1: combined-slip weighting of F_x by the slip angle [-].
        r_by1, r_by2, r_cy1: combined-slip weighting of F_y by the slip ratio [-]. The defaults keep the
            resultant force inside the friction circle, |F| <= max(D_x, D_y) (checked on a slip grid).
        fz_min_fraction: floor of the normal load as a fraction of F_z0 (lifted wheel) [-].
    """

    fz_nominal: float = 4000.0
    c_y: float = 1.5
    e_y: float = 0.3
    p_dy1: float = 1.0
    p_dy2: float = -0.08
    p_ky1: float = 18.75
    p_ky2: float = 2.0
    c_x: float = 1.6
    e_x: float = 0.0
    p_dx1: float = 1.0
    p_dx2: float = -0.08
    p_kx1: float = 18.0
    p_kx3: float = -0.1
    r_bx1: float = 15.0
    r_bx2: float = 3.0
    r_cx1: float = 1.0
    r_by1: float = 12.0
    r_by2: float = 3.0
    r_cy1: float = 1.0
    fz_min_fraction: float = 1e-3

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "fz_nominal", self.fz_nominal, 0.0, 1e6, unit="N")
        check_range(o, "c_y", self.c_y, 0.0, 2.0)
        check_range(o, "e_y", self.e_y, -10.0, 1.0, high_open=False)
        check_range(o, "p_dy1", self.p_dy1, 0.0, 3.0)
        check_range(o, "p_dy2", self.p_dy2, -0.5, 0.5, low_open=False, high_open=False)
        check_range(o, "p_ky1", self.p_ky1, 0.0, 1e3, unit="1/rad")
        check_range(o, "p_ky2", self.p_ky2, 0.0, 100.0)
        check_range(o, "c_x", self.c_x, 0.0, 2.0)
        check_range(o, "e_x", self.e_x, -10.0, 1.0, high_open=False)
        check_range(o, "p_dx1", self.p_dx1, 0.0, 3.0)
        check_range(o, "p_dx2", self.p_dx2, -0.5, 0.5, low_open=False, high_open=False)
        check_range(o, "p_kx1", self.p_kx1, 0.0, 1e3)
        check_range(o, "p_kx3", self.p_kx3, -5.0, 5.0, low_open=False, high_open=False)
        for name in ("r_bx1", "r_by1", "r_cx1", "r_cy1"):
            check_range(o, name, getattr(self, name), 0.0, 100.0)
        for name in ("r_bx2", "r_by2"):
            check_range(o, name, getattr(self, name), -100.0, 100.0, low_open=False, high_open=False)
        check_range(o, "fz_min_fraction", self.fz_min_fraction, 0.0, 0.5)
        # The peak friction must stay positive up to three times the nominal load (dfz = 2); beyond that
        # the load is unphysical for a car anyway.
        for name, p1, p2 in (("p_dy2", self.p_dy1, self.p_dy2), ("p_dx2", self.p_dx1, self.p_dx2)):
            if p1 + 2.0 * p2 <= 0.0:
                raise ValueError(
                    f"{o}.{name} = {p2!r} is invalid: the peak friction {p1:g} + {name} * dfz must stay "
                    f"positive up to dfz = 2 (three times the nominal load)"
                )

    @classmethod
    def from_cornering_stiffness(
        cls, c_alpha: float, fz_nominal: float, **overrides: Any
    ) -> MagicFormulaParams:
        """Tyre whose cornering stiffness at ``fz_nominal`` is ``c_alpha`` [N/rad] (one wheel).

        ``overrides`` sets any other coefficient (``p_ky2`` included, it enters the fit).
        """
        check_range(cls.__name__, "c_alpha", c_alpha, 0.0, unit="N/rad")
        check_range(cls.__name__, "fz_nominal", fz_nominal, 0.0, 1e6, unit="N")
        if "p_ky1" in overrides:
            raise ValueError(f"{cls.__name__}.p_ky1 is computed from c_alpha; do not pass it as well")
        p_ky2 = float(overrides.get("p_ky2", cls.p_ky2))
        check_range(cls.__name__, "p_ky2", p_ky2, 0.0, 100.0)
        p_ky1 = c_alpha / (fz_nominal * math.sin(2.0 * math.atan(1.0 / p_ky2)))
        return cls(fz_nominal=fz_nominal, p_ky1=p_ky1, **overrides)


def _ops(ops: Ops | None, *values: Any) -> Ops:
    return ops if ops is not None else ops_for(*values)


def _load(fz: Any, p: MagicFormulaParams, o: Ops) -> tuple[Any, Any]:
    """Floored load and its normalised increment dfz."""
    fz = o.fmax(fz, p.fz_min_fraction * p.fz_nominal)
    return fz, (fz - p.fz_nominal) / p.fz_nominal


def _shape(x: Any, b: float | Any, c: float, e: float, d: Any, o: Ops) -> Any:
    bx = b * x
    return d * o.sin(c * o.atan(bx - e * (bx - o.atan(bx))))


def cornering_stiffness(fz: Any, p: MagicFormulaParams, ops: Ops | None = None) -> Any:
    """K_y(F_z) = p_ky1 F_z0 sin(2 atan(F_z / (p_ky2 F_z0))) [N/rad], one wheel."""
    o = _ops(ops, fz)
    fz, _ = _load(fz, p, o)
    return p.p_ky1 * p.fz_nominal * o.sin(2.0 * o.atan(fz / (p.p_ky2 * p.fz_nominal)))


def slip_stiffness(fz: Any, p: MagicFormulaParams, ops: Ops | None = None) -> Any:
    """K_x(F_z) = p_kx1 F_z exp(p_kx3 dfz) [N per unit slip ratio], one wheel."""
    o = _ops(ops, fz)
    fz, dfz = _load(fz, p, o)
    return p.p_kx1 * fz * o.exp(p.p_kx3 * dfz)


def peak_lateral(fz: Any, mu: Any, p: MagicFormulaParams, ops: Ops | None = None) -> Any:
    """Pure-slip lateral peak D_y = mu (p_dy1 + p_dy2 dfz) F_z [N]."""
    o = _ops(ops, fz, mu)
    fz, dfz = _load(fz, p, o)
    return mu * (p.p_dy1 + p.p_dy2 * dfz) * fz


def _peak_longitudinal(fz: Any, dfz: Any, mu: Any, p: MagicFormulaParams) -> Any:
    return mu * (p.p_dx1 + p.p_dx2 * dfz) * fz


def pure_lateral(alpha: Any, fz: Any, mu: Any, p: MagicFormulaParams, ops: Ops | None = None) -> Any:
    """Pure-slip lateral force F_y0(alpha, F_z, mu) [N]; alpha [rad], F_z [N], mu [-]."""
    o = _ops(ops, alpha, fz, mu)
    d = peak_lateral(fz, mu, p, o)
    b = cornering_stiffness(fz, p, o) / (p.c_y * d)
    return _shape(o.tan(alpha), b, p.c_y, p.e_y, d, o)


def pure_longitudinal(kappa: Any, fz: Any, mu: Any, p: MagicFormulaParams, ops: Ops | None = None) -> Any:
    """Pure-slip longitudinal force F_x0(kappa, F_z, mu) [N]; kappa [-], F_z [N], mu [-]."""
    o = _ops(ops, kappa, fz, mu)
    fzf, dfz = _load(fz, p, o)
    d = _peak_longitudinal(fzf, dfz, mu, p)
    b = slip_stiffness(fz, p, o) / (p.c_x * d)
    return _shape(kappa, b, p.c_x, p.e_x, d, o)


def combined(
    kappa: Any, alpha: Any, fz: Any, mu: Any, p: MagicFormulaParams, ops: Ops | None = None
) -> tuple[Any, Any]:
    """Combined-slip forces ``(F_x, F_y)`` [N] in the wheel frame from kappa [-], alpha [rad], F_z [N], mu.

    ``F_x = G_xa F_x0``, ``F_y = G_yk F_y0`` with the PAC2002 cosine weights (module docstring); with
    kappa = 0 (alpha = 0) this is exactly the pure lateral (longitudinal) force.
    """
    o = _ops(ops, kappa, alpha, fz, mu)
    a = o.tan(alpha)
    g_xa = o.cos(p.r_cx1 * o.atan(p.r_bx1 * o.cos(o.atan(p.r_bx2 * kappa)) * a))
    g_yk = o.cos(p.r_cy1 * o.atan(p.r_by1 * o.cos(o.atan(p.r_by2 * a)) * kappa))
    return g_xa * pure_longitudinal(kappa, fz, mu, p, o), g_yk * pure_lateral(alpha, fz, mu, p, o)


def sedan_tyres(vehicle: VehicleParams, **overrides: Any) -> tuple[MagicFormulaParams, MagicFormulaParams]:
    """Front and rear wheel tyres matching the vehicle's Fiala axles at static load.

    Each wheel's nominal load is half its axle's static load and its cornering stiffness half the axle's
    Fiala ``C_alpha``, so at static load (and no lateral transfer) the MF axle has the prediction model's
    cornering stiffness and a peak of ``mu F_z`` (``p_dy1 = 1``). ``overrides`` applies to both tyres.
    """
    t = vehicle.tyre
    front = MagicFormulaParams.from_cornering_stiffness(
        t.c_alpha_front / 2.0, vehicle.static_load_front / 2.0, **overrides
    )
    rear = MagicFormulaParams.from_cornering_stiffness(
        t.c_alpha_rear / 2.0, vehicle.static_load_rear / 2.0, **overrides
    )
    return front, rear
