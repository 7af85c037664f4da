"""Sensor model: what a test vehicle carries, with Gaussian (white or correlated) noise, bias and sparse
outliers per channel, seeded and reproducible.

Each measured signal s (the :data:`lmpcc.sim.plant.SIGNALS`) is reported as::

    s_meas = s_true + bias + e + o
    e      = sigma n_k                                    (white, correlation_time = 0)
    e_k    = phi e_k-1 + sigma sqrt(1 - phi^2) n_k,  phi = exp(-(t_k - t_k-1) / tau)   (first-order
             Gauss-Markov with correlation time tau = correlation_time and stationary std sigma)
    o      = +-U(outlier_min, outlier_max) sigma with probability outlier_prob (random sign), else 0

independently per channel, n_k ~ N(0, 1). With sigma = 0 and bias = 0 the channel is exact (outliers scale
with sigma, so they vanish too); :meth:`SensorParams.noise_free` gives all channels exact.

Defaults (``shared/reference/vehicle-mpcc.md`` §5, the sensors of a test vehicle):

| channel | sensor | default |
|---|---|---|
| ``fy_front``, ``fy_rear`` | force-sensing wheel bearings | sigma 150 N, 5 % outliers of +-(5-15) sigma |
| ``r`` | gyro | sigma 0.005 rad/s, 1 % outliers |
| ``ax``, ``ay`` | accelerometers | sigma 0.05 m/s^2 |
| ``vx`` | wheel-speed v_x | sigma 0.05 m/s |
| ``vy`` | GNSS-aided INS body lateral velocity | sigma 0.014 m/s (0.05 km/h RMS), correlated (tau 0.5 s), no outliers |
| ``X``, ``Y``, ``psi`` | GNSS-aided INS pose | sigma 0.02 m, 0.1 deg, correlated (tau 1 s) |
| ``delta``, ``fx_front``, ``fx_rear`` | steering-angle sensor, bearings | exact |

v_y is not a raw sensor: the INS is itself a GNSS/IMU estimator, and the controller and the data pipeline
see v_y (and v_x, r) through :mod:`lmpcc.estimation`, not this channel directly.

The random stream is a ``numpy.random.Generator`` (PCG64) seeded from :attr:`SensorParams.seed` (or the
seed given to :meth:`Sensors.reset`), so a run is reproducible draw for draw. A sensor file
(TOML / YAML / JSON, ``lmpcc simulate --sensors FILE``) holds a table per channel with any of the
:class:`ChannelNoise` fields, e.g. ``[fy_front]`` ``outlier_prob = 0.1``; channels not given keep their
defaults (:func:`load_sensor_params`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc import config
from lmpcc.config import check_range
from lmpcc.sim.plant import SIGNALS, Measurement

__all__ = ["MAX_ERROR", "NOISE_STREAMS", "ChannelNoise", "SensorParams", "Sensors", "load_sensor_params", "run_noise_seed",
           "with_overrides"]

NOISE_STREAMS: tuple[str, ...] = ("seed", "run")
"""Which noise stream a run draws (:func:`run_noise_seed`): ``"seed"``, the stream of the seed itself, the same
for every manoeuvre and speed (common random numbers: controllers and speeds compared under the same
noise); ``"run"``, a stream of its own per (seed, manoeuvre, speed), as separate drives of a test vehicle
have (data collection: training and test runs must not share their noise)."""


def run_noise_seed(seed: int, scenario: str, speed_kmh: float, stream: str = "run") -> int:
    """The seed of a run's sensor-noise stream (:data:`NOISE_STREAMS`).

    ``stream="run"`` derives it from (seed, scenario, speed) through ``numpy.random.SeedSequence``, so that
    the runs of one seed draw independent noise and every run is still reproducible from its seed alone;
    ``stream="seed"`` returns ``seed``. The result is an integer in [0, 2^31)."""
    if stream not in NOISE_STREAMS:
        raise ValueError(f"noise_stream = {stream!r} is invalid: allowed {', '.join(map(repr, NOISE_STREAMS))}")
    if stream == "seed":
        return int(seed)
    import zlib

    tag = zlib.crc32(f"{scenario}:{float(speed_kmh):g}".encode())
    return int(np.random.SeedSequence([int(seed), tag]).generate_state(1)[0] % (2**31))


MAX_ERROR: dict[str, tuple[float, str]] = {
    "X": (10.0, "m"), "Y": (10.0, "m"), "psi": (0.5, "rad"),
    "vx": (5.0, "m/s"), "vy": (5.0, "m/s"), "r": (1.0, "rad/s"),
    "ax": (5.0, "m/s^2"), "ay": (5.0, "m/s^2"), "delta": (0.1, "rad"),
    "fx_front": (5000.0, "N"), "fx_rear": (5000.0, "N"), "fy_front": (5000.0, "N"), "fy_rear": (5000.0, "N"),
}
"""Largest noise sigma and largest |bias| of each channel. Each is several times the error of the worst
sensor of its kind (an unaided GNSS 2-5 m, a consumer gyro 0.05 rad/s, a wheel-speed v_x 0.5 m/s) and of
the order of the signal's own range in a manoeuvre (a yaw rate of 1 rad/s, axle forces of 5 kN): a channel
noisier than that carries no signal, and a sigma of 1e30 ends the run in a nonsense error far from its
cause."""


@dataclass(frozen=True)
class ChannelNoise:
    """Noise of one sensor channel (units of the signal).

    Attributes:
        sigma: standard deviation of the Gaussian noise (>= 0).
        bias: constant offset.
        outlier_prob: probability that a sample carries an outlier, in [0, 1).
        outlier_min, outlier_max: outlier magnitude range in units of sigma (uniform, random sign).
        correlation_time: tau [s] of a first-order Gauss-Markov error (0: white noise).
    """

    sigma: float = 0.0
    bias: float = 0.0
    outlier_prob: float = 0.0
    outlier_min: float = 5.0
    outlier_max: float = 15.0
    correlation_time: float = 0.0

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_range(o, "sigma", self.sigma, 0.0, low_open=False)
        check_range(o, "bias", self.bias)
        check_range(o, "outlier_prob", self.outlier_prob, 0.0, 1.0, low_open=False)
        check_range(o, "outlier_min", self.outlier_min, 0.0, 1e3, low_open=False)
        check_range(o, "outlier_max", self.outlier_max, 0.0, 1e3, low_open=False)
        check_range(o, "correlation_time", self.correlation_time, 0.0, 1e4, low_open=False, unit="s")
        if self.outlier_max < self.outlier_min:
            raise ValueError(
                f"{o}.outlier_max = {self.outlier_max!r} is invalid: must be >= outlier_min = {self.outlier_min!r}"
            )


def _ch(sigma: float, outlier_prob: float = 0.0, tau: float = 0.0) -> ChannelNoise:
    return ChannelNoise(sigma=sigma, outlier_prob=outlier_prob, correlation_time=tau)


@dataclass(frozen=True)
class SensorParams:
    """Noise of every measured signal, and the seed of the noise stream (module docstring)."""

    X: ChannelNoise = field(default_factory=lambda: _ch(0.02, tau=1.0))
    Y: ChannelNoise = field(default_factory=lambda: _ch(0.02, tau=1.0))
    psi: ChannelNoise = field(default_factory=lambda: _ch(0.1 * 3.141592653589793 / 180.0, tau=1.0))
    vx: ChannelNoise = field(default_factory=lambda: _ch(0.05))
    vy: ChannelNoise = field(default_factory=lambda: _ch(0.014, tau=0.5))
    r: ChannelNoise = field(default_factory=lambda: _ch(0.005, 0.01))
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
        for name, (limit, unit) in MAX_ERROR.items():
            ch = getattr(self, name)
            config.check_plausible(f"SensorParams.{name}", "sigma", ch.sigma, 0.0, limit, unit=unit,
                                   why=f"the noise of the {name} channel; above it the channel carries no signal")
            config.check_plausible(f"SensorParams.{name}", "bias", ch.bias, -limit, limit, unit=unit,
                                   why=f"the offset of the {name} channel")

    @classmethod
    def noise_free(cls, seed: int = 0) -> SensorParams:
        """Every channel exact (sigma = bias = 0, no outliers)."""
        return cls(**{n: ChannelNoise() for n in SIGNALS}, seed=seed)

    def channel(self, name: str) -> ChannelNoise:
        return getattr(self, name)

    def to_dict(self) -> dict[str, Any]:
        """``{channel: {field: value}, "seed": seed}`` (what the logs and summaries record)."""
        return config.to_dict(self)

    def with_seed(self, seed: int) -> SensorParams:
        return replace(self, seed=int(seed))


def with_overrides(params: SensorParams, overrides: list[str] | tuple[str, ...]) -> SensorParams:
    """``params`` with ``CHANNEL.FIELD=VALUE`` overrides (the CLI's ``--sensor``), e.g. ``vy.sigma=0.02``;
    ``seed=N`` sets the seed. A malformed item, unknown channel or field, or bad value is a ValueError
    naming it."""
    channels = [f.name for f in fields(SensorParams) if f.name != "seed"]
    chan_fields = [f.name for f in fields(ChannelNoise)]
    out = params
    for item in overrides:
        key, sep, value = str(item).partition("=")
        if not sep:
            raise ValueError(f"--sensor {item!r} is invalid: expected CHANNEL.FIELD=VALUE, e.g. vy.sigma=0.02")
        key = key.strip()
        if key == "seed":
            try:
                out = replace(out, seed=int(value))
            except ValueError:
                raise ValueError(f"--sensor {item!r} is invalid: seed must be an integer >= 0") from None
            continue
        channel, dot, name = key.partition(".")
        if not dot or channel not in channels:
            raise ValueError(f"--sensor {item!r} is invalid: unknown channel {channel!r}; allowed {', '.join(channels)}")
        if name not in chan_fields:
            raise ValueError(f"--sensor {item!r} is invalid: unknown field {name!r}; allowed {', '.join(chan_fields)}")
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"--sensor {item!r} is invalid: {value!r} is not a number") from None
        out = replace(out, **{channel: replace(out.channel(channel), **{name: number})})
    return out


def load_sensor_params(path: str | Path, seed: int | None = None) -> SensorParams:
    """Sensor settings from a TOML / YAML / JSON file: a table per channel with :class:`ChannelNoise`
    fields (unknown channels or fields are refused, naming them); missing channels keep the defaults."""
    data = config.load_mapping(path)
    if isinstance(data, Mapping) and set(data) == {"sensors"}:
        data = data["sensors"]
    if not isinstance(data, Mapping):
        raise ValueError(f"sensor file {str(path)!r} is invalid: expected a table of channels")
    known = {f.name for f in fields(SensorParams)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(
            f"sensor file {str(path)!r}: unknown channel(s) {', '.join(unknown)}; allowed {', '.join(sorted(known))}"
        )
    base = SensorParams()
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        if name == "seed":
            kwargs["seed"] = value
            continue
        if not isinstance(value, Mapping):
            raise ValueError(f"sensor file {str(path)!r}: {name} = {value!r} is invalid: expected a table")
        allowed = {f.name for f in fields(ChannelNoise)}
        bad = sorted(set(value) - allowed)
        if bad:
            raise ValueError(
                f"sensor file {str(path)!r}: {name} has unknown field(s) {', '.join(bad)}; "
                f"allowed {', '.join(sorted(allowed))}"
            )
        merged = {**config.to_dict(base.channel(name)), **dict(value)}
        kwargs[name] = config.from_dict(ChannelNoise, merged, _where=f"sensors.{name}")
    if seed is not None:
        kwargs["seed"] = int(seed)
    return replace(base, **kwargs)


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
        self._tau = np.array([c.correlation_time for c in chans])
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise stream from ``seed`` (default the configured one)."""
        s = self.params.seed if seed is None else seed
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"Sensors.reset: seed = {seed!r} is invalid: expected an integer >= 0")
        self._rng = np.random.default_rng(int(s))
        self._err: np.ndarray | None = None  # Gauss-Markov errors (in units of sigma) at _t_last
        self._t_last = math.nan

    def noisy(self, t: float, truth: Mapping[str, float]) -> Measurement:
        """One measurement: every channel drawn once (fixed draw order, so runs are reproducible)."""
        n = len(SIGNALS)
        gauss = self._rng.standard_normal(n)
        hit = self._rng.random(n) < self._p_out
        mag = self._rng.uniform(self._o_lo, self._o_hi)
        sign = np.where(self._rng.random(n) < 0.5, -1.0, 1.0)
        if self._err is None:
            err = gauss
        else:
            gap = max(float(t) - self._t_last, 0.0)
            with np.errstate(divide="ignore", invalid="ignore"):
                phi = np.where(self._tau > 0.0, np.exp(-gap / np.where(self._tau > 0, self._tau, 1.0)), 0.0)
            err = phi * self._err + np.sqrt(1.0 - phi * phi) * gauss
        self._err, self._t_last = err, float(t)
        true = np.array([float(truth[k]) for k in SIGNALS])
        values = true + self._bias + self._sigma * (err + np.where(hit, sign * mag, 0.0))
        return Measurement(t=float(t), **dict(zip(SIGNALS, (float(v) for v in values))))
