"""Fiala tyre with the friction circle: capacity, symmetry, stiffness, smooth-vs-exact error, backends."""

import math

import casadi as ca
import numpy as np
import pytest

from lmpcc.vehicle import CASADI, NUMPY, VehicleParams, fiala, fiala_smooth, lateral_capacity, sliding_angle
from lmpcc.vehicle.tyres import normalised_slip

ETA = 0.99
FORMS = {"exact": fiala, "smooth": fiala_smooth}


def _grid(mu: float):
    """Slip angles up to 80 deg, loads 1-12 kN, longitudinal forces filling the friction circle.

    |eta F_x| reaches 0.999 mu F_z; the capacity floor (1e-3 mu F_z) only acts beyond mu F_z (1 - 5e-7).
    """
    alpha = np.linspace(-1.4, 1.4, 141)[:, None, None]
    fz = np.linspace(1e3, 12e3, 12)[None, :, None]
    frac = np.linspace(-0.999, 0.999, 21)[None, None, :]
    fx = frac * mu * fz / ETA
    return alpha, fz, fx


@pytest.mark.parametrize("form", sorted(FORMS))
@pytest.mark.parametrize("mu", [0.8, 1.0, 1.2])
def test_force_never_leaves_the_friction_circle(form, mu):
    alpha, fz, fx = _grid(mu)
    fy = FORMS[form](alpha, fz, fx, 120e3, mu, ETA)
    assert fy.shape == (141, 12, 21)
    # Fy^2 + (eta Fx)^2 <= (mu Fz)^2: the derated friction circle of vehicle-mpcc.md §2.
    assert np.all(fy**2 + (ETA * fx) ** 2 <= (mu * fz) ** 2 * (1 + 1e-12))
    # With no longitudinal force the lateral force alone is bounded by mu Fz and reaches it when sliding.
    fy0 = FORMS[form](alpha, fz, 0.0, 120e3, mu, ETA)
    assert np.all(np.abs(fy0) <= mu * fz * (1 + 1e-12))
    assert np.max(np.abs(fy0[-1])) == pytest.approx(mu * 12e3, rel=1e-6)


@pytest.mark.parametrize("form", sorted(FORMS))
def test_saturated_force_is_the_derated_capacity(form):
    fz, mu = 8000.0, 0.8
    for fx in (0.0, 2000.0, -5000.0, 0.99 * mu * fz):
        cap = math.sqrt((mu * fz) ** 2 - (ETA * fx) ** 2)
        assert lateral_capacity(fz, fx, mu, ETA) == pytest.approx(cap, rel=1e-14)
        assert FORMS[form](1.2, fz, fx, 120e3, mu, ETA) == pytest.approx(cap, rel=1e-6)
        assert FORMS[form](-1.2, fz, fx, 120e3, mu, ETA) == pytest.approx(-cap, rel=1e-6)


def test_capacity_stays_finite_outside_the_circle():
    # |eta Fx| > mu Fz cannot occur under the MPC bounds; the model must still return finite numbers.
    cap = lateral_capacity(5000.0, 6000.0, 1.0, ETA)
    assert 0.0 < cap <= 1e-3 * 5000.0 * (1 + 1e-12)
    assert np.isfinite(fiala(0.1, 5000.0, 6000.0, 120e3, 1.0))
    assert np.isfinite(fiala_smooth(0.1, 5000.0, 6000.0, 120e3, 1.0))


@pytest.mark.parametrize("form", sorted(FORMS))
def test_odd_symmetry(form):
    alpha, fz, fx = _grid(1.0)
    f = FORMS[form]
    np.testing.assert_allclose(
        f(-alpha, fz, fx, 150e3, 1.0), -f(alpha, fz, fx, 150e3, 1.0), rtol=0, atol=1e-9
    )
    assert f(0.0, 7000.0, 1500.0, 150e3, 1.0) == 0.0


@pytest.mark.parametrize("form", sorted(FORMS))
@pytest.mark.parametrize("fx", [0.0, 3000.0])
def test_linear_range_slope_is_the_cornering_stiffness(form, fx):
    c_alpha, fz = 120e3, 8720.0
    h = 1e-7
    slope = (FORMS[form](h, fz, fx, c_alpha, 1.0) - FORMS[form](-h, fz, fx, c_alpha, 1.0)) / (2 * h)
    # The smooth form has slope C_alpha (1 - eps) with eps = 1e-4.
    assert slope == pytest.approx(c_alpha, rel=2e-4)
    # Algorithmic differentiation through the CasADi expression gives the same slope at alpha = 0.
    a = ca.SX.sym("a")
    d = ca.Function("d", [a], [ca.jacobian(FORMS[form](a, fz, fx, c_alpha, 1.0), a)])
    assert float(d(0.0)) == pytest.approx(c_alpha, rel=2e-4)


def test_exact_form_matches_the_closed_form_polynomial_below_sliding():
    c_alpha, fz, mu = 120e3, 8720.0, 1.0
    fmax = mu * fz
    t = np.tan(np.linspace(-0.2, 0.2, 81))
    poly = c_alpha * t - c_alpha**2 / (3 * fmax) * np.abs(t) * t + c_alpha**3 / (27 * fmax**2) * t**3
    inside = np.abs(c_alpha * t / (3 * fmax)) < 1
    np.testing.assert_allclose(
        fiala(np.arctan(t), fz, 0.0, c_alpha, mu)[inside], poly[inside], rtol=1e-12, atol=1e-8
    )


def test_smooth_vs_exact_largest_error_is_3_6_percent_near_u_0_64():
    c_alpha, fz, mu = 120e3, 8720.0, 1.0
    fmax = mu * fz
    u = np.linspace(-3.0, 3.0, 60001)
    alpha = np.arctan(3 * fmax * u / c_alpha)
    np.testing.assert_allclose(normalised_slip(alpha, fz, 0.0, c_alpha, mu, 1.0), u, rtol=1e-12, atol=1e-12)
    err = np.abs(fiala_smooth(alpha, fz, 0.0, c_alpha, mu) - fiala(alpha, fz, 0.0, c_alpha, mu)) / fmax
    i = int(np.argmax(err))
    assert 0.034 <= err[i] <= 0.04
    assert abs(u[i]) == pytest.approx(0.64, abs=0.03)
    # Far beyond sliding both forms agree with the peak.
    assert err[0] < 1e-6 and err[-1] < 1e-6


def test_sliding_angles_of_the_sedan():
    p = VehicleParams()
    t = p.tyre
    a_f = sliding_angle(p.static_load_front, 0.0, t.c_alpha_front, 1.0)
    a_r = sliding_angle(p.static_load_rear, 0.0, t.c_alpha_rear, 1.0)
    assert math.degrees(a_f) == pytest.approx(12.3, abs=0.05)
    assert math.degrees(a_r) == pytest.approx(7.9, abs=0.05)
    # The exact force reaches the peak exactly at the sliding angle, not before.
    fz = p.static_load_front
    assert fiala(a_f, fz, 0.0, t.c_alpha_front, 1.0) == pytest.approx(fz, rel=1e-12)
    assert fiala(0.9 * a_f, fz, 0.0, t.c_alpha_front, 1.0) < fz * (1 - 5e-4)
    # Braking shrinks the capacity and with it the sliding angle.
    assert sliding_angle(fz, -4000.0, t.c_alpha_front, 1.0) < a_f


@pytest.mark.parametrize("form", sorted(FORMS))
@pytest.mark.parametrize("kind", ["SX", "MX"])
def test_casadi_and_numpy_evaluations_agree(form, kind):
    rng = np.random.default_rng(3)
    alpha = rng.uniform(-0.5, 0.5, 50)
    fz = rng.uniform(3e3, 10e3, 50)
    fx = rng.uniform(-0.9, 0.9, 50) * fz
    sym = getattr(ca, kind).sym
    a, z, x = sym("a"), sym("z"), sym("x")
    f = ca.Function("f", [a, z, x], [FORMS[form](a, z, x, 130e3, 0.9, ETA)])
    assert f.sparsity_out(0).shape == (1, 1)
    num = FORMS[form](alpha, fz, fx, 130e3, 0.9, ETA)
    sym_vals = np.array(f.map(50)(alpha[None], fz[None], fx[None])).ravel()
    np.testing.assert_allclose(sym_vals, num, rtol=1e-12, atol=1e-9)
    # DM arguments route through CasADi as well.
    dm = FORMS[form](ca.DM(alpha[3]), fz[3], fx[3], 130e3, 0.9, ETA)
    assert isinstance(dm, ca.DM) and float(dm) == pytest.approx(num[3], rel=1e-12)


def test_smooth_form_gradient_matches_finite_differences():
    a, z, x = ca.SX.sym("a"), ca.SX.sym("z"), ca.SX.sym("x")
    expr = fiala_smooth(a, z, x, 120e3, 1.0, ETA, 1e-4, ops=CASADI)
    jac = ca.Function("j", [a, z, x], [ca.jacobian(expr, ca.vertcat(a, z, x))])
    for p0 in ([0.03, 8000.0, -1000.0], [0.15, 6000.0, 2500.0], [-0.4, 9000.0, 0.0]):
        g = np.array(jac(*p0)).ravel()
        steps = (1e-6, 1e-2, 1e-2)
        fd = []
        for i, h in enumerate(steps):
            hi, lo = list(p0), list(p0)
            hi[i] += h
            lo[i] -= h
            fd.append(
                (fiala_smooth(*hi, 120e3, 1.0, ops=NUMPY) - fiala_smooth(*lo, 120e3, 1.0, ops=NUMPY))
                / (2 * h)
            )
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"alpha": float("nan")}, "alpha"),
        ({"fz": -10.0}, "fz"),
        ({"fz": np.array([1e3, 0.0])}, "fz"),
        ({"fx": np.inf}, "fx"),
        ({"c_alpha": 0.0}, "c_alpha"),
        ({"mu": -0.1}, "mu"),
        ({"eta": 1.5}, "eta"),
        ({"alpha": "steep"}, "alpha"),
    ],
)
@pytest.mark.parametrize("form", sorted(FORMS))
def test_bad_numeric_arguments_name_the_argument(form, kwargs, name):
    args = {"alpha": 0.1, "fz": 5000.0, "fx": 0.0, "c_alpha": 100e3, "mu": 1.0, "eta": ETA}
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        FORMS[form](**args)


def test_smooth_eps_is_validated():
    with pytest.raises(ValueError, match="eps"):
        fiala_smooth(0.1, 5000.0, 0.0, 100e3, 1.0, eps=0.0)
