"""L-MPCC: the learned door (closed form and linearised), Sigma propagation, equality with the baseline at
zero mean and variance, a closed loop on a plant with a structural tyre error, load-time checks."""

import json
import math
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from lmpcc.control.controller import MPCCController
from lmpcc.control.learned import LearnedHook, channel_linearisation, closed_form_hook, linearised_hook
from lmpcc.control.params import MPCCParams
from lmpcc.control.uncertainty import propagate
from lmpcc.models.posterior import Posterior, stationary_spec
from lmpcc.scenarios import Scenario, StartState
from lmpcc.vehicle.params import VehicleParams
from lmpcc.vehicle.single_track import SingleTrack

TS = 0.05
VEH = VehicleParams()
MODEL = SingleTrack(VEH)


def slip_features(x6, u3):
    """z = [alpha_F, alpha_R] (numpy rows or CasADi columns), the model's own slip angles."""
    if isinstance(x6, np.ndarray):
        af, ar = MODEL.slip_angles(x6, u3[..., 0])
        return np.stack([af, ar], axis=-1)
    af, ar = MODEL.slip_angles(x6, u3[0])
    return ca.vertcat(af, ar)


def gp_posterior(z, y, noise=0.05, ls=(0.8, 0.8), kind="matern52"):
    """Exact-GP posterior in closed form (standardised inputs and outputs): a = (K + s I)^-1 y_s, C = (K + s I)^-1."""
    shift, scale = z.mean(0), z.std(0)
    ys, yc = y.std() or 1.0, y.mean()
    kern = stationary_spec(kind, np.asarray(ls, float), 1.0)
    U = (z - shift) / scale
    from lmpcc.models.posterior import kernel_matrix

    Kinv = np.linalg.inv(kernel_matrix(kern, U, U) + noise * np.eye(len(U)))
    return Posterior(
        inputs=U, a=Kinv @ ((y - yc) / ys), C=Kinv, kernel=kern, observation_variance=noise,
        input_shift=shift, input_scale=scale, output_shift=yc, output_scale=ys,
    )


def closed_form_function(posts):
    """(x6, u3) -> (mean 3, var 2) from {channel: Posterior} over slip_features (the exact door)."""
    from lmpcc.export import stack_closed_form

    names = list(posts)
    stacked = stack_closed_form(posts, observed=False)
    x6, u3 = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    m, v = stacked(slip_features(x6, u3))
    chans = ("dfy_front", "dfy_rear", "dr")
    mean = ca.vertcat(*[m[names.index(c)] if c in names else 0 for c in chans])
    var = ca.vertcat(*[v[names.index(c)] if c in names else 0 for c in chans[:2]])
    return ca.Function("f", [x6, u3], [mean, var])


@pytest.fixture(scope="module")
def posteriors():
    rng = np.random.default_rng(0)
    z = rng.uniform(-0.12, 0.12, size=(40, 2))
    return {
        "dfy_front": gp_posterior(z, 3000 * np.sin(8 * z[:, 0]) + 200 * rng.normal(size=40)),
        "dfy_rear": gp_posterior(z, -2000 * z[:, 1] / 0.1 + 500 * z[:, 0] / 0.1),
    }


def plan(n, rng):
    X = np.zeros((n, 10))
    X[:, 3] = 17 + 0.5 * rng.normal(size=n)
    X[:, 4] = 0.3 * rng.normal(size=n)
    X[:, 5] = 0.2 * rng.normal(size=n)
    X[:, 7] = 0.05 * rng.normal(size=n)
    X[:, 8], X[:, 9] = -400.0, 300.0
    return X, np.zeros((n, 4))


def test_linearised_equals_closed_form_at_the_expansion_point_and_to_first_order(posteriors):
    exact = closed_form_hook(closed_form_function(posteriors))
    z = ca.SX.sym("z", 2)
    feat = ca.Function("z", [ca.SX.sym("x", 6), ca.SX.sym("u", 3)], [0])  # placeholder, replaced below
    x6s, u3s = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    feat = ca.Function("z", [x6s, u3s], [slip_features(x6s, u3s)])
    from lmpcc.export import stack_closed_form

    sz = stack_closed_form(posteriors, observed=False)
    m, v = sz(z)
    exact_z = ca.Function("e", [z], [ca.vertcat(m, 0), v])
    X, U = plan(12, np.random.default_rng(3))
    params = {}
    for jac in ("analytic", "fd", "casadi"):
        lin = channel_linearisation(posteriors, jacobian=jac, exact=exact_z, n_var_stages=12)
        hook = linearised_hook(lin, feat, slip_features)
        assert isinstance(hook, LearnedHook) and hook.export == "linearised" and lin.jacobian == jac
        params[jac] = P = hook.stage_parameters(X, U)
        for k in range(len(X)):
            x6, u3 = X[k, :6], X[k, 7:10]
            ml, vl = (np.asarray(a).ravel() for a in hook.evaluate(x6, u3, P[k]))
            me, ve = (np.asarray(a).ravel() for a in exact.evaluate(x6, u3))
            np.testing.assert_allclose(ml, me, rtol=1e-9, atol=1e-6)  # equal at the expansion point
            np.testing.assert_allclose(vl, ve, rtol=1e-6, atol=1e-6)
            if jac == "fd":
                continue
            for i, h in ((4, 1e-4), (5, 1e-4)):  # first order: the error of a step h is O(h^2)
                dx = np.zeros(6)
                dx[i] = h
                ml2, vl2 = (np.asarray(a).ravel() for a in hook.evaluate(x6 + dx, u3, P[k]))
                me2, ve2 = (np.asarray(a).ravel() for a in exact.evaluate(x6 + dx, u3))
                dm_e, dv_e = me2 - me, ve2 - ve
                assert np.all(np.abs((ml2 - ml) - dm_e) <= 1e-3 * np.abs(dm_e) + 1e-3)
                assert np.all(np.abs((vl2 - vl) - dv_e) <= 1e-2 * np.abs(dv_e) + 1e-3)
    # the vectorised analytic Jacobians are the exact CasADi ones
    np.testing.assert_allclose(params["analytic"], params["casadi"], rtol=1e-7, atol=1e-7)


def test_covariance_propagation_matches_monte_carlo_on_a_linear_system():
    rng = np.random.default_rng(1)
    A = np.array([[0.95, 0.08], [-0.3, 0.9]])
    B = np.array([[2e-3, 1.5e-3], [1e-3, -2e-3]])
    var = np.array([4.0, 9.0])
    s3 = np.zeros(3)
    n_mc, steps = 200000, 15
    x = np.zeros((n_mc, 2))
    for _ in range(steps):
        x = x @ A.T + (rng.normal(size=(n_mc, 2)) * np.sqrt(var)) @ B.T
        s3 = propagate(A, B, s3, var)
    emp = np.cov(x.T)
    np.testing.assert_allclose([emp[0, 0], emp[0, 1], emp[1, 1]], s3, rtol=0.02, atol=2e-3 * max(s3))
    # the symbolic form is the same function
    Asx, Bsx = ca.SX.sym("A", 2, 2), ca.SX.sym("B", 2, 2)
    ssx, vsx = ca.SX.sym("s", 3), ca.SX.sym("v", 2)
    f = ca.Function("p", [Asx, Bsx, ssx, vsx], [ca.vertcat(*propagate(Asx, Bsx, ssx, vsx))])
    np.testing.assert_allclose(np.asarray(f(A, B, [1e-3, 2e-4, 5e-4], var)).ravel(),
                               propagate(A, B, np.array([1e-3, 2e-4, 5e-4]), var), rtol=1e-12)


def measurement(t, x, u):
    return SimpleNamespace(t=t, X=x[0], Y=x[1], psi=x[2], vx=x[3], vy=x[4], r=x[5], delta=u[0],
                           fx_front=u[1], fx_rear=u[2], ax=0.0)


def scenario(v):
    return Scenario(name="lane", gates=(), edges=(), obstacles=(),
                    reference=((0.0, 0.0), (40.0, 0.0), (60.0, 2.5), (400.0, 2.5)), v_ref=v,
                    start=StartState(0.0, 0.0, 0.0, v), x_end=400.0, prioritisation=False)


def test_zero_mean_and_zero_variance_give_the_baseline_solution():
    v = 15.0
    sc = scenario(v)
    x = np.array([0.0, 0.3, 0.02, v, 0.1, 0.05])
    from lmpcc.control.params import SolverParams

    prm = MPCCParams(horizon=15, n_prob=10, solver=SolverParams(tol=1e-10, acceptable_tol=1e-10, max_iter=500))
    x6, u3, p = ca.SX.sym("x", 6), ca.SX.sym("u", 3), ca.SX.sym("p", 2)
    zero = LearnedHook(ca.Function("z", [x6, u3, p], [ca.SX.zeros(3), ca.SX.zeros(2) + 0 * p]), 2,
                       lambda X, U: np.zeros((len(U), 2)), n_var=2)
    base = MPCCController(SingleTrack(VEH), prm)
    lm = MPCCController(SingleTrack(VEH), prm, learned=zero)
    plans = []
    for c in (base, lm):
        c.reset(sc, measurement(0.0, x, np.zeros(3)))
        r = c.solve(measurement(0.0, x, np.zeros(3)), 0.0)
        assert not r.fallback
        plans.append((r.predicted, r.inputs, r))
    assert plans[1][0].shape[1] == 13 and np.all(plans[1][0][:, 10:] == pytest.approx(0.0, abs=1e-12))
    # same plan: states to 1e-6 (SI), the axle forces to 0.01 N
    dx = np.max(np.abs(plans[1][0][:, :10] - plans[0][0]), axis=0)
    assert np.all(dx <= np.r_[np.full(8, 1e-6), 1e-2, 1e-2]), dx
    du = np.max(np.abs(plans[1][1] - plans[0][1]), axis=0)
    assert np.all(du <= [1e-6, 0.1, 0.1, 1e-6]), du
    assert plans[1][2].learned_mean.shape == (15, 3) and np.all(plans[1][2].learned_mean == 0.0)
    assert plans[1][2].sigma.shape == (16, 3)


def test_learned_mean_reduces_the_one_step_error_on_a_plant_with_a_tyre_error():
    """Plant: the single-track model with a rear axle 25 % softer and 15 % less grip (a structural error);
    a small exact GP of the rear-force mismatch over the slip angles; the L-MPCC's plan matches the plant
    one step ahead better than the baseline's."""
    from lmpcc.config import replace

    plant_veh = replace(VEH, tyre=replace(VEH.tyre, c_alpha_rear=0.75 * VEH.tyre.c_alpha_rear))
    plant = SingleTrack(plant_veh, tyre="exact", dr_placement="stage")
    rng = np.random.default_rng(2)
    # training data: random states around cornering, mismatch of the rear force at the model's loads
    n = 60
    Xs, _ = plan(n, rng)
    Xs[:, 4] *= 2.0
    u3 = Xs[:, 7:10]
    z = slip_features(Xs[:, :6], u3)
    fr_model = np.array([float(MODEL.lateral_forces(Xs[i, :6], u3[i])[1]) for i in range(n)])
    fr_plant = np.array([float(SingleTrack(plant_veh).lateral_forces(Xs[i, :6], u3[i])[1]) for i in range(n)])
    posts = {"dfy_rear": gp_posterior(z, fr_plant - fr_model, noise=1e-3, ls=(2.0, 0.6))}
    x6s, u3s = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    feat = ca.Function("z", [x6s, u3s], [slip_features(x6s, u3s)])
    hook = linearised_hook(channel_linearisation(posts, variance=False), feat, slip_features)
    prm = MPCCParams(horizon=20, n_prob=10)
    errors = {}
    for name, learned in (("mpcc", None), ("lmpcc", hook)):
        ctrl = MPCCController(SingleTrack(VEH), prm, learned=learned)
        v = 16.0
        x, u = np.array([0.0, 0.0, 0.0, v, 0.0, 0.0]), np.zeros(3)
        sc = scenario(v)
        ctrl.reset(sc, measurement(0.0, x, u))
        err = []
        for k in range(70):
            res = ctrl.solve(measurement(k * TS, x, u), k * TS)
            u = res.command.as_array()
            x = np.asarray(plant.step(x, u, None, TS, substeps=5))
            err.append(res.predicted[1, 4:6] - x[4:6])
        errors[name] = np.sqrt(np.mean(np.square(err), axis=0))
    assert errors["lmpcc"][0] < 0.7 * errors["mpcc"][0]  # v_y one step ahead
    assert errors["lmpcc"][1] < 0.7 * errors["mpcc"][1]  # r one step ahead


def test_compatibility_check_names_the_field_and_both_values():
    from lmpcc.config import replace, to_dict
    from lmpcc.control.learned import ModelCompatibilityError, check_compatibility

    meta = {"params": to_dict(VEH), "features": {"names": ["alpha_front", "vx"]},
            "target_options": {"load_transfer": True, "substeps": 1, "input_profile": "linear"}}
    check_compatibility(meta, VEH)  # fits
    with pytest.raises(ModelCompatibilityError, match=r"params\.mass = 1600.0 in the model, 1500.0") as e:
        check_compatibility(meta, replace(VEH, mass=1500.0))
    assert e.value.field == "params.mass" and isinstance(e.value, ValueError)
    with pytest.raises(ModelCompatibilityError, match=r"params\.tyre\.mu"):
        check_compatibility(meta, replace(VEH, tyre=replace(VEH.tyre, mu=0.8)))
    bad = json.loads(json.dumps(meta))
    bad["target_options"]["substeps"] = 4
    with pytest.raises(ModelCompatibilityError, match=r"target_options\.substeps = 4 in the model, 1"):
        check_compatibility(bad, VEH)
    bad = {**meta, "features": {"names": ["alpha_front", "nonsense"]}}
    with pytest.raises(ModelCompatibilityError, match="features"):
        check_compatibility(bad, VEH)
    est = {**meta, "estimator": "kf"}
    check_compatibility(est, VEH)  # the controller side does not record one: skipped
    check_compatibility(est, VEH, estimator="kf")
    with pytest.raises(ModelCompatibilityError, match="estimator = 'kf' in the model, 'ideal'"):
        check_compatibility(est, VEH, estimator="ideal")


def test_bad_selections_are_refused_with_the_alternatives():
    from lmpcc.control import LMPCCOptions
    from lmpcc.simulation import SimulationSpec

    with pytest.raises(ValueError, match="needs a model directory"):
        SimulationSpec(controller="lmpcc")
    with pytest.raises(ValueError, match="only 'lmpcc' takes a model"):
        SimulationSpec(controller="mpcc", model="models/stp")
    with pytest.raises(ValueError, match="export = 'taylor' is invalid"):
        LMPCCOptions(export="taylor")
    from lmpcc.control.learned import refuse_callback

    with pytest.raises(ValueError, match="linearised.*closed_form"):
        refuse_callback()
    with pytest.raises(ValueError, match="sigma_dynamics"):
        MPCCParams(sigma_dynamics="frozen")


def test_affine_sigma_step_equals_the_exact_one_at_the_plan(posteriors):
    """The NLP's affine Sigma step (parameters from the plan) equals the nonlinear covariance step at the
    expansion point, stage by stage along the exactly propagated Sigma."""
    from lmpcc.control.mpcc import MPCCFormulation
    from lmpcc.control.path import ReferencePath

    x6s, u3s = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    feat = ca.Function("z", [x6s, u3s], [slip_features(x6s, u3s)])
    hook = linearised_hook(channel_linearisation(posteriors, n_var_stages=8), feat, slip_features)
    prm = MPCCParams(horizon=10, n_prob=8)
    f = MPCCFormulation(SingleTrack(VEH), ReferencePath([0.0, 300.0], [0.0, 0.0]), prm, learned=hook)
    assert f.layout.nx == 13 and f.layout.n_sl > 0 and f.assembly.sigma_rows.sum() == 3 * prm.horizon
    X, U = plan(11, np.random.default_rng(5))
    pl = hook.stage_parameters(X[:-1], U[:-1])
    ps = f.sigma_parameters(X, U[:-1], pl)
    s = np.zeros(3)
    for k in range(prm.n_prob):
        xk = np.concatenate([X[k], s])
        exact = np.asarray(f.dynamics.step(xk, U[k], pl[k])).ravel()
        affine = np.asarray(f.dynamics.step_affine(xk, U[k], pl[k], ps[k])).ravel()
        np.testing.assert_allclose(affine, exact, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(ps[k, -3:], s, rtol=1e-9, atol=1e-15)  # Sigma_bar is the exact Sigma
        s = exact[10:]
    assert s[0] > 0 and s[2] > 0


@pytest.mark.needs_cc
def test_compiled_sigma_maps_give_the_same_parameters(posteriors, tmp_path, monkeypatch):
    """With SolverParams.codegen the Sigma maps on the control path run as compiled C: the same parameters."""
    from lmpcc.control.mpcc import MPCCFormulation
    from lmpcc.control.params import SolverParams
    from lmpcc.control.path import ReferencePath

    monkeypatch.setenv("LMPCC_CODEGEN_CACHE", str(tmp_path))
    x6s, u3s = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
    feat = ca.Function("z", [x6s, u3s], [slip_features(x6s, u3s)])
    hook = linearised_hook(channel_linearisation(posteriors, n_var_stages=8), feat, slip_features)
    path = ReferencePath([0.0, 300.0], [0.0, 0.0])
    X, U = plan(11, np.random.default_rng(5))
    pl = hook.stage_parameters(X[:-1], U[:-1])
    out = {}
    for codegen in (False, True):
        prm = MPCCParams(horizon=10, n_prob=8, solver=SolverParams.rti(codegen=codegen, codegen_flags=("-O0",)))
        f = MPCCFormulation(SingleTrack(VEH), path, prm, learned=hook)
        out[codegen] = f.sigma_parameters(X, U[:-1], pl)
        assert all(c.fn.is_a("External") == codegen for c in f.sigma.calls)
    np.testing.assert_allclose(out[True], out[False], rtol=1e-12, atol=1e-15)


@pytest.mark.slow
def test_lmpcc_drives_the_dlc_ca_with_a_model_from_baseline_logs(tmp_path):
    """End to end: baseline logs -> lmpcc train (STP) -> lmpcc simulate --controller lmpcc on the DLC-CA
    (fast path); the run completes, the summary records the model's digest and the controller log holds
    the learned means, sigma^2 along the horizon and the cost terms."""
    from lmpcc.control.diagnostics import read_controller_log
    from lmpcc.simulation import SimulationSpec, simulate

    for scen, v in (("dlc", 55.0), ("dlc-ca", 55.0)):
        simulate(SimulationSpec(scenario=scen, speed_kmh=v, solver="rti"), tmp_path / "runs" / f"{scen}{v:g}",
                 progress=False, figure=False)
    from lmpcc.cli import main

    assert main(["train", "--logs", str(tmp_path / "runs"), "--model", "stp", "--n-dict", "300",
                 "--out", str(tmp_path / "stp"), "--no-progress"]) == 0
    out = tmp_path / "l55"
    summary = simulate(SimulationSpec(scenario="dlc-ca", speed_kmh=55.0, controller="lmpcc", solver="rti",
                                      model=str(tmp_path / "stp")), out, progress=False, figure=False)
    assert summary["status"] == "completed"
    assert summary["model"]["digest"].startswith("sha256:") and summary["model"]["kind"] == "stp"
    cl = read_controller_log(out / "controller.arrow")
    assert len(cl) > 100 and all(len(v) == 30 for v in cl["learned_dfy_front"])
    assert all(len(v) == 31 for v in cl["sigma2_vy"]) and np.nanmax([v.max() for v in cl["sigma2_vy"]]) > 0
    # q_sigma budget: the variance cost stays below the obstacle cost scale q_obs
    assert cl["cost_variance"].max() < 50.0
    # the command is ready before the diagnostics: 0 < hook time < latency <= the whole call
    assert (cl["hook_time"] > 0).all() and (cl["hook_time"] < cl["latency"]).all()
    assert (cl["latency"] <= cl["wall_time"]).all() and cl["latency"].median() < cl["wall_time"].median()


def _whole_and_stage_derivatives(f, curvature):
    """The fast path's derivative functions of f's NLP, of the whole NLP and stage by stage."""
    from lmpcc.control.solvers import NLPSolver
    from lmpcc.control.params import SolverParams

    out = {}
    for kind in ("whole", "stage"):
        sp = SolverParams.rti(sqp_derivatives=kind)
        a = f.assembly
        s = NLPSolver(a.nlp, a.lbg, a.ubg, sp, a.structure, curvature_rows=curvature, stages=a.stage_problems)
        out[kind] = s.stage_sqp.derivatives
    return out


@pytest.mark.parametrize("learned", [False, True])
def test_stage_wise_derivatives_equal_the_whole_nlps(posteriors, learned):
    """f, grad f, g, the Jacobian and the (Sigma-masked) Hessian blocks of the L-MPCC's NLP with Sigma states,
    and of the baseline's, are the same evaluated stage by stage as with functions of the whole NLP; the
    stages come in a few kinds (one function each), not one per stage."""
    from lmpcc.control.mpcc import MPCCFormulation
    from lmpcc.control.path import ReferencePath

    hook = None
    if learned:
        x6s, u3s = ca.SX.sym("x", 6), ca.SX.sym("u", 3)
        feat = ca.Function("z", [x6s, u3s], [slip_features(x6s, u3s)])
        hook = linearised_hook(channel_linearisation(posteriors, n_var_stages=5), feat, slip_features)
    prm = MPCCParams(horizon=8, n_prob=5, max_obstacles=2)
    f = MPCCFormulation(SingleTrack(VEH), ReferencePath([0.0, 300.0], [0.0, 0.0]), prm, learned=hook)
    L, nlp = f.layout, f.assembly
    assert L.has_sigma == learned
    curvature = ~nlp.sigma_rows if learned else None
    d = _whole_and_stage_derivatives(f, curvature)
    stages = nlp.stage_problems()
    assert len(stages) == prm.horizon + 1
    from lmpcc.control.stage_functions import StageDerivatives

    sd = StageDerivatives(stages, L.n_w, L.n_p, nlp.n_g, ca.jacobian_sparsity(nlp.nlp["g"], nlp.nlp["x"]), curvature)
    assert len(sd.kinds) <= 5 and sorted(k for kd in sd.kinds for k in kd.k) == list(range(prm.horizon + 1))
    rng = np.random.default_rng(2)
    for _ in range(3):
        w = 0.3 * rng.normal(size=L.n_w)
        p = 0.3 * rng.normal(size=L.n_p)
        lam = rng.normal(size=nlp.n_g)
        a, b = d["whole"], d["stage"]
        fa, gfa, ga, ja = a.jac(w, p)
        fb, gfb, gb, jb = b.jac(w, p)
        assert fb == pytest.approx(fa, rel=1e-12)
        for x, y in [(gfa, gfb), (ga, gb), (ja, jb), (a.hess(w, p, lam), b.hess(w, p, lam)), (a.fg(w, p)[1], b.fg(w, p)[1])]:
            np.testing.assert_allclose(y, x, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(x).max()))
        assert b.fg(w, p)[0] == pytest.approx(fa, rel=1e-12)
