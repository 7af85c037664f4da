"""Obstacle, road-edge and prioritisation terms of the MPCC cost (vehicle-mpcc.md §7).

Obstacle j is an ellipse in its own frame (centre (x_j, y_j), heading psi_j) with semi-axes
a_j = L_o/2 + l_veh/2 + margin and b_j = W_o/2 + w/2 + margin. For a CG position p,

    [dx', dy'] = R(psi_j)^T (p - c_j),     h_j = (dx'/a_j)^2 + (dy'/b_j)^2,
    e_Obs,j = exp(-c_obs (sqrt(h_j) - 1))               (= 1 on the inflated boundary)

and the soft constraint h_j >= 1 - s_obs. Road edge k is a line with unit normal n_k pointing into the
road and offset c_k; the signed clearance of the body footprint (length l, width w, heading psi) is

    d_k = n_k . p - c_k - (l/2 |n_k . e_x| + w/2 |n_k . e_y|)    (> 0: all corners inside),
    e_Edg,k = exp(-c_edg d_k)   (continued linearly, 1 - c_edg d_k, for d_k < 0)

with the soft constraint d_k >= -s_edg. The collision-avoidance prioritisation

    lambda = sigmoid((TTC_0 - TTC) / tau),   q_Con,eff = q_Con (1 - 0.95 lambda),   q_Obs,eff = q_Obs lambda

uses the time to collision with the nearest obstacle ahead in the vehicle's lane.

The symbolic functions take plain CasADi expressions; :func:`obstacle_slots` and :func:`edge_slots` turn a
scenario into the numeric NLP parameters (fixed-size slots with an ``active`` flag).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import casadi as ca
import numpy as np

__all__ = [
    "OBSTACLE_FIELDS",
    "EDGE_FIELDS",
    "obstacle_h",
    "obstacle_error",
    "edge_clearance",
    "edge_error",
    "obstacle_slots",
    "edge_slots",
    "time_to_collision",
    "prioritisation_lambda",
]

OBSTACLE_FIELDS = ("x", "y", "cos", "sin", "a", "b", "active")
"""Per-obstacle NLP parameters: centre [m], heading cosine/sine, inflated semi-axes [m], on/off flag."""
EDGE_FIELDS = ("nx", "ny", "c", "active")
"""Per-stage, per-edge NLP parameters: inward unit normal, offset [m] (d = n.p - c - w/2), on/off flag."""

_FAR = 1e5  # an inactive obstacle slot sits here, far from any course


def obstacle_h(x: Any, y: Any, p: Any) -> Any:
    """Ellipse level h = (dx'/a)^2 + (dy'/b)^2 of position (x, y) for obstacle parameters ``p`` (7 entries)."""
    dx = x - p[0]
    dy = y - p[1]
    lx = p[2] * dx + p[3] * dy
    ly = -p[3] * dx + p[2] * dy
    return (lx / p[4]) ** 2 + (ly / p[5]) ** 2


def obstacle_error(h: Any, decay: float) -> Any:
    """e_Obs = exp(-decay (sqrt(h) - 1)); sqrt is smoothed by 1e-6 so it stays differentiable at h = 0."""
    sqrt = ca.sqrt if isinstance(h, (ca.SX, ca.MX, ca.DM)) else np.sqrt
    exp = ca.exp if isinstance(h, (ca.SX, ca.MX, ca.DM)) else np.exp
    return exp(-decay * (sqrt(h + 1e-6) - 1.0))


def edge_clearance(x: Any, y: Any, psi: Any, p: Any, half_width: float, half_length: float) -> Any:
    """Clearance [m] of the body footprint to the edge with parameters ``p`` (4 entries).

    d = n . (x, y) - c - r(psi): the CG distance minus the footprint's extent along the edge normal n,
    r = (l/2) |n . e_x(psi)| + (w/2) |n . e_y(psi)| with the body axes e_x = (cos psi, sin psi) and
    e_y = (-sin psi, cos psi), so d >= 0 keeps all four corners inside. |.| is smoothed as
    sqrt(.^2 + 1e-4), which overestimates the extent by at most 1 cm.
    """
    sym = any(isinstance(v, (ca.SX, ca.MX, ca.DM)) for v in (x, y, psi, p))
    sin, cos, sqrt = (ca.sin, ca.cos, ca.sqrt) if sym else (np.sin, np.cos, np.sqrt)
    c, s = cos(psi), sin(psi)
    along = p[0] * c + p[1] * s
    across = -p[0] * s + p[1] * c
    extent = half_length * sqrt(along * along + 1e-4) + half_width * sqrt(across * across + 1e-4)
    return p[0] * x + p[1] * y - p[2] - extent


def edge_error(d: Any, decay: float) -> Any:
    """e_Edg = exp(-decay d) inside the road (d >= 0), continued linearly as 1 - decay d outside.

    The linear continuation (same value and slope at d = 0) keeps the cost quadratic instead of
    exponential for plan stages far outside a lane, e.g. a shifted plan that has not yet turned into a
    lane ahead; exp(-2 d)^2 would reach 1e5 at d = -3 m and wreck the conditioning of the QP.
    """
    sym = isinstance(d, (ca.SX, ca.MX, ca.DM))
    exp, fmax, fmin = (ca.exp, ca.fmax, ca.fmin) if sym else (np.exp, np.maximum, np.minimum)
    return exp(-decay * fmax(d, 0.0)) - decay * fmin(d, 0.0)


def obstacle_slots(
    obstacles: Sequence[Any], n_slots: int, vehicle_length: float, vehicle_width: float, margin: float
) -> np.ndarray:
    """(n_slots, 7) obstacle parameters from scenario obstacles (``x_centre, y_centre, length, width, heading``).

    Raises ``ValueError`` if there are more obstacles than slots.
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
    for i, ob in enumerate(obstacles):
        out[i] = (
            ob.x_centre,
            ob.y_centre,
            math.cos(ob.heading),
            math.sin(ob.heading),
            0.5 * ob.length + 0.5 * vehicle_length + margin,
            0.5 * ob.width + 0.5 * vehicle_width + margin,
            1.0,
        )
    return out


def edge_slots(edges: Sequence[Any], xs: np.ndarray, n_slots: int, reach: float) -> np.ndarray:
    """(len(xs), n_slots, 4) edge parameters at the predicted CG positions ``xs`` along the road.

    Edges are the scenario's straight edges y = const (``y``, ``side``, ``x_start``, ``x_end``). At each
    stage the nearest active left and right edges fill the slots (left first, then right, alternating
    when more slots exist); an edge is active while the CG is within ``reach`` metres of its extent
    (half the car length, so the body corners are covered). Unused slots are switched off.
    """
    xs = np.asarray(xs, dtype=float).reshape(-1)
    out = np.zeros((xs.size, n_slots, len(EDGE_FIELDS)))
    out[:, :, 1] = 1.0
    out[:, :, 2] = -_FAR
    if n_slots == 0 or not edges:
        return out
    for k, x in enumerate(xs):
        on = [e for e in edges if e.x_start - reach <= x <= e.x_end + reach]
        left = sorted((e for e in on if e.side == "left"), key=lambda e: e.y)
        right = sorted((e for e in on if e.side == "right"), key=lambda e: -e.y)
        order = []
        for i in range(max(len(left), len(right))):
            if i < len(left):
                order.append(left[i])
            if i < len(right):
                order.append(right[i])
        for j, e in enumerate(order[:n_slots]):
            # left edge: road where y <= e.y, d = e.y - Y; right edge: d = Y - e.y
            out[k, j] = (0.0, -1.0, -e.y, 1.0) if e.side == "left" else (0.0, 1.0, e.y, 1.0)
    return out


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
