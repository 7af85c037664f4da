"""MPCC: closed-loop tracking on the nominal model, fallback on failed solves, hooks, parameter validation."""

import math
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from lmpcc.control import costs
from lmpcc.control.controller import ControllerFailure, MPCCController
from lmpcc.control.learned import LearnedHook
from lmpcc.control.mpcc import MPCCFormulation
from lmpcc.control.ocp import COST_TERMS
from lmpcc.control.params import MPCCParams, MPCCWeights, SolverParams
from lmpcc.control.path import ReferencePath
from lmpcc.scenarios import Edge, Obstacle, Scenario, StartState
from lmpcc.vehicle.params import VehicleParams
from lmpcc.vehicle.single_track import SingleTrack

TS = 0.05
VEH = VehicleParams()


def measurement(t, x, u):
    return SimpleNamespace(
        t=t,
        X=x[0],
        Y=x[1],
        psi=x[2],
        vx=x[3],
        vy=x[4],
        r=x[5],
        delta=u[0],
        fx_front=u[1],
        fx_rear=u[2],
        ax=0.0,
    )


def scenario(reference, v_ref, start, edges=(), obstacles=(), prioritisation=False):
    return Scenario(
        name="test",
        gates=(),
        edges=tuple(edges),
        obstacles=tuple(obstacles),
        reference=tuple(map(tuple, reference)),
        v_ref=v_ref,
        start=start,
        x_end=float(reference[-1][0]),
        prioritisation=prioritisation,
    )


def run_loop(ctrl, sc, x0, steps):
    """Nominal single-track plant (exact Fiala) stepped with the controller's commands."""
    plant = SingleTrack(VEH, tyre="exact")
    x, u = np.asarray(x0, float), np.zeros(3)
    ctrl.reset(sc, measurement(0.0, x, u))
    results, states = [], []
    for k in range(steps):
        res = ctrl.solve(measurement(k * TS, x, u), k * TS)
        u = res.command.as_array()
        x = np.asarray(plant.step(x, u, None, TS, substeps=5))
        results.append(res)
        states.append(x)
    return results, np.array(states)


@pytest.fixture(scope="module")
def ipopt_ctrl():
    return MPCCController(SingleTrack(VEH, tyre="smooth"), MPCCParams())


def test_tracks_straight_path_from_lateral_offset(ipopt_ctrl):
    v = 15.0
    sc = scenario([(0.0, 0.0), (300.0, 0.0)], v, StartState(0.0, 0.8, 0.0, v))
    results, states = run_loop(ipopt_ctrl, sc, [0.0, 0.8, 0.0, v, 0.0, 0.0], 50)
    assert not any(r.fallback for r in results)
    assert abs(states[0, 1]) > 0.5  # starts off the path
    # converges to the line within 2.5 s, no oscillation, and holds the speed
    assert np.max(np.abs(states[-10:, 1])) < 0.05
    assert np.max(np.abs(states[:, 1])) < 0.85
    assert abs(states[-1, 3] - v) < 0.3
    r = results[-1]
    assert r.predicted.shape == (31, 10)
    assert r.inputs.shape == (30, 4)
    assert r.status == "ok" and r.iterations > 0 and r.solve_time > 0
    assert set(r.cost_terms) >= {"contouring", "lag", "velocity", "steer_rate", "edge", "obstacle"}
    assert abs(r.e_con) < 0.05


def test_tracks_constant_curvature_path(ipopt_ctrl):
    R, v = 60.0, 14.0  # a_y = 3.3 m/s^2
    a = np.linspace(0.0, 1.4, 60)
    ref = np.column_stack([R * np.sin(a), R * (1.0 - np.cos(a))])
    sc = scenario(ref, v, StartState(0.0, 0.0, 0.0, v))
    results, states = run_loop(ipopt_ctrl, sc, [0.0, 0.0, 0.0, v, 0.0, 0.0], 60)
    assert not any(r.fallback for r in results)
    radius = np.hypot(states[:, 0], states[:, 1] - R)
    assert np.max(np.abs(radius[20:] - R)) < 0.15  # contouring error after the entry transient
    assert abs(np.mean(states[-20:, 5]) - v / R) < 0.02  # steady yaw rate v/R
    assert abs(states[-1, 3] - v) < 0.5


def test_fast_path_tracks_straight_path():
    fast = SolverParams.rti()
    ctrl = MPCCController(SingleTrack(VEH), MPCCParams(solver=fast))
    v = 15.0
    sc = scenario([(0.0, 0.0), (300.0, 0.0)], v, StartState(0.0, 0.8, 0.0, v))
    results, states = run_loop(ctrl, sc, [0.0, 0.8, 0.0, v, 0.0, 0.0], 50)
    assert sum(r.fallback for r in results) == 0
    assert np.max(np.abs(states[-10:, 1])) < 0.05
    its = [r.iterations for r in results]
    assert max(its) <= 3 and np.mean(its) < 1.5  # a real-time iteration: mostly one SQP step per call


def test_failed_solve_falls_back_to_shifted_plan_then_terminal_failure():
    params = MPCCParams(horizon=15, n_prob=10, solver=SolverParams(max_consecutive_failures=3))
    ctrl = MPCCController(SingleTrack(VEH), params)
    v = 15.0
    sc = scenario([(0.0, 0.0), (300.0, 0.0)], v, StartState(0.0, 0.3, 0.0, v))
    x, u = np.array([0.0, 0.3, 0.0, v, 0.0, 0.0]), np.zeros(3)
    ctrl.reset(sc, measurement(0.0, x, u))
    ok = ctrl.solve(measurement(0.0, x, u), 0.0)
    assert not ok.fallback
    plan = ok.predicted

    def boom(*args, **kwargs):
        raise RuntimeError("injected solver crash")

    ctrl.solver.solve = boom
    r1 = ctrl.solve(measurement(TS, x, u), TS)
    assert r1.fallback and r1.status.startswith("exception:") and "injected" in r1.status
    # the command is the previous plan one stage further on (its x_2 actuator states)
    assert r1.command.delta == pytest.approx(plan[2, 7], abs=1e-12)
    assert r1.command.fx_rear == pytest.approx(plan[2, 9], abs=1e-9)
    np.testing.assert_allclose(r1.predicted[:-1], plan[1:], atol=1e-12)
    r2 = ctrl.solve(measurement(2 * TS, x, u), 2 * TS)
    assert r2.fallback and r2.consecutive_failures == 2
    with pytest.raises(ControllerFailure, match="3 consecutive failed solves"):
        ctrl.solve(measurement(3 * TS, x, u), 3 * TS)


@pytest.mark.parametrize(
    "solver, prefix",
    [(SolverParams(max_iter=0), "failed:"), (SolverParams(max_solve_time=1e-9), "late:")],
)
def test_failed_or_late_solve_is_flagged(solver, prefix):
    ctrl = MPCCController(SingleTrack(VEH), MPCCParams(horizon=10, n_prob=5, solver=solver))
    v = 15.0
    sc = scenario([(0.0, 0.0), (300.0, 0.0)], v, StartState(0.0, 0.0, 0.0, v))
    x = np.array([0.0, 0.0, 0.0, v, 0.0, 0.0])
    ctrl.reset(sc, measurement(0.0, x, np.zeros(3)))
    r = ctrl.solve(measurement(0.0, x, np.zeros(3)), 0.0)
    assert r.fallback and r.status.startswith(prefix)
    assert np.all(np.isfinite(r.command.as_array()))
    assert r.consecutive_failures == 1


def test_mismatch_hook_enters_the_prediction():
    d_const = np.array([800.0, -500.0, 0.01])
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    hook = LearnedHook(ca.Function("d", [xs, us], [ca.DM(d_const)]))
    path = ReferencePath([0.0, 100.0], [0.0, 0.0])
    model = SingleTrack(VEH)
    form = MPCCFormulation(model, path, MPCCParams(horizon=5, n_prob=5), learned=hook)
    x = np.array([1.0, 0.2, 0.05, 15.0, 0.3, 0.1, 61.0, 0.03, -200.0, 500.0])
    u = np.array([0.1, 100.0, -50.0, 15.0])
    got = np.asarray(form.dynamics.stage_map(x, u, np.zeros(0))).ravel()
    # reference: RK4 of the augmented model with the same constant mismatch
    # nominal a_x (the targets' loads) held over the stage; dr added to r at the end of the stage
    ax = model.longitudinal_acceleration(x[:6], x[7:10])

    def f(xa):
        body = np.asarray(model.rhs(xa[:6], xa[7:10], d_const, ax))
        return np.concatenate([body, [u[3], u[0], u[1], u[2]]])

    k1 = f(x)
    k2 = f(x + TS / 2 * k1)
    k3 = f(x + TS / 2 * k2)
    k4 = f(x + TS * k3)
    expect = x + TS / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    expect[5] += d_const[2]
    np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-10)
    nominal = np.asarray(
        MPCCFormulation(model, path, MPCCParams(horizon=5, n_prob=5)).dynamics.stage_map(x, u, np.zeros(0))
    ).ravel()
    assert abs(got[4] - nominal[4]) > 5e-4  # the lateral velocity sees the force offset
    assert abs(got[5] - nominal[5]) > 1e-2  # the yaw rate sees the forces and dr


def test_variance_hook_propagates_sigma():
    """Sigma of (v_y, r) is carried by 3 stage-wise states: the stage dynamics propagate it with the
    Jacobians of the stage map (checked by finite differences) and the cost penalises it over N_prob."""
    sig2 = np.array([4e4, 9e4])  # (200 N)^2, (300 N)^2
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    hook = LearnedHook(ca.Function("v", [xs, us], [ca.DM.zeros(3), ca.DM(sig2)]), n_var=2)
    path = ReferencePath([0.0, 100.0], [0.0, 0.0])
    prm = MPCCParams(
        horizon=6, n_prob=4, weights=MPCCWeights(q_sigma_vy=1.0, q_sigma_r=2.0), sigma_jacobian="rk4",
        sigma_dynamics="exact",
    )
    form = MPCCFormulation(SingleTrack(VEH), path, prm, learned=hook)
    # the default linearised-RK4 Jacobians are close to the RK4 ones
    euler = MPCCFormulation(SingleTrack(VEH), path, MPCCParams(horizon=6, n_prob=4), learned=hook)
    xe = np.array([0.0, 0.0, 0.0, 15.0, 0.1, 0.05, 60.0, 0.02, 0.0, 0.0])
    for a_rk, a_eu in zip(form.sigma.variance_jac(xe, np.zeros(4), np.zeros(0))[:2],
                          euler.sigma.variance_jac(xe, np.zeros(4), np.zeros(0))[:2]):
        np.testing.assert_allclose(np.asarray(a_eu), np.asarray(a_rk), rtol=0.05, atol=0.02 * np.abs(np.asarray(a_rk)).max())
    assert form.layout.nx == 13 and form.layout.state_names[-3:] == ("sigma_vy_vy", "sigma_vy_r", "sigma_r_r")
    N = prm.horizon
    X = np.zeros((N + 1, 10))
    X[:, 3] = 15.0
    X[:, 0] = 15.0 * TS * np.arange(N + 1)
    X[:, 6] = 60 + X[:, 0]
    X[:, 4], X[:, 5], X[:, 7] = 0.1, 0.05, 0.02
    U = np.zeros((N, 4))
    U[:, 3] = 15.0
    # numpy reference: finite-difference Jacobians of the stage map, Sigma_{k+1} = A S A' + B Sd B'
    S, expect, sig3 = np.zeros((2, 2)), 0.0, [np.zeros(3)]
    idx = [4, 5]
    for k in range(N):
        if k < prm.n_prob:
            h = 1e-6
            A = np.zeros((2, 2))
            for j, i in enumerate(idx):
                e = np.zeros(10)
                e[i] = h
                A[:, j] = (
                    np.asarray(form.dynamics.stage_map(X[k] + e, U[k], np.zeros(0))).ravel()[idx]
                    - np.asarray(form.dynamics.stage_map(X[k] - e, U[k], np.zeros(0))).ravel()[idx]
                ) / (2 * h)
            Bd = np.asarray(form.sigma.variance_jac(X[k], U[k], np.zeros(0))[1])
            S = A @ S @ A.T + Bd @ np.diag(sig2) @ Bd.T
            expect += 1.0 * S[0, 0] + 2.0 * S[1, 1]
        sig3.append(np.array([S[0, 0], S[0, 1], S[1, 1]]))
    Xf = np.hstack([X, np.array(sig3)])
    # the gap of the Sigma states is zero on this trajectory
    for k in range(N):
        dyn = form.dynamics.step if k < prm.n_prob else form.dynamics.step_hold
        got = np.asarray(dyn(Xf[k], U[k], np.zeros(0))).ravel()[10:]
        np.testing.assert_allclose(got, Xf[k + 1, 10:], rtol=1e-6, atol=1e-14)
    w = form.layout.pack(Xf, U)
    weights = {n: float(getattr(prm.weights, n)) for n in MPCCWeights.__dataclass_fields__}
    p = form.parameters(
        X[0],
        15.0,
        weights,
        costs.obstacle_slots((), 2, 4.8, 1.85, 0.3),
        costs.edge_slots((), X[:, 0], prm.max_edges, 2.4),
        theta_bar=X[:, 6],
    )
    value = float(np.asarray(form.assembly.cost_terms(w, p)).ravel()[COST_TERMS.index("variance")])
    assert value == pytest.approx(expect, rel=1e-5)
    # B_d is the sensitivity of the stage map to [dF_yF, dF_yR]: check it by finite differences of a
    # formulation whose mismatch is a per-stage parameter
    ps = ca.SX.sym("p", 3)
    param_hook = LearnedHook(
        ca.Function("d", [xs, us, ps], [ps]), n_params=3, parameters=lambda X, U: np.zeros((len(U), 3))
    )
    form_d = MPCCFormulation(SingleTrack(VEH), path, MPCCParams(horizon=6, n_prob=4), learned=param_hook)
    Bd0 = np.asarray(form.sigma.variance_jac(X[0], U[0], np.zeros(0))[1])
    fd = np.zeros((2, 2))
    for j in range(2):
        e = np.zeros(3)
        e[j] = 1.0
        hi = np.asarray(form_d.dynamics.stage_map(X[0], U[0], e)).ravel()[idx]
        lo = np.asarray(form_d.dynamics.stage_map(X[0], U[0], -e)).ravel()[idx]
        fd[:, j] = (hi - lo) / 2.0
    np.testing.assert_allclose(Bd0, fd, rtol=1e-6, atol=1e-12)
    assert Bd0[0, 1] == pytest.approx(TS / VEH.mass, rel=0.3)  # ~ T_s / m (vehicle-mpcc.md §8)


def test_prioritisation_and_scene_parameters():
    ob = Obstacle.from_bounds("O1", 125.5, 136.5, -1.1425, 1.1425)
    ttc = costs.time_to_collision(100.0, 0.0, 15.0, [ob], 4.8, 1.85)
    assert ttc == pytest.approx((125.5 - 102.4) / 15.0)
    assert costs.time_to_collision(100.0, 4.0, 15.0, [ob], 4.8, 1.85) == math.inf  # not in the band
    assert costs.prioritisation_lambda(2.0, 2.0, 0.2) == pytest.approx(0.5)
    assert costs.prioritisation_lambda(1.0, 2.0, 0.2) > 0.99
    assert costs.prioritisation_lambda(math.inf, 2.0, 0.2) == 0.0
    slots = costs.obstacle_slots([ob], 2, 4.8, 1.85, 0.3)
    assert slots[0, 4] == pytest.approx(5.5 + 2.4 + 0.3) and slots[0, 6] == 1.0 and slots[1, 6] == 0.0
    edges = [Edge("l", 4.99, "left"), Edge("r", -1.14, "right", 0.0, 50.0)]
    e = costs.edge_slots(edges, np.array([10.0, 60.0]), 2, 2.4)
    assert e[0, 0, 4] == 1.0 and e[0, 1, 4] == 1.0 and e[1, 1, 4] == 0.0 and e[1, 1, 5] == 0.0
    # clearance of the left corners of a car at y = 0 heading along the road to the left edge: 4.99 - w/2
    d_f, d_r = costs.edge_clearances(0.0, 0.0, 0.0, e[0, 0], 0.925, 2.4)
    assert (d_f, d_r) == pytest.approx((4.99 - 0.925, 4.99 - 0.925), abs=1e-12)
    # yawed left by 0.1 rad: the front-left corner rises by l/2 sin + w/2 (cos - 1), the rear-left one drops
    d_f, d_r = costs.edge_clearances(0.0, 0.0, 0.1, e[0, 0], 0.925, 2.4)
    assert d_f == pytest.approx(4.99 - (2.4 * math.sin(0.1) + 0.925 * math.cos(0.1)), abs=1e-12)
    assert d_r == pytest.approx(4.99 - (-2.4 * math.sin(0.1) + 0.925 * math.cos(0.1)), abs=1e-12)
    # the right edge sees the right corners
    d_f, d_r = costs.edge_clearances(0.0, 0.0, 0.1, e[0, 1], 0.925, 2.4)
    assert d_r == pytest.approx(0.0 + 1.14 - 2.4 * math.sin(0.1) - 0.925 * math.cos(0.1), abs=1e-12)
    # weights: q_con reduced and q_obs raised by lambda when prioritisation is on
    ctrl = MPCCController(SingleTrack(VEH), MPCCParams(horizon=5, n_prob=5))
    ctrl.prioritise = True
    w = ctrl._weights(1.0)
    assert w["q_con"] == pytest.approx(5.0 * 0.05) and w["q_obs"] == pytest.approx(50.0)


def test_obstacle_is_avoided_with_prioritisation(ipopt_ctrl):
    v = 12.0
    ob = Obstacle.from_bounds("O1", 40.0, 50.0, -1.1, 1.1)
    sc = scenario(
        [(0.0, 0.0), (300.0, 0.0)],
        v,
        StartState(0.0, 0.0, 0.0, v),
        edges=[Edge("right", -1.5, "right"), Edge("left", 5.0, "left")],
        obstacles=[ob],
        prioritisation=True,
    )
    results, states = run_loop(ipopt_ctrl, sc, [0.0, 0.0, 0.0, v, 0.0, 0.0], 65)
    beside = (states[:, 0] > 40.0 - 2.4) & (states[:, 0] < 50.0 + 2.4)
    assert beside.any()
    assert np.min(states[beside, 1]) > 1.1 + 0.925  # passed on the left, body clear of the obstacle
    assert max(r.prioritisation for r in results) > 0.5


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: MPCCParams(horizon=0), "horizon"),
        (lambda: MPCCParams(n_prob=40), "n_prob"),
        (lambda: MPCCParams(ts=-0.1), "ts"),
        (lambda: MPCCParams(load_transfer="dynamic"), "load_transfer"),
        (lambda: MPCCWeights(q_con=-1.0), "q_con"),
        (lambda: SolverParams(name="snopt"), "name"),
        (lambda: SolverParams(qpsol="gurobi"), "qpsol"),
        (lambda: SolverParams(max_consecutive_failures=0), "max_consecutive_failures"),
    ],
)
def test_bad_parameters_raise_named_errors(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_bad_model_and_hooks_raise():
    path = ReferencePath([0.0, 10.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="model"):
        MPCCFormulation(object(), path)
    xs = ca.SX.sym("x", 6)
    with pytest.raises(ValueError, match="inputs"):
        LearnedHook(ca.Function("d", [xs], [ca.DM.zeros(3)]))
    with pytest.raises(ValueError, match="return the 3 means"):
        LearnedHook(ca.Function("d", [xs, ca.SX.sym("u", 3)], [ca.DM.zeros(2)]))
    with pytest.raises(ValueError, match="too many|obstacles"):
        costs.obstacle_slots([Obstacle("a", 0, 0, 1, 1)] * 3, 2, 4.8, 1.85, 0.3)


def test_reset_on_another_path_reuses_the_solver():
    ctrl = MPCCController(SingleTrack(VEH), MPCCParams(horizon=10, n_prob=5))
    v = 15.0
    x = np.array([0.0, 0.0, 0.0, v, 0.0, 0.0])
    ctrl.reset(
        scenario([(0.0, 0.0), (300.0, 0.0)], v, StartState(0.0, 0.0, 0.0, v)),
        measurement(0.0, x, np.zeros(3)),
    )
    solver = ctrl.solver
    sc2 = scenario([(0.0, 1.0), (300.0, 1.0)], v, StartState(0.0, 0.0, 0.0, v))
    ctrl.reset(sc2, measurement(0.0, x, np.zeros(3)))
    assert ctrl.solver is solver
    r = ctrl.solve(measurement(0.0, x, np.zeros(3)), 0.0)
    assert r.e_con == pytest.approx(-1.0, abs=1e-6)  # measured against the new path (1 m to the left)
    assert not r.fallback
    assert r.predicted[-1, 1] > 0.3  # and the plan heads for it


def _friction_use(friction_circle):
    """Largest (F_x^2 + (F_y + dF_y)^2) / (mu F_z)^2 over a plan in a too-tight turn with a +4 kN front mismatch."""
    d = np.array([4000.0, 0.0, 0.0])
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    hook = LearnedHook(ca.Function("d", [xs, us], [ca.DM(d)]))
    model = SingleTrack(VEH)
    ctrl = MPCCController(
        model, MPCCParams(horizon=10, n_prob=5, friction_circle=friction_circle), learned=hook
    )
    v = 16.0
    a = np.linspace(0.0, 1.2, 40)
    sc = scenario(
        np.column_stack([18.0 * np.sin(a), 18.0 * (1.0 - np.cos(a))]), v, StartState(0.0, 0.0, 0.0, v)
    )
    x = np.array([0.0, 0.0, 0.0, v, 0.0, 0.0])
    ctrl.reset(sc, measurement(0.0, x, np.zeros(3)))
    use = 0.0
    for k in range(3):
        r = ctrl.solve(measurement(k * TS, x, np.zeros(3)), k * TS)
        assert not r.fallback
        for xk in r.predicted[1:-1]:
            u3 = xk[7:10]
            ax = model.longitudinal_acceleration(xk[:6], u3, d)
            fzf, _ = model.normal_loads(ax)
            fyf, _ = model.lateral_forces(xk[:6], u3, ax)
            use = max(use, (xk[8] ** 2 + (fyf + d[0]) ** 2) / (VEH.tyre.mu * fzf) ** 2)
    return use


def test_friction_circle_soft_constraint_holds_in_the_plan():
    # without the constraint the mismatch pushes the front axle beyond its friction circle ...
    assert _friction_use(False) > 1.05
    # ... with it the plan stays inside, up to the penalised slack
    assert _friction_use(True) < 1.02


def test_model_lateral_forces_include_the_learned_mean():
    d_const = np.array([800.0, -500.0, 0.0])
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    hook = LearnedHook(ca.Function("d", [xs, us], [ca.DM(d_const)]))
    model = SingleTrack(VEH)
    ctrl = MPCCController(model, MPCCParams(horizon=5, n_prob=5), learned=hook)
    x = np.array([0.0, 0.0, 0.0, 15.0, 0.2, 0.1])
    u = np.array([0.05, -100.0, 500.0])
    m = measurement(0.0, x, u)
    ctrl.reset(scenario([(0.0, 0.0), (100.0, 0.0)], 15.0, StartState(0.0, 0.0, 0.0, 15.0)), m)
    ax = model.longitudinal_acceleration(x, u)  # nominal a_x: the loads the targets use
    expect = np.array(model.lateral_forces(x, u, ax)) + d_const[:2]
    np.testing.assert_allclose(ctrl.model_lateral_forces(m, None), expect, rtol=1e-12)


def test_edges_constrain_only_the_corners_beside_them():
    # ISO 3888-2 lanes 1 and 3 (w = 1.85): nose in lane 3 while the tail is in the gap, and the reverse
    edges = [
        Edge("l1 left", 1.1425, "left", 100.0, 112.0),
        Edge("l1 right", -1.1425, "right", 100.0, 112.0),
        Edge("l3 left", 4.9925, "left", 125.5, 136.5),
        Edge("l3 right", 2.1425, "right", 125.5, 136.5),
    ]
    e = costs.edge_slots(edges, np.array([123.5, 113.0, 130.0]), 4, 2.4, lead=0.5)
    e[:, :, 4:6] *= 1.0 - e[:, :, 6:7]  # lines only; cone slots are checked below
    nose = e[0][e[0, :, 4] + e[0, :, 5] > 0]
    assert len(nose) == 2 and np.all(nose[:, 4] == 1.0) and np.all(nose[:, 5] == 0.0)
    assert sorted(nose[:, 2] * nose[:, 1]) == pytest.approx([2.1425, 4.9925])
    tail = e[1][e[1, :, 4] + e[1, :, 5] > 0]
    assert len(tail) == 2 and np.all(tail[:, 4] == 0.0) and np.all(tail[:, 5] == 1.0)
    inside = e[2][e[2, :, 4] + e[2, :, 5] > 0]
    assert len(inside) == 2 and np.all(inside[:, 4:6] == 1.0)

    # the entry cones of lane 3 sit beside a car whose CG is at 124.5 m: the right-side cone is cleared by
    # the body side, whatever the corners do
    c = costs.edge_slots(edges, np.array([124.5]), 6, 2.4, lead=0.5)[0]
    cones = c[c[:, 6] == 1.0]
    assert sorted(cones[:, 8]) == pytest.approx([2.1425, 4.9925]) and np.all(cones[:, 7] == 125.5)
    right = cones[cones[:, 8] < 3][0]
    d1, d2 = costs.edge_clearances(124.5, 3.0, 0.2, right, 0.925, 2.4)
    eta = -(125.5 - 124.5) * math.sin(0.2) + (2.1425 - 3.0) * math.cos(0.2)
    assert d1 == d2 == pytest.approx(-eta - 0.925, abs=1e-12)


def test_obstacles_become_known_within_the_detection_range(ipopt_ctrl):
    v = 12.0
    ob = Obstacle.from_bounds("O1", 40.0, 50.0, -1.1, 1.1)
    edges = [Edge("right", -1.5, "right"), Edge("left", 5.0, "left")]
    common = dict(edges=edges, obstacles=[ob], prioritisation=True)
    far = Scenario(
        name="late", gates=(), reference=((0.0, 0.0), (300.0, 0.0)), v_ref=v,
        start=StartState(0.0, 0.0, 0.0, v), x_end=300.0, detection_range=15.0,
        **{k: tuple(val) if k != "prioritisation" else val for k, val in common.items()},
    )
    ipopt_ctrl.reset(far, measurement(0.0, [0.0, 0.0, 0.0, v, 0.0, 0.0], np.zeros(3)))
    assert ipopt_ctrl.known_obstacles == ()
    ipopt_ctrl.solve(measurement(0.0, [23.0, 0.0, 0.0, v, 0.0, 0.0], np.zeros(3)), 0.0)  # front 25.4: 14.6 m to go
    assert ipopt_ctrl.known_obstacles == (ob,)
    with pytest.raises(ValueError, match=r"detection_range = -1\.0"):
        Scenario(
            name="bad", gates=(), edges=(), obstacles=(), reference=((0.0, 0.0), (10.0, 0.0)), v_ref=v,
            start=StartState(0.0, 0.0, 0.0, v), x_end=10.0, prioritisation=False, detection_range=-1.0,
        )


@pytest.mark.parametrize("scenario, needed", [("dlc", 4), ("dlc-ca", 2)])
def test_the_fast_path_sizes_the_edge_slots_to_what_the_road_fills(scenario, needed):
    """Along the whole course no more than ``needed`` slots are ever filled (so the slots the fast path drops
    are constant rows), and the fast path's NLP has that many."""
    from lmpcc.control import costs
    from lmpcc.scenarios import get_scenario
    from lmpcc.simulation import fast_path_edge_slots, make_plant

    plant = make_plant("highfidelity", seed=0)
    sc = get_scenario(scenario, 60 / 3.6, plant.params)
    half = 0.5 * plant.params.length
    assert costs.edge_slots_needed(sc.edges, half, 6) == needed == fast_path_edge_slots(sc, plant)
    xs = np.linspace(-30.0, 320.0, 7001)
    full = costs.edge_slots(sc.edges, xs, 6, half)
    assert np.all(full[:, needed:, 4:6] == 0.0)  # the dropped slots are never filled
    assert np.any(full[:, needed - 1, 4:6] > 0.0)
    np.testing.assert_array_equal(costs.edge_slots(sc.edges, xs, needed, half), full[:, :needed])
    assert costs.edge_slots_needed((), half, 6) == 0
