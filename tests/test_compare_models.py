"""compare-models at low resolution: table, summary keys, figure, and linear-range agreement."""

import json
import math

import numpy as np
import pytest

from lmpcc.cli import main
from lmpcc.scenarios import StepSteer
from lmpcc.study.compare_models import CompareSettings, compare_models, step_response_metrics

V60 = 60 / 3.6


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("cm")
    summary = compare_models(V60, ("highfidelity",), out, progress=False, ay_levels=(2.0, 4.0), hold_time=2.0,
                             refine=0, step_duration=2.0)
    return out, summary


def test_summary_keys_and_files(quick):
    out, summary = quick
    assert (out / "compare_models.png").stat().st_size > 10_000
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["command"] == "compare-models" and on_disk["speed_kmh"] == pytest.approx(60.0)
    res = on_disk["plants"]["highfidelity"]
    assert set(res) >= {"vehicle", "limit", "steady_state", "attempts", "step_steer", "agreement", "wall_time"}
    pts = res["steady_state"]
    assert [p["ay_target"] for p in pts] == [2.0, 4.0]
    for p in pts:
        assert p["ay"] == pytest.approx(p["ay_target"], rel=0.03)
        assert p["vx"] == pytest.approx(V60, abs=0.1)
        for a in ("front", "rear"):
            for k in ("", "_nominal", "_diff", "_diff_pct", "_model", "_model_diff", "_model_diff_pct"):
                assert math.isfinite(p[f"fy_{a}{k}"])
        # the axle forces balance the lateral acceleration (steady state, small steering angle)
        assert p["fy_front"] * math.cos(p["delta"]) + p["fy_rear"] == pytest.approx(res["vehicle"]["mass"] * p["ay"], rel=0.02)
    st = res["step_steer"]
    assert set(st["nominal"]) == {"r_steady", "r_peak", "overshoot_pct", "rise_time", "response_time",
                                  "peak_time", "ay_steady"}
    assert st["failure"] is None
    assert res["limit"]["ay_failed"] is None and res["limit"]["ay_nominal_max"] > 8.0
    report = summary["report"]
    for text in ("steady state, same speed and steering angle", "axle lateral forces", "step steer",
                 "agreement up to"):
        assert text in report


def test_linear_range_agreement_is_visible(quick):
    _, summary = quick
    res = summary["plants"]["highfidelity"]
    worst = res["agreement"]["max_abs_pct_linear"]
    # the plant's tyres are calibrated to the nominal Fiala axles: a few percent in the linear range
    assert worst["r"] < 5.0
    assert worst["fy_front_model"] < 10.0 and worst["fy_rear_model"] < 10.0
    assert res["agreement"]["first_divergence_ay"] is None
    st = res["step_steer"]
    assert st["plant"]["r_steady"] == pytest.approx(st["nominal"]["r_steady"], rel=0.05)
    # the plant's steering lag (0.05 s) makes it respond later than the nominal model
    assert st["plant"]["response_time"] > st["nominal"]["response_time"]


def test_step_response_metrics_of_a_first_order_response():
    man = StepSteer(V60, 0.02, t_step=0.5, ramp_time=0.01, duration=4.0)
    t = np.arange(0.0, 4.0 + 1e-9, 1e-3)
    tau = 0.2
    r = np.where(t > 0.5, 0.3 * (1 - np.exp(-(t - 0.5) / tau)), 0.0)
    m = step_response_metrics(t, r, 2.0 * r, man)
    assert m["r_steady"] == pytest.approx(0.3, rel=1e-4)
    assert m["rise_time"] == pytest.approx(tau * math.log(9.0), abs=2e-3)
    assert m["response_time"] == pytest.approx(tau * math.log(10.0) - 0.005, abs=2e-3)
    assert m["overshoot_pct"] == pytest.approx(0.0, abs=0.01)
    assert m["ay_steady"] == pytest.approx(0.6, rel=1e-4)


def test_bad_input_is_reported():
    with pytest.raises(ValueError, match="plant = 'carsim'"):
        compare_models(V60, ("carsim",), None, progress=False)
    with pytest.raises(ValueError, match="CompareSettings.speed"):
        CompareSettings(speed=100.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        CompareSettings(speed=V60, ay_levels=(4.0, 2.0))
    assert main(["compare-models", "--speed", "500", "--no-progress"]) == 2


def test_commonroad_mu_is_fixed_by_its_tyre_data():
    with pytest.raises(ValueError, match="commonroad"):
        compare_models(V60, ("commonroad",), None, progress=False, mu=0.8)


@pytest.mark.slow
def test_commonroad_low_resolution(tmp_path):
    summary = compare_models(V60, ("commonroad",), tmp_path, progress=False, ay_levels=(2.0,), hold_time=2.0,
                             refine=0, step_duration=2.0)
    res = summary["plants"]["commonroad"]
    assert res["vehicle"]["mass"] == pytest.approx(1093.3, rel=1e-3)
    assert res["steady_state"][0]["ay"] == pytest.approx(2.0, rel=0.03)
    assert abs(res["agreement"]["max_abs_pct_linear"]["r"]) < 5.0
    assert (tmp_path / "compare_models.png").exists()
