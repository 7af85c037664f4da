"""ISO 3888-2 obstacle-avoidance double lane change and its collision-avoidance variant.

Layout (left-hand manoeuvre, y to the left, vehicle width w, x measured from the entry x_e):

====== ============= ============ ========================= ================================
 sect.  name          x from x_e   width B                   lateral centre
====== ============= ============ ========================= ================================
 1      entry lane    0 - 12       B1 = 1.1 w + 0.25         0
 2      gap           12 - 25.5    --                        --
 3      offset lane   25.5 - 36.5  B3 = w + 1.0              B1/2 + 1.0 + B3/2 (1 m gap edge-to-edge)
 4      gap           36.5 - 49    --                        --
 5      exit lane     49 - 61      B5 = max(1.3 w + 0.25, 3) (B5 - B1)/2 (right edge in line with lane 1)
====== ============= ============ ========================= ================================

For w = 1.85 m: B1 = 2.285, B3 = 2.85, B5 = 3.0 m; centres 0, 3.5675, 0.3575 m; 61 m in total
(``shared/reference/vehicle-mpcc.md`` §6; section data as in the Chrono and iso_maneuvers
implementations; B5 is read as "1.3 w + 0.25 but at least 3 m", which is 3.0 m for every car narrower
than 2.11 m, like Chrono's fixed 3.0 m).

The road is straight; the entry is at x = 100 m after a 100 m run-up that settles the speed, and an exit
straight follows the last section.

- :func:`dlc`: the cone course itself. Gates = the three lanes, edges = the cone lines, no obstacles,
  reference = waypoints through the gate centres, no prioritisation.
- :func:`dlc_ca`: collision-avoidance prioritisation. The blocked lanes become obstacles (O1 covers
  lane 1 over section 3, O2 covers the offset lane over section 5), the road is bounded by the right
  edge of lane 1 and the left edge of the offset lane, the reference is the straight lane-1 centreline,
  prioritisation is on; no cone gates are enforced.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lmpcc.config import check_range
from lmpcc.scenarios.scenario import Edge, Gate, Obstacle, Scenario, StartState

__all__ = ["SCENARIO_NAMES", "Iso3888Layout", "dlc", "dlc_ca", "get_scenario", "iso3888_2_layout"]

SCENARIO_NAMES: tuple[str, ...] = ("dlc", "dlc-ca")
"""Names accepted by :func:`get_scenario`."""

# Section lengths of ISO 3888-2 [m]: entry lane, gap, offset lane, gap, exit lane.
SECTION_LENGTHS: tuple[float, float, float, float, float] = (12.0, 13.5, 11.0, 12.5, 12.0)
LANE_GAP = 1.0  # lateral gap between the entry lane's left edge and the offset lane's right edge [m]
MAX_SPEED = 50.0  # [m/s]; a higher "speed" is almost certainly a km/h value passed by mistake


@dataclass(frozen=True)
class Iso3888Layout:
    """The three lane sections of an ISO 3888-2 course, built for one vehicle width.

    Attributes:
        vehicle_width: w [m].
        x_entry: x of the course entry (start of lane 1) [m].
        lane1, lane3, lane5: entry, offset and exit lanes.
    """

    vehicle_width: float
    x_entry: float
    lane1: Gate
    lane3: Gate
    lane5: Gate

    @property
    def lanes(self) -> tuple[Gate, Gate, Gate]:
        """The lanes in driving order."""
        return (self.lane1, self.lane3, self.lane5)

    @property
    def x_exit(self) -> float:
        """End of the last section [m] (x_entry + 61 m)."""
        return self.lane5.x_end

    @property
    def length(self) -> float:
        """Total course length [m] (61 m)."""
        return self.x_exit - self.x_entry


def iso3888_2_layout(vehicle_width: float, x_entry: float = 100.0) -> Iso3888Layout:
    """Lane sections of ISO 3888-2 for a car of width ``vehicle_width`` [m] entering at ``x_entry`` [m]."""
    check_range("iso3888_2_layout", "vehicle_width", vehicle_width, 0.0, 3.0, unit="m")
    check_range("iso3888_2_layout", "x_entry", x_entry, unit="m")
    w = float(vehicle_width)
    b1 = 1.1 * w + 0.25
    b3 = w + 1.0
    b5 = max(1.3 * w + 0.25, 3.0)
    l1, g2, l3, g4, l5 = SECTION_LENGTHS
    x1 = float(x_entry)
    x3 = x1 + l1 + g2
    x5 = x3 + l3 + g4
    lane1 = Gate("lane 1 (entry)", x1, x1 + l1, 0.0, b1)
    lane3 = Gate("lane 3 (offset)", x3, x3 + l3, 0.5 * b1 + LANE_GAP + 0.5 * b3, b3)
    lane5 = Gate("lane 5 (exit)", x5, x5 + l5, 0.5 * (b5 - b1), b5)
    return Iso3888Layout(w, x1, lane1, lane3, lane5)


def _check_common(speed: float, run_up: float, exit_length: float) -> None:
    check_range("scenario", "speed", speed, 0.0, MAX_SPEED, high_open=False,
                unit="m/s (the CLI takes km/h; convert with / 3.6)")
    check_range("scenario", "run_up", run_up, 0.0, unit="m")
    check_range("scenario", "exit_length", exit_length, 0.0, unit="m")


def _cones(lanes: tuple[Gate, ...], spacing: float, base_radius: float) -> tuple[tuple[float, float], ...]:
    pts = []
    for lane in lanes:
        pts.extend((float(x), float(y)) for x, y in lane.cones(spacing, base_radius))
    return tuple(pts)


def _straight(x0: float, x1: float, y: float, step: float) -> list[tuple[float, float]]:
    n = max(1, int(math.ceil((x1 - x0) / step - 1e-9)))
    return [(x0 + (x1 - x0) * i / n, y) for i in range(n + 1)]


def dlc(
    width: float,
    speed: float,
    *,
    x_entry: float = 100.0,
    run_up: float = 100.0,
    exit_length: float = 60.0,
    cone_spacing: float = 3.0,
    cone_base_radius: float = 0.15,
) -> Scenario:
    """ISO 3888-2 double lane change for a car of width ``width`` [m] at entry speed ``speed`` [m/s].

    Reference waypoints: the lane centreline of the run-up (every 10 m), the entry, centre and exit of
    each lane, and the exit straight at the lane-5 centre. Edges: the six cone lines, each over its
    section. The run starts ``run_up`` metres before the entry at the reference speed and ends
    ``exit_length`` metres after the last section.
    """
    _check_common(speed, run_up, exit_length)
    lay = iso3888_2_layout(width, x_entry)
    x0 = lay.x_entry - run_up
    x_end = lay.x_exit + exit_length
    ref: list[tuple[float, float]] = _straight(x0, lay.lane1.x_start, 0.0, 10.0)[:-1]
    for lane in lay.lanes:
        ref += [(lane.x_start, lane.y_centre), (lane.x_centre, lane.y_centre), (lane.x_end, lane.y_centre)]
    ref += _straight(lay.x_exit, x_end, lay.lane5.y_centre, 10.0)[1:]
    edges = []
    for lane in lay.lanes:
        edges.append(Edge(f"{lane.name} left cone line", lane.y_left, "left", lane.x_start, lane.x_end))
        edges.append(Edge(f"{lane.name} right cone line", lane.y_right, "right", lane.x_start, lane.x_end))
    return Scenario(
        name="dlc",
        gates=lay.lanes,
        lanes=lay.lanes,
        edges=tuple(edges),
        obstacles=(),
        reference=tuple(ref),
        v_ref=float(speed),
        start=StartState(X=x0, Y=0.0, psi=0.0, vx=float(speed)),
        x_end=x_end,
        prioritisation=False,
        cones=_cones(lay.lanes, cone_spacing, cone_base_radius),
        description=f"ISO 3888-2 double lane change, w = {width:g} m, entry {speed * 3.6:.1f} km/h",
    )


DEFAULT_DETECTION_RANGE = 15.0
"""Distance [m] from the vehicle's front at which the dlc-ca obstacles become known to the controller."""


def dlc_ca(
    width: float,
    speed: float,
    *,
    x_entry: float = 100.0,
    run_up: float = 100.0,
    exit_length: float = 60.0,
    detection_range: float | None = DEFAULT_DETECTION_RANGE,
) -> Scenario:
    """Double lane change with collision-avoidance prioritisation (width [m], entry speed [m/s]).

    ``detection_range`` [m]: the obstacles become known to the controller only when they are that close to
    the vehicle's front (``None``: known from the start). Known from the start, the wide corridor lets the
    controller begin the swerve a whole horizon early, and the course is no longer at the limit of
    handling. The default 15 m (an obstacle that appears 0.8 s ahead at 65 km/h) makes it an evasive
    manoeuvre; the limits measured with each range are in docs/results.md.

    Same layout as :func:`dlc`; O1 blocks lane 1 over the offset-lane section (x = 125.5-136.5 m at the
    default entry) and O2 blocks the offset lane over the exit-lane section (x = 149-161 m). The road
    edges are y = -B1/2 (right edge of lane 1) and y = y3 + B3/2 (left edge of the offset lane) along
    the whole road; the reference is the straight lane-1 centreline y = 0.
    """
    _check_common(speed, run_up, exit_length)
    lay = iso3888_2_layout(width, x_entry)
    x0 = lay.x_entry - run_up
    x_end = lay.x_exit + exit_length
    l1, l3, l5 = lay.lanes
    o1 = Obstacle.from_bounds("O1", l3.x_start, l3.x_end, l1.y_right, l1.y_left)
    o2 = Obstacle.from_bounds("O2", l5.x_start, l5.x_end, l3.y_right, l3.y_left)
    edges = (Edge("right road edge", l1.y_right, "right"), Edge("left road edge", l3.y_left, "left"))
    return Scenario(
        name="dlc-ca",
        gates=(),
        lanes=lay.lanes,
        edges=edges,
        obstacles=(o1, o2),
        reference=((x0, 0.0), (x_end, 0.0)),
        v_ref=float(speed),
        start=StartState(X=x0, Y=0.0, psi=0.0, vx=float(speed)),
        x_end=x_end,
        prioritisation=True,
        cones=(),
        detection_range=detection_range,
        description=(
            f"ISO 3888-2 layout with blocked lanes as obstacles (collision-avoidance prioritisation), "
            f"w = {width:g} m, entry {speed * 3.6:.1f} km/h"
        ),
    )


def get_scenario(name: str, speed: float, vehicle_params, **kwargs) -> Scenario:
    """Scenario ``name`` (``"dlc"`` or ``"dlc-ca"``) at entry speed ``speed`` [m/s] for the car's width.

    ``vehicle_params`` is a :class:`lmpcc.vehicle.params.VehicleParams` (only ``width`` is used);
    further keyword arguments go to :func:`dlc` / :func:`dlc_ca`.
    """
    builders = {"dlc": dlc, "dlc-ca": dlc_ca}
    if name not in builders:
        raise ValueError(f"scenario = {name!r} is invalid: allowed {', '.join(map(repr, SCENARIO_NAMES))}")
    width = getattr(vehicle_params, "width", None)
    if width is None:
        raise ValueError(f"vehicle_params = {vehicle_params!r} is invalid: expected VehicleParams (with a width)")
    return builders[name](float(width), speed, **kwargs)
