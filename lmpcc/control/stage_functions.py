"""The NLP's derivatives evaluated stage by stage: one small compiled function per kind of stage, mapped
over the stages of that kind.

An OCP's NLP is a sum of stage costs l_k(z_k, p_k) and a stack of stage rows g_k(z_k, x_{k+1}, p_k), with
z_k = [x_k, u_k, s_k] the stage's own variables, p_k the parameters it reads and x_{k+1} entering only the
dynamics gap, linearly. So

- the gradient of f and the Jacobian of g are the stage gradients and Jacobians placed at the stage's
  columns (x_{k+1} gets contributions from stages k and k+1);
- the Hessian of the Lagrangian f + lambda^T g is block diagonal, block k = the Hessian of
  l_k + lambda_k^T g_k with respect to z_k (checked when the stages are built).

Why not one function of the whole NLP: its compiled code is as long as the horizon. The exact Hessian of
the L-MPCC's NLP is several MB of machine code that leaves the processor's caches between two calls, while
one stage function mapped over the stages is a few per cent of it and stays in them. The stages of a
horizon come in a few kinds (the first stage with its initial condition, the stages that propagate Sigma,
those that hold it, the terminal stage); stages whose functions give identical values on a common random
input are one kind, evaluated by one function.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["StageDerivatives", "StageProblem"]


@dataclass(frozen=True)
class StageProblem:
    """Stage k of an NLP written on its own symbols.

    Attributes:
        k: stage index.
        z: SX symbols of the stage's own variables (``w[w_index]``).
        x_next: SX symbols of the next state (``w[next_index]``; 0 rows at the terminal stage).
        p: SX symbols of the parameters the stage reads (``P[p_index]``).
        f: the stage cost (SX scalar in z, p).
        g: the stage's constraint rows (SX in z, x_next, p; the NLP's rows ``g_index``).
        w_index, next_index, p_index, g_index: positions in the NLP's w, P and g.
    """

    k: int
    z: Any
    x_next: Any
    p: Any
    f: Any
    g: Any
    w_index: np.ndarray
    next_index: np.ndarray
    p_index: np.ndarray
    g_index: np.ndarray


def _lookup(sp: ca.Sparsity, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Positions of the entries (rows, cols) in the nonzero vector of the pattern ``sp``."""
    colind = np.asarray(sp.colind(), dtype=np.int64)
    row = np.asarray(sp.row(), dtype=np.int64)
    pos = np.empty(rows.size, dtype=np.int64)
    for i, (r, c) in enumerate(zip(rows.tolist(), cols.tolist())):
        lo, hi = colind[c], colind[c + 1]
        j = lo + int(np.searchsorted(row[lo:hi], r))
        if j >= hi or row[j] != r:
            raise ValueError(f"StageDerivatives: stage Jacobian entry ({r}, {c}) is not in the NLP's Jacobian pattern")
        pos[i] = j
    return pos


def _gather(parts: list[Any], positions: list[np.ndarray], n: int) -> Any:
    """The length-n vector whose entry positions[i][j] is parts[i][j] (MX; entries no part covers are 0)."""
    allv = ca.vertcat(*parts, ca.MX(1, 1))  # the last entry: a zero for the uncovered positions
    src = np.full(n, int(allv.shape[0]) - 1, dtype=np.int64)
    o = 0
    for pos in positions:
        src[pos] = o + np.arange(pos.size)
        o += pos.size
    return allv[src.tolist()]


class _Kind:
    """The stages of one kind (module docstring): their positions in w, P and g and the representative's
    SX functions (``fg``, ``jac_fg``, ``hess``), mapped over the kind's stages."""

    def __init__(self, stages: list[StageProblem], rep: StageProblem) -> None:
        nb = len(stages)
        self.k = [s.k for s in stages]
        v = ca.vertcat(rep.z, rep.x_next)
        self.nz, self.nv, self.np, self.ng = int(rep.z.shape[0]), int(v.shape[0]), int(rep.p.shape[0]), int(rep.g.shape[0])
        lam_f, lam = ca.SX.sym("lam_f"), ca.SX.sym("lam", self.ng)
        lag = lam_f * rep.f + ca.dot(lam, rep.g)
        # x_{k+1} must enter linearly: then the stage's Hessian block is z_k x z_k only
        if rep.x_next.shape[0] and ca.jacobian_sparsity(ca.gradient(lag, rep.x_next), v).nnz():
            raise ValueError(f"StageDerivatives: stage {rep.k} is not linear in its next state; no block-diagonal Hessian")
        jac = ca.jacobian(rep.g, v)
        self.jac_sparsity = jac.sparsity()
        hess = ca.hessian(lag, rep.z)[0]
        self.hess_sparsity = hess.sparsity()
        """Structural pattern of the stage's Hessian block (every row's curvature counted)."""
        tag = f"k{rep.k}"
        fns = {
            "fg": ca.Function(f"stage_fg_{tag}", [v, rep.p], [rep.f, rep.g]),
            "jac_fg": ca.Function(f"stage_jac_fg_{tag}", [v, rep.p], [rep.f, ca.gradient(rep.f, v), rep.g, jac.nz[:]]),
            "hess": ca.Function(f"stage_hess_{tag}", [rep.z, rep.p, lam_f, lam], [ca.vec(ca.densify(hess))]),
        }
        self.fn = {name: fn if nb == 1 else fn.map(nb) for name, fn in fns.items()}
        self.v_index = np.stack([np.concatenate([s.w_index, s.next_index]) for s in stages]).astype(np.int64)
        self.p_index = np.stack([s.p_index for s in stages]).astype(np.int64)
        self.g_index = np.stack([s.g_index for s in stages]).astype(np.int64)

    def inputs(self, w: Any, p: Any) -> tuple[Any, Any]:
        """The kind's stage variables (nv, nb) and parameters (np, nb) gathered from the NLP's w and P (MX)."""
        nb = len(self.k)
        return (ca.reshape(w[self.v_index.reshape(-1).tolist()], self.nv, nb),
                ca.reshape(p[self.p_index.reshape(-1).tolist()], self.np, nb))


class StageDerivatives:
    """f, its gradient, g, the nonzeros of its Jacobian (in the pattern ``jac_sparsity``) and the nonzeros of
    the block-diagonal Hessian of the Lagrangian (one dense block per stage's z, column-major, one after the
    other), evaluated per kind of stage (module docstring): the three functions of the whole NLP that
    :class:`lmpcc.control.sqp.StageSQP` calls, each one CasADi function that gathers the stages' inputs,
    calls the kinds' mapped functions and places their outputs.

    Args:
        stages: every stage of the NLP (:class:`StageProblem`), in order.
        n_w, n_p, n_g: sizes of the NLP's w, P and g.
        jac_sparsity: the NLP's Jacobian pattern (the QP's).
        curvature: optional mask of the rows of g whose curvature enters the Hessian (None: all).

    Attributes:
        hess_sparsity: the structural pattern inside the Hessian's dense blocks.
        jac_fg: ``(w, p) -> (f, grad f, g, Jacobian nonzeros)``.
        hess: ``(w, p, lam_f, lam_g) -> Hessian nonzeros`` of lam_f f + (lam_g masked)^T g.
        fg: ``(w, p) -> (f, g)``.
        kinds: the stage kinds found (each with its stage indices ``k``).
    """

    def __init__(self, stages: list[StageProblem], n_w: int, n_p: int, n_g: int, jac_sparsity: ca.Sparsity,
                 curvature: np.ndarray | None = None) -> None:
        if not stages:
            raise ValueError("StageDerivatives: stages is empty")
        if [s.k for s in stages] != list(range(len(stages))):
            raise ValueError("StageDerivatives: stages must be given in order 0, 1, ..., N")
        covered = np.sort(np.concatenate([s.w_index for s in stages]))
        if covered.size != n_w or np.any(covered != np.arange(n_w)):
            raise ValueError(f"StageDerivatives: the stages' variables do not partition the NLP's {n_w} variables")
        rows = np.sort(np.concatenate([s.g_index for s in stages]))
        if rows.size != n_g or np.any(rows != np.arange(n_g)):
            raise ValueError(f"StageDerivatives: the stages' rows do not partition the NLP's {n_g} rows")
        self.jac_sparsity = jac_sparsity
        sizes = np.array([int(s.z.shape[0]) for s in stages])
        offsets = np.concatenate([[0], np.cumsum(sizes * sizes)])
        self.n_hess = int(offsets[-1])
        found: list[tuple[StageProblem, list[StageProblem], tuple[np.ndarray, ...]]] = []
        for s in stages:
            fp = self._fingerprint(s)
            for _, members, rep_fp in found:
                if len(rep_fp) == len(fp) and all(a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
                                                  for a, b in zip(rep_fp, fp)):
                    members.append(s)
                    break
            else:
                found.append((s, [s], fp))
        self.kinds = [_Kind(members, rep) for rep, members, _ in found]
        kind_of = {k: kd for kd in self.kinds for k in kd.k}
        self.hess_sparsity = ca.diagcat(*[kind_of[s.k].hess_sparsity for s in stages])
        """Structural pattern of the block-diagonal Hessian (its dense storage: ``n_hess`` nonzeros)."""

        w, p = ca.MX.sym("w", n_w), ca.MX.sym("p", n_p)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_g)
        lam_c = lam_g if curvature is None else lam_g * ca.DM(np.asarray(curvature, float))
        f = 0
        parts: dict[str, list[Any]] = {"g": [], "gz": [], "gn": [], "j": [], "h": []}
        pos: dict[str, list[np.ndarray]] = {k: [] for k in parts}
        for kd in self.kinds:
            V, P = kd.inputs(w, p)
            fk, gfk, gk, jk = kd.fn["jac_fg"](V, P)
            f = f + ca.sum2(fk)
            parts["g"].append(ca.vec(gk))
            pos["g"].append(kd.g_index.reshape(-1))
            # the gradient: the z part (the z partition w) and the x_{k+1} part (the next states partition
            # the states of stages 1..N), placed separately and added
            parts["gz"].append(ca.vec(gfk[: kd.nz, :]))
            pos["gz"].append(kd.v_index[:, : kd.nz].reshape(-1))
            if kd.nv > kd.nz:
                parts["gn"].append(ca.vec(gfk[kd.nz :, :]))
                pos["gn"].append(kd.v_index[:, kd.nz :].reshape(-1))
            jr, jc = (np.asarray(a, np.int64) for a in kd.jac_sparsity.get_triplet())
            parts["j"].append(ca.vec(jk))
            pos["j"].append(np.concatenate([_lookup(jac_sparsity, gi[jr], vi[jc]) for gi, vi in zip(kd.g_index, kd.v_index)]))
            lk = ca.reshape(lam_c[kd.g_index.reshape(-1).tolist()], kd.ng, len(kd.k))
            parts["h"].append(ca.vec(kd.fn["hess"](V[: kd.nz, :], P, ca.repmat(lam_f, 1, len(kd.k)), lk)))
            pos["h"].append(np.concatenate([offsets[k] + np.arange(kd.nz * kd.nz) for k in kd.k]))
        g = _gather(parts["g"], pos["g"], n_g)
        gf = _gather(parts["gz"], pos["gz"], n_w) + _gather(parts["gn"], pos["gn"], n_w)
        jnz = _gather(parts["j"], pos["j"], int(jac_sparsity.nnz()))
        hnz = _gather(parts["h"], pos["h"], self.n_hess)
        self.jac_fg = ca.Function("sqp_jac_fg", [w, p], [f, gf, g, jnz], ["w", "p"], ["f", "grad_f", "g", "jac_g_nz"])
        self.hess = ca.Function("sqp_hess", [w, p, lam_f, lam_g], [hnz], ["w", "p", "lam_f", "lam_g"], ["hess_nz"])
        fg_f, fg_g = 0, []
        for kd in self.kinds:
            fk, gk = kd.fn["fg"](*kd.inputs(w, p))
            fg_f = fg_f + ca.sum2(fk)
            fg_g.append(ca.vec(gk))
        self.fg = ca.Function("sqp_fg", [w, p], [fg_f, _gather(fg_g, pos["g"], n_g)], ["w", "p"], ["f", "g"])

    @staticmethod
    def _fingerprint(s: StageProblem) -> tuple[np.ndarray, ...]:
        """Sizes, and the values of f and g at two random inputs that are the same for stages of equal sizes
        (equal values: the same function, up to a coincidence of measure zero). Two scales, so that a
        branch (``if_else``, ``fmax``) taken alike at small inputs cannot hide a difference."""
        v = ca.vertcat(s.z, s.x_next)
        nv, npar = int(v.shape[0]), int(s.p.shape[0])
        fn = ca.Function("fingerprint", [v, s.p], [s.f, s.g])
        rng = np.random.default_rng([nv, npar])
        out = [np.array([nv, npar, s.g.shape[0]])]
        for scale in (0.3, 3.0):
            f, g = fn(scale * rng.standard_normal(nv), scale * rng.standard_normal(npar))
            out += [np.asarray(f, float).ravel(), np.asarray(g, float).ravel()]
        return tuple(out)
