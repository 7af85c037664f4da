"""The calibrated variance of a learned mismatch: the uncertainty about the *plant*, not about the sensors.

A channel's training target is y = d(z) + e_p + e_s: the mismatch function d, the part of the plant's
mismatch the features cannot explain (e_p, e.g. the effect of the INS's slowly varying v_y error on the
nominal force), and the sensors' noise in the target (e_s, e.g. the wheel bearings' 150 N). The likelihood's
noise term holds e_p + e_s together; but e_s does not act on the vehicle, so the observed variance
sigma^2_f* + noise over-covers the true mismatch, and the latent sigma^2_f* alone under-covers it (the
measurement behind this is in ``docs/results.md``, "Mismatch models over sensor seeds"). The calibrated
variance keeps what acts on the vehicle:

    Var_cal[d(z*)] = sigma^2_f*(z*) + sigma^2_p,

where sigma_p is the standard deviation of a Gaussian e_p for which the robust spread of e_s + e_p equals
that of the held-out residuals r:

- r: the **held-out** residuals of every training row: a row the fit used is predicted by its
  leave-one-out mean (:meth:`lmpcc.models.LaplaceGP.loo_mean`, LA-LOO for the Laplace models, exact for
  the GP and the Student-t process), a row outside the dictionary by the posterior mean; in-sample
  residuals would shrink with the fit's flexibility. Models without a LOO mean (the sparse ones, fit on
  all rows) use their in-sample residuals, and the record says so.
- e_s: samples of the target's sensor noise from re-noising the logs (:func:`target_sensor_noise`): the
  logged sensor model (the ``sensors`` metadata every simulated log carries) draws further noise without
  bias, the targets are recomputed, and each target's change is a sample of what the sensors put into it
  beyond the state estimate x_hat_k (the force signals; for dr also the next estimate r_hat_k+1).
  x_hat_k's own error is not counted: it acts on the true mismatch at the estimate too, so it is part of
  what the controller faces. Logs without sensor metadata give e_s = 0: the whole residual is counted as
  the plant's (conservative).
- The spread is (1.4826 MAD)^2 (:func:`robust_variance`), because the Student-t likelihood is there for
  the bearings' outliers: they must not set the variance of a quantity they do not touch. Robust spreads
  do not add, so sigma_p is solved for (:func:`process_std`, a bisection with the e_s samples and fixed
  normal draws) rather than taken as the difference of two spreads, which over-states it where e_s has
  outliers.

The record (``records.<channel>.calibration`` of model.json and summary.json) holds sigma^2_p, the two
spreads V_res (residuals) and V_s (sensor samples), the row count and where each came from.
``evaluate-models`` reports the calibrated band's coverage; the L-MPCC propagates it with
``LMPCCOptions(variance="calibrated")`` (its default stays the latent variance: ``docs/fitting.md``,
"Variance", has the closed-loop measurement that decided it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmpcc.data.targets import TARGET_NAMES

if TYPE_CHECKING:
    from lmpcc.data.dataset import MismatchDataset
    from lmpcc.data.targets import TargetOptions
    from lmpcc.learn.mismatch_model import MismatchModel
    from lmpcc.vehicle.params import VehicleParams

__all__ = [
    "MAD_TO_STD",
    "ChannelCalibration",
    "calibrate",
    "held_out_residuals",
    "robust_variance",
    "process_std",
    "sensor_noise_of",
    "target_sensor_noise",
]

MAD_TO_STD = 1.4826
"""std = 1.4826 MAD for a Gaussian."""


@dataclass(frozen=True)
class ChannelCalibration:
    """One channel's calibration (module docstring); variances in the channel's unit squared.

    Attributes:
        process_variance: sigma^2_p, added to the latent variance.
        residual_variance: V_res, robust variance of the held-out residuals.
        sensor_variance: V_s, robust variance of the target's sensor noise (0 when unknown).
        residuals: ``"held-out"`` (LOO at the fit's rows) or ``"in-sample"`` (no LOO mean for this model).
        sensor_source: ``"re-noised logs"`` or ``"none"`` (no sensor metadata: V_s = 0).
        n: rows behind V_res.
    """

    process_variance: float
    residual_variance: float
    sensor_variance: float
    residuals: str
    sensor_source: str
    n: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "calibration") -> ChannelCalibration:
        """From :meth:`to_dict`'s form; a missing, non-finite or negative variance is refused naming it."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where} has the wrong type: expected an object")
        for key in ("process_variance", "residual_variance", "sensor_variance"):
            v = data.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"{where}.{key} = {v!r} is invalid: expected a finite number >= 0")
        return cls(float(data["process_variance"]), float(data["residual_variance"]),
                   float(data["sensor_variance"]), str(data.get("residuals", "")),
                   str(data.get("sensor_source", "")), int(data.get("n", 0)))


def robust_variance(x: np.ndarray) -> float:
    """(1.4826 MAD)^2 of the finite values of ``x`` (NaN if there are none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan")
    return float((MAD_TO_STD * np.median(np.abs(x - np.median(x)))) ** 2)


def held_out_residuals(model: MismatchModel, channel: str) -> tuple[np.ndarray, str]:
    """(target - held-out mean) over every training row of ``channel`` with a finite target, and
    ``"held-out"`` or ``"in-sample"`` (module docstring)."""
    ds = model.train_set
    rows = np.flatnonzero(ds.valid(channel))
    mu = model.predict(ds.features[rows])[channel]["mean"]
    gp = model.models[channel]
    loo = getattr(gp, "loo_mean", None)
    fit_rows = np.asarray(model.rows[channel])
    if loo is None or fit_rows.size != int(getattr(gp, "num_data", -1)):
        return ds.target(channel)[rows] - mu, "in-sample"
    gp.eval()
    loo_values = loo().detach().numpy().astype(float)
    where = np.searchsorted(rows, fit_rows)
    mu[where] = loo_values
    return ds.target(channel)[rows] - mu, "held-out"


def process_std(residuals: np.ndarray, sensor: np.ndarray, *, seed: int = 0) -> float:
    """sigma_p >= 0 with MAD(e_s + sigma_p z) = MAD(residuals), z ~ N(0, 1) (module docstring); ``sensor``:
    samples of e_s (zeros: no sensor noise). 0 when the sensors alone spread as widely as the residuals."""
    r = np.asarray(residuals, dtype=float)
    r = r[np.isfinite(r)]
    e = np.asarray(sensor, dtype=float)
    e = e[np.isfinite(e)]
    if r.size == 0:
        return float("nan")
    target = float(np.sqrt(robust_variance(r)))
    if e.size == 0 or not np.any(e):
        return target  # no sensor noise: the residuals' spread is the plant's
    z = np.random.default_rng(seed).standard_normal(e.size)

    def spread(sd: float) -> float:
        return float(np.sqrt(robust_variance(e + sd * z)))

    if spread(0.0) >= target:
        return 0.0
    lo, hi = 0.0, 2.0 * target
    for _ in range(60):
        if spread(hi) >= target:
            break
        hi *= 2.0
    else:
        return float("nan")  # too few sensor samples to reach the residuals' spread
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spread(mid) < target else (lo, mid)
        if hi - lo <= 1e-6 * target:
            break
    return 0.5 * (lo + hi)


def calibrate(model: MismatchModel, sensor_noise: Mapping[str, np.ndarray] | None) -> dict[str, ChannelCalibration]:
    """Calibrate every channel of ``model`` (module docstring) and store it in ``model.records``;
    ``sensor_noise``: samples of e_s per channel (:func:`target_sensor_noise`; ``None``: unknown, e_s = 0)."""
    out = {}
    for c in model.channels:
        res, kind = held_out_residuals(model, c)
        e_s = np.zeros(1) if sensor_noise is None else np.asarray(sensor_noise.get(c, np.zeros(1)), dtype=float)
        sd = process_std(res, e_s, seed=int(model.spec.seed))
        if not np.isfinite(sd):
            continue
        cal = ChannelCalibration(sd**2, robust_variance(res), robust_variance(e_s), kind,
                                 "re-noised logs" if sensor_noise is not None else "none",
                                 int(np.isfinite(res).sum()))
        model.records.setdefault(c, {})["calibration"] = cal.to_dict()
        out[c] = cal
    return out


def _noise_models(meta: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """``{channel: {sigma, correlation_time, outlier_prob, outlier_min, outlier_max}}`` of the logged sensor
    model, for the channels with sigma > 0 (the bias is left out: a constant offset is part of the mean)."""
    out = {}
    for name, ch in meta.items():
        if isinstance(ch, Mapping) and float(ch.get("sigma", 0.0) or 0.0) > 0:
            out[name] = {k: float(ch.get(k, 0.0) or 0.0)
                         for k in ("sigma", "correlation_time", "outlier_prob", "outlier_min", "outlier_max")}
    return out


def _renoised(frame: Any, noise: Mapping[str, Mapping[str, float]], rng: np.random.Generator) -> Any:
    """``frame`` with a fresh draw of each channel's noise added to its ``meas_<channel>`` column, as
    :mod:`lmpcc.sim.sensors` makes it: white for a correlation time of 0, else first-order Gauss-Markov with
    that time constant, plus outliers of +-U(outlier_min, outlier_max) sigma with probability outlier_prob."""
    out = frame.copy()
    t = frame["t"].to_numpy(dtype=float)
    dt = np.diff(t, prepend=t[0])
    for name, ch in noise.items():
        col = f"meas_{name}"
        if col not in out.columns:
            continue
        n = rng.standard_normal(t.size)
        e = n
        if ch["correlation_time"] > 0:
            phi = np.exp(-dt / ch["correlation_time"])
            e = np.empty(t.size)
            e[0] = n[0]
            for k in range(1, t.size):
                e[k] = phi[k] * e[k - 1] + np.sqrt(1.0 - phi[k] ** 2) * n[k]
        hit = rng.random(t.size) < ch["outlier_prob"]
        size = rng.uniform(ch["outlier_min"], max(ch["outlier_max"], ch["outlier_min"]), t.size)
        e = e + np.where(hit, rng.choice((-1.0, 1.0), t.size) * size, 0.0)
        out[col] = out[col].to_numpy(dtype=float) + ch["sigma"] * e
    return out


_FORCES = ("fy_front", "fy_rear")


def _target_noise(frame: Any, noise: Mapping[str, Mapping[str, float]], params: VehicleParams,
                  options: TargetOptions, rng: np.random.Generator) -> np.ndarray:
    """(rows, 3) change of the targets of one log under a second draw of the sensors' noise in what the
    targets measure beyond the state estimate x_hat_k: the force signals (both force targets, and dr through
    the forces it applies) and the next estimate r_hat_k+1 (dr). x_hat_k and u_k are held: their noise
    enters the true mismatch at the estimate as well, so it acts on what the controller sees."""
    from lmpcc.data.targets import compute_targets, estimated_frame

    est = estimated_frame(frame, options)
    base = compute_targets(est, params, options)[list(TARGET_NAMES)].to_numpy(dtype=float)
    forces = {k: v for k, v in noise.items() if k in _FORCES}
    moved = compute_targets(_renoised(est, forces, rng), params, options)[list(TARGET_NAMES)].to_numpy(dtype=float)
    delta = moved - base
    state = {k: v for k, v in noise.items() if k not in _FORCES}
    if state:
        r0 = est["meas_r"].to_numpy(dtype=float)
        r1 = estimated_frame(_renoised(frame, state, rng), options)["meas_r"].to_numpy(dtype=float)
        delta[:-1, 2] += (r1 - r0)[1:]
    return delta


SENSOR_DRAWS = 4
"""Noise draws behind the e_s samples (pooled): one draw's MAD varies by a few per cent."""


def target_sensor_noise(paths: Sequence[Path], params: VehicleParams, options: TargetOptions,
                        dataset: MismatchDataset, *, seed: int = 0, draws: int = SENSOR_DRAWS
                        ) -> dict[str, np.ndarray] | None:
    """Samples of e_s per channel (module docstring) at the rows of ``dataset`` (built from the logs
    ``paths``, in that order), ``draws`` noise draws pooled; ``None`` if a log behind it lacks the ``sensors``
    metadata (a log whose sensors are all exact gives zeros)."""
    from lmpcc.data.log import read_log

    rng = np.random.default_rng(seed)
    runs = []
    for run in sorted({int(r) for r in dataset.run}):
        log = read_log(paths[run])
        meta = (log.metadata or {}).get("sensors")
        if not isinstance(meta, Mapping):
            return None
        noise = _noise_models(meta)  # empty: exact sensors, e_s = 0
        t = log.frame["t"].to_numpy(dtype=float)
        rows = np.clip(np.searchsorted(t, dataset.t[dataset.run == run]), 0, max(t.size - 1, 0))
        runs.append((log.frame, noise, rows))
    if not runs:
        return None
    d = np.concatenate([_target_noise(f, nz, params, options, rng)[rows]
                        for _ in range(draws) for f, nz, rows in runs])
    return {c: d[:, i] for i, c in enumerate(TARGET_NAMES)}


def sensor_noise_of(paths: Sequence[Path], params: VehicleParams, options: TargetOptions, dataset: MismatchDataset,
                    *, signals: str = "measured", seed: int = 0) -> dict[str, np.ndarray] | None:
    """The ``sensor_noise`` argument of :func:`lmpcc.learn.training.train` for a data set built from the logs
    ``paths``: :func:`target_sensor_noise` for the measured signals, zeros for the plant's true ones (they
    carry no sensor noise)."""
    if signals == "true":
        return {c: np.zeros(1) for c in TARGET_NAMES}
    return target_sensor_noise(paths, params, options, dataset, seed=seed)
