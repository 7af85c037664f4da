"""save/load: exact round trips for every model kind, safe loading, typed errors on bad files."""

import gpytorch
import pytest
import torch

from lmpcc.models.exact_gp import ExactGP
from lmpcc.models.fit import fit
from lmpcc.models.laplace_gp import LaplaceGP
from lmpcc.models.likelihoods import StudentTLikelihood
from lmpcc.models.multi_output import IndependentMultiOutput
from lmpcc.models.persistence import (
    CorruptModelFileError,
    ModelFileError,
    ModelMismatchError,
    load,
    save,
)
from lmpcc.models.sparse import SVGP, SparseGP, train_minibatch
from lmpcc.models.sparse_student_t import SparseStudentT
from lmpcc.models.student_t_process import StudentTProcess


def _data(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=torch.float64) * 3
    y = 10 * torch.sin(2 * x[:, 0]) + x[:, 1] + 0.2 * torch.randn(n, generator=g, dtype=torch.float64)
    y[5] += 30.0
    return x, y


def _build(kind, x, y):
    if kind == "laplace":
        lik = StudentTLikelihood(deg_free=3.5, min_deg_free=2.5)
        return LaplaceGP(x, y, likelihood=lik, mean_module=gpytorch.means.ConstantMean(), transform="standardize")
    if kind == "exact":
        rbf = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())
        return ExactGP(x, y, covar_module=rbf, transform="standardize")
    if kind == "stp":
        return StudentTProcess(x, y, transform="standardize", learn_nu=False, nu=3.0)
    if kind == "fitc":
        return SparseGP(x, y, method="fitc", num_inducing=8, transform="standardize", learn_inducing=False)
    if kind == "svgp":
        return SVGP(x, y, num_inducing=8, transform="standardize")
    if kind == "sparse_t":
        return SparseStudentT(x, y, num_inducing=8, transform="standardize")
    raise AssertionError(kind)


KINDS = ["laplace", "exact", "stp", "fitc", "svgp", "sparse_t"]


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip_reproduces_predictions_exactly(kind, tmp_path):
    x, y = _data()
    model = _build(kind, x, y)
    if kind in ("svgp", "sparse_t"):
        train_minibatch(model, epochs=3, batch_size=16)
    else:
        fit(model, max_iter=8, progress=False)
    model.eval()
    xq = torch.rand(15, 2, dtype=torch.float64) * 3
    p = model.predict(xq)
    path = save(model, tmp_path / "m.pt")
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves no temporary behind
    loaded = load(path, expected=type(model))
    assert type(loaded) is type(model) and not loaded.training
    q = loaded.predict(xq)
    for a, b in ((p.mean, q.mean), (p.variance, q.variance), (p.observed_variance, q.observed_variance)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # trainability and constraints survive (so training can continue where it stopped)
    assert [n for n, t in model.named_parameters() if t.requires_grad] == \
        [n for n, t in loaded.named_parameters() if t.requires_grad]
    if kind == "laplace":
        lo = float(model.likelihood.raw_deg_free_constraint.lower_bound)
        assert 2.5 <= lo < 2.51
        assert float(loaded.likelihood.raw_deg_free_constraint.lower_bound) == pytest.approx(lo, rel=1e-7)
    torch.testing.assert_close(loaded.log_marginal_likelihood().detach(), model.log_marginal_likelihood().detach())
    # the posterior (export form) is the same too
    assert (loaded.posterior().a == model.posterior().a).all()


def test_multi_output_round_trip(tmp_path):
    x, y = _data()
    Y = torch.stack([y, 0.01 * y, -y + 3], 1)
    mo = IndependentMultiOutput.from_data(x, Y, factory=lambda a, b: ExactGP(a, b, transform="standardize"))
    mo.fit(max_iter=5, progress=False)
    mo.eval()
    save(mo, tmp_path / "mo.pt")
    back = load(tmp_path / "mo.pt", expected=IndependentMultiOutput)
    assert back.names == ["dFyF", "dFyR", "dr"]
    xq = torch.rand(6, 2, dtype=torch.float64)
    for name in back.names:
        torch.testing.assert_close(back.predict(xq)[name].mean, mo.predict(xq)[name].mean, rtol=0, atol=0)


def test_corrupt_truncated_and_mismatched_files_raise_typed_errors(tmp_path):
    x, y = _data()
    model = _build("stp", x, y)
    good = save(model, tmp_path / "good.pt")
    raw = good.read_bytes()
    # truncated
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CorruptModelFileError, match="unreadable"):
        load(tmp_path / "trunc.pt")
    # garbage
    (tmp_path / "junk.pt").write_bytes(b"not a model at all" * 10)
    with pytest.raises(CorruptModelFileError):
        load(tmp_path / "junk.pt")
    # altered numbers inside an intact container: caught by the digest
    payload = torch.load(good, weights_only=True)
    payload["body"]["model"]["state"]["raw_noise"] += 1.0
    torch.save(payload, tmp_path / "altered.pt")
    with pytest.raises(CorruptModelFileError, match="digest"):
        load(tmp_path / "altered.pt")
    # consistent digest but missing keys / wrong shapes / unknown class (a hand-made or foreign file)
    from lmpcc.models.persistence import _digest

    def write(body, name):
        torch.save({"body": body, "digest": _digest(body)}, tmp_path / name)
        return tmp_path / name

    body = torch.load(good, weights_only=True)["body"]
    b1 = {**body, "model": {k: v for k, v in body["model"].items() if k != "state"}}
    with pytest.raises(CorruptModelFileError, match="lacks the keys"):
        load(write(b1, "missing.pt"))
    st = dict(body["model"]["state"])
    st["covar_module.base_kernel.raw_lengthscale"] = torch.zeros(1, 3, dtype=torch.float64)
    b2 = {**body, "model": {**body["model"], "state": st}}
    with pytest.raises(CorruptModelFileError, match="shapes"):
        load(write(b2, "shape.pt"))
    st = dict(body["model"]["state"])
    st.pop("raw_nu")
    b3 = {**body, "model": {**body["model"], "state": st}}
    with pytest.raises(CorruptModelFileError, match="missing keys"):
        load(write(b3, "state.pt"))
    b4 = {**body, "model": {**body["model"], "class": "MysteryGP"}}
    with pytest.raises(ModelMismatchError, match="MysteryGP"):
        load(write(b4, "class.pt"))
    with pytest.raises(ModelMismatchError, match="not a LaplaceGP"):
        load(good, expected=LaplaceGP)
    with pytest.raises(ModelFileError):
        load(write({**body, "format_version": 99}, "version.pt"))
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "absent.pt")
    # only plain data is read back: a pickled object is refused by weights_only loading
    torch.save({"body": model, "digest": ""}, tmp_path / "pickled.pt")
    with pytest.raises(CorruptModelFileError):
        load(tmp_path / "pickled.pt")


def test_unsupported_models_are_refused_before_writing(tmp_path):
    x, y = _data()
    lin = gpytorch.kernels.CosineKernel()
    model = ExactGP(x, y, covar_module=lin)
    with pytest.raises(ValueError, match="CosineKernel"):
        save(model, tmp_path / "lin.pt")
    assert not (tmp_path / "lin.pt").exists()
    with pytest.raises(ValueError, match="not supported"):
        save(torch.nn.Linear(2, 1), tmp_path / "nn.pt")
