"""Single-track model of eq. (1): linear-range gains, backends, mismatch inputs, RK4, drag, validation."""

import math

import casadi as ca
import numpy as np
import pytest

from lmpcc import config
from lmpcc.vehicle import (
    CASADI,
    DELTA,
    FXF,
    FXR,
    GRAVITY,
    NUMPY,
    PSI,
    VX,
    VY,
    FialaParams,
    R,
    SingleTrack,
    VehicleParams,
    X,
    Y,
    bicycle,
    fiala,
    fiala_smooth,
    ops_for,
    rk4_step,
    steady_state,
    steady_state_for_lateral_acceleration,
)

P = VehicleParams()


def _random_points(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = np.column_stack(
        [
            rng.uniform(-50, 50, n),
            rng.uniform(-5, 5, n),
            rng.uniform(-math.pi, math.pi, n),
            rng.uniform(3, 35, n),
            rng.uniform(-2, 2, n),
            rng.uniform(-1, 1, n),
        ]
    )
    u = np.column_stack([rng.uniform(-0.45, 0.45, n), rng.uniform(-6000, 0, n), rng.uniform(-5000, 4000, n)])
    d = np.column_stack([rng.uniform(-2000, 2000, n), rng.uniform(-2000, 2000, n), rng.uniform(-0.2, 0.2, n)])
    ax = rng.uniform(-8, 3, n)
    return x, u, d, ax


# --- linear range -------------------------------------------------------------------------------
@pytest.mark.parametrize("tyre", ["smooth", "exact"])
@pytest.mark.parametrize("kmh", [40.0, 60.0, 80.0, 100.0])
def test_linear_range_yaw_rate_gain_matches_the_analytic_bicycle(tyre, kmh):
    v, delta = kmh / 3.6, 0.002
    ss = steady_state(P, v, delta, tyre=tyre)
    assert ss.r / delta == pytest.approx(bicycle.yaw_rate_gain(P, v), rel=0.02)
    assert ss.ay / delta == pytest.approx(bicycle.lateral_acceleration_gain(P, v), rel=0.02)
    # The sideslip gain crosses zero near 64 km/h: compare on the scale of its low-speed value l_r / L.
    assert ss.beta / delta == pytest.approx(bicycle.sideslip_gain(P, v), abs=0.02 * P.l_r / P.L)
    # The returned point is an equilibrium of the model's body dynamics.
    m = SingleTrack(P, tyre=tyre)
    xd = m.rhs(ss.state, ss.input, ax=-ss.r * ss.vy)
    np.testing.assert_allclose(xd[[VX, VY, R]], 0.0, atol=1e-8)


def test_bicycle_characteristic_speed_and_understeer():
    k_us = bicycle.understeer_gradient(P)
    assert k_us == pytest.approx(0.0027, rel=0.02)
    v_ch = bicycle.characteristic_speed(P)
    assert v_ch == pytest.approx(math.sqrt(P.L / k_us), rel=1e-14)
    speeds = np.linspace(5, 80, 7501)
    assert speeds[np.argmax(bicycle.yaw_rate_gain(P, speeds))] == pytest.approx(v_ch, abs=0.02)
    # At the characteristic speed the gain is half that of a neutral-steer car.
    assert bicycle.yaw_rate_gain(P, v_ch) == pytest.approx(0.5 * v_ch / P.L, rel=1e-12)
    assert bicycle.critical_speed(P) == math.inf
    over = config.replace(P, tyre=FialaParams(c_alpha_front=150e3, c_alpha_rear=100e3))
    assert bicycle.characteristic_speed(over) == math.inf
    assert bicycle.critical_speed(over) == pytest.approx(math.sqrt(-over.L / over.understeer_gradient))
    # delta(a_y) inverts the lateral-acceleration gain.
    v = 22.0
    assert bicycle.steering_for_lateral_acceleration(P, v, 3.0) * bicycle.lateral_acceleration_gain(
        P, v
    ) == pytest.approx(3.0, rel=1e-12)
    with pytest.raises(ValueError, match="speed"):
        bicycle.yaw_rate_gain(P, 0.0)


def test_steady_state_for_lateral_acceleration():
    v = 80 / 3.6
    small = steady_state_for_lateral_acceleration(P, v, 0.5)
    assert small.ay == pytest.approx(0.5, rel=1e-10)
    assert small.delta == pytest.approx(bicycle.steering_for_lateral_acceleration(P, v, 0.5), rel=0.02)
    # Towards the grip limit the nonlinear tyres need more steering than the linear model.
    big = steady_state_for_lateral_acceleration(P, v, 8.0)
    assert big.delta > bicycle.steering_for_lateral_acceleration(P, v, 8.0) * 1.05
    back = steady_state(P, v, big.delta)
    assert back.ay == pytest.approx(8.0, rel=1e-8)
    # Axle forces carry the centripetal force and balance the yaw moment.
    assert big.fy_front * math.cos(big.delta) + big.fy_rear == pytest.approx(P.mass * 8.0, rel=1e-8)
    with pytest.raises(ValueError, match="no steady state"):
        steady_state_for_lateral_acceleration(P, v, 1.05 * P.tyre.mu * GRAVITY)
    # On a lower friction road the reachable a_y scales with mu.
    low = config.replace(P, tyre=FialaParams(mu=0.8))
    near = steady_state_for_lateral_acceleration(low, v, 0.9 * 0.8 * GRAVITY)
    assert near.fy_front / (0.8 * near.fz_front) > 0.88
    with pytest.raises(ValueError, match="no steady state"):
        steady_state_for_lateral_acceleration(low, v, 0.8 * GRAVITY)
    with pytest.raises(ValueError, match="speed"):
        steady_state(P, -3.0, 0.01)
    with pytest.raises(ValueError, match="delta"):
        steady_state(P, 20.0, float("nan"))


# --- backends ------------------------------------------------------------------------------------
@pytest.mark.parametrize("tyre", ["smooth", "exact"])
def test_numpy_casadi_sx_and_mx_agree(tyre):
    m = SingleTrack(P, tyre=tyre)
    x, u, d, ax = _random_points(40)
    num = m.rhs(x, u, d, ax=ax)
    num_static = m.rhs(x, u, d)
    assert num.shape == (40, 6)
    for kind in ("SX", "MX"):
        f = m.casadi_function(kind, with_ax=True)
        f_static = m.casadi_function(kind)
        assert f.name_in() == ["x", "u", "d", "ax"] and f_static.name_in() == ["x", "u", "d"]
        sym = np.array(f.map(40)(x.T, u.T, d.T, ax[None])).T
        np.testing.assert_allclose(sym, num, rtol=1e-12, atol=1e-12)
        sym_static = np.array(f_static.map(40)(x.T, u.T, d.T)).T
        np.testing.assert_allclose(sym_static, num_static, rtol=1e-12, atol=1e-12)
        fd = m.discrete_function(0.05, 2, kind, with_ax=True)
        step = np.array(fd.map(40)(x.T, u.T, d.T, ax[None])).T
        np.testing.assert_allclose(step, m.step(x, u, d, 0.05, 2, ax=ax), rtol=1e-12, atol=1e-12)
    # A batched numpy call equals the row-by-row calls, and DM arguments give the same numbers.
    for i in (0, 17):
        np.testing.assert_allclose(m.rhs(x[i], u[i], d[i], ax=ax[i]), num[i], rtol=1e-15, atol=0)
        dm = m.rhs(ca.DM(x[i]), u[i], d[i], ax=ax[i])
        np.testing.assert_allclose(np.array(dm).ravel(), num[i], rtol=1e-12, atol=1e-12)


def test_backend_selection_and_helpers():
    assert ops_for(1.0, np.ones(3)) is NUMPY
    assert ops_for(np.ones(3), ca.SX.sym("a")) is CASADI
    assert ops_for(ca.DM(1.0)) is CASADI
    assert ops_for([0.0, ca.MX.sym("b")]) is CASADI
    # numpy stacking broadcasts constant entries against per-sample ones, along the last axis.
    st = NUMPY.stack([np.arange(3.0), 2.0])
    np.testing.assert_array_equal(st, [[0, 2], [1, 2], [2, 2]])
    np.testing.assert_array_equal(NUMPY.component(st, 1), [2, 2, 2])
    np.testing.assert_array_equal(NUMPY.if_else(np.array([1.0, -1.0]) > 0, 3.0, 4.0), [3.0, 4.0])
    a = ca.SX.sym("a")
    e = CASADI.if_else(a > 0, CASADI.sign(a) * CASADI.fmin(a, 2.0), CASADI.fabs(a))
    f = ca.Function("f", [a], [CASADI.vertcat([e, CASADI.component(CASADI.stack([a, 2 * a]), 1)])])
    np.testing.assert_array_equal(np.array(f(3.0)).ravel(), [2.0, 6.0])
    np.testing.assert_array_equal(np.array(f(-1.5)).ravel(), [1.5, -3.0])


def test_rhs_accepts_symbolic_mixtures_and_broadcasting():
    m = SingleTrack(P)
    xs = ca.SX.sym("x", 6)
    delta = ca.SX.sym("delta")
    expr = m.rhs(xs, [delta, 0.0, 500.0])
    assert isinstance(expr, ca.SX) and expr.shape == (6, 1)
    x, u, _, _ = _random_points(5)
    # One state against many inputs broadcasts like numpy.
    assert m.rhs(x[0], u).shape == (5, 6)
    np.testing.assert_allclose(m.rhs(x[0], u)[3], m.rhs(x[0], u[3]), rtol=1e-15)


def test_jacobian_matches_finite_differences():
    m = SingleTrack(P)
    f = m.casadi_function("SX", with_ax=True)
    xs, us, ds, axs = (ca.SX.sym(n, k) for n, k in (("x", 6), ("u", 3), ("d", 3), ("ax", 1)))
    z = ca.vertcat(xs, us, ds, axs)
    jac = ca.Function("j", [z], [ca.jacobian(f(xs, us, ds, axs), z)])
    x, u, d, ax = _random_points(3, seed=5)
    for i in range(3):
        z0 = np.concatenate([x[i], u[i], d[i], [ax[i]]])
        j = np.array(jac(z0))
        scale = np.maximum(np.abs(z0), 1.0) * 1e-6
        fd = np.empty_like(j)
        for k in range(z0.size):
            hi, lo = z0.copy(), z0.copy()
            hi[k] += scale[k]
            lo[k] -= scale[k]
            fd[:, k] = (
                m.rhs(hi[:6], hi[6:9], hi[9:12], ax=hi[12]) - m.rhs(lo[:6], lo[6:9], lo[9:12], ax=lo[12])
            ) / (2 * scale[k])
        np.testing.assert_allclose(j, fd, rtol=1e-5, atol=1e-6)


# --- equations -----------------------------------------------------------------------------------
def test_mismatch_inputs_enter_exactly_as_eq_1():
    m = SingleTrack(P)
    x = np.array([3.0, -1.0, 0.4, 18.0, 0.7, 0.35])
    u = np.array([0.12, -800.0, 1500.0])
    ax = -1.2
    base = m.rhs(x, u, ax=ax)
    np.testing.assert_array_equal(m.rhs(x, u, np.zeros(3), ax=ax), base)
    dF, dr = 900.0, 0.07
    c, s = math.cos(u[DELTA]), math.sin(u[DELTA])

    diff = m.rhs(x, u, [dF, 0.0, 0.0], ax=ax) - base
    expect = np.zeros(6)
    expect[[VX, VY, R]] = [-dF * s / P.mass, dF * c / P.mass, dF * c * P.l_f / P.yaw_inertia]
    np.testing.assert_allclose(diff, expect, rtol=1e-9, atol=1e-12)

    diff = m.rhs(x, u, [0.0, dF, 0.0], ax=ax) - base
    expect = np.zeros(6)
    expect[[VY, R]] = [dF / P.mass, -dF * P.l_r / P.yaw_inertia]
    np.testing.assert_allclose(diff, expect, rtol=1e-9, atol=1e-12)

    # "coupling" (eq. 1 as written): dr only in the coupling terms (r + dr) v, not in psi_dot, r_dot or
    # the tyre forces.
    mc = SingleTrack(P, dr_placement="coupling")
    diff = mc.rhs(x, u, [0.0, 0.0, dr], ax=ax) - base
    expect = np.zeros(6)
    expect[[VX, VY]] = [dr * x[VY], -dr * x[VX]]
    np.testing.assert_allclose(diff, expect, rtol=1e-9, atol=1e-12)
    assert diff[PSI] == 0.0 and diff[R] == 0.0 and diff[X] == 0.0 and diff[Y] == 0.0
    np.testing.assert_array_equal(mc.stage_correction([0.0, 0.0, dr]), np.zeros(6))

    # "stage" (default): dr leaves the derivative alone and is added to r once per step.
    np.testing.assert_array_equal(m.rhs(x, u, [0.0, 0.0, dr], ax=ax), base)
    for substeps in (1, 3):
        x1 = m.step(x, u, [dF, 0.0, dr], 0.05, substeps=substeps, ax=ax)
        x0 = m.step(x, u, [dF, 0.0, 0.0], 0.05, substeps=substeps, ax=ax)
        expect = np.zeros(6)
        expect[R] = dr
        np.testing.assert_allclose(x1 - x0, expect, rtol=0, atol=1e-12)
    F = m.discrete_function(0.05)
    np.testing.assert_allclose(
        np.asarray(F(x, u, [dF, 0.0, dr])).ravel(), m.step(x, u, [dF, 0.0, dr], 0.05), rtol=1e-12, atol=1e-12
    )
    sym = ca.SX.sym("d", 3)
    corr = ca.Function("c", [sym], [m.stage_correction(sym)])
    np.testing.assert_allclose(np.asarray(corr([1.0, 2.0, dr])).ravel(), [0, 0, 0, 0, 0, dr], atol=0)


def test_rhs_reproduces_eq_1_term_by_term():
    m = SingleTrack(P, tyre="exact")
    x = np.array([0.0, 0.0, -0.3, 25.0, -0.4, 0.2])
    u = np.array([0.05, -1000.0, 2000.0])
    ax = 0.8
    fz_f = P.mass * GRAVITY * P.l_r / P.L - P.mass * ax * P.cg_height / P.L
    fz_r = P.mass * GRAVITY * P.l_f / P.L + P.mass * ax * P.cg_height / P.L
    a_f = u[DELTA] - math.atan2(x[VY] + P.l_f * x[R], x[VX])
    a_r = -math.atan2(x[VY] - P.l_r * x[R], x[VX])
    t = P.tyre
    fy_f = fiala(a_f, fz_f, u[FXF], t.c_alpha_front, t.mu, t.fx_derating)
    fy_r = fiala(a_r, fz_r, u[FXR], t.c_alpha_rear, t.mu, t.fx_derating)
    drag = 0.5 * P.air_density * P.drag_area * x[VX] ** 2 + P.rolling_resistance * P.mass * GRAVITY
    c, s = math.cos(u[DELTA]), math.sin(u[DELTA])
    expect = [
        x[VX] * math.cos(x[PSI]) - x[VY] * math.sin(x[PSI]),
        x[VX] * math.sin(x[PSI]) + x[VY] * math.cos(x[PSI]),
        x[R],
        (u[FXF] * c - fy_f * s + u[FXR] - drag) / P.mass + x[R] * x[VY],
        (u[FXF] * s + fy_f * c + fy_r) / P.mass - x[R] * x[VX],
        (fy_f * c * P.l_f - fy_r * P.l_r + u[FXF] * s * P.l_f) / P.yaw_inertia,
    ]
    np.testing.assert_allclose(m.rhs(x, u, ax=ax), expect, rtol=1e-13, atol=1e-12)
    # The accessors expose the same intermediate quantities.
    f = m.axle_forces(x, u, ax=ax)
    assert (f.alpha_front, f.alpha_rear) == pytest.approx((a_f, a_r), rel=1e-14)
    assert (f.fz_front, f.fz_rear) == pytest.approx((fz_f, fz_r), rel=1e-14)
    assert m.slip_angles(x, u[DELTA]) == pytest.approx((a_f, a_r), rel=1e-14)
    assert m.lateral_forces(x, u, ax=ax) == pytest.approx((fy_f, fy_r), rel=1e-14)
    assert m.longitudinal_acceleration(x, u, ax=ax) == pytest.approx(expect[3] - x[R] * x[VY], rel=1e-13)
    assert m.lateral_acceleration(x, u, ax=ax) == pytest.approx(expect[4] + x[R] * x[VX], rel=1e-13)


def test_lateral_forces_use_the_chosen_tyre_form():
    x, u, _, ax = _random_points(30, seed=2)
    t = P.tyre
    for tyre, fn in (("smooth", fiala_smooth), ("exact", fiala)):
        m = SingleTrack(P, tyre=tyre)
        a_f, a_r = m.slip_angles(x, u[:, DELTA])
        fz_f, fz_r = m.normal_loads(ax)
        fy_f, fy_r = m.lateral_forces(x, u, ax=ax)
        np.testing.assert_allclose(
            fy_f, fn(a_f, fz_f, u[:, FXF], t.c_alpha_front, t.mu, t.fx_derating), rtol=1e-14
        )
        np.testing.assert_allclose(
            fy_r, fn(a_r, fz_r, u[:, FXR], t.c_alpha_rear, t.mu, t.fx_derating), rtol=1e-14
        )


def test_normal_loads_and_load_transfer_switch():
    m = SingleTrack(P)
    fz_f, fz_r = m.normal_loads()
    assert (fz_f, fz_r) == pytest.approx((8720.0, 6976.0), rel=2e-3)
    assert fz_f + fz_r == pytest.approx(P.mass * GRAVITY, rel=1e-14)
    b_f, b_r = m.normal_loads(-6.0)
    shift = P.mass * 6.0 * P.cg_height / P.L
    assert (b_f - fz_f, fz_r - b_r) == pytest.approx((shift, shift), rel=1e-12)
    assert SingleTrack(P, load_transfer=False).normal_loads(-6.0) == (fz_f, fz_r)
    x = np.array([0.0, 0.0, 0.0, 20.0, 0.3, 0.3])
    u = np.array([0.1, -2000.0, 0.0])
    assert not np.allclose(m.rhs(x, u, ax=-6.0), m.rhs(x, u))
    np.testing.assert_array_equal(SingleTrack(P, load_transfer=False).rhs(x, u, ax=-6.0), m.rhs(x, u))


def test_straight_line_coast_down_follows_the_drag_law():
    m = SingleTrack(P, tyre="exact")
    v0 = 30.0
    x0 = np.array([0.0, 0.0, 0.0, v0, 0.0, 0.0])
    u0 = np.zeros(3)
    xd = m.rhs(x0, u0)
    a = 0.5 * P.air_density * P.drag_area / P.mass
    b = P.rolling_resistance * GRAVITY
    assert xd[VX] == pytest.approx(-(a * v0**2 + b), rel=1e-14)
    np.testing.assert_array_equal(xd[[Y, PSI, VY, R]], 0.0)
    # v_dot = -(a v^2 + b) has v(t) = sqrt(b/a) tan(atan(v0 sqrt(a/b)) - sqrt(a b) t).
    t = 5.0
    x1 = m.step(x0, u0, None, t, substeps=100)
    v_exact = math.sqrt(b / a) * math.tan(math.atan(v0 * math.sqrt(a / b)) - math.sqrt(a * b) * t)
    assert x1[VX] == pytest.approx(v_exact, rel=1e-9)
    assert v_exact < v0 - 1.5
    # ... and the distance travelled is its integral, ln(cos(theta0 - sqrt(a b) t) / cos(theta0)) / a.
    theta0 = math.atan(v0 * math.sqrt(a / b))
    assert x1[X] == pytest.approx(
        math.log(math.cos(theta0 - math.sqrt(a * b) * t) / math.cos(theta0)) / a, rel=1e-9
    )
    assert x1[Y] == 0.0 and x1[VY] == 0.0 and x1[R] == 0.0


def test_rk4_has_fourth_order_convergence():
    m = SingleTrack(P, tyre="smooth")
    x0 = np.array([0.0, 0.0, 0.0, 20.0, 0.0, 0.1])
    u = np.array([0.05, 0.0, 500.0])
    ref = m.step(x0, u, None, 1.0, substeps=1000)
    errs = np.array([np.max(np.abs(m.step(x0, u, None, 1.0, substeps=n) - ref)) for n in (10, 20, 40)])
    order = np.log2(errs[:-1] / errs[1:])
    assert np.all((order > 3.6) & (order < 4.5)), order
    # The generic integrator gives the same numbers as the model's own step.
    f = lambda xx, uu: m.rhs(xx, uu)
    np.testing.assert_allclose(rk4_step(f, x0, u, 1.0, 10), m.step(x0, u, None, 1.0, 10), rtol=1e-15)


# --- validation ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "call, match",
    [
        (lambda m: m.rhs(np.zeros(5), np.zeros(3)), r"x has shape \(5,\)"),
        (lambda m: m.rhs(np.zeros(6), np.zeros(2)), r"u has shape"),
        (lambda m: m.rhs(np.zeros(6), np.zeros(3), np.zeros(4)), r"d has shape"),
        (lambda m: m.rhs([0, 0, 0, float("nan"), 0, 0], np.zeros(3)), r"x contains NaN"),
        (lambda m: m.rhs(np.ones(6), [0.1, np.inf, 0]), r"u contains NaN or inf"),
        (lambda m: m.rhs(np.ones(6), np.zeros(3), ax=float("nan")), r"ax contains NaN"),
        (lambda m: m.rhs(np.ones((4, 6)), np.zeros((3, 3))), r"do not broadcast"),
        (lambda m: m.rhs(ca.SX.sym("x", 5), np.zeros(3)), r"x has shape \(5, 1\)"),
        (lambda m: m.rhs(np.ones(6), ca.SX.sym("u", 3), ax=np.ones(2)), r"ax has shape"),
        (lambda m: m.rhs(np.ones(6), ["a", 0, 0]), r"u = .* expected real numbers"),
        (lambda m: m.step(np.ones(6), np.zeros(3), None, 0.0), r"dt = 0.0"),
        (lambda m: m.step(np.ones(6), np.zeros(3), None, 0.05, 0), r"substeps = 0"),
        (lambda m: m.casadi_function("XX"), r"kind = 'XX'"),
        (lambda m: m.slip_angles(np.ones(6), float("nan")), r"delta contains NaN"),
        (lambda m: m.normal_loads(float("inf")), r"ax contains NaN or inf"),
        (lambda m: m.normal_loads(-25.0), r"ax = -25.0 is invalid: allowed range \(-21.4, 26.75\)"),
        (lambda m: m.rhs(np.ones(6), np.zeros(3), ax=[0.0, 30.0]), r"ax = .* is invalid"),
    ],
)
def test_bad_inputs_raise_value_errors_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call(SingleTrack(P))


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="tyre = 'magic'"):
        SingleTrack(P, tyre="magic")
    with pytest.raises(ValueError, match="params"):
        SingleTrack({"mass": 1600})
    with pytest.raises(ValueError, match="load_transfer"):
        SingleTrack(P, load_transfer="yes")
    with pytest.raises(ValueError, match="substeps"):
        rk4_step(lambda x, u: x, np.ones(2), None, 0.1, 1.5)
