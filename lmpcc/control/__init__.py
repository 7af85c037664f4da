"""lmpcc.control: reference path, the MPCC's OCP, its learned door, solver back-ends and the controller.

Public API:

- :class:`ReferencePath` (arc-length spline, projection, contouring/lag errors);
- :class:`MPCCParams`, :class:`MPCCWeights`, :class:`SolverParams` (all settings, SI units);
- :class:`MPCCFormulation`, the composition of the OCP's parts (:mod:`lmpcc.control.ocp`);
- the learned door :class:`LearnedHook` and the L-MPCC: :func:`build_lmpcc`, :class:`LMPCCOptions`,
  :func:`learned_hook` (:mod:`lmpcc.control.learned`);
- :class:`NLPSolver` (IPOPT, sqpmethod, FATROP back-ends);
- :class:`MPCCController`, :class:`ControlResult`, :class:`Command`, :class:`ControllerFailure`.
"""

from lmpcc.control.controller import Command, ControllerFailure, ControlResult, MPCCController
from lmpcc.control.learned import LearnedHook, LMPCCOptions, build_lmpcc, learned_hook
from lmpcc.control.mpcc import MPCCFormulation
from lmpcc.control.ocp import COST_TERMS, INPUT_NAMES, STATE_NAMES, PredictionModel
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
    "LMPCCOptions",
    "LearnedHook",
    "MPCCController",
    "MPCCFormulation",
    "MPCCParams",
    "MPCCWeights",
    "NLPSolver",
    "PredictionModel",
    "Projection",
    "ReferencePath",
    "SolveOutput",
    "SolverParams",
    "build_lmpcc",
    "contouring_lag",
    "learned_hook",
]
