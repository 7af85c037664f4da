"""The plant interface shared by every simulated car, and the data that crosses it.

A plant is the "real car" of a closed-loop run. The controller sends an :class:`ActuatorCommand` at its own
sampling time; the plant holds it (zero-order hold), applies its own actuator lags and limits, integrates
at its internal step and returns a :class:`Measurement` -- noisy sensor values, never the true state.
:meth:`Plant.true_state` gives the truth for logging and evaluation only.

Failures. A plant whose state becomes non-finite, diverges (speed or yaw rate beyond physical bounds) or
spins (|beta| above a configurable threshold) raises :class:`PlantFailure`. The exception carries the
simulated time ``t`` of the first failing internal step, a ``reason`` (``"non-finite state"``,
``"spin"``, ``"divergence"`` or ``"model failure"``) with details, and ``state``, a dict of the named
state values at that step. The closed loop (:func:`lmpcc.control.closed_loop.run`) turns it into a
failed run with status ``loss_of_control``. After a failure the plant refuses further steps (it raises
the same failure again) until :meth:`Plant.reset`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "SIGNALS",
    "ActuatorCommand",
    "Measurement",
    "Plant",
    "PlantFailure",
    "PlantInitialState",
    "PlantTruth",
    "SensedPlant",
    "check_command",
    "check_dt",
    "find_failure",
]

SIGNALS: tuple[str, ...] = (
    "X", "Y", "psi", "vx", "vy", "r", "ax", "ay", "delta", "fx_front", "fx_rear", "fy_front", "fy_rear",
)
"""Measured signals, in :class:`Measurement` field order (after ``t``)."""


@dataclass(frozen=True)
class ActuatorCommand:
    """What the controller asks for, held constant over one controller step.

    Attributes:
        delta: road-wheel angle [rad] (positive to the left).
        fx_front: front-axle longitudinal force [N] (negative brakes).
        fx_rear: rear-axle longitudinal force [N] (positive drives, negative brakes).
    """

    delta: float
    fx_front: float
    fx_rear: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (float(self.delta), float(self.fx_front), float(self.fx_rear))


def check_command(command: Any, where: str) -> tuple[float, float, float]:
    """``(delta, fx_front, fx_rear)`` of an ActuatorCommand (or 3-sequence); ValueError if not finite."""
    if isinstance(command, ActuatorCommand):
        values = command.as_tuple()
    else:
        try:
            values = tuple(float(v) for v in command)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: command = {command!r} is invalid: expected an ActuatorCommand") from None
        if len(values) != 3:
            raise ValueError(f"{where}: command = {command!r} is invalid: expected (delta, fx_front, fx_rear)")
    for name, v in zip(("delta", "fx_front", "fx_rear"), values):
        if not math.isfinite(v):
            raise ValueError(f"{where}: command.{name} = {v!r} is invalid: expected a finite number")
    return values  # type: ignore[return-value]


def check_dt(dt: Any, where: str) -> float:
    """A positive finite step length [s] (at most 10 s), else ValueError."""
    try:
        h = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: dt = {dt!r} is invalid: expected a number of seconds") from None
    if not (math.isfinite(h) and 0.0 < h <= 10.0):
        raise ValueError(f"{where}: dt = {dt!r} is invalid: allowed range (0, 10] s")
    return h


@dataclass(frozen=True)
class Measurement:
    """Sensor values at time ``t`` (noisy per the plant's sensor configuration); SI units.

    Attributes:
        t: plant time [s].
        X, Y: CG position [m]; psi: heading [rad].
        vx, vy: body-frame velocities [m/s] (v_y emulates a state estimator's output).
        r: yaw rate [rad/s].
        ax, ay: body-frame accelerations at the CG (accelerometer) [m/s^2].
        delta: road-wheel angle [rad].
        fx_front, fx_rear: axle longitudinal tyre forces [N] (force-sensing wheel bearings).
        fy_front, fy_rear: axle lateral tyre forces [N] (force-sensing wheel bearings).
    """

    t: float
    X: float
    Y: float
    psi: float
    vx: float
    vy: float
    r: float
    ax: float
    ay: float
    delta: float
    fx_front: float
    fx_rear: float
    fy_front: float
    fy_rear: float

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_mapping(cls, t: float, values: Mapping[str, float]) -> Measurement:
        return cls(t=float(t), **{n: float(values[n]) for n in SIGNALS})


@dataclass(frozen=True)
class PlantInitialState:
    """Initial condition of a plant run (anything not given is at rest relative to the car).

    Attributes:
        X, Y, psi: pose [m, m, rad].
        vx, vy, r: body-frame velocities [m/s, m/s, rad/s].
        delta: initial road-wheel angle [rad].
        fx_front, fx_rear: initial axle longitudinal forces [N]; ``fx_rear = None`` means the drive force
            that balances drag and rolling resistance at ``vx`` (the car cruises).
    """

    X: float = 0.0
    Y: float = 0.0
    psi: float = 0.0
    vx: float = 20.0
    vy: float = 0.0
    r: float = 0.0
    delta: float = 0.0
    fx_front: float = 0.0
    fx_rear: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            try:
                ok = math.isfinite(float(v))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"PlantInitialState.{f.name} = {v!r} is invalid: expected a finite number")
        if not (0.0 <= float(self.vx) <= 100.0):
            raise ValueError(f"PlantInitialState.vx = {self.vx!r} is invalid: allowed range [0, 100] m/s")


class PlantFailure(RuntimeError):
    """The simulated car left the domain where its model means anything (spin, NaN, divergence).

    Attributes:
        t: simulated time of the first failing internal step [s].
        reason: short cause with details, e.g. ``"spin: |beta| = 0.41 rad > 0.35 rad"``.
        state: named state values at that step (``X, Y, psi, vx, vy, r, ...``, plus ``beta``).
    """

    def __init__(self, t: float, reason: str, state: Mapping[str, float]):
        self.t = float(t)
        self.reason = str(reason)
        self.state = dict(state)
        shown = ", ".join(
            f"{k}={self.state[k]:.4g}" for k in ("X", "Y", "psi", "vx", "vy", "r", "beta") if k in self.state
        )
        super().__init__(f"plant failure at t = {self.t:.4f} s: {self.reason} [{shown}]")


@dataclass(frozen=True)
class PlantTruth:
    """Noise-free state and derived quantities of a plant at time ``t``.

    The first fields mirror :class:`Measurement`; ``beta = atan2(v_y, v_x)``. Per-wheel tuples are in
    (front-left, front-right, rear-left, rear-right) order and in the wheel frames; ``command`` is the
    command being held and ``state`` the plant's full state vector (its layout is plant-specific).
    """

    t: float
    X: float
    Y: float
    psi: float
    vx: float
    vy: float
    r: float
    ax: float
    ay: float
    delta: float
    fx_front: float
    fx_rear: float
    fy_front: float
    fy_rear: float
    beta: float
    fz: tuple[float, float, float, float]
    kappa: tuple[float, float, float, float]
    alpha: tuple[float, float, float, float]
    fx_wheel: tuple[float, float, float, float]
    fy_wheel: tuple[float, float, float, float]
    omega: tuple[float, float, float, float]
    command: tuple[float, float, float]
    state: np.ndarray

    def signals(self) -> dict[str, float]:
        """The Measurement-named true signals."""
        return {n: float(getattr(self, n)) for n in SIGNALS}


def find_failure(
    vx: np.ndarray,
    vy: np.ndarray,
    r: np.ndarray,
    finite: np.ndarray,
    wheel_speed: np.ndarray,
    *,
    spin_beta: float,
    spin_check_speed: float,
    max_yaw_rate: float,
    max_speed: float,
) -> tuple[int, str] | None:
    """Index and reason of the first failing sample of a trajectory, or None.

    ``finite`` flags samples whose whole state is finite; ``wheel_speed`` is the largest wheel surface
    speed per sample [m/s]. Non-finite beats divergence beats spin when several hold at once.
    """
    with np.errstate(all="ignore"):
        speed = np.hypot(vx, vy)
        beta = np.arctan2(vy, vx)
        spin = (speed > spin_check_speed) & (np.abs(beta) > spin_beta)
        diverge = (np.abs(r) > max_yaw_rate) | (np.maximum(np.abs(vx), np.abs(vy)) > max_speed) | (
            wheel_speed > max_speed
        )
    bad = ~finite | spin | diverge
    if not np.any(bad):
        return None
    k = int(np.argmax(bad))
    if not finite[k]:
        return k, "non-finite state"
    if diverge[k]:
        return k, (
            f"divergence: |r| = {abs(r[k]):.3g} rad/s (max {max_yaw_rate:g}), speed "
            f"{max(abs(vx[k]), abs(vy[k])):.3g} m/s, wheel surface speed {wheel_speed[k]:.3g} m/s "
            f"(max {max_speed:g})"
        )
    return k, f"spin: |beta| = {abs(beta[k]):.3f} rad > {spin_beta:g} rad"


class SensedPlant:
    """Sensor read-out shared by the simulated plants.

    A subclass keeps its time in ``_t``, its :class:`~lmpcc.sim.sensors.Sensors` in ``sensors``, sets
    ``_truth = None`` after every state change and implements ``_evaluate_truth() -> PlantTruth``; the
    truth is then computed at most once per state, however often it is read.
    """

    def measure(self) -> Measurement:
        """Sensor values at the current time (a fresh noise draw)."""
        return self.sensors.noisy(self._t, self.true_state().signals())

    def true_state(self) -> PlantTruth:
        """Noise-free state, forces and slips at the current time."""
        if self._truth is None:
            self._truth = self._evaluate_truth()
        return self._truth


@runtime_checkable
class Plant(Protocol):
    """What the closed loop needs from a simulated car.

    ``params`` is the :class:`~lmpcc.vehicle.params.VehicleParams` an MPC should be set to for this car
    (footprint, mass, geometry); ``name`` identifies the plant in logs.
    """

    name: str
    params: Any

    @property
    def time(self) -> float:
        """Current simulated time [s]."""
        ...

    def reset(self, x0: PlantInitialState | None = None, seed: int | None = None) -> Measurement:
        """Start a new run at ``x0`` (default: straight at 20 m/s); re-seeds the sensor noise."""
        ...

    def step(self, command: ActuatorCommand, dt: float) -> Measurement:
        """Hold ``command`` for ``dt`` seconds, integrating internally; return the new measurement."""
        ...

    def measure(self) -> Measurement:
        """The measurement at the current time (fresh noise draw)."""
        ...

    def true_state(self) -> Any:
        """The noise-free truth (attributes named like :class:`Measurement`'s, plus more)."""
        ...
