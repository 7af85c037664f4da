"""Propagation of the covariance Sigma of [v_y, r] along the horizon, as stage states (vehicle-mpcc.md §8).

The 3 unique entries of Sigma follow ``Sigma_{k+1} = A_k Sigma_k A_k^T + B_k diag(var_k) B_k^T``
(:func:`lmpcc.control.uncertainty.propagate`) for k < N_prob and are held after, with A_k, B_k the
Jacobians of the body stage map with respect to [v_y, r] and to the force mismatches [dF_yF, dF_yR]
(learned mean in it), in the form ``MPCCParams.sigma_jacobian`` names:

- ``rk4``: of the RK4 step itself;
- ``euler``: A = I + T_s J, B = T_s B_c from the continuous Jacobians J = df_s/ds, B_c = df_s/dd at the stage
  start (plus the stage correction's);
- ``linear_rk4``: RK4 of the linearised system, A = sum_{i<=4} (T_s J)^i / i!,
  B = T_s sum_{i<4} (T_s J)^i / (i+1)! B_c.

With ``MPCCParams.sigma_dynamics = "affine"`` the NLP holds the step's first-order model around the plan
instead, f_Sigma(x, u, S) ~ f_bar + F_x (x - x_bar) + F_u (u - u_bar) + F_S (S - S_bar), whose values
:meth:`SigmaPropagation.parameters` computes from the plan before every solve.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from lmpcc.control.ocp.layout import IDELTA, IFXF, IFXR, IR, IVY, NU, NX, OCPLayout
from lmpcc.control.params import MPCCParams
from lmpcc.control.uncertainty import N_SIGMA, propagate

__all__ = ["SigmaPropagation"]


class SigmaPropagation:
    """The Sigma step of the module docstring (physical units).

    Args:
        dynamics: the stage dynamics (:class:`lmpcc.control.ocp.dynamics.StageDynamics`) whose body step
            and learned door give A_k, B_k and var_k.
        params: MPCC parameters (``sigma_jacobian``, ``n_prob``, solver's ``codegen``).
        layout: the NLP's dimensions.

    Attributes:
        variance_jac: ``(x (10), u (4), p_learned) -> (A (2x2), B (2x2), var (2))``.
        sigma_map: ``(x, u, p_learned, S (3)) -> S_next (3)``.
        sigma_taylor: ``(x, u, p_learned, S) -> (S_next, dS_next/dx, dS_next/du, dS_next/dS)``.
        calls: the mapped, buffered (and with ``codegen`` compiled) Jacobian and Taylor maps of
            :meth:`parameters`, built by :meth:`prepare` or at its first call (None before).
    """

    def __init__(self, dynamics: Any, params: MPCCParams, layout: OCPLayout) -> None:
        self.params = params
        self.layout = layout
        xs_ = ca.SX.sym("x", NX)
        us_ = ca.SX.sym("u", NU)
        pl_ = ca.SX.sym("p_learned", layout.n_lp)
        u3_ = ca.vertcat(xs_[IDELTA], xs_[IFXF], xs_[IFXR])
        d_, var_ = dynamics.learned(xs_[0:6], u3_, pl_)
        ax_ = dynamics.ax(xs_[0:6], u3_, d_)
        A_, B_ = self._jacobians(dynamics, xs_, us_, d_, ax_)
        self.variance_jac = ca.Function(
            "mpcc_sigma_terms", [xs_, us_, pl_], [A_, B_, var_], ["x", "u", "p_learned"], ["A", "B", "var"]
        )
        sig_ = ca.SX.sym("sigma", N_SIGMA)
        sig_next = ca.vertcat(*propagate(A_, B_, sig_, var_))
        self.sigma_map = ca.Function("mpcc_sigma", [xs_, us_, pl_, sig_], [sig_next])
        self.calls: tuple[Any, Any] | None = None
        self.sigma_taylor = ca.Function(
            "mpcc_sigma_taylor",
            [xs_, us_, pl_, sig_],
            [sig_next, ca.jacobian(sig_next, xs_), ca.jacobian(sig_next, us_), ca.jacobian(sig_next, sig_)],
        )

    def _jacobians(self, dynamics: Any, xs_: Any, us_: Any, d_: Any, ax_: Any) -> tuple[Any, Any]:
        """A (2x2), B (2x2) of the stage over s = [v_y, r] and d = [dF_yF, dF_yR] (module docstring)."""
        dd_ = ca.SX.sym("dd", 2)
        d_full = d_ + ca.vertcat(dd_, 0.0)
        sidx = [IVY, IR]
        mode = self.params.sigma_jacobian
        if mode == "rk4":
            xn_d = dynamics.body_step(xs_, us_, d_full, ax_)
            A_ = ca.substitute(ca.jacobian(xn_d[sidx], xs_[sidx]), dd_, ca.DM.zeros(2))
            B_ = ca.substitute(ca.jacobian(xn_d[sidx], dd_), dd_, ca.DM.zeros(2))
            return A_, B_
        # continuous Jacobians at the stage start: J = df_s/ds, Bc = df_s/dd (+ the stage correction)
        f_ = dynamics.augmented_rhs(xs_, us_, d_full, ax_)[sidx]
        J = ca.substitute(ca.jacobian(f_, xs_[sidx]), dd_, ca.DM.zeros(2))
        Bc = ca.substitute(ca.jacobian(f_, dd_), dd_, ca.DM.zeros(2))
        h = self.params.ts
        if mode == "euler":  # A = I + T_s J, B = T_s Bc
            A_, B_ = ca.DM.eye(2) + h * J, h * Bc
        else:  # "linear_rk4"
            hJ = h * J
            hJ2 = ca.mtimes(hJ, hJ)
            hJ3 = ca.mtimes(hJ2, hJ)
            I2 = ca.DM.eye(2)
            A_ = I2 + hJ + hJ2 / 2.0 + hJ3 / 6.0 + ca.mtimes(hJ3, hJ) / 24.0
            B_ = h * ca.mtimes(I2 + hJ / 2.0 + hJ2 / 6.0 + hJ3 / 24.0, Bc)
        dd3 = ca.vertcat(dd_, 0.0)
        corr = ca.jacobian(dynamics.stage_correction(d_ + dd3)[sidx], dd_) if d_ is not None else 0
        B_ = B_ + ca.substitute(corr, dd_, ca.DM.zeros(2)) if d_ is not None else B_
        return A_, B_

    def affine_step(self, x: Any, u: Any, S: Any, ps: Any) -> Any:
        """S_next of the affine Sigma step at x (10), u (4), S (3) with its parameters ps (n_sl):
        [f_bar, vec F_x, vec F_u, vec F_S, x_bar, u_bar, S_bar]."""
        o, n3 = 0, N_SIGMA
        fbar = ps[o : o + n3]
        o += n3
        Fx = ca.reshape(ps[o : o + n3 * NX], n3, NX)
        o += n3 * NX
        Fu = ca.reshape(ps[o : o + n3 * NU], n3, NU)
        o += n3 * NU
        FS = ca.reshape(ps[o : o + n3 * n3], n3, n3)
        o += n3 * n3
        xbar, ubar, sbar = ps[o : o + NX], ps[o + NX : o + NX + NU], ps[o + NX + NU : o + NX + NU + n3]
        return fbar + ca.mtimes(Fx, x - xbar) + ca.mtimes(Fu, u - ubar) + ca.mtimes(FS, S - sbar)

    def _mapped_calls(self, n: int) -> tuple[Any, Any]:
        if self.calls is None:
            maps = (self.variance_jac.map(n), self.sigma_taylor.map(n))
            sp = self.params.solver
            if sp.compiles:  # on the control path every step: compiled with the NLP
                from lmpcc.control.codegen import compile_function

                maps = tuple(compile_function(m, sp.codegen_flags) for m in maps)
            from lmpcc.control.fastcall import BufferedCall

            self.calls = tuple(BufferedCall(m, squeeze=False) for m in maps)
        return self.calls

    def prepare(self) -> None:
        """Build :attr:`calls` now (with codegen: compile them), not at the first :meth:`parameters`."""
        if self.layout.n_sl:
            self._mapped_calls(self.layout.n_prob_sl)

    def parameters(self, X: np.ndarray, U: np.ndarray, p_learned: np.ndarray | None = None) -> np.ndarray | None:
        """(N_prob, n_sl) parameters of the affine Sigma step around the plan X (N+1, nx or 10), U (N, 4):
        Sigma_bar propagated exactly from Sigma_0 = 0 along the plan, and at each stage the value and the
        Jacobians of f_Sigma there (None without the affine Sigma step)."""
        if not self.layout.n_sl:
            return None
        X = np.asarray(X, dtype=float)
        n = self.layout.n_prob_sl
        pl = np.zeros((n, self.layout.n_lp)) if p_learned is None else np.asarray(p_learned, dtype=float)[:n]
        jac_map, taylor_map = self._mapped_calls(n)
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
