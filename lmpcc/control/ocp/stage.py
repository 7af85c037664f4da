"""One stage of the MPCC: its constraints ``h(x_k, s_k, p_k) >= 0``, its cost ``l(x_k, u_k, s_k, p_k)`` and
its block of the NLP (acados' "constraints" and "cost").

- **stage constraints** (:meth:`MPCCStage.constraints`): friction limits |F_x,i| <= friction_fraction mu
  F_z,i (kN), soft obstacle rows a_j (h_j(p_i) - 1) + s_j >= 0 for each body disc centre p_i, soft edge rows
  a d_f/r + s_e >= 0 (front and rear corner, one slack per slot or one per stage: ``MPCCParams.edge_slack``),
  and optionally the soft friction circle F_x,i^2 + (F_y,i + dF_y,i)^2 <= (mu F_z,i)^2 (+ s, kN^2); an
  inactive slot (a = 0) gets a constant offset so that its row never duplicates the bound s >= 0; the
  friction rows of x_0 are kept but not enforced (x_0 is measured); box bounds on the states, inputs and
  slacks (:meth:`MPCCStage.state_bounds`, :meth:`MPCCStage.input_bounds`);
- **stage cost** (:meth:`MPCCStage.cost`), paper eq. (2): the input and slack terms of stage k
  (k = 0..N-1) and the state terms of x_k (k = 1..N; x_0 is fixed)

      q_con,eff e_Con^2 + q_lag e_Lag^2 + q_vel (v_x - v_ref)^2 + q_obs,eff mean_i e_Obs,j(p_i)^2
      + q_edge mean_{f,r} e_Edg,k^2 + [1 <= k <= N_prob] (q_sigma_vy S_vv + q_sigma_r S_rr)
      + q_steer_rate delta_dot^2 + q_fx_rate (F_xF_dot^2 + F_xR_dot^2) + q_v_theta (v_theta - v_x)^2
      + q_fx (F_xF^2 + F_xR^2) + slack_quadratic |s|^2 + slack_linear sum s
        (edge slacks x edge_slack_factor: the explicit obstacle-vs-edge rule, ``MPCCParams``)

  with the terminal cost = the state terms at x_N. Obstacle and edge expressions are written once
  (:meth:`MPCCStage.obstacle_rows`, :meth:`MPCCStage.edge_rows`) and used by both the constraints and the
  cost.

:meth:`MPCCStage.block` gives stage k's rows ``[gap_k, (x_0 - x_meas at k = 0), h_k]``, their bounds, its
cost terms and residuals on any symbols; the assembly (:mod:`lmpcc.control.ocp.assembly`) stacks it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lmpcc.control import costs
from lmpcc.control.ocp.dynamics import StageDynamics
from lmpcc.control.ocp.layout import (
    IDDELTA,
    IDELTA,
    IDFXF,
    IDFXR,
    IFXF,
    IFXR,
    IPSI,
    ITHETA,
    IVTHETA,
    IVX,
    IX,
    IY,
    NX,
    OCPLayout,
)
from lmpcc.control.params import MPCCParams
from lmpcc.control.path import ReferencePath, local_errors

__all__ = ["COST_TERMS", "MPCCStage", "StageBlock"]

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

Residuals = dict[str, list[tuple[Any, Any]]]


@dataclass(frozen=True)
class StageBlock:
    """One stage's part of the NLP (:meth:`MPCCStage.block`)."""

    g: Any
    lbg: np.ndarray
    ubg: np.ndarray
    sigma_rows: np.ndarray
    residuals: Residuals
    terms: dict[str, Any]


class MPCCStage:
    """Constraints and cost of one MPCC stage (module docstring).

    Args:
        dynamics: the stage dynamics (model pieces and stage maps).
        path: the reference path (its spline enters only with the global path model).
        params: MPCC parameters.
        layout: the NLP's dimensions.
    """

    def __init__(self, dynamics: StageDynamics, path: ReferencePath, params: MPCCParams, layout: OCPLayout) -> None:
        self.dynamics = dynamics
        self.path = path
        self.params = params
        self.layout = layout
        self.vehicle = dynamics.vehicle

    # ------------------------------------------------------------------------------------------------
    # bounds
    def state_bounds(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Physical bounds of x_k: steering, the front force <= 0, the rear drive, theta >= 0 (its upper
        bound, the path length, is set per call), v_x >= vx_min for k >= 1, the variances >= 0."""
        lim, L = self.vehicle.limits, self.layout
        lo = np.full(L.nx, -np.inf)
        hi = np.full(L.nx, np.inf)
        lo[IDELTA], hi[IDELTA] = -lim.steer_max, lim.steer_max
        lo[IFXF], hi[IFXF] = -np.inf, 0.0
        hi[IFXR] = lim.fx_rear_drive_max
        lo[ITHETA] = 0.0
        if k > 0:
            lo[IVX] = self.params.vx_min
        if L.has_sigma:
            # variances are >= 0: without the bound a QP step can drive the linearised Sigma below 0,
            # which the linear variance cost rewards
            lo[NX], lo[NX + 2] = 0.0, 0.0
        return lo, hi

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Physical bounds of u_k (v_theta's upper bound depends on v_ref and is set per call)."""
        lim = self.vehicle.limits
        ulo = np.array([-lim.steer_rate_max, -lim.fx_rate_max, -lim.fx_rate_max, 0.0])
        uhi = np.array([lim.steer_rate_max, lim.fx_rate_max, lim.fx_rate_max, np.inf])
        return ulo, uhi

    # ------------------------------------------------------------------------------------------------
    # obstacle and edge expressions
    def disc_points(self, x: Any) -> list[tuple[Any, Any]]:
        """Centres (X + s_i cos psi, Y + s_i sin psi) of the body discs kept out of the obstacles."""
        offsets, _ = costs.body_discs(self.vehicle.length, self.vehicle.width, self.params.obstacle_discs)
        c, s = ca.cos(x[IPSI]), ca.sin(x[IPSI])
        return [(x[IX] + o * c, x[IY] + o * s) if o else (x[IX], x[IY]) for o in offsets]

    def obstacle_rows(self, x: Any, pj: Any) -> tuple[list[Any], list[tuple[Any, Any]]]:
        """Obstacle j at state x: the soft-constraint rows a (h_i - 1) + (1 - a) _OFF (>= -s_j) of the
        body discs, and the cost a mean_i e_Obs(h_i)^2 (before q_obs) as (weight, residual) pairs."""
        n_ord = self.params.obstacle_order
        hs = [costs.obstacle_h(px, py, pj, n_ord) for px, py in self.disc_points(x)]
        rows = [pj[6] * (h - 1.0) + (1.0 - pj[6]) * _OFF for h in hs]
        res = [(pj[6] / len(hs), costs.obstacle_error(h, self.params.obstacle_decay, n_ord)) for h in hs]
        return rows, res

    def edge_rows(self, x: Any, pe: Any) -> tuple[list[Any], list[tuple[Any, Any]]]:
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

    # ------------------------------------------------------------------------------------------------
    # constraints and cost
    def constraints(self, k: int, x: Any, s: Any, scene: dict[str, Any]) -> list[tuple[Any, np.ndarray, np.ndarray]]:
        """Stage k's path constraints ``lb <= h(x_k, s_k, p_k) <= ub`` as (expression, lb, ub) blocks:
        friction limits (kN), obstacle rows, edge rows, friction circle (kN^2)."""
        veh, prm, L, dyn = self.vehicle, self.params, self.layout, self.dynamics
        mu, ff = veh.tyre.mu, prm.friction_fraction
        u3 = ca.vertcat(x[IDELTA], x[IFXF], x[IFXR])
        ax = dyn.ax(x[0:6], u3)
        fzf, fzr = dyn.normal_loads(ax)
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
            rows, _ = self.obstacle_rows(x, pj)
            out.append((ca.vertcat(*rows) + s[j], np.zeros(len(rows)), np.full(len(rows), np.inf)))
        for e, pe in enumerate(scene["edges"]):
            rows, _ = self.edge_rows(x, pe)
            out.append((ca.vertcat(*rows) + s[L.n_obs + min(e, L.n_es - 1)], np.zeros(2), np.full(2, np.inf)))
        if L.n_fc:
            out.append(self._friction_circle(x, s, scene, u3, ax, fzf, fzr))
        return out

    def _friction_circle(self, x: Any, s: Any, scene: dict[str, Any], u3: Any, ax: Any, fzf: Any, fzr: Any
                         ) -> tuple[Any, np.ndarray, np.ndarray]:
        mu, L = self.vehicle.tyre.mu, self.layout
        d, _ = self.dynamics.learned(x[0:6], u3, scene["learned"])
        fyf, fyr = self.dynamics.lateral_forces(x[0:6], u3, ax)
        if d is not None:
            fyf, fyr = fyf + d[0], fyr + d[1]
        sfc = s[L.n_obs + L.n_es :, 0]
        return (
            ca.vertcat(
                ((mu * fzf) ** 2 - x[IFXF] ** 2 - fyf**2) / 1e6 + sfc[0],
                ((mu * fzr) ** 2 - x[IFXR] ** 2 - fyr**2) / 1e6 + sfc[1],
            ),
            np.zeros(2),
            np.full(2, np.inf),
        )

    def residuals(self, k: int, x: Any, u: Any, s: Any, scene: dict[str, Any]) -> Residuals:
        """The least-squares part of stage k's cost: per cost term, (weight, residual) pairs whose sum of
        weight * residual^2 is the term (weights >= 0). The same residuals give the Gauss-Newton Hessian
        (``SolverParams.sqp_hessian = "gauss-newton"``)."""
        W, prm, L = scene["W"], self.params, self.layout
        r: Residuals = {name: [] for name in COST_TERMS}
        if u is not None:
            r["steer_rate"] = [(W["q_steer_rate"], u[IDDELTA])]
            r["fx_rate"] = [(W["q_fx_rate"], u[IDFXF]), (W["q_fx_rate"], u[IDFXR])]
            r["v_theta"] = [(W["q_v_theta"], u[IVTHETA] - x[IVX])]
            r["fx"] = [(W["q_fx"], x[IFXF]), (W["q_fx"], x[IFXR])]
            if L.ns:
                so, se = s[: L.n_obs, 0], s[L.n_obs : L.n_obs + L.n_es, 0]
                fe = prm.edge_slack_factor
                r["slack"] = [(W["slack_quadratic"], so[i]) for i in range(L.n_obs)]
                r["slack"] += [(fe * W["slack_quadratic"], se[i]) for i in range(L.n_es)]
                if L.n_fc:
                    sfc = s[L.n_obs + L.n_es :, 0]
                    r["slack"] += [(W["friction_slack"], sfc[i]) for i in range(L.n_fc)]
        if k >= 1:
            if prm.path_model == "local":
                e_con, e_lag = local_errors(x[IX], x[IY], x[ITHETA], scene["path"])
            else:
                e_con, e_lag = self.path.casadi_errors(x[IX], x[IY], x[ITHETA])
            r["contouring"] = [(W["q_con"], e_con)]
            r["lag"] = [(W["q_lag"], e_lag)]
            r["velocity"] = [(W["q_vel"], x[IVX] - scene["v_ref"])]
            r["obstacle"] = [(W["q_obs"] * a, e) for pj in scene["obstacles"] for a, e in self.obstacle_rows(x, pj)[1]]
            r["edge"] = [(W["q_edge"] * a, e) for pe in scene["edges"] for a, e in self.edge_rows(x, pe)[1]]
        return r

    def cost(self, k: int, x: Any, u: Any, s: Any, scene: dict[str, Any],
             residuals: Residuals | None = None) -> dict[str, Any]:
        """Stage k's cost terms (module docstring): input and slack terms when ``u`` is given (k < N), state
        terms when k >= 1, the variance term when 1 <= k <= N_prob; the least-squares parts from
        :meth:`residuals` (``residuals``, when the caller has them already), plus the linear slack and
        variance terms."""
        W, prm, L = scene["W"], self.params, self.layout
        if residuals is None:
            residuals = self.residuals(k, x, u, s, scene)
        t: dict[str, Any] = {name: sum((w * e**2 for w, e in pairs), 0) for name, pairs in residuals.items()}
        if u is not None and L.ns:
            so, se = s[: L.n_obs, 0], s[L.n_obs : L.n_obs + L.n_es, 0]
            t["slack"] += W["slack_linear"] * (ca.sum1(so) + prm.edge_slack_factor * ca.sum1(se))
        if k >= 1 and L.has_sigma and k <= prm.n_prob:
            # paper eq. (2) penalises the variances sigma^2_vy = Sigma[0,0] and sigma^2_r = Sigma[1,1]
            t["variance"] = W["q_sigma_vy"] * x[NX] + W["q_sigma_r"] * x[NX + 2]
        return t

    # ------------------------------------------------------------------------------------------------
    def block(self, k: int, P: Any, x: Any, u: Any, s: Any, x_next: Any) -> StageBlock:
        """Stage k of the NLP on the given scaled symbols (``u``, ``s``, ``x_next`` None at k = N) and
        parameter vector ``P``: its constraint rows (the dynamics gap, the initial condition at k = 0, the
        path constraints), their bounds, its cost terms and residuals."""
        L = self.layout
        scene = L.scene(P, k)
        xk = L.x_scale * x
        if u is None:
            rk = self.residuals(k, xk, None, None, scene)
            tk = self.cost(k, xk, None, None, scene, rk)
            return StageBlock(ca.SX(0, 1), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool), rk, tk)
        uk = L.u_scale * u
        if k < L.n_prob_sl:
            xn = self.dynamics.step_affine(xk, uk, scene["learned"], L.sigma_step_parameters(P, k))
        else:
            xn = self.dynamics.for_stage(k)(xk, uk, scene["learned"])
        g: list[Any] = [(L.x_scale * x_next - xn) / L.x_scale]
        lo: list[np.ndarray] = [np.zeros(L.nx)]
        hi: list[np.ndarray] = [np.zeros(L.nx)]
        sig: list[np.ndarray] = [np.arange(L.nx) >= NX]
        if k == 0:
            # initial condition: an equality on a parameter (as FATROP wants), a stage-0 constraint
            g.append((xk - P[L.p_slices["x0"]]) / L.x_scale)
            lo.append(np.zeros(L.nx))
            hi.append(np.zeros(L.nx))
            sig.append(np.zeros(L.nx, dtype=bool))
        for expr, lo_, hi_ in self.constraints(k, xk, s, scene):
            g.append(expr)
            lo.append(lo_)
            hi.append(hi_)
            sig.append(np.zeros(len(lo_), dtype=bool))
        rk = self.residuals(k, xk, uk, s, scene)
        tk = self.cost(k, xk, uk, s, scene, rk)
        return StageBlock(ca.vertcat(*g), np.concatenate(lo), np.concatenate(hi), np.concatenate(sig), rk, tk)
