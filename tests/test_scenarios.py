"""ISO 3888-2 geometry, the collision-avoidance variant, scenario lookup and the manoeuvre programmes."""

import math

import numpy as np
import pytest

from lmpcc.scenarios import (
    ConstantRadiusCircle,
    ConstantSpeedCircle,
    Edge,
    Gate,
    Scenario,
    StepSteer,
    dlc,
    dlc_ca,
    get_scenario,
    iso3888_2_layout,
)
from lmpcc.vehicle.params import GRAVITY, VehicleParams

V60 = 60 / 3.6


def test_iso3888_2_sections_for_the_sedan_match_the_standard_table():
    lay = iso3888_2_layout(1.85)
    l1, l3, l5 = lay.lanes
    assert [l1.width, l3.width, l5.width] == pytest.approx([2.285, 2.85, 3.0], abs=1e-12)
    assert [l1.y_centre, l3.y_centre, l5.y_centre] == pytest.approx([0.0, 3.5675, 0.3575], abs=1e-12)
    # section lengths: lane, gap, lane, gap, lane
    sections = [l1.length, l3.x_start - l1.x_end, l3.length, l5.x_start - l3.x_end, l5.length]
    assert sections == pytest.approx([12.0, 13.5, 11.0, 12.5, 12.0])
    assert lay.length == pytest.approx(61.0)
    assert (l1.x_start, l3.x_start, l3.x_end, l5.x_start, l5.x_end) == pytest.approx((100, 125.5, 136.5, 149, 161))
    # 1 m edge-to-edge gap to the offset lane, exit lane's right edge in line with lane 1
    assert l3.y_right - l1.y_left == pytest.approx(1.0)
    assert l5.y_right == pytest.approx(l1.y_right)


def test_lane_widths_scale_with_vehicle_width_and_lane5_is_at_least_3m():
    lay = iso3888_2_layout(1.61)
    assert lay.lane1.width == pytest.approx(1.1 * 1.61 + 0.25)
    assert lay.lane3.width == pytest.approx(2.61)
    assert lay.lane5.width == pytest.approx(3.0)
    wide = iso3888_2_layout(2.5)
    assert wide.lane5.width == pytest.approx(1.3 * 2.5 + 0.25)


def test_dlc_scenario_contents():
    sc = dlc(1.85, V60)
    assert sc.name == "dlc" and not sc.prioritisation and sc.obstacles == ()
    assert sc.v_ref == pytest.approx(V60)
    assert sc.x_start == 0.0 and sc.start.vx == pytest.approx(V60) and sc.x_end > 161.0
    # reference passes through every gate centre and is straight in each lane
    for g in sc.gates:
        inside = (sc.reference_x >= g.x_start) & (sc.reference_x <= g.x_end)
        assert inside.sum() >= 2
        assert np.allclose(sc.reference_y[inside], g.y_centre)
    assert np.all(np.diff(sc.reference_x) > 0)
    # two cone lines per lane, as edges over the section, and cones just outside the lane limits
    assert len(sc.edges) == 6
    cones = sc.cone_array()
    assert cones.shape == (30, 2)
    lane3_cones = cones[(cones[:, 0] >= 125.5) & (cones[:, 0] <= 136.5)]
    assert np.sort(np.unique(np.round(lane3_cones[:, 1], 6))) == pytest.approx([2.1425 - 0.15, 4.9925 + 0.15])


def test_dlc_ca_obstacles_block_the_lanes_and_edges_bound_the_road():
    sc = dlc_ca(1.85, 55 / 3.6)
    assert sc.name == "dlc-ca" and sc.prioritisation and sc.gates == ()
    o1, o2 = sc.obstacles
    assert (o1.x_min, o1.x_max, o1.y_min, o1.y_max) == pytest.approx((125.5, 136.5, -1.1425, 1.1425))
    assert (o2.x_min, o2.x_max, o2.y_min, o2.y_max) == pytest.approx((149.0, 161.0, 2.1425, 4.9925))
    right, left = sorted(sc.edges, key=lambda e: e.y)
    assert right.side == "right" and right.y == pytest.approx(-1.1425)
    assert left.side == "left" and left.y == pytest.approx(4.9925)
    assert math.isinf(right.x_start) and math.isinf(right.x_end)
    assert np.allclose(sc.reference_y, 0.0)
    assert len(sc.lanes) == 3


def test_get_scenario_by_name_and_errors():
    p = VehicleParams()
    assert get_scenario("dlc", V60, p).gates == dlc(p.width, V60).gates
    assert get_scenario("dlc-ca", V60, p).obstacles == dlc_ca(p.width, V60).obstacles
    with pytest.raises(ValueError, match="'dlc', 'dlc-ca'"):
        get_scenario("moose", V60, p)
    with pytest.raises(ValueError, match="speed = 60"):
        dlc(1.85, 60.0)  # km/h passed as m/s
    with pytest.raises(ValueError, match="vehicle_width"):
        dlc(-1.0, V60)


def test_scenario_validation():
    sc = dlc(1.85, V60)
    with pytest.raises(ValueError, match="strictly increasing"):
        Scenario(**{**sc.__dict__, "reference": ((0.0, 0.0), (0.0, 1.0))})
    with pytest.raises(ValueError, match="side"):
        Edge("e", 1.0, "up")
    with pytest.raises(ValueError, match="x_end"):
        Gate("g", 10.0, 5.0, 0.0, 2.0)
    d = sc.to_dict()
    assert d["gates"][1]["y_centre"] == pytest.approx(3.5675)


def test_edge_signed_distance_positive_on_the_road():
    right = Edge("r", -1.0, "right")
    left = Edge("l", 4.0, "left")
    assert right.signed_distance(0.0, 0.5) == pytest.approx(1.5)
    assert left.signed_distance(0.0, 4.5) == pytest.approx(-0.5)


def test_steady_state_ladders():
    cs = ConstantSpeedCircle.up_to_limit(V60, mu=0.8)
    ays = [t.ay_g for t in cs.targets()]
    assert ays == pytest.approx([0.1 * k for k in range(1, 9)])
    assert cs.targets()[0].yaw_rate == pytest.approx(0.1 * GRAVITY / V60)
    cr = ConstantRadiusCircle(40.0, (2.0, 4.0))
    assert [t.speed for t in cr.targets()] == pytest.approx([math.sqrt(80.0), math.sqrt(160.0)])
    assert cr.targets()[1].radius == pytest.approx(40.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        ConstantSpeedCircle(V60, (3.0, 2.0))


def test_step_steer_programme():
    st = StepSteer(V60, 0.03, t_step=0.5, ramp_time=0.1, duration=2.0)
    t = st.times(0.01)
    d = st.steer(t)
    assert t[-1] == pytest.approx(2.0)
    assert d[t < 0.5].max() == 0.0
    assert st.steer(0.55) == pytest.approx(0.015)
    assert np.all(d[t >= 0.6 - 1e-12] == pytest.approx(0.03))
    assert st.t_half == pytest.approx(0.55)
    with pytest.raises(ValueError, match="amplitude"):
        StepSteer(V60, 0.0)


def test_draw_scenario_saves_a_figure(tmp_path):
    from lmpcc.plotting import draw_footprints, draw_scenario, new_figure, save_figure

    fig, (a, b) = new_figure(2, 1)
    draw_scenario(a, dlc(1.85, V60))
    sc = dlc_ca(1.85, V60)
    draw_scenario(b, sc, x_range=(90.0, 175.0))
    x = np.linspace(90.0, 175.0, 20)
    draw_footprints(b, x, np.zeros_like(x), np.zeros_like(x), 4.8, 1.85, every=2)
    assert b.get_xlim() == (90.0, 175.0)
    # 3 lane outlines + 2 obstacles + 10 footprints
    assert len(b.patches) == 15
    path = save_figure(fig, tmp_path / "course.png")
    assert path.stat().st_size > 5_000
    assert not list(tmp_path.glob(".*.tmp*"))


def test_dlc_ca_obstacles_appear_late_by_default():
    from lmpcc.scenarios import dlc_ca
    from lmpcc.scenarios.iso3888 import DEFAULT_DETECTION_RANGE

    assert dlc_ca(1.85, 18.0).detection_range == DEFAULT_DETECTION_RANGE == 15.0
    assert dlc_ca(1.85, 18.0, detection_range=None).detection_range is None
