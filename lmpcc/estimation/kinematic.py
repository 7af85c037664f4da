"""State estimate of v_x, v_y and r from the sensors a test vehicle has, with no tyre model in it.

The filter is an extended Kalman filter on the kinematic (tyre-free) planar model driven by the
accelerometers, with state s = [v_x, v_y, r, r_dot]:

    v_x_dot = a_x(t) + r v_y,     v_y_dot = a_y(t) - r v_x,     r_dot' = w   (white yaw jerk, density S_j)

integrated over h = t_k+1 - t_k by Heun's method with the measured accelerations linear between the
samples (SI units).

Process noise: the accelerometer noise (sigma_a, white per sample, so h sigma_a / sqrt(2) on the velocity
increment) and the yaw jerk, Q_[r, r_dot] = S_j [[h^3/3, h^2/2], [h^2/2, h]]. Measurements: wheel-speed
v_x, INS v_y and gyro r, each a scalar update (R = sigma^2 of the channel), so a channel whose
normalised innovation |nu| / sqrt(S) exceeds ``gate`` is skipped at that sample (the gyro's outliers;
any channel's dropouts, i.e. NaN, are skipped too). The INS error is slowly varying (Gauss-Markov,
:mod:`lmpcc.sim.sensors`); the filter treats it as white with the channel's sigma, which is conservative.

Two uses, one definition (:func:`_predict`, :func:`_update`):

- :class:`KinematicFilter`: causal, one :meth:`~KinematicFilter.update` per controller step, in the loop
  (the MPC's x_0);
- :func:`smooth`: the same forward pass over a whole log, then a Rauch-Tung-Striebel backward pass
  (offline; the training data's state).

Never the nominal tyre model: it would pull the estimate towards the model whose mismatch is learned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lmpcc.config import check_range

__all__ = ["EstimatorParams", "KinematicFilter", "filter_signals", "isolated_outliers", "smooth"]

_NS = 4  # v_x, v_y, r, r_dot
_VX, _VY, _R, _RD = range(_NS)


@dataclass(frozen=True)
class EstimatorParams:
    """Noise model of :mod:`lmpcc.estimation.kinematic` (SI units; defaults match
    :class:`lmpcc.sim.SensorParams`' defaults).

    Attributes:
        sigma_ax, sigma_ay: accelerometer noise [m/s^2].
        yaw_jerk_density: S_j, spectral density of the yaw jerk [rad^2/s^5].
        sigma_vx: wheel-speed v_x noise [m/s].
        sigma_vy: INS lateral-velocity noise [m/s].
        sigma_r: gyro noise [rad/s].
        gate: innovation gate in standard deviations (a measurement beyond it is ignored).
        outlier_gate: the smoother's isolated-outlier test, in standard deviations
            (:func:`isolated_outliers`; tighter than ``gate`` because the sample is left out of its reference).
        sigma_r_dot0: initial std of r_dot [rad/s^2].
    """

    sigma_ax: float = 0.05
    sigma_ay: float = 0.05
    yaw_jerk_density: float = 30.0
    sigma_vx: float = 0.05
    sigma_vy: float = 0.014
    sigma_r: float = 0.005
    gate: float = 4.0
    outlier_gate: float = 3.5
    sigma_r_dot0: float = 0.5

    def __post_init__(self) -> None:
        o = type(self).__name__
        for name in ("sigma_ax", "sigma_ay", "yaw_jerk_density", "sigma_vx", "sigma_vy", "sigma_r", "sigma_r_dot0"):
            check_range(o, name, getattr(self, name), 0.0, 1e6)
        check_range(o, "gate", self.gate, 1.0, 1e6, low_open=False)
        check_range(o, "outlier_gate", self.outlier_gate, 1.0, 1e6, low_open=False)


def _step(s: np.ndarray, h: float, a0: tuple[float, float], a1: tuple[float, float]) -> np.ndarray:
    """Heun (RK2) step of s_dot = [a_x(t) + r v_y, a_y(t) - r v_x, r_dot, 0] with the accelerations linear
    from a0 = (a_x, a_y) at t_k to a1 at t_k+1 (Euler's r_k v_k alone errs by ~0.016 m/s per 50 ms step
    in a double lane change, five times the trapezoidal form's error)."""

    def f(x: np.ndarray, a: tuple[float, float]) -> np.ndarray:
        return np.array([a[0] + x[_R] * x[_VY], a[1] - x[_R] * x[_VX], x[_RD], 0.0])

    k1 = f(s, a0)
    k2 = f(s + h * k1, a1)
    return s + 0.5 * h * (k1 + k2)


def _predict(s: np.ndarray, P: np.ndarray, h: float, a0, a1, prm: EstimatorParams):
    """One prediction step; returns (s_pred, P_pred, F) with F the Jacobian of the step (central
    differences: the step is a low-order polynomial in s, so they are exact to rounding)."""
    s_next = _step(s, h, a0, a1)
    F = np.empty((_NS, _NS))
    for j in range(_NS):
        e = np.zeros(_NS)
        e[j] = 1e-4 * max(1.0, abs(s[j]))
        F[:, j] = (_step(s + e, h, a0, a1) - _step(s - e, h, a0, a1)) / (2.0 * e[j])
    Q = np.zeros((_NS, _NS))
    Q[_VX, _VX] = 0.5 * (h * prm.sigma_ax) ** 2
    Q[_VY, _VY] = 0.5 * (h * prm.sigma_ay) ** 2
    sj = prm.yaw_jerk_density
    Q[_R, _R], Q[_R, _RD], Q[_RD, _R], Q[_RD, _RD] = sj * h**3 / 3, sj * h**2 / 2, sj * h**2 / 2, sj * h
    return s_next, F @ P @ F.T + Q, F


MAX_REJECTED = 3
"""After this many consecutive gated samples of a channel the next one is taken whatever its innovation:
a filter that has drifted (or a real step the model did not foresee) must not lock itself out."""


def _update(
    s: np.ndarray, P: np.ndarray, z: np.ndarray, prm: EstimatorParams, streak: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """Sequential scalar updates with v_x, v_y, r measurements z (NaN: missing); returns the number of
    measurements rejected by the gate. ``streak`` (3,) counts each channel's consecutive rejections and is
    updated in place."""
    rejected = 0
    for j, (i, sigma) in enumerate(((_VX, prm.sigma_vx), (_VY, prm.sigma_vy), (_R, prm.sigma_r))):
        zi = z[i]
        if not math.isfinite(zi):
            continue
        S = P[i, i] + sigma * sigma
        nu = zi - s[i]
        if nu * nu > prm.gate * prm.gate * S and streak[j] < MAX_REJECTED:
            rejected += 1
            streak[j] += 1
            continue
        streak[j] = 0
        K = P[:, i] / S
        s = s + K * nu
        P = P - np.outer(K, P[i, :])
        P = 0.5 * (P + P.T)
    return s, P, rejected


def _initial(z: np.ndarray, prm: EstimatorParams) -> tuple[np.ndarray, np.ndarray]:
    s = np.array([z[0], z[1], z[2], 0.0])
    s = np.where(np.isfinite(s), s, 0.0)
    P = np.diag([prm.sigma_vx**2, prm.sigma_vy**2, prm.sigma_r**2, prm.sigma_r_dot0**2])
    return s, P


def _signals(t: Any, vx: Any, vy: Any, r: Any, ax: Any, ay: Any, where: str) -> tuple[np.ndarray, ...]:
    arrs = [np.asarray(a, dtype=float).reshape(-1) for a in (t, vx, vy, r, ax, ay)]
    n = len(arrs[0])
    for name, a in zip(("t", "vx", "vy", "r", "ax", "ay"), arrs):
        if len(a) != n:
            raise ValueError(f"{where}: {name} has {len(a)} samples, t has {n}")
    if n and not np.all(np.isfinite(arrs[0])):
        raise ValueError(f"{where}: t has non-finite values")
    if n > 1 and np.any(np.diff(arrs[0]) <= 0):
        k = int(np.argmax(np.diff(arrs[0]) <= 0))
        raise ValueError(f"{where}: t is not strictly increasing at sample {k + 1} (t = {arrs[0][k + 1]!r})")
    return tuple(arrs)


def _forward(t, vx, vy, r, ax, ay, prm):
    n = len(t)
    s_f = np.zeros((n, _NS))
    P_f = np.zeros((n, _NS, _NS))
    s_p = np.zeros((n, _NS))
    P_p = np.zeros((n, _NS, _NS))
    F_all = np.zeros((n, _NS, _NS))
    rejected = 0
    z = np.column_stack([vx, vy, r])
    s, P = _initial(z[0], prm)
    streak = np.zeros(3, dtype=int)
    s_p[0], P_p[0] = s, P
    s, P, rej = _update(s, P, z[0], prm, streak)
    rejected += rej
    s_f[0], P_f[0] = s, P
    for k in range(1, n):
        h = t[k] - t[k - 1]
        a0 = (_finite_or(ax[k - 1], ax[k]), _finite_or(ay[k - 1], ay[k]))
        a1 = (_finite_or(ax[k], a0[0]), _finite_or(ay[k], a0[1]))
        s, P, F = _predict(s, P, h, a0, a1, prm)
        s_p[k], P_p[k], F_all[k] = s, P, F
        s, P, rej = _update(s, P, z[k], prm, streak)
        rejected += rej
        s_f[k], P_f[k] = s, P
    return s_f, P_f, s_p, P_p, F_all, rejected


def _finite_or(a: float, b: float) -> float:
    """a, or b where a is missing (NaN), or 0."""
    if math.isfinite(a):
        return float(a)
    return float(b) if math.isfinite(b) else 0.0


def filter_signals(t, vx, vy, r, ax, ay, params: EstimatorParams | None = None) -> dict[str, np.ndarray]:
    """The causal filter over whole signal arrays (what :class:`KinematicFilter` gives step by step).

    Returns ``{"vx", "vy", "r", "r_dot", "std_vx", "std_vy", "std_r"}`` arrays and ``"rejected"`` (count).
    """
    prm = EstimatorParams() if params is None else params
    t, vx, vy, r, ax, ay = _signals(t, vx, vy, r, ax, ay, "filter_signals")
    if len(t) == 0:
        return _pack(np.zeros((0, _NS)), np.zeros((0, _NS, _NS)), 0)
    s_f, P_f, *_, rejected = _forward(t, vx, vy, r, ax, ay, prm)
    return _pack(s_f, P_f, rejected)


def smooth(
    t, vx, vy, r, ax, ay, params: EstimatorParams | None = None, passes: int = 3
) -> dict[str, np.ndarray]:
    """Rauch-Tung-Striebel smoother over a whole log (non-causal); same keys as :func:`filter_signals`.

    Up to ``passes`` passes: after each, measurements further than ``gate`` standard deviations from the
    smoothed estimate are dropped and the log is smoothed again (robust to the gyro's outliers).

    Backward pass: C_k = P_k|k F_k+1^T P_k+1|k^-1, s_k|n = s_k|k + C_k (s_k+1|n - s_k+1|k),
    P_k|n = P_k|k + C_k (P_k+1|n - P_k+1|k) C_k^T.
    """
    prm = EstimatorParams() if params is None else params
    t, vx, vy, r, ax, ay = _signals(t, vx, vy, r, ax, ay, "smooth")
    n = len(t)
    if n == 0:
        return _pack(np.zeros((0, _NS)), np.zeros((0, _NS, _NS)), 0)
    sigmas = (prm.sigma_vx, prm.sigma_vy, prm.sigma_r)
    z = [
        np.where(isolated_outliers(t, zi, sigma, prm.outlier_gate), np.nan, zi)
        for zi, sigma in zip((vx, vy, r), sigmas)
    ]
    rejected = 0
    for _ in range(max(1, int(passes))):
        s_f, P_f, s_p, P_p, F_all, rejected = _forward(t, z[0], z[1], z[2], ax, ay, prm)
        s_s, P_s = _rts(s_f, P_f, s_p, P_p, F_all)
        # Outliers the forward gate let through stand out against the smoothed estimate (whose error is
        # well below the channel noise); the next pass drops them.
        changed = False
        for i, (zi, sigma) in enumerate(zip(z, sigmas)):
            res = zi - s_s[:, i]
            bad = np.isfinite(res) & (res * res > prm.gate * prm.gate * (sigma * sigma + P_s[:, i, i]))
            if bad.any():
                zi[bad] = np.nan
                changed = True
        rejected += int(sum(int(np.isnan(zi).sum() - np.isnan(orig).sum()) for zi, orig in zip(z, (vx, vy, r))))
        if not changed:
            break
    return _pack(s_s, P_s, rejected)


def isolated_outliers(t: np.ndarray, z: np.ndarray, sigma: float, gate: float) -> np.ndarray:
    """Flags samples that a quadratic through their four neighbours (k-2, k-1, k+1, k+2; least squares in
    t) misses by more than ``gate`` standard deviations of the difference (sigma^2 (1 + sum w^2), w the
    interpolation weights). The sample itself is left out of its own reference, so an outlier cannot pull
    the reference towards itself, unlike a filter's innovation; a quadratic follows a yaw-rate transient
    of a lane change to a few mrad/s at 20 Hz."""
    n = len(z)
    flags = np.zeros(n, dtype=bool)
    if n < 5 or sigma <= 0.0:
        return flags
    offsets = np.array([-2, -1, 1, 2])
    for k in range(2, n - 2):
        idx = k + offsets
        zz = z[idx]
        if not (np.all(np.isfinite(zz)) and math.isfinite(z[k])):
            continue
        dt = t[idx] - t[k]
        A = np.column_stack([np.ones(4), dt, dt * dt])
        w = np.linalg.solve(A.T @ A, A.T)[0]  # value at t_k = w . z_neighbours
        res = z[k] - w @ zz
        flags[k] = res * res > gate * gate * sigma * sigma * (1.0 + w @ w)
    return flags


def _rts(s_f, P_f, s_p, P_p, F_all):
    s_s, P_s = s_f.copy(), P_f.copy()
    for k in range(len(s_f) - 2, -1, -1):
        C = np.linalg.solve(P_p[k + 1].T, (P_f[k] @ F_all[k + 1].T).T).T
        s_s[k] = s_f[k] + C @ (s_s[k + 1] - s_p[k + 1])
        P_s[k] = P_f[k] + C @ (P_s[k + 1] - P_p[k + 1]) @ C.T
    return s_s, P_s


def _pack(s: np.ndarray, P: np.ndarray, rejected: int) -> dict[str, Any]:
    std = np.sqrt(np.maximum(np.diagonal(P, axis1=1, axis2=2), 0.0)) if len(P) else np.zeros((0, _NS))
    return {
        "vx": s[:, _VX],
        "vy": s[:, _VY],
        "r": s[:, _R],
        "r_dot": s[:, _RD],
        "std_vx": std[:, _VX],
        "std_vy": std[:, _VY],
        "std_r": std[:, _R],
        "rejected": int(rejected),
    }


class KinematicFilter:
    """The causal filter, one :meth:`update` per sample (the closed loop calls it each controller step).

    ``update(t, vx, vy, r, ax, ay)`` returns the filtered ``(v_x, v_y, r)``; the first call initialises
    from the measurement. :attr:`rejected` counts gated measurements since :meth:`reset`.
    """

    def __init__(self, params: EstimatorParams | None = None):
        self.params = EstimatorParams() if params is None else params
        if not isinstance(self.params, EstimatorParams):
            raise ValueError(f"KinematicFilter: params = {params!r} is invalid: expected EstimatorParams")
        self.reset()

    def reset(self) -> None:
        self._s: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._t = math.nan
        self._a = (math.nan, math.nan)
        self._streak = np.zeros(3, dtype=int)
        self.rejected = 0

    @property
    def std(self) -> np.ndarray:
        """Posterior std of (v_x, v_y, r) after the last update."""
        if self._P is None:
            return np.full(3, np.nan)
        return np.sqrt(np.maximum(np.diag(self._P)[:3], 0.0))

    def update(self, t: float, vx: float, vy: float, r: float, ax: float, ay: float) -> tuple[float, float, float]:
        z = np.array([vx, vy, r], dtype=float)
        if self._s is None:
            s, P = _initial(z, self.params)
        else:
            h = float(t) - self._t
            if not (math.isfinite(h) and h > 0.0):
                raise ValueError(f"KinematicFilter.update: t = {t!r} is not after the previous sample {self._t!r}")
            a0 = (_finite_or(self._a[0], ax), _finite_or(self._a[1], ay))
            a1 = (_finite_or(ax, a0[0]), _finite_or(ay, a0[1]))
            s, P, _ = _predict(self._s, self._P, h, a0, a1, self.params)
        s, P, rej = _update(s, P, z, self.params, self._streak)
        self.rejected += rej
        self._s, self._P, self._t, self._a = s, P, float(t), (float(ax), float(ay))
        return float(s[_VX]), float(s[_VY]), float(s[_R])
