"""CasADi export of frozen posteriors: equals the numpy posterior, differentiates, generates code."""

import casadi as ca
import numpy as np
import pytest
import torch

from lmpcc.export import TorchCallback, closed_form, linearised, stack_closed_form
from lmpcc.models.posterior import Posterior, stationary_spec


def _posterior(kind="matern52", d=3, M=25, seed=0, indefinite=False):
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(M, d))
    spec = stationary_spec(kind, rng.uniform(0.5, 2.0, d), 1.7)
    from lmpcc.models.posterior import kernel_matrix

    K = kernel_matrix(spec, U, U)
    C = np.linalg.inv(K + 0.3 * np.eye(M))
    if indefinite:
        C = C - 0.05 * np.diag(rng.uniform(size=M))
    return Posterior(
        inputs=U,
        a=rng.normal(size=M),
        C=C,
        kernel=spec,
        mean_constant=0.2,
        observation_variance=0.3,
        input_shift=rng.normal(size=d),
        input_scale=rng.uniform(0.5, 3.0, d),
        output_shift=-1.0,
        output_scale=250.0,
    )


@pytest.mark.parametrize("kind", ["rbf", "matern12", "matern32", "matern52"])
@pytest.mark.parametrize("sym", ["SX", "MX"])
def test_closed_form_equals_numpy_posterior(kind, sym):
    post = _posterior(kind)
    f = closed_form(post, kind=sym)
    Z = np.random.default_rng(1).normal(size=(10, 3)) * post.input_scale + post.input_shift
    Z = np.vstack([Z, post.inputs[:2] * post.input_scale + post.input_shift])  # exactly at training inputs
    for z in Z:
        mu, var = f(z)
        assert float(mu) == pytest.approx(post.mean(z)[0], rel=1e-10, abs=1e-10)
        assert float(var) == pytest.approx(post.variance(z, observed=True)[0], rel=1e-8, abs=1e-6)


def test_gradient_finite_at_training_input_and_matches_fd():
    post = _posterior("matern52")
    f = closed_form(post)
    z = ca.SX.sym("z", 3)
    mu, var = f(z)
    g = ca.Function("g", [z], [ca.jacobian(ca.vertcat(mu, var), z)])
    z0 = post.inputs[0] * post.input_scale + post.input_shift
    J = np.array(g(z0))
    assert np.all(np.isfinite(J))
    z1 = z0 + 0.1
    J1 = np.array(g(z1))
    h = 1e-6
    fd = np.column_stack(
        [
            (np.array(ca.vertcat(*f(z1 + h * e))) - np.array(ca.vertcat(*f(z1 - h * e)))).ravel() / (2 * h)
            for e in np.eye(3)
        ]
    )
    np.testing.assert_allclose(J1, fd, rtol=1e-5, atol=1e-6)


def test_stack_and_linearised_model():
    posts = {"dFyF": _posterior(seed=1), "dFyR": _posterior(seed=2), "dr": _posterior(seed=3, d=2)}
    f = stack_closed_form(posts, feature_maps=[[0, 1, 2], [0, 1, 2], [0, 3]])
    assert f.size1_in(0) == 4 and f.size1_out(0) == 3
    z0 = np.array([0.1, -0.2, 0.3, 0.5])
    mu, var = (np.array(v).ravel() for v in f(z0))
    assert mu[2] == pytest.approx(posts["dr"].mean(z0[[0, 3]])[0], rel=1e-10)
    lin = linearised(f)
    p = lin.parameters(z0)[0]
    z = ca.SX.sym("z", 4)
    P = ca.SX.sym("p", lin.n_params)
    m_lin, v_lin = lin.symbolic(z, P)
    flin = ca.Function("flin", [z, P], [m_lin, v_lin])
    m0, v0 = (np.array(v).ravel() for v in flin(z0, p))
    np.testing.assert_allclose(m0, mu, rtol=1e-12)
    np.testing.assert_allclose(v0, var, rtol=1e-12)
    dz = 1e-4 * np.array([1.0, -2.0, 0.5, 1.0])
    m1 = np.array(flin(z0 + dz, p)[0]).ravel()
    exact1 = np.array(f(z0 + dz)[0]).ravel()
    np.testing.assert_allclose(m1, exact1, rtol=1e-6, atol=1e-6)


def test_closed_form_generates_c_code(tmp_path):
    post = _posterior(M=8)
    f = closed_form(post, name="gp_mean_var")
    cg = ca.CodeGenerator("gp_export.c")
    cg.add(f)
    path = cg.generate(str(tmp_path) + "/")
    text = open(path).read()
    assert "gp_mean_var" in text and "exp(" in text


def test_indefinite_variance_floors_smoothly_nonnegative():
    post = _posterior(indefinite=True)
    f = closed_form(post, observed=False)
    Z = np.random.default_rng(5).normal(size=(50, 3)) * post.input_scale + post.input_shift
    v = np.array([float(f(z)[1]) for z in Z])
    assert np.all(v >= 0)


def test_torch_callback_value_and_jacobian():
    W = torch.tensor([[1.0, -2.0, 0.5], [0.3, 0.1, -1.0]], dtype=torch.float64)

    def fn(z):
        return torch.tanh(W @ z)

    cb = TorchCallback("tcb", fn, 3, 2)
    z = ca.MX.sym("z", 3)
    J = ca.Function("J", [z], [ca.jacobian(cb(z), z)])
    z0 = np.array([0.2, -0.1, 0.4])
    np.testing.assert_allclose(np.array(cb(z0)).ravel(), np.tanh(W.numpy() @ z0), rtol=1e-12)
    expected = (1 - np.tanh(W.numpy() @ z0) ** 2)[:, None] * W.numpy()
    np.testing.assert_allclose(np.array(J(z0)), expected, rtol=1e-10)


def test_bad_input_errors():
    post = _posterior()
    with pytest.raises(ValueError, match="kind"):
        closed_form(post, kind="XX")
    with pytest.raises(ValueError, match="different input dimensions"):
        stack_closed_form([_posterior(d=2), _posterior(d=3)])
    lin = linearised(closed_form(post))
    with pytest.raises(ValueError, match="features"):
        lin.parameters(np.zeros(5))
