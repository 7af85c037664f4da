"""The calibrated variance: leave-one-out means against refits, the sensors' share of the targets' noise
from re-noised logs, and a calibrated band that covers a known true mismatch where the latent one does not."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from test_targets import PARAMS, known_mismatch, synthetic_log

from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.log import read_log, write_log
from lmpcc.data.targets import TargetOptions
from lmpcc.learn import MismatchModel, TrainSpec, evaluate, train_from_logs
from lmpcc.learn.calibration import (
    ChannelCalibration,
    held_out_residuals,
    process_std,
    robust_variance,
    target_sensor_noise,
)
from lmpcc.models import ExactGP, GaussianLikelihood, LaplaceGP, StudentTLikelihood
from lmpcc.models.student_t_process import StudentTProcess


def _data(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=torch.float64) * 4
    y = torch.sin(x[:, 0]) + 0.3 * x[:, 1] + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)
    y[5] += 3.0  # an outlier
    return x, y


def _refit_mean(model, x, y, i):
    """The mean at x_i of ``model``'s hyperparameters conditioned on every point but i (brute force)."""
    keep = [j for j in range(len(y)) if j != i]
    m = copy.deepcopy(model)
    m.train_x, m.train_y = x[keep], y[keep]
    if hasattr(m, "gp"):
        m.gp.set_train_data(m.transform.transform_inputs(x[keep]), m.transform.transform_outputs(y[keep]),
                            strict=False)
        m._key = None
    for name in ("_alpha_last", "_memory", "_last", "_cache"):
        if hasattr(m, name):
            setattr(m, name, None)
    m.eval()
    return float(m.predict(x[i:i + 1]).mean)


@pytest.mark.parametrize("make", [
    lambda x, y: ExactGP(x, y, transform="standardize"),
    lambda x, y: LaplaceGP(x, y, likelihood=GaussianLikelihood(), transform="standardize"),
    lambda x, y: StudentTProcess(x, y, transform="standardize"),
], ids=["exact-gp", "laplace-gaussian", "student-t-process"])
def test_loo_mean_is_the_refit_without_the_point(make):
    x, y = _data()
    model = make(x, y).eval()
    loo = model.loo_mean().numpy()
    brute = np.array([_refit_mean(model, x, y, i) for i in range(len(y))])
    np.testing.assert_allclose(loo, brute, atol=1e-8)


def test_la_loo_of_the_student_t_model_is_close_to_the_refit():
    """LA-LOO is an approximation for a non-Gaussian likelihood: within 2 % of the residuals' spread."""
    x, y = _data()
    model = LaplaceGP(x, y, likelihood=StudentTLikelihood(deg_free=4.0), transform="standardize").eval()
    loo = model.loo_mean().numpy()
    brute = np.array([_refit_mean(model, x, y, i) for i in range(len(y))])
    assert np.all(np.isfinite(loo))
    assert np.max(np.abs(loo - brute)) < 0.02 * np.std(y.numpy() - brute)
    # and it is not the in-sample mean: the outlier's LOO residual is the larger
    fit = model.predict(x).mean.numpy()
    assert abs(y[5] - loo[5]) > abs(y[5] - fit[5])


def test_process_std_solves_for_the_plants_share():
    """sigma_p from residuals = sensor noise (with outliers) + a Gaussian of known spread; no sensor noise
    leaves the residuals' own spread; sensors that spread as widely as the residuals leave none."""
    rng = np.random.default_rng(1)
    n = 40000
    e = 150.0 * rng.standard_normal(n)
    hit = rng.random(n) < 0.05
    e[hit] += rng.choice([-1.0, 1.0], hit.sum()) * rng.uniform(5, 15, hit.sum()) * 150.0
    res = e + 110.0 * rng.standard_normal(n)
    sensor = 150.0 * rng.standard_normal(n)
    hit = rng.random(n) < 0.05
    sensor[hit] += rng.choice([-1.0, 1.0], hit.sum()) * rng.uniform(5, 15, hit.sum()) * 150.0
    assert process_std(res, sensor) == pytest.approx(110.0, rel=0.05)
    naive = np.sqrt(robust_variance(res) - robust_variance(sensor))
    assert naive > process_std(res, sensor)  # what a subtraction of spreads would say
    assert process_std(res, np.zeros(1)) == pytest.approx(np.sqrt(robust_variance(res)))
    assert process_std(0.5 * sensor, sensor) == 0.0


def test_robust_variance_ignores_outliers():
    rng = np.random.default_rng(0)
    e = rng.standard_normal(20000) * 3.0
    e[:1000] = 1e4  # 5 % gross outliers
    assert robust_variance(e) == pytest.approx(9.0 * 1.07**2, rel=0.05)
    assert np.isnan(robust_variance(np.array([np.nan])))


_SENSORS = {
    "fy_front": {"sigma": 150.0, "outlier_prob": 0.05, "outlier_min": 5.0, "outlier_max": 15.0},
    "fy_rear": {"sigma": 150.0, "outlier_prob": 0.05, "outlier_min": 5.0, "outlier_max": 15.0},
    "r": {"sigma": 0.005, "outlier_prob": 0.01, "outlier_min": 5.0, "outlier_max": 15.0},
    "vx": {"sigma": 0.05}, "vy": {"sigma": 0.014},
}


def _process_mismatch(sd: float, seed: int):
    """known_mismatch plus a front-force error of ``sd`` [N] that no feature explains (a fresh draw per call)."""
    rng = np.random.default_rng(seed)

    def d(x, u, ax=None):
        out = known_mismatch(x, u, ax)
        out[..., 0] += sd * rng.standard_normal(out.shape[:-1])
        return out

    return d


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cal")
    paths = []
    for i, (scen, v, amp) in enumerate([("dlc", 55.0, 0.05), ("dlc", 80.0, 0.07), ("dlc-ca", 55.0, 0.06),
                                        ("dlc", 60.0, 0.065)]):
        log = synthetic_log(n_steps=400, speed=v / 3.6, amplitude=amp, mismatch=_process_mismatch(100.0, i),
                            noise=True, seed=20 + i, scenario=scen, speed_kmh=v)
        paths.append(write_log(root / f"{scen}_{v:g}.parquet", log.frame, {**log.metadata, "sensors": _SENSORS}))
    return paths


def test_the_sensors_share_of_the_force_targets_is_the_bearings_noise(logs):
    ds = MismatchDataset.from_logs(logs[:3], PARAMS)
    v = {c: robust_variance(e) for c, e in target_sensor_noise(logs[:3], PARAMS, TargetOptions(), ds).items()}
    # 150 N with 5 % outliers: the robust sd of the contaminated noise is about 1.07 x 150 N
    assert np.sqrt(v["dfy_front"]) == pytest.approx(160.0, rel=0.1)
    assert np.sqrt(v["dfy_rear"]) == pytest.approx(160.0, rel=0.1)
    assert 0.002 < np.sqrt(v["dr"]) < 0.02
    # a log without sensor metadata: unknown
    p = write_log(logs[0].parent / "plain.parquet", read_log(logs[0]).frame, {"scenario": "dlc"})
    assert target_sensor_noise([p], PARAMS, TargetOptions(), MismatchDataset.from_logs([p], PARAMS)) is None
    # exact sensors: known to add nothing
    exact = write_log(logs[0].parent / "exact.parquet", read_log(logs[0]).frame,
                      {"scenario": "dlc", "sensors": {"fy_front": {"sigma": 0.0}}})
    zeros = target_sensor_noise([exact], PARAMS, TargetOptions(), MismatchDataset.from_logs([exact], PARAMS))
    assert all(np.all(v[np.isfinite(v)] == 0.0) for v in zeros.values())


def test_the_calibrated_band_covers_the_true_mismatch(logs, tmp_path):
    """Front force with a 100 N error no feature explains and 150 N bearing noise: sigma_p comes out at the
    robust spread of the held-out residuals against the *true* mismatch (the 100 N and what the estimate's
    error adds), and the calibrated 2 sigma band covers the true mismatch of an unseen run where the latent
    one does not; the record travels through the model folder."""
    spec = TrainSpec(model="stp", n_dict=200, max_iter=40, channels=("dfy_front",))
    model = train_from_logs(logs[:3], spec, out=tmp_path / "m", log=lambda *_: None)
    cal = ChannelCalibration.from_dict(model.records["dfy_front"]["calibration"])
    assert cal.residuals == "held-out" and cal.sensor_source == "re-noised logs"
    res, _ = held_out_residuals(model, "dfy_front")
    ds = model.train_set
    ok = ds.valid("dfy_front")
    oracle = robust_variance(res - (ds.target("dfy_front")[ok] - ds.true_target("dfy_front")[ok]))
    assert np.sqrt(oracle) > 100.0
    assert np.sqrt(cal.process_variance) == pytest.approx(np.sqrt(oracle), rel=0.15)
    test = MismatchDataset.from_logs(logs[3:], PARAMS)
    m = evaluate(MismatchModel.load(tmp_path / "m"), test)["dfy_front"]
    assert 0.85 <= m["coverage_2sigma_true_calibrated"] <= 0.995
    assert m["coverage_2sigma_true_latent"] < m["coverage_2sigma_true_calibrated"]
    pred = model.predict(test.features[:3])["dfy_front"]
    np.testing.assert_allclose(pred["calibrated_variance"], pred["variance"] + cal.process_variance)


def test_an_edited_calibration_is_refused(logs, tmp_path):
    import json

    from lmpcc.learn.model_folder import check_model_json
    from lmpcc.models.persistence import ModelFileError

    spec = TrainSpec(model="gp", n_dict=60, max_iter=5, channels=("dfy_front",))
    train_from_logs(logs[:1], spec, out=tmp_path / "m", log=lambda *_: None)
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    meta["records"]["dfy_front"]["calibration"]["process_variance"] = -1.0
    with pytest.raises(ModelFileError, match="records.dfy_front.calibration"):
        check_model_json(meta)


def test_the_mpc_takes_the_calibrated_variance_when_asked(logs, tmp_path):
    """``variance="calibrated"``: the posteriors carry sigma_p^2 as their observation variance; a model
    without calibration (an older folder) keeps the latent variance with a warning that says so."""
    from lmpcc.control.learned import converted_posteriors
    from lmpcc.control.learned.terms import UncalibratedModelWarning

    spec = TrainSpec(model="gp", n_dict=60, max_iter=5)
    model = train_from_logs(logs[:2], spec, log=lambda *_: None)
    posts, observed = converted_posteriors(model, "calibrated")
    assert observed
    for c, p in posts.items():
        assert p.observation_variance == pytest.approx(model.process_variance(c))
    for rec in model.records.values():
        rec.pop("calibration")
    with pytest.warns(UncalibratedModelWarning, match="latent variance"):
        posts, observed = converted_posteriors(model, "calibrated")
    assert not observed
