"""A real-time SQP on the OCP's stage structure: stage-wise convexified exact Hessian, HPIPM, l1 merit.

CasADi's ``sqpmethod`` makes the Hessian of the Lagrangian positive definite by adding one multiple of the
identity to the whole matrix, sized from its Gershgorin bound. When the soft obstacle and road-edge
constraints carry large multipliers (a plan that cannot meet them), the multiplier-weighted curvature of
the dynamics makes a few stage blocks strongly indefinite, and the shift then damps *every* direction: the
QP step becomes a short gradient step and the real-time iteration stops improving its plan for many
steps.

:class:`StageSQP` convexifies block by block instead. The Lagrangian of an OCP whose stages are coupled
only through the dynamics gap has a block-diagonal Hessian, one dense block per stage ``[x_k, u_k, s_k]``
and one for ``x_N``. A block whose Gershgorin bound is above ``-shift_limit`` is shifted by that bound
(cheap, and tiny where the block is nearly positive); any other block is eigen-decomposed and its
eigenvalues clipped at ``margin`` (``"stage-clip"``) or mirrored (``"stage-reflect"``, |lambda|, at least
``margin``). Each iteration then solves the QP

    min_d 1/2 d^T H d + grad_f^T d   s.t.  lbg - g <= J d <= ubg - g,  lbw - w <= d <= ubw - w

with HPIPM and takes the step with an Armijo backtracking line search on the l1 merit function
phi(w) = f(w) + mu |viol(g(w))|_1, mu >= 1.1 max |lambda_QP| (from 0 at each call). Multipliers move with
the step: lambda += alpha (lambda_QP - lambda). At the iteration limit, an iterate that left the acceptable
violation is replaced by the latest one within it (``keep_pr``).

f, g and their derivatives come from :mod:`lmpcc.control.stage_functions` (one compiled function per kind
of stage, mapped over the horizon) or from functions of the whole NLP. Only the variables of a block that
are coupled to others (structurally) enter its eigen-decomposition; the others (the MPCC's slacks and
Sigma states) are 1 x 1 blocks.

It stops when the constraint violation is below ``tol_pr`` and the dual infeasibility
|grad_f + J^T lambda_g + lambda_x|_inf below ``tol_du`` (after ``min_iter`` iterations), or at ``max_iter``
with status ``"Maximum_Iterations_Exceeded"`` -- the statuses and statistics of ``sqpmethod``, so that
:class:`lmpcc.control.solvers.NLPSolver` treats both alike -- or, given a deadline, before an iteration
predicted to end after it (``"Time_Budget_Exceeded"``, ``SolverParams.time_budget``).
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from lmpcc.control.fastcall import BufferedCall

__all__ = ["CONVEXIFY", "StageSQP"]

CONVEXIFY = ("stage-clip", "stage-reflect")
"""Stage-wise convexification strategies of :class:`StageSQP`."""


class StageSQP:
    """The SQP of the module docstring for an NLP with the OCP block structure ``structure``.

    Args:
        nlp: ``{"x", "p", "f", "g"}`` SX expressions, variables ordered stage by stage.
        hessian: the SX Hessian of the Lagrangian in (x, p, lam_f, lam_g) (the solver's masked one); unused
            with ``derivatives``.
        lam_f, lam_g: its multiplier symbols.
        lbg, ubg: constraint bounds.
        structure: ``{"N", "nx", "nu", "ng"}`` per stage (as HPIPM takes it); the stage blocks of the
            Hessian are ``nx[k] + nu[k]`` wide.
        convexify: ``"stage-clip"`` or ``"stage-reflect"``.
        margin: smallest eigenvalue after convexification (scaled units).
        shift_limit: blocks with a Gershgorin bound above ``-shift_limit`` are shifted, not decomposed.
        qp_options: HPIPM options (``{"mode", "iter_max", ...}``).
        max_iter, min_iter, tol_pr, tol_du: iteration limits and stopping tolerances.
        max_ls: line-search halvings per iteration; the trial step with the lowest merit is taken when
            none is accepted.
        reset_penalty: start every call with mu = 0 (mu then grows with the QP multipliers within the call);
            kept across calls, mu only grows, and the merit then rejects most full steps.
        keep_pr: at the iteration limit, when the last iterate violates the constraints by more than this
            (inf-norm) and an earlier one did not, the latest such earlier iterate is returned (the solver's
            acceptance threshold, ``SolverParams.sqp_max_infeasibility``).
        compile: a function ``ca.Function -> ca.Function`` (e.g. compiled C) applied to the derivative
            functions; None evaluates them in CasADi's virtual machine.
        derivatives: f, g and their derivatives evaluated stage by stage
            (:class:`lmpcc.control.stage_functions.StageDerivatives`: its functions ``jac_fg``, ``hess``,
            ``fg``, ``jac_sparsity`` and ``n_hess``); None: functions of the whole NLP from ``nlp`` and
            ``hessian``.
    """

    def __init__(
        self,
        nlp: dict[str, Any],
        hessian: Any,
        lam_f: Any,
        lam_g: Any,
        lbg: np.ndarray,
        ubg: np.ndarray,
        structure: dict[str, Any],
        *,
        convexify: str = "stage-reflect",
        margin: float = 1e-4,
        shift_limit: float = 1e-2,
        qp_options: dict[str, Any] | None = None,
        max_iter: int = 3,
        min_iter: int = 1,
        tol_pr: float = 1e-6,
        tol_du: float = 1e-6,
        max_ls: int = 4,
        compile: Any = None,
        reset_penalty: bool = True,
        keep_pr: float = np.inf,
        derivatives: Any = None,
    ) -> None:
        if convexify not in CONVEXIFY:
            raise ValueError(f"StageSQP: convexify = {convexify!r} is invalid: allowed {', '.join(CONVEXIFY)}")
        n = int(nlp["x"].shape[0])
        sizes = [int(a) + int(b) for a, b in zip(structure["nx"], structure["nu"])]
        if sum(sizes) != n:
            raise ValueError(f"StageSQP: structure blocks sum to {sum(sizes)} variables, the NLP has {n}")
        self.n, self.sizes = n, sizes
        self.lbg, self.ubg = np.asarray(lbg, float), np.asarray(ubg, float)
        self.convexify, self.margin, self.shift_limit = convexify, float(margin), float(shift_limit)
        self.max_iter, self.min_iter = int(max_iter), int(min_iter)
        self.tol_pr, self.tol_du, self.max_ls = float(tol_pr), float(tol_du), int(max_ls)
        self.reset_penalty = bool(reset_penalty)
        self.keep_pr = float(keep_pr)
        block_sp = ca.diagcat(*[ca.Sparsity.dense(s, s) for s in sizes])
        compile = compile or (lambda fn: fn)
        if derivatives is None:
            self.derivatives = _WholeNLP.of_nlp(nlp, hessian, lam_f, lam_g, block_sp, compile)
        else:
            if derivatives.n_hess != block_sp.nnz():
                raise ValueError(f"StageSQP: derivatives give {derivatives.n_hess} Hessian nonzeros, the blocks have {block_sp.nnz()}")
            self.derivatives = _WholeNLP(derivatives.jac_fg, derivatives.hess, derivatives.fg,
                                         derivatives.jac_sparsity, derivatives.n_hess, compile, derivatives.hess_sparsity)
        jac_sp = self.derivatives.jac_sparsity
        rows, cols = jac_sp.get_triplet()
        self._jrows, self._jcols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        # the block-diagonal pattern stores each block's n_b^2 entries contiguously (column-major)
        offsets = np.concatenate([[0], np.cumsum([s * s for s in sizes])])
        # runs of equal consecutive block sizes: (first nonzero, number of blocks, block size, the variables
        # coupled to others in any block of the run). The others' rows hold at most their diagonal entry, so
        # they are their own 1 x 1 blocks and only the coupled part needs an eigen-decomposition (the
        # MPCC's slacks and Sigma states: 14 of 22 variables coupled, about a quarter of the work).
        coupled = _coupled_variables(self.derivatives.hess_sparsity, sizes)
        self._groups: list[tuple[int, int, int, np.ndarray]] = []
        for b, s in enumerate(sizes):
            if self._groups and self._groups[-1][2] == s:
                lo, nb, _, c = self._groups[-1]
                self._groups[-1] = (lo, nb + 1, s, c | coupled[b])
            else:
                self._groups.append((int(offsets[b]), 1, s, coupled[b]))
        self._groups = [(lo, nb, s, np.flatnonzero(c), np.flatnonzero(~c)) for lo, nb, s, c in self._groups]
        opts = {"error_on_fail": False, **{k: structure[k] for k in ("N", "nx", "nu", "ng")},
                "hpipm": dict(qp_options or {})}
        self.qp = ca.conic("sqp_qp", "hpipm", {"h": block_sp, "a": jac_sp}, opts)
        self._qp = BufferedCall(self.qp, nonzeros=True, rebind=True)
        self._qp_in = list(self.qp.name_in())
        self._mu = 0.0
        self._t_iter = 0.0
        self._stats: dict[str, Any] = {}

    # ------------------------------------------------------------------------------------------------
    def _convexified(self, hnz: np.ndarray) -> tuple[np.ndarray, int]:
        """The Hessian nonzeros with every stage block made positive definite (module docstring), and the
        number of blocks that needed an eigen-decomposition. The N equal stage blocks are handled as one
        (N, n, n) array (one vectorised eigen-decomposition instead of a Python loop over the blocks)."""
        out = hnz  # the derivatives' fresh array, convexified in place
        decomposed = 0
        for lo, nb, s, ci, di in self._groups:
            B = out[lo : lo + nb * s * s].reshape(nb, s, s)  # a view: column- or row-major alike (symmetric)
            d = np.diagonal(B, axis1=1, axis2=2)
            gersh = d - (np.abs(B).sum(axis=2) - np.abs(d))
            low = gersh.min(axis=1)
            shift = (low < self.margin) & (low >= -self.shift_limit)
            if shift.any():
                idx = np.flatnonzero(shift)
                B[idx[:, None], np.arange(s), np.arange(s)] += (self.margin - low[idx])[:, None]
            dec = np.flatnonzero(low < -self.shift_limit)
            if dec.size:
                sub = B[dec[:, None, None], ci[None, :, None], ci[None, None, :]]
                ev, V = np.linalg.eigh(0.5 * (sub + sub.transpose(0, 2, 1)))
                ev = self._corrected(ev)
                B[dec[:, None, None], ci[None, :, None], ci[None, None, :]] = (V * ev[:, None, :]) @ V.transpose(0, 2, 1)
                if di.size:
                    B[dec[:, None], di[None, :], di[None, :]] = self._corrected(B[dec[:, None], di[None, :], di[None, :]])
                decomposed += int(dec.size)
        return out, decomposed

    def _corrected(self, ev: np.ndarray) -> np.ndarray:
        """Eigenvalues clipped at (``stage-clip``) or mirrored to at least (``stage-reflect``) the margin."""
        return np.maximum(ev, self.margin) if self.convexify == "stage-clip" else np.maximum(np.abs(ev), self.margin)

    def _violation(self, g: np.ndarray) -> np.ndarray:
        return np.maximum(self.lbg - g, 0.0) + np.maximum(g - self.ubg, 0.0)

    def __call__(self, x0: np.ndarray, p: np.ndarray, lbx: np.ndarray, ubx: np.ndarray,
                 lam_x0: np.ndarray | None = None, lam_g0: np.ndarray | None = None,
                 deadline: float | None = None) -> dict[str, np.ndarray]:
        """Iterate from ``x0`` (and multipliers); the ``nlpsol`` outputs ``x, f, g, lam_x, lam_g``.
        ``deadline`` (``time.perf_counter()`` seconds): after ``min_iter`` iterations, start no iteration
        predicted to end after it (the prediction: the mean iteration of this call, or
        :attr:`iteration_time`); the call then ends with status ``"Time_Budget_Exceeded"``. :meth:`stats`
        describes the call."""
        lbx, ubx = np.asarray(lbx, float).reshape(-1), np.asarray(ubx, float).reshape(-1)
        w = np.clip(np.asarray(x0, float).reshape(-1), lbx, ubx)
        p = np.asarray(p, float).reshape(-1)
        lam_g = np.zeros(self.lbg.size) if lam_g0 is None else np.asarray(lam_g0, float).reshape(-1)
        lam_x = np.zeros(self.n) if lam_x0 is None else np.asarray(lam_x0, float).reshape(-1)
        status, it, n_qp, n_ls, n_dec = "Maximum_Iterations_Exceeded", 0, 0, 0, 0
        if self.reset_penalty:
            self._mu = 0.0
        trace: list[dict[str, float]] = []
        t_hess = t_qp = 0.0
        t_start = time.perf_counter()
        kept: tuple[Any, ...] | None = None
        while True:
            f, gf, g, jnz = self.derivatives.jac(w, p)
            viol = self._violation(g)
            inf_pr = max(float(viol.max(initial=0.0)), float(np.max(np.maximum(lbx - w, 0) + np.maximum(w - ubx, 0), initial=0.0)))
            grad_l = gf + np.bincount(self._jcols, weights=jnz * lam_g[self._jrows], minlength=self.n) + lam_x
            inf_du = float(np.abs(grad_l).max(initial=0.0))
            trace.append({"f": f, "inf_pr": inf_pr, "inf_du": inf_du})
            if not (np.isfinite(f) and np.isfinite(inf_pr)):
                status = "Non_Finite_Values"
                break
            if inf_pr <= self.keep_pr:  # w, g and the multipliers are new arrays at every iteration
                kept = (w, f, g, lam_x, lam_g, inf_pr, inf_du, it)
            if it >= self.min_iter and inf_pr <= self.tol_pr and inf_du <= self.tol_du:
                status = "Solve_Succeeded"
                break
            if it >= self.max_iter:
                status = "Maximum_Iterations_Exceeded"
                break
            t0 = time.perf_counter()
            if deadline is not None and it >= self.min_iter and t0 + (self._t_iter if it == 0 else (t0 - t_start) / it) > deadline:
                status = "Time_Budget_Exceeded"
                break
            d, lam_a_qp, lam_x_qp, info = self._qp_step(w, p, lam_g, gf, g, jnz, lbx, ubx)
            n_dec += info["blocks"]
            n_qp += 1
            t_hess += info["t_hessian"]
            t_qp += info["t_qp"]
            if not np.all(np.isfinite(d)):
                status = "QP_Failed"
                break
            # l1 merit: the penalty must exceed the QP's multipliers for d to be a descent direction
            self._mu = max(self._mu, 1.1 * float(np.abs(lam_a_qp).max(initial=0.0)))
            alpha, trials = self._line_search(w, d, p, f, gf, viol)
            n_ls += trials
            trace[-1].update({"step": float(np.abs(d).max(initial=0.0)), "alpha": alpha, "qp_iter": info["qp_iter"],
                              "t_qp": info["t_qp"], "t_hessian": info["t_hessian"]})
            w = np.clip(w + alpha * d, lbx, ubx)
            lam_g = lam_g + alpha * (lam_a_qp - lam_g)
            lam_x = lam_x + alpha * (lam_x_qp - lam_x)
            it += 1
        returned = it
        if it:  # the running mean iteration time, the prediction for the first iteration of a later call
            self._t_iter = 0.8 * self._t_iter + 0.2 * (time.perf_counter() - t_start) / it if self._t_iter else (time.perf_counter() - t_start) / it
        if status in ("Maximum_Iterations_Exceeded", "Time_Budget_Exceeded") and inf_pr > self.keep_pr and kept is not None:
            # the last step left the acceptable region: the latest iterate inside it is the usable plan
            w, f, g, lam_x, lam_g, inf_pr, inf_du, returned = kept
        self._stats = {
            "iter_count": it, "returned_iterate": returned, "return_status": status, "success": status == "Solve_Succeeded",
            "n_call_QP": n_qp, "n_call_linesearch": n_ls, "blocks_decomposed": n_dec,
            "inf_pr": inf_pr, "inf_du": inf_du, "merit_penalty": self._mu, "iterations": trace,
            "t_wall_hessian": t_hess, "t_wall_QP": t_qp,
        }
        return {"x": w, "f": np.array([f]), "g": g, "lam_x": lam_x, "lam_g": lam_g, "lam_p": np.zeros(p.size)}

    def _qp_step(self, w: np.ndarray, p: np.ndarray, lam_g: np.ndarray, gf: np.ndarray, g: np.ndarray,
                 jnz: np.ndarray, lbx: np.ndarray, ubx: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """The QP's step d and multipliers at w with the convexified Hessian, and ``blocks`` (decomposed),
        ``qp_iter``, ``t_hessian``, ``t_qp`` [s]."""
        t0 = time.perf_counter()
        hnz, dec = self._convexified(self.derivatives.hess(w, p, lam_g))
        t1 = time.perf_counter()
        args = {"h": hnz, "g": gf, "a": jnz, "lba": self.lbg - g, "uba": self.ubg - g,
                "lbx": lbx - w, "ubx": ubx - w}
        d, _, lam_a_qp, lam_x_qp = self._qp(*(args.get(k) for k in self._qp_in))
        dt_qp = time.perf_counter() - t1
        qp_iter = int(self._qp.stats().get("iter_count", -1))
        return d, lam_a_qp, lam_x_qp, {"blocks": dec, "qp_iter": qp_iter, "t_hessian": t1 - t0, "t_qp": dt_qp}

    def _line_search(self, w: np.ndarray, d: np.ndarray, p: np.ndarray, f: float, gf: np.ndarray,
                     viol: np.ndarray) -> tuple[float, int]:
        """(step length, trials) of the backtracking (Armijo) search on the l1 merit f + mu |viol|_1."""
        v1 = float(viol.sum())
        phi0 = f + self._mu * v1
        slope = float(gf @ d) - self._mu * v1
        alpha, best, trials = 1.0, (np.inf, 1.0), 0
        for _ in range(self.max_ls + 1):
            f1, g1 = self.derivatives.fg(w + alpha * d, p)
            trials += 1
            phi1 = f1 + self._mu * float(self._violation(g1).sum())
            if phi1 <= phi0 + 1e-4 * alpha * min(slope, 0.0):
                best = (phi1, alpha)
                break
            best = min(best, (phi1, alpha))
            alpha *= 0.5
        # no trial accepted: the one with the lowest merit (the step is still a descent direction of the
        # QP model; the next iteration or step continues from there)
        return best[1], trials

    def reset(self) -> None:
        """Forget what earlier calls left (the merit penalty, the mean iteration time): a new closed loop
        on the same solver starts as on a new one."""
        self._mu = 0.0
        self._t_iter = 0.0

    @property
    def iteration_time(self) -> float:
        """Running mean wall time of one iteration over the previous calls [s] (0 before the first)."""
        return self._t_iter

    def stats(self) -> dict[str, Any]:
        """Statistics of the last call (``sqpmethod``'s keys ``iter_count``, ``return_status``, ``success``,
        plus the QP and line-search counts, the blocks eigen-decomposed, the wall time of the Hessian with
        its convexification and of the QPs [s], and per iteration f, inf_pr, inf_du, |d|, the step, HPIPM's
        iterations and the QP's and the Hessian's wall times [s])."""
        return dict(self._stats)


def _coupled_variables(sp: ca.Sparsity, sizes: list[int]) -> list[np.ndarray]:
    """Per diagonal block of the block-diagonal pattern ``sp``: which of its variables have an off-diagonal
    structural nonzero."""
    rows, cols = (np.asarray(a, np.int64) for a in sp.get_triplet())
    off = rows != cols
    hit = np.zeros(sum(sizes), dtype=bool)
    hit[rows[off]] = True
    edges = np.concatenate([[0], np.cumsum(sizes)])
    return [hit[edges[b] : edges[b + 1]] for b in range(len(sizes))]


class _WholeNLP:
    """f, g and their derivatives as three CasADi functions (of the whole NLP, or
    :class:`lmpcc.control.stage_functions.StageDerivatives`'), called on numpy arrays."""

    def __init__(self, jac_fg: ca.Function, hess: ca.Function, fg: ca.Function, jac_sparsity: ca.Sparsity,
                 n_hess: int, compile: Any, hess_sparsity: ca.Sparsity) -> None:
        self.jac_sparsity, self.n_hess, self.hess_sparsity = jac_sparsity, int(n_hess), hess_sparsity
        self._hess = BufferedCall(compile(hess), nonzeros=True)
        self._jac = BufferedCall(compile(jac_fg), nonzeros=True)
        self._fg = BufferedCall(compile(fg))

    @classmethod
    def of_nlp(cls, nlp: dict[str, Any], hessian: Any, lam_f: Any, lam_g: Any, block_sp: ca.Sparsity,
               compile: Any) -> _WholeNLP:
        """The functions of the whole NLP, with the SX Hessian ``hessian`` projected on the blocks."""
        w, par, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        jac = ca.jacobian(g, w)
        hess_fn = ca.Function("sqp_hess", [w, par, lam_f, lam_g], [ca.project(ca.SX(hessian), block_sp)])
        jac_fn = ca.Function("sqp_jac_fg", [w, par], [f, ca.gradient(f, w), g, jac])
        return cls(jac_fn, hess_fn, ca.Function("sqp_fg", [w, par], [f, g]), jac.sparsity(), block_sp.nnz(), compile,
                   ca.project(ca.SX(hessian), block_sp).sparsity().intersect(block_sp))

    def jac(self, w: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        f, gf, g, jnz = self._jac(w, p)
        return float(np.asarray(f).reshape(-1)[0]), gf, g, jnz

    def hess(self, w: np.ndarray, p: np.ndarray, lam_g: np.ndarray) -> np.ndarray:
        return self._hess(w, p, 1.0, lam_g)[0]

    def fg(self, w: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
        f, g = self._fg(w, p)
        return float(np.asarray(f).reshape(-1)[0]), g
