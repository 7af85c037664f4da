"""lmpcc.control: reference path, MPCC formulation, solver back-ends and the controller.

Public API:

- :class:`ReferencePath` (arc-length spline, projection, contouring/lag errors);
- :class:`MPCCParams`, :class:`MPCCWeights`, :class:`SolverParams` (all settings, SI units);
- :class:`MPCCFormulation` with the :class:`MismatchHook` / :class:`VarianceHook` extension points;
- :class:`NLPSolver` (IPOPT, sqpmethod, FATROP back-ends);
- :class:`MPCCController`, :class:`ControlResult`, :class:`Command`, :class:`ControllerFailure`.
"""

from lmpcc.control.controller import Command, ControllerFailure, ControlResult, MPCCController
from lmpcc.control.mpcc import (
    COST_TERMS,
    INPUT_NAMES,
    STATE_NAMES,
    MismatchHook,
    MPCCFormulation,
    PredictionModel,
    VarianceHook,
)
from lmpcc.control.params import MPCCParams, MPCCWeights, SolverParams
from lmpcc.control.path import Projection, ReferencePath, contouring_lag
from lmpcc.control.solvers import NLPSolver, SolveOutput

__all__ = [
    "COST_TERMS",
    "INPUT_NAMES",
    "STATE_NAMES",
    "Command",
    "ControlResult",
    "ControllerFailure",
    "MPCCController",
    "MPCCFormulation",
    "MPCCParams",
    "MPCCWeights",
    "MismatchHook",
    "NLPSolver",
    "PredictionModel",
    "Projection",
    "ReferencePath",
    "SolveOutput",
    "SolverParams",
    "VarianceHook",
    "contouring_lag",
]
