"""Footprint track check on hand-made trajectories through the ISO 3888-2 courses."""

import math

import numpy as np
import pytest

from lmpcc.scenarios import check_footprint, dlc, dlc_ca, footprint_corners

LENGTH, WIDTH = 4.8, 1.85
V60 = 60 / 3.6


def _smoothstep(x, x0, x1, y0, y1):
    s = np.clip((x - x0) / (x1 - x0), 0.0, 1.0)
    return y0 + (y1 - y0) * s * s * (3 - 2 * s), (y1 - y0) * 6 * s * (1 - s) / (x1 - x0)


def _ideal_dlc_path(sc, dx=0.02):
    """CG path on the gate centres, with smooth lateral transitions over the two gaps.

    Each transition starts once the tail has left the lane (CG half a length past its end): turning
    earlier swings the tail over the lane's right cone line.
    """
    l1, l3, l5 = sc.gates
    x = np.arange(sc.x_start, sc.x_end, dx)
    y1, s1 = _smoothstep(x, l1.x_end + LENGTH / 2, l3.x_start, l1.y_centre, l3.y_centre)
    y2, s2 = _smoothstep(x, l3.x_end + LENGTH / 2, l5.x_start, 0.0, l5.y_centre - l3.y_centre)
    return x, y1 + y2, np.arctan(s1 + s2)


def test_corners_of_a_rotated_footprint():
    c = footprint_corners(1.0, 2.0, math.pi / 2, 4.0, 2.0)
    assert c.shape == (1, 4, 2)
    assert c[0] == pytest.approx(np.array([[0.0, 4.0], [2.0, 4.0], [2.0, 0.0], [0.0, 0.0]]))


def test_straight_drive_fails_at_the_offset_gate_entry_on_the_right():
    sc = dlc(WIDTH, V60)
    x = np.arange(sc.x_start, sc.x_end, 0.01)
    res = check_footprint(sc, x, np.zeros_like(x), np.zeros_like(x), LENGTH, WIDTH)
    assert not res.passed
    assert res.kind == "gate" and res.boundary.startswith("lane 3") and res.side == "right"
    # the front bumper reaches x = 125.5 when the CG is half a length behind it
    assert res.x_first + LENGTH / 2 == pytest.approx(125.5, abs=0.011)
    assert res.index == int(np.argmax(res.violating))
    assert res.excess == pytest.approx(2.1425 + WIDTH / 2)  # the whole width is right of the cone line
    assert res.to_dict()["x_first"] == pytest.approx(res.x_first)


def test_ideal_path_through_the_gate_centres_passes():
    sc = dlc(WIDTH, V60)
    x, y, psi = _ideal_dlc_path(sc)
    res = check_footprint(sc, x, y, psi, LENGTH, WIDTH)
    assert res.passed, res
    assert math.isnan(res.x_first) and res.index == -1 and res.n_violating == 0
    # the conservative rule rejects the same path: the car is still yawed when its nose enters lane 3
    strict = check_footprint(sc, x, y, psi, LENGTH, WIDTH, gate_rule="footprint")
    assert not strict.passed and strict.boundary.startswith("lane 3") and strict.side == "right"
    # turning as soon as the CG leaves lane 1 swings the tail over lane 1's right cone line
    y_early, s_early = _smoothstep(x, sc.gates[0].x_end, sc.gates[1].x_start, 0.0, sc.gates[1].y_centre)
    early = check_footprint(sc, x[x < 125.5], y_early[x < 125.5], np.arctan(s_early[x < 125.5]), LENGTH, WIDTH)
    assert not early.passed and early.boundary.startswith("lane 1") and early.side == "right"
    assert 112.0 < early.x_first < 112.0 + LENGTH / 2


def test_late_return_exits_lane5_on_the_left_and_single_samples_work():
    sc = dlc(WIDTH, V60)
    l5 = sc.gates[2]
    # sitting 0.2 m left of the allowed band inside lane 5
    y = l5.y_left - WIDTH / 2 + 0.2
    res = check_footprint(sc, l5.x_centre, y, 0.0, LENGTH, WIDTH)
    assert not res.passed and res.side == "left" and res.boundary.startswith("lane 5")
    assert res.excess == pytest.approx(0.2)
    assert check_footprint(sc, l5.x_centre, l5.y_centre, 0.0, LENGTH, WIDTH).passed


def test_yawed_entry_crossing_the_first_cone_is_caught_by_the_clipped_rule_only():
    sc = dlc(WIDTH, V60)
    l3 = sc.gates[1]
    # CG before the section, nose inside it and well inside the lane, right side crossing x = 125.5
    # below the right cone line; every corner inside the strip is within the limits.
    psi = 0.3
    X = l3.x_start - 1.0
    Y = l3.y_right + 0.2
    corners = footprint_corners(X, Y, psi, LENGTH, WIDTH)[0]
    in_strip = corners[:, 0] >= l3.x_start
    assert in_strip.any() and np.all(corners[in_strip, 1] > l3.y_right)
    assert check_footprint(sc, X, Y, psi, LENGTH, WIDTH, gate_rule="corners").passed
    res = check_footprint(sc, X, Y, psi, LENGTH, WIDTH)
    assert not res.passed and res.side == "right" and res.boundary.startswith("lane 3")


def test_obstacle_touch_is_reported_with_its_x_and_side():
    sc = dlc_ca(WIDTH, V60)
    o1 = sc.obstacles[0]
    x = np.arange(sc.x_start, 140.0, 0.01)
    # already in the offset lane at y = 2.5, then drifting right (heading kept 0) into O1's band
    y = np.where(x < 128.0, 2.5, np.interp(x, [128.0, 132.0], [2.5, 1.9]))
    res = check_footprint(sc, x, y, np.zeros_like(x), LENGTH, WIDTH)
    assert not res.passed and res.kind == "obstacle" and res.boundary == "O1" and res.side == "right"
    # contact when the right side reaches y = 1.1425: y_cg = 1.1425 + w/2
    x_contact = 128.0 + (2.5 - (o1.y_max + WIDTH / 2)) / 0.6 * 4.0
    assert res.x_first == pytest.approx(x_contact, abs=0.011)


def test_head_on_obstacle_contact_and_road_edge():
    sc = dlc_ca(WIDTH, V60)
    x = np.arange(sc.x_start, 140.0, 0.01)
    res = check_footprint(sc, x, np.zeros_like(x), np.zeros_like(x), LENGTH, WIDTH)
    assert res.boundary == "O1" and res.side == "front"
    assert res.x_first + LENGTH / 2 == pytest.approx(125.5, abs=0.011)
    # drifting off the right road edge before the obstacles: "anywhere" along the road
    y = np.interp(x, [0.0, 50.0, 60.0], [0.0, 0.0, -1.0])
    res = check_footprint(sc, x, y, np.zeros_like(x), LENGTH, WIDTH)
    assert res.kind == "edge" and res.side == "right" and 50.0 < res.x_first < 60.0
    y_contact = -1.1425 + WIDTH / 2
    assert res.x_first == pytest.approx(50.0 + 10.0 * (-y_contact), abs=0.011)


def test_bad_input_is_named():
    sc = dlc(WIDTH, V60)
    with pytest.raises(ValueError, match="gate_rule"):
        check_footprint(sc, 0.0, 0.0, 0.0, LENGTH, WIDTH, gate_rule="cones")
    with pytest.raises(ValueError, match="lengths"):
        check_footprint(sc, np.zeros(3), np.zeros(4), 0.0, LENGTH, WIDTH)
    with pytest.raises(ValueError, match="NaN"):
        check_footprint(sc, [0.0, np.nan], 0.0, 0.0, LENGTH, WIDTH)
    with pytest.raises(ValueError, match="width"):
        check_footprint(sc, 0.0, 0.0, 0.0, LENGTH, -1.0)
