"""lmpcc.models: probabilistic models of the vehicle-model mismatch.

Public API (single-output models share :class:`ProbabilisticModel`): :class:`LaplaceGP` (GP prior +
Student-t likelihood + Laplace: the paper's STP; any factorised likelihood), :class:`ExactGP` (Gaussian
baseline), the likelihoods (Gaussian, Student-t, logistic, contaminated Gaussian, and
:class:`FactorizedLikelihood` for a user's own ``log_prob``),
:func:`fit` (hyperparameter training), :class:`Standardize`, :class:`Posterior` (frozen a/C export form).
"""

from lmpcc.models.base import Prediction, ProbabilisticModel
from lmpcc.models.exact_gp import ExactGP
from lmpcc.models.fit import FitRecord, fit
from lmpcc.models.kernels import default_kernel, kernel_spec
from lmpcc.models.laplace import (
    LaplaceConvergenceWarning,
    LaplaceDiagnostics,
    LaplaceModeError,
    LaplaceOptions,
)
from lmpcc.models.laplace_gp import LaplaceGP
from lmpcc.models.likelihoods import (
    ContaminatedGaussianLikelihood,
    FactorizedLikelihood,
    GaussianLikelihood,
    LogisticLikelihood,
    NoVarianceError,
    StudentTLikelihood,
    register_likelihood,
)
from lmpcc.models.posterior import KernelSpec, Posterior
from lmpcc.models.transforms import Standardize
from lmpcc.models.inducing import greedy_inducing, kmeans_inducing, select_inducing
from lmpcc.models.multi_output import IndependentMultiOutput
from lmpcc.models.persistence import CorruptModelFileError, ModelFileError, ModelMismatchError, load, save
from lmpcc.models.sparse import SVGP, SparseGP, train_minibatch
from lmpcc.models.sparse_student_t import SparseStudentT
from lmpcc.models.student_t_process import StudentTProcess

__all__ = [
    "ContaminatedGaussianLikelihood",
    "CorruptModelFileError",
    "FactorizedLikelihood",
    "LogisticLikelihood",
    "register_likelihood",
    "IndependentMultiOutput",
    "ModelFileError",
    "ModelMismatchError",
    "SVGP",
    "SparseGP",
    "SparseStudentT",
    "StudentTProcess",
    "greedy_inducing",
    "kmeans_inducing",
    "load",
    "save",
    "select_inducing",
    "train_minibatch",
    "ExactGP",
    "FitRecord",
    "GaussianLikelihood",
    "KernelSpec",
    "LaplaceConvergenceWarning",
    "LaplaceDiagnostics",
    "LaplaceGP",
    "LaplaceModeError",
    "LaplaceOptions",
    "NoVarianceError",
    "Posterior",
    "Prediction",
    "ProbabilisticModel",
    "Standardize",
    "StudentTLikelihood",
    "default_kernel",
    "fit",
    "kernel_spec",
]
