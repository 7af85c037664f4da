"""Sparse models: SGPR (VFE/FITC), SVGP, the sparse Student-t model, inducing-point selection."""


import gpytorch
import numpy as np
import pytest
import torch

from lmpcc.models.exact_gp import ExactGP
from lmpcc.models.fit import fit
from lmpcc.models.inducing import greedy_inducing, kmeans_inducing, select_inducing
from lmpcc.models.likelihoods import GaussianLikelihood, StudentTLikelihood
from lmpcc.models.sparse import SVGP, SparseGP, train_minibatch
from lmpcc.models.sparse_student_t import SparseStudentT


def _f(x):
    return torch.sin(2.0 * x[:, 0]) + 0.3 * x[:, -1]


def _data(n=40, d=2, noise=0.05, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, d, generator=g, dtype=torch.float64) * 4 - 2
    return x, 1.5 + 2.0 * (_f(x) + noise * torch.randn(n, generator=g, dtype=torch.float64))


def _copy_hypers(src_kernel, src_noise, model):
    model.covar_module.load_state_dict(src_kernel.state_dict())
    model.likelihood.noise = src_noise


@pytest.mark.parametrize("method", ["vfe", "fitc"])
def test_inducing_at_training_inputs_equals_exact_gp(method):
    x, y = _data()
    exact = ExactGP(x, y, transform="standardize")
    fit(exact, max_iter=30, progress=False)
    sparse = SparseGP(x, y, transform="standardize", method=method, inducing_points=x, jitter=1e-10)
    _copy_hypers(exact.covar_module, exact.likelihood.noise, sparse)
    with torch.no_grad():
        assert float(sparse.log_marginal_likelihood()) == pytest.approx(float(exact.log_marginal_likelihood()),
                                                                         rel=0, abs=1e-5)
    xq = torch.rand(20, 2, dtype=torch.float64) * 4 - 2
    pe, ps = exact.eval().predict(xq), sparse.eval().predict(xq)
    torch.testing.assert_close(ps.mean, pe.mean, rtol=0, atol=1e-6)
    torch.testing.assert_close(ps.variance, pe.variance, rtol=0, atol=1e-6)
    torch.testing.assert_close(ps.observed_variance, pe.observed_variance, rtol=0, atol=1e-6)


def test_vfe_is_a_lower_bound_that_tightens_with_nested_inducing_sets():
    x, y = _data(n=60)
    exact = ExactGP(x, y, transform="standardize")
    for ls, noise in [([0.7, 1.5], 0.05), ([0.3, 0.3], 0.2), ([2.0, 1.0], 0.01)]:
        exact.covar_module.base_kernel.lengthscale = torch.tensor(ls, dtype=torch.float64)
        exact.likelihood.noise = torch.tensor([noise], dtype=torch.float64)
        with torch.no_grad():
            lml = float(exact.log_marginal_likelihood())
        xs = exact.transform.transform_inputs(x)
        Z_all = greedy_inducing(xs, 40, exact.covar_module)
        bounds = []
        for M in (3, 8, 20, 40):
            m = SparseGP(x, y, transform="standardize", inducing_points=exact.transform.untransform_inputs(Z_all[:M]))
            _copy_hypers(exact.covar_module, exact.likelihood.noise, m)
            with torch.no_grad():
                bounds.append(float(m.log_marginal_likelihood()))
        assert all(b <= lml + 1e-6 for b in bounds), (bounds, lml)
        assert all(b1 <= b2 + 1e-6 for b1, b2 in zip(bounds, bounds[1:])), bounds


def test_sparse_gradient_matches_finite_differences_including_inducing_inputs():
    x, y = _data(n=30)
    for method in ("vfe", "fitc"):
        m = SparseGP(x, y, transform="standardize", method=method, num_inducing=6,
                     mean_module=gpytorch.means.ConstantMean())
        params = [p for p in m.parameters() if p.requires_grad]
        grads = torch.autograd.grad(m.log_marginal_likelihood(), params)
        h = 1e-6
        for p, g in zip(params, grads):
            for i in range(min(p.numel(), 4)):
                with torch.no_grad():
                    old = p.view(-1)[i].item()
                    p.view(-1)[i] = old + h
                    fp = float(m.log_marginal_likelihood())
                    p.view(-1)[i] = old - h
                    fm = float(m.log_marginal_likelihood())
                    p.view(-1)[i] = old
                assert float(g.reshape(-1)[i]) == pytest.approx((fp - fm) / (2 * h), rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("kind", ["vfe", "fitc", "svgp", "student_t"])
def test_posterior_reproduces_predict(kind):
    x, y = _data(n=80, d=3)
    if kind in ("vfe", "fitc"):
        m = SparseGP(x, y, transform="standardize", method=kind, num_inducing=15,
                     mean_module=gpytorch.means.ConstantMean())
        fit(m, max_iter=20, progress=False)
    else:
        cls = SVGP if kind == "svgp" else SparseStudentT
        m = cls(x, y, transform="standardize", num_inducing=15, mean_module=gpytorch.means.ConstantMean())
        train_minibatch(m, epochs=5, batch_size=20, lr=0.02)
    m.eval()
    xq = torch.rand(30, 3, dtype=torch.float64) * 4 - 2
    xq[0] = m.transform.untransform_inputs(m.inducing_points.detach()[:1])[0]  # at an inducing input
    p, post = m.predict(xq), m.posterior()
    assert post.inputs.shape == (15, 3)
    np.testing.assert_allclose(post.mean(xq.numpy()), p.mean.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(post.variance(xq.numpy()), p.variance.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(post.variance(xq.numpy(), observed=True), p.observed_variance.numpy(),
                               rtol=0, atol=1e-10)
    if kind == "student_t":
        lik = m.likelihood
        obs = float(lik.noise * lik.deg_free / (lik.deg_free - 2)) * float(m.transform.output_scale) ** 2
        torch.testing.assert_close(p.observed_variance - p.variance, torch.full((30,), obs, dtype=torch.float64))


def test_svgp_trained_with_minibatches_predicts_like_the_exact_gp():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(300, 1, generator=g, dtype=torch.float64) * 6 - 3
    y = torch.sin(2 * x[:, 0]) + 0.1 * torch.randn(300, generator=g, dtype=torch.float64)
    exact = ExactGP(x, y, transform="standardize")
    fit(exact, max_iter=50, progress=False)
    svgp = SVGP(x, y, transform="standardize", num_inducing=25)
    rec = train_minibatch(svgp, epochs=60, batch_size=64, lr=0.03, patience=10)
    assert rec.history[-1] > rec.history[0]
    xq = torch.linspace(-2.8, 2.8, 50, dtype=torch.float64)[:, None]
    pe, ps = exact.eval().predict(xq), svgp.eval().predict(xq)
    assert float((pe.mean - ps.mean).abs().max()) < 0.05
    assert float((pe.observed_variance.sqrt() - ps.observed_variance.sqrt()).abs().max()) < 0.03
    assert float((torch.sin(2 * xq[:, 0]) - ps.mean).pow(2).mean().sqrt()) < 0.06


def test_sparse_student_t_is_robust_to_outliers():
    g = torch.Generator().manual_seed(2)
    n = 600
    x = torch.rand(n, 2, generator=g, dtype=torch.float64) * 4 - 2
    y = _f(x) + 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
    out = torch.rand(n, generator=g) < 0.1
    y[out] += 4.0 * torch.randn(int(out.sum()), generator=g, dtype=torch.float64).sign() * (
        1 + torch.rand(int(out.sum()), generator=g, dtype=torch.float64))
    xt = torch.rand(400, 2, generator=g, dtype=torch.float64) * 3.6 - 1.8
    rmse = {}
    for name, cls in (("gauss", SVGP), ("student", SparseStudentT)):
        m = cls(x, y, transform="standardize", num_inducing=30)
        train_minibatch(m, epochs=25, batch_size=128, lr=0.03, patience=5)
        m.eval()
        rmse[name] = float((m.predict(xt).mean - _f(xt)).pow(2).mean().sqrt())
    assert rmse["student"] < 0.1
    assert rmse["student"] < 0.5 * rmse["gauss"], rmse


def test_inducing_selection():
    x, _ = _data(n=200, d=3)
    a, b = kmeans_inducing(x, 12, seed=3), kmeans_inducing(x, 12, seed=3)
    torch.testing.assert_close(a, b)
    assert a.shape == (12, 3)
    # every k-means centre is the mean of its cluster
    lab = torch.cdist(x, a).argmin(1)
    for j in range(12):
        torch.testing.assert_close(a[j], x[lab == j].mean(0), atol=1e-8, rtol=0)
    k = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()).double()
    Z = greedy_inducing(x, 10, k)
    assert Z.shape == (10, 3)
    # greedy picks distinct training points, the first the one of largest prior variance (ties: index 0)
    rows = [int(((x - z).abs().sum(1) == 0).nonzero()[0]) for z in Z]
    assert len(set(rows)) == 10
    # duplicated inputs: greedy stops once the remaining conditional variance vanishes
    x2 = torch.cat([x[:3], x[:3]])
    assert greedy_inducing(x2, 6, k).shape[0] == 3
    assert select_inducing(x, 7, "random").shape == (7, 3)


def test_bad_input_raises_clear_errors():
    x, y = _data()
    with pytest.raises(ValueError, match="method"):
        SparseGP(x, y, method="dtc")
    with pytest.raises(ValueError, match="inducing_points"):
        SparseGP(x, y, inducing_points=torch.zeros(5, 3))
    with pytest.raises(ValueError, match="num_inducing"):
        SparseGP(x, y, num_inducing=0)
    with pytest.raises(ValueError, match="inducing_method"):
        SVGP(x, y, inducing_method="sobol")
    with pytest.raises(ValueError, match="GaussianLikelihood"):
        SparseGP(x, y, likelihood=StudentTLikelihood())
    with pytest.raises(ValueError, match="StudentTLikelihood"):
        SparseStudentT(x, y, likelihood=GaussianLikelihood())
    with pytest.raises(ValueError, match="train_y"):
        SVGP(x, y[:-2])
    with pytest.raises(ValueError, match="batch_size"):
        train_minibatch(SVGP(x, y, num_inducing=5), batch_size=0)
    m = SparseGP(x, y, num_inducing=5).eval()
    with pytest.raises(ValueError, match=r"\(q, 2\)"):
        m.predict(torch.zeros(4))
    with pytest.raises(ValueError, match="num_inducing"):
        kmeans_inducing(x, 1000)
