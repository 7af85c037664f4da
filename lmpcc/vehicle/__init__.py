"""lmpcc.vehicle: parameters, tyres, the single-track prediction model of eq. (1), RK4.

Public API (see ``docs/architecture.md``):

- :mod:`~lmpcc.vehicle.params`: ``VehicleParams``, ``FialaParams``, ``InputLimits``;
- :mod:`~lmpcc.vehicle.backend`: ``NUMPY``, ``CASADI``, ``ops_for`` (one equation, numbers or symbols);
- :mod:`~lmpcc.vehicle.tyres`: ``fiala`` (exact), ``fiala_smooth`` (optimiser), ``sliding_angle``,
  ``lateral_capacity``;
- :mod:`~lmpcc.vehicle.single_track`: ``SingleTrack`` and the index constants, ``steady_state``,
  ``steady_state_for_lateral_acceleration``;
- :mod:`~lmpcc.vehicle.integrators`: ``rk4_step``;
- :mod:`~lmpcc.vehicle.bicycle`: analytic linear-bicycle gains.
"""

from lmpcc.vehicle import bicycle
from lmpcc.vehicle.backend import CASADI, NUMPY, Ops, ops_for
from lmpcc.vehicle.integrators import rk4_step
from lmpcc.vehicle.params import GRAVITY, FialaParams, InputLimits, VehicleParams
from lmpcc.vehicle.single_track import (
    DELTA,
    DFYF,
    DFYR,
    DR,
    DR_PLACEMENTS,
    FXF,
    FXR,
    INPUT_NAMES,
    MISMATCH_NAMES,
    N_INPUT,
    N_MISMATCH,
    N_STATE,
    PSI,
    STATE_NAMES,
    VX,
    VY,
    AxleForces,
    R,
    SingleTrack,
    SteadyState,
    X,
    Y,
    steady_state,
    steady_state_for_lateral_acceleration,
)
from lmpcc.vehicle.tyres import fiala, fiala_smooth, lateral_capacity, sliding_angle

__all__ = [
    "CASADI",
    "DELTA",
    "DFYF",
    "DFYR",
    "DR",
    "DR_PLACEMENTS",
    "FXF",
    "FXR",
    "GRAVITY",
    "INPUT_NAMES",
    "MISMATCH_NAMES",
    "NUMPY",
    "N_INPUT",
    "N_MISMATCH",
    "N_STATE",
    "PSI",
    "STATE_NAMES",
    "VX",
    "VY",
    "AxleForces",
    "FialaParams",
    "InputLimits",
    "Ops",
    "R",
    "SingleTrack",
    "SteadyState",
    "VehicleParams",
    "X",
    "Y",
    "bicycle",
    "fiala",
    "fiala_smooth",
    "lateral_capacity",
    "ops_for",
    "rk4_step",
    "sliding_angle",
    "steady_state",
    "steady_state_for_lateral_acceleration",
]
