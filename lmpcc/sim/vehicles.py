"""Named cars: the nominal :class:`~lmpcc.vehicle.params.VehicleParams` a plant is built around.

The double-track plant is built around any nominal vehicle (its Magic Formula tyres calibrated to that
vehicle's Fiala axles), so the same car can be driven on both plants: ``bmw320i`` on the double-track
plant is the commonroad BMW 320i's mass, inertia, geometry and tyre fit
(:func:`lmpcc.sim.commonroad.commonroad_vehicle_params`). A mismatch model learned on one plant then
fits the other plant's controller (the same nominal model), which is what a transfer test needs.

Names (:data:`VEHICLES`):

- ``sedan``: the project's default car (:class:`VehicleParams()`; vehicle-mpcc.md §1).
- ``ford_escort``, ``bmw320i``, ``vw_vanagon``: commonroad parameter sets 1, 2, 3 as fitted by
  :func:`~lmpcc.sim.commonroad.commonroad_vehicle_params`. The commonroad plant drives only these.

A value that is not a name is read as a vehicle file (TOML / YAML / JSON of :class:`VehicleParams`).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

from lmpcc.vehicle.params import VehicleParams

__all__ = ["COMMONROAD_IDS", "VEHICLES", "commonroad_id", "resolve_vehicle", "vehicle_label", "vehicle_preset"]

COMMONROAD_IDS = {"ford_escort": 1, "bmw320i": 2, "vw_vanagon": 3}
"""Name -> commonroad parameter set."""

VEHICLES = ("sedan", *COMMONROAD_IDS)
"""Names accepted by :func:`vehicle_preset` (and ``--vehicle``)."""


@lru_cache(maxsize=None)  # frozen parameters; specs check the car on every construction (sweeps build hundreds)
def vehicle_preset(name: str) -> VehicleParams:
    """The nominal parameters of the named car (:data:`VEHICLES`)."""
    if name == "sedan":
        return VehicleParams()
    if name in COMMONROAD_IDS:
        from lmpcc.sim.commonroad import commonroad_vehicle_params

        return commonroad_vehicle_params(COMMONROAD_IDS[name])
    raise ValueError(f"vehicle = {name!r} is invalid: allowed {', '.join(map(repr, VEHICLES))} or a vehicle file")


def resolve_vehicle(value: Any, where: str = "vehicle") -> VehicleParams | None:
    """``value`` as parameters: None stays None (the plant's own car), a :class:`VehicleParams` itself, a
    name of :data:`VEHICLES` its preset, any other string or path a vehicle file. ``where`` names the
    field in errors."""
    if value is None or isinstance(value, VehicleParams):
        return value
    if isinstance(value, str) and value in VEHICLES:
        return vehicle_preset(value)
    if isinstance(value, (str, Path)):
        path = Path(value)
        if not path.is_file():
            raise ValueError(
                f"{where} = {str(value)!r} is invalid: not a vehicle name ({', '.join(VEHICLES)}) and no such file"
            )
        try:
            return VehicleParams.load(path)
        except (ValueError, KeyError, TypeError, OSError) as exc:
            raise ValueError(f"{where} = {str(value)!r}: not a vehicle file: {exc}") from None
    raise ValueError(
        f"{where} = {value!r} is invalid: expected None, a vehicle name ({', '.join(VEHICLES)}), a file or VehicleParams"
    )


def commonroad_id(params: VehicleParams) -> int | None:
    """The commonroad parameter set whose fitted :class:`VehicleParams` equal ``params`` (else None)."""
    for name, vid in COMMONROAD_IDS.items():
        if vehicle_preset(name) == params:
            return vid
    return None


def vehicle_label(value: Any) -> str | None:
    """How reports name ``value``: its name, the name of the preset it equals, ``"custom"`` or None."""
    if value is None:
        return None
    if isinstance(value, str) and value in VEHICLES:
        return value
    params = resolve_vehicle(value)
    for name in VEHICLES:
        if vehicle_preset(name) == params:
            return name
    return "custom"
