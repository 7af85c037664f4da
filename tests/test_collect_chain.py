"""collect -> train -> evaluate-models on simulated logs, from the command line, as a user runs it; and the
outlier study's injection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lmpcc.cli import main
from lmpcc.data.log import read_log


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    # The pure-pursuit controller keeps this chain quick; `lmpcc collect` defaults to the baseline MPCC.
    out = tmp_path_factory.mktemp("collect") / "data"
    code = main(["collect", "--runs", "dlc-ca:45", "dlc:50", "--controller", "pursuit", "--jobs", "2",
                 "--no-progress", "--sensor", "fy_front.outlier_prob=0.08", "--out", str(out)])
    assert code == 0
    return out


def test_collect_writes_a_data_folder(data):
    s = json.loads((data / "summary.json").read_text())
    assert [(r["scenario"], r["speed_kmh"]) for r in s["runs"]] == [("dlc-ca", 45.0), ("dlc", 50.0)]
    assert s["controller"] == "pursuit" and s["estimator"] == "kf"
    assert s["sensors"]["fy_front"]["outlier_prob"] == 0.08
    for r in s["runs"]:
        assert r["status"] != "error", r
        log = read_log(data / r["folder"] / "log.parquet")
        assert log.metadata["sensors"]["fy_front"]["outlier_prob"] == 0.08
        assert r["state_estimate"]["vy_rms"] < 0.03
        # a collection run's MPCC drives through more failed solves than a study's (collect docstring)
        assert json.loads((data / r["folder"] / "spec.json").read_text())["spec"]["max_failures"] == 40


def test_every_collected_run_draws_its_own_noise(data):
    # runs of one seed that repeated each other's noise draw for draw would let a test run score a model on
    # the training runs' noise
    from lmpcc.sim.sensors import run_noise_seed

    s = json.loads((data / "summary.json").read_text())
    assert s["noise_stream"] == "run"
    errors = []
    for r in s["runs"]:
        assert r["sensor_seed"] == run_noise_seed(0, r["scenario"], r["speed_kmh"]) != 0
        log = read_log(data / r["folder"] / "log.parquet")
        assert log.metadata["sensors"]["seed"] == log.metadata["sensor_seed"] == r["sensor_seed"]
        assert log.metadata["noise_stream"] == "run"
        errors.append((log.frame["meas_vy"] - log.frame["true_vy"]).to_numpy())
    n = min(len(e) for e in errors)
    assert abs(np.corrcoef(errors[0][:n], errors[1][:n])[0, 1]) < 0.3


def test_the_order_of_the_log_arguments_does_not_change_the_data_set(data):
    from lmpcc.learn import collect_logs

    folders = sorted(p for p in data.iterdir() if p.is_dir())
    assert len(folders) == 2
    assert collect_logs(folders) == collect_logs(folders[::-1]) == collect_logs([data])


def test_run_noise_seeds_are_reproducible_distinct_and_checked():
    from lmpcc.sim.sensors import run_noise_seed
    from lmpcc.simulation import SimulationSpec

    seeds = {run_noise_seed(s, sc, v) for s in (0, 1) for sc in ("dlc", "dlc-ca") for v in (55, 60, 80)}
    assert len(seeds) == 12 and all(0 <= x < 2**31 for x in seeds)
    assert run_noise_seed(3, "dlc", 60) == run_noise_seed(3, "dlc", 60.0)
    assert run_noise_seed(3, "dlc", 60, "seed") == 3
    assert SimulationSpec(seed=3).sensor_seed == 3  # sweeps keep common random numbers
    assert SimulationSpec(seed=3, speed_kmh=60, noise_stream="run").sensor_seed == run_noise_seed(3, "dlc", 60)
    with pytest.raises(ValueError, match="noise_stream = 'x' is invalid: allowed 'seed', 'run'"):
        SimulationSpec(noise_stream="x")


def test_the_noise_stream_reaches_the_spec_from_the_command_line(capsys):
    from lmpcc.cli import build_parser

    with pytest.raises(SystemExit) as exc:
        main(["collect", "--noise-stream", "x", "--out", "unused"])
    assert exc.value.code == 2 and "invalid choice: 'x'" in capsys.readouterr().err
    args = build_parser().parse_args(["simulate", "--speed", "60", "--noise-stream", "run", "--out", "unused"])
    assert args.noise_stream == "run"
    assert build_parser().parse_args(["collect", "--out", "unused"]).noise_stream == "run"
    assert build_parser().parse_args(["simulate", "--speed", "60", "--out", "unused"]).noise_stream == "seed"


def test_train_and_evaluate_on_collected_logs(data, tmp_path):
    model = tmp_path / "gp"
    folder = {r["scenario"]: data / r["folder"] for r in json.loads((data / "summary.json").read_text())["runs"]}
    assert main(["train", "--logs", str(folder["dlc-ca"]), "--model", "gp",
                 "--n-dict", "60", "--max-iter", "15", "--out", str(model)]) == 0
    ev = tmp_path / "eval"
    assert main(["evaluate-models", "--model", str(model), "--logs", str(folder["dlc"]), "--out", str(ev)]) == 0
    s = json.loads((ev / "summary.json").read_text())
    for name in ("dfy_front", "dfy_rear", "dr"):
        m = s["channels"][name]
        assert m["n_true"] == m["n"] > 50  # simulated logs carry the truth
        assert np.isfinite(m["rmse_true"]) and np.isfinite(m["rms_nominal_true"])
    assert s["figures"] and (ev / s["figures"][0]).is_file()


def test_collect_rerun_reuses_the_runs(data, capsys):
    before = json.loads((data / "summary.json").read_text())
    assert main(["collect", "--runs", "dlc-ca:45", "dlc:50", "--controller", "pursuit", "--jobs", "2",
                 "--no-progress", "--sensor", "fy_front.outlier_prob=0.08", "--out", str(data)]) == 0
    after = json.loads((data / "summary.json").read_text())
    assert all(r["cached"] for r in after["runs"]) and after["wall_time"] < 0.2 * before["wall_time"]


def test_injected_bearing_outliers_are_reproducible_and_at_the_rate(data):
    from lmpcc.study.outlier_study import inject_bearing_outliers

    dlc = next(r for r in json.loads((data / "summary.json").read_text())["runs"] if r["scenario"] == "dlc")
    log = read_log(data / dlc["folder"] / "log.parquet")
    a = inject_bearing_outliers(log, 0.2, seed=1)
    b = inject_bearing_outliers(log, 0.2, seed=1)
    np.testing.assert_array_equal(a.frame["meas_fy_front"], b.frame["meas_fy_front"])
    e = (a.frame["meas_fy_front"] - a.frame["true_fy_front"]).to_numpy() / 150.0
    assert abs(np.mean(np.abs(e) > 4.0) - 0.2) < 0.08
    clean = inject_bearing_outliers(log, 0.0, seed=1)
    e0 = (clean.frame["meas_fy_rear"] - clean.frame["true_fy_rear"]).to_numpy()
    assert np.max(np.abs(e0)) < 5 * 150.0
    with pytest.raises(ValueError, match="rate"):
        inject_bearing_outliers(log, 1.5, seed=1)
