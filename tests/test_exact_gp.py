"""ExactGP baseline, Laplace = exact GP for a Gaussian likelihood, transforms, kernels, bad input."""

import math

import gpytorch
import numpy as np
import pytest
import torch

from lmpcc.models import (
    ExactGP,
    GaussianLikelihood,
    LaplaceGP,
    NoVarianceError,
    Standardize,
    StudentTLikelihood,
    default_kernel,
    kernel_spec,
)

torch.set_default_dtype(torch.float64)


def data(n=40, d=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, d, generator=g) * 4 - 2
    y = torch.sin(2 * x[:, 0]) + 0.5 * x[:, -1] + 0.1 * torch.randn(n, generator=g)
    return x, y


def kernel(d, ls=(0.7, 1.4), os=1.3):
    k = default_kernel(d)
    k.base_kernel.lengthscale = torch.tensor(ls[:d])
    k.outputscale = os
    return k


def constant_mean(c=0.2):
    m = gpytorch.means.ConstantMean()
    m.constant = torch.tensor(c)
    return m


def test_exact_lml_equals_cholesky_formula_total():
    x, y = data()
    model = ExactGP(x, y, likelihood=GaussianLikelihood(noise=0.03), covar_module=kernel(2), mean_module=constant_mean())
    lml = float(model.log_marginal_likelihood().detach())
    K = model.covar_module(x).to_dense().detach() + 0.03 * torch.eye(40)
    r = y - 0.2
    L = torch.linalg.cholesky(K)
    ref = -0.5 * float(r @ torch.cholesky_solve(r[:, None], L)[:, 0]) - float(torch.log(torch.diagonal(L)).sum())
    ref -= 20 * math.log(2 * math.pi)
    assert lml == pytest.approx(ref, rel=1e-12)


def _pair(transform=None, noise=0.03):
    x, y = data(seed=1)
    lap = LaplaceGP(x, y, likelihood=GaussianLikelihood(noise=noise), covar_module=kernel(2),
                    mean_module=constant_mean(), transform=transform)
    ex = ExactGP(x, y, likelihood=GaussianLikelihood(noise=noise), covar_module=kernel(2),
                 mean_module=constant_mean(), transform=transform)
    return lap, ex


@pytest.mark.parametrize("transform", [None, "standardize"])
def test_laplace_with_gaussian_likelihood_equals_exact_gp(transform):
    lap, ex = _pair(transform)
    a = lap.log_marginal_likelihood()
    b = ex.log_marginal_likelihood()
    assert float(a.detach()) == pytest.approx(float(b.detach()), rel=1e-8)
    a.backward()
    b.backward()
    grads_l = {n: p.grad for n, p in lap.named_parameters()}
    grads_e = {n.replace("gp.", "", 1): p.grad for n, p in ex.named_parameters()}
    assert grads_l.keys() == grads_e.keys()
    for n, grad in grads_l.items():
        torch.testing.assert_close(grad, grads_e[n], rtol=1e-7, atol=1e-9, msg=n)
    lap.eval()
    ex.eval()
    xq = torch.rand(30, 2, generator=torch.Generator().manual_seed(2)) * 5 - 2.5
    pl, pe = lap.predict(xq), ex.predict(xq)
    for field in ("mean", "variance", "observed_variance"):
        torch.testing.assert_close(getattr(pl, field), getattr(pe, field), rtol=1e-8, atol=1e-10, msg=field)


def test_student_t_with_huge_nu_approaches_exact_gp():
    x, y = data(seed=3)
    s2 = 0.03
    st = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=1e6, noise=s2), covar_module=kernel(2))
    ex = ExactGP(x, y, likelihood=GaussianLikelihood(noise=s2), covar_module=kernel(2))
    a = float(st.log_marginal_likelihood().detach())
    b = float(ex.log_marginal_likelihood().detach())
    assert a == pytest.approx(b, rel=1e-4)
    assert a != b
    st.eval()
    ex.eval()
    xq = torch.rand(10, 2, generator=torch.Generator().manual_seed(4)) * 4 - 2
    torch.testing.assert_close(st.predict(xq).mean, ex.predict(xq).mean, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(st.predict(xq).variance, ex.predict(xq).variance, rtol=1e-4, atol=1e-6)


def test_exact_posterior_equals_predict():
    x, y = data(seed=5)
    ex = ExactGP(5.0 * x, 3.0 * y + 1.0, likelihood=GaussianLikelihood(noise=0.02), covar_module=kernel(2),
                 mean_module=constant_mean(-0.1), transform="standardize")
    ex.eval()
    xq = torch.cat([torch.rand(15, 2, generator=torch.Generator().manual_seed(6)) * 20 - 10, ex.train_x[:2]])
    p = ex.predict(xq)
    post = ex.posterior()
    np.testing.assert_allclose(post.mean(xq.numpy()), p.mean.numpy(), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(post.variance(xq.numpy()), p.variance.numpy(), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(post.variance(xq.numpy(), observed=True), p.observed_variance.numpy(), rtol=1e-9, atol=1e-10)
    assert post.observation_variance == pytest.approx(0.02)
    assert post.meta["model"] == "ExactGP"


def test_standardize_is_undone_at_prediction():
    x, y = data(seed=7)
    scale, shift = 250.0, -40.0
    a = ExactGP(x, y, covar_module=kernel(2), transform="standardize")
    b = ExactGP(3.0 * x + 2.0, scale * y + shift, covar_module=kernel(2), transform="standardize")
    a.eval()
    b.eval()
    xq = torch.rand(8, 2, generator=torch.Generator().manual_seed(8)) * 4 - 2
    pa, pb = a.predict(xq), b.predict(3.0 * xq + 2.0)
    torch.testing.assert_close(pb.mean, scale * pa.mean + shift, rtol=1e-10, atol=1e-8)
    torch.testing.assert_close(pb.variance, scale**2 * pa.variance, rtol=1e-10, atol=1e-8)
    # the evidence is that of the physical targets: the Jacobian -n log(scale) separates the two
    la = float(a.log_marginal_likelihood().detach())
    lb = float(b.log_marginal_likelihood().detach())
    assert lb == pytest.approx(la - 40 * math.log(scale), rel=1e-10)
    # the transform is stored with the model
    state = b.state_dict()
    assert "transform.output_scale" in state and "transform.input_shift" in state
    t = Standardize()
    t.load_state_dict({k.split("transform.", 1)[1]: v for k, v in state.items() if k.startswith("transform.")})
    torch.testing.assert_close(t.transform_inputs(b.train_x), b.transform.transform_inputs(b.train_x))


@pytest.mark.parametrize(
    "base,kind,n_ls",
    [
        (gpytorch.kernels.MaternKernel(nu=0.5, ard_num_dims=2), "MaternKernel", 2),
        (gpytorch.kernels.MaternKernel(nu=1.5), "MaternKernel", 1),
        (gpytorch.kernels.RBFKernel(ard_num_dims=2), "RBFKernel", 2),
    ],
)
def test_kernel_conversion_and_swap(base, kind, n_ls):
    x, y = data(seed=9)
    k = gpytorch.kernels.ScaleKernel(base)
    model = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=4.0, noise=0.02), covar_module=k)
    spec = kernel_spec(model.covar_module, 2)
    assert spec.type == "ScaleKernel" and spec.children[0].type == kind
    assert spec.children[0].params["lengthscale"].shape == (n_ls,)
    model.eval()
    xq = torch.rand(10, 2, generator=torch.Generator().manual_seed(10)) * 4 - 2
    p = model.predict(xq)
    post = model.posterior()
    # matern12 is not differentiable at d = 0 so the export's sqrt(d^2 + eps) shows at ~1e-6 near inputs;
    # these queries are away from the training inputs
    np.testing.assert_allclose(post.mean(xq.numpy()), p.mean.numpy(), rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(post.variance(xq.numpy()), p.variance.numpy(), rtol=1e-8, atol=1e-8)


def test_unsupported_kernels_raise():
    with pytest.raises(ValueError, match="CosineKernel .*unsupported.*supported are .*MaternKernel"):
        kernel_spec(gpytorch.kernels.ScaleKernel(gpytorch.kernels.CosineKernel()), 1)
    with pytest.raises(ValueError, match="3 values but the kernel sees 2 input columns"):
        kernel_spec(default_kernel(3), 2)
    with pytest.raises(ValueError, match="active_dims"):
        kernel_spec(gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(active_dims=[3])), 2)
    with pytest.raises(ValueError, match="nu"):
        default_kernel(2, nu=3.5)

    class MyMean(gpytorch.means.ConstantMean):
        pass

    x, y = data(n=10, seed=11)
    model = LaplaceGP(x, y, mean_module=MyMean())
    model.eval()
    model.predict(x[:2])  # predicting works with any mean
    with pytest.raises(ValueError, match="MyMean cannot be exported.*ZeroMean, ConstantMean, LinearMean"):
        model.posterior()


@pytest.mark.parametrize("nu", [0.5, 1.5, 2.5, None])
@pytest.mark.parametrize("ard", [True, False])
@pytest.mark.parametrize("scaled", [True, False])
def test_stationary_gram_matches_gpytorch_value_and_gradient(nu, ard, scaled):
    from lmpcc.models.kernels import StationaryGram

    g = torch.Generator().manual_seed(0)
    x = torch.rand(25, 3, generator=g) * 3
    x[5] = x[2]  # a duplicated input (d = 0 off the diagonal)
    dims = 3 if ard else None
    base = gpytorch.kernels.RBFKernel(ard_num_dims=dims) if nu is None else gpytorch.kernels.MaternKernel(nu=nu, ard_num_dims=dims)
    k = (gpytorch.kernels.ScaleKernel(base) if scaled else base).double()
    with torch.no_grad():
        base.lengthscale = torch.tensor([0.6, 1.1, 1.7])[: (3 if ard else 1)]
        if scaled:
            k.outputscale = 1.7
    assert StationaryGram.supports(k, x)
    M = torch.randn(25, 25, generator=g)
    gram = StationaryGram(k, x)
    K_ref = k(x).to_dense()
    torch.testing.assert_close(gram.K, K_ref.detach(), rtol=1e-12, atol=1e-12)
    params = [p for p in k.parameters()]
    ref = torch.autograd.grad((K_ref * M).sum(), params)
    got = torch.autograd.grad(gram.contraction(M), params)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    assert not StationaryGram.supports(gpytorch.kernels.ScaleKernel(gpytorch.kernels.PeriodicKernel()), x)


def test_exact_predict_equals_gpytorch_prediction_and_cache():
    x, y = data(seed=14)
    ex = ExactGP(x, 3 * y, likelihood=GaussianLikelihood(noise=0.02), covar_module=kernel(2),
                 mean_module=constant_mean(0.4), transform="standardize")
    ex.eval()
    xq = torch.rand(25, 2, generator=torch.Generator().manual_seed(15)) * 5 - 2.5
    p, q = ex.predict(xq), ex.gpytorch_predict(xq)
    for field in ("mean", "variance", "observed_variance"):
        torch.testing.assert_close(getattr(p, field), getattr(q, field), rtol=1e-8, atol=1e-9, msg=field)
    with torch.no_grad():
        ex.covar_module.outputscale = 2.5  # a change in eval mode invalidates the cached a, C
    p2, q2 = ex.predict(xq), ex.gpytorch_predict(xq)
    torch.testing.assert_close(p2.variance, q2.variance, rtol=1e-8, atol=1e-9)
    assert not torch.allclose(p.variance, p2.variance)


def test_high_signal_to_noise_posterior_still_equals_predict():
    """Large ||a||_1 (s_f^2 = 200, sigma^2 = 1e-4) amplifies any kernel-formula difference: none is left."""
    g = torch.Generator().manual_seed(16)
    x = torch.rand(40, 3, generator=g) * 2 - 1
    y = 2000 * torch.sin(3 * x[:, 0]) + 20 * torch.randn(40, generator=g)
    k = kernel(3, ls=(6.4, 1200.0, 1500.0), os=205.0)
    for model in (
        LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=500.0, noise=1e-4), covar_module=k, transform="standardize"),
        ExactGP(x, y, likelihood=GaussianLikelihood(noise=2e-4), covar_module=kernel(3, ls=(6.4, 1200.0, 1500.0), os=205.0),
                transform="standardize"),
    ):
        model.eval()
        xq = torch.rand(30, 3, generator=g) * 2 - 1
        p = model.predict(xq)
        post = model.posterior()
        assert np.abs(post.a).sum() > 100
        np.testing.assert_allclose(post.mean(xq.numpy()), p.mean.numpy(), rtol=1e-10, atol=1e-10 * float(y.abs().max()))
        # the latent variance s_f^2 - k^T C k cancels ~8 digits here (cond(K_y) ~ 4e7; gpytorch's own
        # prediction differs from either by as much): compare it against the prior variance it comes from
        prior_var = 205.0 * float(model.transform.output_scale) ** 2
        np.testing.assert_allclose(post.variance(xq.numpy()), p.variance.numpy(), rtol=0, atol=2e-8 * prior_var)
