"""Distances between convex polygons, vectorised over any number of polygon pairs at once.

A polygon is an array ``(..., n, 2)`` of its vertices in order (either orientation) [m]; the leading
axes index a batch (samples of a trajectory, obstacles) and broadcast as in numpy.

Segment-point distance, for the segment [a, b] and the point p:

    d = |a + u (b - a) - p|,   u = clip((p - a).(b - a) / |b - a|^2, 0, 1),   u = 0 when a = b.

Polygon-polygon distance of two convex polygons P, Q:

- 0 when no separating axis exists: none of the edge normals of P or Q has the projections of P and Q
  strictly apart, so polygons that touch or overlap (one inside the other included) are at distance 0;
- otherwise the smallest segment-point distance between an edge of one polygon and a vertex of the
  other. Two disjoint convex polygons have a pair of closest points of which at least one is a vertex,
  so this minimum over both directions is the Euclidean distance.

A zero-length edge (a repeated vertex) has the zero normal, which separates nothing; a one-vertex
polygon is therefore a point, tested against the other polygon's normals only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["polygon_distance", "polygons_separated", "segment_point_distance"]


def segment_point_distance(a: Any, b: Any, p: Any) -> np.ndarray:
    """Distance [m] from the points ``p`` to the segments [``a``, ``b``]; arrays ``(..., 2)`` broadcast
    against each other, the result has their broadcast shape without the last axis."""
    a, b, p = (np.asarray(v, dtype=float) for v in (a, b, p))
    ab = b - a
    ap = p - a
    den = ab[..., 0] * ab[..., 0] + ab[..., 1] * ab[..., 1]
    num = ap[..., 0] * ab[..., 0] + ap[..., 1] * ab[..., 1]
    degenerate = den == 0.0
    u = np.clip(num / np.where(degenerate, 1.0, den), 0.0, 1.0)
    u = np.where(degenerate, 0.0, u)[..., None]
    d = a + u * ab - p
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


def _as_polygons(p: Any, q: Any) -> tuple[np.ndarray, np.ndarray]:
    """Both vertex arrays as floats, their batch axes broadcast to one shape."""
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    for name, v in (("p", p), ("q", q)):
        if v.ndim < 2 or v.shape[-1] != 2 or v.shape[-2] < 1:
            raise ValueError(f"polygon {name} has shape {v.shape}: expected (..., n >= 1, 2) vertices")
    try:
        batch = np.broadcast_shapes(p.shape[:-2], q.shape[:-2])
    except ValueError:
        raise ValueError(
            f"polygons of shapes {p.shape} and {q.shape}: their batch axes do not broadcast"
        ) from None
    return np.broadcast_to(p, batch + p.shape[-2:]), np.broadcast_to(q, batch + q.shape[-2:])


def _edge_normals(poly: np.ndarray) -> np.ndarray:
    """Normal (not normalised) of each edge vertex i -> i+1 (cyclic), ``(..., n, 2)``."""
    edge = np.roll(poly, -1, axis=-2) - poly
    return np.stack([-edge[..., 1], edge[..., 0]], axis=-1)


def polygons_separated(p: Any, q: Any) -> np.ndarray:
    """True where an edge normal of ``p`` or ``q`` has the two projections strictly apart (convex
    polygons ``(..., n, 2)`` and ``(..., m, 2)``; touching is not separated)."""
    p, q = _as_polygons(p, q)
    axes = np.swapaxes(np.concatenate([_edge_normals(p), _edge_normals(q)], axis=-2), -1, -2)
    pa, qa = p @ axes, q @ axes  # projections on every axis: (..., n, n + m), (..., m, n + m)
    apart = (pa.max(axis=-2) < qa.min(axis=-2)) | (qa.max(axis=-2) < pa.min(axis=-2))
    return apart.any(axis=-1)


def _edge_vertex_min(edges_of: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Smallest distance between an edge of ``edges_of`` ``(..., n, 2)`` and a vertex of ``vertices``
    ``(..., m, 2)``."""
    a = edges_of[..., :, None, :]
    b = np.roll(edges_of, -1, axis=-2)[..., :, None, :]
    return segment_point_distance(a, b, vertices[..., None, :, :]).min(axis=(-2, -1))


def polygon_distance(p: Any, q: Any) -> np.ndarray:
    """Euclidean distance [m] between convex polygons ``p`` ``(..., n, 2)`` and ``q`` ``(..., m, 2)``,
    0 where they touch or overlap; an array over the broadcast batch axes, a float (``np.float64``) for
    two single polygons."""
    p, q = _as_polygons(p, q)
    gap = np.minimum(_edge_vertex_min(p, q), _edge_vertex_min(q, p))
    return np.where(polygons_separated(p, q), gap, 0.0)[()]
