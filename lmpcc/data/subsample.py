"""Farthest-point subsampling: a dictionary of at most n training points that covers the feature space.

Greedy farthest-point (max-min) selection in standardised features u = (z - mean) / std: start at the
point nearest the centroid, then repeatedly add the point whose distance to the selected set is largest,

    i_{m+1} = argmax_i  min_{j <= m} || u_i - u_{i_j} ||_2 .

The selected set is a 2-approximation of the best n-point covering radius (Gonzalez 1985). It keeps the
rare points at the limit of handling, which a random subset of a run (mostly straight driving) would
drop. Cost O(N n d) time, O(N) memory. Exact duplicates are never selected twice while distinct points
remain.
"""

from __future__ import annotations

import numpy as np

__all__ = ["farthest_point_indices", "standardise"]


def standardise(z: np.ndarray, mean: np.ndarray | None = None, std: np.ndarray | None = None) -> np.ndarray:
    """(z - mean) / std per column (defaults: the column means and standard deviations of ``z``).

    A constant column (std 0) is left centred, not divided, so it contributes no distance.
    """
    z = np.asarray(z, dtype=float)
    mean = z.mean(axis=0) if mean is None else np.asarray(mean, dtype=float)
    std = z.std(axis=0) if std is None else np.asarray(std, dtype=float)
    safe = np.where(std > 0.0, std, 1.0)
    return (z - mean) / safe


def farthest_point_indices(z: np.ndarray, n: int, *, standardize: bool = True) -> np.ndarray:
    """Indices (in selection order) of at most ``n`` farthest-point-sampled rows of ``z`` (N, d).

    Args:
        z: finite features (N, d).
        n: dictionary size (>= 1); all N rows (in selection order) when N <= n.
        standardize: measure distances in standardised features (module docstring); False uses ``z``.

    Raises:
        ValueError: for a non-finite ``z``, a wrong shape or ``n < 1``.
    """
    z = np.asarray(z, dtype=float)
    if z.ndim != 2 or z.shape[0] == 0:
        raise ValueError(f"farthest_point_indices: z has shape {z.shape}, expected (N, d) with N >= 1")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"farthest_point_indices: n = {n!r} is invalid: expected an integer >= 1")
    if not np.all(np.isfinite(z)):
        raise ValueError("farthest_point_indices: z contains NaN or inf (drop those rows first)")
    u = standardise(z) if standardize else z
    m = min(int(n), u.shape[0])
    first = int(np.argmin(np.sum((u - u.mean(axis=0)) ** 2, axis=1)))
    chosen = np.empty(m, dtype=np.int64)
    chosen[0] = first
    dist = np.sum((u - u[first]) ** 2, axis=1)
    dist[first] = -1.0
    for k in range(1, m):
        i = int(np.argmax(dist))
        chosen[k] = i
        dist = np.minimum(dist, np.sum((u - u[i]) ** 2, axis=1))
        # Selected points (and their duplicates, at distance 0) must not be picked before new ones.
        dist[chosen[: k + 1]] = -1.0
    return chosen
