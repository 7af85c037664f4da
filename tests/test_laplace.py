"""Laplace inference with a Student-t likelihood: mode, evidence, gradients, prediction, failure reporting."""

import dataclasses
import math

import gpytorch
import numpy as np
import pytest
import torch

from lmpcc.models import (
    LaplaceConvergenceWarning,
    LaplaceGP,
    LaplaceModeError,
    LaplaceOptions,
    StudentTLikelihood,
)
from lmpcc.models.laplace import Curvature, find_mode, laplace_evidence

torch.set_default_dtype(torch.float64)


def outlier_data(n=60, d=1, frac=0.1, noise=0.1, outlier_sd=2.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, d, generator=g) * 6 - 3
    f = torch.sin(x).sum(1) + 0.3 * x[:, 0]
    y = f + noise * torch.randn(n, generator=g)
    k = max(1, round(frac * n))
    idx = torch.randperm(n, generator=g)[:k]
    y[idx] += outlier_sd * torch.randn(k, generator=g).sign() * (1.0 + torch.rand(k, generator=g))
    return x, y


def stp(x, y, **kw):
    d = x.shape[1]
    kern = gpytorch.kernels.ScaleKernel(gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=d))
    kern.base_kernel.lengthscale = torch.linspace(0.8, 1.3, d)
    kern.outputscale = 1.2
    mean = gpytorch.means.ConstantMean()
    mean.constant = torch.tensor(0.3)
    lik = kw.pop("likelihood", StudentTLikelihood(deg_free=3.0, noise=0.01))
    return LaplaceGP(x, y, likelihood=lik, covar_module=kern, mean_module=mean, **kw)


def _lml_cold(model):
    model._alpha_last = None
    with torch.no_grad():
        return float(model.log_marginal_likelihood())


def assert_lml_gradient_matches_fd(model, h: float = 1e-5) -> list[str]:
    """Every entry of every trainable parameter: the backward-pass gradient of the log marginal likelihood
    (the caller has run ``backward()``) against a central difference of cold-started evaluations. Returns
    the parameter name of each entry checked."""
    checked = []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        for i in range(p.numel()):
            with torch.no_grad():
                p.view(-1)[i] += h
            fp = _lml_cold(model)
            with torch.no_grad():
                p.view(-1)[i] -= 2 * h
            fm = _lml_cold(model)
            with torch.no_grad():
                p.view(-1)[i] += h
            fd = (fp - fm) / (2 * h)
            got = float(p.grad.view(-1)[i])
            assert got == pytest.approx(fd, rel=1e-5, abs=1e-7), f"{name}[{i}]: autograd {got} vs FD {fd}"
            checked.append(name)
    return checked


@pytest.mark.parametrize("gradient", ["analytic", "newton_step"])
def test_gradient_matches_central_differences_with_negative_w(gradient):
    x, y = outlier_data(n=60, d=2, frac=0.1)
    model = stp(x, y, options=LaplaceOptions(gradient=gradient, warm_start=False))
    lml = model.log_marginal_likelihood()
    diag = model.diagnostics
    assert diag.n_negative_w > 0, "the check needs W < 0 at the mode (LU / Woodbury branch)"
    assert diag.converged and diag.positive_definite
    lml.backward()
    names = assert_lml_gradient_matches_fd(model)
    # every hyperparameter class was checked: 2 lengthscales, outputscale, nu, noise, constant mean
    assert any("lengthscale" in n for n in names) and names.count("covar_module.base_kernel.raw_lengthscale") == 2
    for key in ("raw_outputscale", "raw_deg_free", "raw_noise", "mean_module.raw_constant"):
        assert any(key in n for n in names), key


def test_mode_optimality_and_starts_agree():
    x, y = outlier_data(n=80, d=1, frac=0.1, seed=3)
    model = stp(x, y)
    xs, ys = model._xy_std()
    K, m = model._prior(xs)
    lik = model.likelihood
    results = {}
    for start in ("gaussian", "zero"):
        a, _curv, diag = find_mode(K, m, ys, lik, LaplaceOptions(start=start, warm_start=False))
        assert diag.converged and diag.positive_definite and diag.residual < 1e-8
        assert diag.n_negative_w > 0
        results[start] = (a, diag)
    # a warm start from the mode of perturbed hyperparameters
    with torch.no_grad():
        a_prev, _, _ = find_mode(1.05 * K, m, ys, StudentTLikelihood(deg_free=3.2, noise=0.011), LaplaceOptions())
    a_w, _, diag_w = find_mode(K, m, ys, lik, LaplaceOptions(), alpha_init=a_prev)
    assert diag_w.start == "warm" and diag_w.converged
    results["warm"] = (a_w, diag_w)
    ref_a, ref_d = results["gaussian"]
    for key, (a, dg) in results.items():
        torch.testing.assert_close(a, ref_a, rtol=0, atol=1e-7, msg=key)
        assert dg.psi == pytest.approx(ref_d.psi, rel=1e-11, abs=1e-9), key
    # optimality: alpha = dlp(f_hat) to 1e-8
    f_hat = K @ ref_a + m
    dlp = lik.laplace_terms(ys, f_hat)[1].detach()
    assert float((ref_a - dlp).abs().max()) < 1e-8


def test_warm_start_never_changes_the_result():
    x, y = outlier_data(n=50, d=1, seed=5)
    m1 = stp(x, y)
    m2 = stp(x, y, options=LaplaceOptions(warm_start=False))
    # give m1 a misleading history: the mode at very different hyperparameters
    with torch.no_grad():
        m1.covar_module.outputscale = 20.0
        m1.log_marginal_likelihood()
        m1.covar_module.outputscale = 1.2
    a = float(m1.log_marginal_likelihood().detach())
    b = float(m2.log_marginal_likelihood().detach())
    assert a == pytest.approx(b, rel=1e-11)


def test_cold_start_reaches_mode_on_300_point_outlier_set():
    """Reference §2.2: 300 points, 3 inputs, 6 % outliers; GPML defaults stall from alpha = 0."""
    g = torch.Generator().manual_seed(11)
    n = 300
    x = torch.rand(n, 3, generator=g) * 4 - 2
    f = torch.sin(1.5 * x[:, 0]) + 0.5 * x[:, 1] ** 2 - x[:, 2]
    y = 0.05 * torch.randn(n, generator=g) + f
    idx = torch.randperm(n, generator=g)[: int(0.06 * n)]
    y[idx] += 4.0 * torch.randn(idx.numel(), generator=g)
    kern = gpytorch.kernels.ScaleKernel(gpytorch.kernels.MaternKernel(nu=2.5, ard_num_dims=3))
    kern.base_kernel.lengthscale = torch.tensor([0.7, 1.0, 1.5])
    kern.outputscale = 2.0
    lik = StudentTLikelihood(deg_free=3.0, noise=0.0025)
    K = kern(x).to_dense().detach()
    m = torch.zeros(n)
    modes = {}
    for start in ("zero", "gaussian", "smooth"):
        a, _curv, diag = find_mode(K, m, y, lik, LaplaceOptions(start=start, warm_start=False))
        assert diag.converged and diag.positive_definite, diag
        assert diag.residual < 1e-8 and diag.n_negative_w > 0
        # the returned point is a stationary point and a strict maximum: check both independently
        f_hat = K @ a
        _, dlp, d2lp, _ = lik.laplace_terms(y, f_hat)
        assert float((a - dlp.detach()).abs().max()) < 1e-8
        assert float(torch.linalg.eigvalsh(torch.linalg.inv(K + 1e-10 * torch.eye(n)) - torch.diag(d2lp.detach())).min()) > 0
        modes[start] = diag.psi
    # the posterior is multimodal here (each outlier can be fitted or rejected): several starts keep the best
    a, _, multi = find_mode(K, m, y, lik, LaplaceOptions(start=("gaussian", "zero", "smooth"), warm_start=False))
    assert multi.converged and multi.psi == pytest.approx(min(modes.values()), abs=1e-9)
    # GPML v4.2 defaults: clipped W (irls_Wmin = 0), 20 Newton steps from alpha = 0, no EM phase
    gpml = LaplaceOptions(start="zero", warm_start=False, em_max_iter=0, newton_max_iter=20, w_floor=0.0)
    from lmpcc.models.laplace import _report

    _, _, diag_g = find_mode(K, m, y, lik, gpml)
    with pytest.warns(LaplaceConvergenceWarning):
        _report(diag_g, gpml)
    assert not diag_g.converged and diag_g.residual > 1e-3
    assert diag_g.psi > modes["zero"] + 1.0  # stalled above the mode our search finds from the same start


def test_gaussian_start_is_exact_for_gaussian_likelihood():
    from lmpcc.models import GaussianLikelihood

    x, y = outlier_data(n=40, seed=2)
    model = stp(x, y, likelihood=GaussianLikelihood(noise=0.05))
    model.log_marginal_likelihood()
    d = model.diagnostics
    assert d.converged and d.em_iterations == 0 and d.newton_iterations <= 1


def test_curvature_dense_terms_match_dense_algebra():
    x, y = outlier_data(n=30, d=1, seed=4)
    model = stp(x, y)
    res = model.laplace()
    xs, _ = model._xy_std()
    K, _ = model._prior(xs)
    K = K.detach()
    W = res.W
    assert int((W < 0).sum()) > 0
    curv = Curvature(K, W)
    Z, dS = curv.dense_terms()
    n = K.shape[0]
    A = torch.eye(n) + K * W[None, :]
    Z_ref = W[:, None] * torch.linalg.inv(A)
    Sig_ref = torch.linalg.solve(A, K)
    torch.testing.assert_close(Z, 0.5 * (Z_ref + Z_ref.T), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(dS, torch.diagonal(Sig_ref), rtol=1e-9, atol=1e-11)
    sign, logabs = torch.linalg.slogdet(A)
    assert float(sign) > 0 and curv.half_logdet == pytest.approx(0.5 * float(logabs), rel=1e-11)
    v = torch.randn(n, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(curv.solve(v), torch.linalg.solve(torch.eye(n) + W[:, None] * K, v), rtol=1e-9, atol=1e-9)


def test_signed_curvature_newton_solver_matches_dense_algebra():
    from lmpcc.models.laplace import SignedCurvature

    x, y = outlier_data(n=40, d=1, seed=4)
    model = stp(x, y)
    xs, _ = model._xy_std()
    K = model._prior(xs)[0].detach()
    W = model.laplace().W
    assert int((W < 0).sum()) > 0
    n = K.shape[0]
    v = torch.randn(n, generator=torch.Generator().manual_seed(1))
    for scale in (1.0, 30.0, 300.0):  # more and more negative curvature: PD until it is not
        Ws = torch.where(W < 0, scale * W, W)
        sc, wc = SignedCurvature(K, Ws), Curvature(K, Ws)
        eig = torch.linalg.eigvalsh(torch.linalg.inv(K + 1e-9 * torch.eye(n)) + torch.diag(Ws))
        assert sc.positive_definite == wc.positive_definite == bool(eig.min() > 0), scale
        if sc.positive_definite:
            ref = torch.linalg.solve(torch.eye(n) + Ws[:, None] * K, v)
            torch.testing.assert_close(sc.solve(v), ref, rtol=1e-9, atol=1e-9)
        else:
            with pytest.raises(torch.linalg.LinAlgError):
                sc.solve(v)


def test_negative_w_predictive_variance_equals_dense_computation():
    # an evenly spaced design and a short lengthscale keep K well conditioned for the explicit K^-1
    x = torch.linspace(-3, 3, 25)[:, None]
    y = torch.sin(2 * x[:, 0])
    y[[3, 11, 19]] += torch.tensor([2.0, -2.5, 3.0])
    model = stp(x, y)
    with torch.no_grad():
        model.covar_module.base_kernel.lengthscale = 0.4
    model.eval()
    res = model.laplace()
    assert res.diagnostics.n_negative_w > 0
    xq = torch.linspace(-3.5, 3.5, 15)[:, None]
    pred = model.predict(xq)
    K = model.covar_module(x).to_dense().detach()
    Kq = model.covar_module(x, xq).to_dense().detach()
    kqq = model.covar_module(xq, diag=True).detach()
    Kinv = torch.linalg.inv(K)
    Sig = torch.linalg.inv(Kinv + torch.diag(res.W))  # (K^-1 + W)^-1, the Laplace posterior of f
    # Var[f*] = k** - k^T K^-1 k + k^T K^-1 Sigma K^-1 k
    B = Kinv @ Kq
    var_ref = kqq - (Kq * B).sum(0) + (B * (Sig @ B)).sum(0)
    mean_ref = 0.3 + Kq.T @ res.alpha
    torch.testing.assert_close(pred.mean, mean_ref, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(pred.variance, var_ref.clamp_min(0), rtol=1e-8, atol=1e-10)
    obs = model.likelihood.observation_variance().detach()
    torch.testing.assert_close(pred.observed_variance, pred.variance + obs, rtol=1e-12, atol=1e-12)


def test_posterior_numpy_equals_predict_with_standardize():
    x, y = outlier_data(n=50, d=2, seed=6)
    model = stp(3.0 * x + 1.0, 100.0 * y - 7.0, transform="standardize")
    model.eval()
    assert model.laplace().diagnostics.n_negative_w > 0
    xq = torch.rand(20, 2, generator=torch.Generator().manual_seed(1)) * 18 - 8
    xq = torch.cat([xq, model.train_x[:3]])  # include training inputs (Matern d = 0)
    pred = model.predict(xq)
    post = model.posterior()
    # compared in standardised units (physical / output_scale, variances / output_scale^2): the export
    # kernel's sqrt(d^2 + 1e-12) differs from gpytorch's by ~1e-12 per kernel entry
    s = float(model.transform.output_scale)
    assert s > 50
    np.testing.assert_allclose(post.mean(xq.numpy()) / s, pred.mean.numpy() / s, rtol=0, atol=1e-10)
    np.testing.assert_allclose(post.variance(xq.numpy()) / s**2, pred.variance.numpy() / s**2, rtol=0, atol=1e-10)
    np.testing.assert_allclose(
        post.variance(xq.numpy(), observed=True) / s**2, pred.observed_variance.numpy() / s**2, rtol=0, atol=1e-10
    )
    assert str(post.kernel) == "Scale(Matern(nu=2.5))" and post.mean_constant == pytest.approx(0.3)


def test_prediction_cache_follows_train_eval_and_parameter_changes():
    x, y = outlier_data(n=30, seed=8)
    model = stp(x, y)
    model.eval()
    xq = torch.linspace(-2, 2, 5)[:, None]
    p1 = model.predict(xq)
    assert model._cache is not None
    with torch.no_grad():
        model.covar_module.outputscale = 3.0  # a change in eval mode must not use stale terms
    p2 = model.predict(xq)
    fresh = stp(x, y)
    with torch.no_grad():
        fresh.covar_module.outputscale = 3.0
    torch.testing.assert_close(p2.variance, fresh.eval().predict(xq).variance, rtol=1e-10, atol=1e-12)
    assert not torch.allclose(p1.variance, p2.variance)
    model.train()
    assert model._cache is None


def test_non_convergence_is_reported():
    x, y = outlier_data(n=40, seed=9)
    opts = LaplaceOptions(em_max_iter=0, newton_max_iter=1, start="zero", warm_start=False)
    model = stp(x, y, options=opts)
    with pytest.warns(LaplaceConvergenceWarning, match="mode search failed"):
        lml = model.log_marginal_likelihood()
    assert not model.diagnostics.converged and model.diagnostics.residual > 1e-8
    # one Newton step from f = m on this data ends where K^-1 + W is indefinite: no evidence, -inf
    assert not model.diagnostics.positive_definite and math.isinf(model.diagnostics.log_det)
    assert float(lml.detach()) == -math.inf
    model.options = dataclasses.replace(opts, on_failure="raise")
    with pytest.raises(LaplaceModeError) as err:
        model.log_marginal_likelihood()
    assert err.value.diagnostics is not None and not err.value.diagnostics.converged


def test_indefinite_curvature_is_detected():
    """Where K^-1 + W is not positive definite the log-determinant is +inf and no step is solved."""
    n = 2
    K = torch.tensor([[4.0, 3.9], [3.9, 4.0]])
    y = torch.tensor([3.0, -3.0])
    lik = StudentTLikelihood(deg_free=2.5, noise=1e-4)
    W = -lik.laplace_terms(y, torch.zeros(n))[2].detach()  # both residuals far out: W < 0
    assert bool((W < 0).all())
    curv = Curvature(K, W)
    assert not curv.positive_definite and math.isinf(curv.half_logdet)
    with pytest.raises(torch.linalg.LinAlgError):
        curv.solve(torch.ones(n))


def test_options_validation():
    with pytest.raises(ValueError, match="newton_tol"):
        LaplaceOptions(newton_tol=0.0)
    with pytest.raises(ValueError, match="gradient"):
        LaplaceOptions(gradient="fd")
    with pytest.raises(ValueError, match="on_failure"):
        LaplaceOptions(on_failure="ignore")
    with pytest.raises(ValueError, match="start"):
        LaplaceOptions(start="random")
    with pytest.raises(ValueError, match="options"):
        LaplaceGP(torch.zeros(3, 1), torch.zeros(3), options={"warm_start": False})


def test_evidence_function_direct_use():
    x, y = outlier_data(n=25, seed=10)
    K = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()).double()(x).to_dense().detach()
    res = laplace_evidence(K, torch.zeros(25), y, StudentTLikelihood(deg_free=4.0, noise=0.01))
    assert res.diagnostics.converged and torch.isfinite(res.nlz)
    assert res.Z.shape == (25, 25) and res.alpha.shape == (25,)


def test_gradient_generic_kernel_path_matches_central_differences():
    """A kernel without the closed-form contraction uses autograd through sum(K o M): same exactness."""
    x, y = outlier_data(n=40, d=1, frac=0.1, seed=12)
    kern = gpytorch.kernels.ScaleKernel(gpytorch.kernels.PeriodicKernel())
    model = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=3.0, noise=0.01), covar_module=kern,
                      options=LaplaceOptions(warm_start=False))
    lml = model.log_marginal_likelihood()
    assert model.diagnostics.n_negative_w > 0 and model.diagnostics.converged
    lml.backward()
    assert_lml_gradient_matches_fd(model)


def test_log_predictive_density_gaussian_limit_and_outlier_robustness():
    from lmpcc.models import GaussianLikelihood

    x, y = outlier_data(n=40, seed=13)
    xq = torch.linspace(-2, 2, 6)[:, None]
    yq = torch.sin(xq[:, 0]) + 0.3 * xq[:, 0]
    yq[2] += 50.0  # a far outlier: its log density stays finite thanks to the log-space quadrature
    g = stp(x, 10 * y, likelihood=GaussianLikelihood(noise=0.01), transform="standardize")
    t = stp(x, 10 * y, likelihood=StudentTLikelihood(deg_free=1e6, noise=0.01), transform="standardize")
    g.eval()
    t.eval()
    lg, lt = g.log_predictive_density(xq, 10 * yq), t.log_predictive_density(xq, 10 * yq)
    assert bool(torch.isfinite(lt).all())
    keep = torch.arange(6) != 2  # nu = 1e6 is Gaussian up to O(1/nu) away from the far tail
    torch.testing.assert_close(lt[keep], lg[keep], rtol=1e-3, atol=1e-3)
    heavy = stp(x, 10 * y, likelihood=StudentTLikelihood(deg_free=3.0, noise=0.01), transform="standardize")
    heavy.eval()
    assert float(heavy.log_predictive_density(xq, 10 * yq)[2]) > float(lg[2]) + 100
    from lmpcc.models import ExactGP

    e = ExactGP(x, 10 * y, likelihood=GaussianLikelihood(noise=0.01), covar_module=g.covar_module,
                mean_module=g.mean_module, transform="standardize")
    e.eval()
    torch.testing.assert_close(e.log_predictive_density(xq, 10 * yq), lg, rtol=1e-8, atol=1e-8)


@pytest.mark.slow
def test_laplace_agrees_with_elliptical_slice_sampling_on_neals_data():
    """Reference test 7: at fixed hyperparameters the Laplace mean and variance of f match MCMC over f
    (elliptical slice sampling) in the bulk; the approximation is not exact at the outliers."""
    g = torch.Generator().manual_seed(0)
    n = 60
    x = torch.randn(n, 1, generator=g)
    f_true = 0.3 + 0.4 * x[:, 0] + 0.5 * torch.sin(2.7 * x[:, 0]) + 1.1 / (1 + x[:, 0] ** 2)
    sd = torch.full((n,), 0.1)
    sd[torch.rand(n, generator=g) < 0.05] = 1.0
    y = f_true + sd * torch.randn(n, generator=g)
    model = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=3.0, noise=0.01))
    with torch.no_grad():
        model.covar_module.outputscale = 1.0
        model.covar_module.base_kernel.lengthscale = 1.0
    model.eval()
    res = model.laplace()
    assert res.diagnostics.converged and res.diagnostics.n_negative_w > 0
    pred = model.predict(x)

    K = model.covar_module(x).to_dense().detach().numpy()
    Lc = np.linalg.cholesky(K + 1e-8 * np.eye(n))
    yn, nu, s2 = y.numpy(), 3.0, 0.01

    def loglik(f):
        return float(-0.5 * (nu + 1) * np.log1p((yn - f) ** 2 / (nu * s2)).sum())

    rng = np.random.default_rng(0)
    f = res.f.numpy().copy()
    cur = loglik(f)
    samples = []
    for it in range(30000):
        prior = Lc @ rng.standard_normal(n)
        level = cur + math.log(rng.random())
        th = rng.uniform(0, 2 * math.pi)
        lo, hi = th - 2 * math.pi, th
        while True:
            prop = f * math.cos(th) + prior * math.sin(th)
            c = loglik(prop)
            if c > level:
                f, cur = prop, c
                break
            lo, hi = (th, hi) if th < 0 else (lo, th)
            th = rng.uniform(lo, hi)
        if it >= 2000 and it % 5 == 0:
            samples.append(f)
    S = np.array(samples)
    mc_mean, mc_var = S.mean(0), S.var(0)
    rel_mean = np.abs(pred.mean.numpy() - mc_mean) / np.sqrt(mc_var)
    ratio = pred.variance.numpy() / mc_var
    assert np.median(rel_mean) < 0.3, np.median(rel_mean)
    assert 0.8 < np.median(ratio) < 1.25, np.median(ratio)


def test_curvature_variance_diagonal_where_w_is_small():
    """diag((K^-1 + W)^-1) from B^-1 where 1/2 < B^-1_ii <= 0.99 (small W+ K_ii), against dense algebra."""
    g = torch.Generator().manual_seed(3)
    n = 120
    x = torch.rand(n, 2, generator=g, dtype=torch.float64)
    K = 1.5 * torch.exp(-torch.cdist(x, x) ** 2 / 0.3)
    W = 0.05 * torch.rand(n, generator=g, dtype=torch.float64)  # weak curvature: B^-1_ii mostly in (1/2, 1)
    W[:7] = -0.002
    W[7:10] = 0.0
    curv = Curvature(K, W)
    bd = torch.diagonal(torch.cholesky_inverse(curv.LB))
    assert int(((bd > 0.5) & (bd <= 0.99)).sum()) > n // 4
    Z, dS = curv.dense_terms()
    A = torch.eye(n, dtype=torch.float64) + K * W[None, :]
    torch.testing.assert_close(dS, torch.diagonal(torch.linalg.solve(A, K)), rtol=1e-11, atol=1e-13)
