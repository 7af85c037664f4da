"""The NLP of the MPCC assembled from its parts: N stage blocks and the terminal stage, stacked.

Constraints are ordered stage by stage, ``[gap_0, x_0 - x_meas, h_0, gap_1, h_1, ...]`` with
gap_k = x_{k+1} - F(x_k, u_k, p_k) (the form FATROP detects); the decision variables are the layout's w
(:mod:`lmpcc.control.ocp.layout`) with the box bounds of each stage, and :attr:`AssembledNLP.structure`
gives HPIPM the block sizes (slacks count as controls). :meth:`AssembledNLP.stage_problems` gives each
stage on its own symbols for the fast path's stage-wise derivatives (:mod:`lmpcc.control.stage_functions`).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from lmpcc.control.ocp.layout import ITHETA, IVTHETA, NU, OCPLayout
from lmpcc.control.ocp.stage import COST_TERMS, MPCCStage
from lmpcc.control.stage_functions import StageProblem

__all__ = ["AssembledNLP"]


def _col(v: Any) -> Any:
    return v if isinstance(v, ca.SX) else ca.SX(v)


class AssembledNLP:
    """The stacked NLP of a layout and a stage (module docstring); built once.

    Attributes:
        nlp: ``{"x": w, "p": P, "f": f, "g": g}`` for ``casadi.nlpsol``.
        lbw, ubw: static variable bounds (scaled; :meth:`bounds` adds the per-call ones); lbg, ubg.
        n_g, ng_path: rows of g, and rows per stage besides the dynamics gap (and the initial condition).
        sigma_rows: mask of the rows of g that are Sigma gap constraints (their curvature can be left out
            of the Hessian: ``SolverParams.sigma_curvature``).
        structure: OCP block structure ``{"N", "nx", "nu", "ng"}`` for HPIPM.
        gauss_newton_residuals: r(w, p) with f = |r|^2 + (linear slack and variance terms): the
            Gauss-Newton Hessian is 2 J_r^T J_r.
        cost_terms: ``(w, p) -> (len(COST_TERMS),)`` the value of each cost term.
    """

    def __init__(self, layout: OCPLayout, stage: MPCCStage) -> None:
        self.layout = layout
        self.stage = stage
        self.P = ca.SX.sym("p", layout.n_p)
        """The parameter symbols."""
        Xs, Us, Ss = self._variables()
        self._stack(Xs, Us, Ss)

    def _variables(self) -> tuple[list[Any], list[Any], list[Any]]:
        """The stage symbols x_k, u_k, s_k, w and its static bounds (scaled)."""
        L, N = self.layout, self.layout.N
        w_parts, lbw, ubw = [], [], []
        Xs, Us, Ss = [], [], []
        ulo, uhi = self.stage.input_bounds()
        for k in range(N + 1):
            xk_s = ca.SX.sym(f"x{k}", L.nx)
            Xs.append(xk_s)
            w_parts.append(xk_s)
            lo, hi = self.stage.state_bounds(k)
            lbw.append(lo / L.x_scale)
            ubw.append(hi / L.x_scale)
            if k < N:
                uk_s = ca.SX.sym(f"u{k}", NU)
                sk = ca.SX.sym(f"s{k}", L.ns)
                Us.append(uk_s)
                Ss.append(sk)
                w_parts += [uk_s, sk]
                lbw += [ulo / L.u_scale, np.zeros(L.ns)]
                ubw += [uhi / L.u_scale, np.full(L.ns, np.inf)]
        self.w = ca.vertcat(*w_parts)
        self.lbw = np.concatenate(lbw)
        self.ubw = np.concatenate(ubw)
        return Xs, Us, Ss

    def _stack(self, Xs: list[Any], Us: list[Any], Ss: list[Any]) -> None:
        """Stack the stage blocks into g, f, the residuals and the cost-term function."""
        L, N, P = self.layout, self.layout.N, self.P
        g_parts, lbg, ubg = [], [], []
        terms: dict[str, Any] = {t: 0 for t in COST_TERMS}
        residuals: list[Any] = []
        sigma_rows: list[np.ndarray] = []
        for k in range(N + 1):
            last = k == N
            st = self.stage.block(k, P, Xs[k], None if last else Us[k], None if last else Ss[k],
                                  None if last else Xs[k + 1])
            g_parts.append(st.g)
            lbg.append(st.lbg)
            ubg.append(st.ubg)
            sigma_rows.append(st.sigma_rows)
            residuals += [ca.sqrt(wt) * e for pairs in st.residuals.values() for wt, e in pairs]
            for name in COST_TERMS:
                terms[name] = terms[name] + st.terms[name]
        w = self.w
        g = ca.vertcat(*g_parts)
        f = sum(terms[t] for t in COST_TERMS)
        self.nlp = {"x": w, "p": P, "f": f, "g": g}
        self.gauss_newton_residuals = ca.vertcat(*residuals)
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        self.n_g = int(g.shape[0])
        self.sigma_rows = np.concatenate(sigma_rows)
        self.ng_path = (self.n_g - L.nx * (N + 1)) // N
        self.structure = {
            "N": N,
            "nx": [L.nx] * (N + 1),
            "nu": [NU + L.ns] * N + [0],
            "ng": [L.nx + self.ng_path] + [self.ng_path] * (N - 1) + [0],
        }
        term_vec = ca.vertcat(*[_col(terms[t]) for t in COST_TERMS])
        self.cost_terms = ca.Function("mpcc_cost_terms", [w, P], [term_vec], ["w", "p"], ["terms"])

    # ------------------------------------------------------------------------------------------------
    def stage_problems(self) -> list[StageProblem]:
        """Every stage of the NLP (:meth:`MPCCStage.block`) written on its own symbols: its variables z_k,
        the next state, and the parameters it reads, with their positions in w, P and g
        (:class:`lmpcc.control.stage_functions.StageProblem`); the stage-wise derivative evaluation of the
        fast path's SQP builds on them. Their f sum to the NLP's f and their g stack to its g."""
        L, P, N, nx = self.layout, self.P, self.layout.N, self.layout.nx
        out, row = [], 0
        for k in range(N + 1):
            last = k == N
            nz = nx if last else L.stage_size
            z = ca.SX.sym(f"z{k}", nz)
            xn = ca.SX.sym(f"xn{k}", 0 if last else nx)
            st = self.stage.block(k, P, z[:nx], None if last else z[nx : nx + NU], None if last else z[nx + NU :],
                                  None if last else xn)
            cost = sum((st.terms[t] for t in COST_TERMS), ca.SX(0))
            # by name: a parameter read only inside a comparison has no derivative, but is read
            names = [v.name() for v in ca.symvar(ca.vertcat(cost, st.g)) if v.name().startswith("p_")]
            p_index = np.array(sorted(int(n[2:]) for n in names), dtype=np.int64)
            pk = ca.SX.sym(f"p{k}", p_index.size)
            cost, g = ca.substitute([cost, st.g], [P[p_index.tolist()]], [pk])
            o = L.x_index(k).start
            ng = int(g.shape[0])
            out.append(StageProblem(
                k=k, z=z, x_next=xn, p=pk, f=cost, g=g,
                w_index=np.arange(o, o + nz), next_index=np.arange(0) if last else np.arange(o + nz, o + nz + nx),
                p_index=p_index, g_index=np.arange(row, row + ng),
            ))
            row += ng
        if row != self.n_g:
            raise RuntimeError(f"AssembledNLP.stage_problems: the stages have {row} rows, the NLP {self.n_g}")
        return out

    def bounds(self, v_ref: float, path_length: float, theta_bar: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds (scaled): the static ones, 0 <= v_theta <= v_theta_max_factor v_ref, theta <= the
        path length and, with the local path model, |theta_k - theta_bar_k| <= path_window for k >= 1."""
        L, prm = self.layout, self.layout.params
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        ubw[L.v_theta_index] = prm.v_theta_max_factor * v_ref / L.u_scale[IVTHETA]
        for k in range(L.N + 1):
            ubw[L.x_index(k).start + ITHETA] = path_length / L.x_scale[ITHETA]
        if prm.path_model == "local" and theta_bar is not None:
            win = prm.path_window
            for k in range(1, L.N + 1):
                i = L.x_index(k).start + ITHETA
                lbw[i] = max(lbw[i], theta_bar[k] - win)
                ubw[i] = min(ubw[i], theta_bar[k] + win)
        return lbw, ubw

    def shift_duals(self, lam_x: np.ndarray, lam_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Multipliers of w and g advanced by one stage (the last stage's repeated), for a warm start on
        the shifted plan; the initial condition's block stays in place."""
        L = self.layout
        ss, N, nx = L.stage_size, L.N, L.nx
        stages = lam_x[: N * ss].reshape(N, ss)
        lx = np.concatenate([stages[1:].reshape(-1), stages[-1], lam_x[N * ss :]])
        # g = [gap_0, init, path_0, gap_1, path_1, ...]: drop the init block, shift, put it back
        b = nx + self.ng_path
        init = lam_g[nx : 2 * nx]
        gst = np.concatenate([lam_g[:nx], lam_g[2 * nx :]]).reshape(N, b)
        gst = np.vstack([gst[1:], gst[-1:]])
        lg = np.concatenate([gst[0, :nx], init, gst[0, nx:], gst[1:].reshape(-1)])
        return lx, lg
