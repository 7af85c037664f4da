"""The likelihood library: autograd terms of any factorised likelihood, the logistic and contaminated-Gaussian
families, a user's own ``log_prob`` class through Laplace, fit, persistence and the CasADi export."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import scipy.optimize
import scipy.stats
import torch
from gpytorch.constraints import GreaterThan, Interval

from lmpcc.models import (
    ContaminatedGaussianLikelihood,
    FactorizedLikelihood,
    GaussianLikelihood,
    LaplaceGP,
    LaplaceOptions,
    LogisticLikelihood,
    NoVarianceError,
    StudentTLikelihood,
    fit,
    load,
    save,
)
from lmpcc.models import likelihoods as L
from lmpcc.models.persistence import ModelMismatchError
from test_laplace import assert_lml_gradient_matches_fd

torch.set_default_dtype(torch.float64)


class HyperbolicSecant(FactorizedLikelihood):
    """The README's custom likelihood: p(y | f) = sech(pi r / 2s) / 2s, Var[y | f] = s^2."""

    def __init__(self, scale: float = 0.3, scale_prior=None):
        super().__init__()
        self.register_hyperparameter("scale", scale, GreaterThan(1e-4), prior=scale_prior)

    def log_prob(self, y, f):
        u = 0.5 * math.pi * (y - f) / self.scale
        return -torch.logsumexp(torch.stack([u, -u]), 0) - torch.log(self.scale)


class AutogradContaminated(ContaminatedGaussianLikelihood):
    """The contaminated Gaussian through the autograd path (its hand-written terms switched off)."""

    laplace_terms = FactorizedLikelihood.laplace_terms
    em_weights = FactorizedLikelihood.em_weights


def _residuals(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    y = torch.randn(n, generator=g)
    f = y + torch.randn(n, generator=g) * torch.logspace(-2, 0.7, n)  # small to large residuals, both signs
    return y, f


# ---- numpy references, independent of the torch code ----------------------------------------------
def _np_logistic(v):
    return lambda y, f: scipy.stats.logistic.logpdf(y, loc=f, scale=math.sqrt(3.0 * v) / math.pi)


def _np_contaminated(v, eps, kappa):
    def lp(y, f):
        a = np.log1p(-eps) + scipy.stats.norm.logpdf(y, loc=f, scale=math.sqrt(v))
        b = np.log(eps) + scipy.stats.norm.logpdf(y, loc=f, scale=math.sqrt(kappa * v))
        return np.logaddexp(a, b)
    return lp


def _np_sech(s):
    return lambda y, f: scipy.stats.hypsecant.logpdf(y, loc=f, scale=2.0 * s / math.pi)


def _d1(lp, y, f, h):
    """5-point central difference of each point's lp in its own f (the likelihood factorises)."""
    return (-lp(y, f + 2 * h) + 8 * lp(y, f + h) - 8 * lp(y, f - h) + lp(y, f - 2 * h)) / (12 * h)


def _d2(lp, y, f, h):
    """Second derivative: the 5-point stencil at h and h/2, Richardson-extrapolated (error O(h^6))."""
    def stencil(k):
        return (-lp(y, f + 2 * k) + 16 * lp(y, f + k) - 30 * lp(y, f) + 16 * lp(y, f - k) - lp(y, f - 2 * k)) / (12 * k * k)
    return (64.0 * stencil(0.5 * h) - stencil(h)) / 63.0


FAMILIES = {
    "logistic": (lambda: LogisticLikelihood(noise=0.09), lambda: _np_logistic(0.09), 0.3),
    "contaminated": (lambda: ContaminatedGaussianLikelihood(noise=0.01, outlier_weight=0.1, outlier_ratio=60.0),
                     lambda: _np_contaminated(0.01, 0.1, 60.0), 0.1),
    "user": (lambda: HyperbolicSecant(scale=0.2), lambda: _np_sech(0.2), 0.2),
}


# ---- terms ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("lik", [GaussianLikelihood(noise=0.05), StudentTLikelihood(deg_free=2.7, noise=0.2),
                                 StudentTLikelihood(deg_free=30.0, noise=0.01)], ids=["gauss", "t", "t-light"])
def test_autograd_terms_equal_the_hand_written_gaussian_and_student_t(lik):
    y, f = _residuals()
    hand = lik.laplace_terms(y, f)
    auto = L.autograd_laplace_terms(lik.log_density, y, f)
    for k, (a, b) in enumerate(zip(hand, auto)):
        assert float((a - b).detach().abs().max()) <= 1e-10 * max(1.0, float(a.detach().abs().max())), f"order {k}"
    # broadcast shapes (the quadrature over f evaluates (n, points))
    fq = f[:, None] + torch.linspace(-1, 1, 5)
    for a, b in zip(lik.laplace_terms(y[:, None], fq), L.autograd_laplace_terms(lik.log_density, y[:, None], fq)):
        assert a.shape == b.shape == fq.shape
        torch.testing.assert_close(a.detach(), b.detach(), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("family", ["logistic", "contaminated", "user"])
def test_new_family_terms_match_numpy_density_and_finite_differences(family):
    make, ref, sd = FAMILIES[family]
    lik, lp_np = make(), ref()
    y, f = _residuals()
    lp, dlp, d2lp, d3lp = (t.detach().numpy() for t in lik.laplace_terms(y, f))
    yn, fn = y.numpy(), f.numpy()
    np.testing.assert_allclose(lp, lp_np(yn, fn), rtol=1e-12, atol=1e-12)
    h = 1e-3 * sd
    np.testing.assert_allclose(dlp, _d1(lp_np, yn, fn, h), rtol=1e-7, atol=1e-7 / sd)
    np.testing.assert_allclose(d2lp, _d1(lambda a, b: lik.laplace_terms(torch.as_tensor(a), torch.as_tensor(b))[1]
                                         .detach().numpy(), yn, fn, h), rtol=1e-7, atol=1e-7 / sd**2)
    np.testing.assert_allclose(d3lp, _d1(lambda a, b: lik.laplace_terms(torch.as_tensor(a), torch.as_tensor(b))[2]
                                         .detach().numpy(), yn, fn, h), rtol=1e-7, atol=1e-7 / sd**3)
    # the hand-written terms equal the autograd path, also in their hyperparameter derivatives
    hand, auto = lik.laplace_terms(y, f), lik.autograd_terms(y, f)
    for k, (a, b) in enumerate(zip(hand, auto)):
        assert float((a - b).detach().abs().max()) <= 1e-10 * max(1.0, float(a.detach().abs().max())), f"order {k}"
        ga = torch.autograd.grad(a.sum(), list(lik.parameters()), allow_unused=True, retain_graph=True)
        gb = torch.autograd.grad(b.sum(), list(lik.parameters()), allow_unused=True, retain_graph=True)
        for u, v in zip(ga, gb):
            if u is None:
                assert v is None or float(v.abs().max()) == 0.0
                continue
            assert float((u - v).abs().max()) <= 1e-9 * max(1.0, float(u.abs().max())), f"order {k} hyper"


@pytest.mark.parametrize("family", ["logistic", "contaminated", "user"])
def test_terms_stay_finite_for_far_outliers_on_both_paths(family):
    lik = FAMILIES[family][0]()
    y = torch.zeros(4)
    f = torch.tensor([0.0, 1e2, -1e3, 1e5])
    for terms in (lik.laplace_terms(y, f), lik.autograd_terms(y, f)):
        for k, t in enumerate(terms):
            assert bool(torch.isfinite(t).all()), f"order {k}: {t}"
            if k < 3:
                grads = torch.autograd.grad(t.sum(), list(lik.parameters()), retain_graph=True, allow_unused=True)
                assert all(g is None or bool(torch.isfinite(g).all()) for g in grads), f"order {k} hyper"
    assert bool(torch.isfinite(lik.em_weights(y, f)).all()) and bool((lik.em_weights(y, f) > 0).all())


def test_curvature_signs_and_em_weights():
    r = torch.linspace(-12, 12, 401)
    y = torch.zeros_like(r)
    logi = LogisticLikelihood(noise=0.3)
    W = -logi.laplace_terms(y, -r)[2].detach()
    assert bool((W > 0).all())  # log-concave
    assert float(W[200]) == pytest.approx(math.pi**2 / (6 * 0.3), rel=1e-13)  # 2 tau^2 at r = 0
    cont = ContaminatedGaussianLikelihood(noise=0.01, outlier_weight=0.05, outlier_ratio=100.0)
    lp, dlp, d2lp, _ = (t.detach() for t in cont.laplace_terms(y, -r * 0.1))
    W = -d2lp
    w = cont.em_weights(y, -r * 0.1)
    assert bool((W < 0).any()) and bool((w > 0).all())
    assert bool((w >= W - 1e-12).all())  # the EM weight majorises the curvature
    nz = r != 0
    torch.testing.assert_close(w[nz], dlp[nz] / (0.1 * r[nz]), rtol=1e-12, atol=0)
    # the generic surrogate: W floored for any class, dlp / r for a declared symmetric location family
    sech = HyperbolicSecant(0.2)
    assert bool((sech.em_weights(y, -r) > 0).all())
    sym = AutogradContaminated(noise=0.01, outlier_weight=0.05, outlier_ratio=100.0)
    torch.testing.assert_close(sym.em_weights(y, -r * 0.1), w, rtol=1e-12, atol=1e-12)


def test_observation_and_gaussian_equivalent_variances():
    assert float(LogisticLikelihood(noise=0.3).observation_variance().detach()) == pytest.approx(0.3, rel=1e-15)
    c = ContaminatedGaussianLikelihood(noise=0.02, outlier_weight=0.1, outlier_ratio=50.0)
    assert float(c.observation_variance().detach()) == pytest.approx((0.9 + 0.1 * 50) * 0.02, rel=1e-14)
    assert float(c.gaussian_equivalent_variance().detach()) == pytest.approx(float(c.observation_variance().detach()),
                                                                      rel=1e-15)
    # the numerical default (quadrature of exp(log_prob)) agrees with the closed forms
    for lik in (LogisticLikelihood(noise=0.3), c, AutogradContaminated(noise=0.02, outlier_weight=0.1,
                                                                          outlier_ratio=50.0)):
        mean, var = lik.numerical_moments()
        assert abs(mean) < 1e-12 and var == pytest.approx(float(lik.observation_variance().detach()), rel=1e-10)
    sech = HyperbolicSecant(0.7)
    assert float(sech.observation_variance()) == pytest.approx(0.49, rel=1e-10)
    sech.scale = 0.5  # a new value: the cached moments are recomputed
    assert float(sech.observation_variance()) == pytest.approx(0.25, rel=1e-10)
    assert float(sech.gaussian_equivalent_variance()) == pytest.approx(0.25, rel=1e-10)

    class Cauchy(FactorizedLikelihood):
        def __init__(self):
            super().__init__()
            self.register_hyperparameter("scale", 1.0, GreaterThan(1e-4))

        def log_prob(self, y, f):
            return -torch.log1p(((y - f) / self.scale) ** 2) - torch.log(math.pi * self.scale)

    with pytest.raises(NoVarianceError, match="Cauchy.*override observation_variance"):
        Cauchy().observation_variance()
    assert math.isinf(float(Cauchy().observation_variance(allow_inf=True)))
    assert float(Cauchy().gaussian_equivalent_variance()) == pytest.approx(0.5, rel=1e-10)  # 1 / W(0)

    class Unnormalised(FactorizedLikelihood):
        def log_prob(self, y, f):
            return -0.5 * (y - f) ** 2

    with pytest.raises(ValueError, match="not a normalised density"):
        Unnormalised().observation_variance()

    class Poisson(FactorizedLikelihood):  # not a location family on the real line: log-rate f, counts y
        def log_prob(self, y, f):
            return y * f - torch.exp(f) - torch.lgamma(y + 1.0)

    counts = torch.tensor([0.0, 1.0, 3.0, 2.0, 0.0, 5.0])
    with pytest.raises(ValueError, match="override observation_variance"):
        Poisson().observation_variance()
    assert float(Poisson().gaussian_equivalent_variance()) == pytest.approx(1.0)  # 1 / W at f = 0
    model = LaplaceGP(torch.linspace(0, 1, 6)[:, None], counts, likelihood=Poisson())
    with torch.no_grad():
        assert math.isfinite(float(model.log_marginal_likelihood())) and model.diagnostics.converged


def test_parameters_constraints_priors_and_errors():
    c = ContaminatedGaussianLikelihood(
        noise=0.02, outlier_weight=0.1, outlier_ratio=50.0,
        noise_prior=gpytorch.priors.GammaPrior(2.0, 20.0),
        outlier_weight_prior=gpytorch.priors.NormalPrior(0.05, 0.1),
        outlier_ratio_prior=gpytorch.priors.LogNormalPrior(4.0, 1.0),
    )
    assert [n for n, _ in c.named_parameters()] == ["raw_noise", "raw_outlier_weight", "raw_outlier_ratio"]
    assert all(p.dtype == torch.float64 for p in c.parameters())
    assert isinstance(c.raw_noise_constraint, GreaterThan) and float(c.raw_noise_constraint.lower_bound) == 1e-6
    assert type(c.raw_outlier_weight_constraint) is Interval
    assert (float(c.raw_outlier_weight_constraint.lower_bound), float(c.raw_outlier_weight_constraint.upper_bound)) \
        == pytest.approx((1e-4, 0.5))
    assert float(c.raw_outlier_ratio_constraint.lower_bound) == pytest.approx(1.001)
    assert sorted(n for n, *_ in c.named_priors()) == ["noise_prior", "outlier_ratio_prior", "outlier_weight_prior"]
    for name, _, prior, closure, _ in c.named_priors():
        assert torch.isfinite(prior.log_prob(closure(c))).all(), name
    # property setters, validated against the constraints
    c.outlier_weight = 0.2
    assert float(c.outlier_weight.detach()) == pytest.approx(0.2, rel=1e-12)
    c.initialize(noise=0.03)
    assert float(c.noise.detach()) == pytest.approx(0.03, rel=1e-12)
    with pytest.raises(ValueError, match=r"outlier_weight = 0.7 is invalid: allowed \(0.0001, 0.5\)"):
        c.outlier_weight = 0.7
    with pytest.raises(ValueError, match=r"outlier_ratio = 0.5 is invalid"):
        ContaminatedGaussianLikelihood(outlier_ratio=0.5)
    with pytest.raises(ValueError, match=r"LogisticLikelihood.noise = -1"):
        LogisticLikelihood(noise=-1.0)
    fixed = ContaminatedGaussianLikelihood(learn_weight=False)
    assert fixed.raw_outlier_weight.requires_grad is False and fixed.raw_noise.requires_grad
    assert fixed.constructor_settings() == {"learn_weight": False, "learn_ratio": True}
    lg = LogisticLikelihood(noise_prior=gpytorch.priors.GammaPrior(2.0, 20.0))
    assert [n for n, *_ in lg.named_priors()] == ["noise_prior"] and [n for n, _ in lg.named_parameters()] == ["raw_noise"]
    # GPML likSech2 is parametrised by the standard deviation: noise = sn^2
    lg = LogisticLikelihood.from_gpml([math.log(0.3)])
    assert float(lg.noise.detach()) == pytest.approx(0.09, rel=1e-14)
    np.testing.assert_allclose(lg.to_gpml(), [math.log(0.3)], rtol=1e-14)
    assert [n for n, *_ in HyperbolicSecant(scale_prior=gpytorch.priors.GammaPrior(2.0, 5.0)).named_priors()] == \
        ["scale_prior"]
    with pytest.raises(ValueError, match="one log density per point"):
        class Summed(FactorizedLikelihood):
            def log_prob(self, y, f):
                return -0.5 * ((y - f) ** 2).sum()

        Summed().laplace_terms(torch.zeros(3), torch.zeros(3))


# ---- Laplace against brute force ------------------------------------------------------------------
def _small_problem(lik, lengthscale=1.5, offset=0.3, n=8):
    x = torch.linspace(-2.0, 2.0, n)[:, None]
    g = torch.Generator().manual_seed(3)
    y = torch.sin(0.7 * x[:, 0]) + 0.05 * torch.randn(n, generator=g)
    y[3] += 1.5  # an outlier
    y[5] += offset  # and a moderate one
    kern = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())
    kern.base_kernel.lengthscale = lengthscale
    kern.outputscale = 1.3
    return LaplaceGP(x, y, likelihood=lik, covar_module=kern, options=LaplaceOptions(warm_start=False)), x, y


def _brute_force(K, y, lp_np, sd, starts):
    """Mode of the log posterior by scipy (whitened, f = L z, K = L L^T, so no K^-1), then Newton-polished, and
    the Laplace nlZ = Psi(z) + 1/2 log|H| with H the Hessian in z from finite differences of lp only:
    H = I + L^T diag(-d2lp) L, and log|H| = log|I + K W|."""
    n = len(y)
    Lc = np.linalg.cholesky(K)

    def psi(z):
        return 0.5 * z @ z - lp_np(y, Lc @ z).sum()

    def grad(z):
        return z - Lc.T @ _d1(lp_np, y, Lc @ z, 2e-3 * sd)

    def hess(z):
        return np.eye(n) + Lc.T @ np.diag(-_d2(lp_np, y, Lc @ z, 5e-3 * sd)) @ Lc

    best = None
    for f0 in starts:
        out = scipy.optimize.minimize(psi, np.linalg.solve(Lc, f0), jac=grad, hess=hess, method="trust-exact",
                                      options={"gtol": 1e-10})
        z = out.x
        for _ in range(3):
            z = z - np.linalg.solve(hess(z), grad(z))
        if best is None or psi(z) < psi(best):
            best = z
    H = hess(best)
    assert np.all(np.linalg.eigvalsh(H) > 0)  # a maximum of the posterior
    return Lc @ best, psi(best) + 0.5 * np.linalg.slogdet(H)[1]


@pytest.mark.parametrize("family", ["logistic", "contaminated", "user", "contaminated-negative-w"])
def test_laplace_mode_and_evidence_equal_dense_brute_force(family):
    make, ref, sd = FAMILIES[family.replace("-negative-w", "")]
    local = family.endswith("negative-w")
    model, x, y = _small_problem(make(), **({"lengthscale": 1.0, "offset": 0.4} if local else {}))
    with torch.no_grad():
        lml = float(model.log_marginal_likelihood())
    res = model.laplace()
    diag = model.diagnostics
    assert diag.converged and diag.residual < 1e-8
    f_hat = res.f.detach().numpy()
    K = model.covar_module(x).to_dense().detach().numpy()
    yn = y.numpy()
    if local:
        # W < 0 at this mode (the Woodbury / signed branch of the evidence): it is a local mode of a multimodal
        # posterior, so scipy starts next to it; the global case below starts from scratch
        assert diag.n_negative_w > 0
        rng = np.random.default_rng(0)
        starts = [f_hat + 1e-3 * rng.standard_normal(len(yn)) for _ in range(3)]
    else:
        rng = np.random.default_rng(0)
        starts = [K @ np.linalg.solve(K + sd**2 * np.eye(len(yn)), yn), np.zeros(len(yn))]
        starts += [yn + 0.5 * rng.standard_normal(len(yn)) for _ in range(8)]
    f_ref, nlz = _brute_force(K, yn, ref(), sd, starts)
    np.testing.assert_allclose(f_hat, f_ref, rtol=0, atol=1e-8)
    assert -lml == pytest.approx(nlz, rel=0, abs=1e-8)


@pytest.mark.parametrize("family,gradient", [("logistic", "analytic"), ("contaminated", "analytic"),
                                             ("contaminated-autograd", "analytic"), ("user", "analytic"),
                                             ("user", "newton_step")])
def test_exact_lml_gradient_matches_finite_differences(family, gradient):
    if family == "contaminated-autograd":
        lik = AutogradContaminated(noise=0.01, outlier_weight=0.1, outlier_ratio=60.0)
    else:
        lik = FAMILIES[family][0]()
    g = torch.Generator().manual_seed(1)
    x = torch.rand(30, 1, generator=g) * 6 - 3
    y = torch.sin(x[:, 0]) + 0.1 * torch.randn(30, generator=g)
    y[::6] += 2.0 * torch.sign(torch.randn(5, generator=g))
    kern = gpytorch.kernels.ScaleKernel(gpytorch.kernels.MaternKernel(nu=2.5))
    model = LaplaceGP(x, y, likelihood=lik, covar_module=kern,
                      options=LaplaceOptions(warm_start=False, gradient=gradient))
    lml = model.log_marginal_likelihood()
    assert model.diagnostics.converged
    if family.startswith("contaminated"):
        assert model.diagnostics.n_negative_w > 0
    lml.backward()
    checked = assert_lml_gradient_matches_fd(model)
    lik_params = [n for n in checked if n.startswith("likelihood.")]
    assert len(lik_params) == len(list(lik.parameters())) and any("raw_outputscale" in n for n in checked)


# ---- a user's likelihood end to end ---------------------------------------------------------------
def _user_data(n=40):
    g = torch.Generator().manual_seed(5)
    x = torch.rand(n, 2, generator=g) * 4 - 2
    y = 50.0 * torch.sin(x[:, 0]) + 10.0 * x[:, 1] + 3.0 * torch.randn(n, generator=g)
    y[::9] += 150.0
    return x, y


def test_user_likelihood_fits_predicts_saves_reloads_and_exports(tmp_path):
    from lmpcc.export import closed_form

    x, y = _user_data()
    model = LaplaceGP(x, y, likelihood=HyperbolicSecant(0.3), transform="standardize")
    rec = fit(model, max_iter=15, progress=False)
    assert math.isfinite(rec.best_value) and model.diagnostics.converged
    assert float(model.likelihood.scale.detach()) != pytest.approx(0.3)  # it was trained
    model.eval()
    xq = torch.rand(12, 2, dtype=torch.float64) * 4 - 2
    p = model.predict(xq)
    s2 = float(model.likelihood.scale.detach()) ** 2
    torch.testing.assert_close(p.observed_variance - p.variance,
                               torch.full((12,), s2 * float(model.transform.output_scale) ** 2), rtol=1e-9, atol=0)
    path = save(model, tmp_path / "user.pt")
    back = load(path, expected=LaplaceGP)
    assert type(back.likelihood) is HyperbolicSecant
    q = back.predict(xq)
    for a, b in ((p.mean, q.mean), (p.variance, q.variance), (p.observed_variance, q.observed_variance)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert float(back.likelihood.scale.detach()) == float(model.likelihood.scale.detach())
    # the CasADi export gives the same numbers
    post = back.posterior()
    assert post.meta["likelihood"] == "HyperbolicSecant" and post.meta["scale"] == pytest.approx(s2**0.5)
    fn = closed_form(post)
    for k in range(5):
        mean, var = fn(xq[k].numpy())
        assert float(mean) == pytest.approx(float(q.mean[k]), rel=1e-10, abs=1e-10)
        assert float(var) == pytest.approx(float(q.observed_variance[k]), rel=1e-10)


@pytest.mark.parametrize("family", ["logistic", "contaminated"])
def test_families_round_trip_with_constraints_and_settings(family, tmp_path):
    x, y = _user_data(30)
    if family == "logistic":
        lik = LogisticLikelihood(noise=0.05, min_noise=1e-3)
    else:
        lik = ContaminatedGaussianLikelihood(noise=0.02, outlier_weight=0.1, learn_weight=False,
                                             outlier_weight_bounds=(1e-3, 0.3), ratio_margin=0.5)
    model = LaplaceGP(x, y, likelihood=lik, transform="standardize")
    fit(model, max_iter=6, progress=False)
    model.eval()
    xq = torch.rand(7, 2, dtype=torch.float64) * 4 - 2
    p = model.predict(xq)
    back = load(save(model, tmp_path / "m.pt"))
    q = back.predict(xq)
    torch.testing.assert_close(p.mean, q.mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(p.observed_variance, q.observed_variance, rtol=1e-12, atol=1e-12)
    for (n, c), (n2, c2) in zip(_constraints(model.likelihood), _constraints(back.likelihood)):
        assert n == n2 and type(c) is type(c2)
        assert float(c.lower_bound) == pytest.approx(float(c2.lower_bound), rel=1e-12)
        assert float(c.upper_bound) == float(c2.upper_bound)
    if family == "contaminated":
        assert back.likelihood.raw_outlier_weight.requires_grad is False
        assert back.likelihood.constructor_settings()["learn_weight"] is False
        assert float(back.likelihood.outlier_weight.detach()) == pytest.approx(0.1, rel=1e-12)  # fixed: not trained
        assert float(back.likelihood.raw_outlier_ratio_constraint.lower_bound) == pytest.approx(1.5)


def _constraints(lik):
    return [(n, c) for n, c in lik.named_modules() if n.endswith("_constraint")]


def test_unregistered_likelihood_gives_a_clear_load_error(tmp_path, monkeypatch):
    x, y = _user_data(20)
    model = LaplaceGP(x, y, likelihood=HyperbolicSecant(0.3), transform="standardize")
    path = save(model, tmp_path / "m.pt")
    key = L.likelihood_key(HyperbolicSecant)
    assert key.endswith("test_likelihood_families.HyperbolicSecant")
    monkeypatch.delitem(L._LIKELIHOODS, key)
    with pytest.raises(ModelMismatchError, match=r"HyperbolicSecant.*not registered.*register_likelihood"):
        load(path)
    monkeypatch.setitem(L._LIKELIHOODS, key, HyperbolicSecant)
    assert type(load(path).likelihood) is HyperbolicSecant

    class Local(FactorizedLikelihood):  # a class of another base needs register_likelihood
        def log_prob(self, y, f):
            return -0.5 * (y - f) ** 2 - 0.5 * math.log(2 * math.pi)

    plain = GaussianLikelihood
    with pytest.raises(TypeError, match="not a gpytorch Likelihood"):
        L.register_likelihood(int)
    assert L.registered_likelihood(L.likelihood_key(Local)) is Local and L.registered_name(plain) is None

    class BadSettings(HyperbolicSecant):
        def constructor_settings(self):
            return {"fn": print}

    with pytest.raises(ValueError, match="plain data"):
        save(LaplaceGP(x, y, likelihood=BadSettings()), tmp_path / "bad.pt")
    assert not (tmp_path / "bad.pt").exists()


def test_gpytorch_expected_log_prob_of_a_factorized_likelihood():
    lik = HyperbolicSecant(0.4)
    mean, var = torch.tensor([0.0, 1.0]), torch.tensor([0.2, 0.05])
    dist = gpytorch.distributions.MultivariateNormal(mean, torch.diag(var))
    y = torch.tensor([0.3, -0.5])
    got = lik.expected_log_prob(y, dist)
    import scipy.integrate

    for i in range(2):
        m, sd = mean[i].item(), math.sqrt(var[i].item())
        ref, _ = scipy.integrate.quad(lambda f: _np_sech(0.4)(y[i].item(), f) * scipy.stats.norm.pdf(f, m, sd),
                                      m - 12 * sd, m + 12 * sd, limit=200)
        assert float(got[i].detach()) == pytest.approx(ref, rel=1e-3)  # 20-point Gauss-Hermite
    assert lik(torch.zeros(2)).log_prob(y).shape == (2,)
