"""Physical plausibility of a vehicle log: every signal in its range, and the physics that ties them together.

A log in the wrong unit is not visibly wrong: a speed in km/h declared as m/s, a yaw rate in deg/s, an
axle force in kN are all numbers a car could produce. What gives them away is that the signals of one
car obey physics together, whatever the manoeuvre. :func:`check_log` (any run log, which
:class:`~lmpcc.data.dataset.MismatchDataset` runs on every log it learns from) and ``lmpcc import-log``
(on the log it is about to write) run the same checks, so the importer never writes a log that training
refuses:

1. length: at least :data:`MIN_LOG_ROWS` rows, at least that many with the car moving
   (:class:`LogTooShortError`, :class:`SignalRangeError`);
2. sampling: a median interval between :data:`MIN_DT` and :data:`MAX_DT` and no time gap longer than
   :data:`MAX_GAP_SAMPLES` samples (:class:`SamplingError`; ms given as s is 1000 x too slow);
3. v_x positive: the models describe a car driving forward (:class:`SignalSignError`);
4. the relations below, over windows of about one second (integrals and differences, not derivatives,
   so sensor noise averages out). Each relation gives a fitted factor; a unit error scales it by a unit
   factor (3.6, 57.3, 9.81, 1000) and a sign convention by -1. The set of signals whose unit (or sign)
   best explains every relation that the log excites is named (:class:`SignalUnitError`,
   :class:`SignalSignError`); part of a log in another unit is a :class:`UnitSwitchError`;
5. the range of each signal (:data:`RANGES`; the steering against the car's ``steer_max``, the axle forces
   against mu m g) (:class:`SignalRangeError`);
6. a relation off by a factor that no unit explains (:class:`PhysicsMismatchError`).

Relations (body frame, SI; window integrals ``I[.]``, differences ``D[.]``):

| relation | checks | holds because |
|---|---|---|
| ``I[a_y] = I[r v_x] + D[v_y]`` | r, v_x, a_y, v_y | kinematics of a rigid body (the accelerometer reads a_y = dv_y/dt + r v_x) |
| ``I[a_x] + I[r v_y] = D[v_x]`` | a_x, v_x | the same, longitudinal |
| ``D[psi] = I[r]`` | psi, r | the heading integrates the yaw rate |
| ``path length of X, Y = I[sqrt(v_x^2 + v_y^2)]`` | v_x against the INS position | |
| ``I[F_y,F] = (m l_r I[a_y] + I_zz D[r]) / L``, rear ``(m l_f I[a_y] - I_zz D[r]) / L`` | F_y per axle | Newton and Euler for the single track |
| ``m I[a_x] + I[F_drag] + I[F_y,F sin delta] = I[F_x,F] + I[F_x,R]`` | F_x per axle | Newton, longitudinal |
| ``I[delta] = I[L r / v_x + K a_y]`` (linear region) | delta | the steady-state steering of a car with understeer gradient K |

A relation is used only where the log excites it (a straight drive says nothing about the yaw rate's
unit) and where its fit is decisive (standard error below a quarter of the factor); the report of
:func:`check_log` says for each what it found. Tolerances (:data:`TOLERANCE`) are wide for the relations
that use the vehicle's parameters, whose values for the logged car may be off; unit factors are far
outside them.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lmpcc.data.log import LogValidationError
from lmpcc.vehicle.params import GRAVITY, PASSENGER_CAR, VehicleParams

__all__ = [
    "KIND",
    "MAX_DT",
    "MAX_GAP_SAMPLES",
    "MIN_DT",
    "MIN_LOG_ROWS",
    "MOVING_SPEED",
    "NAMES",
    "RANGES",
    "SI",
    "TOLERANCE",
    "UNITS",
    "LogTooShortError",
    "PhysicsMismatchError",
    "PlausibilityError",
    "SamplingError",
    "SignalRangeError",
    "SignalSignError",
    "SignalUnitError",
    "UnitSwitchError",
    "check_log",
    "check_sampling",
    "check_signals",
]

MIN_LOG_ROWS = 20
"""Fewest rows a log must have, and fewest with the car moving: one second at the controller's 20 Hz. The
mismatch targets are one-step errors and the smoother and the plausibility windows need a stretch of
motion; a log of a few rows carries no manoeuvre, and a fit on it fixes no hyperparameter."""

MIN_DT = 1e-4
"""Shortest median sampling interval [s] (10 kHz): finer than any vehicle data logger (time in s declared
as ms is 1000 x too fine)."""

MAX_DT = 0.5
"""Longest median sampling interval [s] (2 Hz): coarser cannot resolve a lane change (time in ms declared
as s samples every 10-50 "s")."""

MAX_GAP_SAMPLES = 2
"""Most samples a gap in time may miss (the interval may be at most this + 1.5 median intervals): like
consecutive NaN samples, a longer dropout would be filled with made-up rows."""

MOVING_SPEED = 1.0
"""v_x above which the car counts as moving [m/s]."""

KIND: dict[str, str] = {
    "t": "time", "vx": "speed", "vy": "speed", "r": "rate", "ax": "accel", "ay": "accel", "delta": "angle",
    "psi": "angle", "fx_front": "force", "fx_rear": "force", "fy_front": "force", "fy_rear": "force",
    "X": "length", "Y": "length",
}
"""The kind of each signal (its unit family)."""

UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
    "speed": {"m/s": 1.0, "km/h": 1.0 / 3.6},
    "rate": {"rad/s": 1.0, "deg/s": math.pi / 180.0},
    "accel": {"m/s^2": 1.0, "g": 9.80665},
    "angle": {"rad": 1.0, "deg": math.pi / 180.0},
    "force": {"N": 1.0, "kN": 1e3},
    "length": {"m": 1.0},
}
"""Allowed units per kind, with their factor to SI (the first is SI)."""

SI: dict[str, str] = {s: next(iter(UNITS[k])) for s, k in KIND.items()}
"""The SI unit of each signal."""

NAMES: dict[str, str] = {
    "t": "time t", "vx": "longitudinal velocity vx", "vy": "lateral velocity vy", "r": "yaw rate r",
    "ax": "longitudinal acceleration ax", "ay": "lateral acceleration ay", "delta": "steering angle delta",
    "psi": "heading psi", "fx_front": "front longitudinal force fx_front", "fx_rear": "rear longitudinal force fx_rear",
    "fy_front": "front lateral force fy_front", "fy_rear": "rear lateral force fy_rear", "X": "position X",
    "Y": "position Y",
}
"""What each signal is, for messages."""

RANGES: dict[str, tuple[float, str]] = {
    "vx": (70.0, "252 km/h, beyond a passenger car in a manoeuvre"),
    "vy": (30.0, "a sideslip beyond any skid"),
    "r": (5.0, "a car yaws at up to ~1 rad/s in handling and ~4 rad/s in a spin"),
    "ax": (20.0, "2 g; tyres give at most ~1.3 g"),
    "ay": (20.0, "2 g; tyres give at most ~1.3 g"),
}
"""Largest magnitude of the signals whose bound does not depend on the car [SI], with the reason. The
steering is bounded by the car's ``limits.steer_max`` (+ 0.02 rad of sensor error) and each axle force by
1.5 m g (an axle carries at most the car's weight, times a friction coefficient of at most 1.5)."""

TOLERANCE: dict[str, float] = {
    "lateral kinematics": 1.3, "lateral velocity": 2.0, "longitudinal kinematics": 1.5, "heading": 1.3,
    "position": 1.3, "front lateral force": 2.5, "rear lateral force": 2.5, "front longitudinal force": 3.0,
    "rear longitudinal force": 3.0, "steering": 3.0,
}
"""Largest factor by which each relation may be off and still hold (kinematics: sensor misalignment and the
roll of the body; forces and steering: the vehicle parameters of the logged car may differ from those
given)."""

UNIT_MATCH = math.log(2.0)
"""A relation explained by a unit must hold within a factor 2 with that unit's factor (tighter than the
tolerance of the steering and force relations: a steering-wheel angle, 15 x the road-wheel angle, is not
degrees, 57 x)."""

UNRELATED = 0.5
"""A relation whose two sides have a cosine below this over six or more windows does not hold at all: a dead
or stuck sensor, two columns swapped. Signals that obey a relation move together (a cosine near 1; the
steady-state steering, the loosest relation, stays well above 0.5 through a lane change)."""

DECISIVE = 0.25
"""A relation's fit counts when its standard error is below this fraction of the fitted factor."""

MAX_WRONG = 2
"""Most signals a unit (or sign) explanation may name at once."""

WINDOW = 0.5
"""Length of the windows the relations are integrated over [s] (at most a sixth of the log): long enough to
average sensor noise over 10 samples at 20 Hz, short enough that a lane change (0.3-0.7 Hz) does not
integrate to zero within one window."""


class PlausibilityError(LogValidationError):
    """A log's signals are physically implausible; the subclass says how, the message names the signal,
    what was found and what is allowed."""


class LogTooShortError(PlausibilityError):
    """Fewer than :data:`MIN_LOG_ROWS` rows."""


class SamplingError(PlausibilityError):
    """Time advances implausibly (too fine, too coarse, a gap that would be filled with made-up rows)."""


class SignalRangeError(PlausibilityError):
    """A signal outside what a passenger car does (or the car does not move)."""


class SignalUnitError(PlausibilityError):
    """A signal in another unit than the one declared (SI for a run log)."""


class UnitSwitchError(SignalUnitError):
    """A signal changes unit part way through the log."""


class SignalSignError(PlausibilityError):
    """A signal with the opposite sign convention (or a car driving backwards)."""


class PhysicsMismatchError(PlausibilityError):
    """A physical relation between the signals is off by a factor that no unit explains."""


# ------------------------------------------------------------------------------------------------------
@dataclass
class _Relation:
    name: str
    text: str
    exps: dict[str, int]
    k: float = math.nan
    se: float = math.inf
    n: int = 0
    fit: float = math.nan  # |cosine| between the two sides over the fitted windows (1: they move together)
    ratios: np.ndarray = field(default_factory=lambda: np.zeros(0))
    starts: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def decisive(self) -> bool:
        return self.n >= 3 and math.isfinite(self.k) and self.k != 0 and self.se < DECISIVE * abs(self.k)

    @property
    def band(self) -> float:
        return math.log(TOLERANCE[self.name])

    def summary(self) -> str:
        if self.n < 3:
            return f"not checked: the log excites it in {self.n} window(s)"
        if not self.decisive:
            return f"not decisive: factor {self.k:.3g} +- {self.se:.2g} over {self.n} windows"
        return f"factor {self.k:.3g} +- {self.se:.2g} over {self.n} windows (allowed 1/{TOLERANCE[self.name]:g} to " \
               f"{TOLERANCE[self.name]:g})"


class _Signals:
    """Finite copies of the signals and their window integrals."""

    def __init__(self, t: np.ndarray, sig: Mapping[str, np.ndarray | None]):
        self.t = t
        self.s: dict[str, np.ndarray] = {}
        for name, v in sig.items():
            if v is None:
                continue
            v = np.asarray(v, dtype=float)
            ok = np.isfinite(v)
            if ok.sum() < 2:
                continue
            self.s[name] = v if ok.all() else np.interp(t, t[ok], v[ok])
        duration = float(t[-1] - t[0])
        dt = float(np.median(np.diff(t)))
        self.width = max(min(WINDOW, duration / 6.0), 5 * dt)
        w = max(int(round(self.width / dt)), 2)
        step = max(w // 2, 1)
        self.a = np.arange(0, len(t) - w, step)
        self.b = self.a + w
        self.k_smooth = max(1, min(5, w // 4))

    def has(self, *names: str) -> bool:
        return all(n in self.s for n in names)

    def I(self, v: np.ndarray) -> np.ndarray:  # noqa: E743
        """Integral of ``v`` over each window: :meth:`D` of its running (trapezoidal) integral, so that a
        relation between a state and the integral of its rate holds exactly under the same smoothing."""
        return self.D(np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(self.t)))))

    def D(self, v: np.ndarray) -> np.ndarray:
        """Difference over each window of ``v`` averaged over a few samples at each end (the noise of a
        sensor averages out)."""
        k = self.k_smooth
        kernel = np.ones(2 * k + 1) / (2 * k + 1)
        padded = np.concatenate((np.full(k, v[0]), v, np.full(k, v[-1])))
        m = np.convolve(padded, kernel, mode="valid")
        return m[self.b] - m[self.a]


def _fit(rel: _Relation, y: np.ndarray, X: np.ndarray, thr_y: float, thr_x: float, starts: np.ndarray,
         select: np.ndarray | None = None) -> None:
    """Fit ``y = X b`` through the origin over the windows where y or the first regressor is excited (or
    those of ``select``), and set ``rel.k = b[0]`` with its standard error ``rel.se``. One regressor: the
    median of the per-window ratios y / x (robust to a burst of outliers, a kerb strike, a part of the log in
    another unit); more: least squares with one pass of trimming (windows beyond four robust standard
    deviations)."""
    X = X.reshape(len(y), -1)
    sel = ((np.abs(y) >= thr_y) | (np.abs(X[:, 0]) >= thr_x)) if select is None else select
    rel.n = int(sel.sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        rel.ratios = y[sel] / X[sel, 0]
    rel.starts = starts[sel]
    if rel.n < 3:
        return
    if X.shape[1] == 1:
        q = rel.ratios[np.isfinite(rel.ratios)]
        if q.size < 3:
            return
        k = float(np.median(q))
        rel.k, rel.se, rel.n = k, 1.4826 * 1.25 * float(np.median(np.abs(q - k))) / math.sqrt(q.size), int(q.size)
        rel.fit = _cosine(y[sel], X[sel, 0])
        return
    ys, Xs = y[sel], X[sel]
    p = Xs.shape[1]
    for attempt in range(2):
        b, *_ = np.linalg.lstsq(Xs, ys, rcond=None)
        res = ys - Xs @ b
        if attempt == 1:
            break
        mad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
        keep = np.abs(res) <= 4.0 * mad
        if mad == 0.0 or keep.all() or keep.sum() < p + 2:
            break
        ys, Xs = ys[keep], Xs[keep]
    dof = len(ys) - p
    gram = Xs.T @ Xs
    if dof < 1 or np.linalg.cond(gram) > 1e12:
        rel.n = len(ys)
        return
    cov = float(res @ res) / dof * np.linalg.inv(gram)
    rel.k, rel.se, rel.n = float(b[0]), float(math.sqrt(max(cov[0, 0], 0.0))), len(ys)
    rel.fit = _cosine(ys, Xs @ b)


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    """|cosine| between two vectors (0 when either is zero)."""
    na, nb = float(np.sqrt(a @ a)), float(np.sqrt(b @ b))
    return 0.0 if na == 0.0 or nb == 0.0 else abs(float(a @ b)) / (na * nb)


def _relations(S: _Signals, params: VehicleParams) -> list[_Relation]:
    s, W, t = S.s, S.width, S.t
    starts = t[S.a]
    rels: list[_Relation] = []
    if S.has("ay", "r", "vx", "vy"):
        lat = _Relation("lateral kinematics", "a_y = r v_x + dv_y/dt", {"ay": 1, "r": -1, "vx": -1})
        vyr = _Relation("lateral velocity", "a_y = r v_x + dv_y/dt (the dv_y/dt part)", {"ay": 1, "vy": -1})
        y = S.I(s["ay"])
        X = np.column_stack([S.I(s["r"] * s["vx"]), S.D(s["vy"])])
        _fit(lat, y, X, 0.5 * W, 0.5 * W, starts)
        _fit(vyr, y, X[:, ::-1], math.inf, 0.3, starts)  # windows where v_y changes by 0.3 m/s or more
        rels += [lat, vyr]
    if S.has("ax", "vx", "r", "vy"):
        lon = _Relation("longitudinal kinematics", "a_x = dv_x/dt - r v_y", {"ax": 1, "vx": -1})
        _fit(lon, S.I(s["ax"] + s["r"] * s["vy"]), S.D(s["vx"]), 0.3 * W, 0.3 * W, starts)
        rels.append(lon)
    if S.has("psi", "r") and np.ptp(s["psi"]) > 0:
        head = _Relation("heading", "dpsi/dt = r", {"psi": 1, "r": -1})
        _fit(head, S.D(np.unwrap(s["psi"])), S.I(s["r"]), 0.05 * W, 0.05 * W, starts)
        rels.append(head)
    if S.has("X", "Y", "vx", "vy") and (np.ptp(s["X"]) > 0 or np.ptp(s["Y"]) > 0):
        pos = _Relation("position", "the speed sqrt(v_x^2 + v_y^2) = the rate of the INS position X, Y", {"vx": 1})
        path = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(s["X"]), np.diff(s["Y"])))))
        _fit(pos, S.I(np.hypot(s["vx"], s["vy"])), path[S.b] - path[S.a], 1.0 * W, 1.0 * W, starts)
        rels.append(pos)
    if S.has("delta", "r", "vx", "ay"):
        steer = _Relation("steering", "delta = L r / v_x + K a_y (steady state)", {"delta": 1, "r": -1, "vx": 1})
        vx = s["vx"]
        linear = (vx > 5.0) & (np.abs(s["ay"]) < 0.5 * params.tyre.mu * GRAVITY)
        if "vy" in s:
            linear &= np.abs(s["vy"]) < 0.1 * np.abs(vx)
        ok_win = np.array([linear[a:b + 1].all() for a, b in zip(S.a, S.b)], dtype=bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            pred = np.where(vx > 1.0, params.L * s["r"] / np.where(vx > 1.0, vx, 1.0), 0.0) + params.understeer_gradient * s["ay"]
        y, x = S.I(s["delta"]), S.I(pred)
        y = np.where(ok_win, y, 0.0)
        x = np.where(ok_win, x, 0.0)
        _fit(steer, y, x, 0.005 * W, 0.005 * W, starts)
        rels.append(steer)
    return rels


def _force_relations(S: _Signals, params: VehicleParams, use_delta: bool) -> list[_Relation]:
    """The force balances per axle, a second stage: they compare the forces with the accelerations, the yaw
    rate and (for the cornering drag F_y,F sin(delta)) the steering angle that the kinematic relations of the
    first stage found in their units. (Their right-hand sides mix a_y with dr/dt and a_x with the drag, so a
    unit of a_y or a_x does not scale them by a clean factor.)"""
    s, W = S.s, S.width
    starts = S.t[S.a]
    rels: list[_Relation] = []
    m, lf, lr, L, izz = params.mass, params.l_f, params.l_r, params.L, params.yaw_inertia
    if S.has("ay", "r"):
        iay, dr = S.I(s["ay"]), S.D(s["r"])
        for axle, load, sign in (("front", lr, 1.0), ("rear", lf, -1.0)):
            name = f"fy_{axle}"
            if name not in s:
                continue
            rel = _Relation(f"{axle} lateral force", f"F_y,{axle[0].upper()} = (m l_{'r' if axle == 'front' else 'f'} a_y "
                            f"{'+' if sign > 0 else '-'} I_zz dr/dt) / L", {name: 1, "ay": -1})
            pred = (m * load * iay + sign * izz * dr) / L
            _fit(rel, S.I(s[name]), pred, 500.0 * W, 500.0 * W, starts)
            # fitted as measured / predicted: the factor of the force's unit over a_y's
            rels.append(rel)
    if S.has("ax", "vx", "fx_front", "fx_rear"):
        side = s["fy_front"] * np.sin(s["delta"]) if use_delta and S.has("delta", "fy_front") else 0.0 * s["vx"]
        drag = 0.5 * params.air_density * params.drag_area * s["vx"] * np.abs(s["vx"]) + \
            params.rolling_resistance * m * GRAVITY * np.tanh(s["vx"])
        inertial = m * S.I(s["ax"])
        y = inertial + S.I(drag + side)
        X = np.column_stack([S.I(s["fx_front"]), S.I(s["fx_rear"])])
        # only windows of real braking or acceleration (0.1 g): at a steady speed the balance is drag and
        # rolling resistance, whose bookkeeping in a logger's F_x (and the car's values) is not known
        strong = np.abs(inertial) >= 0.1 * m * GRAVITY * W
        for j, axle in enumerate(("front", "rear")):
            rel = _Relation(f"{axle} longitudinal force", "m a_x + F_drag + F_y,F sin(delta) = F_x,F + F_x,R",
                            {f"fx_{axle}": 1, "ax": -1})
            cols = X[:, [j, 1 - j]]
            if np.ptp(cols[:, 1]) == 0 and np.all(cols[:, 1] == 0):
                cols = cols[:, :1]
            # regress the measured force on the predicted one: y = X b means F_obs = F_true / b
            _fit(rel, y, cols, 0.0, 0.0, starts, select=strong)
            if math.isfinite(rel.k) and rel.k != 0:
                rel.k, rel.se = 1.0 / rel.k, rel.se / rel.k**2
            rel.ratios = np.zeros(0)  # two regressors: no per-window factor
            rels.append(rel)
    return rels


def _alternatives(sig: str, declared: str) -> dict[str, float]:
    """Apparent scale c (observed / true) of ``sig`` for each other unit it might really be in."""
    table = UNITS[KIND[sig]]
    return {u: table[declared] / f for u, f in table.items() if u != declared}


def _explain(rels: list[_Relation], values: Callable[[_Relation], float], candidates: dict[str, dict[str, float]]
             ) -> tuple[dict[str, str], float]:
    """The fewest signals (at most :data:`MAX_WRONG`) whose other units bring every relation's log factor
    ``values(rel)`` within its tolerance; ``({signal: unit}, 0)``, or ``({}, excess)`` when the declared
    units already do, or when no such set exists (then the relations are off for another reason)."""
    sigs = sorted({s for r in rels for s in r.exps if candidates.get(s)})

    def excess(assign: dict[str, tuple[str, float]]) -> float:
        total = 0.0
        for r in rels:
            pred = sum(e * math.log(assign[s][1]) for s, e in r.exps.items() if s in assign)
            # a unit must match closely (the factors are 3.6, 9.81, 57.3, 1000 apart), whatever the tolerance
            band = min(r.band, UNIT_MATCH) if any(s in assign for s in r.exps) else r.band
            total += max(0.0, abs(values(r) - pred) - band) ** 2
        return total

    if excess({}) == 0.0:
        return {}, 0.0
    for n in range(1, MAX_WRONG + 1):  # the fewest signals that leave every relation within its tolerance
        found = [(excess(a), a) for combo in itertools.combinations(sigs, n)
                 for a in (dict(zip(combo, units)) for units in itertools.product(*(candidates[s].items() for s in combo)))]
        exact = [(e, a) for e, a in found if e == 0.0]
        if exact:
            fit = min(exact, key=lambda ea: sum(abs(values(r) - sum(e * math.log(ea[1][s][1]) for s, e in r.exps.items()
                                                                    if s in ea[1])) for r in rels))
            return {s: u for s, (u, _) in fit[1].items()}, 0.0
    return {}, excess({})


def _flips(rels: list[_Relation]) -> list[str] | None:
    """The fewest signals whose sign flipped explain the relations fitted with a negative factor (None:
    no set of at most :data:`MAX_WRONG` does). ``rels`` are the relations whose magnitude holds (a factor of
    -0.03 is a broken relation, not a sign convention)."""
    neg = [r for r in rels if r.k < 0]
    if not neg:
        return []
    sigs = sorted({s for r in rels for s in r.exps if s != "vx"})
    for n in range(1, MAX_WRONG + 1):
        for combo in itertools.combinations(sigs, n):
            if all((sum(1 for s in combo if s in r.exps) % 2 == 1) == (r.k < 0) for r in rels):
                return list(combo)
    return None


# ------------------------------------------------------------------------------------------------------
def check_sampling(t: np.ndarray, *, where: str = "log", max_gap_samples: int = MAX_GAP_SAMPLES,
                   unit: str = "s", fix: Callable[[str, str], str] | None = None) -> float:
    """The median sampling interval of ``t`` [s] after checking it (:class:`SamplingError`): between
    :data:`MIN_DT` and :data:`MAX_DT`, with no gap longer than ``max_gap_samples`` missing samples.
    ``unit`` is the unit ``t`` was declared in (for the hint), ``fix(signal, unit)`` the advice."""
    fix = fix or _log_fix
    dt = np.diff(np.asarray(t, dtype=float))
    if dt.size == 0:
        return math.nan
    med = float(np.median(dt))
    factors = UNITS["time"]
    if not MIN_DT <= med <= MAX_DT:
        hint = ""
        for u, f in factors.items():
            scaled = med * f / factors[unit]
            if u != unit and MIN_DT <= scaled <= MAX_DT:
                hint = f"; that looks like {u} declared as {unit} ({scaled:g} s per row); {fix('t', u)}"
                break
        raise SamplingError(
            f"{where}: time t advances by {med:g} s per row (median): allowed {MIN_DT:g} to {MAX_DT:g} s "
            f"(vehicle loggers sample at 2 Hz to 10 kHz){hint}"
        )
    limit = (max_gap_samples + 1.5) * med
    gaps = np.flatnonzero(dt > limit)
    if gaps.size:
        k = int(gaps[np.argmax(dt[gaps])])
        raise SamplingError(
            f"{where}: time t jumps from {t[k]:.6g} to {t[k + 1]:.6g} s at row {k + 1}, a gap of {dt[k]:.4g} s "
            f"({int(round(dt[k] / med)) - 1} missing samples at {med:g} s; {gaps.size} gap(s) in all): at most "
            f"{max_gap_samples} missing samples allowed; a longer dropout would be filled with made-up rows, "
            "so split the log at the gap"
        )
    return med


def _log_fix(sig: str, unit: str) -> str:
    return f"a run log holds {SI[sig]}: convert the column (lmpcc import-log with units.{sig} = \"{unit}\")"


def _sym(sig: str) -> str:
    return NAMES[sig].split()[-1]


def check_signals(
    t: np.ndarray,
    signals: Mapping[str, np.ndarray | None],
    params: VehicleParams | None = None,
    *,
    where: str = "log",
    declared: Mapping[str, str] | None = None,
    labels: Mapping[str, str] | None = None,
    fix: Callable[[str, str], str] | None = None,
    flip: Callable[[str], str] | None = None,
    max_gap_samples: int = MAX_GAP_SAMPLES,
) -> dict[str, str]:
    """Check SI signal arrays of one log (module docstring) and return the report ``{check: finding}``.

    Args:
        t: time [s] per row.
        signals: ``vx, vy, r, ax, ay, delta, fx_front, fx_rear, fy_front, fy_rear`` and optionally
            ``X, Y, psi`` (None or constant: absent), in SI after the declared unit's conversion.
        params: the car (its mass, geometry, understeer gradient and steer_max); default the sedan.
        where: what the messages start with.
        declared: the unit each signal was declared in (default SI), for the unit each might really be in.
        labels: how messages name a signal (e.g. with its file column); default :data:`NAMES`.
        fix: ``fix(signal, unit)`` is the advice when ``signal`` looks like ``unit``.
        flip: ``flip(signal)`` is the advice when ``signal`` has the opposite sign.
        max_gap_samples: most samples a gap in ``t`` may miss.
    """
    params = VehicleParams() if params is None else params
    declared = {s: SI[s] for s in KIND} | dict(declared or {})
    fix = fix or _log_fix
    flip = flip or (lambda sig: "flip the sign of the column")
    label = {s: NAMES[s] for s in KIND} | dict(labels or {})
    t = np.asarray(t, dtype=float)
    n = len(t)
    report: dict[str, str] = {}
    if n < MIN_LOG_ROWS:
        raise LogTooShortError(
            f"{where}: the log has {n} row(s): at least {MIN_LOG_ROWS} are needed (one second at 20 Hz: the targets, "
            "the state smoother and these checks need a stretch of driving)"
        )
    med = check_sampling(t, where=where, max_gap_samples=max_gap_samples, unit=declared["t"], fix=fix)
    report["sampling"] = f"median interval {med:g} s, no gap"
    _check_driving_forward(np.asarray(signals["vx"], dtype=float), n, where, label, flip)
    S = _Signals(t, signals)
    candidates = {s: _alternatives(s, declared[s]) for s in KIND if s in S.s and s != "t"}
    rels = _relations(S, params)  # first the kinematics, then the forces against the signals it verified
    _diagnose(rels, S, candidates, where, label, declared, fix, flip)
    steer = next((r for r in rels if r.name == "steering"), None)
    rels += _force_relations(S, params, use_delta=steer is not None and steer.decisive)
    for r in rels:
        report[r.name] = r.summary()
    _diagnose(rels, S, candidates, where, label, declared, fix, flip)
    used = [r for r in rels if r.decisive]
    _check_ranges(S, params, where, label, declared, fix)
    _check_relation_fits(rels, used, where, label)
    return report


def _check_driving_forward(vx: np.ndarray, n: int, where: str, label: Mapping[str, str],
                           flip: Callable[[str], str]) -> None:
    """Enough rows of driving (|vx| above :data:`MOVING_SPEED`), and forwards."""
    moving = int(np.sum(np.abs(vx[np.isfinite(vx)]) > MOVING_SPEED))
    if moving < MIN_LOG_ROWS:
        raise SignalRangeError(
            f"{where}: {label['vx']}: |vx| > {MOVING_SPEED:g} m/s in {moving} of {n} rows: at least {MIN_LOG_ROWS} "
            "rows of driving needed (a standing car has no slip to learn from)"
        )
    forward = float(np.nanmedian(vx))
    if forward < 0:
        raise SignalSignError(
            f"{where}: {label['vx']} is negative in {int(np.sum(vx < 0))} of {n} rows (median {forward:.3g} "
            f"{SI['vx']}): allowed vx > 0, the models describe a car driving forward; {flip('vx')}"
        )


def _check_relation_fits(rels: list[_Relation], used: list[_Relation], where: str,
                         label: Mapping[str, str]) -> None:
    """Each relation's two sides move together (else a dead, stuck or foreign signal), and each decisive
    relation in ``used`` holds within its :data:`TOLERANCE` factor."""
    for r in rels:
        if r.n >= 6 and math.isfinite(r.fit) and r.fit < UNRELATED:
            raise PhysicsMismatchError(
                f"{where}: {r.text} does not hold: over {r.n} windows its two sides are unrelated (cosine {r.fit:.2f}, "
                f"allowed >= {UNRELATED:g}); one of {', '.join(label[s] for s in r.exps)} is dead, stuck or another "
                "signal (a wrong column?)"
            )
    for r in used:
        f = abs(r.k)
        if not 1.0 / TOLERANCE[r.name] <= f <= TOLERANCE[r.name]:
            raise PhysicsMismatchError(
                f"{where}: {r.text} is off by a factor {f:.3g} +- {r.se:.2g} over {r.n} windows, which no unit of "
                f"{', '.join(label[s] for s in r.exps)} explains: allowed 1/{TOLERANCE[r.name]:g} to "
                f"{TOLERANCE[r.name]:g} (a wrong column, a wrong vehicle, or a sensor fault?"
                f"{' a steering-wheel angle instead of the road-wheel angle?' if r.name == 'steering' else ''})"
            )


def _diagnose(rels: list[_Relation], S: _Signals, candidates: dict[str, dict[str, float]], where: str,
              label: Mapping[str, str], declared: Mapping[str, str], fix: Callable[[str, str], str],
              flip: Callable[[str], str]) -> None:
    """Name the signals the relations accuse: a unit that changes part way (from the factors per window),
    a sign convention or a unit (from the decisive relations over the whole log)."""
    _check_switch(rels, S, candidates, where, label, declared, fix)
    used = [r for r in rels if r.decisive]
    units, _ = _explain(used, lambda r: math.log(abs(r.k)), candidates)

    def holds(r: _Relation) -> bool:  # its magnitude, with the units found, within the tolerance
        pred = sum(e * math.log(candidates[s][units[s]]) for s, e in r.exps.items() if s in units)
        return abs(math.log(abs(r.k)) - pred) <= r.band

    flips = _flips([r for r in used if holds(r)])
    if flips is None:
        bad = [r for r in used if r.k < 0]
        raise SignalSignError(
            f"{where}: the signs of the signals contradict each other: "
            f"{'; '.join(f'{r.text} holds with a factor {r.k:.3g}' for r in bad)} (no sign convention of at most "
            f"{MAX_WRONG} signals explains it): allowed a positive factor"
        )
    if flips:
        evidence = "; ".join(f"{r.text} holds with a factor {r.k:.3g}" for r in used if any(s in r.exps for s in flips))
        names = " and ".join(label[s] for s in flips)
        raise SignalSignError(
            f"{where}: {names} {'has' if len(flips) == 1 else 'have'} the opposite sign convention: {evidence} "
            f"(allowed: a positive factor, ISO 8855 axes: x forward, y left, z up); "
            f"{'; '.join(flip(s) for s in flips)}"
        )
    if units:
        raise _unit_error(units, used, S, where, label, declared, fix)


def _check_switch(rels: list[_Relation], S: _Signals, candidates: dict[str, dict[str, float]], where: str,
                  label: Mapping[str, str], declared: Mapping[str, str], fix: Callable[[str, str], str]) -> None:
    """A relation whose per-window factor jumps by a unit factor part way and stays: a unit switch."""
    for r in rels:
        lr = np.log(np.abs(r.ratios[np.isfinite(r.ratios) & (r.ratios != 0)]))
        starts = r.starts[np.isfinite(r.ratios) & (r.ratios != 0)]
        if lr.size < 6:
            continue
        best = None
        for j in range(3, lr.size - 2):  # at least three windows on each side
            a, b = np.median(lr[:j]), np.median(lr[j:])
            spread = max(np.median(np.abs(lr[:j] - a)), np.median(np.abs(lr[j:] - b)))
            jump = b - a
            # a switch: one part of the log holds the relation, the other is off by a unit factor
            right = abs(a) <= r.band or abs(b) <= r.band
            if right and abs(jump) > 1.0 and spread < 0.15 and (best is None or abs(jump) > abs(best[1])):
                best = (j, jump)
        if best is None:
            continue
        j, jump = best
        for s, e in r.exps.items():
            for u, c in candidates.get(s, {}).items():
                if abs(jump - e * math.log(c)) < 0.2:
                    raise UnitSwitchError(
                        f"{where}: {label[s]} switches unit near t = {starts[j]:.3g} s: {r.text} holds before and is off "
                        f"by {math.exp(abs(jump)):.3g} after (the {u} factor): allowed one unit throughout "
                        f"({declared[s]} declared); split or convert the log"
                    )


def _unit_error(units: dict[str, str], rels: list[_Relation], S: _Signals, where: str, label: Mapping[str, str],
                declared: Mapping[str, str], fix: Callable[[str, str], str]) -> SignalUnitError:
    parts = []
    for s, u in units.items():
        c = _alternatives(s, declared[s])[u]
        peak = float(np.max(np.abs(S.s[s]))) / UNITS[KIND[s]][declared[s]]
        evidence = [r for r in rels if s in r.exps]
        ev = "; ".join(f"{r.text} is off by a factor {abs(r.k):.3g} over {r.n} windows" for r in evidence)
        parts.append(
            f"{label[s]} looks like {u}, not {declared[s]}: |{_sym(s)}|max = {peak:.3g} {declared[s]}, but the other "
            f"signals give |{_sym(s)}|max = {peak / c:.3g} {declared[s]} ({ev}); {fix(s, u)}"
        )
    return SignalUnitError(f"{where}: " + "; ".join(parts))


def _check_ranges(S: _Signals, params: VehicleParams, where: str, label: Mapping[str, str],
                  declared: Mapping[str, str], fix: Callable[[str, str], str]) -> None:
    steer = params.limits.steer_max + 0.02
    fmax = 1.5 * params.mass * GRAVITY
    bounds = {s: (lim, why) for s, (lim, why) in RANGES.items()}
    bounds["delta"] = (steer, f"the car's steer_max {params.limits.steer_max:g} rad + 0.02 rad of sensor error; "
                              "the road-wheel angle, not the steering-wheel angle")
    for s in ("fx_front", "fx_rear", "fy_front", "fy_rear"):
        bounds[s] = (fmax, f"1.5 m g of a {params.mass:g} kg car")
    for s, (lim, why) in bounds.items():
        if s not in S.s:
            continue
        v = S.s[s]
        k = int(np.argmax(np.abs(v)))
        if abs(v[k]) <= lim:
            continue
        to_decl = UNITS[KIND[s]][declared[s]]
        hint = ""
        for u, c in _alternatives(s, declared[s]).items():
            if c > 1 and np.max(np.abs(v)) / c <= lim:
                hint = f"; {fix(s, u)} if it is in {u}"
                break
        raise SignalRangeError(
            f"{where}: {label[s]} reaches {v[k] / to_decl:.4g} {declared[s]} at t = {S.t[k]:.4g} s: allowed "
            f"|{_sym(s)}| <= {lim / to_decl:.4g} {declared[s]} ({why}){hint}"
        )


def check_log(
    frame: Any,
    params: VehicleParams | None = None,
    *,
    where: str = "log",
    prefix: str = "meas_",
    **kwargs: Any,
) -> dict[str, str]:
    """:func:`check_signals` on a run-log frame's ``<prefix>*`` columns (``meas_`` by default, ``true_`` for
    the plant's truth); ``X``, ``Y``, ``psi`` that are 0 throughout count as absent (an imported log without
    a pose). Returns the report, raises a :class:`PlausibilityError` subclass."""
    sig: dict[str, np.ndarray | None] = {}
    for s in KIND:
        if s == "t":
            continue
        col = prefix + s
        sig[s] = frame[col].to_numpy(dtype=float) if col in frame.columns else None
        if s in ("X", "Y", "psi") and sig[s] is not None and not np.any(sig[s][np.isfinite(sig[s])]):
            sig[s] = None
    missing = [s for s in ("vx", "vy", "r", "ax", "ay") if sig.get(s) is None or not np.isfinite(sig[s]).any()]
    if missing:
        raise PlausibilityError(f"{where}: column(s) {', '.join(prefix + s for s in missing)} hold no values")
    return check_signals(frame["t"].to_numpy(dtype=float), sig, params, where=where, **kwargs)
