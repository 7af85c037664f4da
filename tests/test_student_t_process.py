"""StudentTProcess (Shah et al. 2014): density, GP limit, variance scale, gradients, posterior, errors."""

import math

import gpytorch
import numpy as np
import pytest
import scipy.stats
import torch

from lmpcc.models.fit import fit
from lmpcc.models.student_t_process import StudentTProcess


def _data(n=25, d=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, d, generator=g, dtype=torch.float64) * 4 - 2
    y = torch.sin(2 * x[:, 0]) + 0.3 * x[:, -1] ** 2 + 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
    return x, 3.0 + 2.0 * y


def _set_kernel(model, ls, os):
    model.covar_module.base_kernel.lengthscale = torch.as_tensor(ls, dtype=torch.float64)
    model.covar_module.outputscale = torch.tensor(os, dtype=torch.float64)


def _gp_reference(model, xq):
    """Exact GP (noise = model noise + jitter) written independently with torch.distributions."""
    xs = model.transform.transform_inputs(model.train_x)
    ys = model.transform.transform_outputs(model.train_y)
    with torch.no_grad():
        K = model.covar_module(xs, xs).to_dense()
        Ky = K + (model.noise + model.jitter) * torch.eye(len(ys), dtype=torch.float64)
        lml = torch.distributions.MultivariateNormal(torch.zeros_like(ys), Ky).log_prob(ys)
        lml = lml + model.transform.log_jacobian(len(ys))
        zs = model.transform.transform_inputs(xq)
        Ks = model.covar_module(xs, zs).to_dense()
        mean = Ks.T @ torch.linalg.solve(Ky, ys)
        var = model.covar_module(zs, zs, diag=True) - (Ks * torch.linalg.solve(Ky, Ks)).sum(0)
    s = model.transform.output_scale
    return lml, model.transform.untransform_mean(mean), var * s**2


def test_log_density_matches_scipy_multivariate_t():
    x, y = _data()
    model = StudentTProcess(x, y, nu=4.5, noise=0.05, transform=None)
    _set_kernel(model, [0.7, 1.3], 1.8)
    with torch.no_grad():
        lml = float(model.log_marginal_likelihood())
        K = model.covar_module(x, x).to_dense().numpy()
    nu = float(model.nu)
    Ky = K + (0.05 + model.jitter) * np.eye(len(y))
    ref = scipy.stats.multivariate_t(loc=np.zeros(len(y)), shape=(nu - 2) / nu * Ky, df=nu).logpdf(y.numpy())
    assert lml == pytest.approx(ref, rel=1e-10, abs=1e-9)


def test_log_density_with_standardize_and_constant_mean_is_physical_density():
    x, y = _data(seed=3)
    mean = gpytorch.means.ConstantMean()
    model = StudentTProcess(x, y, mean_module=mean, transform="standardize", nu=3.5, noise=0.1)
    with torch.no_grad():
        model.mean_module.constant.fill_(0.4)
        lml = float(model.log_marginal_likelihood())
        xs = model.transform.transform_inputs(x)
        K = model.covar_module(xs, xs).to_dense().numpy()
    s, m = float(model.transform.output_scale), float(model.transform.output_shift)
    nu = float(model.nu)
    Ky = (K + (0.1 + model.jitter) * np.eye(len(y))) * s**2  # covariance of the physical targets
    loc = np.full(len(y), m + s * 0.4)
    ref = scipy.stats.multivariate_t(loc=loc, shape=(nu - 2) / nu * Ky, df=nu).logpdf(y.numpy())
    assert lml == pytest.approx(ref, rel=1e-10)


def test_large_nu_reduces_to_exact_gp():
    x, y = _data()
    xq = torch.linspace(-2, 2, 7, dtype=torch.float64)[:, None].repeat(1, 2)
    model = StudentTProcess(x, y, transform="standardize", nu=1e8, noise=0.02, learn_nu=False)
    _set_kernel(model, [0.8, 1.1], 1.2)
    model.eval()
    lml_gp, mean_gp, var_gp = _gp_reference(model, xq)
    with torch.no_grad():
        lml = model.log_marginal_likelihood()
    pred = model.predict(xq)
    assert float(lml) == pytest.approx(float(lml_gp), rel=1e-6)
    torch.testing.assert_close(pred.mean, mean_gp, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(pred.variance, var_gp, rtol=1e-6, atol=1e-10)
    # at a finite nu the mean is still the GP mean but the variance is rescaled
    model.nu = 3.0
    model.eval()
    pred3 = model.predict(xq)
    torch.testing.assert_close(pred3.mean, mean_gp, rtol=1e-10, atol=1e-10)
    assert not torch.allclose(pred3.variance, var_gp, rtol=1e-3)


def test_variance_scale_factor():
    x, y = _data(n=30)
    xq = torch.randn(9, 2, dtype=torch.float64)
    model = StudentTProcess(x, y, transform="standardize", nu=4.0, noise=0.03)
    model.eval()
    _, _, var_gp = _gp_reference(model, xq)
    xs = model.transform.transform_inputs(x)
    ys = model.transform.transform_outputs(y)
    with torch.no_grad():
        Ky = model.covar_module(xs, xs).to_dense() + (model.noise + model.jitter) * torch.eye(30, dtype=torch.float64)
        beta = float(ys @ torch.linalg.solve(Ky, ys))
    factor = (4.0 + beta - 2.0) / (4.0 + 30 - 2.0)
    assert model.variance_scale() == pytest.approx(factor, rel=1e-9)
    pred = model.predict(xq)
    torch.testing.assert_close(pred.variance, factor * var_gp, rtol=1e-8, atol=1e-12)
    s2 = float(model.transform.output_scale) ** 2
    obs_extra = factor * (float(model.noise) + model.jitter) * s2
    torch.testing.assert_close(pred.observed_variance - pred.variance, torch.full((9,), obs_extra, dtype=torch.float64))
    # beta grows when the targets are scaled up: the variance factor follows
    model2 = StudentTProcess(x, y * 3, nu=4.0, noise=0.03, transform=None)
    model3 = StudentTProcess(x, y * 6, nu=4.0, noise=0.03, transform=None)
    assert model3.variance_scale() > model2.variance_scale() * 3.9


def _fd_check(model, params, h=1e-6, rtol=1e-6):
    lml = model.log_marginal_likelihood()
    grads = torch.autograd.grad(lml, params)
    for p, g in zip(params, grads):
        flat = p.detach().reshape(-1)
        for i in range(flat.numel()):
            with torch.no_grad():
                old = flat[i].item()
                p.view(-1)[i] = old + h
                fp = float(model.log_marginal_likelihood())
                p.view(-1)[i] = old - h
                fm = float(model.log_marginal_likelihood())
                p.view(-1)[i] = old
            fd = (fp - fm) / (2 * h)
            assert float(g.reshape(-1)[i]) == pytest.approx(fd, rel=rtol, abs=1e-7), (p.shape, i)


def test_gradient_finite_differences_nu_noise_kernel():
    x, y = _data(n=20, seed=5)
    y = y.clone()
    y[3] += 8.0  # an outlier makes beta (and the nu gradient) non-trivial
    model = StudentTProcess(x, y, mean_module=gpytorch.means.ConstantMean(), transform="standardize", nu=3.3, noise=0.07)
    params = [model.raw_nu, model.raw_noise, model.covar_module.raw_outputscale,
              model.covar_module.base_kernel.raw_lengthscale, model.mean_module.raw_constant]
    _fd_check(model, params)


def test_posterior_matches_predict_and_fit_improves():
    x, y = _data(n=40, d=3, seed=2)
    model = StudentTProcess(x, y, mean_module=gpytorch.means.ConstantMean(), transform="standardize", nu=5.0, noise=0.1)
    before = float(model.log_marginal_likelihood())
    rec = fit(model, max_iter=60, progress=False)
    assert rec.best_value > before
    model.eval()
    xq = torch.randn(50, 3, dtype=torch.float64)
    xq[0] = x[0]  # a training input (Matern distance 0)
    pred = model.predict(xq)
    post = model.posterior()
    # variances: 1e-10 relative to the prior variance (k - k^T C k cancels; C = K_y^-1 is ill-conditioned
    # after training, so summation order alone moves the result by ~1e-11 of k(z, z))
    prior_var = post.variance_scale * float(post.kernel.params["outputscale"][0]) * post.output_scale**2
    np.testing.assert_allclose(post.mean(xq.numpy()), pred.mean.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(post.variance(xq.numpy()), pred.variance.numpy(), rtol=0, atol=1e-10 * prior_var)
    np.testing.assert_allclose(post.variance(xq.numpy(), observed=True), pred.observed_variance.numpy(),
                               rtol=0, atol=1e-10 * prior_var)
    assert post.variance_scale == pytest.approx(model.variance_scale())


def test_bad_input_raises_clear_errors():
    x, y = _data()
    with pytest.raises(ValueError, match="nu"):
        StudentTProcess(x, y, nu=2.0)
    with pytest.raises(ValueError, match="noise"):
        StudentTProcess(x, y, noise=-1.0)
    with pytest.raises(ValueError, match="train_y"):
        StudentTProcess(x, y[:-1])
    y_nan = y.clone()
    y_nan[0] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        StudentTProcess(x, y_nan)
    with pytest.raises(ValueError, match="covar_module"):
        StudentTProcess(x, y, covar_module="matern")
    model = StudentTProcess(x, y).eval()
    with pytest.raises(ValueError, match=r"\(q, 2\)"):
        model.predict(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="NaN"):
        model.predict(torch.full((1, 2), math.nan))


def test_eval_cache_follows_parameter_changes():
    x, y = _data()
    model = StudentTProcess(x, y, transform="standardize").eval()
    xq = torch.zeros(1, 2, dtype=torch.float64)
    v1 = model.predict(xq).variance
    assert torch.equal(model.predict(xq).variance, v1)  # cached
    with torch.no_grad():
        model.covar_module.base_kernel.raw_lengthscale.add_(1.0)
    assert not torch.allclose(model.predict(xq).variance, v1)
