"""Did the car stay on the course? Footprint test against gates, road edges and obstacles.

At every sample the footprint is the rectangle ``length x width`` centred at the CG pose (X, Y, psi),
with corners

    c = (X, Y) + R(psi) (+-length/2, +-width/2).

A sample violates the course when

- **gate**: the footprint overlaps a lane section in x and leaves its cone lines y_right <= y <= y_left.
  Which part of the footprint is tested is the ``gate_rule``:

  * ``"clipped"`` (default): the part of the footprint inside the section's x-strip must lie between
    the cone lines. That is the exact "no cone line is crossed" test: the lane limits are
    tangential to the cone bases and the cone lines only exist over the section;
  * ``"footprint"``: every corner, as soon as the footprint overlaps the section in x (conservative:
    a car still yawed when its front enters the section fails);
  * ``"corners"``: only corners whose own x lies in the section (as the Chrono demo does; it can miss a
    side of the body crossing the first cone of a section);

- **edge**: part of the footprint within the edge's x-extent lies beyond the edge; the part tested
  follows the same ``gate_rule`` (an edge of finite extent is a cone line). Road edges usually run
  along the whole road, where the three rules agree: any corner beyond the edge, anywhere;
- **obstacle**: the footprint overlaps an obstacle rectangle (separating-axis test; corners inside it,
  or an obstacle corner inside the footprint). Touching is not overlapping.

The result names the first violating sample: the CG x there, the boundary, and the side -- where the
boundary lies as seen from the car (``"left"``/``"right"``; for an obstacle the direction of the contact
normal -- the axis of least penetration -- so also ``"front"``/``"rear"`` when it is hit head-on or from
behind). Everything is vectorised over the samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lmpcc.config import check_range
from lmpcc.scenarios.scenario import Edge, Gate, Obstacle, Scenario

__all__ = ["GATE_RULES", "TrackCheck", "check_footprint", "footprint_corners"]

GATE_RULES = ("clipped", "footprint", "corners")


@dataclass(frozen=True)
class TrackCheck:
    """Outcome of :func:`check_footprint`.

    Attributes:
        passed: no sample violates the course.
        x_first: CG x at the first violation [m] (NaN when passed).
        boundary: name of the violated gate, edge or obstacle (``""`` when passed).
        kind: ``"gate"``, ``"edge"`` or ``"obstacle"`` (``""`` when passed).
        side: where the boundary lies as seen from the car: ``"left"``, ``"right"``, ``"front"``,
            ``"rear"`` (``""`` when passed).
        index: sample index of the first violation (-1 when passed).
        excess: how far the footprint is beyond the boundary at that sample [m] (obstacles: smallest
            separation needed along the separating axes; 0 when passed).
        violating: per-sample flags, True where any boundary is violated.
    """

    passed: bool
    x_first: float
    boundary: str
    kind: str
    side: str
    index: int
    excess: float = 0.0
    violating: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), compare=False, repr=False)

    @property
    def n_violating(self) -> int:
        """Number of violating samples."""
        return int(np.count_nonzero(self.violating))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the per-sample flags)."""
        return {
            "passed": self.passed,
            "x_first": None if math.isnan(self.x_first) else float(self.x_first),
            "boundary": self.boundary,
            "kind": self.kind,
            "side": self.side,
            "index": self.index,
            "excess": float(self.excess),
            "n_violating": self.n_violating,
        }


def footprint_corners(X: Any, Y: Any, psi: Any, length: float, width: float) -> np.ndarray:
    """Corners ``(n, 4, 2)`` of the footprint: front-left, front-right, rear-right, rear-left [m]."""
    X, Y, psi = (np.atleast_1d(np.asarray(v, dtype=float)) for v in (X, Y, psi))
    X, Y, psi = np.broadcast_arrays(X, Y, psi)
    X, Y, psi = X.ravel(), Y.ravel(), psi.ravel()
    hl, hw = 0.5 * float(length), 0.5 * float(width)
    local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])  # (4, 2)
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    cx = X[:, None] + c * local[:, 0] - s * local[:, 1]
    cy = Y[:, None] + s * local[:, 0] + c * local[:, 1]
    return np.stack([cx, cy], axis=-1)


def _strip_y_range(corners: np.ndarray, x_lo: float, x_hi: float, rule: str) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest y of the tested part of the footprint in the strip x_lo <= x <= x_hi.

    Returns (+inf, -inf) for samples that do not touch the strip.
    """
    cx, cy = corners[..., 0], corners[..., 1]
    if rule == "footprint":
        overlap = (cx.max(axis=1) >= x_lo) & (cx.min(axis=1) <= x_hi)
        y_lo = np.where(overlap, cy.min(axis=1), np.inf)
        y_hi = np.where(overlap, cy.max(axis=1), -np.inf)
        return y_lo, y_hi
    inside = (cx >= x_lo) & (cx <= x_hi)
    cand_y = [np.where(inside, cy, np.nan)]
    if rule == "clipped":
        # A convex polygon clipped to a strip has as vertices its own corners inside the strip and the
        # points where its sides cross the strip boundaries.
        x0, y0 = cx, cy
        x1, y1 = np.roll(cx, -1, axis=1), np.roll(cy, -1, axis=1)
        dx = x1 - x0
        for xb in (x_lo, x_hi):
            if not math.isfinite(xb):
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (xb - x0) / dx
            ok = (dx != 0) & (t >= 0.0) & (t <= 1.0)
            cand_y.append(np.where(ok, y0 + np.where(ok, t, 0.0) * (y1 - y0), np.nan))
    allc = np.concatenate(cand_y, axis=1)
    any_c = ~np.all(np.isnan(allc), axis=1)
    y_lo = np.where(any_c, np.nanmin(np.where(any_c[:, None], allc, 0.0), axis=1), np.inf)
    y_hi = np.where(any_c, np.nanmax(np.where(any_c[:, None], allc, 0.0), axis=1), -np.inf)
    return y_lo, y_hi


def _gate_excess(corners: np.ndarray, gate: Gate, rule: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample excess beyond the left and the right cone line [m] (<= 0 means inside)."""
    y_lo, y_hi = _strip_y_range(corners, gate.x_start, gate.x_end, rule)
    return y_hi - gate.y_left, gate.y_right - y_lo


def _edge_excess(corners: np.ndarray, edge: Edge, rule: str) -> np.ndarray:
    y_lo, y_hi = _strip_y_range(corners, edge.x_start, edge.x_end, rule)
    return y_hi - edge.y if edge.side == "left" else edge.y - y_lo


def _obstacle_axes(corners: np.ndarray, obstacle: Obstacle) -> list[np.ndarray]:
    """Candidate separating axes per sample: the car's two axes and the obstacle's two, each ``(n, 2)``."""
    e1 = corners[:, 0, :] - corners[:, 3, :]  # car length axis (rear-left -> front-left)
    e2 = corners[:, 0, :] - corners[:, 1, :]  # car width axis
    oh = obstacle.heading
    return [
        e1 / np.linalg.norm(e1, axis=1, keepdims=True),
        e2 / np.linalg.norm(e2, axis=1, keepdims=True),
        np.broadcast_to(np.array([math.cos(oh), math.sin(oh)]), e1.shape),
        np.broadcast_to(np.array([-math.sin(oh), math.cos(oh)]), e1.shape),
    ]


def _obstacle_overlap(corners: np.ndarray, obstacle: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample penetration depth (> 0 when the rectangles overlap) and the axis of least overlap.

    Separating-axis theorem: two convex polygons are disjoint iff their projections on one of the
    edge normals are disjoint; the overlap along the axis of least overlap is the penetration depth and
    that axis is the contact normal.
    """
    oc = obstacle.corners()  # (4, 2)
    axes = _obstacle_axes(corners, obstacle)
    overlaps = []
    for a in axes:
        pc = np.einsum("nkj,nj->nk", corners, a)
        po = oc @ a.T  # (4, n)
        overlaps.append(np.minimum(pc.max(axis=1), po.max(axis=0)) - np.maximum(pc.min(axis=1), po.min(axis=0)))
    ov = np.stack(overlaps)  # (4, n)
    k = np.argmin(ov, axis=0)
    normal = np.stack(axes)[k, np.arange(corners.shape[0])]  # (n, 2)
    return ov[k, np.arange(corners.shape[0])], normal


def _obstacle_side(X: float, Y: float, normal: np.ndarray, ob: Obstacle) -> str:
    # The contact normal, pointed from the car towards the obstacle, classified in the road frame.
    n = np.asarray(normal, dtype=float)
    if (ob.x_centre - X) * n[0] + (ob.y_centre - Y) * n[1] < 0:
        n = -n
    if abs(n[1]) >= abs(n[0]):
        return "left" if n[1] > 0 else "right"
    return "front" if n[0] > 0 else "rear"


def check_footprint(
    scenario: Scenario,
    X: Any,
    Y: Any,
    psi: Any,
    length: float,
    width: float,
    *,
    gate_rule: str = "clipped",
) -> TrackCheck:
    """Test a trajectory (or a single pose) of the CG against the course (see the module docstring).

    Args:
        scenario: the course.
        X, Y, psi: CG positions [m] and headings [rad], scalars or 1-D arrays of equal length.
        length, width: footprint of the body [m].
        gate_rule: ``"clipped"``, ``"footprint"`` or ``"corners"`` (for gates and finite edges).

    Returns:
        :class:`TrackCheck` for the first violating sample; at one sample the priority is gate, edge,
        obstacle, in the scenario's order.
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario = {scenario!r} is invalid: expected a Scenario")
    check_range("check_footprint", "length", length, 0.0, 30.0, unit="m")
    check_range("check_footprint", "width", width, 0.0, 5.0, unit="m")
    if gate_rule not in GATE_RULES:
        raise ValueError(f"gate_rule = {gate_rule!r} is invalid: allowed {', '.join(map(repr, GATE_RULES))}")
    arrays = [np.atleast_1d(np.asarray(v, dtype=float)) for v in (X, Y, psi)]
    if any(a.ndim != 1 for a in arrays):
        raise ValueError("check_footprint: X, Y and psi must be scalars or 1-D arrays")
    try:
        Xa, Ya, Pa = (np.ascontiguousarray(a) for a in np.broadcast_arrays(*arrays))
    except ValueError:
        raise ValueError(
            f"check_footprint: X, Y and psi have lengths {[a.size for a in arrays]}; they must match"
        ) from None
    if not (np.all(np.isfinite(Xa)) and np.all(np.isfinite(Ya)) and np.all(np.isfinite(Pa))):
        raise ValueError("check_footprint: X, Y and psi contain NaN or inf")
    n = Xa.size
    corners = footprint_corners(Xa, Ya, Pa, length, width)

    # Candidate violations in priority order: (kind, name, side per sample, excess per sample).
    cands: list[tuple[str, str, np.ndarray, np.ndarray]] = []
    for gate in scenario.gates:
        ex_l, ex_r = _gate_excess(corners, gate, gate_rule)
        side = np.where(ex_l >= ex_r, "left", "right")
        cands.append(("gate", gate.name, side, np.maximum(ex_l, ex_r)))
    for edge in scenario.edges:
        cands.append(("edge", edge.name, np.full(n, edge.side), _edge_excess(corners, edge, gate_rule)))
    normals = []
    for ob in scenario.obstacles:
        depth, normal = _obstacle_overlap(corners, ob)
        normals.append(normal)
        cands.append(("obstacle", ob.name, np.full(n, ""), depth))

    if not cands:
        return TrackCheck(True, math.nan, "", "", "", -1, 0.0, np.zeros(n, bool))
    excess = np.stack([c[3] for c in cands])  # (n_boundaries, n)
    bad = excess > 0.0
    violating = bad.any(axis=0)
    if not violating.any():
        return TrackCheck(True, math.nan, "", "", "", -1, 0.0, violating)
    i = int(np.argmax(violating))
    j = int(np.argmax(bad[:, i]))
    kind, name, side, ex = cands[j]
    s = str(side[i])
    if kind == "obstacle":
        k = j - len(scenario.gates) - len(scenario.edges)
        s = _obstacle_side(Xa[i], Ya[i], normals[k][i], scenario.obstacles[k])
    return TrackCheck(False, float(Xa[i]), name, kind, s, i, float(ex[i]), violating)
