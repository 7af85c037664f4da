"""BufferedCall: a CasADi function called on numpy through its buffer gives the plain call's values, for
dense and sparse inputs and outputs, mapped functions and an NLP solver with its statistics."""

import pickle

import casadi as ca
import numpy as np
import pytest

from lmpcc.control.fastcall import BufferedCall


def test_values_equal_the_plain_call_for_dense_and_sparse_inputs_and_outputs():
    x = ca.SX.sym("x", 3)
    M = ca.SX.sym("M", ca.Sparsity.lower(3))  # a sparse input
    y = ca.vertcat(x[0] * x[1], ca.sin(x[2]))
    J = ca.jacobian(ca.vertcat(x[0] ** 2, x[1] * x[2], 0), x)  # a sparse output
    f = ca.Function("f", [x, M], [y, J, M @ x, ca.dot(x, x)])
    rng = np.random.default_rng(0)
    xv, Mv = rng.normal(size=3), np.tril(rng.normal(size=(3, 3)))
    fast = BufferedCall(f)(xv, Mv)
    plain = [np.asarray(v) for v in f(xv, Mv)]
    for a, b in zip(fast, plain):
        np.testing.assert_array_equal(np.reshape(a, b.shape), b)
    assert fast[0].shape == (2,) and fast[1].shape == (3, 3) and fast[3].shape == (1,)
    # a mapped function: matrix inputs column-major, as CasADi takes them
    g = ca.Function("g", [x], [ca.vertcat(ca.sum1(x), x[0] - x[2])]).map(4)
    X = rng.normal(size=(3, 4))
    np.testing.assert_array_equal(BufferedCall(g, squeeze=False)(X)[0], np.asarray(g(X)))


def test_bad_calls_are_refused_and_the_call_survives_pickling():
    x = ca.SX.sym("x", 2)
    call = BufferedCall(ca.Function("f", [x], [2 * x]))
    with pytest.raises(ValueError, match=r"input 0 \(i0\) has 3 values, expected 2 x 1"):
        call(np.zeros(3))
    with pytest.raises(ValueError, match="1 arguments given, 2 expected|2 arguments given, 1 expected"):
        call(np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="expected a casadi.Function"):
        BufferedCall("f")
    np.testing.assert_array_equal(call(np.array([1.0, 2.0]))[0], [2.0, 4.0])
    back = pickle.loads(pickle.dumps(call))
    np.testing.assert_array_equal(back(np.array([3.0, 4.0]))[0], [6.0, 8.0])


def test_an_nlp_solver_through_its_buffer_matches_the_plain_call_and_reports_its_stats():
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    nlp = {"x": x, "p": p, "f": (x[0] - p) ** 4 + (x[1] + 2) ** 2 + 0.1 * ca.exp(x[0]), "g": x[0] + x[1]}
    opts = {"print_time": False, "print_header": False, "print_iteration": False, "print_status": False,
            "qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}}
    solver = ca.nlpsol("s", "sqpmethod", nlp, opts)
    args = {"x0": np.zeros(2), "p": [1.0], "lbx": -10.0, "ubx": 10 * np.ones(2), "lbg": [-1.0], "ubg": [1.0]}
    call = BufferedCall(solver)
    out = dict(zip(solver.name_out(), call(*(args.get(n) for n in solver.name_in()))))
    ref = solver(**args)
    for name in ("x", "f", "g", "lam_x", "lam_g"):
        np.testing.assert_allclose(out[name], np.asarray(ref[name]).reshape(-1), rtol=0, atol=0)
    stats = call.stats()
    assert stats["success"] and stats["iter_count"] == solver.stats()["iter_count"] > 0
    # an omitted input takes the solver's default (lbx = -inf, not 0) as in a plain call
    free = dict(zip(solver.name_out(), call(*(None if n == "lbx" else args.get(n) for n in solver.name_in()))))
    ref = solver(**{k: v for k, v in args.items() if k != "lbx"})
    np.testing.assert_allclose(free["x"], np.asarray(ref["x"]).reshape(-1), rtol=0, atol=0)
