"""Solver back-ends for the MPCC NLP: one ``casadi.nlpsol`` built once, called every step.

- ``ipopt``: interior point with MUMPS, exact Hessian; the robust reference. Warm start from the shifted
  primal-dual solution (``warm_start_init_point``, small initial barrier).
- ``sqp``: an SQP with a small iteration limit, a real-time-iteration-like scheme. Reaching the limit with a
  nearly feasible iterate is accepted (``ok:max_iter``), since the limit is the design. Two
  implementations (``SolverParams.sqp_convexify``): CasADi ``sqpmethod`` (exact Hessian shifted to
  convexity as a whole; QP by ``qrqp``, ``osqp`` or ``hpipm``), or lmpcc's stage-structured SQP
  (:mod:`lmpcc.control.sqp`: each stage block convexified on its own, HPIPM, l1-merit line search), the
  fast path's default (``SolverParams.rti()``).
- ``fatrop``: structure-exploiting interior point (``structure_detection='auto'``).

Every call returns a :class:`SolveOutput` with the wall time of the solver call alone [s].
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lmpcc.control.params import SolverParams
from lmpcc.control.sqp import StageSQP
from lmpcc.control.stage_functions import StageDerivatives

__all__ = ["NLPSolver", "SolveOutput"]


@dataclass(frozen=True)
class SolveOutput:
    """One solver call.

    Attributes:
        w: primal solution (scaled decision vector).
        lam_x, lam_g: bound and constraint multipliers.
        cost: objective value.
        success: the back-end's success flag (or accepted at the SQP iteration limit).
        status: the back-end's return status (prefixed ``ok:`` when accepted at the iteration limit).
        iterations: iterations used.
        solve_time: wall time of the call [s].
        cpu_time: process CPU time of the call [s] (single-threaded solvers: less sensitive than the
            wall time to other processes on a shared machine).
        infeasibility: largest constraint or bound violation at ``w`` (scaled units).
    """

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    cost: float
    success: bool
    status: str
    iterations: int
    solve_time: float
    infeasibility: float
    cpu_time: float = float("nan")


class NLPSolver:
    """A built ``nlpsol`` for a formulation's NLP (dict x, p, f, g) and its constraint bounds.

    Args:
        nlp: ``{"x", "p", "f", "g"}`` SX expressions.
        lbg, ubg: constraint bounds.
        params: solver choice and limits.
        structure: the OCP block structure ``{"N", "nx", "nu", "ng"}`` (lists per stage) for HPIPM.
        curvature_rows: optional mask of the rows of g whose curvature enters the Hessian of the Lagrangian
            (None: all). The MPCC leaves out its Sigma gap rows unless ``SolverParams.sigma_curvature``: a
            generalised Gauss-Newton treatment of the covariance propagation, whose exact second
            derivatives (third derivatives of the stage map) are expensive and indefinite.
        residuals: the cost's least-squares residuals (``sqp_hessian = "gauss-newton"``).
        stages: the NLP per stage (a list of :class:`lmpcc.control.stage_functions.StageProblem`, or a
            callable returning it, called only when needed): with ``sqp_derivatives = "stage"`` the stage-wise
            SQP evaluates its exact derivatives stage by stage.
    """

    def __init__(
        self,
        nlp: dict[str, Any],
        lbg: np.ndarray,
        ubg: np.ndarray,
        params: SolverParams,
        structure: dict[str, Any] | None = None,
        curvature_rows: np.ndarray | None = None,
        residuals: Any = None,
        stages: Any = None,
    ) -> None:
        if not isinstance(params, SolverParams):
            raise ValueError(f"NLPSolver: params = {params!r} is invalid: expected SolverParams")
        self.params = params
        self.lbg = np.asarray(lbg, dtype=float)
        self.ubg = np.asarray(ubg, dtype=float)
        self._g = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])
        self.name = params.name
        self._nlp = nlp
        self._residuals = residuals
        self._stages = stages
        if params.name == "sqp" and params.sqp_hessian == "gauss-newton" and residuals is None:
            raise ValueError("SolverParams.sqp_hessian = 'gauss-newton' needs the cost's residuals (NLPSolver residuals=)")
        self._curvature = None if curvature_rows is None or bool(np.all(curvature_rows)) else np.asarray(curvature_rows, bool)
        self.stage_sqp: StageSQP | None = None
        if params.stage_sqp:
            # lmpcc's own SQP loop (lmpcc.control.sqp): stage-wise convexification
            if structure is None:
                raise ValueError(f"SolverParams.sqp_convexify = {params.sqp_convexify!r} needs the OCP structure (N, nx, nu, ng)")
            self.options = {"qpsol": "hpipm", "qpsol_options": {"hpipm": self._hpipm_options()}}
            self.solver = None
            self.stage_sqp = self._stage_sqp(structure)
            return
        self.options = self._options(structure)  # as given to nlpsol (inspection, tests)
        self.solver = ca.nlpsol("mpcc_" + params.name, self._plugin(), nlp, self.options)
        from lmpcc.control.fastcall import BufferedCall

        # numpy in and out without DM conversions (lmpcc.control.fastcall)
        self._call = BufferedCall(self.solver)
        self._in_names = list(self.solver.name_in())
        self._out_names = list(self.solver.name_out())

    def reset(self) -> None:
        """Start afresh for a new closed loop (:meth:`lmpcc.control.sqp.StageSQP.reset`; the other back-ends
        keep nothing between calls but what each call is given)."""
        if self.stage_sqp is not None:
            self.stage_sqp.reset()

    def _evaluate(self, args: dict[str, Any], deadline: float | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """One solver call on numpy arguments by name (omitted ones: CasADi's defaults); (solution, stats).
        ``deadline``: the stage-wise SQP's (``SolverParams.time_budget``)."""
        if self.stage_sqp is not None:
            sol = self.stage_sqp(args["x0"], args["p"], args["lbx"], args["ubx"], args.get("lam_x0"), args.get("lam_g0"),
                                 deadline=deadline)
            return sol, self.stage_sqp.stats()
        out = self._call(*(args.get(n) for n in self._in_names))
        return dict(zip(self._out_names, out)), self._call.stats()

    def _hpipm_options(self) -> dict[str, Any]:
        p = self.params
        opts: dict[str, Any] = {"warm_start": 0, "mode": p.hpipm_mode, "iter_max": p.hpipm_iter_max}
        if p.hpipm_tol is not None:
            # stationarity to tol, the equality, inequality and complementarity residuals a tenth of it
            opts.update({"res_g_max": p.hpipm_tol, "res_b_max": 0.1 * p.hpipm_tol,
                         "res_d_max": 0.1 * p.hpipm_tol, "res_m_max": 0.1 * p.hpipm_tol})
        return opts

    def _stage_sqp(self, structure: dict[str, Any]) -> StageSQP:
        """:class:`lmpcc.control.sqp.StageSQP` on this NLP with the Hessian of ``sqp_hessian``."""
        p = self.params
        compile_fn = None
        if p.compiles:
            from lmpcc.control.codegen import compile_function

            def compile_fn(fn: ca.Function) -> ca.Function:
                return compile_function(fn, p.codegen_flags)

        derivatives, hess, lam_f, lam_g = None, None, None, None
        if p.sqp_derivatives == "stage" and p.sqp_hessian == "exact" and self._stages is not None:
            stages = self._stages() if callable(self._stages) else self._stages
            jac_sp = ca.jacobian_sparsity(self._nlp["g"], self._nlp["x"])
            derivatives = StageDerivatives(stages, int(self._nlp["x"].shape[0]), int(self._nlp["p"].shape[0]),
                                           int(self._nlp["g"].shape[0]), jac_sp, curvature=self._curvature)
        else:
            hess, lam_f, lam_g = self._hessian_expression(p.sqp_hessian)
        return StageSQP(
            self._nlp, hess, lam_f, lam_g, self.lbg, self.ubg, structure,
            convexify=p.sqp_convexify, margin=p.sqp_convexify_margin, qp_options=self._hpipm_options(),
            max_iter=p.max_iter, min_iter=p.sqp_min_iter, tol_pr=p.sqp_tol_pr, tol_du=p.sqp_tol_du,
            max_ls=p.sqp_line_search, compile=compile_fn,
            keep_pr=p.sqp_max_infeasibility if p.sqp_accept_max_iter else np.inf, derivatives=derivatives,
        )

    def _hessian_expression(self, kind: str) -> tuple[Any, Any, Any]:
        """(H, lam_f, lam_g) SX: ``"exact"`` -- the Hessian of lam_f f + lam_g^T g over the kept rows
        (``curvature_rows``); ``"objective"`` and ``"gauss-newton"``: :meth:`_approximate_hessian`."""
        if kind != "exact":
            return self._approx_expr(kind)
        w, g = self._nlp["x"], self._nlp["g"]
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", g.shape[0])
        keep = list(range(g.shape[0])) if self._curvature is None else np.flatnonzero(self._curvature).tolist()
        lag = lam_f * self._nlp["f"] + ca.dot(lam_g[keep], g[keep])
        return ca.hessian(lag, w)[0], lam_f, lam_g

    def _plugin(self) -> str:
        return {"ipopt": "ipopt", "sqp": "sqpmethod", "fatrop": "fatrop"}[self.params.name]

    def _hessian(self, masked_only: bool = True) -> ca.Function | None:
        """Hessian of lam_f f + sum over the kept rows of lam_g g (``curvature_rows``; all rows without a
        mask), in the layout the back-end takes; None when ``masked_only`` and there is no mask."""
        if self._curvature is None and masked_only:
            return None
        w, par = self._nlp["x"], self._nlp["p"]
        hess, lam_f, lam_g = self._hessian_expression("exact")
        if self.params.name == "ipopt":  # IPOPT takes the upper triangle
            return ca.Function(
                "nlp_hess_l", [w, par, lam_f, lam_g], [ca.triu(hess)], ["x", "p", "lam_f", "lam_g"],
                ["triu_hess_gamma_x_x"],
            )
        return ca.Function(
            "nlp_hess_l", [w, par, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"]
        )

    def _approx_expr(self, kind: str) -> tuple[Any, Any, Any]:
        """(H, lam_f, lam_g) of a Hessian approximation: ``"objective"`` -- lam_f times the exact Hessian of
        f; ``"gauss-newton"`` -- lam_f (2 J_r^T J_r + eps I), J_r the Jacobian of the cost residuals
        (``residuals``) and eps = ``gauss_newton_regularisation``: no constraint curvature (the
        multiplier-weighted second derivatives of the dynamics and of the soft constraints), so the QP is
        convex at any iterate."""
        w = self._nlp["x"]
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", self._nlp["g"].shape[0])
        if kind == "objective":
            return lam_f * ca.hessian(self._nlp["f"], w)[0], lam_f, lam_g
        jr = ca.jacobian(self._residuals, w)
        eps = self.params.gauss_newton_regularisation
        return lam_f * (2.0 * ca.mtimes(jr.T, jr) + eps * ca.SX.eye(w.shape[0])), lam_f, lam_g

    def _approximate_hessian(self, kind: str) -> ca.Function:
        """:meth:`_approx_expr` as the ``hess_lag`` function sqpmethod takes."""
        hess, lam_f, lam_g = self._approx_expr(kind)
        w, par = self._nlp["x"], self._nlp["p"]
        return ca.Function(
            "nlp_hess_l", [w, par, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"]
        )

    def _compiled(self, options: dict[str, Any]) -> dict[str, Any]:
        """``options`` with the derivative functions the back-end calls every iteration compiled to C
        (:mod:`lmpcc.control.codegen`): the Hessian (the given one or the exact one), and the objective
        gradient and constraint Jacobian (``jac_fg`` for sqpmethod, ``grad_f`` and ``jac_g`` for IPOPT)."""
        from lmpcc.control.codegen import compile_function

        flags = self.params.codegen_flags
        w, par, f, g = self._nlp["x"], self._nlp["p"], self._nlp["f"], self._nlp["g"]
        out = dict(options)
        hess = out.get("hess_lag") or self._hessian(masked_only=False)
        out["hess_lag"] = compile_function(hess, flags)
        grad = ca.gradient(f, w)
        jac = ca.jacobian(g, w)
        if self.params.name == "sqp":
            out["jac_fg"] = compile_function(
                ca.Function("nlp_jac_fg", [w, par], [f, grad, g, jac], ["x", "p"], ["f", "grad_f_x", "g", "jac_g_x"]),
                flags,
            )
        else:
            out["grad_f"] = compile_function(ca.Function("nlp_grad_f", [w, par], [f, grad], ["x", "p"], ["f", "grad_f_x"]), flags)
            out["jac_g"] = compile_function(ca.Function("nlp_jac_g", [w, par], [g, jac], ["x", "p"], ["g", "jac_g_x"]), flags)
        return out

    def _options(self, structure: dict[str, Any] | None) -> dict[str, Any]:
        p = self.params
        common: dict[str, Any] = {"print_time": False, "error_on_fail": False}
        masked = self._hessian() if p.name in ("ipopt", "sqp") and p.sqp_hessian == "exact" else None
        if masked is not None:
            common["hess_lag"] = masked
        if p.name == "ipopt":
            ipopt = {
                "print_level": p.print_level,
                "max_iter": p.max_iter,
                "tol": p.tol,
                "acceptable_tol": p.acceptable_tol,
                "acceptable_iter": p.acceptable_iter,
                "acceptable_constr_viol_tol": 1e-3,
                "linear_solver": "mumps",
                "sb": "yes",
                "mu_strategy": p.ipopt_mu_strategy,
            }
            if p.warm_start_dual:
                ipopt.update(
                    {
                        "warm_start_init_point": "yes",
                        "warm_start_bound_push": 1e-6,
                        "warm_start_bound_frac": 1e-6,
                        "warm_start_slack_bound_push": 1e-6,
                        "warm_start_slack_bound_frac": 1e-6,
                        "warm_start_mult_bound_push": 1e-6,
                        "mu_init": p.ipopt_mu_init,
                    }
                )
            opts = {**common, "ipopt": ipopt}
            return self._compiled(opts) if p.compiles else opts
        if p.name == "sqp":
            qp_opts: dict[str, Any] = {"error_on_fail": False}
            if p.qpsol == "qrqp":
                qp_opts.update({"print_iter": False, "print_header": False, "print_info": False})
            elif p.qpsol == "osqp":
                qp_opts.update(
                    {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 4000}}
                )
            elif p.qpsol == "hpipm":
                if structure is None:
                    raise ValueError("SolverParams.qpsol = 'hpipm' needs the OCP structure (N, nx, nu, ng)")
                qp_opts.update(structure)
                qp_opts["hpipm"] = self._hpipm_options()
            extra: dict[str, Any] = {}
            if p.sqp_hessian in ("objective", "gauss-newton"):
                extra["hess_lag"] = self._approximate_hessian(p.sqp_hessian)
            if p.sqp_hessian == "gauss-newton":
                # 2 J^T J + eps I is positive definite by construction: sqpmethod's Gershgorin-based
                # regularisation would only add a needless shift to a PSD matrix that is not diagonally dominant
                extra["convexify_strategy"] = "none"
            opts = {
                **common,
                **extra,
                "qpsol": p.qpsol,
                "qpsol_options": qp_opts,
                "max_iter": p.max_iter,
                "hessian_approximation": "exact",
                "convexify_strategy": extra.pop("convexify_strategy", "regularize"),
                "convexify_margin": 1e-6,
                "print_header": False,
                "print_iteration": p.print_level > 0,
                "print_status": p.print_level > 0,
                "tol_pr": p.sqp_tol_pr,
                "tol_du": p.sqp_tol_du,
                "min_iter": p.sqp_min_iter,
                "min_step_size": 1e-12,
            }
            return self._compiled(opts) if p.compiles else opts
        return {
            **common,
            "structure_detection": "auto",
            "equality": [bool(v) for v in (self.lbg == self.ubg)],
            "expand": True,
            "debug": False,
            "fatrop": {"print_level": p.print_level, "max_iter": p.max_iter, "tol": p.tol, "mu_init": 1e-2},
        }

    def infeasibility(self, w: np.ndarray, p: np.ndarray, lbw: np.ndarray, ubw: np.ndarray,
                      g: np.ndarray | None = None) -> float:
        """max(0, lbg - g, g - ubg, lbw - w, w - ubw) at ``w`` (scaled units); ``g``: the constraints at ``w``
        when known (the solver returns them), else evaluated."""
        g = np.asarray(self._g(w, p) if g is None else g).reshape(-1)
        viol = [
            np.maximum(self.lbg - g, 0.0),
            np.maximum(g - self.ubg, 0.0),
            np.maximum(lbw - w, 0.0),
            np.maximum(w - ubw, 0.0),
        ]
        return float(max(np.max(v) if v.size else 0.0 for v in viol))

    def _more_calls(self, sol: dict[str, Any], stats: dict[str, Any], args: dict[str, Any], extra_calls: int,
                    deadline: float | None) -> tuple[dict[str, Any], dict[str, Any], int, bool]:
        """The event and rescue calls of :meth:`solve` (sqp): (last solution, its statistics, iterations of
        all calls, whether the time budget stopped them)."""
        prm = self.params
        iterations = int(stats.get("iter_count", 0) or 0)
        calls = rescues = 0
        budget_hit = str(stats.get("return_status")) == "Time_Budget_Exceeded"
        while prm.name == "sqp" and str(stats.get("return_status")) == "Maximum_Iterations_Exceeded" \
                and np.all(np.isfinite(sol["x"])):
            if calls < extra_calls:
                calls += 1
            elif rescues < prm.rescue_calls and self.infeasibility(
                    sol["x"], args["p"], args["lbx"], args["ubx"], g=np.asarray(sol["g"])) > prm.sqp_max_infeasibility:
                rescues += 1
            else:
                break
            if deadline is not None and time.perf_counter() + self.stage_sqp.iteration_time > deadline:
                budget_hit = True
                break
            args.update({"x0": sol["x"], "lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]})
            sol, stats = self._evaluate(args, deadline)
            iterations += int(stats.get("iter_count", 0) or 0)
            budget_hit = str(stats.get("return_status")) == "Time_Budget_Exceeded"
        return sol, stats, iterations, budget_hit

    def _verdict(self, stats: dict[str, Any], finite: bool, infeas: float, iterations: int, budget_hit: bool
                 ) -> tuple[bool, str]:
        """(success, status) of a solve: the solver's, with an iterate at the time budget or (sqp with
        ``sqp_accept_max_iter``) at the iteration limit accepted when its violation is small enough."""
        prm = self.params
        status = str(stats.get("return_status", "unknown"))
        success = bool(stats.get("success", False))
        if budget_hit and not success:
            if finite and infeas <= prm.sqp_max_infeasibility:
                success, status = True, f"ok:time_budget ({iterations} iterations)"
            else:
                status = f"time budget: violation {infeas:.3g} after {iterations} iterations ({status})"
        if (
            not success
            and finite
            and prm.name == "sqp"
            and prm.sqp_accept_max_iter
            and prm.max_iter > 0
            and iterations >= prm.max_iter and status == "Maximum_Iterations_Exceeded"
            and infeas <= prm.sqp_max_infeasibility
        ):
            success, status = True, f"ok:max_iter ({status})"
        if success and not finite:
            success, status = False, f"non-finite solution ({status})"
        return success, status

    def solve(
        self,
        w0: np.ndarray,
        p: np.ndarray,
        lbw: np.ndarray,
        ubw: np.ndarray,
        lam_x0: np.ndarray | None = None,
        lam_g0: np.ndarray | None = None,
        extra_calls: int = 0,
    ) -> SolveOutput:
        """Solve from the initial guess ``w0`` (and multipliers, if given). ``extra_calls`` (sqp): while a
        call ends at its iteration limit, call again from its iterate and multipliers, at most this many
        more times (:attr:`SolverParams.event_calls`); then up to :attr:`SolverParams.rescue_calls` more
        while the iterate's violation is above ``sqp_max_infeasibility``; all within
        :attr:`SolverParams.time_budget` when set."""
        args: dict[str, Any] = {"x0": w0, "p": p, "lbx": lbw, "ubx": ubw, "lbg": self.lbg, "ubg": self.ubg}
        if lam_x0 is not None and lam_g0 is not None and self.params.warm_start_dual:
            args["lam_x0"] = lam_x0
            args["lam_g0"] = lam_g0
        c0 = time.process_time()
        t0 = time.perf_counter()
        budget = self.params.time_budget
        deadline = None if budget is None else t0 + budget
        sol, stats = self._evaluate(args, deadline)
        sol, stats, iterations, budget_hit = self._more_calls(sol, stats, args, extra_calls, deadline)
        dt = time.perf_counter() - t0
        dc = time.process_time() - c0
        w = np.asarray(sol["x"]).reshape(-1)
        cost = float(np.asarray(sol["f"]).reshape(-1)[0])
        finite = np.all(np.isfinite(w)) and np.isfinite(cost)
        # the solver's g is at its returned x: no second evaluation of the constraints
        infeas = self.infeasibility(w, p, lbw, ubw, g=np.asarray(sol["g"])) if finite else float("inf")
        success, status = self._verdict(stats, bool(finite), infeas, iterations, budget_hit)
        return SolveOutput(
            w=w,
            lam_x=np.asarray(sol["lam_x"]).reshape(-1),
            lam_g=np.asarray(sol["lam_g"]).reshape(-1),
            cost=cost,
            success=success,
            status=status,
            iterations=iterations,
            solve_time=dt,
            infeasibility=infeas,
            cpu_time=dc,
        )
