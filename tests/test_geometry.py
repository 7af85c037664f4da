"""The vectorised polygon geometry equals its scalar definition, pair by pair, to 1e-12 m.

The reference below is the straightforward definition (one segment, one point, one pair of polygons at a
time), kept here and not in the package; the package's batched functions must reproduce it on random
convex polygons, on the edge cases (a point inside a polygon, zero-length edges, touching polygons) and
on the footprints of real closed-loop runs around the DLC-CA obstacles.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from lmpcc.control.closed_loop import run
from lmpcc.control.metrics import scenario_metrics
from lmpcc.control.pursuit import PursuitController
from lmpcc.scenarios import get_scenario
from lmpcc.scenarios.geometry import polygon_distance, polygons_separated, segment_point_distance
from lmpcc.scenarios.track_check import footprint_corners
from lmpcc.sim import DoubleTrackPlant

TOL = 1e-12  # [m]


# --- the scalar definition ---------------------------------------------------------------------------
def ref_segment_point(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    ab = b - a
    den = float(ab @ ab)
    u = 0.0 if den == 0.0 else min(max(float((p - a) @ ab) / den, 0.0), 1.0)
    return float(np.linalg.norm(a + u * ab - p))


def ref_separated(p: np.ndarray, q: np.ndarray) -> bool:
    for poly in (p, q):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            n = np.array([-edge[1], edge[0]])
            a, b = p @ n, q @ n
            if a.max() < b.min() or b.max() < a.min():
                return True
    return False


def ref_polygon_distance(p: np.ndarray, q: np.ndarray) -> float:
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    if not ref_separated(p, q):
        return 0.0
    best = math.inf
    for a, b in ((p, q), (q, p)):
        for i in range(len(a)):
            for v in b:
                best = min(best, ref_segment_point(a[i], a[(i + 1) % len(a)], v))
    return best


# --- random polygons -----------------------------------------------------------------------------------
def _random_convex(rng: np.random.Generator, n_points: int) -> np.ndarray:
    centre = rng.uniform(-4.0, 4.0, 2)
    pts = centre + rng.normal(scale=rng.uniform(0.2, 2.0), size=(n_points, 2))
    poly = pts[ConvexHull(pts).vertices]  # counter-clockwise
    return poly[::-1] if rng.random() < 0.5 else poly  # both orientations


def test_segment_point_distance_matches_the_scalar_definition():
    rng = np.random.default_rng(0)
    a, b, p = (rng.uniform(-5, 5, (2000, 2)) for _ in range(3))
    b[:200] = a[:200]  # zero-length segments
    p[200:300] = a[200:300] + 0.3 * (b[200:300] - a[200:300])  # points on the segment
    got = segment_point_distance(a, b, p)
    want = np.array([ref_segment_point(*abp) for abp in zip(a, b, p)])
    assert got.shape == (2000,)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    assert np.all(got[200:300] < TOL)
    # broadcasting: one segment against many points
    np.testing.assert_allclose(
        segment_point_distance(a[0], b[0], p), [ref_segment_point(a[0], b[0], v) for v in p], rtol=0, atol=TOL
    )


def test_random_convex_polygons_match_the_scalar_definition_pair_by_pair():
    rng = np.random.default_rng(1)
    n_pairs, sizes = 0, (3, 4, 6, 9)
    n_zero = 0
    for k in sizes:
        for m in sizes:
            ps = [_random_convex(rng, 40) for _ in range(60)]
            qs = [_random_convex(rng, 40) for _ in range(60)]
            # equal vertex counts within a batch: k (m) vertices of each hull in order, still convex;
            # a hull with fewer repeats some (zero-length edges)
            ps = [v[np.sort(np.arange(k) % len(v))] for v in ps]
            qs = [v[np.sort(np.arange(m) % len(v))] for v in qs]
            p, q = np.stack(ps), np.stack(qs)
            got = polygon_distance(p, q)
            want = np.array([ref_polygon_distance(a, b) for a, b in zip(p, q)])
            assert got.shape == (60,)
            np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
            assert np.array_equal(polygons_separated(p, q), [ref_separated(a, b) for a, b in zip(p, q)])
            n_pairs += len(p)
            n_zero += int(np.sum(want == 0.0))
    # both outcomes were exercised: overlapping and separated pairs
    assert 0.1 * n_pairs < n_zero < 0.9 * n_pairs


def test_batch_axes_broadcast_and_a_single_pair_is_a_float():
    rng = np.random.default_rng(2)
    p = np.stack([_random_convex(rng, 4)[:3] for _ in range(5)])  # (5, 3, 2)
    q = np.stack([_random_convex(rng, 4)[:3] for _ in range(7)])  # (7, 3, 2)
    got = polygon_distance(p[:, None], q[None, :])
    assert got.shape == (5, 7)
    want = [[ref_polygon_distance(a, b) for b in q] for a in p]
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    one = polygon_distance(p[0], q[0])
    assert np.ndim(one) == 0 and isinstance(one, float)
    # one obstacle against many footprints
    want = [ref_polygon_distance(a, q[0]) for a in p]
    np.testing.assert_allclose(polygon_distance(p, q[0]), want, rtol=0, atol=TOL)


# --- edge cases ----------------------------------------------------------------------------------------
SQ = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)


@pytest.mark.parametrize(
    "q, expected",
    [
        (SQ + [1.0, 0.0], 0.0),  # sharing an edge
        (SQ + [1.0, 1.0], 0.0),  # sharing a corner
        (SQ + [1.0, 0.5], 0.0),  # edge against edge, shifted
        (SQ, 0.0),  # identical
        (0.25 * SQ + 0.4, 0.0),  # inside
        (4.0 * SQ - 1.5, 0.0),  # around
        (SQ + [3.0, 0.0], 2.0),
        (SQ + [1.5, 1.5], math.sqrt(0.5)),
        (np.array([[0.5, 0.5]]), 0.0),  # a point inside the polygon
        (np.array([[1.0, 0.5]]), 0.0),  # a point on its edge
        (np.array([[2.0, 0.5]]), 1.0),  # a point outside
        (np.array([[2.0, 2.0]]), math.sqrt(2.0)),  # a point off a corner
        (np.array([[2.0, 0.0], [2.0, 0.0], [3.0, 1.0], [2.0, 1.0]]), 1.0),  # a repeated vertex
        (np.array([[2.0, -1.0], [2.0, 2.0]]), 1.0),  # a segment as a polygon
        (np.array([[0.5, -1.0], [0.5, 2.0]]), 0.0),  # a segment crossing it
    ],
)
def test_edge_cases_match_the_scalar_definition_and_the_closed_form(q, expected):
    for a, b in ((SQ, q), (q, SQ), (SQ[::-1], q)):
        got = polygon_distance(a, b)
        assert abs(got - ref_polygon_distance(a, b)) <= TOL
        assert got == pytest.approx(expected, abs=TOL)
        if expected == 0.0:
            assert got == 0.0  # touching and overlapping are exactly 0, not a rounding residue


def test_degenerate_polygons_keep_the_scalar_answers():
    # Two points and collinear point-segment pairs have no separating edge normal: the definition says
    # 0 there, and the vectorised code says the same.
    cases = [
        (np.array([[0.0, 0.0]]), np.array([[3.0, 4.0]])),
        (np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[3.0, 0.0]])),
        (np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[3.0, 1.0]])),
        (np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]), SQ + 2.0),
    ]
    for p, q in cases:
        assert abs(polygon_distance(p, q) - ref_polygon_distance(p, q)) <= TOL
    assert polygon_distance(*cases[2]) == pytest.approx(math.sqrt(5.0), abs=TOL)
    assert polygon_distance(*cases[3]) == pytest.approx(2.0 * math.sqrt(2.0), abs=TOL)


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match=r"polygon q has shape \(4, 3\)"):
        polygon_distance(SQ, np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"polygon p has shape \(0, 2\)"):
        polygon_distance(np.zeros((0, 2)), SQ)
    with pytest.raises(ValueError, match="batch axes do not broadcast"):
        polygon_distance(np.stack([SQ] * 3), np.stack([SQ] * 2))


# --- real runs -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dlc_ca_runs():
    """Pursuit runs through the DLC-CA: at 40 km/h it passes the obstacles, at 60 km/h it hits one."""
    plant = DoubleTrackPlant()
    runs = []
    for kmh in (40.0, 60.0):
        sc = get_scenario("dlc-ca", kmh / 3.6, plant.params)
        runs.append((sc, run(PursuitController(plant.params), plant, sc, ts=0.05, progress=False)))
    return plant.params, runs


def test_real_runs_footprints_match_the_scalar_definition_sample_by_sample(dlc_ca_runs):
    params, runs = dlc_ca_runs
    clearances = []
    for sc, res in runs:
        traj = res.trajectory.dropna(subset=["X", "Y", "psi"])
        corners = footprint_corners(traj["X"], traj["Y"], traj["psi"], params.length, params.width)
        for ob in sc.obstacles:
            oc = ob.corners()
            got = polygon_distance(corners, oc)
            want = np.array([ref_polygon_distance(c, oc) for c in corners])
            np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
            assert np.array_equal(got == 0.0, want == 0.0)
        m = scenario_metrics(res, sc, length=params.length, width=params.width)
        want_min = min(ref_polygon_distance(c, o.corners()) for o in sc.obstacles for c in corners)
        assert abs(m.min_obstacle_clearance - want_min) <= TOL
        clearances.append(m.min_obstacle_clearance)
    assert clearances[0] > 0.1 and clearances[1] == 0.0  # one run clear of the obstacles, one through one
