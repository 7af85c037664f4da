"""Test courses and manoeuvres: ISO 3888-2 double lane change, its collision-avoidance variant,
steady-state circle and step steer, and the footprint track check.

Public API::

    from lmpcc.scenarios import dlc, dlc_ca, get_scenario, check_footprint
    sc = get_scenario("dlc-ca", 60 / 3.6, VehicleParams())
    result = check_footprint(sc, log.X, log.Y, log.psi, params.length, params.width)
"""

from lmpcc.scenarios.iso3888 import SCENARIO_NAMES, Iso3888Layout, dlc, dlc_ca, get_scenario, iso3888_2_layout
from lmpcc.scenarios.manoeuvres import ConstantRadiusCircle, ConstantSpeedCircle, SteadyStateTarget, StepSteer
from lmpcc.scenarios.scenario import Edge, Gate, Obstacle, Scenario, StartState
from lmpcc.scenarios.track_check import GATE_RULES, TrackCheck, check_footprint, footprint_corners

__all__ = [
    "GATE_RULES",
    "SCENARIO_NAMES",
    "ConstantRadiusCircle",
    "ConstantSpeedCircle",
    "Edge",
    "Gate",
    "Iso3888Layout",
    "Obstacle",
    "Scenario",
    "StartState",
    "SteadyStateTarget",
    "StepSteer",
    "TrackCheck",
    "check_footprint",
    "dlc",
    "dlc_ca",
    "footprint_corners",
    "get_scenario",
    "iso3888_2_layout",
]
