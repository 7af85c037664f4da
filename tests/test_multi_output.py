"""IndependentMultiOutput: one model per output, trained together, per-output predictions/posteriors."""

import numpy as np
import pytest
import torch

from lmpcc.models.exact_gp import ExactGP
from lmpcc.models.laplace_gp import LaplaceGP
from lmpcc.models.likelihoods import StudentTLikelihood
from lmpcc.models.multi_output import IndependentMultiOutput
from lmpcc.models.sparse import SVGP, train_minibatch
from lmpcc.models.student_t_process import StudentTProcess


def _data(n=40):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1
    Y = torch.stack([2000 * torch.sin(3 * x[:, 0]), 500 * x[:, 1] ** 2, 0.1 * torch.cos(2 * x[:, 2])], 1)
    return x, Y + 0.01 * Y.std(0) * torch.randn(n, 3, generator=g, dtype=torch.float64)


def test_one_model_per_output_with_own_hyperparameters():
    x, Y = _data()
    mo = IndependentMultiOutput.from_data(
        x, Y, factory=lambda a, b: LaplaceGP(a, b, likelihood=StudentTLikelihood(), transform="standardize"))
    assert mo.names == ["dFyF", "dFyR", "dr"] and len(mo) == 3
    lml0 = float(mo.log_marginal_likelihood())
    records = mo.fit(max_iter=25, progress=False)
    assert list(records) == mo.names
    assert all(r.best_value > -np.inf for r in records.values())
    assert float(mo.log_marginal_likelihood()) > lml0
    assert float(mo.log_marginal_likelihood()) == pytest.approx(sum(r.best_value for r in records.values()), rel=1e-6)
    ls = [m.covar_module.base_kernel.lengthscale.detach() for _, m in mo.items()]
    assert not torch.allclose(ls[0], ls[1]) and not torch.allclose(ls[1], ls[2])
    mo.eval()
    xq = torch.rand(20, 3, dtype=torch.float64) * 2 - 1
    preds = mo.predict(xq)
    for j, name in enumerate(mo.names):
        single = mo[name].predict(xq)
        torch.testing.assert_close(preds[name].mean, single.mean)
        err = (preds[name].mean - Y.new_tensor(0)).abs().mean()
        assert torch.isfinite(err)
    stacked = mo.predict_stacked(xq)
    assert stacked.mean.shape == (20, 3)
    torch.testing.assert_close(stacked.variance[:, 2], preds["dr"].variance)
    posts = mo.posterior()
    assert list(posts) == mo.names
    for name, post in posts.items():
        assert post.meta["output"] == name
        np.testing.assert_allclose(post.mean(xq.numpy()), preds[name].mean.numpy(), rtol=1e-9, atol=1e-10 * float(Y.abs().max()))
    # each output fits its own scale: dFyF in thousands, dr in tenths
    assert float(preds["dFyF"].mean.abs().max()) > 100 and float(preds["dr"].mean.abs().max()) < 1


def test_mixed_model_classes_and_trainers():
    x, Y = _data(60)
    mo = IndependentMultiOutput({
        "dFyF": ExactGP(x, Y[:, 0], transform="standardize"),
        "dFyR": StudentTProcess(x, Y[:, 1], transform="standardize"),
        "dr": SVGP(x, Y[:, 2], transform="standardize", num_inducing=10),
    })
    recs = mo.fit(trainer={"dr": lambda m, **kw: train_minibatch(m, epochs=3, batch_size=20)}, max_iter=5, progress=False)
    assert recs["dr"].optimizer == "adam-minibatch" and recs["dFyF"].optimizer == "lbfgs"
    out = mo.eval().predict(x[:4])
    assert set(out) == {"dFyF", "dFyR", "dr"}


def test_bad_configurations_raise():
    x, Y = _data()
    m = ExactGP(x, Y[:, 0])
    with pytest.raises(ValueError, match="names"):
        IndependentMultiOutput([m, m])
    with pytest.raises(ValueError, match="not unique"):
        IndependentMultiOutput([m, m], names=["a", "a"])
    with pytest.raises(ValueError, match="invalid"):
        IndependentMultiOutput([m], names=["bad name"])
    with pytest.raises(ValueError, match="reserved"):
        IndependentMultiOutput([m], names=["train"])
    with pytest.raises(ValueError, match="input dimensions"):
        IndependentMultiOutput({"a": m, "b": ExactGP(x[:, :2], Y[:, 1])})
    with pytest.raises(ValueError, match="ProbabilisticModel"):
        IndependentMultiOutput({"a": torch.nn.Linear(2, 1)})
    with pytest.raises(ValueError, match="columns"):
        IndependentMultiOutput.from_data(x, Y, names=["a", "b"])
    with pytest.raises(ValueError, match=r"\(n, k\)"):
        IndependentMultiOutput.from_data(x, Y[:, 0])
    mo = IndependentMultiOutput({"a": m})
    with pytest.raises(KeyError, match="outputs are"):
        mo["b"]
