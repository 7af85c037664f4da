"""Hyperparameter training: fit() with L-BFGS and Adam, non-finite objectives, restarts, and Neal's data."""

import math
import warnings

import pytest
import torch

from lmpcc.models import ExactGP, FitRecord, LaplaceGP, StudentTLikelihood, fit
from lmpcc.models.fit import randomize_hyperparameters

torch.set_default_dtype(torch.float64)


def neal(n, seed):
    """Neal (1997): f = 0.3 + 0.4x + 0.5 sin 2.7x + 1.1/(1 + x^2), x ~ N(0, 1), noise sd 0.1, 5 % outliers sd 1."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 1, generator=g)
    f = 0.3 + 0.4 * x[:, 0] + 0.5 * torch.sin(2.7 * x[:, 0]) + 1.1 / (1 + x[:, 0] ** 2)
    sd = torch.full((n,), 0.1)
    sd[torch.rand(n, generator=g) < 0.05] = 1.0
    return x, f, f + sd * torch.randn(n, generator=g)


def test_trained_stp_beats_trained_exact_gp_on_neals_data():
    x, _, y = neal(100, seed=0)
    xt, ft, _ = neal(500, seed=1000)
    stp = LaplaceGP(x, y, likelihood=StudentTLikelihood(), transform="standardize")
    gp = ExactGP(x, y, transform="standardize")
    l0 = float(stp.log_marginal_likelihood().detach())
    r_stp = fit(stp, progress=False)
    r_gp = fit(gp, progress=False)
    assert isinstance(r_stp, FitRecord) and r_stp.converged and r_gp.converged
    assert r_stp.best_value > l0
    assert r_stp.best_value == pytest.approx(float(stp.log_marginal_likelihood().detach()), rel=1e-9)
    assert stp.diagnostics.converged
    stp.eval()
    gp.eval()
    rmse_stp = float(((stp.predict(xt).mean - ft) ** 2).mean().sqrt())
    rmse_gp = float(((gp.predict(xt).mean - ft) ** 2).mean().sqrt())
    assert rmse_stp < 0.8 * rmse_gp, (rmse_stp, rmse_gp)


class Bowl(torch.nn.Module):
    """lml = -(theta - 3)^2 where theta < 2, else -inf (or NaN): the best finite value lies at the edge."""

    def __init__(self, bad=math.inf, start=0.0):
        super().__init__()
        self.theta = torch.nn.Parameter(torch.tensor([start]))
        self.bad = bad

    def log_marginal_likelihood(self):
        t = self.theta[0]
        if float(t.detach()) >= 2.0:
            return t * 0.0 - self.bad if self.bad == math.inf else t * float("nan")
        return -((t - 3.0) ** 2)


@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
@pytest.mark.parametrize("bad", [math.inf, "nan"])
def test_non_finite_objective_is_rejected(optimizer, bad):
    model = Bowl(bad=math.inf if bad == math.inf else float("nan"))
    rec = fit(model, optimizer=optimizer, max_iter=300, lr=0.5 if optimizer == "adam" else None, progress=False)
    theta = float(model.theta.detach())
    assert theta < 2.0 and theta > 1.9
    assert math.isfinite(rec.best_value) and rec.rejected > 0
    assert all(math.isfinite(v) for v in rec.history)
    assert rec.best_value == pytest.approx(-((theta - 3.0) ** 2))


def test_adam_and_lbfgs_agree_and_early_stopping():
    x, _, y = neal(60, seed=3)
    a = ExactGP(x, y, transform="standardize")
    b = ExactGP(x, y, transform="standardize")
    ra = fit(a, optimizer="lbfgs", progress=False)
    rb = fit(b, optimizer="adam", lr=0.05, max_iter=2000, patience=20, tol=1e-10, progress=False)
    assert rb.converged and rb.iterations < 2000, rb.message
    assert rb.best_value == pytest.approx(ra.best_value, abs=2e-3)
    assert len(rb.history) == rb.iterations and rb.time > 0 and rb.optimizer == "adam"


def test_restarts_keep_the_best_run_and_are_reproducible():
    x, _, y = neal(50, seed=4)
    recs = []
    for _ in range(2):
        m = ExactGP(x, y, transform="standardize")
        recs.append((fit(m, restarts=2, seed=7, progress=False), m))
    rec, m = recs[0]
    assert rec.restarts == 2 and len(rec.restart_values) == 3 and len(rec.histories) == 3
    assert rec.best_value == pytest.approx(max(rec.restart_values))
    assert rec.best_value == pytest.approx(float(m.log_marginal_likelihood().detach()), rel=1e-9)
    assert recs[1][0].restart_values == pytest.approx(rec.restart_values, rel=1e-8)


def test_randomize_respects_constraints():
    x, _, y = neal(20, seed=5)
    m = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=4.0))
    g = torch.Generator().manual_seed(0)
    values = set()
    for _ in range(20):
        randomize_hyperparameters(m, g, spread=3.0)
        nu = float(m.likelihood.deg_free.detach())
        assert nu > 2.0 and float(m.likelihood.noise.detach()) > 0
        values.add(round(nu, 6))
    assert len(values) == 20


def test_fit_argument_validation():
    m = Bowl()
    with pytest.raises(ValueError, match="optimizer"):
        fit(m, optimizer="sgd", progress=False)
    with pytest.raises(ValueError, match="max_iter"):
        fit(m, max_iter=0, progress=False)
    with pytest.raises(ValueError, match="lr"):
        fit(m, lr=-1.0, progress=False)
    with pytest.raises(ValueError, match="restarts"):
        fit(m, restarts=-1, progress=False)
    frozen = Bowl()
    frozen.theta.requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable parameters"):
        fit(frozen, progress=False)
    with pytest.raises(RuntimeError, match="no run reached a finite"):
        fit(Bowl(start=5.0), progress=False)


def test_fit_keeps_train_eval_mode_and_progress_bar_runs():
    x, _, y = neal(30, seed=6)
    m = LaplaceGP(x, y, transform="standardize")
    m.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tqdm may warn about the missing terminal
        rec = fit(m, max_iter=5, progress=True)
    assert not m.training and rec.iterations <= 5


def test_lbfgs_follows_a_lengthscale_running_off_to_infinity():
    """An irrelevant input's lengthscale runs to infinity slowly (LML ~ L - c / l^2): step capping would
    throttle every parameter; the fit must still converge and match scipy's L-BFGS-B on the same objective."""
    import importlib

    import scipy.optimize

    fit_mod = importlib.import_module("lmpcc.models.fit")
    g = torch.Generator().manual_seed(0)
    x = torch.randn(80, 2, generator=g)
    y = torch.sin(2 * x[:, 0]) + 0.1 * torch.randn(80, generator=g)
    y[:4] += 3.0
    ours = LaplaceGP(x, y, transform="standardize")
    rec = fit(ours, progress=False)
    assert rec.converged, rec.message
    ls = ours.covar_module.base_kernel.lengthscale.detach().reshape(-1)
    assert float(ls[1]) > 100 * float(ls[0])  # the second input is irrelevant

    ref = LaplaceGP(x, y, transform="standardize")
    obj = fit_mod._Objective(ref, [p for p in ref.parameters()])

    def fg(v):
        f, grad = obj(torch.from_numpy(v))
        return f, grad.numpy()

    res = scipy.optimize.minimize(fg, obj.get().numpy(), jac=True, method="L-BFGS-B", options={"maxiter": 300})
    assert rec.best_value >= -res.fun - 1e-4
