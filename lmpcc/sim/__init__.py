"""Simulated plants behind one interface: the double-track plant (default) and the commonroad
multi-body adapter; actuators and sensors.

See :mod:`lmpcc.sim.plant` for the interface (:class:`Plant`, :class:`Measurement`,
:class:`ActuatorCommand`, :class:`PlantInitialState`, :class:`PlantFailure`).
"""

from lmpcc.sim.actuators import ActuatorParams
from lmpcc.sim.commonroad import CommonRoadParams, CommonRoadPlant, commonroad_vehicle_params
from lmpcc.sim.double_track import DoubleTrack
from lmpcc.sim.double_track_plant import DoubleTrackPlant, DoubleTrackTruth
from lmpcc.sim.factory import PLANTS, actuator_lags, make_plant
from lmpcc.sim.params import DoubleTrackParams
from lmpcc.sim.plant import (
    SIGNALS,
    ActuatorCommand,
    Measurement,
    Plant,
    PlantFailure,
    PlantInitialState,
    PlantTruth,
)
from lmpcc.sim.sensors import ChannelNoise, SensorParams, Sensors, load_sensor_params

__all__ = [
    "PLANTS",
    "SIGNALS",
    "ActuatorCommand",
    "ActuatorParams",
    "ChannelNoise",
    "CommonRoadParams",
    "CommonRoadPlant",
    "DoubleTrack",
    "DoubleTrackParams",
    "DoubleTrackPlant",
    "DoubleTrackTruth",
    "Measurement",
    "Plant",
    "PlantFailure",
    "PlantInitialState",
    "PlantTruth",
    "SensorParams",
    "Sensors",
    "load_sensor_params",
    "actuator_lags",
    "commonroad_vehicle_params",
    "make_plant",
]
