"""lmpcc's stage-structured SQP (lmpcc.control.sqp): stage-wise convexification, convergence to IPOPT's
solution on a nonconvex OCP, the RTI fast path on it, and the Gauss-Newton residuals of the MPCC cost."""

import casadi as ca
import numpy as np
import pytest

from lmpcc.control.fastcall import BufferedCall
from lmpcc.control.params import MPCCParams, SolverParams
from lmpcc.control.solvers import NLPSolver
from lmpcc.control.sqp import StageSQP


def _pendulum_ocp(N: int = 8):
    """A swing-up-like OCP in the MPCC's layout: w = [x_0, u_0, ..., x_{N-1}, u_{N-1}, x_N], constraints
    [gap_0, x_0 - x_meas, h_0, gap_1, h_1, ...]; nonconvex dynamics (sin) and a soft-free path bound."""
    nx, nu, ts = 2, 1, 0.2
    P = ca.SX.sym("p", 2)
    X = [ca.SX.sym(f"x{k}", nx) for k in range(N + 1)]
    U = [ca.SX.sym(f"u{k}", nu) for k in range(N)]
    w, g, lbg, ubg, f = [], [], [], [], 0
    for k in range(N):
        w += [X[k], U[k]]
        th, om = X[k][0], X[k][1]
        nxt = ca.vertcat(th + ts * om, om + ts * (-9.81 * ca.sin(th) + U[k][0]))
        g.append(X[k + 1] - nxt)
        lbg += [0, 0]
        ubg += [0, 0]
        if k == 0:
            g.append(X[0] - P)
            lbg += [0, 0]
            ubg += [0, 0]
        g.append(om * ca.cos(th))  # a nonconvex path constraint
        lbg.append(-2.0)
        ubg.append(2.0)
        f += (th - 1.2) ** 2 + 0.1 * om**2 + 0.01 * U[k][0] ** 2
    w.append(X[N])
    f += 10 * (X[N][0] - 1.2) ** 2
    nlp = {"x": ca.vertcat(*w), "p": P, "f": f, "g": ca.vertcat(*g)}
    structure = {"N": N, "nx": [nx] * (N + 1), "nu": [nu] * N + [0], "ng": [nx + 1] + [1] * (N - 1) + [0]}
    n = nx * (N + 1) + nu * N
    lbw, ubw = np.full(n, -np.inf), np.full(n, np.inf)
    lbw[nx::nx + nu][:N], ubw[nx::nx + nu][:N] = -6.0, 6.0
    return nlp, np.array(lbg, float), np.array(ubg, float), structure, lbw, ubw


@pytest.mark.parametrize("convexify", ["stage-clip", "stage-reflect"])
def test_stage_sqp_converges_to_ipopts_solution(convexify):
    nlp, lbg, ubg, structure, lbw, ubw = _pendulum_ocp()
    p = np.array([0.3, 0.0])
    w0 = np.zeros(nlp["x"].shape[0])
    ref = NLPSolver(nlp, lbg, ubg, SolverParams(name="ipopt", tol=1e-10, acceptable_tol=1e-10)).solve(w0, p, lbw, ubw)
    params = SolverParams(name="sqp", qpsol="hpipm", sqp_convexify=convexify, max_iter=100,
                          sqp_tol_pr=1e-9, sqp_tol_du=1e-7, hpipm_mode="robust", hpipm_tol=1e-10)
    solver = NLPSolver(nlp, lbg, ubg, params, structure)
    out = solver.solve(w0, p, lbw, ubw)
    assert ref.success and out.success, out.status
    np.testing.assert_allclose(out.w, ref.w, atol=1e-5)
    np.testing.assert_allclose(out.cost, ref.cost, rtol=1e-7)
    # the constraint multipliers are the Lagrangian's (CasADi's sign convention), as IPOPT's
    np.testing.assert_allclose(out.lam_g, ref.lam_g, atol=1e-4)
    st = solver.stage_sqp.stats()
    assert st["return_status"] == "Solve_Succeeded" and st["iterations"][-1]["inf_du"] <= 1e-7


def test_stage_convexification_makes_each_block_positive_and_leaves_positive_blocks_alone():
    nlp, lbg, ubg, structure, _, _ = _pendulum_ocp(N=3)
    sqp = StageSQP(nlp, ca.hessian(nlp["f"], nlp["x"])[0], ca.SX.sym("lf"), ca.SX.sym("lg", lbg.size), lbg, ubg,
                   structure, convexify="stage-reflect", margin=1e-3)
    rng = np.random.default_rng(0)
    blocks = []
    for s in sqp.sizes:
        A = rng.normal(size=(s, s))
        blocks.append(A @ A.T + 5 * np.eye(s))  # strongly positive: untouched
    blocks[1] = np.array([[-4.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, -1e-3]])  # indefinite
    hnz = np.concatenate([b.reshape(-1, order="F") for b in blocks])
    out, decomposed = sqp._convexified(hnz)
    got = np.split(out, np.cumsum([s * s for s in sqp.sizes])[:-1])
    assert decomposed == 1
    for b, (orig, new) in enumerate(zip(blocks, got)):
        new = new.reshape(orig.shape, order="F")
        if b == 1:
            ev_orig, ev_new = np.linalg.eigvalsh(orig), np.linalg.eigvalsh(new)
            # reflection: the magnitudes are kept, at least the margin
            np.testing.assert_allclose(np.sort(ev_new), np.sort(np.maximum(np.abs(ev_orig), 1e-3)), atol=1e-12)
        else:
            np.testing.assert_array_equal(new, orig)


def test_a_conic_buffer_is_rebound_for_every_call():
    """HPIPM behind CasADi's buffer interface answers every later trigger with its first solution."""
    H = ca.Sparsity.dense(2, 2)
    qp = ca.conic("q", "qrqp", {"h": H, "a": ca.Sparsity(0, 2)}, {"print_iter": False, "print_header": False,
                                                                  "print_info": False})
    call = BufferedCall(qp, nonzeros=True, rebind=True)
    names = list(qp.name_in())
    x1 = call(*({"h": np.array([2.0, 0, 0, 2.0]), "g": np.array([-2.0, -4.0])}.get(n) for n in names))[0]
    x2 = call(*({"h": np.array([2.0, 0, 0, 2.0]), "g": np.array([2.0, 4.0])}.get(n) for n in names))[0]
    np.testing.assert_allclose(x1, [1.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(x2, [-1.0, -2.0], atol=1e-9)


def test_stage_options_are_validated():
    with pytest.raises(ValueError, match=r"sqp_convexify = 'eigen' is invalid: allowed 'regularize', 'stage-clip'"):
        SolverParams(name="sqp", qpsol="hpipm", sqp_convexify="eigen")
    with pytest.raises(ValueError, match=r"sqp_convexify = 'stage-clip' is invalid for name = 'ipopt'"):
        SolverParams(name="ipopt", sqp_convexify="stage-clip")
    with pytest.raises(ValueError, match=r"sqp_line_search = -1 is invalid"):
        SolverParams.rti(sqp_line_search=-1)
    with pytest.raises(ValueError, match=r"sqp_hessian = 'bfgs' is invalid"):
        SolverParams(sqp_hessian="bfgs")
    assert SolverParams.rti().sqp_convexify == "stage-reflect"


def test_gauss_newton_residuals_reproduce_the_least_squares_cost():
    """f = |r|^2 + the linear slack and variance terms, at any w and p (the Gauss-Newton Hessian's source)."""
    from lmpcc.control.mpcc import MPCCFormulation
    from lmpcc.control.path import ReferencePath
    from lmpcc.scenarios import get_scenario
    from lmpcc.simulation import make_plant
    from lmpcc.vehicle.single_track import SingleTrack

    plant = make_plant("highfidelity", seed=0)
    sc = get_scenario("dlc-ca", 60 / 3.6, plant.params)
    ref = np.asarray(sc.reference, float)
    path = ReferencePath(ref[:, 0], ref[:, 1])
    form = MPCCFormulation(SingleTrack(plant.params, tyre="smooth"), path, MPCCParams(horizon=6, n_prob=4, max_obstacles=2))
    nlp = form.assembly.nlp
    r = ca.Function("r", [nlp["x"], nlp["p"]], [ca.sumsqr(form.assembly.gauss_newton_residuals)])
    f = ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"]])
    from lmpcc.control.ocp import WEIGHT_NAMES

    assert not form.layout.has_sigma
    rng = np.random.default_rng(1)
    for _ in range(3):
        w = rng.normal(size=nlp["x"].shape[0])
        p = np.abs(rng.normal(size=nlp["p"].shape[0]))  # weights and activations >= 0
        # without the linear slack weight (and without Sigma states) the cost is all least squares
        p[form.layout.p_slices["weights"].start + WEIGHT_NAMES.index("slack_linear")] = 0.0
        assert float(f(w, p)) == pytest.approx(float(r(w, p)), rel=1e-10)


@pytest.mark.parametrize("edge_slack, solver, expected", [
    ("per_slot", SolverParams.rti(), 4), ("shared", SolverParams(), 1),
    ("auto", SolverParams.rti(), 1), ("auto", SolverParams(), 4),
])
def test_edge_slack_sharing(edge_slack, solver, expected):
    """MPCCParams.edge_slack: one slack for all edge rows of a stage (the fast path's default) or one per slot;
    every edge row of a stage depends on its slack with coefficient 1."""
    from lmpcc.control.mpcc import MPCCFormulation
    from lmpcc.control.ocp import NU
    from lmpcc.control.path import ReferencePath
    from lmpcc.scenarios import get_scenario
    from lmpcc.simulation import make_plant
    from lmpcc.vehicle.single_track import SingleTrack

    plant = make_plant("highfidelity", seed=0)
    ref = np.asarray(get_scenario("dlc", 60 / 3.6, plant.params).reference, float)
    prm = MPCCParams(horizon=4, n_prob=2, max_obstacles=1, max_edges=4, edge_slack=edge_slack, solver=solver)
    form = MPCCFormulation(SingleTrack(plant.params, tyre="smooth"), ReferencePath(ref[:, 0], ref[:, 1]), prm)
    L, nlp = form.layout, form.assembly.nlp
    assert L.n_es == expected and L.ns == L.n_obs + expected + L.n_fc
    assert form.assembly.structure["nu"][0] == NU + L.ns
    # stage 1's edge rows: after its gap rows and 3 friction rows and the obstacle's disc rows
    J = ca.Function("J", [nlp["x"], nlp["p"]], [ca.jacobian(nlp["g"], nlp["x"])])
    jac = np.asarray(J(np.zeros(L.n_w), np.zeros(L.n_p)))
    s1 = L.s_index(1)
    edge_cols = jac[:, s1][:, L.n_obs : L.n_obs + L.n_es]
    rows_per_slack = (edge_cols != 0).sum(axis=0)
    assert edge_cols[edge_cols != 0].tolist() == [1.0] * int(rows_per_slack.sum())
    assert rows_per_slack.tolist() == ([2 * 4] if expected == 1 else [2] * 4)
    with pytest.raises(ValueError, match=r"edge_slack = 'one' is invalid: allowed 'auto', 'per_slot', 'shared'"):
        MPCCParams(edge_slack="one")


def test_solver_options_select_the_rti_sqp():
    from lmpcc.simulation import make_controller, make_plant

    plant = make_plant("highfidelity", seed=0)
    ctrl = make_controller("mpcc", plant, solver="rti", solver_options={"sqp_convexify": "regularize"})
    assert ctrl.params.solver.sqp_convexify == "regularize" and ctrl.params.solver.max_iter == 3
    assert make_controller("mpcc", plant, solver="rti").params.solver.stage_sqp
    with pytest.raises(ValueError, match=r"sqp_convex not a SolverParams field \(allowed: acceptable_iter"):
        make_controller("mpcc", plant, solver="rti", solver_options={"sqp_convex": 1})


def test_a_rescue_call_continues_a_solve_left_above_the_accepted_violation():
    """SolverParams.rescue_calls: a solve at its iteration limit with a violation above
    sqp_max_infeasibility gets more calls (at any step, unlike the event calls)."""
    nlp, lbg, ubg, structure, lbw, ubw = _pendulum_ocp()
    p, w0 = np.array([0.3, 0.0]), np.zeros(nlp["x"].shape[0])
    outs = {}
    for rescue in (0, 2):
        params = SolverParams(name="sqp", qpsol="hpipm", sqp_convexify="stage-reflect", max_iter=1,
                              sqp_tol_pr=1e-12, sqp_max_infeasibility=1e-12, rescue_calls=rescue)
        outs[rescue] = NLPSolver(nlp, lbg, ubg, params, structure).solve(w0, p, lbw, ubw)
    assert outs[0].iterations == 1 and outs[0].infeasibility > 1e-12 and not outs[0].success
    assert outs[2].iterations == 3 and outs[2].infeasibility < outs[0].infeasibility


def _pendulum_stages(N: int = 8):
    """The pendulum OCP of _pendulum_ocp written per stage (lmpcc.control.stage_functions.StageProblem)."""
    from lmpcc.control.stage_functions import StageProblem

    nx, nu, ts = 2, 1, 0.2
    out, row = [], 0
    for k in range(N + 1):
        last = k == N
        z = ca.SX.sym(f"z{k}", nx if last else nx + nu)
        xn = ca.SX.sym(f"xn{k}", 0 if last else nx)
        p = ca.SX.sym(f"p{k}", 2 if k == 0 else 0)
        th, om = z[0], z[1]
        if last:
            f, g = 10 * (th - 1.2) ** 2, ca.SX(0, 1)
        else:
            nxt = ca.vertcat(th + ts * om, om + ts * (-9.81 * ca.sin(th) + z[2]))
            rows = [xn - nxt] + ([z[:2] - p] if k == 0 else []) + [om * ca.cos(th)]
            f, g = (th - 1.2) ** 2 + 0.1 * om**2 + 0.01 * z[2] ** 2, ca.vertcat(*rows)
        o = k * (nx + nu)
        ng = int(g.shape[0])
        out.append(StageProblem(k=k, z=z, x_next=xn, p=p, f=f, g=g, w_index=np.arange(o, o + z.shape[0]),
                                next_index=np.arange(0) if last else np.arange(o + nx + nu, o + 2 * nx + nu),
                                p_index=np.arange(2) if k == 0 else np.arange(0), g_index=np.arange(row, row + ng)))
        row += ng
    return out


def test_stage_sqp_on_stage_derivatives_takes_the_same_iterates():
    """The SQP on the stage-wise derivatives (three kinds of stage here: the first, the middle ones, the
    terminal) takes the same iterates as on functions of the whole NLP, and a stage nonlinear in its next
    state or stages that leave variables out are refused by name."""
    from lmpcc.control.stage_functions import StageDerivatives, StageProblem

    nlp, lbg, ubg, structure, lbw, ubw = _pendulum_ocp()
    stages = _pendulum_stages()
    n_w, n_g = nlp["x"].shape[0], nlp["g"].shape[0]
    sd = StageDerivatives(stages, n_w, 2, n_g, ca.jacobian_sparsity(nlp["g"], nlp["x"]))
    assert [kd.k for kd in sd.kinds] == [[0], list(range(1, 8)), [8]]
    out = {}
    for kind in ("whole", "stage"):
        sp = SolverParams(name="sqp", qpsol="hpipm", sqp_convexify="stage-reflect", max_iter=30,
                          hpipm_mode="robust", hpipm_tol=1e-10, sqp_derivatives=kind)
        solver = NLPSolver(nlp, lbg, ubg, sp, structure, stages=stages)
        out[kind] = solver.solve(np.zeros(n_w), np.array([0.1, 0.0]), lbw, ubw)
        out[kind + "_trace"] = solver.stage_sqp.stats()["iterations"]
    assert out["stage"].success and out["stage"].iterations == out["whole"].iterations > 2
    np.testing.assert_allclose(out["stage"].w, out["whole"].w, rtol=1e-9, atol=1e-10)
    for a, b in zip(out["whole_trace"], out["stage_trace"]):
        assert b["f"] == pytest.approx(a["f"], rel=1e-9)

    s1 = stages[1]
    bent = StageProblem(**{**s1.__dict__, "g": ca.vertcat(s1.g[:-1], s1.x_next[0] ** 2)})
    bad = stages[:1] + [bent] + stages[2:]
    with pytest.raises(ValueError, match="stage 1 is not linear in its next state"):
        StageDerivatives(bad, n_w, 2, n_g, ca.jacobian_sparsity(nlp["g"], nlp["x"]))
    with pytest.raises(ValueError, match="do not partition the NLP's"):
        StageDerivatives(stages[:-1], n_w, 2, n_g, ca.jacobian_sparsity(nlp["g"], nlp["x"]))
    with pytest.raises(ValueError, match="sqp_derivatives = 'all' is invalid"):
        SolverParams(sqp_derivatives="all")


def test_a_time_budget_ends_the_solve_and_its_iterate_is_used():
    """With SolverParams.time_budget the stage-wise SQP stops after min_iter iterations once the next one
    would end past the budget; a nearly feasible iterate is accepted as ok:time_budget. The budget is
    refused by name with another solver."""
    nlp, lbg, ubg, structure, lbw, ubw = _pendulum_ocp()
    n_w = nlp["x"].shape[0]
    common = dict(name="sqp", qpsol="hpipm", sqp_convexify="stage-reflect", max_iter=30, hpipm_mode="robust",
                  hpipm_tol=1e-10, sqp_max_infeasibility=10.0, sqp_min_iter=1)
    free = NLPSolver(nlp, lbg, ubg, SolverParams(**common), structure).solve(np.zeros(n_w), np.array([0.1, 0.0]), lbw, ubw)
    assert free.success and free.iterations > 3
    tight = NLPSolver(nlp, lbg, ubg, SolverParams(**common, time_budget=1e-9), structure)
    out = tight.solve(np.zeros(n_w), np.array([0.1, 0.0]), lbw, ubw)
    assert out.iterations == 1 and out.success and out.status.startswith("ok:time_budget")
    assert tight.stage_sqp.iteration_time > 0
    strict = NLPSolver(nlp, lbg, ubg, SolverParams(**{**common, "sqp_max_infeasibility": 1e-12}, time_budget=1e-9), structure)
    out = strict.solve(np.zeros(n_w), np.array([0.1, 0.0]), lbw, ubw)
    assert not out.success and out.status.startswith("time budget: violation")
    with pytest.raises(ValueError, match="time_budget = 0.01 is invalid with name = 'ipopt'"):
        SolverParams(time_budget=0.01)
    with pytest.raises(ValueError, match="time_budget = -1 is invalid"):
        SolverParams.rti(time_budget=-1)
