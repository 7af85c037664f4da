"""MAP-II fits: hyperparameter priors, starts ranked by the log posterior, flags, threads by problem size."""

from __future__ import annotations

import math

import gpytorch
import pytest
import torch

from lmpcc.models import ExactGP, GaussianLikelihood, LaplaceGP, StudentTLikelihood, fit
from lmpcc.models.flags import hyperparameter_flags
from lmpcc.models.priors import HyperPriors, Prior1D, log_prior, resolve_prior


def _outlier_data(n: int = 120, seed: int = 0, frac: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """sin(x) with 0.1 Gaussian noise and a fraction ``frac`` of N(0, 3^2) outliers."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g, dtype=torch.float64) * 6
    y = torch.sin(x[:, 0]) + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)
    k = torch.rand(n, generator=g, dtype=torch.float64) < frac
    y[k] += 3.0 * torch.randn(int(k.sum()), generator=g, dtype=torch.float64)
    return x, y


def test_prior_log_densities_match_scipy():
    stats = pytest.importorskip("scipy.stats")
    v = torch.tensor([0.3, 1.7, 4.0], dtype=torch.float64)
    assert float(Prior1D("lognormal", 0.2, 0.8).log_prob(v)) == pytest.approx(
        stats.lognorm(s=0.8, scale=math.exp(0.2)).logpdf(v.numpy()).sum(), rel=1e-12)
    assert float(Prior1D("gamma", 2.0, 0.1, shift=0.2).log_prob(v)) == pytest.approx(
        stats.gamma(a=2.0, scale=10.0).logpdf(v.numpy() - 0.2).sum(), rel=1e-12)
    w = torch.tensor([0.05, 0.3], dtype=torch.float64)
    assert float(Prior1D("beta", 1.0, 9.0).log_prob(w)) == pytest.approx(stats.beta(1, 9).logpdf(w.numpy()).sum())
    assert float(Prior1D("gamma", 2.0, 0.1).log_prob(torch.tensor([-1.0]))) == -math.inf


def test_prior_settings_are_validated_and_round_trip():
    with pytest.raises(ValueError, match="family"):
        Prior1D("cauchy", 1.0, 1.0)
    with pytest.raises(ValueError, match="b = "):
        Prior1D("gamma", 2.0, -1.0)
    p = HyperPriors(noise=None)
    assert HyperPriors.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError, match="unknown key"):
        HyperPriors.from_dict({"lengthscales": None})
    with pytest.raises(ValueError, match="allowed default, none"):
        resolve_prior("flat")
    assert resolve_prior("none") is None and isinstance(resolve_prior("default"), HyperPriors)


def test_the_default_prior_covers_every_hyperparameter_of_an_stp():
    x, y = _outlier_data(20)
    m = LaplaceGP(x, y, likelihood=StudentTLikelihood(), transform="standardize")
    names = {name.rsplit(".", 1)[-1] for name, _ in HyperPriors().terms(m)}
    assert names == {"outputscale", "noise", "deg_free"}  # lengthscales are flat by default
    with_ls = HyperPriors(lengthscale=Prior1D("lognormal", 0.0, 1.0))
    assert any(name.endswith("lengthscale") for name, _ in with_ls.terms(m))
    # the density of nu is on nu above its lower bound
    nu_term = [lp for name, lp in HyperPriors().terms(m) if name.endswith("deg_free")][0]
    lo = m.likelihood.min_deg_free
    expect = Prior1D("gamma", 2.0, 0.1).log_prob(m.likelihood.deg_free.detach() - lo)
    assert float(nu_term.detach()) == pytest.approx(float(expect))


def test_gpytorch_registered_priors_are_included():
    x, y = _outlier_data(20)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(
        lengthscale_prior=gpytorch.priors.GammaPrior(3.0, 6.0)))
    m = ExactGP(x, y, likelihood=GaussianLikelihood(), covar_module=kernel, transform="standardize")
    expect = gpytorch.priors.GammaPrior(3.0, 6.0).log_prob(kernel.base_kernel.lengthscale).sum()
    assert float(log_prior(m, None)) == pytest.approx(float(expect))


def test_priors_keep_nu_off_its_bound_where_ml2_collapses():
    for seed in (0, 1):
        x, y = _outlier_data(seed=seed)
        fits = {}
        for prior in (None, "default"):
            m = LaplaceGP(x, y, likelihood=StudentTLikelihood(), transform="standardize")
            rec = fit(m, max_iter=100, progress=False, prior=prior)
            fits[prior] = (m, rec)
        ml2, _ = fits[None]
        map2, rec = fits["default"]
        assert "deg_free_at_bound" in hyperparameter_flags(ml2)
        assert "deg_free_at_bound" not in hyperparameter_flags(map2)
        assert float(map2.likelihood.deg_free) > float(ml2.likelihood.deg_free) + 0.05
        # the record splits the objective into evidence and prior
        assert rec.best_value == pytest.approx(rec.log_marginal_likelihood + rec.log_prior, rel=1e-9, abs=1e-9)
        assert rec.prior == HyperPriors().to_dict()


def test_restarts_keep_the_best_log_posterior():
    x, y = _outlier_data(60)
    m = LaplaceGP(x, y, likelihood=StudentTLikelihood(), transform="standardize")
    rec = fit(m, max_iter=40, restarts=3, progress=False, prior="default", seed=3)
    finite = [v for v in rec.restart_values if math.isfinite(v)]
    assert rec.best_value == max(finite) and rec.restart_values[rec.best_restart] == rec.best_value
    m.train()
    with torch.no_grad():
        now = float(m.log_marginal_likelihood() + log_prior(m, HyperPriors()))
    assert now == pytest.approx(rec.best_value, rel=1e-8)


def test_every_flag_fires_on_a_constructed_case():
    x, y = _outlier_data(30)
    names = ("speed",)
    at_bound = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=2.0015), transform="standardize")
    assert "deg_free_at_bound" in hyperparameter_flags(at_bound, names)
    gaussian = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=5e3), transform="standardize")
    assert "deg_free_gaussian" in hyperparameter_flags(gaussian, names)
    floor = ExactGP(x, y, likelihood=GaussianLikelihood(noise=1.5e-4), transform="standardize")
    assert "noise_at_floor" in hyperparameter_flags(floor, names)
    flat = ExactGP(x, y, likelihood=GaussianLikelihood(), transform="standardize")
    flat.covar_module.base_kernel.lengthscale = 500.0
    assert "lengthscale_flat:speed" in hyperparameter_flags(flat, names)
    bounded = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(
        lengthscale_constraint=gpytorch.constraints.Interval(0.01, 10.0)))
    top = ExactGP(x, y, likelihood=GaussianLikelihood(), covar_module=bounded, transform="standardize")
    bounded.base_kernel.lengthscale = 9.99
    assert "lengthscale_at_bound" in hyperparameter_flags(top, names)
    healthy = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=4.0, noise=0.05), transform="standardize")
    assert hyperparameter_flags(healthy, names) == []


def test_small_fits_run_on_one_thread_and_restore_the_setting():
    x, y = _outlier_data(150)
    before = torch.get_num_threads()
    m = LaplaceGP(x, y, likelihood=StudentTLikelihood(), transform="standardize")
    rec = fit(m, max_iter=3, progress=False)
    assert rec.threads == 1 and torch.get_num_threads() == before
    rec = fit(m, max_iter=2, progress=False, threads=2)
    assert rec.threads == 2 and torch.get_num_threads() == before
    with pytest.raises(ValueError, match="threads"):
        fit(m, max_iter=2, progress=False, threads=0)
