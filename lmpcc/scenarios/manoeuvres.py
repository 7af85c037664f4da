"""Model-check manoeuvres: steady-state circular driving and step steer (input programmes).

These describe *what* to drive; :mod:`lmpcc.study.compare_models` drives them on the nominal
model and on the plants.

- Steady-state circular driving (after ISO 4138). A sequence of :class:`SteadyStateTarget` operating
  points, each with speed v, yaw rate r, lateral acceleration a_y = v r and radius R = v / r:

  * :class:`ConstantSpeedCircle`: constant v, increasing a_y (the radius shrinks);
  * :class:`ConstantRadiusCircle`: constant R, increasing a_y (the speed rises, v = sqrt(a_y R)).

  A closed-loop driver holds each point for ``hold_time`` seconds and averages the last
  ``average_time`` seconds.
- :class:`StepSteer` (after ISO 7401): straight driving at constant speed, then the road-wheel angle
  ramps from 0 to ``amplitude`` in ``ramp_time`` seconds starting at ``t_step``, and is held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lmpcc.config import check_range
from lmpcc.vehicle.params import GRAVITY

__all__ = ["ConstantRadiusCircle", "ConstantSpeedCircle", "SteadyStateTarget", "StepSteer"]


@dataclass(frozen=True)
class SteadyStateTarget:
    """One steady-state operating point: speed v [m/s] and lateral acceleration a_y [m/s^2] (> 0: left)."""

    speed: float
    ay: float

    def __post_init__(self) -> None:
        check_range("SteadyStateTarget", "speed", self.speed, 0.0, 100.0, unit="m/s")
        check_range("SteadyStateTarget", "ay", self.ay, 0.0, 3.0 * GRAVITY, unit="m/s^2")

    @property
    def yaw_rate(self) -> float:
        """r = a_y / v [rad/s]."""
        return self.ay / self.speed

    @property
    def radius(self) -> float:
        """R = v^2 / a_y [m]."""
        return self.speed**2 / self.ay

    @property
    def ay_g(self) -> float:
        """a_y in units of g [-]."""
        return self.ay / GRAVITY


def _check_hold(owner: str, hold_time: float, average_time: float) -> None:
    check_range(owner, "hold_time", hold_time, 0.0, 600.0, unit="s")
    check_range(owner, "average_time", average_time, 0.0, hold_time, high_open=False, unit="s")


def _check_ays(owner: str, ays: tuple[float, ...]) -> None:
    if len(ays) == 0:
        raise ValueError(f"{owner}.ay_targets = () is invalid: give at least one lateral acceleration")
    for i, a in enumerate(ays):
        check_range(owner, f"ay_targets[{i}]", a, 0.0, 3.0 * GRAVITY, unit="m/s^2")
    if any(b <= a for a, b in zip(ays, ays[1:])):
        raise ValueError(f"{owner}.ay_targets = {ays!r} is invalid: must be strictly increasing")


def _ladder(mu: float, step_g: float, max_fraction: float) -> tuple[float, ...]:
    check_range("ladder", "mu", mu, 0.0, 2.0, high_open=False)
    check_range("ladder", "step_g", step_g, 0.0, 1.0, high_open=False)
    check_range("ladder", "max_fraction", max_fraction, 0.0, 1.5, high_open=False)
    top = max_fraction * mu
    n = int(math.floor(top / step_g + 1e-9))
    return tuple(GRAVITY * step_g * k for k in range(1, max(n, 1) + 1))


@dataclass(frozen=True)
class ConstantSpeedCircle:
    """Steady-state circle at constant speed with increasing lateral acceleration.

    Attributes:
        speed: v [m/s].
        ay_targets: lateral accelerations to hold, strictly increasing [m/s^2].
        hold_time: time at each level before moving on [s].
        average_time: the steady values are averaged over the last ``average_time`` of each hold [s].
    """

    speed: float
    ay_targets: tuple[float, ...]
    hold_time: float = 3.0
    average_time: float = 0.5

    def __post_init__(self) -> None:
        o = "ConstantSpeedCircle"
        check_range(o, "speed", self.speed, 0.0, 100.0, unit="m/s")
        _check_ays(o, tuple(self.ay_targets))
        _check_hold(o, self.hold_time, self.average_time)

    @classmethod
    def up_to_limit(
        cls, speed: float, mu: float = 1.0, *, step_g: float = 0.1, max_fraction: float = 1.0, **kwargs: Any
    ) -> ConstantSpeedCircle:
        """Levels step_g*g, 2 step_g*g, ... up to max_fraction * mu * g (the closed loop finds the real limit)."""
        return cls(speed, _ladder(mu, step_g, max_fraction), **kwargs)

    def targets(self) -> tuple[SteadyStateTarget, ...]:
        """The operating points in driving order."""
        return tuple(SteadyStateTarget(self.speed, a) for a in self.ay_targets)


@dataclass(frozen=True)
class ConstantRadiusCircle:
    """Steady-state circle of constant radius; the speed rises with the lateral acceleration.

    Attributes:
        radius: R [m].
        ay_targets: lateral accelerations, strictly increasing [m/s^2]; v = sqrt(a_y R).
        hold_time, average_time: as in :class:`ConstantSpeedCircle` [s].
    """

    radius: float
    ay_targets: tuple[float, ...]
    hold_time: float = 4.0
    average_time: float = 0.5

    def __post_init__(self) -> None:
        o = "ConstantRadiusCircle"
        check_range(o, "radius", self.radius, 1.0, 1e4, unit="m")
        _check_ays(o, tuple(self.ay_targets))
        _check_hold(o, self.hold_time, self.average_time)

    @classmethod
    def up_to_limit(
        cls, radius: float, mu: float = 1.0, *, step_g: float = 0.1, max_fraction: float = 1.0, **kwargs: Any
    ) -> ConstantRadiusCircle:
        """Levels step_g*g ... max_fraction * mu * g on a circle of ``radius`` [m]."""
        return cls(radius, _ladder(mu, step_g, max_fraction), **kwargs)

    def targets(self) -> tuple[SteadyStateTarget, ...]:
        """The operating points in driving order."""
        return tuple(SteadyStateTarget(math.sqrt(a * self.radius), a) for a in self.ay_targets)


@dataclass(frozen=True)
class StepSteer:
    """Step steer at constant speed.

    Attributes:
        speed: v [m/s], held by the longitudinal controller.
        amplitude: final road-wheel angle [rad] (> 0 steers left).
        t_step: start of the steering ramp [s].
        ramp_time: duration of the ramp from 0 to ``amplitude`` [s] (ISO 7401: as fast as possible,
            0.05-0.15 s).
        duration: total length of the manoeuvre [s].
    """

    speed: float
    amplitude: float
    t_step: float = 0.5
    ramp_time: float = 0.1
    duration: float = 3.0

    def __post_init__(self) -> None:
        o = "StepSteer"
        check_range(o, "speed", self.speed, 0.0, 100.0, unit="m/s")
        check_range(o, "amplitude", self.amplitude, -1.0, 1.0, unit="rad")
        if self.amplitude == 0.0:
            raise ValueError(f"{o}.amplitude = 0.0 is invalid: a step steer needs a non-zero angle")
        check_range(o, "t_step", self.t_step, 0.0, 60.0, low_open=False, unit="s")
        check_range(o, "ramp_time", self.ramp_time, 0.0, 2.0, unit="s")
        check_range(o, "duration", self.duration, self.t_step + self.ramp_time, 600.0, unit="s")

    def steer(self, t: Any) -> Any:
        """Road-wheel angle programme delta(t) [rad] (vectorised over t [s])."""
        frac = np.clip((np.asarray(t, dtype=float) - self.t_step) / self.ramp_time, 0.0, 1.0)
        out = self.amplitude * frac
        return float(out) if np.ndim(out) == 0 else out

    @property
    def t_half(self) -> float:
        """Time at which the steering reaches half its amplitude [s] (ISO 7401's time origin)."""
        return self.t_step + 0.5 * self.ramp_time

    def times(self, dt: float) -> np.ndarray:
        """Sample times 0, dt, ..., duration [s]."""
        check_range("StepSteer.times", "dt", dt, 0.0, self.duration, high_open=False, unit="s")
        n = int(round(self.duration / dt))
        return np.arange(n + 1) * dt
