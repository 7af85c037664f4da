"""``lmpcc train`` / ``lmpcc evaluate-models`` end to end on small synthetic logs with a known mismatch,
Gaussian noise and outliers; model directories load, predict and export to CasADi consistently."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_targets import PARAMS, known_mismatch, synthetic_log

from lmpcc.cli import main
from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.features import DEFAULT_FEATURES, features
from lmpcc.data.log import write_log
from lmpcc.data.targets import TargetOptions
from lmpcc.learn import MismatchModel, TrainSpec, evaluate, train
from lmpcc.models import IndependentMultiOutput, LaplaceGP
from lmpcc.models.persistence import load as load_model
from lmpcc.models.posterior import Posterior

RUNS = [("dlc", 55.0, 0.05), ("dlc", 80.0, 0.07), ("dlc-ca", 55.0, 0.06), ("dlc", 60.0, 0.065)]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    paths = []
    for i, (scen, v, amp) in enumerate(RUNS):
        log = synthetic_log(n_steps=80, speed=v / 3.6, amplitude=amp, mismatch=known_mismatch, noise=True,
                            seed=10 + i, scenario=scen, speed_kmh=v)
        paths.append(write_log(root / f"{scen}_{v:g}.parquet", log.frame, log.metadata))
    return paths


@pytest.fixture(scope="module")
def trained(logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "stp"
    code = main(["train", "--logs", str(logs[0]), str(logs[1]), str(logs[2]), "--model", "stp",
                 "--n-dict", "100", "--max-iter", "25", "--min-deg-free", "2.5", "--out", str(out)])
    assert code == 0
    return out


def test_train_cli_writes_a_model_that_loads_and_predicts(trained, logs):
    summary = json.loads((trained / "summary.json").read_text())
    assert summary["model"] == "stp" and summary["kernel"] == "matern52"
    assert summary["dataset"]["n"] == 3 * 81
    for name in ("dfy_front", "dfy_rear", "dr"):
        ch = summary["channels"][name]
        assert ch["n"] == 100 and ch["n_available"] >= 240
        assert np.isfinite(ch["log_marginal_likelihood"]) and ch["fit_time"] > 0
        hp = ch["hyperparameters"]
        assert len(hp["lengthscale"]) == len(DEFAULT_FEATURES) and hp["deg_free"] >= 2.5 and hp["noise"] > 0
    model = MismatchModel.load(trained)
    assert model.channels == ("dfy_front", "dfy_rear", "dr")
    # model.pt is an ordinary lmpcc model file: the three channel models as one IndependentMultiOutput.
    multi = load_model(trained / "model.pt", expected=IndependentMultiOutput)
    assert multi.names == ["dfy_front", "dfy_rear", "dr"] and isinstance(multi["dr"], LaplaceGP)
    # On an unseen run the learned mean removes a good part of the true force mismatch at the estimate.
    test = MismatchDataset.from_logs([logs[3]], PARAMS)
    z = test.features
    x = _log_state(logs[3])
    pred = model.predict(z)
    for name in ("dfy_front", "dfy_rear"):
        y = test.true_target(name)
        assert np.isfinite(y).all()
        assert np.sqrt(np.mean((pred[name]["mean"] - y) ** 2)) < 0.75 * np.sqrt(np.mean(y**2)), name
        assert np.all(pred[name]["observed_variance"] > pred[name]["variance"])
    # The frozen posterior files and the CasADi function give the torch model's prediction.
    post = Posterior.from_state(json.loads((trained / "dfy_front.posterior.json").read_text()))
    np.testing.assert_allclose(post.mean(z[:20]), pred["dfy_front"]["mean"][:20], rtol=1e-7, atol=1e-6)
    fn = model.casadi_function()
    xs, us = x[0][:5], x[1][:5]
    for k in range(5):
        mean, var = fn(xs[k], us[k])
        zk = features(xs[k], us[k], PARAMS)[None, :]
        pk = model.predict(zk)
        np.testing.assert_allclose(np.asarray(mean).ravel(), [pk[c]["mean"][0] for c in model.channels],
                                   rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(var).ravel(), [pk[c]["observed_variance"][0] for c in model.channels],
                                   rtol=1e-5)
    # The MPC hook: the mean and the two force variances at (x, u).
    from lmpcc.control.learned import LMPCCOptions, learned_hook

    hook = learned_hook(model, LMPCCOptions(export="closed_form", variance="observed"))
    zk = features(xs[0], us[0], PARAMS)[None, :]
    pk = model.predict(zk)
    mean, var = hook.evaluate(xs[0], us[0])
    np.testing.assert_allclose(np.asarray(mean).ravel(),
                               [pk[c]["mean"][0] for c in model.channels], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(var).ravel(),
                               [pk[c]["observed_variance"][0] for c in ("dfy_front", "dfy_rear")], rtol=1e-5)


def test_train_from_logs_is_lmpcc_train_in_python(trained, logs, tmp_path):
    """The library entry does what the command does: the same model folder (up to fit times) and summary.json."""
    from lmpcc.learn import train_from_logs

    out = tmp_path / "stp"
    lines: list[str] = []
    model = train_from_logs(logs[:3], TrainSpec(model="stp", n_dict=100, max_iter=25, min_deg_free=2.5), out=out,
                            log=lines.append)
    assert lines[0].startswith("lmpcc train: stp (matern52, likelihood student-t) on 243 rows of 3 run(s)")
    cli, api = (json.loads((d / "summary.json").read_text()) for d in (trained, out))
    assert set(api) == set(cli)
    timing = {"wall_time", "fit_time"}
    for key in set(cli) - {"wall_time", "channels"}:
        assert api[key] == cli[key], key
    for name in cli["channels"]:
        assert {k: v for k, v in api["channels"][name].items() if k not in timing} == {
            k: v for k, v in cli["channels"][name].items() if k not in timing}
    z = MismatchDataset.from_logs([logs[3]], PARAMS).features
    a, b = MismatchModel.load(out).predict(z), MismatchModel.load(trained).predict(z)
    for name in model.channels:
        for key in ("mean", "variance", "observed_variance"):
            np.testing.assert_array_equal(a[name][key], b[name][key])
    # without out nothing is written; a kernel over features the model does not take is refused first
    assert train_from_logs(logs[:1], TrainSpec(model="gp", n_dict=20, max_iter=2, channels=("dr",)),
                           log=lambda *_: None).channels == ("dr",)
    with pytest.raises(ValueError, match="kernel = 'rbf\\[vx\\]' does not fit the features"):
        train_from_logs(logs[:1], TrainSpec(kernel="rbf[vx]"), features=("alpha_front", "alpha_rear"))


def test_log_state_helper_matches_dataset_rows(logs):
    x, u, _ = _log_state(logs[3])
    ds = MismatchDataset.from_logs([logs[3]], PARAMS)
    np.testing.assert_allclose(ds.features, features(x, u, PARAMS))


def _log_state(path):
    """(x, u, a_x) of the state estimate of a log file (rows with finite targets are all rows here)."""
    from lmpcc.data.log import read_log
    from lmpcc.data.targets import estimated_frame

    f = estimated_frame(read_log(path).frame)
    x = f[[f"meas_{n}" for n in ("X", "Y", "psi", "vx", "vy", "r")]].to_numpy()
    u = f[["meas_delta", "meas_fx_front", "meas_fx_rear"]].to_numpy()
    return x, u, f["meas_ax"].to_numpy()


def test_evaluate_models_prints_and_writes_the_table(trained, logs, tmp_path, capsys):
    out = tmp_path / "eval"
    code = main(["evaluate-models", "--model", str(trained), "--logs", str(logs[3]), "--out", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    for word in ("dfy_front", "dfy_rear", "dr", "true: nominal", "meas: nominal", "learned", "MPLD", "2σ cover"):
        assert word in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["channel_order"] == ["dfy_front", "dfy_rear", "dr"]
    m = summary["channels"]
    # The numbers are the ones the API computes, and they are sensible.
    again = evaluate(MismatchModel.load(trained), MismatchDataset.from_logs([logs[3]], PARAMS))
    for name in m:
        assert m[name]["rmse"] == pytest.approx(again[name]["rmse"], rel=1e-9)
        assert m[name]["rmse_true"] == pytest.approx(again[name]["rmse_true"], rel=1e-9)
        if name != "dr":  # the synthetic logs' mismatch is in the forces only: their dr is noise
            assert m[name]["rmse"] < m[name]["rms_nominal"]
            assert m[name]["rmse_true"] < m[name]["rms_nominal_true"]
        assert 0.5 <= m[name]["coverage_2sigma"] <= 1.0
        assert np.isfinite(m[name]["mpld"]) and np.isfinite(m[name]["mpld_likelihood"])
    assert m["dfy_front"]["rmse_reduction_pct"] > 10.0 and m["dfy_front"]["reduction_true_pct"] > 20.0
    assert m["dfy_front"]["fit"]["failed"] is False
    assert summary["figures"] and all((out / f).is_file() for f in summary["figures"])
    assert m["dfy_front"]["n"] == 81 and m["dr"]["n"] == 80


def test_paper_split_trains_and_tests_on_the_papers_runs(logs, tmp_path):
    out = tmp_path / "gp"
    assert main(["train", "--logs", str(logs[0].parent), "--split", "paper", "--model", "gp", "--n-dict", "40",
                 "--max-iter", "5", "--channels", "dfy_front", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert sorted((r["scenario"], r["speed_kmh"]) for r in s["dataset"]["runs"]) == [
        ("dlc", 55.0), ("dlc", 80.0), ("dlc-ca", 55.0)]
    assert list(s["channels"]) == ["dfy_front"]
    # The test half needs DLC-CA 60, which these logs do not have: a clear error, exit code 2.
    assert main(["evaluate-models", "--model", str(out), "--logs", str(logs[0].parent), "--split", "paper"]) == 2


@pytest.mark.parametrize("kind", ["gp", "tp", "sgpr", "svgp-t", "stp"])
def test_every_model_kind_round_trips_through_its_directory(kind, logs, tmp_path):
    ds = MismatchDataset.from_logs(logs[:2], PARAMS)
    spec = TrainSpec(model=kind, kernel="matern32" if kind == "gp" else "rbf" if kind == "tp" else "matern52",
                     n_dict=30, max_iter=5, channels=("dfy_rear", "dr"), dictionary="random" if kind == "tp" else "fps")
    model = train(ds, spec, PARAMS, TargetOptions(), log=lambda *_: None)
    z = ds.features[::7]
    before = model.predict(z)
    model.save(tmp_path / kind)
    back = MismatchModel.load(tmp_path / kind)
    after = back.predict(z)
    for name in ("dfy_rear", "dr"):
        for key in ("mean", "variance", "observed_variance"):
            np.testing.assert_allclose(after[name][key], before[name][key], rtol=1e-6, atol=1e-10)
    assert back.records["dr"]["n"] == (len(ds) - 2 if kind in ("sgpr", "svgp-t") else 30)
    assert back.records["dr"]["hyperparameters"]["kernel"] == spec.kernel


def test_bad_arguments_fail_with_clear_messages(logs, tmp_path, capsys):
    assert main(["train", "--logs", str(tmp_path / "missing.parquet"), "--out", str(tmp_path / "m")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--logs", str(logs[0]), "--model", "nn"])
    assert main(["train", "--logs", str(logs[0]), "--n-dict", "0", "--out", str(tmp_path / "m")]) == 2
    assert "n_dict = 0" in capsys.readouterr().err
    assert main(["evaluate-models", "--model", str(tmp_path), "--logs", str(logs[0])]) == 2
    assert "model.json" in capsys.readouterr().err
    with pytest.raises(ValueError, match="min_deg_free"):
        TrainSpec(min_deg_free=1.5)


def test_stp_recovers_the_true_mismatch_through_force_outliers_where_the_gp_does_not():
    """Clean state features, force sensors with 150 N noise and 5 % outliers of 5-15 sigma: the Student-t
    likelihood ignores the outliers and finds the structural error; the Gaussian GP is dragged by them."""
    runs = [synthetic_log(n_steps=80, speed=v / 3.6, amplitude=a, mismatch=known_mismatch, noise=True, seed=10 + i,
                          scenario=s, speed_kmh=v, noisy=("fy_front", "fy_rear"))
            for i, (s, v, a) in enumerate(RUNS)]
    train_set = MismatchDataset.from_logs(runs[:3], PARAMS)
    test_set = MismatchDataset.from_logs(runs[3:], PARAMS)
    f = runs[3].frame
    truth = known_mismatch(f[[f"true_{n}" for n in ("X", "Y", "psi", "vx", "vy", "r")]].to_numpy(),
                           f[["true_delta", "true_fx_front", "true_fx_rear"]].to_numpy(), f["true_ax"].to_numpy())
    errors = {}
    for kind in ("stp", "gp"):
        spec = TrainSpec(model=kind, n_dict=100, max_iter=25, min_deg_free=2.5, channels=("dfy_front",))
        m = train(train_set, spec, PARAMS, TargetOptions(), log=lambda *_: None)
        errors[kind] = float(np.sqrt(np.mean((m.predict(test_set.features)["dfy_front"]["mean"] - truth[:, 0]) ** 2)))
    scale = float(np.sqrt(np.mean(truth[:, 0] ** 2)))
    assert errors["stp"] < 0.25 * scale
    assert errors["gp"] > 2.0 * errors["stp"]


@pytest.mark.slow
def test_paper_protocol_on_closed_loop_logs_of_the_high_fidelity_plant(tmp_path):
    """The paper's protocol end to end on real closed-loop logs (pure-pursuit driver, double-track plant with
    the §5 sensors): train on DLC 55/80 + DLC-CA 55 km/h, test on DLC 60 + DLC-CA 60 km/h, scored against the
    plant's true mismatch at the state estimate. With the realistic sensors the measured targets are mostly
    sensor noise (their RMSE falls by 3 %), so they cannot show the gain; the truth does (measured: front
    -23.6 %, rear +3.8 %, the pursuit driver's logs exciting the rear axle little)."""
    from lmpcc.simulation import SimulationSpec, simulate

    for i, (scen, v) in enumerate([("dlc", 55.0), ("dlc", 80.0), ("dlc-ca", 55.0), ("dlc", 60.0), ("dlc-ca", 60.0)]):
        simulate(SimulationSpec(scenario=scen, speed_kmh=v, controller="pursuit", seed=i),
                 tmp_path / "logs" / f"{scen}_{v:g}", progress=False, figure=False)
    model_dir = tmp_path / "stp"
    assert main(["train", "--logs", str(tmp_path / "logs"), "--split", "paper", "--model", "stp", "--n-dict", "150",
                 "--max-iter", "60", "--min-deg-free", "2.5", "--no-progress", "--out", str(model_dir)]) == 0
    assert main(["evaluate-models", "--model", str(model_dir), "--logs", str(tmp_path / "logs"), "--split", "paper",
                 "--out", str(tmp_path / "eval")]) == 0
    m = json.loads((tmp_path / "eval" / "summary.json").read_text())["channels"]
    assert m["dfy_front"]["reduction_true_pct"] > 15.0
    assert m["dfy_rear"]["reduction_true_pct"] > -10.0  # not made worse beyond noise
    for name in ("dfy_front", "dfy_rear"):
        assert 0.9 <= m[name]["coverage_2sigma"] <= 1.0, name


def test_gp_start_copies_the_gp_kernel_and_mean_and_records_it(logs, tmp_path):
    """``--init gp``: the start is recorded per channel, with the GP's mean copied."""
    out = tmp_path / "stp-gp"
    assert main(["train", "--logs", *map(str, logs), "--model", "stp", "--init", "gp", "--n-dict", "60",
                 "--max-iter", "10", "--out", str(out), "--allow-failed"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for name in ("dfy_front", "dfy_rear", "dr"):
        starts = summary["channels"][name]["starts"]
        assert starts["kept"] == "gp" and len(starts["starts"]) == 1
        warm = starts["starts"][0]
        assert warm["start"] == "gp" and warm["gp_mean_copied"] is True
        assert np.isfinite(warm["gp_log_marginal_likelihood"]) and warm["gp_noise"] > 0
