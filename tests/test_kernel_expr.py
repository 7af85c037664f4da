"""``--kernel`` expressions: parsing, the gpytorch kernels they build, and ``lmpcc train --kernel`` end to end."""

from __future__ import annotations

import json

import gpytorch
import numpy as np
import pytest
from test_targets import known_mismatch, synthetic_log

from lmpcc.cli import main
from lmpcc.data.features import DEFAULT_FEATURES, features
from lmpcc.data.log import write_log
from lmpcc.learn import MismatchModel, TrainSpec
from lmpcc.models import kernel_spec
from lmpcc.models.kernel_expr import build, parse

F = ("alpha_front", "alpha_rear", "vx", "r")
K = gpytorch.kernels


def test_default_expression_is_the_paper_kernel():
    k = build("matern52", F)
    assert type(k) is K.ScaleKernel and type(k.base_kernel) is K.MaternKernel
    assert k.base_kernel.nu == 2.5 and k.base_kernel.ard_num_dims == 4 and k.active_dims is None
    # all features in order is the same as no selection (keeps the training fast path)
    assert build("rbf[alpha_front,alpha_rear,vx,r]", F).active_dims is None


def test_sum_product_and_scales():
    k = build("matern52[alpha_front,alpha_rear] + linear[vx]", F)
    assert type(k) is K.AdditiveKernel
    s, lin = k.kernels
    assert type(s) is K.ScaleKernel and s.active_dims.tolist() == [0, 1] and s.base_kernel.ard_num_dims == 2
    assert type(lin) is K.LinearKernel and lin.active_dims.tolist() == [2]  # carries its own variance
    k = build("rbf[vx] * periodic[r] + constant + poly2[r, vx]", F)
    a, c, p = k.kernels
    assert type(a) is K.ScaleKernel and type(a.base_kernel) is K.ProductKernel
    assert [type(t) for t in a.base_kernel.kernels] == [K.RBFKernel, K.PeriodicKernel]
    assert type(c) is K.ConstantKernel
    assert type(p) is K.ScaleKernel and p.base_kernel.power == 2 and p.active_dims.tolist() == [3, 2]
    k = build("rq * (matern12[r] + matern32[vx])", F)
    assert type(k) is K.ScaleKernel and type(k.base_kernel) is K.ProductKernel
    assert str(parse("rq * (matern12[r] + matern32[vx])", F)) == "(rq * (matern12[r] + matern32[vx]))"
    for expr in ("matern52[alpha_front,alpha_rear] + linear[vx]", "rbf[vx] * periodic[r] + constant + poly2[r,vx]",
                 "rq * (matern12[r] + matern32[vx])"):
        kernel_spec(build(expr, F), len(F))  # every expression is exportable


@pytest.mark.parametrize(
    "expr,match",
    [
        ("matern52[alpha_front, beta]", r"expected a feature name, got 'beta' at position 22.*alpha_front, alpha_rear"),
        ("matern55", r"unknown kernel 'matern55'.*matern52"),
        ("rbf +", r"expected a kernel name or '\(', got the end"),
        ("(rbf", r"expected '\)'"),
        ("rbf linear", r"expected '\+', '\*' or the end, got 'linear'"),
        ("rbf[vx,vx]", "repeats a feature"),
        ("constant[vx]", "constant takes no features"),
        ("", "invalid"),
    ],
)
def test_bad_expressions_name_the_problem(expr, match):
    with pytest.raises(ValueError, match=match):
        parse(expr, F)


def test_train_spec_checks_the_expression():
    TrainSpec(kernel="matern52[alpha_front,alpha_rear] + linear[vx]")
    with pytest.raises(ValueError, match=r"TrainSpec: kernel = 'matern52\[alpha\]' is invalid"):
        TrainSpec(kernel="matern52[alpha]")


def test_train_cli_composite_kernel_exports_and_enters_the_mpcc(tmp_path):
    log = synthetic_log(n_steps=60, speed=15.0, amplitude=0.06, mismatch=known_mismatch, noise=True, seed=3,
                        scenario="dlc", speed_kmh=54.0)
    path = write_log(tmp_path / "run.parquet", log.frame, log.metadata)
    out = tmp_path / "model"
    expr = "matern52[alpha_front,alpha_rear] + linear[r]"
    assert {"alpha_front", "alpha_rear", "r"} <= set(DEFAULT_FEATURES)
    code = main(["train", "--logs", str(path), "--model", "stp", "--kernel", expr, "--channels", "dfy_front",
                 "--n-dict", "40", "--max-iter", "8", "--no-progress", "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["kernel"] == expr
    assert summary["channels"]["dfy_front"]["hyperparameters"]["kernel_tree"]["type"] == "AdditiveKernel"
    model = MismatchModel.load(out)  # model.pt rebuilds the composite kernel
    cov = model.models["dfy_front"].covar_module
    assert type(cov) is K.AdditiveKernel and cov.kernels[0].active_dims.tolist() == [0, 1]
    # the CasADi mismatch function equals the torch prediction at logged states
    fn = model.casadi_function()
    frame = log.frame
    x = frame[["meas_X", "meas_Y", "meas_psi", "meas_vx", "meas_vy", "meas_r"]].to_numpy()[::10]
    u = frame[["meas_delta", "meas_fx_front", "meas_fx_rear"]].to_numpy()[::10]
    z = np.asarray(features(x, u, model.params, model.feature_spec))
    pred = model.predict(z)["dfy_front"]
    got = np.array([float(fn(xi, ui)[0][0]) for xi, ui in zip(x, u)])
    np.testing.assert_allclose(got, pred["mean"], rtol=1e-9, atol=1e-9 * np.abs(pred["mean"]).max())
    # the learned mean hook enters an MPCC formulation's prediction
    from lmpcc.control.mpcc import MPCCFormulation
    from lmpcc.control.params import MPCCParams
    from lmpcc.control.path import ReferencePath
    from lmpcc.vehicle.single_track import SingleTrack

    from lmpcc.control.learned import LMPCCOptions, learned_hook

    hook = learned_hook(model, LMPCCOptions(export="closed_form", variance="none"))
    form = MPCCFormulation(SingleTrack(model.params), ReferencePath([0.0, 100.0], [0.0, 0.0]),
                           MPCCParams(horizon=5, n_prob=5), learned=hook)
    xa = np.concatenate([x[0], [float(x[0, 0]) + 1.0], u[0]])
    ua = np.concatenate([[0.0, 0.0, 0.0], [float(x[0, 3])]])
    assert np.all(np.isfinite(np.asarray(form.dynamics.stage_map(xa, ua, np.zeros(0))).ravel()))
