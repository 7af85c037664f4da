"""Build a plant by name, as the simulation specs and the CLI ask for one."""

from __future__ import annotations

from typing import Any

from lmpcc import config
from lmpcc.sim.commonroad import CommonRoadParams, CommonRoadPlant
from lmpcc.sim.double_track_plant import DoubleTrackPlant
from lmpcc.sim.params import DoubleTrackParams
from lmpcc.sim.sensors import SensorParams
from lmpcc.vehicle.params import VehicleParams

__all__ = ["PLANTS", "make_plant"]

PLANTS = ("double_track", "commonroad_mb")
"""Plant names accepted by :func:`make_plant`."""


def make_plant(
    name: str = "double_track",
    *,
    seed: int = 0,
    noise: bool = True,
    vehicle: VehicleParams | None = None,
    mu: float | None = None,
    sensors: SensorParams | None = None,
    **overrides: Any,
) -> Any:
    """A plant with default sensors (or noise-free ones), seeded.

    Args:
        name: ``"double_track"`` (the project's plant) or ``"commonroad_mb"`` (BMW 320i multi-body).
        seed: sensor noise seed.
        noise: False gives exact sensors.
        sensors: the sensor settings (default :class:`SensorParams`' test-vehicle defaults); ``seed``
            replaces their seed.
        vehicle: nominal vehicle of the double-track plant (default the sedan); not for commonroad.
        mu: road friction of the double-track plant (default the vehicle's); not for commonroad, whose
            tyre data fix the friction.
        overrides: further fields of :class:`DoubleTrackParams` / :class:`CommonRoadParams`.
    """
    if sensors is not None and not isinstance(sensors, SensorParams):
        raise ValueError(f"make_plant: sensors = {sensors!r} is invalid: expected SensorParams or None")
    if not noise:
        sensors = SensorParams.noise_free(seed=seed)
    else:
        sensors = SensorParams(seed=seed) if sensors is None else config.replace(sensors, seed=seed)
    if name == "double_track":
        cfg = DoubleTrackParams(sensors=sensors, mu=mu, **({"vehicle": vehicle} if vehicle is not None else {}))
        return DoubleTrackPlant(config.replace(cfg, **overrides) if overrides else cfg)
    if name == "commonroad_mb":
        if vehicle is not None or mu is not None:
            raise ValueError(
                "make_plant: vehicle and mu are invalid for 'commonroad_mb' (its parameter set and tyre data fix "
                "them); use vehicle_id in the overrides"
            )
        return CommonRoadPlant(CommonRoadParams(sensors=sensors, **overrides))
    raise ValueError(f"make_plant: name = {name!r} is invalid: allowed {', '.join(PLANTS)}")


def actuator_lags(plant: Any) -> tuple[float, float]:
    """(steering, longitudinal-force) lag time constants [s] of ``plant``'s actuators, (0, 0) if it has none.

    A controller is given them as it is given the nominal vehicle parameters: an actuator's bandwidth is
    a data-sheet value (:attr:`lmpcc.control.params.MPCCParams.steer_lag`). A controller that ignores
    a first-order steering lag commands a wheel angle that arrives tau later, which near the limit is
    enough to leave the offset lane (docs/results.md, "Measurements behind choices in the code").
    """
    act = getattr(getattr(plant, "config", None), "actuators", None)
    if act is None:
        return 0.0, 0.0
    return float(act.steer_tau), float(act.fx_tau)
