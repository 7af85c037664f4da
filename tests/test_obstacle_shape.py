"""The MPCC's obstacle shape is conservative: a pose it calls clear does not touch the obstacle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmpcc.control import costs
from lmpcc.control.params import MPCCParams
from lmpcc.scenarios.geometry import polygon_distance
from lmpcc.scenarios.scenario import Obstacle
from lmpcc.scenarios.track_check import footprint_corners

L, W = 4.8, 1.85
O1 = Obstacle.from_bounds("O1", 125.5, 136.5, -1.1425, 1.1425)  # lane 1 blocked over the offset lane


def _clear_by_model(X, Y, psi, n_discs, order, margin=0.0):
    slot = costs.obstacle_slots([O1], 1, L, W, margin, n_discs, order)[0]
    offsets, _ = costs.body_discs(L, W, n_discs)
    return all(
        costs.obstacle_h(X + s * math.cos(psi), Y + s * math.sin(psi), slot, order) >= 1.0 for s in offsets
    )


def _false_clears(n_discs, order):
    """Poses around O1 (yaw up to 0.3 rad) that the model calls clear although the body touches O1."""
    grid = np.meshgrid(
        np.linspace(118.0, 144.0, 53), np.linspace(0.5, 3.5, 31), (-0.3, -0.15, 0.0, 0.15, 0.3), indexing="ij"
    )
    X, Y, psi = (g.ravel() for g in grid)
    # every pose's footprint against O1 in one call; the model is asked only where the body touches
    touches = polygon_distance(footprint_corners(X, Y, psi, L, W), O1.corners()) == 0.0
    return sum(_clear_by_model(*pose, n_discs, order) for pose in zip(X[touches], Y[touches], psi[touches]))


@pytest.mark.parametrize("order", [4, 6])
def test_three_discs_and_a_superellipse_never_call_a_collision_clear(order):
    assert _false_clears(3, order) == 0


def test_the_cg_point_ellipse_misses_collisions_at_the_corners():
    # the paper's CG-point ellipse: why it is not the default
    assert _false_clears(0, 2) > 20


def test_the_discs_cover_the_footprint():
    offsets, r = costs.body_discs(L, W, 3)
    assert offsets == pytest.approx((-1.6, 0.0, 1.6))
    # each corner of the footprint lies on the boundary of the end disc
    assert math.hypot(0.5 * L - offsets[-1], 0.5 * W) == pytest.approx(r)
    assert costs.body_discs(L, W, 0) == ((0.0,), 0.0)


def test_bad_obstacle_shape_parameters_are_named():
    with pytest.raises(ValueError, match="obstacle_order"):
        MPCCParams(obstacle_order=3)
    with pytest.raises(ValueError, match="obstacle_discs"):
        MPCCParams(obstacle_discs=-1)


def test_the_offset_lane_beside_the_obstacle_is_clear():
    # centred in the offset lane (y = 3.5675) beside O1, straight or yawed by 0.1 rad
    for psi in (0.0, 0.1, -0.1):
        assert _clear_by_model(131.0, 3.5675, psi, 3, 6, margin=0.3)
