"""lmpcc.data: run-log schema and Parquet I/O (:mod:`lmpcc.data.log`), the physical plausibility of a log
(:func:`check_log`, :mod:`lmpcc.data.plausibility`), mismatch targets and data sets."""

from lmpcc.data.dataset import PAPER_TEST_RUNS, PAPER_TRAIN_RUNS, MismatchDataset, RunInfo, RunKey
from lmpcc.data.features import (
    DEFAULT_FEATURES,
    FEATURES,
    REFERENCE_FEATURES,
    FeatureSpec,
    feature_function,
    features,
    features_from_log,
)
from lmpcc.data.plausibility import check_log
from lmpcc.data.subsample import farthest_point_indices
from lmpcc.data.targets import TARGET_NAMES, TargetOptions, compute_targets

__all__ = [
    "DEFAULT_FEATURES",
    "FEATURES",
    "PAPER_TEST_RUNS",
    "PAPER_TRAIN_RUNS",
    "REFERENCE_FEATURES",
    "TARGET_NAMES",
    "FeatureSpec",
    "MismatchDataset",
    "RunInfo",
    "RunKey",
    "TargetOptions",
    "check_log",
    "compute_targets",
    "farthest_point_indices",
    "feature_function",
    "features",
    "features_from_log",
]
