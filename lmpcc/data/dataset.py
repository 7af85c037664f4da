"""Mismatch data sets: features z and the three targets of many run logs, with provenance, splits and files.

A :class:`MismatchDataset` holds, per kept log row, the feature vector z (:mod:`lmpcc.data.features`),
the targets ``dfy_front`` [N], ``dfy_rear`` [N], ``dr`` [rad/s] (:mod:`lmpcc.data.targets`; NaN where
a channel is undefined, e.g. dr in a run's last row), the run it came from and its time. Each run's
:class:`RunInfo` records the source, scenario, controller, plant and entry speed from the log metadata.

Rows whose features are not finite, or whose three targets are all undefined, are dropped when the set is
built; :attr:`MismatchDataset.dropped` counts them by reason, and the per-channel accessor
:meth:`MismatchDataset.channel` drops the rows where that channel's target is NaN.

Every log is checked before it is used (:func:`lmpcc.data.plausibility.check_log`: at least
:data:`~lmpcc.data.plausibility.MIN_LOG_ROWS` rows, sampling, units, signs and ranges of its signals -- the
checks ``lmpcc import-log`` runs before it writes a log), a log given twice (the same file, or two files
with the same rows) is a :class:`DuplicateLogError` (it would weigh double in the fit), and logs of
different sampling times are a :class:`SamplingMismatchError` (the yaw-rate target is a one-step error). A channel
needs at least :data:`MIN_TRAIN_ROWS` finite targets to be fitted (:class:`TooFewRowsError`).

Splits: by run (:meth:`split_by_run`, :meth:`split_paper` with the paper's train = DLC 55 + DLC 80 +
DLC-CA 55 km/h, test = DLC 60 + DLC-CA 60 km/h) or random by row (:meth:`random_split`). Dictionaries:
:meth:`dictionary`, farthest-point subsampling to n <= 300 per output in standardised z
(:mod:`lmpcc.data.subsample`). Files: :meth:`save` / :meth:`load`, Parquet written atomically with the
feature spec, runs, drop counts and options as JSON metadata.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lmpcc import config
from lmpcc.data import plausibility
from lmpcc.data.features import FeatureSpec, features_from_log
from lmpcc.data.log import MEASURED_SIGNALS, RunLog, read_log
from lmpcc.data.subsample import farthest_point_indices
from lmpcc.data.targets import TARGET_NAMES, TRUE_TARGET_NAMES, TargetOptions, compute_targets, estimated_frame
from lmpcc.io import atomic_path
from lmpcc.vehicle.params import VehicleParams

__all__ = [
    "DATASET_VERSION",
    "DICTIONARY_METHODS",
    "MIN_TRAIN_ROWS",
    "DuplicateLogError",
    "SamplingMismatchError",
    "TooFewRowsError",
    "PAPER_TEST_RUNS",
    "PAPER_TRAIN_RUNS",
    "SIGNAL_SOURCES",
    "MismatchDataset",
    "RunInfo",
    "RunKey",
    "true_signal_frame",
    "unique_log_paths",
]

DATASET_VERSION = 2
SIGNAL_SOURCES = ("measured", "true")
DICTIONARY_METHODS = ("fps", "random")
_META_KEY = b"lmpcc_dataset"

MIN_TRAIN_ROWS = plausibility.MIN_LOG_ROWS
"""Fewest finite targets a channel needs to be fitted: a kernel over d features has d + 2 or more
hyperparameters (d lengthscales, an output scale, the noise), and a fit on a few rows fixes none of them."""


class DuplicateLogError(ValueError):
    """The same log (one file, or two files with the same rows) is given twice."""


class TooFewRowsError(ValueError):
    """Too few rows to fit a channel (:data:`MIN_TRAIN_ROWS`)."""


class SamplingMismatchError(ValueError):
    """Logs of one data set sampled at different intervals: the yaw-rate target is a one-step error, so
    logs at 0.05 and 0.02 s hold targets of two different step lengths."""


def unique_log_paths(paths: Sequence[str | Path]) -> tuple[list[Path], list[tuple[Path, Path]]]:
    """``paths`` without repeats of one file (two spellings of its path, a folder and a file inside it),
    in order; and the dropped ``(repeat, first)`` pairs."""
    seen: dict[Path, Path] = {}
    out: list[Path] = []
    dropped: list[tuple[Path, Path]] = []
    for p in map(Path, paths):
        key = p.resolve()
        if key in seen:
            dropped.append((p, seen[key]))
            continue
        seen[key] = p
        out.append(p)
    return out, dropped


def _fingerprint(frame: Any) -> str:
    """A digest of a log's time and sensor columns: two logs with the same rows are the same drive."""
    import hashlib

    h = hashlib.sha1()
    for c in ["t"] + [f"meas_{n}" for n in MEASURED_SIGNALS]:
        if c in frame.columns:
            h.update(np.ascontiguousarray(frame[c].to_numpy(dtype=float)).tobytes())
    return h.hexdigest()
_SPEED_TOL_KMH = 0.5


@dataclass(frozen=True)
class RunKey:
    """A scenario at an entry speed, e.g. ``RunKey("dlc-ca", 60.0)``; speeds match within 0.5 km/h."""

    scenario: str
    speed_kmh: float

    def matches(self, run: RunInfo) -> bool:
        return run.scenario == self.scenario and abs(run.speed_kmh - self.speed_kmh) <= _SPEED_TOL_KMH

    def __str__(self) -> str:
        return f"{self.scenario} {self.speed_kmh:g} km/h"


PAPER_TRAIN_RUNS: tuple[RunKey, ...] = (RunKey("dlc", 55.0), RunKey("dlc", 80.0), RunKey("dlc-ca", 55.0))
"""The paper's training manoeuvres: double lane changes at 55 and 80 km/h, the prioritised one at 55."""
PAPER_TEST_RUNS: tuple[RunKey, ...] = (RunKey("dlc", 60.0), RunKey("dlc-ca", 60.0))
"""The paper's test manoeuvres: the double lane change at 60 km/h and the prioritised one at 60."""


@dataclass(frozen=True)
class RunInfo:
    """Provenance of one run in a data set.

    Attributes:
        run: run index (the value of :attr:`MismatchDataset.run` for its rows).
        source: where it came from (log path or a name).
        scenario, controller, plant: from the log metadata (``""`` when absent).
        speed_kmh: entry speed [km/h] (NaN when absent).
        n_rows: rows in the log; n_kept: rows kept in the data set.
    """

    run: int
    source: str
    scenario: str = ""
    controller: str = ""
    plant: str = ""
    speed_kmh: float = math.nan
    n_rows: int = 0
    n_kept: int = 0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["speed_kmh"] = None if not math.isfinite(self.speed_kmh) else self.speed_kmh
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunInfo:
        d = dict(d)
        d["speed_kmh"] = math.nan if d.get("speed_kmh") is None else float(d["speed_kmh"])
        return cls(**d)


def true_signal_frame(frame: Any) -> Any:
    """A copy of a log frame whose ``meas_<s>`` columns hold the plant's ``true_<s>`` values."""
    missing = [f"true_{n}" for n in MEASURED_SIGNALS if f"true_{n}" not in frame.columns]
    if missing:
        raise ValueError(f"true_signal_frame: the log has no column(s) {', '.join(missing)}")
    out = frame.copy()
    for n in MEASURED_SIGNALS:
        out[f"meas_{n}"] = frame[f"true_{n}"]
    for n in ("vx", "vy", "r"):  # the truth is its own state estimate (see targets.estimated_frame)
        out[f"raw_{n}"] = frame[f"true_{n}"]
    return out


def _speed_kmh(metadata: dict[str, Any]) -> float:
    if metadata.get("speed_kmh") is not None:
        return float(metadata["speed_kmh"])
    if metadata.get("speed") is not None:
        return float(metadata["speed"]) * 3.6
    return math.nan


def _open_log(item: RunLog | str | Path, i: int, sources: Sequence[str] | None) -> tuple[RunLog, str, str]:
    """``logs[i]`` of :meth:`MismatchDataset.from_logs` read, its source name, and how messages name it."""
    if isinstance(item, (str, Path)):
        log = read_log(item)
        source = str(item)
    elif isinstance(item, RunLog):
        log = item
        source = f"run{i}"
    else:
        raise ValueError(
            f"MismatchDataset.from_logs: logs[{i}] = {type(item).__name__} is invalid: "
            "expected a path or RunLog"
        )
    if sources is not None:
        source = str(sources[i])
    where = f"log file {source!r}" if isinstance(item, (str, Path)) else f"log {source!r}"
    return log, source, where


@dataclass
class _AdmittedLogs:
    """The logs of one data set so far: their row fingerprints and sampling intervals [s], by source."""

    seen: dict[str, str] = field(default_factory=dict)
    steps: dict[str, float] = field(default_factory=dict)

    def admit(self, log: RunLog, source: str, where: str) -> None:
        """Refuse a log holding the rows of one admitted before, or sampled at another interval than the
        first (the yaw-rate target is a one-step error)."""
        frame = log.frame
        digest = _fingerprint(frame)
        if digest in self.seen:
            raise DuplicateLogError(
                f"MismatchDataset.from_logs: {where} holds the same rows as {self.seen[digest]!r}: "
                "a log given twice would weigh double in the fit; give each log once"
            )
        self.seen[digest] = source
        dt = float(np.median(np.diff(frame["t"].to_numpy(dtype=float)))) if len(frame) > 1 else math.nan
        first = next(iter(self.steps.items()), None)
        if first is not None and math.isfinite(dt) and abs(dt - first[1]) > 0.01 * first[1]:
            raise SamplingMismatchError(
                f"MismatchDataset.from_logs: {where} is sampled every {dt:g} s, "
                f"{first[0]!r} every {first[1]:g} s: the yaw-rate target is a one-step error, so one data set "
                "takes logs of one sampling time (import-log --ts resamples a log)"
            )
        self.steps.setdefault(source, dt)


def _log_rows(
    log: RunLog, params: VehicleParams, spec: FeatureSpec, options: TargetOptions, signals: str, where: str
) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
    """One log checked and turned into rows: the frame the rows come from (state estimate or the plant's
    truth), its features, targets and true targets (NaN where the log has no truth)."""
    prefix = "meas_" if signals == "measured" else "true_"
    if signals == "measured" or np.isfinite(log.frame.get("true_vx", np.full(1, np.nan))).any():
        plausibility.check_log(log.frame, params, where=where, prefix=prefix)
    frame = estimated_frame(log.frame, options) if signals == "measured" else true_signal_frame(log.frame)
    z = features_from_log(frame, params, spec, options)
    all_targets = compute_targets(frame, params, options)
    tg = all_targets[list(TARGET_NAMES)].to_numpy(dtype=float)
    if all(c in all_targets.columns for c in TRUE_TARGET_NAMES):
        tt = all_targets[list(TRUE_TARGET_NAMES)].to_numpy(dtype=float)
    else:
        tt = np.full(tg.shape, np.nan)
    return frame, z, tg, tt


@dataclass
class _Rows:
    """The rows of a data set collected run by run, and the counts of the rows dropped by reason."""

    features: list[np.ndarray] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)
    true_targets: list[np.ndarray] = field(default_factory=list)
    run: list[np.ndarray] = field(default_factory=list)
    t: list[np.ndarray] = field(default_factory=list)
    runs: list[RunInfo] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=lambda: {"nonfinite_features": 0, "no_target": 0})

    def add(self, i: int, t: np.ndarray, z: np.ndarray, tg: np.ndarray, tt: np.ndarray) -> int:
        """Keep the rows of run ``i`` with finite features and at least one target; returns how many."""
        ok_z = np.all(np.isfinite(z), axis=1)
        ok_y = np.any(np.isfinite(tg), axis=1)
        self.dropped["nonfinite_features"] += int((~ok_z).sum())
        self.dropped["no_target"] += int((ok_z & ~ok_y).sum())
        keep = ok_z & ok_y
        self.features.append(z[keep])
        self.targets.append(tg[keep])
        self.true_targets.append(tt[keep])
        self.run.append(np.full(int(keep.sum()), i, dtype=np.int64))
        self.t.append(t[keep])
        return int(keep.sum())


@dataclass
class MismatchDataset:
    """Features, targets and provenance of the mismatch learning problem.

    Attributes:
        features: (n, d) feature vectors z in SI units (order ``spec.names``).
        targets: (n, 3) targets ``[dfy_front [N], dfy_rear [N], dr [rad/s]]``; NaN where undefined.
        run: (n,) run index of each row (see ``runs``).
        t: (n,) time of each row within its run [s].
        spec: the :class:`FeatureSpec` of ``features``.
        runs: one :class:`RunInfo` per run index.
        dropped: rows dropped while building, by reason (``nonfinite_features``, ``no_target``).
        meta: how the set was built (vehicle parameters, target options), JSON-serialisable.
        true_targets: (n, 3) the true mismatch at the state estimate (simulated logs,
            :func:`lmpcc.data.targets.true_mismatch`); NaN where the log has no truth.
    """

    features: np.ndarray
    targets: np.ndarray
    run: np.ndarray
    t: np.ndarray
    spec: FeatureSpec = field(default_factory=FeatureSpec)
    runs: tuple[RunInfo, ...] = ()
    dropped: dict[str, int] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    true_targets: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.features = np.asarray(self.features, dtype=float)
        self.targets = np.asarray(self.targets, dtype=float)
        if self.true_targets is None:
            self.true_targets = np.full(self.targets.shape, np.nan)
        self.true_targets = np.asarray(self.true_targets, dtype=float)
        if self.true_targets.shape != self.targets.shape:
            raise ValueError(
                f"MismatchDataset.true_targets has shape {self.true_targets.shape}, expected {self.targets.shape}"
            )
        self.run = np.asarray(self.run, dtype=np.int64)
        self.t = np.asarray(self.t, dtype=float)
        n = self.features.shape[0] if self.features.ndim == 2 else -1
        if self.features.ndim != 2 or self.features.shape[1] != self.spec.dim:
            raise ValueError(
                f"MismatchDataset.features has shape {self.features.shape}, expected (n, {self.spec.dim}) "
                f"for features {', '.join(self.spec.names)}"
            )
        if self.targets.shape != (n, len(TARGET_NAMES)):
            raise ValueError(f"MismatchDataset.targets has shape {self.targets.shape}, expected ({n}, 3)")
        for name in ("run", "t"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"MismatchDataset.{name} has shape {getattr(self, name).shape}, expected ({n},)")
        known = {r.run for r in self.runs}
        unknown = sorted(set(self.run.tolist()) - known)
        if unknown:
            raise ValueError(f"MismatchDataset.run refers to run(s) {unknown} without a RunInfo")
        self.runs = tuple(self.runs)

    # ------------------------------------------------------------------------------------------------
    # construction
    @classmethod
    def from_logs(
        cls,
        logs: Iterable[RunLog | str | Path],
        params: VehicleParams | None = None,
        spec: FeatureSpec | None = None,
        options: TargetOptions | None = None,
        sources: Sequence[str] | None = None,
        signals: str = "measured",
    ) -> MismatchDataset:
        """Build a data set from run logs (paths of Parquet logs or :class:`RunLog` objects).

        Args:
            logs: the runs, in order (run index = position).
            params: nominal vehicle parameters of the MPC model (default ``VehicleParams()``).
            spec: features (default :class:`FeatureSpec()`).
            options: :class:`TargetOptions` of the targets.
            sources: names for the runs (default: the paths, or ``run<i>`` for in-memory logs).
            signals: ``"measured"`` (the ``meas_*`` columns: what a controller sees, the default) or
                ``"true"`` (the plant's ``true_*`` columns: noise-free features and targets, the real
                mismatch of a simulated plant, for evaluation).
        """
        params = VehicleParams() if params is None else params
        spec = FeatureSpec() if spec is None else spec
        options = TargetOptions() if options is None else options
        if signals not in SIGNAL_SOURCES:
            raise ValueError(
                f"MismatchDataset.from_logs: signals = {signals!r} is invalid: allowed {', '.join(SIGNAL_SOURCES)}"
            )
        logs = list(logs)
        if not logs:
            raise ValueError("MismatchDataset.from_logs: logs is empty: give at least one run log")
        if sources is not None and len(sources) != len(logs):
            raise ValueError(f"MismatchDataset.from_logs: {len(sources)} sources for {len(logs)} logs")
        rows = _Rows()
        admitted = _AdmittedLogs()
        for i, item in enumerate(logs):
            log, source, where = _open_log(item, i, sources)
            admitted.admit(log, source, where)
            frame, z, tg, tt = _log_rows(log, params, spec, options, signals, where)
            n_kept = rows.add(i, frame["t"].to_numpy(dtype=float), z, tg, tt)
            md = log.metadata or {}
            rows.runs.append(
                RunInfo(
                    run=i,
                    source=source,
                    scenario=str(md.get("scenario", "")),
                    controller=str(md.get("controller", "")),
                    plant=str(md.get("plant", "")),
                    speed_kmh=_speed_kmh(md),
                    n_rows=len(frame),
                    n_kept=n_kept,
                )
            )
        meta = {"params": config.to_dict(params), "target_options": asdict(options), "version": DATASET_VERSION,
                "signals": signals}
        return cls(
            np.concatenate(rows.features), np.concatenate(rows.targets), np.concatenate(rows.run),
            np.concatenate(rows.t), spec, tuple(rows.runs), rows.dropped, meta,
            np.concatenate(rows.true_targets),
        )

    # ------------------------------------------------------------------------------------------------
    # access
    def __len__(self) -> int:
        return int(self.features.shape[0])

    @property
    def channels(self) -> tuple[str, ...]:
        return TARGET_NAMES

    def _channel_index(self, name: str) -> int:
        if name not in TARGET_NAMES:
            raise ValueError(f"MismatchDataset: channel = {name!r} is invalid: allowed {', '.join(TARGET_NAMES)}")
        return TARGET_NAMES.index(name)

    def target(self, name: str) -> np.ndarray:
        """(n,) targets of channel ``name`` (NaN where undefined)."""
        return self.targets[:, self._channel_index(name)]

    def true_target(self, name: str) -> np.ndarray:
        """(n,) true mismatch at the estimate of channel ``name`` (NaN where the log had no truth)."""
        return self.true_targets[:, self._channel_index(name)]

    def valid(self, name: str) -> np.ndarray:
        """(n,) mask of the rows with a finite target in channel ``name``."""
        return np.isfinite(self.target(name))

    def channel(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(z (m, d), y (m,)) of channel ``name`` over its rows with a finite target."""
        ok = self.valid(name)
        return self.features[ok], self.target(name)[ok]

    def subset(self, rows: np.ndarray) -> MismatchDataset:
        """The rows given by a boolean mask or an index array (runs and metadata kept)."""
        rows = np.asarray(rows)
        if rows.dtype == bool and rows.shape != (len(self),):
            raise ValueError(f"MismatchDataset.subset: mask has shape {rows.shape}, expected ({len(self)},)")
        return MismatchDataset(
            self.features[rows], self.targets[rows], self.run[rows], self.t[rows], self.spec, self.runs,
            dict(self.dropped), dict(self.meta), self.true_targets[rows],
        )

    # ------------------------------------------------------------------------------------------------
    # splits
    def select_runs(self, which: Callable[[RunInfo], bool] | Iterable[int | RunKey]) -> MismatchDataset:
        """Rows of the runs chosen by a predicate on :class:`RunInfo`, or by run indices / :class:`RunKey`."""
        return self.subset(np.isin(self.run, self._run_ids(which)))

    def _run_ids(self, which: Callable[[RunInfo], bool] | Iterable[int | RunKey]) -> list[int]:
        if callable(which):
            return [r.run for r in self.runs if which(r)]
        ids: list[int] = []
        for w in which:
            if isinstance(w, RunKey):
                hit = [r.run for r in self.runs if w.matches(r)]
                if not hit:
                    have = ", ".join(f"{r.scenario or '?'} {r.speed_kmh:g} km/h" for r in self.runs)
                    raise ValueError(f"MismatchDataset: no run matches {w} (runs: {have})")
                ids.extend(hit)
            elif isinstance(w, (int, np.integer)) and not isinstance(w, bool):
                if int(w) not in {r.run for r in self.runs}:
                    raise ValueError(f"MismatchDataset: run = {w!r} is invalid: allowed {[r.run for r in self.runs]}")
                ids.append(int(w))
            else:
                raise ValueError(f"MismatchDataset: run selector {w!r} is invalid: expected an int or RunKey")
        return ids

    def split_by_run(
        self, test: Callable[[RunInfo], bool] | Iterable[int | RunKey]
    ) -> tuple[MismatchDataset, MismatchDataset]:
        """(train, test): the test runs chosen by ``test`` (as in :meth:`select_runs`), the rest for training."""
        in_test = np.isin(self.run, self._run_ids(test))
        return self.subset(~in_test), self.subset(in_test)

    def split_paper(self) -> tuple[MismatchDataset, MismatchDataset]:
        """(train, test) of the paper: :data:`PAPER_TRAIN_RUNS` and :data:`PAPER_TEST_RUNS`.

        Runs of other manoeuvres are in neither; a missing manoeuvre raises ``ValueError`` naming it.
        """
        return self.select_runs(PAPER_TRAIN_RUNS), self.select_runs(PAPER_TEST_RUNS)

    def random_split(self, test_fraction: float = 0.2, seed: int = 0) -> tuple[MismatchDataset, MismatchDataset]:
        """(train, test) with a random ``test_fraction`` of the rows (seeded) in the test set."""
        config.check_range("MismatchDataset.random_split", "test_fraction", test_fraction, 0.0, 1.0)
        rng = np.random.default_rng(seed)
        n_test = round(test_fraction * len(self))
        perm = rng.permutation(len(self))
        mask = np.zeros(len(self), dtype=bool)
        mask[perm[:n_test]] = True
        return self.subset(~mask), self.subset(mask)

    # ------------------------------------------------------------------------------------------------
    # dictionaries
    def dictionary(
        self, n_max: int = 300, channels: Sequence[str] | None = None, method: str = "fps", seed: int = 0
    ) -> dict[str, np.ndarray]:
        """Row indices of a dictionary of at most ``n_max`` points per channel.

        ``method="fps"`` (default, §9): farthest-point subsampling, distances in z standardised with the
        channel's own rows (mean and std over the rows with a finite target); it covers the feature space
        but also picks isolated points first, e.g. the few rows of a rare high-slip state. (The features
        come from the state estimate; of the sensors behind it the gyro has outliers, the INS v_y has a
        slowly varying Gauss-Markov error and none: :mod:`lmpcc.sim.sensors`.)
        ``method="random"``: a uniform random subset (``seed``), which follows the data density instead.
        Returns ``{channel: indices into this data set}`` (selection order for fps).
        """
        if method not in DICTIONARY_METHODS:
            raise ValueError(
                f"MismatchDataset.dictionary: method = {method!r} is invalid: allowed {', '.join(DICTIONARY_METHODS)}"
            )
        channels = TARGET_NAMES if channels is None else tuple(channels)
        out: dict[str, np.ndarray] = {}
        for name in channels:
            rows = np.flatnonzero(self.valid(name))
            if rows.size == 0:
                raise ValueError(f"MismatchDataset.dictionary: channel {name!r} has no finite targets")
            if method == "fps":
                out[name] = rows[farthest_point_indices(self.features[rows], n_max)]
            else:
                rng = np.random.default_rng(seed)
                out[name] = rng.choice(rows, size=min(int(n_max), rows.size), replace=False)
        return out

    # ------------------------------------------------------------------------------------------------
    # summary and files
    def summary(self) -> dict[str, Any]:
        """JSON-ready description: sizes, per-channel counts/mean/std, runs, drop counts."""
        chans = {}
        for name in TARGET_NAMES:
            v = self.target(name)
            v = v[np.isfinite(v)]
            chans[name] = {
                "n": int(v.size),
                "mean": float(v.mean()) if v.size else None,
                "std": float(v.std()) if v.size else None,
                "rms": float(np.sqrt(np.mean(v * v))) if v.size else None,
            }
        used = sorted(set(self.run.tolist()))
        return {
            "n": len(self),
            "features": list(self.spec.names),
            "channels": chans,
            "runs": [r.to_dict() for r in self.runs if r.run in used],
            "dropped": dict(self.dropped),
        }

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (Parquet; columns ``z_<feature>``, the targets, ``run``, ``t``) atomically."""
        cols: dict[str, Any] = {f"z_{n}": self.features[:, i] for i, n in enumerate(self.spec.names)}
        cols.update({n: self.targets[:, i] for i, n in enumerate(TARGET_NAMES)})
        cols.update({n: self.true_targets[:, i] for i, n in enumerate(TRUE_TARGET_NAMES)})
        cols["run"] = self.run
        cols["t"] = self.t
        table = pa.table(cols)
        meta = {
            "version": DATASET_VERSION,
            "spec": self.spec.to_dict(),
            "runs": [r.to_dict() for r in self.runs],
            "dropped": self.dropped,
            "meta": self.meta,
        }
        table = table.replace_schema_metadata({_META_KEY: json.dumps(meta).encode("utf-8")})
        path = Path(path)
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
        return path

    @classmethod
    def load(cls, path: str | Path) -> MismatchDataset:
        """Read a file written by :meth:`save`; refuses other files with a ``ValueError``."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"data set file {str(path)!r} does not exist")
        table = pq.read_table(path)
        raw = (table.schema.metadata or {}).get(_META_KEY)
        if raw is None:
            raise ValueError(f"data set file {str(path)!r} has no lmpcc_dataset metadata (not written by save)")
        meta = json.loads(raw.decode("utf-8"))
        if meta.get("version") != DATASET_VERSION:
            raise ValueError(
                f"data set file {str(path)!r} has version {meta.get('version')!r}; this lmpcc reads {DATASET_VERSION}"
            )
        spec = FeatureSpec.from_dict(meta["spec"])
        need = [f"z_{n}" for n in spec.names] + list(TARGET_NAMES) + list(TRUE_TARGET_NAMES) + ["run", "t"]
        missing = [c for c in need if c not in table.column_names]
        if missing:
            raise ValueError(f"data set file {str(path)!r}: missing column(s) {', '.join(missing)}")

        def col(name: str) -> np.ndarray:
            return table.column(name).to_numpy()

        return cls(
            features=np.column_stack([col(f"z_{n}") for n in spec.names]) if table.num_rows else np.zeros((0, spec.dim)),
            targets=np.column_stack([col(n) for n in TARGET_NAMES]) if table.num_rows else np.zeros((0, 3)),
            run=col("run"),
            t=col("t"),
            spec=spec,
            runs=tuple(RunInfo.from_dict(r) for r in meta["runs"]),
            dropped={k: int(v) for k, v in meta["dropped"].items()},
            meta=meta["meta"],
            true_targets=np.column_stack([col(n) for n in TRUE_TARGET_NAMES]) if table.num_rows else np.zeros((0, 3)),
        )
