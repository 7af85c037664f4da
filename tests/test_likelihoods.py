"""Student-t and Gaussian likelihoods: densities, derivatives in f and in the hyperparameters, converters."""

import math

import gpytorch
import numpy as np
import pytest
import scipy.integrate
import scipy.stats
import torch

from lmpcc.models import GaussianLikelihood, NoVarianceError, StudentTLikelihood
from lmpcc.models import likelihoods as L

torch.set_default_dtype(torch.float64)


def _data(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    y = torch.randn(n, generator=g)
    f = y + 2.0 * torch.randn(n, generator=g)  # residuals on both sides of sqrt(nu) sigma
    return y, f


def test_student_t_log_density_matches_scipy():
    lik = StudentTLikelihood(deg_free=3.7, noise=0.3)
    y, f = _data()
    lp = lik.log_density(y, f).detach().numpy()
    ref = scipy.stats.t.logpdf(y.numpy(), df=3.7, loc=f.numpy(), scale=math.sqrt(0.3))
    np.testing.assert_allclose(lp, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("lik", [StudentTLikelihood(deg_free=2.5, noise=0.2), GaussianLikelihood(noise=0.05)])
def test_derivatives_in_f_match_autograd(lik):
    y, f = _data()
    f = f.clone().requires_grad_(True)
    lp, dlp, d2lp, d3lp = L.laplace_terms(lik, y, f)
    (g1,) = torch.autograd.grad(lp.sum(), f, create_graph=True)
    (g2,) = torch.autograd.grad(g1.sum(), f, create_graph=True)
    (g3,) = torch.autograd.grad(g2.sum(), f, allow_unused=True)
    if g3 is None:  # Gaussian: the curvature does not depend on f
        g3 = torch.zeros_like(f)
    torch.testing.assert_close(dlp, g1, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(d2lp, g2, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(d3lp, g3, rtol=1e-10, atol=1e-12)


def test_hyperparameter_derivatives_match_reference_formulas():
    """Autograd in (nu, log sigma) equals the closed forms of reference §1 (which the analytic gradient uses)."""
    nu0, s0 = 4.3, 0.7
    y, f = _data()
    nu = torch.tensor(nu0, requires_grad=True)
    log_s = torch.tensor(math.log(s0), requires_grad=True)
    lp, dlp, d2lp, _ = L._student_t_terms(nu, torch.exp(2 * log_s), y, f)
    r = (y - f).numpy()
    s2 = s0**2
    a = r**2 + nu0 * s2
    from scipy.special import digamma

    ref = {
        "lp_logs": (nu0 + 1) * r**2 / a - 1,
        "dlp_logs": -2 * (nu0 + 1) * nu0 * s2 * r / a**2,
        "d2lp_logs": 2 * (nu0 + 1) * nu0 * s2 * (nu0 * s2 - 3 * r**2) / a**3,
        "lp_nu": 0.5 * (digamma((nu0 + 1) / 2) - digamma(nu0 / 2))
        - 1 / (2 * nu0)
        - 0.5 * np.log1p(r**2 / (nu0 * s2))
        + (nu0 + 1) * r**2 / (2 * nu0 * a),
        "dlp_nu": r * (r**2 - s2) / a**2,
        "d2lp_nu": (r**4 - 3 * (nu0 + 1) * s2 * r**2 + nu0 * s2**2) / a**3,
    }
    for name, t in (("lp", lp), ("dlp", dlp), ("d2lp", d2lp)):
        gn, gs = [], []
        for i in range(t.numel()):
            a_nu, a_s = torch.autograd.grad(t[i], (nu, log_s), retain_graph=True)
            gn.append(float(a_nu))
            gs.append(float(a_s))
        np.testing.assert_allclose(gs, ref[f"{name}_logs"], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(gn, ref[f"{name}_nu"], rtol=1e-10, atol=1e-12)


def test_curvature_range_and_em_weights():
    nu, s2 = 3.0, 0.5
    lik = StudentTLikelihood(deg_free=nu, noise=s2)
    r = torch.tensor([0.0, math.sqrt(3 * nu * s2), 10.0])
    y = torch.zeros(3)
    _, dlp, d2lp, _ = lik.laplace_terms(y, -r)
    W = -d2lp.detach()
    dlp = dlp.detach()
    assert float(W[0]) == pytest.approx((nu + 1) / (nu * s2), rel=1e-14)
    assert float(W[1]) == pytest.approx(-(nu + 1) / (8 * nu * s2), rel=1e-12)
    assert float(W[2]) < 0
    w = lik.em_weights(y, -r).detach()
    torch.testing.assert_close(w, W + 2 * dlp**2 / (nu + 1), rtol=1e-13, atol=1e-14)
    assert bool((w > 0).all())


def test_gpml_converters_are_exact_inverses():
    hyp = [math.log(3.5 - 1.0), math.log(0.2)]
    lik = StudentTLikelihood.from_gpml(hyp)
    assert float(lik.deg_free.detach()) == pytest.approx(3.5, rel=1e-14)
    assert float(lik.noise.detach()) == pytest.approx(0.04, rel=1e-14)
    np.testing.assert_allclose(lik.to_gpml(), hyp, rtol=1e-13, atol=1e-14)
    lik2 = StudentTLikelihood(deg_free=7.0, noise=2.0)
    np.testing.assert_allclose(lik2.to_gpml(), [math.log(6.0), 0.5 * math.log(2.0)], rtol=1e-14)
    # GPML allows 1 < nu <= 2; the project default bound rejects it, min_deg_free=1 accepts it
    with pytest.raises(ValueError, match="deg_free"):
        StudentTLikelihood.from_gpml([math.log(0.5), 0.0])
    lik3 = StudentTLikelihood.from_gpml([math.log(0.5), 0.0], min_deg_free=1.0)
    assert float(lik3.deg_free.detach()) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="likT"):
        lik3.set_gpml([1.0])


def test_constraints_and_variance_rules():
    with pytest.raises(ValueError, match="deg_free = 2.0"):
        StudentTLikelihood(deg_free=2.0)
    with pytest.raises(ValueError, match="deg_free = 2.0005"):
        StudentTLikelihood(deg_free=2.0005)  # inside the default margin 1e-3
    with pytest.raises(ValueError, match="noise"):
        StudentTLikelihood(noise=-1.0)
    with pytest.raises(ValueError, match="min_deg_free"):
        StudentTLikelihood(min_deg_free=0.5)
    lik = StudentTLikelihood(deg_free=5.0, noise=0.3)
    assert float(lik.observation_variance().detach()) == pytest.approx(0.3 * 5 / 3)
    # the raw parameter cannot leave nu > 2 whatever the optimiser does
    with torch.no_grad():
        lik.raw_deg_free.fill_(-50.0)
    assert float(lik.deg_free.detach()) >= 2.001
    assert math.isfinite(float(lik.observation_variance().detach()))
    heavy = StudentTLikelihood(deg_free=1.5, noise=0.3, min_deg_free=1.0, deg_free_margin=0.0)
    with pytest.raises(NoVarianceError, match="nu > 2"):
        heavy.observation_variance()
    assert math.isinf(float(heavy.observation_variance(allow_inf=True)))
    assert float(heavy.gaussian_equivalent_variance().detach()) == pytest.approx(0.3)


def test_gaussian_terms_match_gpytorch_log_prob():
    lik = GaussianLikelihood(noise=0.07)
    y, f = _data()
    ref = gpytorch.likelihoods.GaussianLikelihood()
    ref.noise = torch.tensor(0.07)
    ref.double()
    expected = torch.distributions.Normal(f, math.sqrt(0.07)).log_prob(y)
    torch.testing.assert_close(lik.log_density(y, f), expected, rtol=1e-12, atol=1e-12)
    # the dispatch also serves a plain gpytorch likelihood
    torch.testing.assert_close(L.laplace_terms(ref, y, f)[0], expected, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="noise"):
        GaussianLikelihood(noise=0.0)


def test_plain_gpytorch_student_t_dispatch_matches():
    ref = gpytorch.likelihoods.StudentTLikelihood()
    ref.double()
    ours = StudentTLikelihood(deg_free=float(ref.deg_free.detach()), noise=float(ref.noise.detach()))
    y, f = _data()
    for a, b in zip(L.laplace_terms(ref, y, f), ours.laplace_terms(y, f)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    with pytest.raises(TypeError, match="not supported"):
        L.laplace_terms(gpytorch.likelihoods.BernoulliLikelihood(), y, f)


def test_log_predictive_density_quadrature():
    lik = StudentTLikelihood(deg_free=3.0, noise=0.1)
    y = torch.tensor([0.1, 3.0, -40.0])
    mu = torch.tensor([0.0, 0.5, 0.0])
    var = torch.tensor([0.2, 0.05, 0.3])
    got = lik.log_predictive_density(y, mu, var).detach().numpy()
    for i in range(3):
        def integrand(f, yi=float(y[i]), mi=float(mu[i]), vi=float(var[i])):
            return scipy.stats.t.pdf(yi, df=3.0, loc=f, scale=math.sqrt(0.1)) * scipy.stats.norm.pdf(f, mi, math.sqrt(vi))
        ref, _ = scipy.integrate.quad(integrand, -10, 10, points=[float(mu[i])], limit=200)
        assert got[i] == pytest.approx(math.log(ref), rel=2e-3)
