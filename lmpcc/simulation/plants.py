"""The plant a :class:`~lmpcc.simulation.spec.SimulationSpec` names, built around its car."""

from __future__ import annotations

from typing import Any

from lmpcc.simulation.spec import PLANTS

__all__ = ["make_plant"]


def make_plant(name: str, *, mu: float | None = None, seed: int = 0, sensors: Any = None,
               vehicle: Any = None) -> Any:
    """The plant ``name`` (``highfidelity`` | ``commonroad``) with ``sensors`` (default: the test-vehicle
    defaults) seeded by ``seed``.

    ``vehicle`` (:func:`lmpcc.sim.vehicles.resolve_vehicle`: None, a name of
    :data:`lmpcc.sim.vehicles.VEHICLES`, a vehicle file or :class:`VehicleParams`) is the car: on the
    double-track plant any nominal vehicle (default the sedan), on the commonroad plant one of its own
    parameter sets (default the BMW 320i). ``mu`` (double-track plant only) sets the road friction *and*
    the nominal ``tyre.mu`` of the vehicle parameters the controllers are given: the MPC knows the road,
    the mismatch stays structural.
    """
    from lmpcc.sim.factory import make_plant as build
    from lmpcc.sim.vehicles import COMMONROAD_IDS, commonroad_id, resolve_vehicle

    params = resolve_vehicle(vehicle)
    if name == "highfidelity":
        if mu is not None:
            from lmpcc.config import replace
            from lmpcc.vehicle.params import VehicleParams

            base = params if params is not None else VehicleParams()
            params = replace(base, tyre=replace(base.tyre, mu=float(mu)))
        return build("double_track", seed=seed, vehicle=params, sensors=sensors)
    if name == "commonroad":
        if mu is not None:
            raise ValueError("--mu is invalid with --plant commonroad: its tyre data fix the friction")
        if params is None:
            return build("commonroad_mb", seed=seed, sensors=sensors)
        vid = commonroad_id(params)
        if vid is None:
            raise ValueError(
                f"vehicle = {vehicle!r} is invalid with plant 'commonroad': it drives its own cars only "
                f"({', '.join(COMMONROAD_IDS)}); other cars run on --plant highfidelity"
            )
        return build("commonroad_mb", seed=seed, sensors=sensors, vehicle_id=vid)
    raise ValueError(f"plant = {name!r} is invalid: allowed {', '.join(map(repr, PLANTS))}")
