"""Any gpytorch kernel tree of the registry reaches the CasADi export and equals torch's predict.

200 random trees (depth <= 3, random active_dims, every supported class) on small random data: the frozen
forms equal gpytorch's kernel values, the CasADi closed form equals ``predict`` (mean and variance, 1e-9
relative), the linearised export matches to first order, and code generation compiles for a composite.
"""

from __future__ import annotations

import shutil
import subprocess

import casadi as ca
import gpytorch
import numpy as np
import pytest
import torch

from lmpcc.export import closed_form, linearised
from lmpcc.models import ExactGP, GaussianLikelihood, LaplaceGP, SparseGP, StudentTLikelihood, kernel_spec
from lmpcc.models.kernel_forms import supported_kernels
from lmpcc.models.posterior import Posterior, kernel_diag, kernel_matrix

K = gpytorch.kernels
LEAVES = ("RBFKernel", "MaternKernel", "RQKernel", "PeriodicKernel", "LinearKernel", "PolynomialKernel",
          "ConstantKernel")
D = 3


def _set(module, **values):
    with torch.no_grad():
        for k, v in values.items():
            setattr(module, k, torch.as_tensor(v, dtype=torch.float64))


def _leaf(rng, width, name):
    dims = None
    if rng.random() < 0.6:
        size = int(rng.integers(1, width + 1))
        dims = tuple(int(i) for i in rng.permutation(width)[:size])
    n = width if dims is None else len(dims)
    kw = {} if dims is None else {"active_dims": dims}
    ard = n if rng.random() < 0.7 else None
    u = lambda lo, hi, k=1: rng.uniform(lo, hi, k)  # noqa: E731
    if name == "RBFKernel":
        k = K.RBFKernel(ard_num_dims=ard, **kw)
        _set(k, lengthscale=u(0.5, 2.0, ard or 1))
    elif name == "MaternKernel":
        k = K.MaternKernel(nu=float(rng.choice([0.5, 1.5, 2.5])), ard_num_dims=ard, **kw)
        _set(k, lengthscale=u(0.5, 2.0, ard or 1))
    elif name == "RQKernel":
        k = K.RQKernel(ard_num_dims=ard, **kw)
        _set(k, lengthscale=u(0.5, 2.0, ard or 1), alpha=u(0.3, 3.0))
    elif name == "PeriodicKernel":
        k = K.PeriodicKernel(**({} if ard is None else {"ard_num_dims": ard}), **kw)
        _set(k, lengthscale=u(0.5, 2.0, ard or 1), period_length=u(1.0, 3.0, ard or 1))
    elif name == "LinearKernel":
        k = K.LinearKernel(ard_num_dims=ard, **kw)
        _set(k, variance=u(0.2, 1.0, ard or 1))
    elif name == "PolynomialKernel":
        k = K.PolynomialKernel(power=int(rng.integers(1, 4)), **kw)
        _set(k, offset=u(0.5, 1.5))
    else:
        k = K.ConstantKernel(**kw)
        _set(k, constant=u(0.2, 1.0))
    return k


def random_tree(rng, width=D, depth=3, leaves=None):
    """A random kernel tree over ``width`` input columns; ``leaves`` collects the leaf class names."""
    leaves = leaves if leaves is not None else []
    if depth == 0 or rng.random() < 0.3:
        name = LEAVES[int(rng.integers(len(LEAVES)))]
        leaves.append(name)
        return _leaf(rng, width, name)
    kind = rng.choice(["scale", "add", "prod"])
    if kind == "scale":
        k = K.ScaleKernel(random_tree(rng, width, depth - 1, leaves))
        _set(k, outputscale=rng.uniform(0.5, 2.0))
        return k
    own = None
    if rng.random() < 0.3 and width > 1:  # active_dims on the composite itself
        own = tuple(int(i) for i in rng.permutation(width)[: int(rng.integers(1, width + 1))])
    sub = width if own is None else len(own)
    kids = [random_tree(rng, sub, depth - 1, leaves) for _ in range(int(rng.integers(2, 4)))]
    k = K.AdditiveKernel(*kids) if kind == "add" else K.ProductKernel(*kids)
    if own is not None:
        k.active_dims = torch.tensor(own, dtype=torch.long)
    return k


def _mean(rng):
    c = rng.integers(3)
    if c == 0:
        return gpytorch.means.ZeroMean()
    if c == 1:
        m = gpytorch.means.ConstantMean()
        _set(m, constant=rng.normal())
        return m
    m = gpytorch.means.LinearMean(D)
    with torch.no_grad():
        m.weights.copy_(torch.as_tensor(rng.normal(size=(D, 1))))
        m.bias.copy_(torch.as_tensor(rng.normal(size=1)))
    return m


def _data(rng, n=14):
    x = torch.as_tensor(rng.uniform(-2, 2, (n, D)))
    y = torch.sin(x[:, 0]) + 0.5 * x[:, 1] * x[:, 2] + 0.1 * torch.as_tensor(rng.normal(size=n))
    xq = torch.as_tensor(rng.uniform(-2.5, 2.5, (4, D)))
    return x, y, xq


def _model(i, rng, kernel, mean, x, y):
    if i % 10 == 3:
        return LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=4.0, noise=0.05), covar_module=kernel,
                         mean_module=mean, transform="standardize")
    if i % 10 == 7:
        return SparseGP(x, y, likelihood=GaussianLikelihood(noise=0.05), covar_module=kernel, mean_module=mean,
                        transform="standardize", num_inducing=8, inducing_method="random", seed=i)
    return ExactGP(x, y, likelihood=GaussianLikelihood(noise=0.05), covar_module=kernel, mean_module=mean,
                   transform="standardize")


def _close(got, ref, rtol, scale):
    """|got - ref| <= rtol |ref| + 1e-13 scale (scale: the size of the terms that cancel)."""
    got, ref = np.asarray(got, float), np.asarray(ref, float)
    return np.all(np.abs(got - ref) <= rtol * np.abs(ref) + 1e-13 * scale)


def test_200_random_kernel_trees_export_equals_predict():
    rng = np.random.default_rng(2026)
    seen: set[str] = set()
    worst = {"mean": 0.0, "var": 0.0}
    for i in range(200):
        leaves: list[str] = []
        kernel = random_tree(rng, leaves=leaves).double()
        seen.update(leaves)
        seen.update(type(m).__name__ for m in kernel.modules() if isinstance(m, gpytorch.kernels.Kernel))
        x, y, xq = _data(rng)
        model = _model(i, rng, kernel, _mean(rng).double(), x, y)
        model.eval()
        pred = model.predict(xq)
        post = model.posterior()
        spec = post.kernel
        # the registry's forms equal gpytorch's own kernel evaluation (cross terms at distinct points, diagonal)
        zs = model.transform.transform_inputs(xq).numpy()
        U = post.inputs
        with torch.no_grad():
            ref = kernel(torch.as_tensor(U), torch.as_tensor(zs)).to_dense().numpy()
            ref_diag = kernel(torch.as_tensor(zs), diag=True).reshape(-1).numpy()
        tol = 1e-9 * max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(kernel_matrix(spec, U, zs), ref, rtol=1e-9, atol=tol, err_msg=str(spec))
        np.testing.assert_allclose(kernel_diag(spec, zs), ref_diag, rtol=1e-9, atol=tol, err_msg=str(spec))
        # the CasADi closed form equals torch's predict: mean and (latent and observed) variance
        f_obs = closed_form(post)
        f_lat = closed_form(post, observed=False, floor_eps=1e-30)
        out = np.array([[float(v) for v in f_obs(z)] + [float(f_lat(z)[1])] for z in xq.numpy()])
        s2 = post.output_scale**2 * float(np.abs(kernel_diag(spec, zs)).max())
        ok_m = _close(out[:, 0], pred.mean.numpy(), 1e-9, post.output_scale * (1.0 + np.abs(post.a).sum()))
        ok_v = _close(out[:, 1], pred.observed_variance.numpy(), 1e-9, s2)
        ok_l = _close(out[:, 2], pred.variance.numpy(), 1e-9, s2)
        assert ok_m and ok_v and ok_l, (i, str(spec), out, pred)
        rel = lambda a, b: float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))  # noqa: E731
        worst["mean"] = max(worst["mean"], rel(out[:, 0], pred.mean.numpy()))
        worst["var"] = max(worst["var"], rel(out[:, 1], pred.observed_variance.numpy()))
        # the numpy posterior too
        np.testing.assert_allclose(post.mean(xq.numpy()), pred.mean.numpy(), rtol=1e-9, atol=1e-12)
        # the frozen state round-trips (JSON-ready)
        back = Posterior.from_state(post.to_state())
        np.testing.assert_array_equal(back.mean(xq.numpy()), post.mean(xq.numpy()))
        if i % 10 == 0:
            _check_linearised(f_obs, model, xq.numpy()[0])
    assert set(supported_kernels()) <= seen, sorted(set(supported_kernels()) - seen)
    assert {"MaternKernel"} <= seen
    print(f"worst relative difference CasADi vs predict: mean {worst['mean']:.2e}, variance {worst['var']:.2e}")


def _check_linearised(f, model, z0):
    """Linearised export: value at z0 equals predict, the Jacobian equals predict's finite differences."""
    lin = linearised(f)
    p = lin.parameters(z0)[0]
    d = z0.size
    parts = lin.split(p)
    pred0 = model.predict(torch.as_tensor(z0[None, :]))
    assert parts["mean"][0] == pytest.approx(float(pred0.mean[0]), rel=1e-9, abs=1e-12)
    assert np.exp(parts["log_var"][0]) == pytest.approx(float(pred0.observed_variance[0]), rel=1e-9, abs=1e-12)
    J = parts["mean_jac"][0]
    assert J.shape == (d,)
    h = 1e-5
    fd = np.array([
        (float(model.predict(torch.as_tensor((z0 + h * e)[None, :])).mean[0])
         - float(model.predict(torch.as_tensor((z0 - h * e)[None, :])).mean[0])) / (2 * h)
        for e in np.eye(d)
    ])
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-6 * (1.0 + np.abs(fd).max()))
    # first order: the affine model's error at z0 + t v shrinks like t^2
    z, P = ca.SX.sym("z", d), ca.SX.sym("p", lin.n_params)
    flin = ca.Function("flin", [z, P], list(lin.symbolic(z, P)))
    v = np.array([0.3, -0.2, 0.25])
    errs = []
    for t in (1e-2, 5e-3):
        exact = float(model.predict(torch.as_tensor((z0 + t * v)[None, :])).mean[0])
        errs.append(abs(float(flin(z0 + t * v, p)[0]) - exact))
    assert errs[1] <= 0.3 * errs[0] + 1e-10


def test_composite_kernel_code_generation_compiles(tmp_path):
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(1)
    x, y, _ = _data(rng, n=10)
    k = (K.ScaleKernel(K.MaternKernel(nu=2.5, ard_num_dims=2, active_dims=[0, 2]))
         + K.ScaleKernel(K.LinearKernel(active_dims=[1]))
         + K.ScaleKernel(K.RBFKernel(active_dims=[0]) * K.PeriodicKernel(active_dims=[1])))
    model = ExactGP(x, y, covar_module=k.double(), transform="standardize").eval()
    f = closed_form(model.posterior(), name="composite_gp")
    cg = ca.CodeGenerator("composite_gp.c", {"with_header": True})
    cg.add(f)
    src = cg.generate(str(tmp_path) + "/")
    lib = tmp_path / "composite_gp.so"
    res = subprocess.run([cc, "-shared", "-fPIC", "-O1", src, "-o", str(lib), "-lm"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    compiled = ca.external("composite_gp", str(lib))
    z = np.array([0.3, -0.4, 1.1])
    np.testing.assert_allclose(np.array(compiled(z)[0]).ravel(), np.array(f(z)[0]).ravel(), rtol=1e-14)
    np.testing.assert_allclose(float(compiled(z)[0]), float(model.predict(torch.as_tensor(z[None, :])).mean[0]),
                               rtol=1e-9)


def test_unsupported_class_is_named_with_the_supported_ones():
    k = K.ScaleKernel(K.RBFKernel() + K.SpectralMixtureKernel(num_mixtures=2, ard_num_dims=D))
    with pytest.raises(ValueError, match=r"SpectralMixtureKernel \(at covar_module.base_kernel.1\) is unsupported.*"
                                         r"supported are RBFKernel, MaternKernel"):
        kernel_spec(k, D)

    class MyRBF(K.RBFKernel):  # a subclass may change the formula: refused
        pass

    with pytest.raises(ValueError, match="MyRBF"):
        kernel_spec(MyRBF(), D)
    with pytest.raises(ValueError, match="active_dims"):
        kernel_spec(K.LinearKernel(active_dims=[5]), D)


def test_composite_training_falls_back_to_gpytorch_with_the_same_evidence_and_gradient():
    """The fast Gram path (one scaled stationary kernel) and gpytorch's evaluation (any composite) agree."""
    from lmpcc.models.kernels import StationaryGram

    rng = np.random.default_rng(3)
    x, y, _ = _data(rng, n=40)
    y[::7] += 2.0  # outliers: negative W in the Laplace mode

    def kernel(wrap):
        base = K.MaternKernel(nu=2.5, ard_num_dims=D, active_dims=(0, 1, 2) if wrap == "dims" else None)
        k = K.ScaleKernel(base)
        _set(base, lengthscale=[0.7, 1.1, 1.6])
        _set(k, outputscale=1.3)
        return K.AdditiveKernel(k) if wrap == "sum" else k

    out = {}
    for wrap in ("plain", "sum", "dims"):
        m = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=4.0, noise=0.05), covar_module=kernel(wrap),
                      transform="standardize")
        assert StationaryGram.supports(m.covar_module, x) == (wrap == "plain")
        lml = m.log_marginal_likelihood()
        params = [p for _, p in sorted(m.named_parameters(), key=lambda t: t[0].split(".")[-1])]
        grads = torch.autograd.grad(lml, params)
        out[wrap] = (float(lml), torch.cat([g.reshape(-1) for g in grads]))
    for wrap in ("sum", "dims"):
        assert out[wrap][0] == pytest.approx(out["plain"][0], rel=1e-12)
        torch.testing.assert_close(out[wrap][1], out["plain"][1], rtol=1e-9, atol=1e-10)


def test_composite_models_save_and_load(tmp_path):
    from lmpcc.models import load, save

    rng = np.random.default_rng(11)
    for i in range(12):
        kernel = random_tree(rng).double()
        x, y, xq = _data(rng)
        model = _model(i, rng, kernel, _mean(rng).double(), x, y).eval()
        save(model, tmp_path / f"m{i}.pt")
        back = load(tmp_path / f"m{i}.pt")
        assert str(back.posterior().kernel) == str(model.posterior().kernel)
        p, q = model.predict(xq), back.predict(xq)
        torch.testing.assert_close(q.mean, p.mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(q.variance, p.variance, rtol=1e-10, atol=1e-12)


def test_posterior_files_of_the_single_kernel_format_still_load():
    rng = np.random.default_rng(5)
    U = rng.normal(size=(6, 2))
    state = {"inputs": U, "a": rng.normal(size=6), "C": np.eye(6) * 0.1,
             "kernel": {"kind": "matern52", "lengthscale": [0.7, 1.3], "outputscale": 1.7}}
    post = Posterior.from_state(state)
    assert post.kernel.kind == "matern52" and str(post.kernel) == "Scale(Matern(nu=2.5))"
    d2 = (((U[:, None, :] - U[None, :1, :]) / [0.7, 1.3]) ** 2).sum(-1)
    r = np.sqrt(d2 + 1e-12)  # the floor under the square root (CasADi derivatives at r = 0)
    ref = 1.7 * (1 + np.sqrt(5) * r + 5 / 3 * d2) * np.exp(-np.sqrt(5) * r)
    np.testing.assert_allclose(kernel_matrix(post.kernel, U, U[:1]), ref, rtol=1e-12)
