"""The learned-model door: train a mismatch model on run logs, hold it, score it.

::

    from lmpcc.learn import MismatchModel, TrainSpec, train_from_logs

    model = train_from_logs(["data/paper"], TrainSpec(model="stp", kernel="matern52"), split="paper",
                            out="models/stp")
    same = MismatchModel.load("models/stp")
    mean_and_var = same.predict(same.train_set.features[:10])     # per channel, physical units

- :mod:`lmpcc.learn.spec`: :class:`TrainSpec`, what to train (model kind, kernel expression, likelihood,
  dictionary, starts, priors);
- :mod:`lmpcc.learn.training`: :func:`train` on a :class:`~lmpcc.data.dataset.MismatchDataset`, the fit policy;
- :mod:`lmpcc.learn.pipeline`: :func:`train_from_logs`, logs -> model folder, as ``lmpcc train``;
- :mod:`lmpcc.learn.mismatch_model`: :class:`MismatchModel`; :mod:`lmpcc.learn.model_folder` its files;
- :mod:`lmpcc.learn.calibration`: the calibrated variance, the latent one plus the plant's share of the
  noise (``evaluate-models`` reports its coverage; ``--variance calibrated`` hands it to the L-MPCC);
- :mod:`lmpcc.learn.evaluation`: the truth-scored test metrics of ``lmpcc evaluate-models``;
- :mod:`lmpcc.learn.logs`: which log files, which car, which rows.
"""

from lmpcc.learn.build import build_model
from lmpcc.learn.calibration import ChannelCalibration, calibrate, target_sensor_noise
from lmpcc.learn.evaluation import evaluate, evaluate_logs
from lmpcc.learn.logs import collect_logs, load_dataset
from lmpcc.learn.mismatch_model import MismatchModel
from lmpcc.learn.model_folder import check_model_json
from lmpcc.learn.pipeline import train_from_logs
from lmpcc.learn.spec import INITS, KERNELS, LIKELIHOODS, MODEL_KINDS, TrainSpec
from lmpcc.learn.training import hyperparameters, train

__all__ = [
    "ChannelCalibration",
    "INITS",
    "KERNELS",
    "LIKELIHOODS",
    "MODEL_KINDS",
    "MismatchModel",
    "TrainSpec",
    "build_model",
    "calibrate",
    "check_model_json",
    "collect_logs",
    "evaluate",
    "evaluate_logs",
    "hyperparameters",
    "load_dataset",
    "target_sensor_noise",
    "train",
    "train_from_logs",
]
