"""MismatchDataset: building from logs, NaN drops, provenance, paper/run/random splits, dictionaries, files."""

from __future__ import annotations

import numpy as np
import pytest
from test_targets import PARAMS, known_mismatch, synthetic_log

from lmpcc.data.dataset import PAPER_TEST_RUNS, PAPER_TRAIN_RUNS, MismatchDataset, RunKey
from lmpcc.data.features import FeatureSpec, features_from_log
from lmpcc.data.log import write_log
from lmpcc.data.subsample import farthest_point_indices, standardise
from lmpcc.data.targets import TargetOptions, compute_targets

PAPER_RUNS = [("dlc", 55.0), ("dlc", 80.0), ("dlc-ca", 55.0), ("dlc", 60.0), ("dlc-ca", 60.0)]


@pytest.fixture(scope="module")
def paper_logs():
    return [
        synthetic_log(n_steps=40, speed=v / 3.6, scenario=s, speed_kmh=v, mismatch=known_mismatch, seed=i,
                      noise=True, amplitude=0.04 + 0.01 * i)
        for i, (s, v) in enumerate(PAPER_RUNS)
    ]


def test_build_from_logs_with_provenance_and_nan_drops(paper_logs, tmp_path):
    broken = paper_logs[0].frame.copy()
    broken.loc[[3, 7], "meas_delta"] = np.nan  # features undefined -> dropped
    broken.loc[12, "meas_fy_front"] = np.nan  # one channel undefined -> kept, NaN in that channel
    log0 = type(paper_logs[0])(frame=broken, metadata=paper_logs[0].metadata)
    path = write_log(tmp_path / "run1.parquet", paper_logs[1].frame, paper_logs[1].metadata)
    ds = MismatchDataset.from_logs([log0, path], PARAMS)
    assert ds.dropped["nonfinite_features"] == 2
    assert len(ds) == 41 - 2 + 41
    assert ds.runs[0].n_rows == 41 and ds.runs[0].n_kept == 39
    assert ds.runs[1].source == str(path) and ds.runs[1].scenario == "dlc" and ds.runs[1].speed_kmh == 80.0
    assert ds.runs[0].controller == "open-loop sweep"
    # The values are exactly the targets/features of the rows that were kept.
    tg = compute_targets(broken, PARAMS)
    z = features_from_log(broken, PARAMS)
    keep = np.isfinite(z).all(axis=1)
    np.testing.assert_array_equal(ds.features[ds.run == 0], z[keep])
    np.testing.assert_array_equal(ds.target("dfy_rear")[ds.run == 0], tg["dfy_rear"].to_numpy()[keep])
    # Per-channel access drops that channel's NaN only: row 12's front force; dr in each run's last row,
    # before the rows without inputs (2, 6) and where the force target it is defined after is NaN (12).
    zf, yf = ds.channel("dfy_front")
    _, yr = ds.channel("dr")
    assert len(yf) == len(ds) - 1 and len(yr) == len(ds) - 5
    assert np.isfinite(zf).all() and np.isfinite(yf).all()
    with pytest.raises(ValueError, match="channel"):
        ds.channel("dvx")


def test_paper_split_by_scenario_and_speed(paper_logs):
    ds = MismatchDataset.from_logs(paper_logs, PARAMS)
    train, test = ds.split_paper()
    assert {(r.scenario, r.speed_kmh) for r in train.runs if r.run in set(train.run)} == {
        (k.scenario, k.speed_kmh) for k in PAPER_TRAIN_RUNS
    }
    assert sorted(set(test.run)) == [3, 4]
    assert len(train) + len(test) == len(ds)
    assert not set(train.run) & set(test.run)
    tr2, te2 = ds.split_by_run([RunKey("dlc", 60.0), 4])
    np.testing.assert_array_equal(te2.features, test.features)
    np.testing.assert_array_equal(tr2.targets, train.targets)
    only = ds.select_runs(lambda r: r.speed_kmh > 70)
    assert set(only.run) == {1}
    with pytest.raises(ValueError, match="dlc-ca 80 km/h"):
        ds.select_runs([RunKey("dlc-ca", 80.0)])
    missing = MismatchDataset.from_logs(paper_logs[:3], PARAMS)
    with pytest.raises(ValueError, match="no run matches dlc 60"):
        missing.split_paper()
    assert {str(k) for k in PAPER_TEST_RUNS} == {"dlc 60 km/h", "dlc-ca 60 km/h"}


def test_random_split_is_seeded_and_disjoint(paper_logs):
    ds = MismatchDataset.from_logs(paper_logs, PARAMS)
    a_train, a_test = ds.random_split(0.25, seed=3)
    _, b_test = ds.random_split(0.25, seed=3)
    c_train, _ = ds.random_split(0.25, seed=4)
    assert len(a_test) == round(0.25 * len(ds)) and len(a_train) + len(a_test) == len(ds)
    np.testing.assert_array_equal(a_test.t, b_test.t)
    assert not np.array_equal(a_train.features, c_train.features)
    rows = {(int(r), float(t)) for r, t in zip(a_train.run, a_train.t)}
    assert not rows & {(int(r), float(t)) for r, t in zip(a_test.run, a_test.t)}
    with pytest.raises(ValueError, match="test_fraction"):
        ds.random_split(1.5)


def test_farthest_point_dictionary_covers_the_feature_space(paper_logs):
    ds = MismatchDataset.from_logs(paper_logs, PARAMS)
    d = ds.dictionary(n_max=30)
    assert set(d) == {"dfy_front", "dfy_rear", "dr"}
    idx = d["dfy_front"]
    assert len(idx) == 30 and len(set(idx.tolist())) == 30
    assert np.isfinite(ds.target("dfy_front")[idx]).all()
    # Covering radius (standardised z) of FPS beats random subsets of the same size.
    z = ds.features
    u = standardise(z)

    def radius(sel):
        dd = ((u[:, None, :] - u[None, sel, :]) ** 2).sum(-1)
        return float(np.sqrt(dd.min(1).max()))

    rng = np.random.default_rng(0)
    rand = [radius(rng.choice(len(ds), 30, replace=False)) for _ in range(20)]
    assert radius(idx) < min(rand)
    # Each new point is the farthest from the ones before (greedy max-min property).
    for k in (5, 17):
        dd = ((u[:, None, :] - u[None, idx[:k], :]) ** 2).sum(-1).min(1)
        assert dd[idx[k]] == pytest.approx(dd.max())
    # n >= N keeps every row; duplicates are not picked while new points remain.
    small = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    sel = farthest_point_indices(small, 3)
    assert sorted(np.unique(small[sel], axis=0).tolist()) == [[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]
    assert sorted(farthest_point_indices(small, 10).tolist()) == [0, 1, 2, 3]
    rnd = ds.dictionary(n_max=30, method="random", seed=2)["dr"]
    assert len(set(rnd.tolist())) == 30 and ds.valid("dr")[rnd].all()
    np.testing.assert_array_equal(rnd, ds.dictionary(n_max=30, method="random", seed=2)["dr"])
    with pytest.raises(ValueError, match="method"):
        ds.dictionary(method="kmeans")
    with pytest.raises(ValueError, match="NaN"):
        farthest_point_indices(np.array([[np.nan, 0.0]]), 1)
    with pytest.raises(ValueError, match="n = 0"):
        farthest_point_indices(small, 0)


def test_save_load_round_trip(paper_logs, tmp_path):
    spec = FeatureSpec(("alpha_front", "vx", "r"))
    ds = MismatchDataset.from_logs(paper_logs[:2], PARAMS, spec)
    path = ds.save(tmp_path / "ds" / "train.parquet")
    back = MismatchDataset.load(path)
    assert back.spec == spec and back.runs == ds.runs and back.dropped == ds.dropped
    np.testing.assert_array_equal(back.features, ds.features)
    np.testing.assert_array_equal(back.targets, ds.targets)  # NaNs in the same places
    np.testing.assert_array_equal(back.run, ds.run)
    assert back.meta["target_options"]["input_profile"] == "linear"
    assert back.summary()["channels"]["dr"]["n"] == ds.summary()["channels"]["dr"]["n"]
    assert [p.name for p in (tmp_path / "ds").iterdir()] == ["train.parquet"]  # no temporary left
    write_log(tmp_path / "log.parquet", paper_logs[0].frame, paper_logs[0].metadata)
    with pytest.raises(ValueError, match="lmpcc_dataset"):
        MismatchDataset.load(tmp_path / "log.parquet")
    with pytest.raises(FileNotFoundError):
        MismatchDataset.load(tmp_path / "nope.parquet")


def test_construction_validates_shapes():
    with pytest.raises(ValueError, match="expected \\(n, 6\\)"):
        MismatchDataset(np.zeros((3, 2)), np.zeros((3, 3)), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="without a RunInfo"):
        MismatchDataset(np.zeros((3, 6)), np.zeros((3, 3)), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="logs is empty"):
        MismatchDataset.from_logs([], PARAMS)


def test_true_signals_give_the_noise_free_data_set():
    noisy = synthetic_log(n_steps=30, mismatch=known_mismatch, noise=True, seed=5)
    clean = synthetic_log(n_steps=30, mismatch=known_mismatch, noise=False, seed=5)
    a = MismatchDataset.from_logs([noisy], PARAMS, signals="true")
    b = MismatchDataset.from_logs([clean], PARAMS, options=TargetOptions(state="measured"))
    np.testing.assert_allclose(a.features, b.features)
    np.testing.assert_allclose(a.targets, b.targets, equal_nan=True)
    assert a.meta["signals"] == "true"
    assert not np.allclose(MismatchDataset.from_logs([noisy], PARAMS).features, b.features)
    with pytest.raises(ValueError, match="signals"):
        MismatchDataset.from_logs([noisy], PARAMS, signals="estimated")
