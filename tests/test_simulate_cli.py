"""``lmpcc simulate`` and ``lmpcc sweep`` through the command line."""

from __future__ import annotations

import json

import pytest

from lmpcc.cli import main
from lmpcc.data.log import read_log
from lmpcc.study.sweep import limit_speed, parse_speeds


def test_simulate_short_pursuit_run_writes_log_summary_and_figure(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        [
            "simulate",
            "--scenario",
            "dlc-ca",
            "--speed",
            "50",
            "--controller",
            "pursuit",
            "--plant",
            "highfidelity",
            "--out",
            str(out),
            "--t-max",
            "1",
            "--seed",
            "3",
            "--no-progress",
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "timeout" and summary["passed"] is False
    assert summary["speed_kmh"] == 50 and summary["speed"] == pytest.approx(50 / 3.6)
    assert summary["scenario"] == "dlc-ca" and summary["controller"] == "pursuit" and summary["seed"] == 3
    assert summary["track"]["passed"] is True  # 1 s of the run-up stays on the road
    assert summary["metrics"]["n_steps"] == 20
    assert set(summary["files"]) == {"log", "figure", "summary"}
    assert (out / "run.png").stat().st_size > 10_000
    log = read_log(out / "log.parquet")
    assert len(log.frame) == 20
    assert log.metadata["controller"] == "pursuit" and log.metadata["speed_kmh"] == 50
    assert log.frame["true_vx"].iloc[0] == pytest.approx(50 / 3.6, rel=1e-6)
    assert "PASSED" not in capsys.readouterr().out


def test_simulate_refuses_bad_input(tmp_path, capsys):
    assert main(["simulate", "--speed", "5", "--controller", "pursuit", "--out", str(tmp_path)]) == 2
    assert "speed_kmh = 5.0 is invalid" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["simulate", "--speed", "50", "--controller", "nonsense", "--out", str(tmp_path)])
    assert (
        main(["simulate", "--speed", "50", "--plant", "commonroad", "--mu", "0.8", "--out", str(tmp_path)])
        == 2
    )
    assert "mu = 0.8 is invalid for plant 'commonroad'" in capsys.readouterr().err
    from lmpcc.simulation import SimulationSpec

    with pytest.raises(ValueError, match="SimulationSpec.solver = 'fast' is invalid"):
        SimulationSpec(solver="fast")


def test_speed_grid_and_limit_logic():
    assert parse_speeds("50:80:5") == [50, 55, 60, 65, 70, 75, 80]
    assert parse_speeds("60,55, 72") == [55, 60, 72]
    with pytest.raises(ValueError, match="--speeds"):
        parse_speeds("80:50:5")
    with pytest.raises(ValueError, match="allowed range"):
        parse_speeds("5:20:5")
    assert limit_speed({50: True, 55: True, 60: False, 65: True}) == (55, 60, 65)
    assert limit_speed({50: False, 55: True}) == (None, 50, 55)
    assert limit_speed({50: True, 55: True}) == (55, None, 55)


def test_sweep_bisects_the_pursuit_limit(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(
        [
            "sweep",
            "--scenario",
            "dlc",
            "--controller",
            "pursuit",
            "--speeds",
            "35,55",
            "--bisect",
            "--resolution",
            "10",
            "--jobs",
            "2",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    (res,) = summary["results"]
    speeds = [r["speed_kmh"] for r in res["runs"]]
    # 35 passes, 55 fails; one bisection step at 45 km/h (resolution 10 km/h) decides the limit.
    assert speeds == [35, 45, 55]
    assert res["runs"][0]["passed"] and not res["runs"][2]["passed"]
    assert res["limit_kmh"] in (35, 45) and res["first_fail_kmh"] in (45, 55)
    (folder,) = (out / "dlc" / "pursuit" / "seed0").glob("45kmh-*")
    assert (folder / "summary.json").exists() and (folder / "log.parquet").exists()
    assert res["runs"][1]["folder"] == str(folder.relative_to(out))
    assert "pursuit" in (out / "table.txt").read_text()
    assert "limit" in capsys.readouterr().out


def test_detection_range_only_for_the_obstacle_course():
    from lmpcc.simulation import SimulationSpec

    assert SimulationSpec(scenario="dlc-ca", detection_range=25.0).detection_range == 25.0
    with pytest.raises(ValueError, match=r"detection_range = 25\.0 is invalid for scenario 'dlc'"):
        SimulationSpec(scenario="dlc", detection_range=25.0)


def test_sweep_over_seeds_reports_the_limit_per_seed_and_its_spread(tmp_path):
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.cache import TaskOutput
    from lmpcc.study.sweep import format_table, parse_seeds, run_sweep

    assert parse_seeds("2,0,2") == [0, 2] and parse_seeds("0:3") == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="--seeds"):
        parse_seeds("a,b")
    limits = {0: 62.0, 1: 58.0, 2: 66.0}  # a stand-in run: passes up to a seed-dependent speed

    def fake(spec):
        ok = spec.speed_kmh <= limits[spec.seed]
        return TaskOutput({"speed_kmh": spec.speed_kmh, "passed": ok, "status": "completed",
                           "x_first": None if ok else 130.0})

    summary = run_sweep(SimulationSpec(), [55, 60, 65, 70], bisect=True, resolution=1.0, jobs=1, seeds=[0, 1, 2],
                        out=tmp_path, progress=False, task=fake)
    by_seed = {r["seed"]: r["limit_kmh"] for r in summary["results"]}
    assert by_seed == limits
    (agg,) = summary["limits"]
    assert (agg["limit_kmh_min"], agg["limit_kmh_median"], agg["limit_kmh_max"]) == (58.0, 62.0, 66.0)
    assert summary["seeds"] == [0, 1, 2] and summary["seed"] is None
    assert "58 / 62 / 66" in format_table(summary)
    assert json.loads((tmp_path / "summary.json").read_text())["limits"][0]["limit_kmh_by_seed"] == {
        "0": 62.0, "1": 58.0, "2": 66.0}
    assert any(r["folder"].startswith("dlc/mpcc/seed1/58kmh-") for r in summary["results"][1]["runs"])


def test_a_time_budget_is_for_the_fast_path_and_keys_only_when_set(tmp_path, capsys):
    """--time-budget: rti only (a named error otherwise); a run without it keeps its cache key."""
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.cache import spec_key

    assert main(["simulate", "--speed", "50", "--solver", "ipopt", "--time-budget", "40", "--out", str(tmp_path)]) == 2
    assert "time_budget_ms = 40.0 is invalid with solver = 'ipopt'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="time_budget_ms = -3 is invalid"):
        SimulationSpec(solver="rti", time_budget_ms=-3)
    plain = SimulationSpec(solver="rti")
    assert spec_key(plain) == spec_key(SimulationSpec(solver="rti", time_budget_ms=None))
    assert spec_key(plain) != spec_key(SimulationSpec(solver="rti", time_budget_ms=40.0))


def test_simulate_run_is_the_run_simulate_writes(tmp_path):
    """In memory or in a folder: one run, one summary (the folder adds only its file list)."""
    from lmpcc.simulation import SimulationSpec, simulate, simulate_run

    spec = SimulationSpec(scenario="dlc-ca", speed_kmh=50, controller="pursuit", t_max=1.0)
    run = simulate_run(spec, progress=False)
    written = simulate(spec, tmp_path / "run", progress=False)
    assert set(written["files"]) == {"log", "figure", "summary"} and run.summary["files"] == {}
    for key in set(written) - {"wall_time", "files", "metrics"}:
        assert run.summary[key] == written[key], key
    timing = [k for k in written["metrics"] if k.startswith("solve_time")]
    a, b = run.summary["metrics"], written["metrics"]
    assert timing and all(a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]) for k in set(b) - set(timing))  # NaN: NaN
    log = read_log(tmp_path / "run" / "log.parquet").frame
    assert run.result.log["true_X"].tolist() == log["true_X"].tolist()


def test_sweep_runs_are_the_base_spec_at_each_grid_point(tmp_path):
    """Every run is the base spec with the grid's scenario, controller, seed and speed; the model goes to the
    L-MPCC runs only, the detection range to the obstacle course only."""
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.cache import TaskOutput
    from lmpcc.study.sweep import run_sweep

    model = tmp_path / "model"
    model.mkdir()
    (model / "model.json").write_text("{}")
    seen: list[SimulationSpec] = []

    def record(spec: SimulationSpec) -> TaskOutput:
        seen.append(spec)
        return TaskOutput({"speed_kmh": spec.speed_kmh, "passed": True, "status": "completed"})

    base = SimulationSpec(scenario="dlc-ca", controller="lmpcc", model=str(model), detection_range=25.0, t_max=3.0,
                          solver="rti", estimator="ideal")
    summary = run_sweep(base, [40, 50], scenarios=["dlc", "dlc-ca"], controllers=["mpcc", "lmpcc"], seeds=[1],
                        jobs=1, progress=False, task=record)
    assert summary["runs_done"] == 8 and summary["model"] == str(model) and summary["seed"] == 1
    for spec in seen:
        assert (spec.t_max, spec.solver, spec.estimator, spec.seed) == (3.0, "rti", "ideal", 1)
        assert spec.model == (str(model) if spec.controller == "lmpcc" else None)
        assert spec.detection_range == (25.0 if spec.scenario == "dlc-ca" else None)
    assert {(s.scenario, s.controller, s.speed_kmh) for s in seen} == {
        (sc, c, v) for sc in ("dlc", "dlc-ca") for c in ("mpcc", "lmpcc") for v in (40.0, 50.0)}
    # the base's own scenario, controller and seed when the grid names none
    one = run_sweep(SimulationSpec(controller="pursuit", seed=2), [40], jobs=1, progress=False, task=record)
    assert (one["scenarios"], one["controllers"], one["seeds"]) == (["dlc"], ["pursuit"], [2])


def test_sweep_runs_draw_their_figure_only_when_asked():
    """``lmpcc sweep`` runs carry ``figure`` = ``--figures`` (off by default; not in the cache key);
    ``lmpcc simulate`` draws."""
    from lmpcc.cli import build_parser
    from lmpcc.commands.sweep import base_spec
    from lmpcc.study.cache import spec_key

    parser = build_parser()
    argv = ["sweep", "--speeds", "50,60", "--out", "x"]
    quiet, drawn = (base_spec(parser.parse_args(argv + extra)) for extra in ([], ["--figures"]))
    assert quiet.figure is False and drawn.figure is True
    assert spec_key(quiet) == spec_key(drawn)
    assert base_spec(parser.parse_args(argv)).codegen == "auto"
    assert base_spec(parser.parse_args(argv + ["--no-codegen"])).codegen is False


def test_a_run_without_its_figure_writes_the_rest(tmp_path):
    from lmpcc.simulation import SimulationSpec, simulate

    spec = SimulationSpec(scenario="dlc", speed_kmh=50, controller="pursuit", t_max=0.5, figure=False)
    summary = simulate(spec, tmp_path / "run", progress=False)
    assert set(summary["files"]) == {"log", "summary"}
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["log.parquet", "summary.json"]
    drawn = simulate(spec, tmp_path / "drawn", progress=False, figure=True)  # the call's choice over the spec's
    assert (tmp_path / "drawn" / "run.png").is_file() and "figure" in drawn["files"]
