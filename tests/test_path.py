"""Reference path: arc-length parameterisation, heading/curvature, projection, contouring and lag errors."""

import casadi as ca
import numpy as np
import pytest

from lmpcc.control.path import LOCAL_FIELDS, ReferencePath, contouring_lag, local_errors


def straight(angle=0.0, length=50.0):
    c, s = np.cos(angle), np.sin(angle)
    return ReferencePath([0.0, length * c], [0.0, length * s], extension=10.0)


def arc(radius=20.0, sweep=np.pi / 2, n=40, method="cubic"):
    a = np.linspace(0.0, sweep, n)
    return ReferencePath(radius * np.sin(a), radius * (1.0 - np.cos(a)), extension=10.0, method=method)


def test_straight_line_geometry_and_errors():
    p = straight()
    assert p.theta_end - p.theta_start == pytest.approx(50.0, abs=1e-9)
    th = p.theta_start + 10.0
    x, y = p.position(th)
    assert (float(x), float(y)) == pytest.approx((10.0, 0.0), abs=1e-9)
    assert float(p.heading(th)) == pytest.approx(0.0, abs=1e-12)
    assert float(p.curvature(th)) == pytest.approx(0.0, abs=1e-9)
    # hand-computed: 2 m left of the path and 2 m ahead of theta
    e_con, e_lag = p.errors(12.0, 2.0, th)
    assert (float(e_con), float(e_lag)) == pytest.approx((2.0, 2.0), abs=1e-9)
    pr = p.project(10.0, -1.5, th + 1.0)
    assert pr.theta == pytest.approx(th, abs=1e-8)
    assert pr.e_con == pytest.approx(-1.5, abs=1e-9)
    assert pr.e_lag == pytest.approx(0.0, abs=1e-9)
    assert pr.method == "newton"
    # the straight extension continues the line beyond the waypoints
    x, y = p.position(p.theta_end + 5.0)
    assert (float(x), float(y)) == pytest.approx((55.0, 0.0), abs=1e-9)


def test_diagonal_line_heading_and_signs():
    p = straight(np.pi / 4)
    th = p.theta_start + 10.0
    assert float(p.heading(th)) == pytest.approx(np.pi / 4, abs=1e-9)
    # a point displaced along the left normal (-sin, cos) by 1 m and along the tangent by 0.5 m
    x0, y0 = (float(v) for v in p.position(th))
    c = s = np.sqrt(0.5)
    e_con, e_lag = p.errors(x0 - s * 1.0 + c * 0.5, y0 + c * 1.0 + s * 0.5, th)
    assert (float(e_con), float(e_lag)) == pytest.approx((1.0, 0.5), abs=1e-9)


@pytest.mark.parametrize("method", ["cubic", "pchip"])
def test_circle_arc_length_curvature_projection(method):
    R = 20.0
    p = arc(R, method=method)
    assert p.theta_end - p.theta_start == pytest.approx(R * np.pi / 2, rel=2e-3)
    th = np.linspace(p.theta_start + 3.0, p.theta_end - 3.0, 50)
    dx, dy = p.tangent(th)
    np.testing.assert_allclose(np.hypot(dx, dy), 1.0, atol=1e-3)
    # the cubic spline reproduces the circle's curvature closely; PCHIP (C1 in the first pass) wobbles
    np.testing.assert_allclose(p.curvature(th), 1.0 / R, rtol=0.01 if method == "cubic" else 0.15)
    # a point at radius 25 (outside a left turn, i.e. to the right): e_con = -5 at the polar angle
    a = 0.6
    q = (25.0 * np.sin(a), R - 25.0 * np.cos(a))
    pr = p.project(*q)
    assert pr.method == "global"
    assert pr.theta - p.theta_start == pytest.approx(R * a, rel=3e-3)
    assert pr.e_con == pytest.approx(-5.0, abs=5e-3)
    assert pr.distance == pytest.approx(5.0, abs=5e-3)
    assert abs(pr.e_lag) < 1e-6
    # inside the circle: positive contouring error
    pr_in = p.project(17.0 * np.sin(a), R - 17.0 * np.cos(a), pr.theta)
    assert pr_in.e_con == pytest.approx(3.0, abs=5e-3)
    # heading continues counter-clockwise
    assert float(p.heading(pr.theta)) == pytest.approx(a, abs=5e-3)


def test_projection_far_guess_uses_global_search():
    p = arc()
    target = p.project(5.0, 3.0)
    far = p.project(5.0, 3.0, theta_guess=target.theta + 15.0)
    assert far.method == "global"
    assert far.theta == pytest.approx(target.theta, abs=1e-6)
    near = p.project(5.0, 3.0, theta_guess=target.theta + 1.0)
    assert near.method == "newton"
    assert near.iterations <= 20


def test_casadi_forms_match_numpy_and_are_differentiable():
    p = arc(method="pchip")
    x, y, th = ca.SX.sym("x"), ca.SX.sym("y"), ca.SX.sym("th")
    e_con, e_lag = p.casadi_errors(x, y, th)
    f = ca.Function("f", [x, y, th], [e_con, e_lag, ca.jacobian(ca.vertcat(e_con, e_lag), th)])
    for t in (p.theta_start + 4.0, p.theta_start + 17.3, p.theta_end - 2.0):
        xv, yv = 3.0, 4.0
        c_ca, l_ca, j_ca = (np.asarray(v).ravel() for v in f(xv, yv, t))
        c_np, l_np = p.errors(xv, yv, t)
        # the B-spline interpolates the numpy spline on the grid; between grid points they agree to 1 mm
        assert c_ca[0] == pytest.approx(float(c_np), abs=1e-3)
        assert l_ca[0] == pytest.approx(float(l_np), abs=1e-3)
        h = 1e-5
        fd = (np.array(p.errors(xv, yv, t + h)) - np.array(p.errors(xv, yv, t - h))) / (2 * h)
        np.testing.assert_allclose(j_ca, fd.ravel(), atol=2e-3)
        # and the symbolic derivative is the exact derivative of the symbolic function
        fe = ca.Function("fe", [x, y, th], [ca.vertcat(e_con, e_lag)])
        fd_ca = (np.asarray(fe(xv, yv, t + h)).ravel() - np.asarray(fe(xv, yv, t - h)).ravel()) / (2 * h)
        np.testing.assert_allclose(j_ca, fd_ca, atol=1e-6)


def test_local_model_matches_spline_within_window():
    p = ReferencePath(
        [0, 12, 25.5, 31, 36.5, 49, 61], [0, 0, 3.5675, 3.5675, 3.5675, 0.3575, 0.3575], method="pchip"
    )
    bar = p.theta_start + 14.0
    par = p.local_parameters(bar)[0]
    assert par.shape == (len(LOCAL_FIELDS),)
    for d in (-2.0, -0.7, 0.0, 1.3, 2.0):
        xe, ye = 10.0, 1.0
        c_loc, l_loc = local_errors(xe, ye, bar + d, par)
        c_ref, l_ref = p.errors(xe, ye, bar + d)
        assert float(c_loc) == pytest.approx(float(c_ref), abs=2e-2)
        assert float(l_loc) == pytest.approx(float(l_ref), abs=2e-2)
    c0, l0 = local_errors(10.0, 1.0, bar, par)
    c1, l1 = p.errors(10.0, 1.0, bar)
    assert (float(c0), float(l0)) == pytest.approx((float(c1), float(l1)), abs=1e-9)


def test_contouring_lag_symbolic_equals_numeric():
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    e = ca.Function("e", [x, y], list(contouring_lag(x, y, 1.0, 2.0, 0.3)))
    num = contouring_lag(np.array(4.0), np.array(-1.0), 1.0, 2.0, 0.3)
    sym = [float(v) for v in e(4.0, -1.0)]
    assert sym == pytest.approx([float(v) for v in num], abs=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"x": [0.0], "y": [0.0]}, "at least 2"),
        ({"x": [0.0, 1.0], "y": [0.0]}, "must match"),
        ({"x": [0.0, 0.0, 1.0], "y": [0.0, 0.0, 1.0]}, "coincide"),
        ({"x": [0.0, np.nan], "y": [0.0, 1.0]}, "NaN"),
        ({"x": [0.0, 1.0], "y": [0.0, 1.0], "resolution": 0.0}, "resolution"),
        ({"x": [0.0, 1.0], "y": [0.0, 1.0], "method": "linear"}, "method"),
    ],
)
def test_bad_waypoints_raise_named_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ReferencePath(**kwargs)


def test_bad_projection_input_raises():
    with pytest.raises(ValueError, match="position"):
        straight().project(np.nan, 0.0)
    with pytest.raises(ValueError, match="theta_guess"):
        straight().project(1.0, 0.0, theta_guess=np.inf)
