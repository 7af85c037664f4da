"""Scenario data: lane sections (gates), road edges, obstacles, reference waypoints and start state.

A :class:`Scenario` is plain, frozen data in the road frame: x along the straight road [m], y to the
left [m], heading psi counter-clockwise from the x axis [rad]. Controllers read the reference, the
edges and the obstacles from it; the track check (:mod:`lmpcc.scenarios.track_check`) reads the gates,
the edges and the obstacles; plots read everything.

- :class:`Gate`: a lane section x_start <= x <= x_end in which the body must stay between the cone
  lines y_right <= y <= y_left (the track limits are tangential to the cone bases).
- :class:`Edge`: a straight road edge y = const over x_start <= x <= x_end; a ``"left"`` edge bounds
  the road from the left (the car must keep y <= edge.y), a ``"right"`` edge from the right.
- :class:`Obstacle`: a rectangle (centre, length along its heading, width, heading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lmpcc import config
from lmpcc.config import check_range

__all__ = ["Edge", "Gate", "Obstacle", "Scenario", "StartState"]

_SIDES = ("left", "right")


def _check_finite(owner: str, name: str, value: float, unit: str = "m") -> None:
    check_range(owner, name, value, unit=unit)  # NaN fails; infinities are excluded by the open range


@dataclass(frozen=True)
class Gate:
    """Lane section bounded by two cone lines.

    Attributes:
        name: label used in track-check reports, e.g. ``"lane 3 (offset)"``.
        x_start, x_end: longitudinal extent [m], x_end > x_start.
        y_centre: lateral centre of the lane [m] (positive to the left).
        width: lane width between the cone lines [m].
    """

    name: str
    x_start: float
    x_end: float
    y_centre: float
    width: float

    def __post_init__(self) -> None:
        o = f"Gate({self.name!r})"
        _check_finite(o, "x_start", self.x_start)
        _check_finite(o, "x_end", self.x_end)
        _check_finite(o, "y_centre", self.y_centre)
        check_range(o, "width", self.width, 0.0, 100.0, unit="m")
        if not self.x_end > self.x_start:
            raise ValueError(
                f"{o}.x_end = {self.x_end!r} is invalid: must be greater than x_start = {self.x_start!r} m"
            )

    @property
    def length(self) -> float:
        """Section length x_end - x_start [m]."""
        return self.x_end - self.x_start

    @property
    def y_left(self) -> float:
        """Left cone line y_centre + width/2 [m]."""
        return self.y_centre + 0.5 * self.width

    @property
    def y_right(self) -> float:
        """Right cone line y_centre - width/2 [m]."""
        return self.y_centre - 0.5 * self.width

    @property
    def x_centre(self) -> float:
        """Middle of the section [m]."""
        return 0.5 * (self.x_start + self.x_end)

    def cones(self, spacing: float = 3.0, base_radius: float = 0.15) -> np.ndarray:
        """Cone centres ``(n, 2)`` along both cone lines, left line first.

        Cones are evenly spaced from x_start to x_end with at most ``spacing`` metres between them
        (5 per line for the 11-12 m sections of ISO 3888-2) and sit ``base_radius`` outside the lane,
        so that the lane boundary is tangential to the cone bases.
        """
        check_range("Gate.cones", "spacing", spacing, 0.0, unit="m")
        check_range("Gate.cones", "base_radius", base_radius, 0.0, low_open=False, unit="m")
        n = int(math.ceil(self.length / spacing - 1e-9)) + 1
        xs = np.linspace(self.x_start, self.x_end, n)
        left = np.column_stack([xs, np.full(n, self.y_left + base_radius)])
        right = np.column_stack([xs, np.full(n, self.y_right - base_radius)])
        return np.vstack([left, right])


@dataclass(frozen=True)
class Edge:
    """Straight road edge y = ``y`` over ``x_start <= x <= x_end``.

    Attributes:
        name: label used in reports, e.g. ``"right edge"``.
        y: lateral position of the edge [m].
        side: ``"left"`` (road lies to its right: keep y <= edge.y) or ``"right"`` (keep y >= edge.y).
        x_start, x_end: extent along the road [m]; infinite by default (the edge runs along the whole road).
    """

    name: str
    y: float
    side: str
    x_start: float = -math.inf
    x_end: float = math.inf

    def __post_init__(self) -> None:
        o = f"Edge({self.name!r})"
        _check_finite(o, "y", self.y)
        if self.side not in _SIDES:
            raise ValueError(f"{o}.side = {self.side!r} is invalid: allowed 'left', 'right'")
        for name in ("x_start", "x_end"):
            if math.isnan(float(getattr(self, name))):
                raise ValueError(f"{o}.{name} = nan is invalid: expected a real number or +-inf")
        if not self.x_end > self.x_start:
            raise ValueError(
                f"{o}.x_end = {self.x_end!r} is invalid: must be greater than x_start = {self.x_start!r} m"
            )

    def signed_distance(self, X: Any, Y: Any) -> Any:
        """Distance from the point(s) to the edge line, positive on the road side [m].

        ``X`` only broadcasts (the edge is straight); the extent x_start..x_end is not applied.
        """
        X = np.asarray(X, dtype=float)
        Y = np.asarray(Y, dtype=float)
        d = self.y - Y if self.side == "left" else Y - self.y
        return d + 0.0 * X


@dataclass(frozen=True)
class Obstacle:
    """Rectangular obstacle.

    Attributes:
        name: label, e.g. ``"O1"``.
        x_centre, y_centre: centre [m].
        length: extent along the obstacle heading [m].
        width: extent across it [m].
        heading: orientation of the length axis [rad] (0 = along the road).
    """

    name: str
    x_centre: float
    y_centre: float
    length: float
    width: float
    heading: float = 0.0

    def __post_init__(self) -> None:
        o = f"Obstacle({self.name!r})"
        _check_finite(o, "x_centre", self.x_centre)
        _check_finite(o, "y_centre", self.y_centre)
        check_range(o, "length", self.length, 0.0, 1000.0, unit="m")
        check_range(o, "width", self.width, 0.0, 1000.0, unit="m")
        check_range(o, "heading", self.heading, -2 * math.pi, 2 * math.pi, unit="rad")

    @classmethod
    def from_bounds(cls, name: str, x_min: float, x_max: float, y_min: float, y_max: float) -> Obstacle:
        """Axis-aligned obstacle covering ``[x_min, x_max] x [y_min, y_max]``."""
        return cls(name, 0.5 * (x_min + x_max), 0.5 * (y_min + y_max), x_max - x_min, y_max - y_min)

    def corners(self) -> np.ndarray:
        """Corner points ``(4, 2)``: front-left, front-right, rear-right, rear-left (in its own frame)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        hl, hw = 0.5 * self.length, 0.5 * self.width
        local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([self.x_centre, self.y_centre])

    @property
    def x_min(self) -> float:
        """Smallest x of the rectangle [m]."""
        return float(self.corners()[:, 0].min())

    @property
    def x_max(self) -> float:
        """Largest x of the rectangle [m]."""
        return float(self.corners()[:, 0].max())

    @property
    def y_min(self) -> float:
        """Smallest y of the rectangle [m]."""
        return float(self.corners()[:, 1].min())

    @property
    def y_max(self) -> float:
        """Largest y of the rectangle [m]."""
        return float(self.corners()[:, 1].max())


@dataclass(frozen=True)
class StartState:
    """Initial pose and velocities of the car (CG, road frame, body velocities)."""

    X: float
    Y: float
    psi: float
    vx: float
    vy: float = 0.0
    r: float = 0.0

    def __post_init__(self) -> None:
        o = "StartState"
        for name, unit in (("X", "m"), ("Y", "m"), ("psi", "rad"), ("vy", "m/s"), ("r", "rad/s")):
            _check_finite(o, name, getattr(self, name), unit)
        check_range(o, "vx", self.vx, 0.0, 100.0, unit="m/s")

    def as_array(self) -> np.ndarray:
        """``[X, Y, psi, v_x, v_y, r]`` (the single-track state order)."""
        return np.array([self.X, self.Y, self.psi, self.vx, self.vy, self.r], dtype=float)


@dataclass(frozen=True)
class Scenario:
    """One test course.

    Attributes:
        name: ``"dlc"`` or ``"dlc-ca"`` for the built-in courses.
        gates: lane sections enforced by the track check (empty when obstacles define the course).
        lanes: all lane sections of the layout, for plots and reports (a superset of ``gates``).
        edges: road edges (the controller's edge terms; the track check enforces them too).
        obstacles: rectangles the footprint must not overlap.
        reference: waypoints ``((x0, y0), (x1, y1), ...)`` of the controller's reference path [m],
            x strictly increasing.
        v_ref: reference (entry) speed [m/s].
        start: initial state of the car.
        x_end: the run ends when the CG passes this x [m].
        prioritisation: True when the controller should trade tracking for obstacle clearance.
        cones: cone centres ``((x, y), ...)`` [m] for plots (empty without cone lines).
        description: one line for reports.
        detection_range: distance [m] from the vehicle's front within which an obstacle becomes known to the
            controller (an evasive manoeuvre against an obstacle that appears late); ``None``: every obstacle
            is known from the start.
    """

    name: str
    gates: tuple[Gate, ...]
    edges: tuple[Edge, ...]
    obstacles: tuple[Obstacle, ...]
    reference: tuple[tuple[float, float], ...]
    v_ref: float
    start: StartState
    x_end: float
    prioritisation: bool
    lanes: tuple[Gate, ...] = ()
    cones: tuple[tuple[float, float], ...] = ()
    description: str = ""
    detection_range: float | None = None

    def __post_init__(self) -> None:
        o = f"Scenario({self.name!r})"
        if self.detection_range is not None:
            check_range(o, "detection_range", self.detection_range, 0.0, 1e4, unit="m")
        check_range(o, "v_ref", self.v_ref, 0.0, 100.0, unit="m/s")
        _check_finite(o, "x_end", self.x_end)
        if not self.x_end > self.start.X:
            raise ValueError(f"{o}.x_end = {self.x_end!r} is invalid: must lie ahead of start.X = {self.start.X!r}")
        ref = np.asarray(self.reference, dtype=float)
        if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < 2:
            raise ValueError(f"{o}.reference is invalid: expected at least 2 (x, y) waypoints, got shape {ref.shape}")
        if not np.all(np.isfinite(ref)):
            raise ValueError(f"{o}.reference is invalid: waypoints contain NaN or inf")
        if np.any(np.diff(ref[:, 0]) <= 0):
            raise ValueError(f"{o}.reference is invalid: waypoint x must be strictly increasing")
        for kind, items, cls in (("gates", self.gates, Gate), ("lanes", self.lanes, Gate),
                                 ("edges", self.edges, Edge), ("obstacles", self.obstacles, Obstacle)):
            for item in items:
                if not isinstance(item, cls):
                    raise ValueError(f"{o}.{kind} entry {item!r} is invalid: expected {cls.__name__}")
        if not isinstance(self.prioritisation, bool):
            raise ValueError(f"{o}.prioritisation = {self.prioritisation!r} is invalid: expected true or false")

    @property
    def x_start(self) -> float:
        """x of the CG at the start [m]."""
        return self.start.X

    @property
    def reference_x(self) -> np.ndarray:
        """Waypoint x coordinates [m]."""
        return np.asarray(self.reference, dtype=float)[:, 0]

    @property
    def reference_y(self) -> np.ndarray:
        """Waypoint y coordinates [m]."""
        return np.asarray(self.reference, dtype=float)[:, 1]

    def cone_array(self) -> np.ndarray:
        """Cone centres as an ``(n, 2)`` array [m]."""
        return np.asarray(self.cones, dtype=float).reshape(-1, 2)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (for run metadata and summaries); infinite edge extents stay ``inf``."""
        return config.to_dict(self)
