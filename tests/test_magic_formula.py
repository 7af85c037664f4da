"""Magic Formula tyre: calibration to the Fiala axles, shape, combined slip, backends, validation."""

import casadi as ca
import numpy as np
import pytest

from lmpcc.vehicle import magic_formula as mf
from lmpcc.vehicle import tyres
from lmpcc.vehicle.backend import CASADI
from lmpcc.vehicle.params import VehicleParams

VEH = VehicleParams()
FRONT, REAR = mf.sedan_tyres(VEH)
AXLES = [
    ("front", FRONT, VEH.static_load_front, VEH.tyre.c_alpha_front),
    ("rear", REAR, VEH.static_load_rear, VEH.tyre.c_alpha_rear),
]


@pytest.mark.parametrize("name,tyre,fz_axle,c_axle", AXLES)
def test_axle_cornering_stiffness_matches_fiala_at_static_load(name, tyre, fz_axle, c_axle):
    h = 1e-6
    slope = 2.0 * (mf.pure_lateral(h, fz_axle / 2, 1.0, tyre) - mf.pure_lateral(-h, fz_axle / 2, 1.0, tyre)) / (2 * h)
    assert slope == pytest.approx(c_axle, rel=1e-6)
    assert 2.0 * mf.cornering_stiffness(fz_axle / 2, tyre) == pytest.approx(c_axle, rel=1e-12)


@pytest.mark.parametrize("name,tyre,fz_axle,c_axle", AXLES)
def test_mf_and_fiala_agree_at_small_slip_per_axle(name, tyre, fz_axle, c_axle):
    # small slip: normalised Fiala slip |u| = C_alpha tan(alpha) / (3 mu F_z) <= 0.05
    a_max = np.arctan(0.05 * 3.0 * fz_axle / c_axle)
    alpha = np.linspace(-a_max, a_max, 40)
    f_mf = 2.0 * mf.pure_lateral(alpha, fz_axle / 2, 1.0, tyre)
    f_fiala = tyres.fiala(alpha, fz_axle, 0.0, c_axle, 1.0)
    np.testing.assert_array_less(np.abs(f_mf - f_fiala) / np.abs(f_fiala), 0.05)
    # ... and they are different models: past the linear range the curves part (the structural mismatch).
    a = 0.4 * np.arctan(3.0 * fz_axle / c_axle)
    f_fiala = tyres.fiala(a, fz_axle, 0.0, c_axle, 1.0)
    assert abs(2 * mf.pure_lateral(a, fz_axle / 2, 1.0, tyre) - f_fiala) / f_fiala > 0.03


@pytest.mark.parametrize("mu", [1.0, 0.8])
@pytest.mark.parametrize("name,tyre,fz_axle,c_axle", AXLES)
def test_peak_is_mu_fz_at_nominal_load_and_degressive(name, tyre, fz_axle, c_axle, mu):
    alpha = np.linspace(0.0, 0.6, 6001)
    fz = tyre.fz_nominal
    fy = mf.pure_lateral(alpha, fz, mu, tyre)
    assert fy.max() == pytest.approx(mu * fz, rel=1e-4)
    # the peak sits near the Fiala sliding angle (same C_alpha and peak), and the force drops past it
    a_peak = alpha[fy.argmax()]
    a_sl = np.arctan(3 * mu * fz_axle / c_axle)
    assert 0.6 * a_sl < a_peak < 1.2 * a_sl
    assert fy[-1] < 0.99 * fy.max()
    kappa = np.linspace(0.0, 1.0, 5001)
    fx = mf.pure_longitudinal(kappa, fz, mu, tyre)
    assert fx.max() == pytest.approx(mu * fz, rel=1e-4)
    assert 0.05 < kappa[fx.argmax()] < 0.25
    # load degression: friction coefficient and stiffness per unit load fall with the load
    loads = np.array([0.5, 1.0, 1.5, 2.0]) * fz
    mu_eff = mf.peak_lateral(loads, mu, tyre) / loads
    k_per_load = mf.cornering_stiffness(loads, tyre) / loads
    assert np.all(np.diff(mu_eff) < 0) and np.all(np.diff(k_per_load) < 0)
    assert np.all(np.diff(mf.cornering_stiffness(loads, tyre)) > 0)


def test_odd_symmetry_and_signs():
    a = np.array([0.02, 0.1, 0.3])
    k = np.array([0.01, 0.1, 0.5])
    fz = FRONT.fz_nominal
    assert np.all(mf.pure_lateral(a, fz, 1.0, FRONT) > 0)
    np.testing.assert_allclose(mf.pure_lateral(-a, fz, 1.0, FRONT), -mf.pure_lateral(a, fz, 1.0, FRONT))
    assert np.all(mf.pure_longitudinal(k, fz, 1.0, FRONT) > 0)
    np.testing.assert_allclose(mf.pure_longitudinal(-k, fz, 1.0, FRONT), -mf.pure_longitudinal(k, fz, 1.0, FRONT))


@pytest.mark.parametrize("tyre", [FRONT, REAR])
def test_combined_slip_reduces_to_pure_and_respects_friction_circle(tyre):
    fz = tyre.fz_nominal
    a = np.linspace(-0.5, 0.5, 51)
    fx, fy = mf.combined(0.0, a, fz, 1.0, tyre)
    np.testing.assert_allclose(fy, mf.pure_lateral(a, fz, 1.0, tyre), atol=1e-9)
    np.testing.assert_allclose(fx, 0.0, atol=1e-9)
    k = np.linspace(-1, 1, 51)
    fx, fy = mf.combined(k, 0.0, fz, 1.0, tyre)
    np.testing.assert_allclose(fx, mf.pure_longitudinal(k, fz, 1.0, tyre), atol=1e-9)
    # grid over slip and load: resultant within the friction circle of the larger peak
    K, A, F = np.meshgrid(np.linspace(-1, 1, 81), np.linspace(-0.6, 0.6, 81), fz * np.array([0.3, 1.0, 2.0]))
    fx, fy = mf.combined(K, A, F, 1.0, tyre)
    cap = np.maximum(mf.peak_lateral(F, 1.0, tyre), 1.0 * (tyre.p_dx1 + tyre.p_dx2 * (F - fz) / fz) * F)
    assert np.max(np.hypot(fx, fy) / cap) <= 1.005
    # braking at a slip angle costs lateral force, and the slip angle costs longitudinal force
    fx_c, fy_c = mf.combined(-0.1, 0.05, fz, 1.0, tyre)
    assert abs(fy_c) < 0.9 * abs(mf.pure_lateral(0.05, fz, 1.0, tyre))
    assert abs(fx_c) < 0.98 * abs(mf.pure_longitudinal(-0.1, fz, 1.0, tyre))


def test_casadi_matches_numpy_and_gradient_matches_finite_differences():
    k, a, fz, mu = ca.SX.sym("k"), ca.SX.sym("a"), ca.SX.sym("fz"), ca.SX.sym("mu")
    fx, fy = mf.combined(k, a, fz, mu, REAR)
    f = ca.Function("mf", [k, a, fz, mu], [fx, fy])
    jac = ca.Function("j", [k, a, fz, mu], [ca.jacobian(ca.vertcat(fx, fy), ca.vertcat(k, a, fz, mu))])
    rng = np.random.default_rng(0)
    for _ in range(20):
        z = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(1000, 8000), rng.uniform(0.5, 1.1)])
        got = np.array([float(v) for v in f(*z)])
        want = np.array(mf.combined(*z, REAR))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
        J = np.array(jac(*z))
        for i in range(4):
            h = 1e-6 * max(1.0, abs(z[i]))
            zp, zm = z.copy(), z.copy()
            zp[i] += h
            zm[i] -= h
            fd = (np.array(mf.combined(*zp, REAR)) - np.array(mf.combined(*zm, REAR))) / (2 * h)
            np.testing.assert_allclose(J[:, i], fd, rtol=1e-5, atol=1e-4)
    # the explicit namespace works too
    assert isinstance(mf.pure_lateral(a, fz, mu, REAR, CASADI), ca.SX)


def test_lifted_wheel_is_finite():
    fx, fy = mf.combined(0.1, 0.1, 0.0, 1.0, FRONT)
    assert np.isfinite(fx) and np.isfinite(fy)
    assert abs(fx) < 0.01 * FRONT.fz_nominal and abs(fy) < 0.01 * FRONT.fz_nominal


def test_validation_names_the_field():
    with pytest.raises(ValueError, match="MagicFormulaParams.c_y"):
        mf.MagicFormulaParams(c_y=2.5)
    with pytest.raises(ValueError, match="MagicFormulaParams.e_y"):
        mf.MagicFormulaParams(e_y=1.5)
    with pytest.raises(ValueError, match="p_dy2"):
        mf.MagicFormulaParams(p_dy2=-0.5)
    with pytest.raises(ValueError, match="c_alpha"):
        mf.MagicFormulaParams.from_cornering_stiffness(-1.0, 4000.0)
    with pytest.raises(ValueError, match="p_ky1"):
        mf.MagicFormulaParams.from_cornering_stiffness(6e4, 4000.0, p_ky1=3.0)
