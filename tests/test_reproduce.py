"""lmpcc reproduce: the stage graph and its cache, the critical speed, the controller map, the claims on
synthetic numbers, the tables and the figures on small synthetic logs (fast); the --quick study end to end
(slow)."""

from __future__ import annotations

import csv
import io
import json
import math
import time

import numpy as np
import pandas as pd
import pytest

from lmpcc.study import figures, report
from lmpcc.study.settings import (
    BOUND,
    CONTROLLERS,
    QUICK,
    StudySettings,
    controller_fields,
    critical_speed,
    lmpcc_available,
    sim_spec,
)
from lmpcc.study.stages import StageGraph, StageIncomplete


# ---- stage graph ------------------------------------------------------------------------------------
def _graph(tmp_path, calls, **kw):
    g = StageGraph(tmp_path, **kw)

    def fn(name, value):
        def run(folder):
            calls.append(name)
            (folder / "out.txt").write_text(str(value))
            return {"value": value}
        return run

    return g, fn


def test_stages_are_cached_by_their_inputs_and_downstream_keys_follow(tmp_path):
    calls = []
    g, fn = _graph(tmp_path, calls)
    a = g.stage("a", {"x": 1}, fn("a", 1))
    b = g.stage("b", {"y": 2}, fn("b", 2), deps={"a": a})
    assert a.state == b.state == "done" and (b.folder / "out.txt").read_text() == "2"
    assert calls == ["a", "b"]
    # same inputs: both cached, nothing runs
    g2, fn2 = _graph(tmp_path, calls)
    a2 = g2.stage("a", {"x": 1}, fn2("a", 1))
    b2 = g2.stage("b", {"y": 2}, fn2("b", 2), deps={"a": a2})
    assert (a2.state, b2.state) == ("cached", "cached") and calls == ["a", "b"]
    assert b2.result == {"value": 2} and b2.key == b.key
    # an upstream change gives the downstream stage a new key: it runs again, in its own folder
    a3 = g2.stage("a", {"x": 10}, fn2("a", 10))
    b3 = g2.stage("b", {"y": 2}, fn2("b", 2), deps={"a": a3})
    assert b3.state == "done" and b3.key != b.key and b3.folder != b.folder
    assert calls == ["a", "b", "a", "b"]
    # forced stages run again
    g4, fn4 = _graph(tmp_path, calls, force={"b"})
    assert g4.stage("a", {"x": 1}, fn4("a", 1)).state == "cached"
    assert g4.stage("b", {"y": 2}, fn4("b", 2), deps={"a": a}).state == "done"


def test_an_incomplete_stage_leaves_no_folder_and_reruns(tmp_path):
    g = StageGraph(tmp_path)

    def stopped(folder):
        (folder / "partial.txt").write_text("x")
        raise StageIncomplete("stopped by SIGINT")

    with pytest.raises(StageIncomplete):
        g.stage("s", {}, stopped)
    assert g.cached("s", {}) is None
    assert not g.folder("s", {}).exists()
    assert g.stage("s", {}, lambda folder: {"ok": True}).state == "done"
    assert g.cached("s", {}).result == {"ok": True}


def test_a_stage_function_must_return_a_dict(tmp_path):
    with pytest.raises(TypeError, match="expected a dict"):
        StageGraph(tmp_path).stage("s", {}, lambda folder: 3)


# ---- settings, controllers, critical speed -------------------------------------------------------------
def test_settings_refuse_bad_values_naming_the_field():
    with pytest.raises(ValueError, match="plant"):
        StudySettings(plant="go-kart")
    with pytest.raises(ValueError, match="seeds"):
        StudySettings(seeds=())
    with pytest.raises(ValueError, match="n_dict"):
        StudySettings(n_dict=1)
    with pytest.raises(ValueError, match="speed_kmh"):
        StudySettings(sweep_speeds_kmh=(5.0,))
    assert QUICK.seeds == (0, 1, 2) and QUICK.solver == "rti"
    with pytest.raises(ValueError, match="stp_init = 'warm' is invalid"):
        StudySettings(stp_init="warm")


def test_command_line_overrides_the_sweep_grid():
    import argparse

    from lmpcc.commands.reproduce import register, settings_from_args

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["reproduce", "--out", "x", "--speeds", "60:70:5", "--resolution", "2"])
    s = settings_from_args(args)
    assert s.sweep_speeds_kmh == (60.0, 65.0, 70.0) and s.resolution_kmh == 2.0 and s.stp_init == "both"


def test_controllers_are_data():
    assert CONTROLLERS == ("mpcc", "lmpcc-gp", "lmpcc-stp") and BOUND == "oracle"
    assert controller_fields("mpcc") == {"controller": "mpcc"}
    with pytest.raises(ValueError, match="allowed"):
        controller_fields("lqr")
    spec = sim_spec("mpcc", "dlc-ca", 65, 1, QUICK)
    assert (spec.controller, spec.speed_kmh, spec.seed, spec.solver) == ("mpcc", 65.0, 1, "rti")
    if lmpcc_available():
        fields = controller_fields("lmpcc-stp", {"stp": "/m/stp"})
        assert fields["controller"] == "lmpcc" and fields["model"].endswith("stp")
    else:
        with pytest.raises(ValueError, match="not available in this build"):
            controller_fields("lmpcc-gp", {"gp": "/m/gp"})


def test_critical_speed_is_the_highest_first_failure_over_the_seeds():
    res = [{"scenario": "dlc-ca", "controller": "mpcc", "seed": k, "first_fail_kmh": v} for k, v in enumerate((67, 68, 66))]
    assert critical_speed({"results": res}) == 68
    res[1]["first_fail_kmh"] = None  # a seed that never failed: no speed fails at every seed
    assert critical_speed({"results": res}) is None
    assert critical_speed({"results": []}) is None


# ---- claims and tables ----------------------------------------------------------------------------------
def _row(label, passed, rms, beta=0.05, vmean=17.0, ax_after=2.0, x=None, side=None):
    r = report._empty_row(label, "critical", "dlc-ca", 66.0)
    r.update(available=True, state="done", status="completed", passed=passed, x_first_m=x, side=side,
             boundary=None if passed else "E_right", peak_sideslip_rad=beta, peak_vy_mps=beta * 18,
             mean_speed_dlc_mps=vmean, peak_ax_after_mps2=ax_after,
             **{f"rms_true_{c}_{report.CHANNEL_UNITS[c]}": v for c, v in zip(report.CHANNELS, rms)})
    return r


def _limits(b, s):
    return {"mpcc": {"dlc-ca": {"available": True, "limit_kmh_median": b}},
            "lmpcc-stp": {"dlc-ca": {"available": True, "limit_kmh_median": s}}}


def test_claims_hold_on_numbers_like_the_papers():
    rows = report.add_reductions([
        _row("mpcc", False, (1000, 800, 0.02), beta=0.08, ax_after=3.0, x=131.0, side="right"),
        _row("lmpcc-gp", True, (800, 700, 0.02), beta=0.06, vmean=17.0, ax_after=2.5),
        _row("lmpcc-stp", True, (650, 600, 0.008), beta=0.015, vmean=17.5, ax_after=2.0),
    ])
    assert rows[2]["red_true_fy_front_vs_mpcc_pct"] == pytest.approx(35.0)
    assert rows[0]["red_true_fy_front_vs_mpcc_pct"] is None
    got = {c["number"]: c for c in report.claims(rows, _limits(60, 66), speed_kmh=66)}
    assert [got[n]["verdict"] for n in range(1, 7)] == ["holds"] * 6
    assert "-35.0 %" in got[2]["ours"]


def test_claims_that_fail_say_so_with_a_reason():
    rows = report.add_reductions([
        _row("mpcc", True, (1000, 800, 0.02)),
        _row("lmpcc-gp", True, (800, 700, 0.02), ax_after=1.5),
        _row("lmpcc-stp", False, (1200, 750, 0.03), beta=0.2, vmean=16.0, ax_after=1.9, x=120.0, side="left"),
    ])
    got = {c["number"]: c for c in report.claims(rows, _limits(66, 66))}
    assert got[1]["verdict"] == "does not hold" and got[1]["reason"] == "the baseline passes"
    assert got[2]["verdict"] == "partly holds" and got[3]["verdict"] == "does not hold"
    assert got[4]["verdict"] == "does not hold" and got[5]["verdict"] == "does not hold"
    assert got[6]["verdict"] == "partly holds"


def test_claim_6_compares_with_the_controllers_that_reached_the_run_out():
    rows = report.add_reductions([
        _row("mpcc", False, (1000, 800, 0.02), ax_after=None, x=150.0, side="right"),
        _row("lmpcc-gp", True, (800, 700, 0.02), ax_after=2.5),
        _row("lmpcc-stp", True, (650, 600, 0.008), ax_after=2.0),
    ])
    got = {c["number"]: c for c in report.claims(rows, _limits(60, 66), speed_kmh=66)}
    assert got[6]["verdict"] == "partly holds" and got[6]["reason"] == "compared with GP only"
    assert "MPCC did not reach the run-out" in got[6]["ours"]
    rows[2]["peak_ax_after_mps2"] = None
    got = {c["number"]: c for c in report.claims(rows, _limits(60, 66), speed_kmh=66)}
    assert got[6]["verdict"] == "not tested" and got[6]["ours"] == "L-MPCC+STP did not reach the run-out"


def test_claims_without_the_lmpcc_are_not_tested_not_faked():
    rows = [_row("mpcc", False, (1000, 800, 0.02), x=125.0, side="right"),
            report.unavailable_row("lmpcc-gp", "critical", "dlc-ca", 66.0),
            report.unavailable_row("lmpcc-stp", "critical", "dlc-ca", 66.0)]
    got = report.claims(report.add_reductions(rows), {"mpcc": {"dlc-ca": {"available": True, "limit_kmh_median": 66}}})
    assert {c["verdict"] for c in got} == {"not tested"}
    assert "the baseline part matches" in got[0]["reason"]
    csv_rows = list(csv.DictReader(io.StringIO(report.results_csv(rows))))
    assert list(csv_rows[0]) == list(report.RESULT_COLUMNS)
    assert csv_rows[1]["status"] == report.NOT_AVAILABLE and csv_rows[1]["rms_true_fy_front_N"] == ""


def test_markdown_tables_name_unavailable_controllers():
    rows = [_row("mpcc", False, (1000, 800, 0.02), x=125.0, side="right"),
            report.unavailable_row("lmpcc-stp", "critical", "dlc-ca", 66.0)]
    limits = {"mpcc": {"dlc": {"available": True, "limit_kmh_min": 66, "limit_kmh_median": 67, "limit_kmh_max": 70},
                       "dlc-ca": {"available": True, "limit_kmh_min": 66, "limit_kmh_median": 66, "limit_kmh_max": 66}},
              "lmpcc-stp": {"dlc": {"available": False}, "dlc-ca": {"available": False}}}
    ctx = {"settings": StudySettings(solver="rti"), "plant": "highfidelity", "quick": False,
           "critical_speed_kmh": 66.0, "lmpcc_available": False}
    md = report.format_results_md(rows, {"stp": {"failed": True, "error": "boom"}}, limits, ctx)
    assert "66 / 67 / 70" in md and report.NOT_AVAILABLE in md and "failed: boom" in md
    assert "left at x = 125 m" in md
    # --quick sweeps DLC-CA only: its DLC column says so
    md = report.format_results_md(rows, {}, limits, {**ctx, "settings": QUICK, "quick": True})
    assert "| MPCC | not swept (no claim needs it) | 66 / 66 / 66 |" in md
    text = report.format_report(report.claims(rows, limits), ctx, 66.0)
    assert "**not tested**" in text and "Set-up differences" in text


# ---- figures on synthetic logs --------------------------------------------------------------------------
def _log(offset=0.0, n=120):
    x = np.linspace(60, 260, n)
    y = 3.0 * np.exp(-((x - 150) / 20) ** 2) + offset
    t = np.linspace(0, 12, n)
    return pd.DataFrame({
        "t": t, "true_X": x, "true_Y": y, "true_psi": np.gradient(y, x), "true_vx": 18 + 0 * x,
        "true_vy": 0.3 * np.sin(x / 10), "true_beta": 0.02 * np.sin(x / 10), "true_ax": 0.5 * np.cos(x / 7),
        "true_ay": 6 * np.sin(x / 12), "true_fx_front": 200 + 0 * x, "true_fx_rear": 300 + 0 * x,
        "true_r": 0.2 * np.sin(x / 9), "true_delta": 0.05 * np.sin(x / 9),
        "true_fy_front": 1000 * np.sin(x / 9), "model_fy_front": 900 * np.sin(x / 9),
        "true_fy_rear": 800 * np.sin(x / 9), "model_fy_rear": 700 * np.sin(x / 9),
        "model_r_next": 0.19 * np.sin(x / 9),
    })


def test_log_metrics_from_a_run_log():
    m = report.log_metrics(_log(), x_out=200.0)
    assert m["rms_true_fy_front_N"] == pytest.approx(100 * math.sqrt(np.mean(np.sin(np.linspace(60, 260, 120) / 9) ** 2)), rel=1e-9)
    assert m["peak_vy_mps"] <= 0.3 and m["peak_ax_after_mps2"] <= 0.5


def test_figures_from_synthetic_data(tmp_path):
    from lmpcc.scenarios import get_scenario
    from lmpcc.vehicle.params import VehicleParams

    scen = get_scenario("dlc-ca", 18.0, VehicleParams())
    p = figures.plot_fig1({"mpcc": _log(), "oracle": _log(0.3)},
                          {"mpcc": "left at x = 130 m", "mpcc:x_first": 130.0, "oracle": "passed",
                           "lmpcc-stp": report.NOT_AVAILABLE}, scen, tmp_path / "fig1.png", title="test")
    assert p.stat().st_size > 10_000
    limits = report.limits_from_sweeps({"mpcc": {"limits": [{"scenario": "dlc", "limit_kmh_by_seed": {"0": 66, "1": 68},
                                                             "limit_kmh_min": 66, "limit_kmh_median": 67,
                                                             "limit_kmh_max": 68}]}}, ["mpcc", "lmpcc-gp", "oracle"])
    assert limits["mpcc"]["dlc"]["available"] and not limits["mpcc"]["dlc-ca"]["available"]
    assert figures.plot_limits(limits, tmp_path / "limits.png", grid_kmh=(60, 70)).stat().st_size > 10_000
    n = 50
    frame = pd.DataFrame({"run": np.repeat([0, 1], n), "t": np.tile(np.linspace(0, 5, n), 2),
                          "scenario": ["dlc"] * n + ["dlc-ca"] * n, "speed_kmh": 60.0,
                          **{f"{c}_{k}": np.random.default_rng(0).normal(size=2 * n) * (1e3 if c != "dr" else 0.01)
                             for c in ("dfy_front", "dfy_rear", "dr") for k in ("target", "true", "mean")},
                          **{f"{c}_var": np.full(2 * n, 1e4 if c != "dr" else 1e-5) for c in ("dfy_front", "dfy_rear", "dr")}})
    assert figures.plot_mismatch({"gp": frame, "stp": frame}, tmp_path / "mismatch.png").stat().st_size > 10_000
    assert figures.plot_mismatch({}, tmp_path / "empty.png").is_file()


def test_cli_registers_reproduce_and_refuses_bad_input(tmp_path, capsys):
    from lmpcc.cli import main

    assert main(["reproduce", "--out", str(tmp_path / "x"), "--seeds", "a,b"]) == 2
    assert "--seeds" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("")
    assert main(["reproduce", "--out", str(f), "--quick", "--no-progress"]) == 2
    assert "is a file" in capsys.readouterr().err


# ---- the study end to end -------------------------------------------------------------------------------
@pytest.mark.slow
def test_quick_study_writes_every_output_and_reruns_from_the_cache(tmp_path):
    """README's main job end to end: every output, the six claims compared with docs/results.md, the
    ablations read, what the quick study leaves out named; the rerun comes from the cache."""
    from lmpcc.cli import main
    from lmpcc.study.settings import ABLATIONS

    out = tmp_path / "quick"
    t0 = time.perf_counter()
    assert main(["reproduce", "--quick", "--jobs", "2", "--no-progress", "--out", str(out)]) == 0
    first = time.perf_counter() - t0
    for name in ("fig1.png", "mismatch.png", "limits.png", "results.md", "results.csv", "report.md", "summary.json"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and len(s["claims"]) == 6 and s["settings"]["seeds"] == [0, 1, 2]
    assert s["critical_status"] == "found" and 64 < s["critical_speed_kmh"] <= 74 and s["claims_case"] == "critical"
    assert {r["controller"] for r in s["closed_loop"] if r["available"]} == set(CONTROLLERS) | set(ABLATIONS)
    assert [r["status"] for r in s["closed_loop"] if r["controller"] == BOUND] == [
        "not run: this study leaves the bound out"]
    assert {r["case"] for r in s["closed_loop"]} == {"critical"}
    assert all(s["limits"]["mpcc"]["dlc-ca"][k] is not None for k in ("limit_kmh_min", "limit_kmh_median"))
    assert [a["controller"] for a in s["ablations"]] == ["lmpcc-gp", "lmpcc-stp"]
    assert s["reference"]["found"] and s["reference"]["same"] in (True, False)
    report_md = (out / "report.md").read_text()
    assert "## Against the full study" in report_md and "leaves out or does otherwise" in report_md
    assert "<!-- lmpcc:verdicts study=quick" in report_md
    t0 = time.perf_counter()
    assert main(["reproduce", "--quick", "--jobs", "2", "--no-progress", "--out", str(out)]) == 0
    again = time.perf_counter() - t0
    s2 = json.loads((out / "summary.json").read_text())
    assert all(st["state"] == "cached" for st in s2["stages"].values())
    assert s2["claims"] == s["claims"] and again < 60 and again < first


def test_share_of_the_oracle_gap_closed():
    limits = {c: {"dlc": {"limit_kmh_median": v}, "dlc-ca": {"limit_kmh_median": w}}
              for c, v, w in (("mpcc", 63, 66), ("lmpcc-stp", 69, 68), ("oracle", 75, 66))}
    report.add_gap_closed(limits)
    assert limits["lmpcc-stp"]["dlc"]["gap_closed_pct"] == pytest.approx(50.0)
    assert limits["lmpcc-stp"]["dlc-ca"]["gap_closed_pct"] is None  # the bound is not above the baseline
    assert limits["mpcc"]["dlc"]["gap_closed_pct"] is None and limits["oracle"]["dlc"]["gap_closed_pct"] is None
