"""Laplace approximation for GP regression with a non-Gaussian likelihood (Student-t, or any factorised one).

Notation (reference ``laplace-student-t.md``): K the latent prior covariance (no noise), m the prior mean,
f = K alpha + m, lp_i = log p(y_i | f_i), W = -d2lp (may be negative: the Student-t is not log-concave).

**Mode** (§2.3) of Psi(alpha) = 1/2 alpha^T K alpha - sum lp(K alpha + m):

1. start from the Gaussian solution alpha_0 = (K + s_g^2 I)^-1 (y - m) (s_g^2 the likelihood's
   Gaussian-equivalent variance; other or several cold starts via :attr:`LaplaceOptions.start`); a warm
   start alpha_last is used only if Psi(alpha_last) < Psi(alpha_0), and a warm start that does not converge
   is retried cold;
2. EM phase: the generic step with positive EM weights w, until ||alpha - dlp||_inf <= em_tol max(1, ||dlp||);
3. Newton phase: exact, unclipped W, backtracking on Psi, an EM step whenever K^-1 + W is not positive
   definite; stop when ||alpha - dlp||_inf <= newton_tol (or its round-off level, if larger).

Every step solves with (I + W~ K) for a curvature vector W~, written as the correction
``delta = (I + W~ K)^-1 (dlp - alpha)`` (the Newton step in alpha). :class:`Curvature` factorises once per
iteration: with W+ = max(W, 0) and the set N of negative entries (s_N = sqrt(-W_N)),

    B = I + S+ K S+ = L L^T                    (Cholesky, O(n^3/3), always positive definite)
    Sigma+ = (K^-1 + W+)^-1 = K - K Z+ K,      Z+ = S+ B^-1 S+
    C_N = I - s_N Sigma+[N, N] s_N             (|N| x |N|, Woodbury capacitance)

so that K^-1 + W > 0 <=> C_N > 0, log|I + K W| = log|B| + log|C_N| (Sylvester) and (I + W K)^-1 is B^-1
plus a rank-|N| correction: one O(n^3) factorisation per iteration and no jitter on K.

**Evidence** (§3): nlZ = Psi(alpha_hat) + 1/2 log|I + K W|, W unclipped. A point where K^-1 + W is not
positive definite is not a maximum: the log marginal likelihood is -inf and the failure is reported
(warning or :class:`LaplaceModeError`, per :attr:`LaplaceOptions.on_failure`). The sign of det C_N
(:attr:`Curvature.sign`, from an LU ``slogdet``) tells an odd number of negative eigenvalues (det(I + KW) < 0,
GPML's +Inf) from a saddle with an even number (GPML would return a finite value there; we do not).

GPML v4.2 ``infLaplace`` defaults are reproduced by ``LaplaceOptions(start="zero", em_max_iter=0,
newton_max_iter=20, w_floor=0.0, warm_start=False)`` (clipped-W Newton from alpha = 0; the line search is
backtracking rather than Brent), which stalls on outlier-heavy data where the default search converges.

**Gradient** (§4): with Z = (K + W^-1)^-1 = diag(W)(I + KW)^-1, Sigma_hat = (K^-1 + W)^-1,
dW = 1/2 diag(Sigma_hat), g = dW * d3lp, g_hat = (I + W K)^-1 g, u = K g_hat,

    d nlZ = sum(dK o M) - sum_i [lp_i' + dW_i d2lp_i' + u_i dlp_i'] - dm^T (alpha + g_hat),
    M = 1/2 Z - 1/2 alpha alpha^T - g_hat dlp^T,

where ' is the derivative in the likelihood hyperparameters at fixed f_hat. The engine returns
``nlZ_value + (S(theta) - S(theta).detach())`` with S the bracketed surrogate built from K(theta), m(theta)
and the likelihood terms, so autograd produces the exact gradient (explicit and implicit terms) at O(n^2 d)
extra cost, without differentiating through any factorisation or loop. ``gradient="newton_step"`` uses
instead the one-unclipped-Newton-step construction of §4.1 (autograd through one solve and a slogdet).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import torch

from lmpcc.config import check_range
from lmpcc.models import likelihoods as L

__all__ = [
    "Curvature",
    "LaplaceConvergenceWarning",
    "LaplaceDiagnostics",
    "LaplaceModeError",
    "LaplaceOptions",
    "LaplaceResult",
    "ModeMemory",
    "SignedCurvature",
    "continue_mode",
    "find_mode",
    "laplace_evidence",
]


class LaplaceModeError(RuntimeError):
    """The Laplace mode search did not converge, or stopped at a point that is not a maximum."""

    def __init__(self, message: str, diagnostics: LaplaceDiagnostics | None = None) -> None:
        super().__init__(message)
        self.diagnostics = diagnostics


class LaplaceConvergenceWarning(RuntimeWarning):
    """Warning counterpart of :class:`LaplaceModeError` (``on_failure="warn"``)."""


_STARTS = ("gaussian", "zero", "smooth")


@dataclass(frozen=True)
class LaplaceOptions:
    """Settings of the mode search and of the gradient.

    Attributes:
        em_max_iter: iterations of the EM phase (0 skips it).
        em_tol: leave EM once ||alpha - dlp||_inf <= em_tol * max(1, ||dlp||_inf). The default 1e-2 is
            looser than the reference's 1e-3: the exact-Newton phase with its LDL^T solver and its EM
            fallback finishes from there, and the switch saves factorisations (docs/results.md).
        em_psi_tol: ... or once an EM step lowers Psi by less than this.
        em_expand: EM steps that succeed at s = 1 also try s = 2, ..., 2^em_expand (keep the lowest Psi);
            0 gives plain EM.
        newton_max_iter: iterations of the exact-Newton phase.
        newton_tol: converged when ||alpha - dlp||_inf <= newton_tol, or below the round-off level of
            evaluating the residual, 100 eps ((max K_ii ||alpha||_1 + max|m|) max|W| + max(1, ||dlp||_inf))
            (which binds only for tiny sigma^2 and large alpha, where float64 cannot resolve 1e-8).
        fallback_limit: the Newton phase gives up after this many consecutive EM fallbacks (K^-1 + W
            indefinite at every iterate, or no descent along Newton): at such hyperparameters there is usually
            no Laplace maximum to reach and the evaluation fails anyway, so the limit ends a hopeless search
            early (the default's measurement: docs/results.md). ``newton_max_iter`` disables it.
        w_floor: ``None`` (default) uses the exact, unclipped W for the Newton direction; a number uses
            max(W, w_floor) (GPML's ``irls_Wmin``; slower, linear convergence). The evidence, gradient and
            variance always use the unclipped W.
        max_backtracks: step halvings of the line search.
        warm_start: reuse the previous mode when it has a lower Psi than the cold start; a warm start whose
            residual is already below ``em_tol`` (the hyperparameters moved little) is used without computing
            the cold starts. A warm start that fails is retried from the cold starts.
        warm_em: run the EM phase from a warm start too (default: a warm start goes to the Newton phase
            directly, whose EM fallback handles an indefinite K^-1 + W).
        start: the cold start(s): ``"gaussian"`` (alpha_0 = (K + s_g^2 I)^-1 (y - m), the default),
            ``"zero"`` (alpha_0 = 0, f = m: GPML's start) or ``"smooth"`` (the Gaussian solution with the
            target variance as noise). Several (a tuple) run one search each and keep the lowest Psi: the
            posterior can be multimodal when sigma is small and outliers are many (each outlier may be fitted
            or rejected), and different starts can then reach different local modes. Costs one search each.
        gradient: ``"analytic"`` (§4 surrogate) or ``"newton_step"`` (§4.1).
        on_failure: ``"warn"`` (:class:`LaplaceConvergenceWarning`) or ``"raise"`` (:class:`LaplaceModeError`)
            when the mode search does not converge or ends at a non-maximum.
    """

    em_max_iter: int = 200
    em_tol: float = 1e-2
    em_psi_tol: float = 1e-8
    em_expand: int = 2
    newton_max_iter: int = 50
    newton_tol: float = 1e-8
    fallback_limit: int = 25
    w_floor: float | None = None
    max_backtracks: int = 30
    warm_start: bool = True
    warm_em: bool = False
    start: tuple[str, ...] | str = ("gaussian",)
    gradient: str = "analytic"
    on_failure: str = "warn"

    def __post_init__(self) -> None:
        o = "LaplaceOptions"
        check_range(o, "em_max_iter", self.em_max_iter, 0, low_open=False)
        check_range(o, "em_tol", self.em_tol, 0)
        check_range(o, "em_psi_tol", self.em_psi_tol, 0, low_open=False)
        check_range(o, "em_expand", self.em_expand, 0, low_open=False)
        check_range(o, "newton_max_iter", self.newton_max_iter, 1, low_open=False)
        check_range(o, "newton_tol", self.newton_tol, 0)
        check_range(o, "fallback_limit", self.fallback_limit, 1, low_open=False)
        check_range(o, "max_backtracks", self.max_backtracks, 1, low_open=False)
        if self.w_floor is not None:
            check_range(o, "w_floor", self.w_floor, 0, low_open=False)
        starts = (self.start,) if isinstance(self.start, str) else tuple(self.start)
        if not starts or any(st not in _STARTS for st in starts):
            raise ValueError(f"{o}.start = {self.start!r} is invalid: allowed one or more of {', '.join(_STARTS)}")
        object.__setattr__(self, "start", starts)
        if self.gradient not in ("analytic", "newton_step"):
            raise ValueError(f"{o}.gradient = {self.gradient!r} is invalid: allowed 'analytic', 'newton_step'")
        if self.on_failure not in ("warn", "raise"):
            raise ValueError(f"{o}.on_failure = {self.on_failure!r} is invalid: allowed 'warn', 'raise'")


@dataclass(frozen=True)
class LaplaceDiagnostics:
    """What the mode search did (one evidence evaluation).

    Attributes:
        start: the start of the accepted search: ``"gaussian"``, ``"zero"``, ``"smooth"`` or ``"warm"``.
        em_iterations, newton_iterations: iterations per phase (of the accepted search).
        em_fallbacks: Newton-phase iterations that took an EM step (indefinite K^-1 + W or failed line search).
        psi: Psi at the returned point.
        residual: ||alpha - dlp(f_hat)||_inf.
        n_negative_w: number of W_i < 0 at the returned point.
        positive_definite: K^-1 + W > 0 there (a strict local maximum).
        converged: residual below the tolerance and positive definite.
        log_det: 1/2 log|I + K W| (``inf`` when not positive definite).
        message: empty, or what went wrong.
    """

    start: str
    em_iterations: int
    newton_iterations: int
    em_fallbacks: int
    psi: float
    residual: float
    n_negative_w: int
    positive_definite: bool
    converged: bool
    log_det: float
    message: str = ""


def _chol_solve(Lf: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
    """(L L^T)^-1 V for a lower Cholesky factor L (V of shape (n, r)).

    Two triangular solves: the same arithmetic as ``torch.cholesky_solve``, which is much slower for a
    single right-hand side on one thread (docs/results.md).
    """
    return torch.linalg.solve_triangular(Lf.mT, torch.linalg.solve_triangular(Lf, V, upper=False), upper=True)


_BD_MAX = 0.99
"""Largest B^-1_ii for which diag(Sigma+) is read as (1 - B^-1_ii) / W+_i (see Curvature.dense_terms)."""


class Curvature:
    """Factorisation of I + W K for a curvature vector W of any sign (see the module docstring)."""

    def __init__(self, K: torch.Tensor, W: torch.Tensor) -> None:
        self.K = K
        self.W = W
        Wp = W.clamp_min(0.0)
        self.sp = Wp.sqrt()
        B = torch.mul(K, self.sp[:, None]).mul_(self.sp)
        B.diagonal().add_(1.0)
        self.LB, info = torch.linalg.cholesky_ex(B)
        if int(info) != 0:
            raise torch.linalg.LinAlgError("I + S K S is not positive definite: K is not a covariance matrix")
        self.neg = torch.nonzero(W < 0).reshape(-1)
        self.k = int(self.neg.numel())
        self.logdet_B = float(torch.log(torch.diagonal(self.LB)).sum()) * 2.0
        self.positive_definite = True
        self.sign = 1.0
        self.logdet_C = 0.0
        self._Z = None
        if self.k:
            self.sn = (-W[self.neg]).sqrt()
            KN = K[:, self.neg]  # (n, k)
            # Sigma+[N, N] = K[N, N] - K[N, :] Z+ K[:, N] = K[N, N] - V^T V with V = L_B^-1 S+ K[:, N]: one
            # triangular solve decides positive definiteness; the n x k block Sigma+[:, N] is formed only by
            # dense_terms (from B^-1, by matrix products), for the final curvature
            V = torch.linalg.solve_triangular(self.LB, self.sp[:, None] * KN, upper=False)
            SNN = KN[self.neg] - V.T @ V
            SNN = 0.5 * (SNN + SNN.T)
            self._sig_nn = torch.diagonal(SNN).clone()
            C = torch.eye(self.k, dtype=K.dtype) - self.sn[:, None] * SNN * self.sn[None, :]
            self.LC, info = torch.linalg.cholesky_ex(C)
            if int(info) != 0:
                self.positive_definite = False
                sign, logabs = torch.linalg.slogdet(C)
                self.sign = float(sign)
                self.logdet_C = float(logabs)
            else:
                self.logdet_C = float(torch.log(torch.diagonal(self.LC)).sum()) * 2.0

    def _zplus_mv(self, V: torch.Tensor) -> torch.Tensor:
        """Z+ V = S+ B^-1 S+ V for a vector or matrix V."""
        vec = V.ndim == 1
        X = V[:, None] if vec else V
        X = self.sp[:, None] * _chol_solve(self.LB, self.sp[:, None] * X)
        return X[:, 0] if vec else X

    @property
    def half_logdet(self) -> float:
        """1/2 log|I + K W|; ``inf`` if K^-1 + W is not positive definite."""
        if not self.positive_definite:
            return math.inf
        return 0.5 * (self.logdet_B + self.logdet_C)

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        """(I + W K)^-1 v (requires positive definiteness when W has negative entries)."""
        # (I + W+ K)^-1 v = v - Z+ K v
        p = v - self._zplus_mv(self.K @ v)
        if not self.k:
            return p
        if not self.positive_definite:
            raise torch.linalg.LinAlgError("K^-1 + W is not positive definite")
        # Woodbury over N: add P^-1 E s C^-1 s (Sigma+ v)_N with (Sigma+ v)_N = K[N, :] p
        t = self.K[self.neg] @ p
        c = self.sn * _chol_solve(self.LC, (self.sn * t)[:, None])[:, 0]
        e = torch.zeros_like(v)
        e[self.neg] = c
        return p + e - self._zplus_mv(self.K @ e)

    def dense_terms(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(Z, diag Sigma_hat): Z = diag(W)(I + K W)^-1 (symmetric, dense) and diag((K^-1 + W)^-1)."""
        if self._Z is not None:
            return self._Z, self._dS
        if not self.positive_definite:
            raise torch.linalg.LinAlgError("K^-1 + W is not positive definite: no Laplace posterior")
        Binv = torch.cholesky_inverse(self.LB)
        bd = torch.diagonal(Binv).clone()
        Zp = Binv.mul_(self.sp[:, None]).mul_(self.sp)  # in place: B^-1 itself is not needed again
        # diag(Sigma+), Sigma+ = K - K Z+ K. From S+ (K Z+ K) S+ = (B - I) B^-1 (B - I) = B - 2I + B^-1,
        # Sigma+_ii = (1 - B^-1_ii) / W+_i wherever W+_i > 0: O(n) from B^-1. Where B^-1_ii > 0.99 the
        # difference would cancel (more than 7 bits lost; W+_i = 0 has no such form): there
        # diag(K) - colsum(V o V) with V = L_B^-1 S+ K[:, J], O(n^2) per such column. The bound sits close
        # to 1 (at most 7 bits lost): outlier-heavy fits have many columns of small W+ K_ii, and a lower
        # bound would send most of them to that solve (docs/results.md).
        Wp = self.sp * self.sp
        good = (Wp > 0) & (bd <= _BD_MAX)
        dS = torch.where(good, (1.0 - bd) / torch.where(good, Wp, torch.ones_like(Wp)), torch.zeros_like(Wp))
        if self.k:  # Sigma+_ii for W_i < 0 (W+_i = 0) is known from the positive-definiteness check
            dS[self.neg] = self._sig_nn
            good[self.neg] = True
        J = torch.nonzero(~good).reshape(-1)
        if J.numel():
            V = torch.linalg.solve_triangular(self.LB, self.sp[:, None] * self.K[:, J], upper=False)
            dS[J] = torch.diagonal(self.K)[J] - (V * V).sum(0)
        Z = Zp
        if self.k:
            N = self.neg
            KN = self.K[:, N]
            ZpKN = Zp @ KN  # Z+ K[:, N]
            SigN = KN - self.K @ ZpKN  # Sigma+[:, N] = (I + K W+)^-1 K[:, N]
            # rows N of Q^-1 = (I + K W+)^-1 = I - K Z+ ; (K Z+)[N, :] = (Z+ K[:, N])^T
            R = -ZpKN.T.clone()
            R[torch.arange(self.k), N] += 1.0
            Cinv = torch.cholesky_inverse(self.LC)
            G = self.sn[:, None] * Cinv * self.sn[None, :]  # s C^-1 s  (k, k)
            # Z = Z+ - E D R + W Sigma+[:, N] G R
            corr = (self.W[:, None] * SigN) @ (G @ R)
            Z = Zp.add_(corr)
            Z[N] -= (self.sn**2)[:, None] * R
            # diag(Sigma_hat) = diag(Sigma+) + rowsum((Sigma+[:, N] G) o Sigma+[:, N])
            dS = dS + ((SigN @ G) * SigN).sum(1)
        Z = torch.add(Z, Z.T).mul_(0.5)
        self._Z, self._dS = Z, dS
        return Z, dS


class SignedCurvature:
    """Newton-step factorisation for W of mixed sign: one symmetric indefinite LDL^T (Bunch-Kaufman).

    With S = diag(sqrt|W|) and D = diag(sign W) (+1 where W = 0), B~ = D + S K S generalises GPML's
    B = I + S K S:

        Z = (K + W^-1)^-1 = S B~^-1 S,      (I + W K)^-1 v = v - S B~^-1 S K v,

    and K^-1 + W > 0 exactly when B~ has as many negative eigenvalues as W has negative entries (Haynsworth
    inertia additivity on [[(SKS)^-1, I], [I, -D]]), read off the 1x1 and 2x2 blocks of the LDL^T factor.
    Cost n^3/3 per iteration, against O(n^2 |N|) extra for the Woodbury form of :class:`Curvature` (which
    the final evidence, gradient and dense terms use).
    """

    def __init__(self, K: torch.Tensor, W: torch.Tensor) -> None:
        self.K = K
        self.s = W.abs().sqrt()
        d = torch.where(W < 0, -torch.ones_like(W), torch.ones_like(W))
        B = torch.mul(K, self.s[:, None]).mul_(self.s)
        B.diagonal().add_(d)
        self.LD, self.piv, info = torch.linalg.ldl_factor_ex(B)
        self.k = int((W < 0).sum())
        self.positive_definite = int(info) == 0 and _ldl_negative_count(self.LD, self.piv) == self.k

    def solve(self, v: torch.Tensor) -> torch.Tensor:
        """(I + W K)^-1 v."""
        if not self.positive_definite:
            raise torch.linalg.LinAlgError("K^-1 + W is not positive definite")
        t = torch.linalg.ldl_solve(self.LD, self.piv, (self.s * (self.K @ v))[:, None])[:, 0]
        return v - self.s * t


def _ldl_negative_count(LD: torch.Tensor, piv: torch.Tensor) -> int:
    """Number of negative eigenvalues of A from its LDL^T factor (LAPACK sytrf pivots, lower storage)."""
    d = torch.diagonal(LD).tolist()
    sub = torch.diagonal(LD, -1).tolist()
    p = piv.tolist()
    n, i, neg = len(d), 0, 0
    while i < n:
        if p[i] > 0:
            neg += d[i] < 0
            i += 1
        else:  # 2x2 block [[d_i, l], [l, d_i+1]]
            det = d[i] * d[i + 1] - sub[i] * sub[i]
            neg += 1 if det < 0 else (2 if d[i] < 0 else 0)
            i += 2
    return int(neg)


@dataclass
class LaplaceResult:
    """Outcome of :func:`laplace_evidence`.

    Attributes:
        nlz: approximate negative log marginal likelihood (differentiable surrogate; ``inf`` if failed).
        alpha: (n,) alpha = dlp(f_hat) = K^-1 (f_hat - m) at the mode.
        f: (n,) the mode f_hat.
        W: (n,) unclipped -d2lp at the mode.
        Z: (n, n) (K + W^-1)^-1, the C of the a/C prediction form (``None`` if not positive definite).
        diagnostics: :class:`LaplaceDiagnostics`.
    """

    nlz: torch.Tensor
    alpha: torch.Tensor
    f: torch.Tensor
    W: torch.Tensor
    Z: torch.Tensor | None
    diagnostics: LaplaceDiagnostics
    extra: dict = field(default_factory=dict)


_EPS = float(torch.finfo(torch.float64).eps)


class _State:
    __slots__ = ("alpha", "d2lp", "dlp", "f", "floor", "lp", "psi", "psi_noise", "resid", "scale")

    def __init__(self, alpha, f, terms, K):
        self.alpha = alpha
        self.f = f
        self.lp, self.dlp, self.d2lp = terms[0], terms[1], terms[2]
        self.psi = math.inf
        self.resid = float((alpha - self.dlp).abs().max()) if alpha.numel() else 0.0
        self.scale = max(1.0, float(self.dlp.abs().max())) if alpha.numel() else 1.0
        self.floor = 0.0

    def target(self, tol: float) -> float:
        return max(tol, self.floor)


def _make_state(alpha, K, m, y, lik) -> _State:
    Ka = K @ alpha
    f = Ka + m
    terms = L.laplace_terms(lik, y, f)
    st = _State(alpha, f, terms, K)
    psi = 0.5 * float(alpha @ Ka) - float(terms[0].sum())
    # round-off level of the residual alpha - dlp(K alpha + m): the error of f times the curvature
    ferr = float(torch.diagonal(K).abs().max()) * float(alpha.abs().sum()) + float(m.abs().max())
    st.floor = 100.0 * _EPS * (ferr * float(terms[2].abs().max()) + st.scale)
    # worst-case round-off of Psi itself (through f and alpha^T K alpha)
    st.psi_noise = _EPS * (ferr * float(alpha.abs().sum() + terms[1].abs().sum()) + abs(psi) + 1.0)
    st.psi = psi if math.isfinite(psi) else math.inf
    return st


def _line_search(
    st: _State, delta, K, m, y, lik, max_backtracks: int, strict: bool = False, expand: int = 0
) -> _State | None:
    """Backtracking on s in (0, 1]: accept the first s with a lower Psi.

    Near the mode Psi changes at round-off level (for small sigma^2 and large alpha that level is well
    above eps |Psi|); a step that does not raise Psi by more than its estimated round-off and lowers the
    optimality residual is then accepted too (``strict`` turns this off).

    ``expand`` > 0 (EM steps): when the full step s = 1 lowers Psi, also try s = 2, 4, ... (up to 2^expand)
    and keep the lowest Psi. EM steps are short in directions of heavy missing information (outliers);
    the extrapolation costs O(n^2) per trial against an O(n^3) factorisation per step.
    """
    slack = 2.0 * st.psi_noise
    s = 1.0
    for _ in range(max_backtracks):
        new = _make_state(st.alpha + s * delta, K, m, y, lik)
        if new.psi < st.psi:
            if s == 1.0:
                for _ in range(expand):
                    s *= 2.0
                    trial = _make_state(st.alpha + s * delta, K, m, y, lik)
                    if not trial.psi < new.psi:
                        break
                    new = trial
            return new
        if not strict and new.psi <= st.psi + slack and new.resid < st.resid:
            return new
        s *= 0.5
    return None


def _search(alpha0, start, K, m, y, lik, opt: LaplaceOptions, state: _State | None = None,
            em: bool = True) -> tuple[_State, dict]:
    st = state if state is not None else _make_state(alpha0, K, m, y, lik)
    info = {"start": start, "em": 0, "newton": 0, "fallbacks": 0, "message": ""}
    # ---- EM phase: positive weights, monotone in Psi (cold starts; a warm start goes to Newton) ----
    while em and info["em"] < opt.em_max_iter and st.resid > opt.em_tol * st.scale:
        w = L.em_weights(lik, y, st.f)
        delta = Curvature(K, w).solve(st.dlp - st.alpha)
        new = _line_search(st, delta, K, m, y, lik, opt.max_backtracks, strict=True, expand=opt.em_expand)
        info["em"] += 1
        if new is None:
            break
        gain = st.psi - new.psi
        st = new
        if gain < opt.em_psi_tol:
            break
    # ---- Newton phase: exact W ----
    streak = 0
    while info["newton"] < opt.newton_max_iter:
        if st.resid <= st.target(opt.newton_tol):
            break
        info["newton"] += 1
        W = -st.d2lp
        if opt.w_floor is not None:
            W = W.clamp_min(opt.w_floor)
        new = None
        try:
            curv = SignedCurvature(K, W) if bool((W < 0).any()) else Curvature(K, W)
            if curv.positive_definite:
                new = _line_search(st, curv.solve(st.dlp - st.alpha), K, m, y, lik, opt.max_backtracks)
        except torch.linalg.LinAlgError:
            new = None
        if new is None:
            info["fallbacks"] += 1
            streak += 1
            if streak > opt.fallback_limit:
                info["message"] = (f"{opt.fallback_limit} consecutive Newton iterations fell back to EM "
                                   "(K^-1 + W indefinite): no Laplace maximum in reach")
                break
            w = L.em_weights(lik, y, st.f)
            new = _line_search(st, Curvature(K, w).solve(st.dlp - st.alpha), K, m, y, lik, opt.max_backtracks)
            if new is None:
                info["message"] = "line search failed in both the Newton and the EM direction"
                break
        else:
            streak = 0
        st = new
    return st, info


class _FrozenStudentT:
    """An lmpcc :class:`StudentTLikelihood` with nu and sigma^2 read once, for one mode search.

    The search evaluates the per-point terms many times per evidence evaluation, and reading the
    constrained parameters through gpytorch each time costs more than the terms themselves. Same formula
    and inputs as ``likelihood.laplace_terms``, so the same numbers.
    """

    def __init__(self, likelihood) -> None:
        self._lik = likelihood
        self._nu, self._s2 = (t.detach() for t in likelihood._nu_s2())

    @staticmethod
    def applies(likelihood) -> bool:
        return isinstance(likelihood, L.StudentTLikelihood) and (
            type(likelihood).laplace_terms is L.StudentTLikelihood.laplace_terms
            and type(likelihood)._nu_s2 is L.StudentTLikelihood._nu_s2
        )

    def laplace_terms(self, y: torch.Tensor, f: torch.Tensor):
        return L._student_t_terms(self._nu, self._s2, y, f)

    def em_weights(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        return self._lik.em_weights(y, f)

    def gaussian_equivalent_variance(self) -> torch.Tensor:
        return self._lik.gaussian_equivalent_variance()


class _SearchView:
    """A :class:`~lmpcc.models.likelihoods.FactorizedLikelihood` as the mode search sees it: terms without
    graphs and without d3lp (the search never reads it), so an autograd likelihood costs two reverse passes
    per evaluation instead of three with graphs."""

    def __init__(self, likelihood) -> None:
        self._lik = likelihood

    @staticmethod
    def applies(likelihood) -> bool:
        return isinstance(likelihood, L.FactorizedLikelihood)

    def laplace_terms(self, y: torch.Tensor, f: torch.Tensor):
        return self._lik.search_terms(y, f)

    def em_weights(self, y: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        return self._lik.em_weights(y, f)

    def gaussian_equivalent_variance(self) -> torch.Tensor:
        return self._lik.gaussian_equivalent_variance()


@dataclass(frozen=True)
class ModeMemory:
    """The converged mode of one evidence evaluation, kept to start the next one (:func:`continue_mode`).

    Attributes: K, m the prior there; alpha, f = K alpha + m the mode; W = -d2lp(f); Z = (K + W^-1)^-1.
    """

    K: torch.Tensor
    m: torch.Tensor
    alpha: torch.Tensor
    f: torch.Tensor
    W: torch.Tensor
    Z: torch.Tensor


def continue_mode(mem: ModeMemory, K: torch.Tensor, m: torch.Tensor, y: torch.Tensor, likelihood) -> torch.Tensor:
    """First-order prediction of the mode at new hyperparameters from the mode ``mem`` at the old ones.

    The mode solves f = K dlp(f; theta_l) + m. Differentiating at the old mode, with the changes
    dK = K' - K, dm = m' - m and d_theta dlp = dlp'(f) - alpha (new likelihood, old f),

        (I + K W) df = dK alpha + dm + K d_theta dlp,         (I + K W)^-1 = I - K Z,
        alpha' = alpha + d_theta dlp - W df,

    so the prediction costs four matrix-vector products (no factorisation) and is wrong by O(|d theta|^2)
    instead of the O(|d theta|) of the plain warm start alpha' = alpha: the Newton phase starts closer.
    """
    dlp_new = L.laplace_terms(likelihood, y, mem.f)[1]
    d_lik = dlp_new - mem.alpha
    r = (K @ mem.alpha - (mem.f - mem.m)) + (m - mem.m) + mem.K @ d_lik
    df = r - mem.K @ (mem.Z @ r)
    return mem.alpha + d_lik - mem.W * df


def find_mode(
    K: torch.Tensor,
    m: torch.Tensor,
    y: torch.Tensor,
    likelihood,
    options: LaplaceOptions = LaplaceOptions(),
    alpha_init: torch.Tensor | None = None,
    memory: ModeMemory | None = None,
) -> tuple[torch.Tensor, Curvature, LaplaceDiagnostics]:
    """Mode of the Laplace approximation (no gradient tracking). Returns (alpha, curvature at f_hat, diagnostics).

    ``alpha_init`` is the previous mode's alpha (warm start); ``memory`` the previous mode itself, from which
    :func:`continue_mode` predicts a better warm start (the lower Psi of the two is used).
    """
    with torch.no_grad():
        K = K.detach()
        m = m.detach()
        y = y.detach()
        if _FrozenStudentT.applies(likelihood):
            likelihood = _FrozenStudentT(likelihood)
        elif _SearchView.applies(likelihood):
            likelihood = _SearchView(likelihood)
        search = _ModeSearch(K, m, y, likelihood, options)
        warm = search.warm_start(alpha_init, memory) if options.warm_start else None
        candidates = search.candidates(warm)
        best = None
        for name, st0 in candidates:
            best = _better_mode(search.run(st0, name), best)
        if not best.ok and candidates[0][0] == "warm":
            for name, a in search.colds():  # a warm start that fails is retried cold
                best = _better_mode(search.run(search.state(a), name), best)
        return best.state.alpha, best.curv, _mode_diagnostics(best, options)


@dataclass
class _Mode:
    """The end of one mode search: its state, the search's report (start, iterations, message), the
    curvature K^-1 + W there, and whether it converged to a maximum."""

    state: _State
    info: dict
    curv: Curvature
    ok: bool


@dataclass
class _ModeSearch:
    """The mode searches of one :func:`find_mode` call on the prior (K, m), the data y and the likelihood."""

    K: torch.Tensor
    m: torch.Tensor
    y: torch.Tensor
    likelihood: Any
    options: LaplaceOptions
    _colds: list = field(default_factory=list, init=False, repr=False)

    def state(self, alpha: torch.Tensor) -> _State:
        return _make_state(alpha, self.K, self.m, self.y, self.likelihood)

    def colds(self) -> list[tuple[str, torch.Tensor]]:
        """The cold starts (name, alpha_0) of ``options.start``, computed at most once and only when
        needed."""
        if not self._colds:
            K, m, y, lik = self.K, self.m, self.y, self.likelihood
            self._colds.extend((name, _cold_start(name, K, m, y, lik)) for name in self.options.start)
        return self._colds

    def warm_start(self, alpha_init: torch.Tensor | None, memory: ModeMemory | None) -> _State | None:
        """The lower-Psi finite state of the previous alpha and the mode continued from ``memory`` (None:
        neither is given, fits the data's size, or is finite)."""
        n = self.y.shape[0]
        inits = []
        if alpha_init is not None and alpha_init.shape == (n,):
            inits.append(alpha_init.detach().to(self.K.dtype))
        if memory is not None and memory.alpha.shape == (n,) and memory.K.shape == self.K.shape:
            inits.append(continue_mode(memory, self.K, self.m, self.y, self.likelihood))
        warm = None
        for a0 in inits:
            if not bool(torch.isfinite(a0).all()):
                continue
            st0 = self.state(a0)
            if math.isfinite(st0.psi) and (warm is None or st0.psi < warm.psi):
                warm = st0
        return warm

    def candidates(self, warm: _State | None) -> list[tuple[str, _State]]:
        """The starts to search from: the warm start alone, or the cold starts."""
        if warm is not None and warm.resid <= self.options.em_tol * warm.scale:
            # the warm start is already in the Newton region of a mode (the EM phase would not run from
            # it): the hyperparameters moved little, and comparing it with the cold starts (a Cholesky and
            # a solve each) would only confirm it
            return [("warm", warm)]
        cold_states = [self.state(a) for _, a in self.colds()]
        if warm is not None and warm.psi < min(st.psi for st in cold_states):
            # the warm start replaces the cold starts only when it is better than all of them at the start
            return [("warm", warm)]
        return [(name, st) for (name, _), st in zip(self.colds(), cold_states)]

    def run(self, st0: _State, start: str) -> _Mode:
        """One search from ``st0`` (EM phase skipped from a warm start unless ``options.warm_em``)."""
        opt = self.options
        st, inf = _search(st0.alpha, start, self.K, self.m, self.y, self.likelihood, opt, state=st0,
                          em=opt.warm_em or start != "warm")
        curv = Curvature(self.K, -st.d2lp)
        ok = st.resid <= st.target(opt.newton_tol) and curv.positive_definite
        return _Mode(st, inf, curv, ok)


def _better_mode(new: _Mode, old: _Mode | None) -> _Mode:
    """A converged search beats a failed one; between two of a kind the lower Psi wins (``old`` on a tie)."""
    if old is None:
        return new
    if new.ok != old.ok:
        return new if new.ok else old
    return new if new.state.psi < old.state.psi else old


def _mode_diagnostics(best: _Mode, options: LaplaceOptions) -> LaplaceDiagnostics:
    """The :class:`LaplaceDiagnostics` of the kept search, with what went wrong when it failed."""
    st, inf, curv, ok = best.state, best.info, best.curv, best.ok
    msg = inf["message"]
    if not ok and not msg:
        if not curv.positive_definite:
            msg = "the returned point is not a maximum (K^-1 + W is not positive definite)"
        else:
            msg = (
                f"no convergence: residual {st.resid:.3g} > {st.target(options.newton_tol):.3g} after "
                f"{inf['em']} EM and {inf['newton']} Newton iterations"
            )
    return LaplaceDiagnostics(
        start=inf["start"],
        em_iterations=inf["em"],
        newton_iterations=inf["newton"],
        em_fallbacks=inf["fallbacks"],
        psi=st.psi,
        residual=st.resid,
        n_negative_w=curv.k,
        positive_definite=curv.positive_definite,
        converged=bool(ok),
        log_det=curv.half_logdet,
        message="" if ok else msg,
    )


def _cold_start(name: str, K, m, y, likelihood) -> torch.Tensor:
    n = y.shape[0]
    if name == "zero":
        return torch.zeros(n, dtype=K.dtype)
    if name == "gaussian":
        s2 = float(L.gaussian_equivalent_variance(likelihood))
    else:  # "smooth": the Gaussian solution with the target variance as noise (a heavily smoothed start)
        s2 = max(float(y.var()) if n > 1 else 1.0, float(L.gaussian_equivalent_variance(likelihood)))
    A = K.clone()
    A.diagonal().add_(s2)
    Lg, info = torch.linalg.cholesky_ex(A)
    if int(info) != 0:
        raise torch.linalg.LinAlgError("K + s^2 I is not positive definite: check the kernel")
    return _chol_solve(Lg, (y - m)[:, None])[:, 0]


def _report(diag: LaplaceDiagnostics, options: LaplaceOptions) -> None:
    if diag.converged:
        return
    text = f"Laplace mode search failed: {diag.message} (diagnostics: {diag})"
    if options.on_failure == "raise":
        raise LaplaceModeError(text, diag)
    warnings.warn(text, LaplaceConvergenceWarning, stacklevel=3)


def laplace_evidence(
    K: torch.Tensor,
    m: torch.Tensor,
    y: torch.Tensor,
    likelihood,
    options: LaplaceOptions = LaplaceOptions(),
    alpha_init: torch.Tensor | None = None,
    kernel_contraction=None,
    memory: ModeMemory | None = None,
) -> LaplaceResult:
    """Approximate negative log marginal likelihood, differentiable in K, m and the likelihood's parameters.

    Args:
        K: (n, n) prior covariance of f (may require grad).
        m: (n,) prior mean (may require grad).
        y: (n,) targets.
        likelihood: an lmpcc likelihood (Gaussian, Student-t, logistic, contaminated Gaussian or any
            :class:`~lmpcc.models.likelihoods.FactorizedLikelihood`) or a gpytorch Gaussian / Student-t one.
        options: :class:`LaplaceOptions`.
        alpha_init: previous alpha for the warm start.
        kernel_contraction: optional callable M -> scalar whose gradient in the kernel hyperparameters equals
            that of sum(K(theta) o M) (:class:`lmpcc.models.kernels.StationaryGram`); K is then taken as
            detached and the kernel part of the analytic gradient comes from it.
        memory: the previous evaluation's :class:`ModeMemory` (``result.extra["memory"]``), for a warm start
            predicted to first order (:func:`continue_mode`).

    Returns:
        :class:`LaplaceResult`; ``nlz`` is ``+inf`` (without gradient information) when the search ended at
        a point that is not a maximum.
    """
    alpha, curv, diag = find_mode(K, m, y, likelihood, options, alpha_init, memory)
    _report(diag, options)
    with torch.no_grad():
        f = K.detach() @ alpha + m.detach()
    # once, with the likelihood's graph (for the analytic gradient); detached copies for the rest
    terms_t = L.laplace_terms(likelihood, y, f)
    terms = tuple(t.detach() for t in terms_t)
    W = -terms[2]
    if not curv.positive_definite:
        zero = 0.0 * (K.sum() + m.sum())  # keeps the graph connected; fit() treats inf as a rejected point
        nlz = zero + math.inf
        return LaplaceResult(nlz, alpha, f, W, None, diag)
    nlz_value = diag.psi + curv.half_logdet
    Z, dS = curv.dense_terms()
    if options.gradient == "analytic":
        with torch.no_grad():
            Kd = K.detach()
            dW = 0.5 * dS
            g = dW * terms[3]
            g_hat = g - Z @ (Kd @ g)
            u = Kd @ g_hat
            dlp = terms[1]
            # M = Z/2 - alpha alpha^T / 2 - g_hat dlp^T, as two in-place rank-one updates
            M = torch.mul(Z, 0.5).addr_(alpha, alpha, alpha=-0.5).addr_(g_hat, dlp, alpha=-1.0)
            mean_w = alpha + g_hat
        parts = []
        if kernel_contraction is not None:
            parts.append(kernel_contraction(M))
        elif K.requires_grad:
            parts.append((K * M).sum())
        if m.requires_grad:
            parts.append(-(m * mean_w).sum())
        lp_t, dlp_t, d2lp_t, _ = terms_t
        if lp_t.requires_grad:
            parts.append(-(lp_t.sum() + (dW * d2lp_t).sum() + (u * dlp_t).sum()))
        if parts:
            S = sum(parts)
            nlz = (S - S.detach()) + nlz_value
        else:
            nlz = torch.tensor(nlz_value, dtype=K.dtype)
    else:
        nlz = _newton_step_nlz(K, m, y, likelihood, f)
        nlz = nlz - nlz.detach() + nlz_value
    extra = {"dS": dS}
    if diag.converged:
        extra["memory"] = ModeMemory(K.detach(), m.detach(), alpha, f, W, Z)
    return LaplaceResult(nlz, alpha, f, W, Z, diag, extra=extra)


def _newton_step_nlz(K, m, y, likelihood, f_hat) -> torch.Tensor:
    """§4.1: nlZ through one unclipped Newton step from the detached mode (autograd through LU)."""
    n = y.shape[0]
    eye = torch.eye(n, dtype=K.dtype)
    _, g0, d2, _ = L.laplace_terms(likelihood, y, f_hat)
    W0 = -d2
    a_t = torch.linalg.solve(eye + W0[:, None] * K, W0 * (f_hat - m) + g0)
    Ka = K @ a_t
    f_t = m + Ka
    lp, _, d2t, _ = L.laplace_terms(likelihood, y, f_t)
    sign, logabs = torch.linalg.slogdet(eye + K * (-d2t)[None, :])
    if float(sign.detach()) <= 0:
        return 0.0 * logabs + math.inf
    return 0.5 * (a_t @ Ka) - lp.sum() + 0.5 * logabs
