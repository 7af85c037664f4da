"""Parameters of the MPCC: horizon, weights, constraint options and solver settings (SI units).

Defaults follow ``shared/reference/vehicle-mpcc.md`` §7. All dataclasses are frozen and validated on
construction; invalid values raise ``ValueError`` naming the field, the value and the allowed range.
Load from a file with ``lmpcc.config.load(MPCCParams, path)`` (unknown keys are refused).

The stage cost (paper eq. 2) with these weights, summed over stages i = 1..N, is

    q_obs,eff sum_j e_Obs,j^2 + q_edge sum_k e_Edg,k^2 + q_steer_rate delta_dot^2
    + q_fx_rate (FxF_dot^2 + FxR_dot^2) + q_con,eff e_Con^2 + q_lag e_Lag^2 + q_vel e_Vel^2
    + slack_quadratic s^2 + slack_linear s

plus sum_{j=1..N_prob} (q_sigma_r sigma_r,j^2 + q_sigma_vy sigma_vy,j^2) when a variance model is plugged
in. With prioritisation the controller sets q_con,eff = q_con (1 - con_reduction lambda) and
q_obs,eff = q_obs lambda, lambda = sigmoid((ttc_threshold - TTC) / ttc_scale); without it
q_con,eff = q_con and q_obs,eff = q_obs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from lmpcc.config import check_range

__all__ = ["LOAD_TRANSFER", "PATH_MODELS", "SOLVERS", "MPCCParams", "MPCCWeights", "SolverParams"]

SOLVERS = ("ipopt", "sqp", "fatrop")
"""Names of the solver back-ends (:mod:`lmpcc.control.solvers`)."""

LOAD_TRANSFER = ("force_states", "static")
PATH_MODELS = ("local", "global")
"""How the prediction model's normal loads get a_x (see :class:`MPCCParams`)."""

QPSOLVERS = ("qrqp", "osqp", "hpipm")
HPIPM_MODES = ("speed_abs", "speed", "balance", "robust")
SQP_HESSIANS = ("exact", "objective", "gauss-newton")
SQP_DERIVATIVES = ("stage", "whole")
EDGE_SLACKS = ("auto", "per_slot", "shared")
RTI_REVISION = 3
"""Revision of the fast path's algorithm (``SolverParams.rti()`` and what ``auto`` settings give it), part of
the cache key of every ``rti`` run and study stage: bumped when the same spec gives another result."""
SQP_CONVEXIFY = ("regularize", "stage-clip", "stage-reflect")
"""``regularize``: CasADi sqpmethod's identity shift of the whole Hessian; ``stage-*``: lmpcc's own SQP
(:mod:`lmpcc.control.sqp`) with stage-wise convexification."""


@dataclass(frozen=True)
class MPCCWeights:
    """Cost weights; each term of the stage cost is dimensionless.

    Attributes:
        q_con: contouring error e_Con^2 [1/m^2].
        q_lag: lag error e_Lag^2 [1/m^2].
        q_vel: velocity error (v_x - v_ref)^2 [s^2/m^2].
        q_steer_rate: steering rate delta_dot^2 [s^2/rad^2].
        q_fx_rate: longitudinal force rate F_x_dot^2, per axle [s^2/N^2].
        q_obs: obstacle term e_Obs^2 (before prioritisation) [-].
        q_edge: road-edge term e_Edg^2 [-].
        q_sigma_vy: propagated lateral-velocity variance sigma_vy^2 = Sigma[0,0] [s^2/m^2].
        q_sigma_r: propagated yaw-rate variance sigma_r^2 = Sigma[1,1] [s^2/rad^2].
        q_v_theta: progress-rate regulariser (v_theta - v_x)^2 [s^2/m^2]; small, it only keeps v_theta
            determined where the lag error is flat (not in the paper, 0 disables it).
        q_fx: axle-force regulariser F_xF^2 + F_xR^2 [1/N^2]; tiny, not in the paper: without it the split
            of a net force between front braking and rear driving is undetermined (the plans held -330 N
            front against +640 N rear on a straight), 0 disables it.
        slack_quadratic: quadratic weight on each soft-constraint slack [1/unit^2].
        slack_linear: linear weight on each slack (exact penalty for small violations) [1/unit].
        friction_slack: quadratic weight on the friction-circle slack, per (kN)^2 [1/kN^2].
    """

    q_con: float = 5.0
    q_lag: float = 200.0
    q_vel: float = 1.0
    q_steer_rate: float = 5.0
    q_fx_rate: float = 1e-8
    q_obs: float = 50.0
    q_edge: float = 50.0
    q_sigma_vy: float = 1e2
    q_sigma_r: float = 1e2
    q_v_theta: float = 1e-3
    q_fx: float = 1e-9
    slack_quadratic: float = 1e4
    slack_linear: float = 1e3
    friction_slack: float = 1e2

    def __post_init__(self) -> None:
        o = type(self).__name__
        for name in (f.name for f in fields(self)):
            check_range(o, name, getattr(self, name), 0.0, 1e12, low_open=False)


@dataclass(frozen=True)
class SolverParams:
    """Solver back-end and its limits.

    Attributes:
        name: ``"ipopt"`` (interior point, MUMPS; robust reference), ``"sqp"`` (CasADi sqpmethod, RTI-style
            with few iterations) or ``"fatrop"`` (structure-exploiting interior point).
        max_iter: iteration limit (IPOPT/FATROP iterations, or SQP iterations) [-]; 0 makes every solve fail,
            which the tests use to exercise the fallback.
        tol: convergence tolerance of IPOPT/FATROP [-].
        acceptable_tol: IPOPT stops at "solved to acceptable level" after ``acceptable_iter`` iterations with
            a scaled NLP error below this [-]. When the horizon reaches a gate it cannot fully meet (soft
            constraints active), the exact optimum can take IPOPT hundreds of iterations while a plan
            within 1e-2 is as good for control.
        acceptable_iter: see ``acceptable_tol`` [-].
        ipopt_mu_strategy: IPOPT's barrier update, ``"monotone"`` (default: with a small ``ipopt_mu_init``
            a warm-started solve does not stall where the horizon first reaches a gate) or ``"adaptive"``.
        ipopt_mu_init: initial barrier parameter of a warm-started IPOPT solve [-].
        qpsol: QP solver of ``sqp``: ``"qrqp"``, ``"osqp"`` or ``"hpipm"``.
        hpipm_mode: HPIPM's mode (``"speed_abs"``, ``"speed"``, ``"balance"``, ``"robust"``).
        hpipm_tol: HPIPM's exit tolerance on the stationarity residual (the equality, inequality and
            complementarity residuals at a tenth of it); ``None`` keeps the mode's defaults. An RTI step
            needs a QP solution only to the accuracy of its linearisation.
        hpipm_iter_max: HPIPM's interior-point iteration limit [-].
        sqp_hessian: ``"exact"`` -- the Hessian of the Lagrangian (default); ``"objective"`` -- the exact
            Hessian of the cost only (constraint curvature dropped, Gauss-Newton-like: cheaper to evaluate,
            but too poor a model for few iterations; kept for experiments); ``"gauss-newton"`` --
            2 J_r^T J_r + eps I from the cost's residuals
            (:attr:`lmpcc.control.ocp.assembly.AssembledNLP.gauss_newton_residuals`), convex by construction.
        gauss_newton_regularisation: eps of the Gauss-Newton Hessian (scaled units) [-].
        sqp_convexify: how ``sqp`` makes the QP convex: ``"regularize"`` -- CasADi ``sqpmethod``, one
            identity shift of the whole Hessian from its Gershgorin bound; ``"stage-clip"`` /
            ``"stage-reflect"`` -- lmpcc's stage-structured SQP (:mod:`lmpcc.control.sqp`, HPIPM only),
            each stage block's eigenvalues clipped at / mirrored to at least ``sqp_convexify_margin``.
        sqp_derivatives: how the stage-wise SQP evaluates f, g and their exact derivatives: ``"stage"`` --
            one compiled function per kind of stage, mapped over the horizon
            (:mod:`lmpcc.control.stage_functions`; the same values); ``"whole"`` -- functions of the whole
            NLP, whose long code leaves the caches between two calls [-].
        sqp_convexify_margin: smallest eigenvalue of a convexified stage block (scaled units) [-].
        sqp_line_search: the stage-wise SQP's step-halvings on the l1 merit function per iteration; 0 takes
            full steps (the classical real-time iteration) [-].
        sqp_tol_pr: sqpmethod stops once the constraint violation (inf-norm, scaled units) is below this
            and the dual infeasibility below ``sqp_tol_du`` [-].
        sqp_tol_du: see ``sqp_tol_pr``; the fast path sets it huge so that only feasibility decides [-].
        sqp_min_iter: SQP iterations always taken [-] (the convergence test at the warm start alone would
            otherwise stop before any step).
        sqp_accept_max_iter: with ``sqp`` the iteration limit is the RTI design, so a solve that used all
            ``max_iter`` iterations with finite cost and a primal infeasibility below ``sqp_max_infeasibility``
            is accepted (status ``ok:max_iter``) [-].
        sqp_max_infeasibility: largest constraint violation (inf-norm, scaled units) accepted then [-].
        sigma_curvature: keep the second derivatives of the Sigma gap constraints (the covariance states of
            an L-MPCC with a variance cost) in the Hessian of the Lagrangian; False (default) leaves them out,
            a generalised Gauss-Newton step for those rows (``ipopt`` and ``sqp`` with an exact Hessian) [-].
        time_budget: wall time a solve may take, event and rescue calls included [s]; None: no limit. With
            the stage-wise SQP only: it starts no iteration that it predicts (from the mean iteration of the
            solve so far, or of the previous solve) to end after the budget, and returns its iterate, accepted
            if its violation is below ``sqp_max_infeasibility`` (status ``ok:time_budget``); the next step
            continues from it, as the real-time iteration does. Results then depend on the machine's speed,
            so it is off by default and not part of any study (a hard real-time guarantee for a deployment).
        max_solve_time: a solve taking longer than this wall time is treated as late and falls back to
            the shifted previous plan [s]; ``inf`` disables the check.
        max_consecutive_failures: failed/late solves in a row after which the controller reports a terminal
            failure [-].
        print_level: solver verbosity (0 = silent) [-].
        warm_start_dual: warm start the multipliers from the shifted previous solution (IPOPT uses
            ``warm_start_init_point``) [-].
        event_calls: ``sqp`` only: extra solver calls (each up to ``max_iter`` more iterations, continued from
            the last iterate and its multipliers) allowed while a solve has not converged, during the
            ``event_steps`` steps after an obstacle becomes known: the real-time iteration's few iterations
            cannot turn a plan round an obstacle that appears a short way ahead. 0: off [-].
        event_steps: steps after a newly known obstacle in which ``event_calls`` apply [-].
        rescue_calls: ``sqp`` only: extra solver calls at any step while a solve ends at its iteration limit
            with a constraint violation above ``sqp_max_infeasibility``, which would otherwise be a failed
            solve and a fallback to the shifted plan: a violation that halves at every iteration but ends
            just above the threshold gets more iterations instead of a fallback [-].
        codegen: evaluate the NLP's derivatives (Hessian of the Lagrangian, constraint Jacobian, objective
            gradient) as compiled C instead of CasADi's interpreter (``ipopt`` and ``sqp``;
            :mod:`lmpcc.control.codegen`): ``True``, ``False`` or ``"auto"`` (default: compiled when a C
            compiler is found, else the interpreter after one warning per process; ``fatrop`` never compiles).
            The closed loops are the same; the first build of an NLP structure compiles for up to a minute or
            two, later builds, in any process, load the cached library (:attr:`compiles`) [-].
        codegen_flags: compiler flags of ``codegen`` (``-O1`` balances compile time against speed; ``-O0``
            compiles faster and runs slower) [-].
    """

    name: str = "ipopt"
    max_iter: int = 200
    tol: float = 1e-6
    acceptable_tol: float = 1e-2
    acceptable_iter: int = 3
    ipopt_mu_strategy: str = "monotone"
    ipopt_mu_init: float = 1e-2
    qpsol: str = "qrqp"
    hpipm_mode: str = "speed_abs"
    hpipm_tol: float | None = None
    hpipm_iter_max: int = 100
    sqp_hessian: str = "exact"
    gauss_newton_regularisation: float = 1e-4
    sqp_convexify: str = "regularize"
    sqp_derivatives: str = "stage"
    sqp_convexify_margin: float = 1e-4
    sqp_line_search: int = 4
    sqp_tol_pr: float = 1e-6
    sqp_tol_du: float = 1e-6
    sqp_min_iter: int = 0
    sqp_accept_max_iter: bool = True
    sqp_max_infeasibility: float = 1e-2
    sigma_curvature: bool = False
    time_budget: float | None = None
    max_solve_time: float = math.inf
    max_consecutive_failures: int = 5
    print_level: int = 0
    warm_start_dual: bool = True
    event_calls: int = 0
    rescue_calls: int = 0
    event_steps: int = 10
    codegen: bool | str = "auto"
    codegen_flags: tuple[str, ...] = ("-O1",)

    def __post_init__(self) -> None:
        o = type(self).__name__
        from lmpcc.control.codegen import check_setting

        check_setting(o, self.codegen)
        flags = (self.codegen_flags,) if isinstance(self.codegen_flags, str) else tuple(self.codegen_flags)
        if not all(isinstance(f, str) and f.startswith("-") for f in flags):
            raise ValueError(f"{o}.codegen_flags = {self.codegen_flags!r} is invalid: expected compiler flags such as ('-O1',)")
        object.__setattr__(self, "codegen_flags", flags)
        if self.codegen is True and self.name == "fatrop":
            raise ValueError(f"{o}.codegen = True is invalid for name = 'fatrop': allowed with 'ipopt' and 'sqp'")
        if self.name not in SOLVERS:
            raise ValueError(f"{o}.name = {self.name!r} is invalid: allowed {', '.join(SOLVERS)}")
        if self.qpsol not in QPSOLVERS:
            raise ValueError(f"{o}.qpsol = {self.qpsol!r} is invalid: allowed {', '.join(QPSOLVERS)}")
        if self.hpipm_mode not in HPIPM_MODES:
            raise ValueError(
                f"{o}.hpipm_mode = {self.hpipm_mode!r} is invalid: allowed {', '.join(HPIPM_MODES)}"
            )
        if self.sqp_hessian not in SQP_HESSIANS:
            raise ValueError(
                f"{o}.sqp_hessian = {self.sqp_hessian!r} is invalid: allowed {', '.join(map(repr, SQP_HESSIANS))}"
            )
        if self.sqp_derivatives not in SQP_DERIVATIVES:
            raise ValueError(
                f"{o}.sqp_derivatives = {self.sqp_derivatives!r} is invalid: allowed {', '.join(map(repr, SQP_DERIVATIVES))}"
            )
        if self.sqp_convexify not in SQP_CONVEXIFY:
            raise ValueError(
                f"{o}.sqp_convexify = {self.sqp_convexify!r} is invalid: allowed {', '.join(map(repr, SQP_CONVEXIFY))}"
            )
        if self.sqp_convexify != "regularize" and (self.name != "sqp" or self.qpsol != "hpipm"):
            raise ValueError(
                f"{o}.sqp_convexify = {self.sqp_convexify!r} is invalid for name = {self.name!r}, qpsol = "
                f"{self.qpsol!r}: the stage-wise SQP needs name = 'sqp' and qpsol = 'hpipm'"
            )
        check_range(o, "sqp_convexify_margin", self.sqp_convexify_margin, 0.0, 1e6)
        _check_int(o, "sqp_line_search", self.sqp_line_search, 0, 30)
        check_range(o, "gauss_newton_regularisation", self.gauss_newton_regularisation, 0.0, 1e6, low_open=False)
        _check_int(o, "max_iter", self.max_iter, 0, 100000)
        _check_int(o, "hpipm_iter_max", self.hpipm_iter_max, 1, 10000)
        if self.hpipm_tol is not None:
            check_range(o, "hpipm_tol", self.hpipm_tol, 0.0, 1.0)
        check_range(o, "tol", self.tol, 0.0, 1.0)
        check_range(o, "acceptable_tol", self.acceptable_tol, 0.0, 1.0)
        _check_int(o, "acceptable_iter", self.acceptable_iter, 0, 1000)
        if self.ipopt_mu_strategy not in ("monotone", "adaptive"):
            raise ValueError(
                f"{o}.ipopt_mu_strategy = {self.ipopt_mu_strategy!r} is invalid: allowed 'monotone', 'adaptive'"
            )
        check_range(o, "ipopt_mu_init", self.ipopt_mu_init, 0.0, 1e3)
        check_range(o, "sqp_max_infeasibility", self.sqp_max_infeasibility, 0.0)
        check_range(o, "sqp_tol_pr", self.sqp_tol_pr, 0.0)
        check_range(o, "sqp_tol_du", self.sqp_tol_du, 0.0)
        _check_int(o, "sqp_min_iter", self.sqp_min_iter, 0, 1000)
        if self.time_budget is not None:
            if not (isinstance(self.time_budget, (int, float)) and 0 < self.time_budget < math.inf):
                raise ValueError(f"{o}.time_budget = {self.time_budget!r} is invalid: allowed None or a wall time in (0, inf) s")
            if not self.stage_sqp:
                raise ValueError(
                    f"{o}.time_budget = {self.time_budget!r} is invalid with name = {self.name!r}, sqp_convexify = "
                    f"{self.sqp_convexify!r}: allowed with the stage-wise SQP only (name 'sqp', sqp_convexify "
                    f"{' or '.join(map(repr, SQP_CONVEXIFY[1:]))}, qpsol 'hpipm')"
                )
        if not (self.max_solve_time > 0):
            raise ValueError(
                f"{o}.max_solve_time = {self.max_solve_time!r} is invalid: allowed range (0, inf] s"
            )
        _check_int(o, "max_consecutive_failures", self.max_consecutive_failures, 1, 100000)
        _check_int(o, "print_level", self.print_level, 0, 12)
        _check_int(o, "event_calls", self.event_calls, 0, 100)
        _check_int(o, "event_steps", self.event_steps, 0, 100000)
        _check_int(o, "rescue_calls", self.rescue_calls, 0, 100)

    @property
    def compiles(self) -> bool:
        """Whether the NLP's derivatives are compiled: ``codegen`` resolved
        (:func:`lmpcc.control.codegen.resolve`: ``"auto"`` looks for the compiler); never with ``fatrop``."""
        from lmpcc.control.codegen import resolve

        return self.name != "fatrop" and resolve(self.codegen)

    @property
    def stage_sqp(self) -> bool:
        """The solver is lmpcc's stage-structured SQP (:mod:`lmpcc.control.sqp`)."""
        return self.name == "sqp" and self.sqp_convexify != "regularize"

    @classmethod
    def rti(cls, qpsol: str = "hpipm", **kwargs) -> SolverParams:
        """The fast path: an adaptive real-time iteration with lmpcc's stage-structured SQP
        (:mod:`lmpcc.control.sqp`: exact Hessian, each stage block's negative eigenvalues mirrored, HPIPM,
        l1-merit line search). One SQP step from the shifted previous solution; a second and third only
        while the constraint violation exceeds 0.02 or the dual infeasibility exceeds 100 (scaled units);
        an iterate with a violation up to 0.1 is accepted at the limit. With ``MPCCParams.edge_slack`` =
        ``"auto"`` the stage's edge rows share one slack (HPIPM's cost grows with the stage's controls).

        Why not CasADi's sqpmethod: it shifts the whole Hessian by its Gershgorin bound, and where the soft
        constraints carry large multipliers a few strongly indefinite stage blocks make that shift turn
        every QP step into a short gradient step (:mod:`lmpcc.control.sqp`). The iteration rule -- the
        feasibility test with a dual threshold -- converges the plan where the horizon reaches a gate, which
        neither feasibility alone nor a fixed single iteration does.

        For the 10 steps after an obstacle becomes known one more call (up to 3 more iterations) is
        allowed while a solve is at its limit (``event_calls``), so that the plan can turn round an obstacle
        that appears a short way ahead. The QPs are solved to ``hpipm_tol`` = 1e-3 (the accuracy of the
        linearisation).
        """
        opts = {
            "name": "sqp",
            "qpsol": qpsol,
            "hpipm_tol": 1e-3,
            "max_iter": 3,
            "sqp_min_iter": 1,
            "sqp_tol_pr": 0.02,
            "sqp_tol_du": 100.0,
            "sqp_max_infeasibility": 0.1,
            "event_calls": 1,
            "event_steps": 10,
            "rescue_calls": 1,
            "sqp_convexify": "stage-reflect",
        }
        opts.update(kwargs)
        return cls(**opts)


def _check_int(owner: str, name: str, value: object, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not (low <= value <= high):
        raise ValueError(f"{owner}.{name} = {value!r} is invalid: expected an integer in [{low}, {high}]")


@dataclass(frozen=True)
class MPCCParams:
    """Horizon, constraint and prioritisation settings of the MPCC, with its weights and solver.

    Attributes:
        horizon: number of stages N [-].
        ts: stage length T_s [s] (one explicit RK4 step per stage).
        n_prob: stages over which a variance model propagates and penalises Sigma (N_prob <= N) [-].
        vx_min: lower bound on v_x over the horizon [m/s].
        v_theta_max_factor: upper bound v_theta <= factor * v_ref [-].
        friction_fraction: |F_x,i| <= friction_fraction * mu * F_z,i per axle [-].
        friction_circle: add the soft constraint F_x,i^2 + (F_y,i + dF_y,i)^2 <= (mu F_z,i)^2 [-].
        load_transfer: ``"force_states"`` -- F_z from the model's a_x at the start of each stage (its
            ``longitudinal_acceleration`` with static loads inside, i.e. (F_xF cos delta - F_yF sin delta
            + F_xR - F_drag)/m; the force states make it explicit), held over the stage, so stages stay
            decoupled; ``"static"`` -- static loads. (The reference's "previous stage of the iterate" would couple neighbouring stages and
            break the stage structure that FATROP/HPIPM exploit.)
        path_model: ``"local"`` -- per stage, a cubic Taylor model of the spline around the shifted previous
            plan's theta (NLP parameters; cheap derivatives), with theta kept within +-``path_window`` of
            the expansion point; ``"global"`` -- CasADi B-spline interpolants of the whole path.
        path_window: half-width of the theta box around each expansion point with the local model [m].
        obstacle_margin: clearance added to both semi-axes of the obstacle shape [m].
        obstacle_discs: number n_d of discs on the body axis that must each stay out of an obstacle
            (:mod:`lmpcc.control.costs`); 0 is the paper's CG point with the ellipse inflated by half the
            body, which misses the corners and the yaw of the body [-].
        obstacle_order: even exponent n of the superellipse obstacle shape, 2 = ellipse [-].
        edge_margin: clearance the soft edge constraint keeps between the body footprint and an edge [m]
            (the constraint is soft and a real-time iteration is not converged, so a few centimetres of
            margin keep the footprint check clean).
        obstacle_decay: rate c in e_Obs = exp(-c (sqrt(h) - 1)) [-].
        edge_decay: rate c in e_Edg = exp(-c d) [1/m].
        max_obstacles: obstacle slots in the NLP (unused slots are switched off) [-].
        max_edges: road-edge slots per stage in the NLP [-]; ``lmpcc simulate`` sizes them to the scenario on
            the fast path (``lmpcc.simulation.controllers.fast_path_edge_slots``).
        edge_slack: the slacks of a stage's road-edge rows: ``"per_slot"`` -- one per edge slot (penalises
            the sum of the violations); ``"shared"`` -- one for all slots of the stage (penalises the largest
            violation; on a road one edge is violated at a time, so the two agree there); ``"auto"`` --
            shared with the stage-wise SQP of the fast path (``SolverParams.sqp_convexify = "stage-*"``),
            per slot otherwise. The slacks are controls of the QP, and HPIPM's Riccati recursion costs
            O(N (n_x + n_u)^3): with the 6 edge slots, sharing takes n_u from 14 to 9 (4 inputs, 2
            obstacle, 1 edge, 2 friction-circle slacks).
        ttc_threshold: TTC at which the prioritisation lambda = 0.5 [s].
        ttc_scale: width of the sigmoid in lambda [s].
        con_reduction: q_con,eff = q_con (1 - con_reduction lambda) [-].
        prioritisation: ``None`` follows the scenario's flag; True/False overrides it.
        steer_lag: time constant tau of a first-order steering actuator, d delta/dt = (delta_c - delta) / tau,
            that the controller compensates (0: no lag, the command is the plan's delta at T_s) [s]. With
            tau > 0 the plan's actuator state is the *actual* steering angle, x_0 takes the measured one, and
            the command held over the first stage is the one that brings the lag from delta_0 to the plan's
            delta_1 in T_s: delta_c = (delta_1 - e^{-T_s/tau} delta_0) / (1 - e^{-T_s/tau}).
        fx_lag: the same for the longitudinal-force actuators of both axles [s]. The inverse amplifies
            noise on the measured actuator value by e^{-T_s/tau} / (1 - e^{-T_s/tau}) (0.58 for the
            steering at tau = T_s = 0.05 s, 1.54 for the forces at tau = 0.1 s); the plants' actuator
            channels are exact by default, as a steering-angle sensor and the brake/drive controllers are.
        sigma_jacobian: how A_k = d[v_y, r]_{k+1}/d[v_y, r]_k and B_k = d[v_y, r]_{k+1}/d[dF_yF, dF_yR] of the
            covariance propagation are taken: ``"rk4"`` -- the Jacobians of the RK4 stage map itself (exact
            for the model the NLP predicts with; second derivatives of four tyre evaluations in the NLP);
            ``"linear_rk4"`` (default) -- RK4 of the system
            linearised at the stage start, A = sum_{i=0..4} (T_s J)^i / i!, B = T_s sum_{i=0..3} (T_s J)^i /
            (i+1)! B_c with J = df_s/ds, B_c = df_s/dd (one tyre evaluation; equal to the RK4 Jacobian for a
            linear model); ``"euler"`` -- A = I + T_s J, B = T_s B_c (poor where T_s times the lateral
            eigenvalue is not small: at 15 m/s T_s J ~ -0.56 gives A_vv = 0.44 against 0.56) [-].
        sigma_dynamics: the Sigma gap constraints in the NLP: ``"affine"`` -- the covariance step
            f_Sigma(x_k, u_k, Sigma_k) linearised around the shifted previous plan (its value, and its
            Jacobians in x, u and Sigma, refreshed as NLP parameters each step, with Sigma along the plan
            propagated exactly): Sigma stays symbolic (affine) in the decision variables, so the variance
            cost pulls on the plan with its exact first-order sensitivity, while the gap rows are linear and
            one QP step satisfies them (the nonlinear rows are not, for a real-time iteration); ``"exact"``
            -- the nonlinear f_Sigma in the NLP [-].
        edge_slack_factor: the explicit obstacle-vs-road-edge rule: a road-edge slack costs this many times
            an obstacle slack of the same size (quadratic and linear weight), so when both soft constraints
            cannot hold the plan gives up obstacle margin (``obstacle_margin``, a buffer beyond the inflated
            body) before it leaves the road (the track itself). 1 weighs them alike [-].
        weights: cost weights.
        solver: solver back-end and limits.
    """

    horizon: int = 30
    ts: float = 0.05
    n_prob: int = 20
    vx_min: float = 3.0
    v_theta_max_factor: float = 1.2
    friction_fraction: float = 0.99
    friction_circle: bool = False
    load_transfer: str = "force_states"
    path_model: str = "local"
    path_window: float = 4.0
    obstacle_margin: float = 0.3
    obstacle_discs: int = 3
    obstacle_order: int = 6
    edge_margin: float = 0.05
    obstacle_decay: float = 3.0
    edge_decay: float = 2.0
    max_obstacles: int = 2
    max_edges: int = 6
    ttc_threshold: float = 2.0
    ttc_scale: float = 0.2
    con_reduction: float = 0.95
    prioritisation: bool | None = None
    steer_lag: float = 0.0
    fx_lag: float = 0.0
    sigma_jacobian: str = "linear_rk4"
    sigma_dynamics: str = "affine"
    edge_slack_factor: float = 1.0
    edge_slack: str = "auto"
    weights: MPCCWeights = field(default_factory=MPCCWeights)
    solver: SolverParams = field(default_factory=SolverParams)

    def __post_init__(self) -> None:
        o = type(self).__name__
        if self.edge_slack not in EDGE_SLACKS:
            raise ValueError(f"{o}.edge_slack = {self.edge_slack!r} is invalid: allowed {', '.join(map(repr, EDGE_SLACKS))}")
        _check_int(o, "horizon", self.horizon, 2, 500)
        check_range(o, "ts", self.ts, 0.0, 1.0, unit="s")
        _check_int(o, "n_prob", self.n_prob, 0, self.horizon)
        check_range(o, "vx_min", self.vx_min, 0.0, 50.0, unit="m/s")
        check_range(o, "v_theta_max_factor", self.v_theta_max_factor, 1.0, 5.0, low_open=False)
        check_range(o, "friction_fraction", self.friction_fraction, 0.0, 1.0, high_open=False)
        if self.load_transfer not in LOAD_TRANSFER:
            raise ValueError(
                f"{o}.load_transfer = {self.load_transfer!r} is invalid: allowed {', '.join(LOAD_TRANSFER)}"
            )
        if self.path_model not in PATH_MODELS:
            raise ValueError(
                f"{o}.path_model = {self.path_model!r} is invalid: allowed {', '.join(PATH_MODELS)}"
            )
        check_range(o, "path_window", self.path_window, 0.0, 100.0, unit="m")
        check_range(o, "obstacle_margin", self.obstacle_margin, 0.0, 10.0, low_open=False, unit="m")
        _check_int(o, "obstacle_discs", self.obstacle_discs, 0, 10)
        _check_int(o, "obstacle_order", self.obstacle_order, 2, 12)
        if self.obstacle_order % 2:
            raise ValueError(f"{o}.obstacle_order = {self.obstacle_order!r} is invalid: expected an even integer")
        check_range(o, "edge_margin", self.edge_margin, 0.0, 5.0, low_open=False, unit="m")
        check_range(o, "obstacle_decay", self.obstacle_decay, 0.0, 100.0)
        check_range(o, "edge_decay", self.edge_decay, 0.0, 100.0, unit="1/m")
        _check_int(o, "max_obstacles", self.max_obstacles, 0, 50)
        _check_int(o, "max_edges", self.max_edges, 0, 20)
        check_range(o, "ttc_threshold", self.ttc_threshold, 0.0, 60.0, unit="s")
        check_range(o, "ttc_scale", self.ttc_scale, 0.0, 60.0, unit="s")
        check_range(o, "con_reduction", self.con_reduction, 0.0, 1.0, low_open=False, high_open=False)
        check_range(o, "steer_lag", self.steer_lag, 0.0, 5.0, low_open=False, unit="s")
        check_range(o, "fx_lag", self.fx_lag, 0.0, 5.0, low_open=False, unit="s")
        if self.sigma_jacobian not in ("rk4", "linear_rk4", "euler"):
            raise ValueError(
                f"{o}.sigma_jacobian = {self.sigma_jacobian!r} is invalid: allowed 'rk4', 'linear_rk4', 'euler'"
            )
        if self.sigma_dynamics not in ("affine", "exact"):
            raise ValueError(f"{o}.sigma_dynamics = {self.sigma_dynamics!r} is invalid: allowed 'affine', 'exact'")
        check_range(o, "edge_slack_factor", self.edge_slack_factor, 0.0, 1e6, unit="")
        if self.prioritisation is not None and not isinstance(self.prioritisation, bool):
            raise ValueError(
                f"{o}.prioritisation = {self.prioritisation!r} is invalid: expected true, false or none"
            )
        if not isinstance(self.weights, MPCCWeights):
            raise ValueError(f"{o}.weights = {self.weights!r} is invalid: expected MPCCWeights")
        if not isinstance(self.solver, SolverParams):
            raise ValueError(f"{o}.solver = {self.solver!r} is invalid: expected SolverParams")

    @property
    def horizon_time(self) -> float:
        """N T_s [s]."""
        return self.horizon * self.ts
