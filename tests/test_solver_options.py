"""Solver options: compiled NLP derivatives (SolverParams.codegen: the same closed loop as the interpreter,
cached, on by default where a compiler is, refused cleanly or skipped with one warning without one) and the
RTI's extra call after an obstacle appears."""


import numpy as np
import pytest

from lmpcc.control.closed_loop import run
from lmpcc.control.codegen import CodegenError, compile_function
from lmpcc.control.controller import MPCCController
from lmpcc.control.params import MPCCParams, SolverParams
from lmpcc.scenarios import get_scenario
from lmpcc.simulation import SimulationSpec, make_plant
from lmpcc.study.cache import spec_key
from lmpcc.vehicle.single_track import SingleTrack

needs_cc = pytest.mark.needs_cc  # tests/conftest.py: skipped without a compiler, a failure in CI


def _loop(solver: str, codegen: bool):
    plant = make_plant("highfidelity", seed=0)
    scenario = get_scenario("dlc", 50 / 3.6, plant.params)
    make = SolverParams.rti if solver == "rti" else (lambda **kw: SolverParams(name=solver, **kw))
    params = MPCCParams(horizon=6, n_prob=4, max_obstacles=0, solver=make(codegen=codegen, codegen_flags=("-O0",)))
    ctrl = MPCCController(SingleTrack(plant.params, tyre="smooth"), params, name="mpcc")
    return run(ctrl, plant, scenario, ts=0.05, t_max=0.6, seed=0, progress=False).log


@needs_cc
@pytest.mark.parametrize("solver", ["rti", "ipopt"])
def test_compiled_derivatives_give_the_same_closed_loop(solver, tmp_path, monkeypatch):
    monkeypatch.setenv("LMPCC_CODEGEN_CACHE", str(tmp_path))
    ref = _loop(solver, False)
    cg = _loop(solver, True)
    assert sorted(p.name.split("-")[0] for p in tmp_path.glob("*.so")) == (
        ["sqp_fg", "sqp_hess", "sqp_jac_fg"] if solver == "rti" else ["nlp_grad_f", "nlp_hess_l", "nlp_jac_g"]
    )
    cols = ["cmd_delta", "cmd_fx_front", "cmd_fx_rear", "true_X", "true_Y", "true_vy", "true_r", "iterations"]
    # the compiled code does the interpreter's floating-point operations in its order: the same bits
    np.testing.assert_array_equal(cg[cols].to_numpy(float), ref[cols].to_numpy(float))
    built = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.so")}
    _loop(solver, True)  # the second build loads the cached libraries
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.so")} == built


def test_missing_compiler_is_a_named_error(tmp_path, monkeypatch):
    import casadi as ca

    monkeypatch.setenv("CC", "no-such-cc-lmpcc")
    x = ca.SX.sym("x")
    with pytest.raises(CodegenError, match="no-such-cc-lmpcc.*not found"):
        compile_function(ca.Function("f", [x], [x * x]), folder=tmp_path)


def test_codegen_is_an_execution_option():
    a = SimulationSpec(scenario="dlc", speed_kmh=60, solver="rti")
    assert a.codegen == "auto" and SolverParams().codegen == "auto"
    for other in ({"codegen": True}, {"codegen": False}, {"figure": False}):
        assert spec_key(a) == spec_key(SimulationSpec(scenario="dlc", speed_kmh=60, solver="rti", **other))
    with pytest.raises(ValueError, match="codegen = True is invalid with solver 'fatrop'"):
        SimulationSpec(solver="fatrop", codegen=True)
    assert SimulationSpec(solver="fatrop").codegen == "auto" and not SolverParams(name="fatrop").compiles
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match="codegen = .* is invalid: expected True, False or 'auto'"):
            SimulationSpec(codegen=bad)
        with pytest.raises(ValueError, match="codegen = .* is invalid: expected True, False or 'auto'"):
            SolverParams(codegen=bad)
    with pytest.raises(ValueError, match="figure = 'no' is invalid"):
        SimulationSpec(figure="no")
    with pytest.raises(ValueError, match="codegen_flags"):
        SolverParams(codegen_flags=("O1",))


def test_auto_codegen_compiles_where_the_compiler_is_and_says_once_where_it_is_not(monkeypatch):
    import warnings

    from lmpcc.control import codegen
    from lmpcc.simulation import make_plant, mpcc_params

    monkeypatch.setenv("LMPCC_CODEGEN", "off")  # as tests/conftest.py sets it: the interpreter, quietly
    assert codegen.resolve("auto") is False
    monkeypatch.delenv("LMPCC_CODEGEN")
    monkeypatch.setenv("CC", "cc")
    assert codegen.resolve("auto") is (codegen.compiler() is not None)
    assert codegen.resolve(False) is False and codegen.resolve(True) is True
    monkeypatch.setenv("CC", "no-such-cc-lmpcc")
    monkeypatch.setattr(codegen, "_warned", __import__("threading").Event())
    with pytest.warns(codegen.CodegenWarning, match="no-such-cc-lmpcc.*interpreter.*--no-codegen"):
        assert codegen.resolve("auto") is False
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once per process: no second warning
        assert codegen.resolve("auto") is False
        assert not SolverParams.rti().compiles
        # the run's parameters say what runs
        assert mpcc_params(0.05, "rti", make_plant("highfidelity")).solver.codegen is False
    with pytest.raises(CodegenError, match="not found"):
        compile_function(__import__("casadi").Function("f", [], []))


def test_codegen_options_of_the_commands():
    from lmpcc.cli import build_parser

    parser = build_parser()
    base = ["simulate", "--speed", "60", "--out", "x"]
    assert parser.parse_args(base).codegen == "auto"
    assert parser.parse_args(base + ["--codegen"]).codegen is True
    assert parser.parse_args(base + ["--no-codegen"]).codegen is False
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--codegen", "--no-codegen"])


def test_extra_calls_continue_an_sqp_solve_at_its_limit():
    """SolverParams.event_calls: a call that ends at max_iter is continued from its iterate and multipliers."""
    import casadi as ca

    from lmpcc.control.solvers import NLPSolver

    x = ca.SX.sym("x", 2)
    nlp = {"x": x, "p": ca.SX.sym("p", 0), "f": (x[0] - 1) ** 4 + (x[1] + 2) ** 2 + ca.exp(x[0] * x[1]), "g": x[0] + x[1]}
    params = SolverParams(name="sqp", max_iter=1, sqp_accept_max_iter=False)
    solver = NLPSolver(nlp, np.array([-10.0]), np.array([10.0]), params)
    lb, ub = np.full(2, -np.inf), np.full(2, np.inf)
    one = solver.solve(np.zeros(2), np.zeros(0), lb, ub)
    more = solver.solve(np.zeros(2), np.zeros(0), lb, ub, extra_calls=50)
    assert one.iterations == 1 and not one.success
    assert 1 < more.iterations <= 51 and more.success
    full = NLPSolver(nlp, np.array([-10.0]), np.array([10.0]), SolverParams(name="ipopt"))
    ref = full.solve(np.zeros(2), np.zeros(0), lb, ub)
    np.testing.assert_allclose(more.w, ref.w, atol=1e-5)


def test_more_rti_iterations_only_after_an_obstacle_appears():
    plant = make_plant("highfidelity", seed=0)
    scenario = get_scenario("dlc-ca", 50 / 3.6, plant.params)
    params = MPCCParams(horizon=10, n_prob=5, max_obstacles=len(scenario.obstacles), solver=SolverParams.rti())
    ctrl = MPCCController(SingleTrack(plant.params, tyre="smooth"), params, name="mpcc")
    first = min(ob.x_min for ob in scenario.obstacles)
    log = run(ctrl, plant, scenario, ts=0.05, t_max=(first + 5.0) / (50 / 3.6), seed=0, progress=False).log
    front = log["est_X"].to_numpy() + 0.5 * plant.params.length
    seen = np.flatnonzero(first - front <= scenario.detection_range)
    assert seen.size, "the first obstacle never became known"
    many = np.flatnonzero(log["iterations"].to_numpy() > params.solver.max_iter)
    assert many.size > 0, "no step needed the extra call"
    # the extra call is spent within event_steps steps of the detection, and only there
    assert np.all((many >= seen[0] - 1) & (many <= seen[0] + params.solver.event_steps))


def test_hpipm_tolerance_reaches_the_qp_and_a_looser_one_keeps_the_plan():
    """SolverParams.hpipm_tol: the RTI's QP exit tolerance; the commands of a short DLC loop barely move."""
    assert SolverParams.rti().hpipm_tol == 1e-3 and SolverParams().hpipm_tol is None
    with pytest.raises(ValueError, match=r"hpipm_tol = -1.0 is invalid"):
        SolverParams(hpipm_tol=-1.0)
    with pytest.raises(ValueError, match=r"hpipm_iter_max = 0 is invalid"):
        SolverParams(hpipm_iter_max=0)
    plant = make_plant("highfidelity", seed=0)
    scenario = get_scenario("dlc", 50 / 3.6, plant.params)
    logs = {}
    for tol in (None, 1e-3):
        params = MPCCParams(horizon=8, n_prob=4, max_obstacles=0, solver=SolverParams.rti(hpipm_tol=tol))
        ctrl = MPCCController(SingleTrack(plant.params, tyre="smooth"), params, name="mpcc")
        res = run(ctrl, plant, scenario, ts=0.05, t_max=1.0, seed=0, progress=False)
        logs[tol], cl = res.log, res.controller_log
        # the command is ready before the diagnostics are computed
        assert (cl["latency"] > 0).all() and (cl["latency"] <= cl["wall_time"]).all()
        hp = ctrl.solver.options["qpsol_options"]["hpipm"]
        if tol is None:
            assert "res_g_max" not in hp
        else:
            assert hp["res_g_max"] == 1e-3 and hp["res_m_max"] == pytest.approx(1e-4)
    a, b = logs[None], logs[1e-3]
    assert not a["fallback"].any() and not b["fallback"].any()
    np.testing.assert_allclose(b["cmd_delta"].to_numpy(), a["cmd_delta"].to_numpy(), atol=2e-3)


def test_codegen_asked_for_without_a_compiler_is_one_line_of_error(tmp_path, monkeypatch, capsys):
    from lmpcc.cli import main

    monkeypatch.setenv("CC", "no-such-cc-lmpcc")
    argv = ["simulate", "--speed", "50", "--solver", "rti", "--t-max", "0.1", "--out", str(tmp_path / "run"),
            "--no-progress", "--codegen"]
    assert main(argv) == 2
    assert "lmpcc simulate: error: codegen needs a C compiler: 'no-such-cc-lmpcc'" in capsys.readouterr().err
    assert not (tmp_path / "run" / "summary.json").exists()
