"""``lmpcc train --likelihood`` and ``lmpcc outlier-study --likelihoods`` end to end on small synthetic logs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_targets import PARAMS, known_mismatch, synthetic_log

from lmpcc.cli import main
from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.log import write_log
from lmpcc.learn import MismatchModel, TrainSpec
from lmpcc.models import ContaminatedGaussianLikelihood, LaplaceGP, LogisticLikelihood
from lmpcc.models.persistence import ModelFileError

RUNS = [("dlc", 55.0, 0.05), ("dlc", 80.0, 0.07), ("dlc-ca", 55.0, 0.06), ("dlc", 60.0, 0.065), ("dlc-ca", 60.0, 0.06)]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    paths = []
    for i, (scen, v, amp) in enumerate(RUNS):
        log = synthetic_log(n_steps=60, speed=v / 3.6, amplitude=amp, mismatch=known_mismatch, noise=True,
                            seed=10 + i, scenario=scen, speed_kmh=v)
        paths.append(write_log(root / f"{scen}_{v:g}.parquet", log.frame, log.metadata))
    return paths


@pytest.mark.parametrize("likelihood,cls", [("logistic", LogisticLikelihood),
                                            ("contaminated", ContaminatedGaussianLikelihood)])
def test_train_cli_with_a_robust_likelihood_records_it_and_the_model_predicts(likelihood, cls, logs, tmp_path):
    out = tmp_path / likelihood
    assert main(["train", "--logs", *map(str, logs[:3]), "--model", "stp", "--likelihood", likelihood,
                 "--n-dict", "40", "--max-iter", "8", "--channels", "dfy_front", "dr", "--no-progress",
                 "--out", str(out), "--allow-failed"]) == 0
    meta = json.loads((out / "model.json").read_text())
    assert meta["spec"]["likelihood"] == likelihood and meta["spec"]["model"] == "stp"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["likelihood"] == likelihood
    hp = summary["channels"]["dfy_front"]["hyperparameters"]
    assert hp["likelihood"] == cls.__name__ and hp["noise"] > 0
    if likelihood == "contaminated":
        assert 1e-4 < hp["outlier_weight"] < 0.5 and hp["outlier_ratio"] > 1.0
    model = MismatchModel.load(out)
    assert model.spec.likelihood == likelihood
    assert all(isinstance(m, LaplaceGP) and type(m.likelihood) is cls for m in model.models.values())
    test = MismatchDataset.from_logs([logs[3]], PARAMS)
    pred = model.predict(test.features)
    for name in ("dfy_front", "dr"):
        assert np.all(np.isfinite(pred[name]["mean"]))
        assert np.all(pred[name]["observed_variance"] > pred[name]["variance"])
    post = json.loads((out / "dfy_front.posterior.json").read_text())
    assert post["meta"]["likelihood"] == cls.__name__
    mean, var = model.casadi_function()(np.array([0.0, 0.0, 0.0, 15.0, 0.1, 0.05]), np.array([0.02, 0.0, 300.0]))
    mean, var = np.asarray(mean).ravel(), np.asarray(var).ravel()
    assert np.all(np.isfinite(mean)) and var[0] > 0 and var[2] > 0 and var[1] == 0  # no dfy_rear model
    # an edited model.json (the likelihood key dropped) is refused, naming the key: the folder binds
    # model.json to model.pt
    meta["spec"].pop("likelihood")
    (out / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match=r"spec\.likelihood = '<absent>' differs from what model.pt was saved with"):
        MismatchModel.load(out)


def test_likelihood_and_model_combinations_are_checked(logs, tmp_path, capsys):
    assert TrainSpec().likelihood == "student-t" and TrainSpec(model="gp").likelihood == "gaussian"
    assert TrainSpec(model="tp").likelihood is None and TrainSpec(model="svgp-t").likelihood == "student-t"
    assert TrainSpec(model="stp", likelihood="gaussian").likelihood == "gaussian"
    with pytest.raises(ValueError, match=r"likelihood = 'logistic' is invalid for model = 'gp'.*model = 'stp'"):
        TrainSpec(model="gp", likelihood="logistic")
    with pytest.raises(ValueError, match=r"likelihood = 'student-t' is invalid for model = 'tp'.*none"):
        TrainSpec(model="tp", likelihood="student-t")
    with pytest.raises(ValueError, match=r"likelihood = 'laplace' is invalid: allowed gaussian, student-t"):
        TrainSpec(likelihood="laplace")
    assert main(["train", "--logs", str(logs[0]), "--model", "sgpr", "--likelihood", "contaminated",
                 "--out", str(tmp_path / "m")]) == 2
    assert "likelihood = 'contaminated' is invalid for model = 'sgpr'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--logs", str(logs[0]), "--likelihood", "cauchy"])


def test_outlier_study_compares_the_likelihood_families(logs, tmp_path, capsys):
    from lmpcc.study.outlier_study import study_variants

    assert [v["label"] for v in study_variants(["gp", "stp"], ["student-t", "logistic"])] == ["gp", "stp", "logistic"]
    with pytest.raises(ValueError, match="likelihood = 'cauchy' is invalid"):
        study_variants(["gp"], ["cauchy"])
    out = tmp_path / "study"
    fams = ["gaussian", "student-t", "logistic", "contaminated"]
    assert main(["outlier-study", "--logs", *map(str, logs), "--rates", "0,20", "--models", "gp",
                 "--likelihoods", *fams, "--channels", "dfy_front", "--n-dict", "20", "--max-iter", "3",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    labels = ["gp", *fams]
    assert [v["label"] for v in s["variants"]] == labels and s["likelihoods"] == fams
    assert [v["likelihood"] for v in s["variants"]] == ["gaussian", *fams]
    assert [(r["rate"], r["label"]) for r in s["results"]] == [(rate, lab) for rate in (0.0, 0.2) for lab in labels]
    for r in s["results"]:
        assert r["model"] == ("gp" if r["label"] == "gp" else "stp")
        assert np.isfinite(r["channels"]["dfy_front"]["rmse_true"])
        own = r["channels"]["dfy_front"]["mpld_likelihood"]  # each family's own predictive density
        assert (own is None) if r["likelihood"] == "gaussian" else np.isfinite(own)
    assert set(s["rise"]) == set(labels) and (out / s["figure"]).is_file()
    for lab in labels:
        assert f"{lab:>12s} |" in text
