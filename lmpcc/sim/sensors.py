"""Sensor model: Gaussian noise, bias and sparse outliers per channel, seeded and reproducible.

Each measured signal s (the :data:`lmpcc.sim.plant.SIGNALS`) is reported as::

    s_meas = s_true + bias + sigma n + o,     n ~ N(0, 1)
    o = +-U(outlier_min, outlier_max) sigma with probability outlier_prob (random sign), else 0

independently per channel and per sample. With sigma = 0 and bias = 0 the channel is exact (outliers scale
with sigma, so they vanish too); :meth:`SensorParams.noise_free` gives all channels exact.

Defaults (``shared/reference/vehicle-mpcc.md`` §5): F_y,F and F_y,R sigma 150 N (force-sensing bearings),
r 0.005 rad/s, v_x and v_y 0.05 m/s (v_y emulates an estimator: plant v_y plus noise), each with 5 %
outliers of +-(5-15) sigma. §5 gives no values for the other channels; the defaults here are a 0.05 m/s^2
accelerometer without outliers and exact pose, steering angle and longitudinal forces.

The random stream is a ``numpy.random.Generator`` (PCG64) seeded from :attr:`SensorParams.seed` (or the
seed given to :meth:`Sensors.reset`), so a run is reproducible draw for draw.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np

from lmpcc.config import check_range
from lmpcc.sim.plant import SIGNALS, Measurement

__all__ = ["ChannelNoise", "SensorParams", "Sensors"]


@dataclass(frozen=True)
class ChannelNoise:
    """Noise of one sensor channel (units of the signal).

    Attributes:
        sigma: standard deviation of the Gaussian noise (>= 0).
        bias: constant offset.
        outlier_prob: probability that a sample carries an outlier, in [0, 1).
        outlier_min, outlier_max: outlier magnitude range in units of sigma (uniform, random sign).
    """

    sigma: float = 0.0
    bias: float = 0.0
    outlier_prob: float = 0.0
    outlier_min: float = 5.0
    outlier_max: float = 15.0

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "sigma", self.sigma, 0.0, low_open=False)
        check_range(o, "bias", self.bias)
        check_range(o, "outlier_prob", self.outlier_prob, 0.0, 1.0, low_open=False)
        check_range(o, "outlier_min", self.outlier_min, 0.0, 1e3, low_open=False)
        check_range(o, "outlier_max", self.outlier_max, 0.0, 1e3, low_open=False)
        if self.outlier_max < self.outlier_min:
            raise ValueError(
                f"{o}.outlier_max = {self.outlier_max!r} is invalid: must be >= outlier_min = {self.outlier_min!r}"
            )


def _ch(sigma: float, outlier_prob: float = 0.0) -> ChannelNoise:
    return ChannelNoise(sigma=sigma, outlier_prob=outlier_prob)


@dataclass(frozen=True)
class SensorParams:
    """Noise of every measured signal, and the seed of the noise stream (module docstring)."""

    X: ChannelNoise = field(default_factory=ChannelNoise)
    Y: ChannelNoise = field(default_factory=ChannelNoise)
    psi: ChannelNoise = field(default_factory=ChannelNoise)
    vx: ChannelNoise = field(default_factory=lambda: _ch(0.05, 0.05))
    vy: ChannelNoise = field(default_factory=lambda: _ch(0.05, 0.05))
    r: ChannelNoise = field(default_factory=lambda: _ch(0.005, 0.05))
    ax: ChannelNoise = field(default_factory=lambda: _ch(0.05))
    ay: ChannelNoise = field(default_factory=lambda: _ch(0.05))
    delta: ChannelNoise = field(default_factory=ChannelNoise)
    fx_front: ChannelNoise = field(default_factory=ChannelNoise)
    fx_rear: ChannelNoise = field(default_factory=ChannelNoise)
    fy_front: ChannelNoise = field(default_factory=lambda: _ch(150.0, 0.05))
    fy_rear: ChannelNoise = field(default_factory=lambda: _ch(150.0, 0.05))
    seed: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "seed":
                continue
            if not isinstance(getattr(self, f.name), ChannelNoise):
                raise ValueError(f"SensorParams.{f.name} = {getattr(self, f.name)!r} is invalid: expected ChannelNoise")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"SensorParams.seed = {self.seed!r} is invalid: expected an integer >= 0")

    @classmethod
    def noise_free(cls, seed: int = 0) -> SensorParams:
        """Every channel exact (sigma = bias = 0, no outliers)."""
        return cls(**{n: ChannelNoise() for n in SIGNALS}, seed=seed)

    def channel(self, name: str) -> ChannelNoise:
        return getattr(self, name)


class Sensors:
    """Applies :class:`SensorParams` noise to true signal values with a seeded generator."""

    def __init__(self, params: SensorParams | None = None):
        self.params = SensorParams() if params is None else params
        if not isinstance(self.params, SensorParams):
            raise ValueError(f"Sensors: params = {params!r} is invalid: expected SensorParams")
        chans = [self.params.channel(n) for n in SIGNALS]
        self._sigma = np.array([c.sigma for c in chans])
        self._bias = np.array([c.bias for c in chans])
        self._p_out = np.array([c.outlier_prob for c in chans])
        self._o_lo = np.array([c.outlier_min for c in chans])
        self._o_hi = np.array([c.outlier_max for c in chans])
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise stream from ``seed`` (default the configured one)."""
        s = self.params.seed if seed is None else seed
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"Sensors.reset: seed = {seed!r} is invalid: expected an integer >= 0")
        self._rng = np.random.default_rng(int(s))

    def noisy(self, t: float, truth: Mapping[str, float]) -> Measurement:
        """One measurement: every channel drawn once (fixed draw order, so runs are reproducible)."""
        n = len(SIGNALS)
        gauss = self._rng.standard_normal(n)
        hit = self._rng.random(n) < self._p_out
        mag = self._rng.uniform(self._o_lo, self._o_hi)
        sign = np.where(self._rng.random(n) < 0.5, -1.0, 1.0)
        true = np.array([float(truth[k]) for k in SIGNALS])
        values = true + self._bias + self._sigma * (gauss + np.where(hit, sign * mag, 0.0))
        return Measurement(t=float(t), **dict(zip(SIGNALS, (float(v) for v in values))))
