"""Obstacle, road-edge and prioritisation terms of the MPCC cost (vehicle-mpcc.md §7).

Obstacle j is a superellipse of even order n in its own frame (centre (x_j, y_j), heading psi_j). For a
point p of the body,

    [dx', dy'] = R(psi_j)^T (p - c_j),     h_j = (dx'/a_j)^n + (dy'/b_j)^n,
    e_Obs,j = exp(-c_obs (h_j^(1/n) - 1))               (= 1 on the inflated boundary)

and the soft constraint h_j >= 1 - s_obs. The paper's form (``MPCCParams.obstacle_discs`` = 0) is the
ellipse n = 2 around the CG with a_j = L_o/2 + l/2 + margin and b_j = W_o/2 + w/2 + margin. That ellipse
lies inside the inflated rectangle near its corners, and the CG point ignores the body's yaw, so a car
returning to its lane at psi = -0.25 rad touched the end of the obstacle while the cost saw clearance.
The default covers the body with n_d discs on its axis, centres at s_i = (l/2)(2i - 1 - n_d)/n_d and
radius r = sqrt((l/(2 n_d))^2 + (w/2)^2), each kept out of the order-n superellipse with
a_j = L_o/2 + r + delta + margin, b_j = W_o/2 + r + delta + margin, where delta is the smallest inflation
for which the rounded rectangle "obstacle plus disc" lies inside (for O1 of the DLC-CA, 11 x 2.3 m:
delta = 1.14 / 0.35 / 0.145 / 0.07 m at n = 2 / 4 / 6 / 8; default n = 6). Road edge k is a line with unit normal n_k pointing into the
road and offset c_k; the signed clearances of the front and rear body corners on the edge's side
(length l, width w, heading psi) are

    d_k,f/r = n_k . (p +- (l/2) e_x + side (w/2) e_y) - c_k     (> 0: the corner is inside),
    e_Edg,k = exp(-c_edg d_k)   (continued as 1 - c_edg d_k + (c_edg d_k)^2/2 for d_k < 0)

with the soft constraints d_k,f >= -s_edg and d_k,r >= -s_edg (one slack) and the cost term the mean
of e_Edg^2 over the two corners. The collision-avoidance prioritisation

    lambda = sigmoid((TTC_0 - TTC) / tau),   q_Con,eff = q_Con (1 - 0.95 lambda),   q_Obs,eff = q_Obs lambda

uses the time to collision with the nearest obstacle ahead in the vehicle's lane.

The symbolic functions take plain CasADi expressions; :func:`obstacle_slots` and :func:`edge_slots` turn a
scenario into the numeric NLP parameters (fixed-size slots with an ``active`` flag).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

__all__ = [
    "EDGE_FIELDS",
    "OBSTACLE_FIELDS",
    "edge_clearances",
    "edge_error",
    "edge_slots",
    "body_discs",
    "covering_inflation",
    "obstacle_error",
    "obstacle_h",
    "obstacle_slots",
    "prioritisation_lambda",
    "time_to_collision",
]

OBSTACLE_FIELDS = ("x", "y", "cos", "sin", "a", "b", "active")
"""Per-obstacle NLP parameters: centre [m], heading cosine/sine, inflated semi-axes [m], on/off flag."""
EDGE_FIELDS = ("nx", "ny", "c", "side", "active_front", "active_rear", "cone", "cx", "cy")
"""Per-stage, per-edge NLP parameters: inward unit normal, offset [m] (d = n.p - c), the body side whose
corners face the edge (+1 left, -1 right), on/off flags for the front and for the rear corners, and for a
cone slot (``cone`` = 1) the position of the end cone of a cone line (``cx``, ``cy``)."""

_FAR = 1e5  # an inactive obstacle slot sits here, far from any course


def obstacle_h(x: Any, y: Any, p: Any, order: int = 2) -> Any:
    """Superellipse level h = (dx'/a)^n + (dy'/b)^n (n = ``order``, even) of position (x, y) for obstacle
    parameters ``p`` (7 entries); n = 2 is the ellipse."""
    dx = x - p[0]
    dy = y - p[1]
    lx = p[2] * dx + p[3] * dy
    ly = -p[3] * dx + p[2] * dy
    return (lx / p[4]) ** order + (ly / p[5]) ** order


def obstacle_error(h: Any, decay: float, order: int = 2) -> Any:
    """e_Obs = exp(-decay (h^(1/n) - 1)); the root is smoothed by 1e-6 so it stays differentiable at h = 0."""
    sym = isinstance(h, (ca.SX, ca.MX, ca.DM))
    exp = ca.exp if sym else np.exp
    return exp(-decay * ((h + 1e-6) ** (1.0 / order) - 1.0))


def covering_inflation(half_length: float, half_width: float, radius: float, order: int) -> float:
    """Smallest delta [m] for which the rectangle (half sizes [m]) grown by a disc of ``radius`` [m] lies
    inside the order-``order`` superellipse with semi-axes half_length + radius + delta and
    half_width + radius + delta (bisection to 1 mm over the rounded corner)."""
    if radius <= 0.0:
        return 0.0
    th = np.linspace(0.0, 0.5 * math.pi, 181)
    px, py = half_length + radius * np.cos(th), half_width + radius * np.sin(th)
    lo, hi = 0.0, 2.0 * (half_length + half_width + radius)
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        a, b = half_length + radius + mid, half_width + radius + mid
        if np.max((px / a) ** order + (py / b) ** order) <= 1.0:
            hi = mid
        else:
            lo = mid
    return hi


def body_discs(length: float, width: float, n_discs: int) -> tuple[tuple[float, ...], float]:
    """Offsets s_i [m] along the body axis of the n_d discs covering a length x width footprint, and their
    common radius r [m] (module docstring); n_d = 0 gives the CG point ((0,), 0)."""
    if n_discs == 0:
        return (0.0,), 0.0
    half = 0.5 * length / n_discs
    offsets = tuple(0.5 * length * (2 * i - 1 - n_discs) / n_discs for i in range(1, n_discs + 1))
    return offsets, math.hypot(half, 0.5 * width)


def edge_clearances(
    x: Any, y: Any, psi: Any, p: Any, half_width: float, half_length: float
) -> tuple[Any, Any]:
    """Clearances [m] of the front and rear body corners on the edge's side, for edge parameters ``p``.

    The corners are c = (x, y) + (+-l/2) e_x(psi) + side (w/2) e_y(psi) with e_x = (cos psi, sin psi),
    e_y = (-sin psi, cos psi) and ``side`` = +1 (left corners, for a left edge) or -1; each clearance is
    d = n . c - c_0. Two smooth rows instead of the footprint's extent (l/2)|n.e_x| + (w/2)|n.e_y|, whose
    kink at psi = psi_edge (weighted by large slack multipliers) made IPOPT stall near gates.

    For a cone slot (p[6] = 1) both rows are the clearance of the end cone (p[7], p[8]) from the body
    side that passes it, d = side * eta - w/2 with eta = -(cx - x) sin psi + (cy - y) cos psi the cone's
    lateral coordinate in the body frame: the exact condition for the side not to cut the first or last
    cone of a lane while the corners on either side of that cone are constrained by different sections.
    """
    sym = any(isinstance(v, (ca.SX, ca.MX, ca.DM)) for v in (x, y, psi, p))
    sin, cos = (ca.sin, ca.cos) if sym else (np.sin, np.cos)
    c, s = cos(psi), sin(psi)
    n_ex = p[0] * c + p[1] * s
    n_ey = -p[0] * s + p[1] * c
    centre = p[0] * x + p[1] * y - p[2] + p[3] * half_width * n_ey
    eta = -(p[7] - x) * s + (p[8] - y) * c
    d_cone = p[3] * eta - half_width
    k = p[6]
    return (
        k * d_cone + (1.0 - k) * (centre + half_length * n_ex),
        k * d_cone + (1.0 - k) * (centre - half_length * n_ex),
    )


def edge_error(d: Any, decay: float) -> Any:
    """e_Edg = exp(-decay d) inside the road (d >= 0), continued outside by its second-order Taylor
    polynomial 1 - decay d + (decay d)^2 / 2.

    The continuation (same value, slope and curvature at d = 0, so the cost is C2 for the exact-Hessian
    solvers) grows polynomially instead of exponentially for plan stages far outside a lane, e.g. a
    shifted plan that has not yet turned into a lane ahead: exp(-2 d)^2 would reach 1e5 at d = -3 m and
    wreck the conditioning of the QP (the polynomial gives 169).
    """
    sym = isinstance(d, (ca.SX, ca.MX, ca.DM))
    exp, fmax, fmin = (ca.exp, ca.fmax, ca.fmin) if sym else (np.exp, np.maximum, np.minimum)
    z = decay * fmin(d, 0.0)
    return exp(-decay * fmax(d, 0.0)) - z + 0.5 * z * z


def obstacle_slots(
    obstacles: Sequence[Any],
    n_slots: int,
    vehicle_length: float,
    vehicle_width: float,
    margin: float,
    n_discs: int = 0,
    order: int = 2,
) -> np.ndarray:
    """(n_slots, 7) obstacle parameters from scenario obstacles (``x_centre, y_centre, length, width, heading``).

    The semi-axes are inflated by half the body (``n_discs`` = 0, the CG-point ellipse) or by the radius of
    the body discs, plus ``margin``. Raises ``ValueError`` if there are more obstacles than slots.
    """
    if len(obstacles) > n_slots:
        raise ValueError(
            f"MPCCParams.max_obstacles = {n_slots} is invalid for this scenario: it has {len(obstacles)} obstacles"
        )
    out = np.zeros((n_slots, len(OBSTACLE_FIELDS)))
    out[:, 0] = _FAR
    out[:, 1] = _FAR
    out[:, 2] = 1.0
    out[:, 4] = 1.0
    out[:, 5] = 1.0
    _, radius = body_discs(vehicle_length, vehicle_width, n_discs)
    for i, ob in enumerate(obstacles):
        if n_discs == 0:
            a = 0.5 * ob.length + 0.5 * vehicle_length
            b = 0.5 * ob.width + 0.5 * vehicle_width
        else:
            grow = radius + covering_inflation(0.5 * ob.length, 0.5 * ob.width, radius, order)
            a, b = 0.5 * ob.length + grow, 0.5 * ob.width + grow
        out[i] = (ob.x_centre, ob.y_centre, math.cos(ob.heading), math.sin(ob.heading), a + margin, b + margin, 1.0)
    return out


def edge_slots(
    edges: Sequence[Any], xs: np.ndarray, n_slots: int, half_length: float, lead: float = 0.5
) -> np.ndarray:
    """(len(xs), n_slots, 6) edge parameters at the predicted CG positions ``xs`` along the road.

    Edges are the scenario's straight edges y = const (``y``, ``side``, ``x_start``, ``x_end``). Each body
    corner pair is constrained only by the edges beside it: the front corners (at x + l/2) by the edges
    whose extent, widened by ``lead`` metres, contains x + l/2, the rear corners likewise at x - l/2. A
    whole-body activation would keep the front corners inside lane 1 until the tail has left it and the
    rear corners inside lane 3 as soon as the nose arrives, which removes most of the ISO 3888-2 gap
    and makes the lane change infeasible at any speed. At each stage the nearest left and right edges
    active for either pair fill the slots (left first, then right, alternating); unused slots are off.
    """
    xs = np.asarray(xs, dtype=float).reshape(-1)
    out = np.zeros((xs.size, n_slots, len(EDGE_FIELDS)))
    out[:, :, 1] = 1.0
    out[:, :, 2] = -_FAR
    if n_slots == 0 or not edges:
        return out

    def beside(e: Any, xc: float) -> bool:
        return e.x_start - lead <= xc <= e.x_end + lead

    def cones_alongside(x: float) -> list[tuple[float, float, float]]:
        found = []
        for e in edges:
            for cx in (e.x_start, e.x_end):
                if math.isfinite(cx) and x - half_length - lead <= cx <= x + half_length + lead:
                    found.append((cx, e.y, 1.0 if e.side == "left" else -1.0))
        return sorted(found, key=lambda c: abs(c[0] - x))

    for k, x in enumerate(xs):
        xf, xr = x + half_length, x - half_length
        on = [e for e in edges if beside(e, xf) or beside(e, xr)]
        left = sorted((e for e in on if e.side == "left"), key=lambda e: e.y)
        right = sorted((e for e in on if e.side == "right"), key=lambda e: -e.y)
        order = []
        for i in range(max(len(left), len(right))):
            if i < len(left):
                order.append(left[i])
            if i < len(right):
                order.append(right[i])
        for j, e in enumerate(order[:n_slots]):
            af, ar = float(beside(e, xf)), float(beside(e, xr))
            # left edge: road where y <= e.y, d = e.y - y_corner (left corners); right edge: d = y_corner - e.y
            out[k, j, :6] = (0.0, -1.0, -e.y, 1.0, af, ar) if e.side == "left" else (0.0, 1.0, e.y, -1.0, af, ar)
        for j, (cx, cy, side) in enumerate(cones_alongside(x)[: max(0, n_slots - len(order))], start=len(order)):
            out[k, j] = (0.0, 1.0, -_FAR, side, 1.0, 1.0, 1.0, cx, cy)
    return out


def edge_slots_needed(edges: Sequence[Any], half_length: float, n_max: int, lead: float = 0.5) -> int:
    """The most slots :func:`edge_slots` fills at any position along the road (at most ``n_max``).

    The slots' assignment changes only where a corner pair reaches an edge's extent (widened by ``lead``) or
    a cone comes alongside, so it is evaluated at those positions and between them. A slot that is never
    filled holds a constant, always-satisfied row: it costs the QP solver time and changes nothing."""
    finite = []
    for e in edges:
        for cx in (e.x_start, e.x_end):
            if math.isfinite(cx):
                finite += [cx - lead - half_length, cx - lead + half_length, cx + lead - half_length, cx + lead + half_length]
    br = np.unique(np.asarray(finite + [0.0], dtype=float))
    xs = np.concatenate([br - 1e-6, br + 1e-6, 0.5 * (br[1:] + br[:-1])])
    out = edge_slots(edges, xs, n_max, half_length, lead)
    return int(((out[:, :, 4] > 0) | (out[:, :, 5] > 0)).sum(axis=1).max(initial=0))


def time_to_collision(
    X: float, Y: float, vx: float, obstacles: Sequence[Any], vehicle_length: float, vehicle_width: float
) -> float:
    """TTC [s] with the nearest obstacle ahead (along +x) that overlaps the vehicle's lateral band.

    The band is Y +- w/2; the gap is from the vehicle's front to the obstacle's rear. ``inf`` when no
    obstacle is ahead in the band or the vehicle does not move forward.
    """
    best = math.inf
    if vx <= 0.0:
        return best
    for ob in obstacles:
        if ob.y_max < Y - 0.5 * vehicle_width or ob.y_min > Y + 0.5 * vehicle_width:
            continue
        gap = ob.x_min - (X + 0.5 * vehicle_length)
        if ob.x_max < X - 0.5 * vehicle_length:
            continue
        best = min(best, max(gap, 0.0) / vx)
    return best


def prioritisation_lambda(ttc: float, threshold: float, scale: float) -> float:
    """lambda = 1 / (1 + exp(-(threshold - TTC) / scale)); 0 for TTC = inf."""
    if not math.isfinite(ttc):
        return 0.0
    z = (threshold - ttc) / scale
    if z < -50.0:
        return 0.0
    return 1.0 / (1.0 + math.exp(-z))
