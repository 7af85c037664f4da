"""The MPCC optimal-control problem, written once, with hooks for learned mismatch and variance models.

Augmented state and input (vehicle-mpcc.md §1):

    x = [X, Y, psi, v_x, v_y, r, theta, delta, F_x,F, F_x,R]     (10)
    u = [delta_dot, F_x,F_dot, F_x,R_dot, v_theta]              (4)

The body part follows the prediction model's ``rhs(x6, [delta, F_xF, F_xR], d, ax)`` (paper eq. 1); the
rest is theta_dot = v_theta, delta_dot, F_x_dot. One explicit RK4 step per stage of length T_s, with u
and the mismatch d_k held over the stage:

    x_{k+1} = RK4(f(., u_k, d_k, a_x,k), x_k, T_s),    d_k = mismatch(x_k, u_k) (zero for the baseline),

with d_k and the load-transfer acceleration a_x,k evaluated at the stage start and held over the step.

Constraints are ordered stage by stage, ``[gap_0, x_0 - x_meas, path_0, gap_1, path_1, ...]`` with
gap_k = x_{k+1} - F(x_k, u_k) (the form FATROP detects) and path_k the friction and soft constraints at stage k.
Decision variables, stage by stage (the order FATROP/HPIPM expect):
``w = [x_0, u_0, s_0, x_1, u_1, s_1, ..., x_{N-1}, u_{N-1}, s_{N-1}, x_N]`` in scaled units
(forces in kN, force rates in 10 kN/s), with s_k >= 0 the slacks of the soft constraints at x_k.

Cost (paper eq. 2), i = 1..N on the states and i = 0..N-1 on the inputs:

    J = sum_i [ q_obs,eff sum_j a_j e_Obs,j^2 + q_edge sum_k a_k e_Edg,k^2 + q_con,eff e_Con^2 + q_lag e_Lag^2
               + q_vel (v_x - v_ref)^2 ]
      (e_Edg,k^2: the mean over the front and rear corners on the edge's side)
      + sum_k [ q_steer_rate delta_dot_k^2 + q_fx_rate (F_xF_dot_k^2 + F_xR_dot_k^2) + q_v_theta (v_theta,k - v_x,k)^2
               + q_fx (F_xF,k^2 + F_xR,k^2)
               + sum (slack_quadratic s_k^2 + slack_linear s_k) ]
      + sum_{j=1..N_prob} (q_sigma_vy Sigma_j[0,0] + q_sigma_r Sigma_j[1,1])      (only with a variance hook)

with a_j the active flags. Constraints: x_0 = measured x (equality on a parameter), the dynamics, the bounds
|delta| <= delta_max, |delta_dot| <= rate_max, F_x,F in [-, 0], F_x,R <= drive_max, |F_x_dot| <= rate_max,
v_x >= vx_min, 0 <= v_theta <= factor v_ref (set per call in the variable bounds), the friction limits
|F_x,i| <= friction_fraction mu F_z,i (as stage constraints, F_z with load transfer), the soft obstacle
constraints a_j (h_j(p_i) - 1) + s >= 0 for each body disc centre p_i (one slack per obstacle; the cost
term is the mean of e_Obs^2 over the discs; :mod:`lmpcc.control.costs`) and soft edge constraints a_k d_k,f/r + s >= 0 (front and rear corner,
one slack) at x_0..x_{N-1} (an inactive slot, a = 0, gets a constant offset instead so that its row never
duplicates the bound s >= 0), and optionally the soft friction circle
F_x,i^2 + (F_y,i + dF_y,i)^2 <= (mu F_z,i)^2 (+ s, in kN^2). The friction rows of x_0 are kept but not
enforced (x_0 is measured).

With a variance hook, Sigma over s = [v_y, r] follows Sigma_{k+1} = A_k Sigma_k A_k^T + B_d,k Sigma_d,k B_d,k^T
from Sigma_0 = 0 over the first N_prob stages (vehicle-mpcc.md §8), with A_k and B_d,k the CasADi
Jacobians of the RK4 stage map, so Sigma is symbolic in the decision variables.

All weights, v_ref, the obstacles, the per-stage edges and (default) the local path model are NLP
parameters, so the solver is built once and, with the local path model, reused for any scenario.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import casadi as ca
import numpy as np

from lmpcc.control import costs
from lmpcc.control.params import MPCCParams, MPCCWeights
from lmpcc.control.path import LOCAL_FIELDS, ReferencePath, local_errors
from lmpcc.vehicle.integrators import rk4_step
from lmpcc.vehicle.params import VehicleParams

__all__ = [
    "COST_TERMS",
    "INPUT_NAMES",
    "NU",
    "NX",
    "STATE_NAMES",
    "WEIGHT_NAMES",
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

# Decision-variable scaling: physical = scale * scaled. Forces in kN, force rates in 10 kN/s.
_X_SCALE = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1e3, 1e3])
_U_SCALE = np.array([1.0, 1e4, 1e4, 1.0])


@runtime_checkable
class PredictionModel(Protocol):
    """What the formulation needs from a prediction model (e.g. :class:`lmpcc.vehicle.SingleTrack`).

    ``rhs(x, u, d, ax)`` must accept CasADi SX columns: x = [X, Y, psi, v_x, v_y, r], u = [delta, F_xF, F_xR],
    d = [dF_yF, dF_yR, dr] (or None), ax [m/s^2] (or None: static loads), and return the 6x1 derivative.
    ``params`` are the vehicle parameters (geometry, friction, limits). ``normal_loads(ax)`` and
    ``lateral_forces(x, u, ax)`` are used by the friction constraints when present;
    ``longitudinal_acceleration(x, u, d, ax)`` by the load transfer.
    """

    params: VehicleParams

    def rhs(self, x: Any, u: Any, d: Any = None, ax: Any = None) -> Any: ...


@dataclass(frozen=True)
class MismatchHook:
    """Learned model mismatch d_k = mean(x_k, u_k[, p_k]) added to the prediction model (L-MPCC).

    Attributes:
        function: CasADi function with inputs ``(x6, u3)`` or ``(x6, u3, p)`` returning the 3x1 mismatch
            ``[dF_yF, dF_yR, dr]`` (an exported posterior mean composed with the feature map).
        n_params: length of the per-stage parameter vector p (0 for a closed-form mean; e.g. the
            coefficients of a per-stage Taylor model refreshed every call).
        parameters: ``parameters(states (N, 10), inputs (N, 4)) -> (N, n_params)``, evaluated by the
            controller on the shifted previous plan before each solve; required when n_params > 0.
    """

    function: ca.Function
    n_params: int = 0
    parameters: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None

    def __post_init__(self) -> None:
        _check_hook("MismatchHook", self.function, self.n_params, self.parameters, 3)


@dataclass(frozen=True)
class VarianceHook:
    """Predictive variance of the lateral tyre forces for the uncertainty propagation (§8).

    Attributes:
        function: CasADi function ``(x6, u3)`` or ``(x6, u3, p)`` -> 2x1 ``[sigma^2_FyF, sigma^2_FyR]`` [N^2].
        n_params, parameters: as in :class:`MismatchHook`.
    """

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


class MPCCFormulation:
    """Symbolic NLP of the MPCC over a reference path; build once, solve many times.

    Args:
        model: prediction model (:class:`PredictionModel`), e.g. ``SingleTrack(params, tyre="smooth")``, or an
            oracle wrapping the plant's physics with the same ``rhs`` signature.
        path: the reference path.
        params: horizon, weights and options.
        mismatch: learned mean hook (None: the nominal model, d = 0).
        uncertainty: variance hook for the propagated-Sigma cost (None: no variance cost).

    Attributes (after construction): ``nlp`` (dict x, p, f, g for ``casadi.nlpsol``), ``lbg``, ``ubg``,
    ``n_w``, ``n_p``, the index helpers, and the functions ``stage_map`` (one RK4 step of the augmented
    model), ``cost_terms`` and ``unpack``.
    """

    def __init__(
        self,
        model: Any,
        path: ReferencePath,
        params: MPCCParams | None = None,
        mismatch: MismatchHook | None = None,
        uncertainty: VarianceHook | None = None,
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
        if mismatch is not None and not isinstance(mismatch, MismatchHook):
            raise ValueError(
                f"MPCCFormulation: mismatch = {mismatch!r} is invalid: expected MismatchHook or None"
            )
        if uncertainty is not None and not isinstance(uncertainty, VarianceHook):
            raise ValueError(
                f"MPCCFormulation: uncertainty = {uncertainty!r} is invalid: expected VarianceHook or None"
            )
        self.model = model
        self.path = path
        self.params = params
        self.mismatch = mismatch
        self.uncertainty = uncertainty
        self.vehicle: VehicleParams = model.params
        self.N = params.horizon
        self.ts = params.ts
        self.n_obs = params.max_obstacles
        self.n_edge = params.max_edges
        self.n_fc = 2 if params.friction_circle else 0
        self.ns = self.n_obs + self.n_edge + self.n_fc
        self.n_md = mismatch.n_params if mismatch is not None else 0
        self.n_vd = uncertainty.n_params if uncertainty is not None else 0
        self.x_scale = _X_SCALE.copy()
        self.u_scale = _U_SCALE.copy()
        self._build()

    # ------------------------------------------------------------------------------------------------
    # layout
    @property
    def stage_size(self) -> int:
        """Decision variables per stage k < N: x_k, u_k, s_k."""
        return NX + NU + self.ns

    @property
    def n_w(self) -> int:
        return self.N * self.stage_size + NX

    def x_index(self, k: int) -> slice:
        """Slice of x_k in w."""
        o = k * self.stage_size
        return slice(o, o + NX)

    def u_index(self, k: int) -> slice:
        o = k * self.stage_size + NX
        return slice(o, o + NU)

    def s_index(self, k: int) -> slice:
        o = k * self.stage_size + NX + NU
        return slice(o, o + self.ns)

    # parameter vector layout
    def _param_layout(self) -> dict[str, slice]:
        sizes = [
            ("x0", NX),
            ("v_ref", 1),
            ("weights", len(WEIGHT_NAMES)),
            ("obstacles", self.n_obs * len(costs.OBSTACLE_FIELDS)),
            ("edges", (self.N + 1) * self.n_edge * len(costs.EDGE_FIELDS)),
            ("path", (self.N + 1) * len(LOCAL_FIELDS) if self.params.path_model == "local" else 0),
            ("mismatch", self.N * self.n_md),
            ("variance", self.N * self.n_vd),
        ]
        out, o = {}, 0
        for name, n in sizes:
            out[name] = slice(o, o + n)
            o += n
        self.n_p = o
        return out

    # ------------------------------------------------------------------------------------------------
    # model pieces
    def _mismatch(self, x6: Any, u3: Any, pk: Any) -> Any:
        if self.mismatch is None:
            return None
        args = [x6, u3] + ([pk] if self.n_md else [])
        out = self.mismatch.function(*args)
        if isinstance(out, (list, tuple)):
            out = out[0]
        return ca.reshape(out, 3, 1)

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

    def _disc_points(self, x: Any) -> list[tuple[Any, Any]]:
        """Centres (X + s_i cos psi, Y + s_i sin psi) of the body discs kept out of the obstacles."""
        offsets, _ = costs.body_discs(self.vehicle.length, self.vehicle.width, self.params.obstacle_discs)
        c, s = ca.cos(x[IPSI]), ca.sin(x[IPSI])
        return [(x[IX] + o * c, x[IY] + o * s) if o else (x[IX], x[IY]) for o in offsets]

    def _build(self) -> None:
        N, ts, prm = self.N, self.ts, self.params
        veh = self.vehicle
        lay = self._param_layout()
        self.layout = lay
        P = ca.SX.sym("p", self.n_p)
        x0 = P[lay["x0"]]
        v_ref = P[lay["v_ref"]][0]
        wv = P[lay["weights"]]
        W = {n: wv[i] for i, n in enumerate(WEIGHT_NAMES)}
        obs = ca.reshape(P[lay["obstacles"]], len(costs.OBSTACLE_FIELDS), self.n_obs) if self.n_obs else None
        edg = P[lay["edges"]]
        nef = len(costs.EDGE_FIELDS)

        # One RK4 stage map in physical units (also used by the controller for rollouts).
        xs_ = ca.SX.sym("x", NX)
        us_ = ca.SX.sym("u", NU)
        pm_ = ca.SX.sym("pm", self.n_md)
        u3_ = ca.vertcat(xs_[IDELTA], xs_[IFXF], xs_[IFXR])
        d_ = self._mismatch(xs_[0:6], u3_, pm_)
        # d and a_x are evaluated at the stage start and held over the RK4 step (one extra tyre evaluation
        # per stage instead of one per RK4 sub-stage)
        ax_ = self._ax(xs_[0:6], u3_, d_)
        x_next = rk4_step(lambda xx, uu: self.augmented_rhs(xx, uu, d_, ax_), xs_, us_, ts, 1)
        x_next = x_next + self._stage_correction(d_)
        self.stage_map = ca.Function(
            "mpcc_stage", [xs_, us_, pm_], [x_next], ["x", "u", "p_mismatch"], ["x_next"]
        )
        zero_d = d_ if d_ is not None else ca.DM.zeros(3)
        self.mismatch_function = ca.Function(
            "mpcc_mismatch", [xs_, pm_], [zero_d], ["x", "p_mismatch"], ["d"]
        )

        # Variance propagation pieces (Sigma over s = [v_y, r], d = [dF_yF, dF_yR]).
        if self.uncertainty is not None:
            dd_ = ca.SX.sym("dd", 2)
            d_full = ca.vertcat(dd_, 0.0) if d_ is None else d_ + ca.vertcat(dd_, 0.0)
            ax_d = self._ax(xs_[0:6], u3_, d_full)
            xn_d = rk4_step(lambda xx, uu: self.augmented_rhs(xx, uu, d_full, ax_d), xs_, us_, ts, 1)
            xn_d = xn_d + self._stage_correction(d_full)
            sidx = [IVY, IR]
            A_ = ca.jacobian(xn_d[sidx], xs_[sidx])
            B_ = ca.jacobian(xn_d[sidx], dd_)
            A_ = ca.substitute(A_, dd_, ca.DM.zeros(2))
            B_ = ca.substitute(B_, dd_, ca.DM.zeros(2))
            pv_ = ca.SX.sym("pv", self.n_vd)
            vargs = [xs_[0:6], u3_] + ([pv_] if self.n_vd else [])
            var_out = self.uncertainty.function(*vargs)
            if isinstance(var_out, (list, tuple)):
                var_out = var_out[0]
            self.variance_jac = ca.Function(
                "mpcc_sigma_terms",
                [xs_, us_, pm_, pv_],
                [A_, B_, ca.vec(var_out)],
                ["x", "u", "p_mismatch", "p_var"],
                ["A", "B", "var"],
            )

        half_w = 0.5 * veh.width
        half_l = 0.5 * veh.length
        # the edge terms see the body inflated by edge_margin on each side
        half_w_e = half_w + prm.edge_margin
        half_l_e = half_l + prm.edge_margin
        mu = veh.tyre.mu
        ff = prm.friction_fraction
        n_ord = prm.obstacle_order
        lim = veh.limits

        w_parts, lbw, ubw = [], [], []
        g_parts, lbg, ubg = [], [], []
        terms = {t: 0 for t in COST_TERMS}
        Xs, Us, Ss = [], [], []

        for k in range(N + 1):
            xk_s = ca.SX.sym(f"x{k}", NX)
            Xs.append(xk_s)
            w_parts.append(xk_s)
            lo = np.full(NX, -np.inf)
            hi = np.full(NX, np.inf)
            lo[IDELTA], hi[IDELTA] = -lim.steer_max, lim.steer_max
            lo[IFXF], hi[IFXF] = -np.inf, 0.0
            hi[IFXR] = lim.fx_rear_drive_max
            lo[ITHETA] = 0.0  # the upper bound, the path length, is set per call in bounds()
            if k > 0:
                lo[IVX] = prm.vx_min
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

        xphys = [self.x_scale * Xs[k] for k in range(N + 1)]
        uphys = [self.u_scale * Us[k] for k in range(N)]

        for k in range(N):
            xk, uk, sk = xphys[k], uphys[k], Ss[k]
            pm_k = P[lay["mismatch"]][k * self.n_md : (k + 1) * self.n_md]
            # dynamics gap
            g_parts.append((xphys[k + 1] - self.stage_map(xk, uk, pm_k)) / self.x_scale)
            lbg.append(np.zeros(NX))
            ubg.append(np.zeros(NX))
            if k == 0:
                # initial condition: an equality on a parameter (as FATROP wants), a stage-0 constraint
                g_parts.append((xphys[0] - x0) / self.x_scale)
                lbg.append(np.zeros(NX))
                ubg.append(np.zeros(NX))
            # friction limits |F_x,i| <= ff mu F_z,i (kN)
            u3 = ca.vertcat(xk[IDELTA], xk[IFXF], xk[IFXR])
            dk = self._mismatch(xk[0:6], u3, pm_k)
            ax = self._ax(xk[0:6], u3, dk)
            fzf, fzr = self._normal_loads(ax)
            g_parts.append(
                ca.vertcat(xk[IFXF] + ff * mu * fzf, xk[IFXR] + ff * mu * fzr, ff * mu * fzr - xk[IFXR]) / 1e3
            )
            # x_0 is fixed by the measurement: its friction rows stay in g (uniform stage structure) but
            # are not enforced, or a measured state just past the limit would make the NLP infeasible.
            lbg.append(np.zeros(3) if k > 0 else np.full(3, -np.inf))
            ubg.append(np.full(3, np.inf))
            # soft obstacle constraints at x_k
            for j in range(self.n_obs):
                pj = obs[:, j]
                hs = [costs.obstacle_h(px, py, pj, n_ord) for px, py in self._disc_points(xk)]
                g_parts.append(ca.vertcat(*[pj[6] * (h - 1.0) + (1.0 - pj[6]) * _OFF + sk[j] for h in hs]))
                lbg.append(np.zeros(len(hs)))
                ubg.append(np.full(len(hs), np.inf))
            for e in range(self.n_edge):
                pe = edg[(k * self.n_edge + e) * nef : (k * self.n_edge + e + 1) * nef]
                a_f, a_r = pe[4], pe[5]
                d_f, d_r = costs.edge_clearances(xk[IX], xk[IY], xk[IPSI], pe, half_w_e, half_l_e)
                s_e = sk[self.n_obs + e]
                g_parts.append(ca.vertcat(a_f * d_f + (1.0 - a_f) * _OFF, a_r * d_r + (1.0 - a_r) * _OFF) + s_e)
                lbg.append(np.zeros(2))
                ubg.append(np.full(2, np.inf))
            if self.n_fc:
                fyf, fyr = self._lateral_forces(xk[0:6], u3, ax)
                if dk is not None:
                    fyf, fyr = fyf + dk[0], fyr + dk[1]
                sfc = sk[self.n_obs + self.n_edge :]
                g_parts.append(
                    ca.vertcat(
                        ((mu * fzf) ** 2 - xk[IFXF] ** 2 - fyf**2) / 1e6 + sfc[0],
                        ((mu * fzr) ** 2 - xk[IFXR] ** 2 - fyr**2) / 1e6 + sfc[1],
                    )
                )
                lbg.append(np.zeros(2))
                ubg.append(np.full(2, np.inf))

            # input-rate, progress and slack costs of stage k
            terms["steer_rate"] += W["q_steer_rate"] * uk[IDDELTA] ** 2
            terms["fx_rate"] += W["q_fx_rate"] * (uk[IDFXF] ** 2 + uk[IDFXR] ** 2)
            terms["v_theta"] += W["q_v_theta"] * (uk[IVTHETA] - xk[IVX]) ** 2
            terms["fx"] += W["q_fx"] * (xk[IFXF] ** 2 + xk[IFXR] ** 2)
            if self.ns:
                s_soft = sk[: self.n_obs + self.n_edge]
                terms["slack"] += W["slack_quadratic"] * ca.sumsqr(s_soft) + W["slack_linear"] * ca.sum1(
                    s_soft
                )
                if self.n_fc:
                    terms["slack"] += W["friction_slack"] * ca.sumsqr(sk[self.n_obs + self.n_edge :])

        # state costs, i = 1..N
        for i in range(1, N + 1):
            xi = xphys[i]
            th = xi[ITHETA]
            if prm.path_model == "local":
                nl = len(LOCAL_FIELDS)
                e_con, e_lag = local_errors(xi[IX], xi[IY], th, P[lay["path"]][i * nl : (i + 1) * nl])
            else:
                e_con, e_lag = self.path.casadi_errors(xi[IX], xi[IY], th)
            terms["contouring"] += W["q_con"] * e_con**2
            terms["lag"] += W["q_lag"] * e_lag**2
            terms["velocity"] += W["q_vel"] * (xi[IVX] - v_ref) ** 2
            for j in range(self.n_obs):
                pj = obs[:, j]
                pts = self._disc_points(xi)
                e2 = sum(
                    costs.obstacle_error(costs.obstacle_h(px, py, pj, n_ord), prm.obstacle_decay, n_ord) ** 2
                    for px, py in pts
                )
                terms["obstacle"] += W["q_obs"] * pj[6] * e2 / len(pts)
            for e_ in range(self.n_edge):
                pe = edg[(i * self.n_edge + e_) * nef : (i * self.n_edge + e_ + 1) * nef]
                d_f, d_r = costs.edge_clearances(xi[IX], xi[IY], xi[IPSI], pe, half_w_e, half_l_e)
                e2 = pe[4] * costs.edge_error(d_f, prm.edge_decay) ** 2 + pe[5] * costs.edge_error(d_r, prm.edge_decay) ** 2
                terms["edge"] += W["q_edge"] * 0.5 * e2

        # propagated variance (paper: over the first N_prob stages)
        if self.uncertainty is not None and prm.n_prob > 0:
            sigma = ca.SX.zeros(2, 2)
            for k in range(prm.n_prob):
                pm_k = P[lay["mismatch"]][k * self.n_md : (k + 1) * self.n_md]
                pv_k = P[lay["variance"]][k * self.n_vd : (k + 1) * self.n_vd]
                A, B, var = self.variance_jac(xphys[k], uphys[k], pm_k, pv_k)
                sigma = A @ sigma @ A.T + B @ ca.diag(var) @ B.T
                # paper eq. (2) penalises the variances sigma^2_vy = Sigma[0,0] and sigma^2_r = Sigma[1,1] themselves
                terms["variance"] += W["q_sigma_vy"] * sigma[0, 0] + W["q_sigma_r"] * sigma[1, 1]

        w = ca.vertcat(*w_parts)
        g = ca.vertcat(*g_parts)
        f = sum(terms[t] for t in COST_TERMS)
        self.nlp = {"x": w, "p": P, "f": f, "g": g}
        self.lbw = np.concatenate(lbw)
        self.ubw = np.concatenate(ubw)
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        self.n_g = int(g.shape[0])
        self.ng_path = (self.n_g - NX * (N + 1)) // N
        """Constraints per stage besides the dynamics gap (and the stage-0 initial condition)."""
        self.structure = {
            "N": N,
            "nx": [NX] * (N + 1),
            "nu": [NU + self.ns] * N + [0],
            "ng": [NX + self.ng_path] + [self.ng_path] * (N - 1) + [0],
        }
        """OCP block structure for HPIPM: slacks count as controls."""
        term_vec = ca.vertcat(
            *[ca.SX(terms[t]) if not isinstance(terms[t], ca.SX) else terms[t] for t in COST_TERMS]
        )
        self.cost_terms = ca.Function("mpcc_cost_terms", [w, P], [term_vec], ["w", "p"], ["terms"])
        self.constraint_function = ca.Function("mpcc_g", [w, P], [g], ["w", "p"], ["g"])
        # v_theta bounds depend on v_ref: index of every v_theta in w
        self.v_theta_index = np.array([self.u_index(k).start + IVTHETA for k in range(N)])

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
    def pack(self, X: np.ndarray, U: np.ndarray, S: np.ndarray | None = None) -> np.ndarray:
        """Decision vector (scaled) from physical states (N+1, 10), inputs (N, 4) and slacks (N, ns)."""
        w = np.zeros(self.n_w)
        for k in range(self.N + 1):
            w[self.x_index(k)] = X[k] / self.x_scale
            if k < self.N:
                w[self.u_index(k)] = U[k] / self.u_scale
                if self.ns and S is not None:
                    w[self.s_index(k)] = S[k]
        return w

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Physical states (N+1, 10), inputs (N, 4) and slacks (N, ns) from a scaled decision vector."""
        w = np.asarray(w, dtype=float).reshape(-1)
        X = np.stack([w[self.x_index(k)] * self.x_scale for k in range(self.N + 1)])
        U = np.stack([w[self.u_index(k)] * self.u_scale for k in range(self.N)])
        S = np.stack([w[self.s_index(k)] for k in range(self.N)]) if self.ns else np.zeros((self.N, 0))
        return X, U, S

    def parameters(
        self,
        x0: np.ndarray,
        v_ref: float,
        weights: dict[str, float],
        obstacles: np.ndarray,
        edges: np.ndarray,
        mismatch: np.ndarray | None = None,
        variance: np.ndarray | None = None,
        theta_bar: np.ndarray | None = None,
    ) -> np.ndarray:
        """NLP parameter vector.

        Args:
            x0: measured augmented state (10,).
            v_ref: reference speed [m/s].
            weights: every name of :data:`WEIGHT_NAMES` (effective, after prioritisation).
            obstacles: (max_obstacles, 7) from :func:`costs.obstacle_slots`.
            edges: (N+1, max_edges, 6) from :func:`costs.edge_slots`.
            mismatch, variance: (N, n_params) per-stage hook parameters (when the hooks have any).
            theta_bar: (N+1,) expansion points of the local path model [m] (required with it).
        """
        p = np.zeros(self.n_p)
        L = self.layout
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (NX,) or not np.all(np.isfinite(x0)):
            raise ValueError(
                f"MPCCFormulation.parameters: x0 = {x0!r} is invalid: expected 10 finite values {STATE_NAMES}"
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
        p[L["obstacles"]] = obstacles.reshape(-1)  # slot-major, as ca.reshape(., 7, n) reads it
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
        for name, n, val in (("mismatch", self.n_md, mismatch), ("variance", self.n_vd, variance)):
            if n:
                arr = np.asarray(val, dtype=float)
                if arr.shape != (self.N, n):
                    raise ValueError(
                        f"MPCCFormulation.parameters: {name} has shape {arr.shape}, expected ({self.N}, {n})"
                    )
                p[L[name]] = arr.reshape(-1)
        return p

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

    def rollout(self, x0: np.ndarray, U: np.ndarray, p_mismatch: np.ndarray | None = None) -> np.ndarray:
        """States (len(U)+1, 10) from x0 under inputs U with the stage map (the model the NLP sees)."""
        X = [np.asarray(x0, dtype=float)]
        for k, u in enumerate(U):
            pm = np.zeros(self.n_md) if p_mismatch is None else p_mismatch[min(k, len(p_mismatch) - 1)]
            X.append(np.asarray(self.stage_map(X[-1], u, pm)).reshape(-1))
        return np.stack(X)
