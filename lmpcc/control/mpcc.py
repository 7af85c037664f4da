"""The MPCC optimal-control problem, described per stage, with one door for learned terms.

Stage variables (vehicle-mpcc.md §1, §8):

    x = [X, Y, psi, v_x, v_y, r, theta, delta, F_x,F, F_x,R (, S_vv, S_vr, S_rr)]     (10, or 13 with Sigma)
    u = [delta_dot, F_x,F_dot, F_x,R_dot, v_theta]                                   (4)
    s = slacks of the soft constraints at x_k (>= 0)                                 (ns)

and per-stage parameters p_k (scene: weights, v_ref, obstacles, the edges and path model at stage k; and
the learned hook's p_k). The OCP, in the form acados describes it:

- **dynamics** ``x_{k+1} = F(x_k, u_k, p_k)`` (:meth:`MPCCFormulation.stage_dynamics`): one explicit RK4
  step of length T_s of the body model ``rhs(x6, [delta, F_xF, F_xR], d_k, a_x,k)`` (paper eq. 1) with
  theta_dot = v_theta and the actuator rates, d_k = the learned mean at (x_k, u_k) held over the stage,
  a_x,k the *nominal* model's a_x at the stage start (the loads the targets use), plus the model's
  per-step correction e_r dr (Delta r placement ``"stage"``); with a variance, the 3 unique entries of
  Sigma over [v_y, r] follow ``Sigma_{k+1} = A_k Sigma_k A_k^T + B_k diag(var_k) B_k^T`` for
  k < N_prob and are held after (:mod:`lmpcc.control.uncertainty`), A_k, B_k the Jacobians of the body
  stage map with respect to [v_y, r] and [dF_yF, dF_yR] (``MPCCParams.sigma_jacobian``);
- **stage constraints** ``h(x_k, s_k, p_k) >= 0`` (:meth:`MPCCFormulation.stage_constraints`): friction
  limits |F_x,i| <= friction_fraction mu F_z,i (kN), soft obstacle rows a_j (h_j(p_i) - 1) + s_j >= 0 for
  each body disc centre p_i, soft edge rows a d_f/r + s_e >= 0 (front and rear corner, one slack per slot
  or one per stage: ``MPCCParams.edge_slack``), and
  optionally the soft friction circle F_x,i^2 + (F_y,i + dF_y,i)^2 <= (mu F_z,i)^2 (+ s, kN^2); an inactive
  slot (a = 0) gets a constant offset so that its row never duplicates the bound s >= 0; the friction
  rows of x_0 are kept but not enforced (x_0 is measured);
- **stage cost** ``l(x_k, u_k, s_k, p_k)`` (:meth:`MPCCFormulation.stage_cost`), paper eq. (2): the input
  and slack terms of stage k (k = 0..N-1) and the state terms of x_k (k = 1..N; x_0 is fixed)

      q_con,eff e_Con^2 + q_lag e_Lag^2 + q_vel (v_x - v_ref)^2 + q_obs,eff mean_i e_Obs,j(p_i)^2
      + q_edge mean_{f,r} e_Edg,k^2 + [1 <= k <= N_prob] (q_sigma_vy S_vv + q_sigma_r S_rr)
      + q_steer_rate delta_dot^2 + q_fx_rate (F_xF_dot^2 + F_xR_dot^2) + q_v_theta (v_theta - v_x)^2
      + q_fx (F_xF^2 + F_xR^2) + slack_quadratic |s|^2 + slack_linear sum s
        (edge slacks x edge_slack_factor: the explicit obstacle-vs-edge rule, ``MPCCParams``)

  with the terminal cost = the state terms at x_N. Obstacle and edge expressions are written once
  (:meth:`_obstacle_rows`, :meth:`_edge_rows`) and used by both the constraints and the cost.

One stage's rows, bounds and cost are built by one method (:meth:`MPCCFormulation._stage`) on any symbols:
the NLP stacks it over the stages, and :meth:`MPCCFormulation.stage_problems` gives each stage on its own
symbols for the fast path's stage-wise derivatives (:mod:`lmpcc.control.stage_functions`).

The solver layer stacks N copies: constraints ordered stage by stage,
``[gap_0, x_0 - x_meas, h_0, gap_1, h_1, ...]`` with gap_k = x_{k+1} - F(x_k, u_k, p_k) (the form
FATROP detects), decision variables ``w = [x_0, u_0, s_0, ..., x_{N-1}, u_{N-1}, s_{N-1}, x_N]`` in scaled
units (forces in kN, force rates in 10 kN/s, Sigma in 1e-2 units), and :attr:`structure` gives HPIPM the
block sizes.

All weights, v_ref, the obstacles, the per-stage edges, the local path model and the learned parameters
are NLP parameters, so the solver is built once and reused for any scenario.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import casadi as ca
import numpy as np

from lmpcc.control import costs
from lmpcc.control.learned import LearnedHook, combine_hooks
from lmpcc.control.params import MPCCParams, MPCCWeights
from lmpcc.control.path import LOCAL_FIELDS, ReferencePath, local_errors
from lmpcc.control.stage_functions import StageProblem
from lmpcc.control.uncertainty import N_SIGMA, SIGMA_NAMES, propagate
from lmpcc.vehicle.integrators import rk4_step
from lmpcc.vehicle.params import VehicleParams

__all__ = [
    "COST_TERMS",
    "INPUT_NAMES",
    "NU",
    "NX",
    "STATE_NAMES",
    "WEIGHT_NAMES",
    "LearnedHook",
    "MPCCFormulation",
    "MismatchHook",
    "PredictionModel",
    "VarianceHook",
]

STATE_NAMES = ("X", "Y", "psi", "vx", "vy", "r", "theta", "delta", "fx_front", "fx_rear")
INPUT_NAMES = ("delta_dot", "fx_front_dot", "fx_rear_dot", "v_theta")
IX, IY, IPSI, IVX, IVY, IR, ITHETA, IDELTA, IFXF, IFXR = range(10)
IDDELTA, IDFXF, IDFXR, IVTHETA = range(4)
NX, NU = 10, 4
"""Body + path + actuator states (the Sigma states, when present, follow at NX..NX+2)."""
WEIGHT_NAMES = tuple(f.name for f in fields(MPCCWeights))
"""Weight names in the order of the NLP's weight parameters (the fields of :class:`MPCCWeights`)."""
COST_TERMS = (
    "contouring",
    "lag",
    "velocity",
    "steer_rate",
    "fx_rate",
    "obstacle",
    "edge",
    "slack",
    "variance",
    "v_theta",
    "fx",
)

# An inactive obstacle/edge slot keeps its row in g (fixed structure) as a * g + (1 - a) * _OFF + s >= 0:
# far from active, instead of the row s >= 0 that would duplicate the slack's bound (degenerate for IPOPT).
_OFF = 10.0

# Decision-variable scaling: physical = scale * scaled. Forces in kN, force rates in 10 kN/s, Sigma in 1e-2.
_X_SCALE = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1e3, 1e3])
_SIGMA_SCALE = 1e-2
_U_SCALE = np.array([1.0, 1e4, 1e4, 1.0])


@runtime_checkable
class PredictionModel(Protocol):
    """What the formulation needs from a prediction model (e.g. :class:`lmpcc.vehicle.SingleTrack`).

    ``rhs(x, u, d, ax)`` must accept CasADi SX columns: x = [X, Y, psi, v_x, v_y, r], u = [delta, F_xF, F_xR],
    d = [dF_yF, dF_yR, dr] (or None), ax [m/s^2] (or None: static loads), and return the 6x1 derivative.
    ``params`` are the vehicle parameters (geometry, friction, limits). ``normal_loads(ax)`` and
    ``lateral_forces(x, u, ax)`` are used by the friction constraints when present;
    ``longitudinal_acceleration(x, u, d, ax)`` by the load transfer; ``stage_correction(d)`` (6-vector)
    is added after each RK4 step.
    """

    params: VehicleParams

    def rhs(self, x: Any, u: Any, d: Any = None, ax: Any = None) -> Any: ...


@dataclass(frozen=True)
class MismatchHook:
    """A learned mean alone (d_k = mean(x_k, u_k[, p_k])); kept for the older two-hook API: the
    formulation turns it, with an optional :class:`VarianceHook`, into one :class:`LearnedHook`.

    Attributes:
        function: CasADi function ``(x6, u3[, p])`` returning the 3x1 ``[dF_yF, dF_yR, dr]``.
        n_params: length of the per-stage parameter vector p (0 for a closed form).
        parameters: ``parameters(states (N, 10), inputs (N, 4)) -> (N, n_params)``.
    """

    function: ca.Function
    n_params: int = 0
    parameters: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None

    def __post_init__(self) -> None:
        _check_hook("MismatchHook", self.function, self.n_params, self.parameters, 3)


@dataclass(frozen=True)
class VarianceHook:
    """Predictive variances ``(x6, u3[, p]) -> [sigma^2_FyF, sigma^2_FyR]`` [N^2] alone (older API; see
    :class:`MismatchHook`)."""

    function: ca.Function
    n_params: int = 0
    parameters: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None

    def __post_init__(self) -> None:
        _check_hook("VarianceHook", self.function, self.n_params, self.parameters, 2)


def _check_hook(owner: str, fn: Any, n_params: int, parameters: Any, n_out: int) -> None:
    if not isinstance(fn, ca.Function):
        raise ValueError(f"{owner}.function = {fn!r} is invalid: expected a casadi.Function")
    if isinstance(n_params, bool) or not isinstance(n_params, int) or n_params < 0:
        raise ValueError(f"{owner}.n_params = {n_params!r} is invalid: expected an integer >= 0")
    n_in = 3 if n_params > 0 else 2
    if fn.n_in() != n_in:
        raise ValueError(
            f"{owner}.function has {fn.n_in()} inputs, expected {n_in} (x6, u3{', p' if n_params else ''})"
        )
    sizes = [fn.size1_in(0), fn.size1_in(1)] + ([fn.size1_in(2)] if n_params else [])
    want = [6, 3] + ([n_params] if n_params else [])
    if sizes != want:
        raise ValueError(f"{owner}.function input sizes {sizes} are invalid: expected {want}")
    if fn.n_out() < 1 or fn.numel_out(0) != n_out:
        raise ValueError(f"{owner}.function must return {n_out} values as its first output")
    if n_params > 0 and not callable(parameters):
        raise ValueError(f"{owner}.parameters is invalid: a callable is required when n_params > 0")


@dataclass(frozen=True)
class _StageExpressions:
    """One stage's part of the NLP (:meth:`MPCCFormulation._stage`)."""

    g: Any
    lbg: np.ndarray
    ubg: np.ndarray
    sigma_rows: np.ndarray
    residuals: dict[str, list[tuple[Any, Any]]]
    terms: dict[str, Any]


class MPCCFormulation:
    """Symbolic NLP of the MPCC over a reference path; build once, solve many times.

    Args:
        model: prediction model (:class:`PredictionModel`), e.g. ``SingleTrack(params, tyre="smooth")``, or an
            oracle wrapping the plant's physics with the same ``rhs`` signature.
        path: the reference path.
        params: horizon, weights and options.
        learned: the learned door (:class:`lmpcc.control.learned.LearnedHook`); None: the nominal model.
        mismatch, uncertainty: the older pair of hooks (combined into one ``learned`` hook).

    Attributes (after construction): ``nlp`` (dict x, p, f, g for ``casadi.nlpsol``), ``lbg``, ``ubg``,
    ``n_w``, ``n_p``, ``nx`` (10, or 13 with the Sigma states), ``state_names``, the index helpers, and
    the functions ``stage_map`` (the 10-state RK4 step), ``stage_dynamics`` (the full stage, Sigma
    included), ``mismatch_function``, ``variance_jac``, ``cost_terms``, ``stage_cost_terms``.
    """

    def __init__(
        self,
        model: Any,
        path: ReferencePath,
        params: MPCCParams | None = None,
        mismatch: MismatchHook | LearnedHook | None = None,
        uncertainty: VarianceHook | None = None,
        *,
        learned: LearnedHook | None = None,
    ) -> None:
        params = MPCCParams() if params is None else params
        if not isinstance(params, MPCCParams):
            raise ValueError(f"MPCCFormulation: params = {params!r} is invalid: expected MPCCParams")
        if not isinstance(path, ReferencePath):
            raise ValueError(f"MPCCFormulation: path = {path!r} is invalid: expected ReferencePath")
        if not callable(getattr(model, "rhs", None)) or not isinstance(
            getattr(model, "params", None), VehicleParams
        ):
            raise ValueError(
                f"MPCCFormulation: model = {model!r} is invalid: expected a prediction model with rhs(x, u, d, ax) "
                "and VehicleParams in .params"
            )
        if mismatch is not None and not isinstance(mismatch, (MismatchHook, LearnedHook)):
            raise ValueError(
                f"MPCCFormulation: mismatch = {mismatch!r} is invalid: expected MismatchHook, LearnedHook or None"
            )
        if uncertainty is not None and not isinstance(uncertainty, VarianceHook):
            raise ValueError(
                f"MPCCFormulation: uncertainty = {uncertainty!r} is invalid: expected VarianceHook or None"
            )
        if learned is not None and not isinstance(learned, LearnedHook):
            raise ValueError(f"MPCCFormulation: learned = {learned!r} is invalid: expected LearnedHook or None")
        if learned is not None and (mismatch is not None or uncertainty is not None):
            raise ValueError("MPCCFormulation: give either learned= or the mismatch/uncertainty pair, not both")
        self.hook: LearnedHook | None = learned if learned is not None else combine_hooks(mismatch, uncertainty)
        self.model = model
        self.path = path
        self.params = params
        self.vehicle: VehicleParams = model.params
        self.N = params.horizon
        self.ts = params.ts
        self.n_obs = params.max_obstacles
        self.n_edge = params.max_edges
        self.n_fc = 2 if params.friction_circle else 0
        shared = params.edge_slack == "shared" or (params.edge_slack == "auto" and params.solver.stage_sqp)
        self.n_es = min(self.n_edge, 1) if shared else self.n_edge
        """Slacks of a stage's edge rows (``MPCCParams.edge_slack``)."""
        self.ns = self.n_obs + self.n_es + self.n_fc
        self.n_lp = self.hook.n_params if self.hook is not None else 0
        self.has_sigma = bool(self.hook is not None and self.hook.n_var > 0 and params.n_prob > 0)
        self.nx = NX + (N_SIGMA if self.has_sigma else 0)
        self.state_names = STATE_NAMES + (SIGMA_NAMES if self.has_sigma else ())
        self.x_scale = np.concatenate([_X_SCALE, np.full(self.nx - NX, _SIGMA_SCALE)])
        affine = self.has_sigma and params.sigma_dynamics == "affine"
        self.n_sl = (N_SIGMA + N_SIGMA * (NX + NU + N_SIGMA) + NX + NU + N_SIGMA) if affine else 0
        """Per-stage parameters of the affine Sigma step: [f, vec F_x, vec F_u, vec F_S, x_bar, u_bar, S_bar]."""
        self.n_prob_sl = params.n_prob if affine else 0
        self.u_scale = _U_SCALE.copy()
        self._build()

    @property
    def n_md(self) -> int:
        """Per-stage learned parameters (alias of ``n_lp``)."""
        return self.n_lp

    @property
    def uses_learned_mean(self) -> bool:
        return self.hook is not None

    # ------------------------------------------------------------------------------------------------
    # layout
    @property
    def stage_size(self) -> int:
        """Decision variables per stage k < N: x_k, u_k, s_k."""
        return self.nx + NU + self.ns

    @property
    def n_w(self) -> int:
        return self.N * self.stage_size + self.nx

    def x_index(self, k: int) -> slice:
        """Slice of x_k in w."""
        o = k * self.stage_size
        return slice(o, o + self.nx)

    def u_index(self, k: int) -> slice:
        o = k * self.stage_size + self.nx
        return slice(o, o + NU)

    def s_index(self, k: int) -> slice:
        o = k * self.stage_size + self.nx + NU
        return slice(o, o + self.ns)

    def _param_layout(self) -> dict[str, slice]:
        sizes = [
            ("x0", self.nx),
            ("v_ref", 1),
            ("weights", len(WEIGHT_NAMES)),
            ("obstacles", self.n_obs * len(costs.OBSTACLE_FIELDS)),
            ("edges", (self.N + 1) * self.n_edge * len(costs.EDGE_FIELDS)),
            ("path", (self.N + 1) * len(LOCAL_FIELDS) if self.params.path_model == "local" else 0),
            ("learned", self.N * self.n_lp),
            ("sigma", self.n_prob_sl * self.n_sl),
        ]
        out, o = {}, 0
        for name, n in sizes:
            out[name] = slice(o, o + n)
            o += n
        self.n_p = o
        return out

    # ------------------------------------------------------------------------------------------------
    # model pieces
    def _learned(self, x6: Any, u3: Any, pk: Any) -> tuple[Any, Any]:
        """(mean d (3x1) or None, var (2x1) or None) of the learned door at a stage."""
        if self.hook is None:
            return None, None
        return self.hook.evaluate(x6, u3, pk if self.n_lp else None)

    def _mismatch(self, x6: Any, u3: Any, pk: Any) -> Any:
        return self._learned(x6, u3, pk)[0]

    def _ax(self, x6: Any, u3: Any, d: Any = None) -> Any:
        """a_x for the load transfer: the *nominal* model's longitudinal specific force with static loads
        inside. The learned mean is left out on purpose: the mismatch targets compute their normal loads
        with the same function (:func:`lmpcc.data.targets.model_normal_loads`), so a learned dF_y is added to
        a force evaluated at the loads it was learned at."""
        if self.params.load_transfer == "static":
            return None
        fn = getattr(self.model, "longitudinal_acceleration", None)
        if not callable(fn):
            return None
        return fn(x6, u3, None, None)

    def _stage_correction(self, d: Any) -> Any:
        """The model's per-step additive correction (dr of the ``"stage"`` placement), 10x1."""
        fn = getattr(self.model, "stage_correction", None)
        if d is None or not callable(fn):
            return ca.DM.zeros(NX, 1)
        return ca.vertcat(fn(d), ca.DM.zeros(NX - 6, 1))

    def augmented_rhs(self, x: Any, u: Any, d: Any, ax: Any = None) -> Any:
        """Derivative of the 10-state augmented model for physical x (10), u (4), mismatch d (3 or None)
        and a_x [m/s^2] for the load transfer (None: static loads)."""
        x6 = x[0:6]
        u3 = ca.vertcat(x[IDELTA], x[IFXF], x[IFXR])
        body = self.model.rhs(x6, u3, d, ax)
        return ca.vertcat(body, u[IVTHETA], u[IDDELTA], u[IDFXF], u[IDFXR])

    def _body_step(self, x: Any, u: Any, d: Any, ax: Any) -> Any:
        """x_{k+1} (10) of the body/path/actuator states: RK4 with d and a_x held, plus the stage correction."""
        x_next = rk4_step(lambda xx, uu: self.augmented_rhs(xx, uu, d, ax), x, u, self.ts, 1)
        return x_next + self._stage_correction(d)

    def _disc_points(self, x: Any) -> list[tuple[Any, Any]]:
        """Centres (X + s_i cos psi, Y + s_i sin psi) of the body discs kept out of the obstacles."""
        offsets, _ = costs.body_discs(self.vehicle.length, self.vehicle.width, self.params.obstacle_discs)
        c, s = ca.cos(x[IPSI]), ca.sin(x[IPSI])
        return [(x[IX] + o * c, x[IY] + o * s) if o else (x[IX], x[IY]) for o in offsets]

    # ------------------------------------------------------------------------------------------------
    # per-stage pieces
    def _build_maps(self) -> None:
        """The stage dynamics as CasADi functions (physical units), also used for rollouts and shifts."""
        xs_ = ca.SX.sym("x", NX)
        us_ = ca.SX.sym("u", NU)
        pl_ = ca.SX.sym("p_learned", self.n_lp)
        u3_ = ca.vertcat(xs_[IDELTA], xs_[IFXF], xs_[IFXR])
        d_, var_ = self._learned(xs_[0:6], u3_, pl_)
        # d and a_x are evaluated at the stage start and held over the RK4 step (one extra tyre evaluation
        # per stage instead of one per RK4 sub-stage)
        ax_ = self._ax(xs_[0:6], u3_, d_)
        x_next = self._body_step(xs_, us_, d_, ax_)
        self.stage_map = ca.Function(
            "mpcc_stage", [xs_, us_, pl_], [x_next], ["x", "u", "p_mismatch"], ["x_next"]
        )
        self.mismatch_function = ca.Function(
            "mpcc_mismatch", [xs_, pl_], [d_ if d_ is not None else ca.DM.zeros(3)], ["x", "p_mismatch"], ["d"]
        )
        xf_ = ca.SX.sym("xf", self.nx)
        if not self.has_sigma:
            self.stage_dynamics = ca.Function("mpcc_stage_dynamics", [xf_, us_, pl_], [self.stage_map(xf_, us_, pl_)])
            self.stage_dynamics_hold = self.stage_dynamics
            return
        # Sigma over s = [v_y, r] with d = [dF_yF, dF_yR]: A, B from the body stage map (learned mean in it)
        dd_ = ca.SX.sym("dd", 2)
        d_full = d_ + ca.vertcat(dd_, 0.0)
        sidx = [IVY, IR]
        mode = self.params.sigma_jacobian
        if mode == "rk4":
            xn_d = self._body_step(xs_, us_, d_full, ax_)
            A_ = ca.substitute(ca.jacobian(xn_d[sidx], xs_[sidx]), dd_, ca.DM.zeros(2))
            B_ = ca.substitute(ca.jacobian(xn_d[sidx], dd_), dd_, ca.DM.zeros(2))
        else:
            # continuous Jacobians at the stage start: J = df_s/ds, Bc = df_s/dd (+ the stage correction)
            f_ = self.augmented_rhs(xs_, us_, d_full, ax_)[sidx]
            J = ca.substitute(ca.jacobian(f_, xs_[sidx]), dd_, ca.DM.zeros(2))
            Bc = ca.substitute(ca.jacobian(f_, dd_), dd_, ca.DM.zeros(2))
            h = self.ts
            if mode == "euler":  # A = I + T_s J, B = T_s Bc
                A_, B_ = ca.DM.eye(2) + h * J, h * Bc
            else:  # "linear_rk4": RK4 of the linearised system, A = sum_{i<=4} (hJ)^i/i!, B = h sum_{i<4} (hJ)^i/(i+1)! Bc
                hJ = h * J
                hJ2 = ca.mtimes(hJ, hJ)
                hJ3 = ca.mtimes(hJ2, hJ)
                I2 = ca.DM.eye(2)
                A_ = I2 + hJ + hJ2 / 2.0 + hJ3 / 6.0 + ca.mtimes(hJ3, hJ) / 24.0
                B_ = h * ca.mtimes(I2 + hJ / 2.0 + hJ2 / 6.0 + hJ3 / 24.0, Bc)
            dd3 = ca.vertcat(dd_, 0.0)
            corr = ca.jacobian(self._stage_correction(d_ + dd3)[sidx], dd_) if d_ is not None else 0
            B_ = B_ + ca.substitute(corr, dd_, ca.DM.zeros(2)) if d_ is not None else B_
        self.variance_jac = ca.Function(
            "mpcc_sigma_terms", [xs_, us_, pl_], [A_, B_, var_], ["x", "u", "p_learned"], ["A", "B", "var"]
        )
        sig_ = ca.SX.sym("sigma", N_SIGMA)
        sig_next = ca.vertcat(*propagate(A_, B_, sig_, var_))
        self.sigma_map = ca.Function("mpcc_sigma", [xs_, us_, pl_, sig_], [sig_next])
        self._sigma_calls = None  # the mapped Sigma functions, built at the first refresh
        self.sigma_taylor = ca.Function(
            "mpcc_sigma_taylor",
            [xs_, us_, pl_, sig_],
            [sig_next, ca.jacobian(sig_next, xs_), ca.jacobian(sig_next, us_), ca.jacobian(sig_next, sig_)],
        )
        if self.n_sl:
            ps_ = ca.SX.sym("p_sigma", self.n_sl)
            o, n3 = 0, N_SIGMA
            fbar = ps_[o : o + n3]
            o += n3
            Fx = ca.reshape(ps_[o : o + n3 * NX], n3, NX)
            o += n3 * NX
            Fu = ca.reshape(ps_[o : o + n3 * NU], n3, NU)
            o += n3 * NU
            FS = ca.reshape(ps_[o : o + n3 * n3], n3, n3)
            o += n3 * n3
            xbar, ubar, sbar = ps_[o : o + NX], ps_[o + NX : o + NX + NU], ps_[o + NX + NU : o + NX + NU + n3]
            sig_aff = fbar + ca.mtimes(Fx, xf_[:NX] - xbar) + ca.mtimes(Fu, us_ - ubar) + ca.mtimes(FS, xf_[NX:] - sbar)
            self.stage_dynamics_affine = ca.Function(
                "mpcc_stage_dynamics_affine", [xf_, us_, pl_, ps_], [ca.vertcat(self.stage_map(xf_[:NX], us_, pl_), sig_aff)]
            )
        self.stage_dynamics = ca.Function(
            "mpcc_stage_dynamics",
            [xf_, us_, pl_],
            [ca.vertcat(self.stage_map(xf_[:NX], us_, pl_), self.sigma_map(xf_[:NX], us_, pl_, xf_[NX:]))],
        )
        # past N_prob the covariance is held (and not penalised)
        self.stage_dynamics_hold = ca.Function(
            "mpcc_stage_dynamics_hold", [xf_, us_, pl_], [ca.vertcat(self.stage_map(xf_[:NX], us_, pl_), xf_[NX:])]
        )

    def _scene(self, P: Any, k: int) -> dict[str, Any]:
        """Views of the parameter vector that stage k uses."""
        lay, nef, nl = self.layout, len(costs.EDGE_FIELDS), len(LOCAL_FIELDS)
        wv = P[lay["weights"]]
        edg = P[lay["edges"]]
        return {
            "W": {n: wv[i] for i, n in enumerate(WEIGHT_NAMES)},
            "v_ref": P[lay["v_ref"]][0],
            "obstacles": [
                P[lay["obstacles"]][j * len(costs.OBSTACLE_FIELDS) : (j + 1) * len(costs.OBSTACLE_FIELDS)]
                for j in range(self.n_obs)
            ],
            "edges": [edg[(k * self.n_edge + e) * nef : (k * self.n_edge + e + 1) * nef] for e in range(self.n_edge)],
            "path": P[lay["path"]][k * nl : (k + 1) * nl] if self.params.path_model == "local" else None,
            "learned": P[lay["learned"]][min(k, self.N - 1) * self.n_lp : (min(k, self.N - 1) + 1) * self.n_lp],
        }

    def _obstacle_rows(self, x: Any, pj: Any) -> tuple[list[Any], list[tuple[Any, Any]]]:
        """Obstacle j at state x: the soft-constraint rows a (h_i - 1) + (1 - a) _OFF (>= -s_j) of the
        body discs, and the cost a mean_i e_Obs(h_i)^2 (before q_obs) as (weight, residual) pairs."""
        n_ord = self.params.obstacle_order
        hs = [costs.obstacle_h(px, py, pj, n_ord) for px, py in self._disc_points(x)]
        rows = [pj[6] * (h - 1.0) + (1.0 - pj[6]) * _OFF for h in hs]
        res = [(pj[6] / len(hs), costs.obstacle_error(h, self.params.obstacle_decay, n_ord)) for h in hs]
        return rows, res

    def _edge_rows(self, x: Any, pe: Any) -> tuple[list[Any], list[tuple[Any, Any]]]:
        """Edge slot at state x: rows a_f d_f + (1 - a_f) _OFF and the same for the rear corner (>= -s_e),
        and the cost 0.5 (a_f e_Edg(d_f)^2 + a_r e_Edg(d_r)^2) (before q_edge) as (weight, residual)
        pairs; the body is inflated by ``edge_margin``."""
        prm, veh = self.params, self.vehicle
        d_f, d_r = costs.edge_clearances(
            x[IX], x[IY], x[IPSI], pe, 0.5 * veh.width + prm.edge_margin, 0.5 * veh.length + prm.edge_margin
        )
        a_f, a_r = pe[4], pe[5]
        rows = [a_f * d_f + (1.0 - a_f) * _OFF, a_r * d_r + (1.0 - a_r) * _OFF]
        res = [(0.5 * a_f, costs.edge_error(d_f, prm.edge_decay)), (0.5 * a_r, costs.edge_error(d_r, prm.edge_decay))]
        return rows, res

    def stage_constraints(self, k: int, x: Any, s: Any, scene: dict[str, Any]) -> list[tuple[Any, np.ndarray, np.ndarray]]:
        """Stage k's path constraints ``lb <= h(x_k, s_k, p_k) <= ub`` as (expression, lb, ub) blocks:
        friction limits (kN), obstacle rows, edge rows, friction circle (kN^2)."""
        veh, prm = self.vehicle, self.params
        mu, ff = veh.tyre.mu, prm.friction_fraction
        u3 = ca.vertcat(x[IDELTA], x[IFXF], x[IFXR])
        ax = self._ax(x[0:6], u3)
        fzf, fzr = self._normal_loads(ax)
        out = [
            (
                ca.vertcat(x[IFXF] + ff * mu * fzf, x[IFXR] + ff * mu * fzr, ff * mu * fzr - x[IFXR]) / 1e3,
                # x_0 is fixed by the measurement: its friction rows stay in g (uniform stage structure) but
                # are not enforced, or a measured state just past the limit would make the NLP infeasible.
                np.zeros(3) if k > 0 else np.full(3, -np.inf),
                np.full(3, np.inf),
            )
        ]
        for j, pj in enumerate(scene["obstacles"]):
            rows, _ = self._obstacle_rows(x, pj)
            out.append((ca.vertcat(*rows) + s[j], np.zeros(len(rows)), np.full(len(rows), np.inf)))
        for e, pe in enumerate(scene["edges"]):
            rows, _ = self._edge_rows(x, pe)
            out.append((ca.vertcat(*rows) + s[self.n_obs + min(e, self.n_es - 1)], np.zeros(2), np.full(2, np.inf)))
        if self.n_fc:
            d, _ = self._learned(x[0:6], u3, scene["learned"])
            fyf, fyr = self._lateral_forces(x[0:6], u3, ax)
            if d is not None:
                fyf, fyr = fyf + d[0], fyr + d[1]
            sfc = s[self.n_obs + self.n_es :, 0]
            out.append(
                (
                    ca.vertcat(
                        ((mu * fzf) ** 2 - x[IFXF] ** 2 - fyf**2) / 1e6 + sfc[0],
                        ((mu * fzr) ** 2 - x[IFXR] ** 2 - fyr**2) / 1e6 + sfc[1],
                    ),
                    np.zeros(2),
                    np.full(2, np.inf),
                )
            )
        return out

    def stage_residuals(self, k: int, x: Any, u: Any, s: Any, scene: dict[str, Any]) -> dict[str, list[tuple[Any, Any]]]:
        """The least-squares part of stage k's cost: per cost term, (weight, residual) pairs whose sum of
        weight * residual^2 is the term (weights >= 0). The same residuals give the Gauss-Newton Hessian
        (:attr:`gauss_newton_residuals`, ``SolverParams.sqp_hessian = "gauss-newton"``)."""
        W, prm = scene["W"], self.params
        r: dict[str, list[tuple[Any, Any]]] = {name: [] for name in COST_TERMS}
        if u is not None:
            r["steer_rate"] = [(W["q_steer_rate"], u[IDDELTA])]
            r["fx_rate"] = [(W["q_fx_rate"], u[IDFXF]), (W["q_fx_rate"], u[IDFXR])]
            r["v_theta"] = [(W["q_v_theta"], u[IVTHETA] - x[IVX])]
            r["fx"] = [(W["q_fx"], x[IFXF]), (W["q_fx"], x[IFXR])]
            if self.ns:
                so, se = s[: self.n_obs, 0], s[self.n_obs : self.n_obs + self.n_es, 0]
                fe = prm.edge_slack_factor
                r["slack"] = [(W["slack_quadratic"], so[i]) for i in range(self.n_obs)]
                r["slack"] += [(fe * W["slack_quadratic"], se[i]) for i in range(self.n_es)]
                if self.n_fc:
                    sfc = s[self.n_obs + self.n_es :, 0]
                    r["slack"] += [(W["friction_slack"], sfc[i]) for i in range(self.n_fc)]
        if k >= 1:
            if prm.path_model == "local":
                e_con, e_lag = local_errors(x[IX], x[IY], x[ITHETA], scene["path"])
            else:
                e_con, e_lag = self.path.casadi_errors(x[IX], x[IY], x[ITHETA])
            r["contouring"] = [(W["q_con"], e_con)]
            r["lag"] = [(W["q_lag"], e_lag)]
            r["velocity"] = [(W["q_vel"], x[IVX] - scene["v_ref"])]
            r["obstacle"] = [(W["q_obs"] * a, e) for pj in scene["obstacles"] for a, e in self._obstacle_rows(x, pj)[1]]
            r["edge"] = [(W["q_edge"] * a, e) for pe in scene["edges"] for a, e in self._edge_rows(x, pe)[1]]
        return r

    def stage_cost(self, k: int, x: Any, u: Any, s: Any, scene: dict[str, Any],
                   residuals: dict[str, list[tuple[Any, Any]]] | None = None) -> dict[str, Any]:
        """Stage k's cost terms (module docstring): input and slack terms when ``u`` is given (k < N), state
        terms when k >= 1, the variance term when 1 <= k <= N_prob; the least-squares parts from
        :meth:`stage_residuals` (``residuals``, when the caller has them already), plus the linear slack and
        variance terms."""
        W, prm = scene["W"], self.params
        if residuals is None:
            residuals = self.stage_residuals(k, x, u, s, scene)
        t: dict[str, Any] = {name: sum((w * e**2 for w, e in pairs), 0) for name, pairs in residuals.items()}
        if u is not None and self.ns:
            so, se = s[: self.n_obs, 0], s[self.n_obs : self.n_obs + self.n_es, 0]
            t["slack"] += W["slack_linear"] * (ca.sum1(so) + prm.edge_slack_factor * ca.sum1(se))
        if k >= 1 and self.has_sigma and k <= prm.n_prob:
            # paper eq. (2) penalises the variances sigma^2_vy = Sigma[0,0] and sigma^2_r = Sigma[1,1]
            t["variance"] = W["q_sigma_vy"] * x[NX] + W["q_sigma_r"] * x[NX + 2]
        return t

    # ------------------------------------------------------------------------------------------------
    def _stage(self, k: int, P: Any, x: Any, u: Any, s: Any, x_next: Any) -> _StageExpressions:
        """Stage k of the NLP on the given scaled symbols (``u``, ``s``, ``x_next`` None at k = N) and
        parameter vector ``P``: its constraint rows in the order of the module docstring (gap, the initial
        condition at k = 0, the path constraints), their bounds, its cost terms and residuals."""
        prm, lay = self.params, self.layout
        scene = self._scene(P, k)
        xk = self.x_scale * x
        g: list[Any] = []
        lo: list[np.ndarray] = []
        hi: list[np.ndarray] = []
        sig: list[np.ndarray] = []
        if u is None:
            rk = self.stage_residuals(k, xk, None, None, scene)
            tk = self.stage_cost(k, xk, None, None, scene, rk)
            return _StageExpressions(ca.SX(0, 1), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool), rk, tk)
        uk = self.u_scale * u
        if k < self.n_prob_sl:
            ps = P[lay["sigma"]][k * self.n_sl : (k + 1) * self.n_sl]
            xn = self.stage_dynamics_affine(xk, uk, scene["learned"], ps)
        else:
            dyn = self.stage_dynamics if k < prm.n_prob else self.stage_dynamics_hold
            xn = dyn(xk, uk, scene["learned"])
        g.append((self.x_scale * x_next - xn) / self.x_scale)
        lo.append(np.zeros(self.nx))
        hi.append(np.zeros(self.nx))
        sig.append(np.arange(self.nx) >= NX)
        if k == 0:
            # initial condition: an equality on a parameter (as FATROP wants), a stage-0 constraint
            g.append((xk - P[lay["x0"]]) / self.x_scale)
            lo.append(np.zeros(self.nx))
            hi.append(np.zeros(self.nx))
            sig.append(np.zeros(self.nx, dtype=bool))
        for expr, lo_, hi_ in self.stage_constraints(k, xk, s, scene):
            g.append(expr)
            lo.append(lo_)
            hi.append(hi_)
            sig.append(np.zeros(len(lo_), dtype=bool))
        rk = self.stage_residuals(k, xk, uk, s, scene)
        tk = self.stage_cost(k, xk, uk, s, scene, rk)
        return _StageExpressions(ca.vertcat(*g), np.concatenate(lo), np.concatenate(hi), np.concatenate(sig), rk, tk)

    def _build(self) -> None:
        """Stack N stages and the terminal stage into the NLP (module docstring)."""
        N, prm, veh = self.N, self.params, self.vehicle
        lay = self._param_layout()
        self.layout = lay
        self._build_maps()
        P = ca.SX.sym("p", self.n_p)
        lim = veh.limits

        w_parts, lbw, ubw = [], [], []
        g_parts, lbg, ubg = [], [], []
        Xs, Us, Ss = [], [], []
        for k in range(N + 1):
            xk_s = ca.SX.sym(f"x{k}", self.nx)
            Xs.append(xk_s)
            w_parts.append(xk_s)
            lo = np.full(self.nx, -np.inf)
            hi = np.full(self.nx, np.inf)
            lo[IDELTA], hi[IDELTA] = -lim.steer_max, lim.steer_max
            lo[IFXF], hi[IFXF] = -np.inf, 0.0
            hi[IFXR] = lim.fx_rear_drive_max
            lo[ITHETA] = 0.0  # the upper bound, the path length, is set per call in bounds()
            if k > 0:
                lo[IVX] = prm.vx_min
            if self.has_sigma:
                # variances are >= 0: without the bound a QP step can drive the linearised Sigma below 0,
                # which the linear variance cost rewards
                lo[NX], lo[NX + 2] = 0.0, 0.0
            lbw.append(lo / self.x_scale)
            ubw.append(hi / self.x_scale)
            if k < N:
                uk_s = ca.SX.sym(f"u{k}", NU)
                sk = ca.SX.sym(f"s{k}", self.ns)
                Us.append(uk_s)
                Ss.append(sk)
                w_parts += [uk_s, sk]
                ulo = np.array([-lim.steer_rate_max, -lim.fx_rate_max, -lim.fx_rate_max, 0.0])
                uhi = np.array([lim.steer_rate_max, lim.fx_rate_max, lim.fx_rate_max, np.inf])
                lbw += [ulo / self.u_scale, np.zeros(self.ns)]
                ubw += [uhi / self.u_scale, np.full(self.ns, np.inf)]
        terms: dict[str, Any] = {t: 0 for t in COST_TERMS}
        stage_terms = []
        residuals: list[Any] = []
        sigma_rows: list[np.ndarray] = []
        for k in range(N + 1):
            st = self._stage(k, P, Xs[k], Us[k] if k < N else None, Ss[k] if k < N else None, Xs[k + 1] if k < N else None)
            g_parts.append(st.g)
            lbg.append(st.lbg)
            ubg.append(st.ubg)
            sigma_rows.append(st.sigma_rows)
            residuals += [ca.sqrt(wt) * e for pairs in st.residuals.values() for wt, e in pairs]
            stage_terms.append(st.terms)
            for name in COST_TERMS:
                terms[name] = terms[name] + st.terms[name]
        self._P = P  # the parameter symbols, for stage_problems

        w = ca.vertcat(*w_parts)
        g = ca.vertcat(*g_parts)
        f = sum(terms[t] for t in COST_TERMS)
        self.nlp = {"x": w, "p": P, "f": f, "g": g}
        self.gauss_newton_residuals = ca.vertcat(*residuals)
        """r(w, p) with f = |r|^2 + (linear slack and variance terms): the Gauss-Newton Hessian is 2 J_r^T J_r."""
        self.lbw = np.concatenate(lbw)
        self.ubw = np.concatenate(ubw)
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        self.n_g = int(g.shape[0])
        self.sigma_rows = np.concatenate(sigma_rows)
        """Mask of the rows of g that are Sigma gap constraints (their curvature can be left out of the
        Hessian: ``SolverParams.sigma_curvature``)."""
        self.ng_path = (self.n_g - self.nx * (N + 1)) // N
        """Constraints per stage besides the dynamics gap (and the stage-0 initial condition)."""
        self.structure = {
            "N": N,
            "nx": [self.nx] * (N + 1),
            "nu": [NU + self.ns] * N + [0],
            "ng": [self.nx + self.ng_path] + [self.ng_path] * (N - 1) + [0],
        }
        """OCP block structure for HPIPM: slacks count as controls."""

        def col(v: Any) -> Any:
            return v if isinstance(v, ca.SX) else ca.SX(v)

        term_vec = ca.vertcat(*[col(terms[t]) for t in COST_TERMS])
        self.cost_terms = ca.Function("mpcc_cost_terms", [w, P], [term_vec], ["w", "p"], ["terms"])
        stage_mat = ca.horzcat(*[ca.vertcat(*[col(tk[t]) for t in COST_TERMS]) for tk in stage_terms])
        self.stage_cost_terms = ca.Function("mpcc_stage_cost_terms", [w, P], [stage_mat], ["w", "p"], ["terms"])
        """(len(COST_TERMS), N+1) cost of each term at each stage."""
        self.constraint_function = ca.Function("mpcc_g", [w, P], [g], ["w", "p"], ["g"])
        # v_theta bounds depend on v_ref: index of every v_theta in w
        self.v_theta_index = np.array([self.u_index(k).start + IVTHETA for k in range(N)])

    def stage_problems(self) -> list[StageProblem]:
        """Every stage of the NLP (:meth:`_stage`) written on its own symbols: its variables z_k, the next
        state, and the parameters it reads, with their positions in w, P and g
        (:class:`lmpcc.control.stage_functions.StageProblem`); the stage-wise derivative evaluation of the
        fast path's SQP builds on them. Their f sum to the NLP's f and their g stack to its g."""
        P, N, nx = self._P, self.N, self.nx
        out, row = [], 0
        for k in range(N + 1):
            last = k == N
            nz = nx if last else self.stage_size
            z = ca.SX.sym(f"z{k}", nz)
            xn = ca.SX.sym(f"xn{k}", 0 if last else nx)
            st = self._stage(k, P, z[:nx], None if last else z[nx : nx + NU], None if last else z[nx + NU :],
                             None if last else xn)
            cost = sum((st.terms[t] for t in COST_TERMS), ca.SX(0))
            # by name: a parameter read only inside a comparison has no derivative, but is read
            names = [v.name() for v in ca.symvar(ca.vertcat(cost, st.g)) if v.name().startswith("p_")]
            p_index = np.array(sorted(int(n[2:]) for n in names), dtype=np.int64)
            pk = ca.SX.sym(f"p{k}", p_index.size)
            cost, g = ca.substitute([cost, st.g], [P[p_index.tolist()]], [pk])
            o = self.x_index(k).start
            ng = int(g.shape[0])
            out.append(StageProblem(
                k=k, z=z, x_next=xn, p=pk, f=cost, g=g,
                w_index=np.arange(o, o + nz), next_index=np.arange(0) if last else np.arange(o + nz, o + nz + nx),
                p_index=p_index, g_index=np.arange(row, row + ng),
            ))
            row += ng
        if row != self.n_g:
            raise RuntimeError(f"MPCCFormulation.stage_problems: the stages have {row} rows, the NLP {self.n_g}")
        return out

    def set_path(self, path: ReferencePath) -> None:
        """Use another reference path without rebuilding: possible with the local path model, where the
        path enters the NLP only through parameters. Raises ``ValueError`` with the global model."""
        if not isinstance(path, ReferencePath):
            raise ValueError(f"MPCCFormulation.set_path: path = {path!r} is invalid: expected ReferencePath")
        if self.params.path_model != "local":
            raise ValueError(
                "MPCCFormulation.set_path needs MPCCParams.path_model = 'local' (the global model is built in)"
            )
        self.path = path

    def _normal_loads(self, ax: Any) -> tuple[Any, Any]:
        fn = getattr(self.model, "normal_loads", None)
        if callable(fn):
            return fn(ax)
        return self.vehicle.static_load_front, self.vehicle.static_load_rear

    def _lateral_forces(self, x6: Any, u3: Any, ax: Any) -> tuple[Any, Any]:
        fn = getattr(self.model, "lateral_forces", None)
        if not callable(fn):
            raise ValueError(
                "MPCCParams.friction_circle = True is invalid for this model: it has no lateral_forces(x, u, ax)"
            )
        return fn(x6, u3, ax)

    # ------------------------------------------------------------------------------------------------
    # numeric helpers
    def _stage_indices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index arrays of x_k (N+1, nx), u_k (N, NU) and s_k (N, ns) in w (built once: pack / unpack run
        every control step)."""
        idx = getattr(self, "_indices", None)
        if idx is None:
            k = np.arange(self.N + 1)[:, None] * self.stage_size
            idx = (k + np.arange(self.nx), k[:-1] + self.nx + np.arange(NU), k[:-1] + self.nx + NU + np.arange(self.ns))
            self._indices = idx
        return idx

    def pack(self, X: np.ndarray, U: np.ndarray, S: np.ndarray | None = None) -> np.ndarray:
        """Decision vector (scaled) from physical states (N+1, nx) -- or (N+1, 10), the Sigma states then
        0 --, inputs (N, 4) and slacks (N, ns)."""
        X = np.asarray(X, dtype=float)
        if X.shape[1] < self.nx:
            X = np.hstack([X, np.zeros((X.shape[0], self.nx - X.shape[1]))])
        xi, ui, si = self._stage_indices()
        w = np.zeros(self.n_w)
        w[xi] = X[: self.N + 1, : self.nx] / self.x_scale
        w[ui] = np.asarray(U, dtype=float)[: self.N] / self.u_scale
        if self.ns and S is not None:
            w[si] = np.asarray(S, dtype=float)[: self.N]
        return w

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Physical states (N+1, nx), inputs (N, 4) and slacks (N, ns) from a scaled decision vector."""
        w = np.asarray(w, dtype=float).reshape(-1)
        xi, ui, si = self._stage_indices()
        S = w[si] if self.ns else np.zeros((self.N, 0))
        return w[xi] * self.x_scale, w[ui] * self.u_scale, S

    def parameters(
        self,
        x0: np.ndarray,
        v_ref: float,
        weights: dict[str, float],
        obstacles: np.ndarray,
        edges: np.ndarray,
        learned: np.ndarray | None = None,
        theta_bar: np.ndarray | None = None,
        sigma: np.ndarray | None = None,
    ) -> np.ndarray:
        """NLP parameter vector.

        Args:
            x0: measured augmented state (10,) (Sigma_0 = 0 is appended) or (nx,).
            v_ref: reference speed [m/s].
            weights: every name of :data:`WEIGHT_NAMES` (effective, after prioritisation).
            obstacles: (max_obstacles, 7) from :func:`costs.obstacle_slots`.
            edges: (N+1, max_edges, 9) from :func:`costs.edge_slots`.
            learned: (N, n_lp) per-stage parameters of the learned hook (when it has any).
            theta_bar: (N+1,) expansion points of the local path model [m] (required with it).
            sigma: (N_prob, n_sl) parameters of the affine Sigma step (:meth:`sigma_parameters`; required with
                ``sigma_dynamics = "affine"`` and a variance).
        """
        p = np.zeros(self.n_p)
        L = self.layout
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape == (NX,) and self.nx > NX:
            x0 = np.concatenate([x0, np.zeros(self.nx - NX)])
        if x0.shape != (self.nx,) or not np.all(np.isfinite(x0)):
            raise ValueError(
                f"MPCCFormulation.parameters: x0 = {x0!r} is invalid: expected {self.nx} finite values {self.state_names}"
            )
        p[L["x0"]] = x0
        p[L["v_ref"]] = v_ref
        missing = [n for n in WEIGHT_NAMES if n not in weights]
        if missing:
            raise ValueError(f"MPCCFormulation.parameters: weights are missing {missing}")
        p[L["weights"]] = [weights[n] for n in WEIGHT_NAMES]
        obstacles = np.asarray(obstacles, dtype=float)
        if obstacles.shape != (self.n_obs, len(costs.OBSTACLE_FIELDS)):
            raise ValueError(
                f"MPCCFormulation.parameters: obstacles have shape {obstacles.shape}, expected ({self.n_obs}, 7)"
            )
        p[L["obstacles"]] = obstacles.reshape(-1)  # slot-major
        edges = np.asarray(edges, dtype=float)
        if edges.shape != (self.N + 1, self.n_edge, len(costs.EDGE_FIELDS)):
            raise ValueError(
                f"MPCCFormulation.parameters: edges have shape {edges.shape}, expected ({self.N + 1}, {self.n_edge}, {len(costs.EDGE_FIELDS)})"
            )
        p[L["edges"]] = edges.reshape(-1)
        if self.params.path_model == "local":
            tb = None if theta_bar is None else np.asarray(theta_bar, dtype=float).reshape(-1)
            if tb is None or tb.shape != (self.N + 1,) or not np.all(np.isfinite(tb)):
                raise ValueError(
                    f"MPCCFormulation.parameters: theta_bar = {theta_bar!r} is invalid: expected {self.N + 1} finite values"
                )
            p[L["path"]] = self.path.local_parameters(tb).reshape(-1)
        if self.n_lp:
            arr = np.asarray(learned, dtype=float)
            if arr.shape != (self.N, self.n_lp):
                raise ValueError(
                    f"MPCCFormulation.parameters: learned has shape {arr.shape}, expected ({self.N}, {self.n_lp})"
                )
            p[L["learned"]] = arr.reshape(-1)
        if self.n_sl:
            arr = None if sigma is None else np.asarray(sigma, dtype=float)
            if arr is None or arr.shape != (self.n_prob_sl, self.n_sl) or not np.all(np.isfinite(arr)):
                raise ValueError(
                    f"MPCCFormulation.parameters: sigma = {None if arr is None else arr.shape} is invalid: expected "
                    f"({self.n_prob_sl}, {self.n_sl}) finite values (sigma_parameters)"
                )
            p[L["sigma"]] = arr.reshape(-1)
        return p

    def sigma_parameters(self, X: np.ndarray, U: np.ndarray, p_learned: np.ndarray | None = None) -> np.ndarray | None:
        """(N_prob, n_sl) parameters of the affine Sigma step around the plan X (N+1, nx or 10), U (N, 4):
        Sigma_bar propagated exactly from Sigma_0 = 0 along the plan, and at each stage the value and the
        Jacobians of f_Sigma there (None without the affine Sigma step)."""
        if not self.n_sl:
            return None
        X = np.asarray(X, dtype=float)
        n = self.n_prob_sl
        pl = np.zeros((n, self.n_lp)) if p_learned is None else np.asarray(p_learned, dtype=float)[:n]
        if self._sigma_calls is None:
            maps = (self.variance_jac.map(n), self.sigma_taylor.map(n))
            sp = self.params.solver
            if sp.codegen:  # on the control path every step: compiled with the NLP (0.95 -> 0.33 ms, measured)
                from lmpcc.control.codegen import compile_function

                maps = tuple(compile_function(m, sp.codegen_flags) for m in maps)
            from lmpcc.control.fastcall import BufferedCall

            self._sigma_calls = tuple(BufferedCall(m, squeeze=False) for m in maps)
        jac_map, taylor_map = self._sigma_calls
        Xb, Ub = X[:n, :NX].T, np.asarray(U, dtype=float)[:n].T
        A, B, V = jac_map(Xb, Ub, pl.T)
        # a mapped 2x2 output is [A_0 | A_1 | ...] (2 x 2n): column 2k + j is column j of A_k
        A, B = A.reshape(2, 2, n, order="F"), B.reshape(2, 2, n, order="F")
        S = np.zeros((n + 1, N_SIGMA))
        for k in range(n):  # the exact recursion along the plan (numpy, 2x2)
            S[k + 1] = propagate(A[:, :, k], B[:, :, k], S[k], V[:, k])
        f, Fx, Fu, FS = taylor_map(Xb, Ub, pl.T, S[:n].T)
        n3 = N_SIGMA
        Fx = Fx.reshape(n3, n, NX).transpose(1, 0, 2)
        Fu = Fu.reshape(n3, n, NU).transpose(1, 0, 2)
        FS = FS.reshape(n3, n, n3).transpose(1, 0, 2)

        def vec(M: np.ndarray) -> np.ndarray:  # column-major per stage, as ca.reshape reads it
            return M.transpose(0, 2, 1).reshape(n, -1)

        return np.hstack([f.T, vec(Fx), vec(Fu), vec(FS), Xb.T, Ub.T, S[:n]])

    def bounds(self, v_ref: float, theta_bar: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds (scaled): 0 <= v_theta <= v_theta_max_factor v_ref and, with the local path
        model, |theta_k - theta_bar_k| <= path_window for k >= 1."""
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        ubw[self.v_theta_index] = self.params.v_theta_max_factor * v_ref / self.u_scale[IVTHETA]
        for k in range(self.N + 1):
            ubw[self.x_index(k).start + ITHETA] = self.path.length / self.x_scale[ITHETA]
        if self.params.path_model == "local" and theta_bar is not None:
            win = self.params.path_window
            for k in range(1, self.N + 1):
                i = self.x_index(k).start + ITHETA
                lbw[i] = max(lbw[i], theta_bar[k] - win)
                ubw[i] = min(ubw[i], theta_bar[k] + win)
        return lbw, ubw

    def rollout(self, x0: np.ndarray, U: np.ndarray, p_learned: np.ndarray | None = None) -> np.ndarray:
        """States (len(U)+1, nx) from x0 (10 or nx; Sigma_0 = 0) under inputs U with the stage dynamics
        (the model the NLP sees); ``p_learned`` (len(U), n_lp) the per-stage learned parameters."""
        x = np.asarray(x0, dtype=float).reshape(-1)
        if x.size == NX and self.nx > NX:
            x = np.concatenate([x, np.zeros(self.nx - NX)])
        X = [x]
        for k, u in enumerate(U):
            pm = np.zeros(self.n_lp) if p_learned is None else p_learned[min(k, len(p_learned) - 1)]
            dyn = self.stage_dynamics if k < self.params.n_prob else self.stage_dynamics_hold
            X.append(np.asarray(dyn(X[-1], u, pm)).reshape(-1))
        return np.stack(X)
