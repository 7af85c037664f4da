"""Issue 23: the quick study decides the full study's questions.

The quick settings and their window search (on a stand-in pass/fail rule: which speeds run, what limit and
critical speed come out, what happens outside the window), the verdict blocks and the comparison with
docs/results.md (it fires on a constructed difference), the ablation controllers and the reading of the
ablations, and the progress display. All fast; the quick study end to end is tests/test_reproduce.py's
(slow)."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from lmpcc.study import ablation, reference, scope
from lmpcc.study.progress import StudyProgress, format_duration
from lmpcc.study.runner import RunRecord
from lmpcc.study.settings import (
    ABLATIONS,
    CONTROLLERS,
    FULL,
    QUICK,
    StudySettings,
    controller_fields,
    critical_speed_status,
)
from lmpcc.study.sweep import limit_speed, next_speed, remaining_runs

FULL_STUDY = reference.reference_for(reference.DEFAULT_REFERENCE, "highfidelity")


def _search(limit: float, start: float, window=QUICK.window_kmh, res=QUICK.resolution_kmh):
    """The speeds one cell runs, from ``start``, when it passes exactly up to ``limit`` (monotone)."""
    passed: dict[float, bool] = {}
    v = start
    while v is not None:
        passed[v] = v <= limit + 1e-9
        v = next_speed(passed, res, window)
    return passed


# ---- the quick settings and their search --------------------------------------------------------------
def test_quick_settings_select_the_critical_speed_region():
    assert QUICK.seeds == (0, 1, 2) and QUICK.solver == "rti" and QUICK.resolution_kmh == 1.0
    assert QUICK.scenarios == ("dlc-ca",) and not QUICK.bound and not QUICK.paper_case and QUICK.ablations
    lo, hi = QUICK.window_kmh
    # the window brackets the full study's critical speed (docs/results.md) with room on both sides
    crit = FULL_STUDY.critical_kmh
    assert crit is not None and lo + 3 <= crit <= hi - 3
    # each controller starts inside it, at its median limit on the fast path (docs/results.md: 66 / 69 / 69)
    assert [QUICK.start_for(c) for c in CONTROLLERS] == [66.0, 69.0, 69.0]
    assert QUICK.start_for("oracle") == 69.0  # not listed: the window's centre
    # the full study keeps its grid search on both courses, the bound and the 65 km/h case
    assert FULL.window_kmh is None and FULL.scenarios == ("dlc", "dlc-ca") and FULL.bound and FULL.paper_case
    assert FULL.searched_kmh == (60.0, 75.0) and QUICK.searched_kmh == (64.0, 74.0)


@pytest.mark.parametrize("limit", [64.0, 65.0, 66.0, 67.0, 68.0, 69.0, 70.0, 71.0, 72.0, 73.0])
@pytest.mark.parametrize("start", [66.0, 69.0])
def test_the_window_search_finds_every_limit_inside_it_at_1_kmh(limit, start):
    passed = _search(limit, start)
    assert limit_speed(passed)[:2] == (limit, limit + 1.0)
    # two runs when the start is the limit; from a start 7 km/h off, one more than a bisection of the window
    assert len(passed) == 2 if limit == start else 2 <= len(passed) <= 7
    assert all(64.0 <= v <= 74.0 for v in passed)


def test_a_limit_outside_the_window_stops_at_its_edge():
    above = _search(80.0, 69.0)
    assert limit_speed(above) == (74.0, None, 74.0) and max(above) == 74.0 and len(above) <= 5
    below = _search(50.0, 66.0)
    assert limit_speed(below) == (None, 64.0, None) and min(below) == 64.0
    # without a window a cell that has not bracketed its limit is done (the full study's grid search)
    assert next_speed({66.0: True}, 1.0) is None and next_speed({60.0: True, 65.0: False}, 1.0) == 63.0
    assert remaining_runs({66.0: True, 67.0: False}, 1.0, (64, 74)) == 0
    assert remaining_runs({66.0: True}, 1.0, (64, 74)) == 2
    assert remaining_runs({60.0: True, 65.0: False}, 1.0) == 3


def _summary(limits_by_seed: dict[int, float], start: float = 66.0) -> dict:
    """The sweep summary of the baseline on DLC-CA whose seed k passes exactly up to limits_by_seed[k]."""
    results = []
    for seed, lim in limits_by_seed.items():
        passed = _search(lim, start)
        limit, first, highest = limit_speed(passed)
        results.append({"scenario": "dlc-ca", "controller": "mpcc", "seed": seed, "limit_kmh": limit,
                        "first_fail_kmh": first, "highest_pass_kmh": highest,
                        "runs": [{"speed_kmh": v, "passed": p} for v, p in sorted(passed.items())]})
    return {"results": results}


def test_the_critical_speed_is_found_or_said_to_lie_outside_the_window():
    assert critical_speed_status(_summary({0: 66, 1: 66, 2: 68})) == (69.0, "found")
    assert critical_speed_status(_summary({0: 66, 1: 90, 2: 68})) == (None, "above")
    assert critical_speed_status(_summary({0: 50, 1: 50, 2: 50})) == (64.0, "at or below")
    assert critical_speed_status({"results": []}) == (None, "none")


def test_outside_the_window_the_closed_loop_claims_are_not_tested_and_the_report_says_why():
    claims = [{"number": n, "verdict": "holds", "reason": ""} for n in range(1, 7)]
    for status in ("above", "at or below"):
        out = scope.censor_claims(claims, QUICK, (None, status), 65.0)
        assert [c["verdict"] for c in out] == ["not tested"] * 4 + ["holds", "not tested"]
        assert "search window 64-74 km/h: not judged (the numbers shown are at 65 km/h)" in out[0]["reason"]
        assert any("claims 1-4 and 6 are not tested" in n for n in scope.edge_notes(QUICK, (64.0, status), {}))
    # the full study's grid search keeps its verdicts (it judges at the paper's speed without a critical one)
    assert scope.censor_claims(claims, FULL, (None, "above")) == claims
    assert scope.censor_claims(claims, QUICK, (69.0, "found")) == claims
    limits = {"lmpcc-stp": {"dlc-ca": {"available": True, "limit_kmh_median": 74.0}}}
    assert "at least 74" in scope.edge_notes(QUICK, (69.0, "found"), limits)[0]


def test_the_report_says_what_the_quick_study_leaves_out():
    text = " ".join(scope.left_out(QUICK))
    for part in ("DLC sweeps", "64-74 km/h", "oracle", "65 km/h"):
        assert part in text, part
    assert "solver" not in text  # both on the fast path
    assert scope.left_out(FULL) == []
    assert "the ipopt solver in the sweeps and closed loops instead of rti" in scope.left_out(
        StudySettings(solver="ipopt"))
    assert "ablations" in " ".join(scope.left_out(StudySettings(ablations=False)))


def test_bad_window_settings_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="window_kmh"):
        StudySettings(window_kmh=(70.0, 64.0))
    with pytest.raises(ValueError, match="outside window_kmh"):
        StudySettings(window_kmh=(64.0, 74.0), start_kmh={"mpcc": 80.0})
    with pytest.raises(ValueError, match="without window_kmh"):
        StudySettings(start_kmh={"mpcc": 66.0})
    with pytest.raises(ValueError, match="scenarios"):
        StudySettings(scenarios=("dlc",))
    s = StudySettings(window_kmh=(64, 74), start_kmh={"mpcc": 66})
    assert s.start_kmh == (("mpcc", 66.0),) and s.window_kmh == (64.0, 74.0)


def test_the_command_line_moves_or_drops_the_window():
    import argparse

    from lmpcc.commands.reproduce import register, settings_from_args

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())

    def settings(*argv):
        return settings_from_args(parser.parse_args(["reproduce", "--out", "x", "--quick", *argv]))

    s = settings("--window", "67:80")
    assert s.window_kmh == (67.0, 80.0) and dict(s.start_kmh) == {"lmpcc-gp": 69.0, "lmpcc-stp": 69.0}
    assert settings("--speeds", "60,65").window_kmh is None
    assert settings("--no-ablations").ablations is False
    with pytest.raises(ValueError, match="exclusive"):
        settings("--speeds", "60,65", "--window", "64:74")


def test_run_sweep_searches_the_window_and_tells_the_tracker(tmp_path):
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.sweep import run_sweep

    class Tracker:
        def __init__(self):
            self.expected, self.records = [], []

        def expect(self, n):
            self.expected.append(n)

        def record(self, rec):
            self.records.append(rec.state)

    tr = Tracker()
    summary = run_sweep(SimulationSpec(scenario="dlc-ca", controller="mpcc"), [66.0], seeds=[0, 1], bisect=True,
                        window=(64.0, 74.0), resolution=1.0, jobs=1, progress=False, out=tmp_path / "s",
                        task=_stand_in_task, tracker=tr)
    lims = {r["seed"]: r["limit_kmh"] for r in summary["results"]}
    assert lims == {0: 66.0, 1: 68.0} and summary["window_kmh"] == [64.0, 74.0]
    runs = {r["seed"]: [x["speed_kmh"] for x in r["runs"]] for r in summary["results"]}
    assert runs == {0: [66.0, 67.0], 1: [66.0, 67.0, 68.0, 69.0, 70.0]}
    assert tr.records == ["done"] * 7 and tr.expected[0] == 2 + 4 and tr.expected[-1] == 7
    with pytest.raises(ValueError, match="outside the window"):
        run_sweep(SimulationSpec(scenario="dlc-ca"), [80.0], window=(64, 74), bisect=True, jobs=1, progress=False,
                  task=_stand_in_task)


def _stand_in_task(spec):
    """Passes DLC-CA up to 66 km/h at seed 0 and up to 68 at seed 1 (a sweep row without a simulation)."""
    from lmpcc.study.cache import TaskOutput

    ok = spec.speed_kmh <= {0: 66.0, 1: 68.0}[spec.seed]
    return TaskOutput({"speed_kmh": spec.speed_kmh, "passed": ok, "status": "completed", "reason": "",
                       "x_first": None if ok else 150.0})


# ---- the comparison with docs/results.md ---------------------------------------------------------------
def _claims(verdicts):
    return [{"number": n, "verdict": v, "reason": f"reason {n}"} for n, v in enumerate(verdicts, start=1)]


def test_docs_results_md_holds_the_full_studys_verdict_block():
    assert FULL_STUDY is not None and sorted(FULL_STUDY.verdicts) == [1, 2, 3, 4, 5, 6]
    assert FULL_STUDY.attrs["study"] == "full" and FULL_STUDY.attrs["seeds"] == "0,1,2"


def test_the_verdict_comparison_fires_on_a_constructed_difference(tmp_path):
    ref = ["partly holds", "holds", "holds", "holds", "holds", "holds"]
    f = tmp_path / "results.md"
    f.write_text("# Results\n\nprose\n\n" + reference.verdict_block(
        _claims(ref), {"study": "full", "plant": "highfidelity", "critical_kmh": 69.0}) + "\n")
    same = reference.compare(_claims(ref), f, plant="highfidelity", critical_kmh=69.0)
    assert same["found"] and same["same"] and same["differences"] == []
    assert "**The same verdicts as" in "\n".join(reference.format_comparison(same))
    ours = list(ref)
    ours[4] = "partly holds"  # claim 5
    diff = reference.compare(_claims(ours), f, plant="highfidelity", critical_kmh=68.0)
    assert diff["same"] is False
    assert diff["differences"] == [{"claim": 5, "ours": "partly holds", "reference": "holds"}]
    text = "\n".join(reference.format_comparison(diff, _claims(ours)))
    assert "1 verdict(s) differ" in text and "claim 5: **partly holds** here, **holds** in" in text
    assert "reason 5" in text and "(the critical speed is 68 km/h here, 69 km/h there):" in text
    # another plant has no reference there; a missing file is said, not raised
    assert "no full-study verdict block for the commonroad plant" in reference.compare(
        _claims(ref), f, plant="commonroad")["error"]
    assert reference.compare(_claims(ref), tmp_path / "none.md", plant="highfidelity")["found"] is False


@pytest.mark.parametrize("body, message", [
    ("| 1 | holds |\n", "no closing"),
    ("| 7 | holds |\n<!-- /lmpcc:verdicts -->", "not a number 1-6"),
    ("| 1 | maybe |\n<!-- /lmpcc:verdicts -->", "verdict 'maybe' is invalid"),
    ("| 1 | holds |\n| 1 | holds |\n<!-- /lmpcc:verdicts -->", "listed twice"),
])
def test_a_broken_verdict_block_is_named_with_its_line(tmp_path, body, message):
    text = "<!-- lmpcc:verdicts study=full plant=highfidelity -->\n| claim | verdict |\n|---|---|\n" + body
    with pytest.raises(ValueError, match=message):
        reference.read_verdict_tables(text, "x.md")
    f = tmp_path / "x.md"
    f.write_text(text)
    assert message.split()[0] in reference.compare(_claims(["holds"] * 6), f, plant="highfidelity")["error"]


def test_a_verdict_block_reads_back_bold_verdicts_and_extra_columns():
    text = ("<!-- lmpcc:verdicts study=quick plant=highfidelity critical_kmh=none -->\n| claim | verdict | why |\n"
            "|---|---|---|\n| 1 | **holds** | x |\n<!-- /lmpcc:verdicts -->\n")
    (t,) = reference.read_verdict_tables(text)
    assert t.verdicts == {1: "holds"} and t.critical_kmh is None and t.attrs["study"] == "quick"
    with pytest.raises(ValueError, match="one word"):
        reference.verdict_block(_claims(["holds"]), {"plant": "two words"})


# ---- the ablations ---------------------------------------------------------------------------------------
def test_the_ablations_are_each_lmpcc_without_one_part():
    models = {"gp": "/m/gp", "stp": "/m/stp"}
    assert controller_fields("lmpcc-stp-mean", models) == {"controller": "lmpcc", "model": "/m/stp",
                                                            "variance": "none"}
    assert controller_fields("lmpcc-gp-var", models)["mean"] == "zero"
    assert {p for p, _ in ABLATIONS.values()} == {"lmpcc-gp", "lmpcc-stp"}
    from lmpcc.control.learned import LMPCCOptions
    from lmpcc.simulation import SimulationSpec

    with pytest.raises(ValueError, match="nothing learned"):
        LMPCCOptions(mean="zero", variance="none")
    with pytest.raises(ValueError, match="mean = 'none' is invalid"):
        LMPCCOptions(mean="none")
    with pytest.raises(ValueError, match="only 'lmpcc' has a learned mean"):
        SimulationSpec(mean="zero")


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    from test_targets import known_mismatch, synthetic_log

    from lmpcc.cli import main
    from lmpcc.data.log import write_log

    root = tmp_path_factory.mktemp("ablation")
    log = synthetic_log(n_steps=60, speed=15.0, mismatch=known_mismatch, noise=True, seed=0)
    write_log(root / "log.parquet", log.frame, log.metadata)
    assert main(["train", "--logs", str(root / "log.parquet"), "--model", "gp", "--n-dict", "15", "--max-iter", "3",
                 "--no-progress", "--out", str(root / "gp")]) == 0
    return root / "gp"


def test_the_ablation_hooks_keep_one_part_of_the_model(small_model):
    from lmpcc.control.learned import LMPCCOptions, learned_hook
    from lmpcc.learn import MismatchModel

    model = MismatchModel.load(small_model)
    x6 = np.array([0.0, 0.0, 0.0, 17.0, 0.3, 0.2])
    u3 = np.array([0.03, -300.0, 200.0])
    for export in ("closed_form", "linearised"):
        hooks = {m: learned_hook(model, LMPCCOptions(export=export, mean=m)) for m in ("learned", "zero")}
        mean_only = learned_hook(model, LMPCCOptions(export=export, variance="none"))
        assert mean_only.n_var == 0 and hooks["zero"].n_var == 2
        X = np.zeros((1, 10))
        X[0, :6], X[0, 7:10] = x6, u3
        out = {}
        for name, h in (*hooks.items(), ("mean_only", mean_only)):
            p = h.stage_parameters(X, np.zeros((1, 4)))[0] if h.n_params else None
            mean, var = h.evaluate(x6, u3, p)
            out[name] = (np.asarray(mean).ravel(), None if var is None else np.asarray(var).ravel())
        assert np.abs(out["learned"][0]).max() > 1.0  # the model has a mean here ...
        assert np.all(out["zero"][0] == 0.0)  # ... the variance-only hook none
        np.testing.assert_allclose(out["zero"][1], out["learned"][1], rtol=1e-12)  # the same variance
        np.testing.assert_allclose(out["mean_only"][0], out["learned"][0], rtol=1e-12)


def test_the_ablation_controllers_build(small_model):
    """Each ablation as the study runs it: its SimulationSpec, built into an L-MPCC of the fast path."""
    from lmpcc.simulation.controllers import make_controller
    from lmpcc.simulation.plants import make_plant
    from lmpcc.study.settings import sim_spec

    plant = make_plant("highfidelity")
    built = {}
    for label in ("lmpcc-gp-mean", "lmpcc-gp-var"):
        spec = sim_spec(label, "dlc-ca", 69.0, 0, QUICK, {"gp": small_model})
        ctrl = make_controller(spec.controller, plant, solver=spec.solver, model=spec.model, variance=spec.variance,
                               mean=spec.mean, max_obstacles=2)
        built[label] = ctrl
    assert built["lmpcc-gp-mean"].lmpcc_options.variance == "none"
    assert built["lmpcc-gp-var"].lmpcc_options.mean == "zero"
    assert built["lmpcc-gp-var"].params.weights.q_sigma_vy > 0  # the variance cost is kept


def _row(label, passed, beta_deg):
    return {"controller": label, "case": "critical", "available": True, "status": "completed", "passed": passed,
            "peak_sideslip_rad": math.radians(beta_deg)}


@pytest.mark.parametrize("mean_ok, var_ok, source", [
    (True, False, "learned mean"), (False, True, "variance cost"), (False, False, "both together"),
    (True, True, "either part"),
])
def test_the_ablation_reading_follows_its_rule(mean_ok, var_ok, source):
    rows = [_row("mpcc", False, 14.0), _row("lmpcc-stp", True, 8.0), _row("lmpcc-stp-mean", mean_ok, 9.0),
            _row("lmpcc-stp-var", var_ok, 12.0)]
    by = {r["controller"]: r for r in ablation.read_ablations(rows)}
    assert by["lmpcc-stp"]["source"] == source and by["lmpcc-gp"]["source"] == "not run"
    assert by["lmpcc-stp"]["sideslip_share_pct"]["mean"] == pytest.approx(100 * 5 / 6)
    assert by["lmpcc-stp"]["sideslip_share_pct"]["var"] == pytest.approx(100 * 2 / 6)
    if source == "either part":
        assert "the mean carries more" in by["lmpcc-stp"]["reading"]
    rows[1] = _row("lmpcc-stp", False, 13.0)
    assert {r["controller"]: r for r in ablation.read_ablations(rows)}["lmpcc-stp"]["source"] == "no gain"
    text = "\n".join(ablation.format_ablations(ablation.read_ablations(rows), 69.0, 0))
    assert "| L-MPCC+STP | failed |" in text and "Rule:" in text


# ---- progress ---------------------------------------------------------------------------------------------
class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_progress_counts_runs_and_the_time_left_for_the_stage_and_the_study():
    clock, stream = _Clock(), io.StringIO()
    display = StudyProgress({"collect": 2, "sweep-mpcc": 6}, stream=stream, clock=clock)
    display.on_stage("collect", "running", None)
    tr = display.tracker("collect")
    tr.expect(2)
    clock.t = 10.0
    tr.record(RunRecord(None, "k", None, "done"))
    assert display.status() == ("lmpcc reproduce: collect 1/~2 runs, ~10 s left | study 1/~8 runs, "
                                "~1 min 10 s left")
    tr.record(RunRecord(None, "k", None, "cached"))
    display.on_stage("collect", "done", type("R", (), {"wall_time": 10.0, "key": "a" * 64, "result": {}})())
    assert "stage collect: done in 10 s" in stream.getvalue()
    display.on_stage("sweep-mpcc", "running", None)
    sw = display.tracker("sweep-mpcc")
    clock.t = 20.0
    sw.record(RunRecord(None, "k", None, "done"))
    sw.expect(4)
    assert display.status() == "lmpcc reproduce: sweep-mpcc 1/~4 runs, ~30 s left | study 3/~6 runs, ~30 s left"
    assert stream.getvalue().splitlines()[-1] == display.status()  # a file gets a line per update
    assert format_duration(3725) == "1 h 02 min" and format_duration(None) == "?"


def test_no_progress_hides_the_progress_lines_but_not_the_stage_lines():
    stream = io.StringIO()
    display = StudyProgress({"collect": 1}, enabled=False, stream=stream)
    display.on_stage("collect", "running", None)
    display.tracker("collect").record(RunRecord(None, "k", None, "done"))
    display.on_stage("collect", "cached", type("R", (), {"key": "b" * 64, "result": {"runs": [1, 2]}})())
    assert stream.getvalue() == f"lmpcc reproduce: stage collect: cached ({'b' * 12})\n"
    assert display.trackers["collect"].total == 2  # a stage found whole counts the runs it holds


def test_summary_keys_of_the_comparison_are_plain_json():
    documented = [FULL_STUDY.verdicts[n] for n in range(1, 7)]
    ours = ["does not hold" if n == 2 else v for n, v in enumerate(documented, start=1)]
    cmp = reference.compare(_claims(ours), reference.DEFAULT_REFERENCE, plant="highfidelity", critical_kmh=67.0)
    assert json.loads(json.dumps(cmp))["differences"] == [
        {"claim": 2, "ours": "does not hold", "reference": documented[1]}]


def test_the_studys_stages_share_one_embedded_cluster(tmp_path):
    """With jobs > 1 and no --scheduler, every stage's runner connects to the study's one cluster (started on
    first need, its workers kept from stage to stage) and the study closes it."""
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.paper_stages import Study
    from lmpcc.study.stages import StageGraph
    from lmpcc.study.sweep import run_sweep

    notes = []
    study = Study(tmp_path, QUICK, 2, None, notes.append, StageGraph(tmp_path))
    try:
        address = study.workers()
        assert address.startswith("tcp://") and study.workers() == address
        for seeds in ([0], [1]):  # two "stages" on the same workers
            out = run_sweep(SimulationSpec(scenario="dlc-ca"), [66.0], seeds=seeds, bisect=True, window=(64, 74),
                            progress=False, scheduler=address, task=_stand_in_task, jobs=2)
            assert out["complete"] and out["scheduler"] == address
    finally:
        study.close()
    assert study._cluster is None and notes == ["started 2 local worker process(es) for the study"]
    assert Study(tmp_path, QUICK, 1, None, notes.append, StageGraph(tmp_path)).workers() is None
