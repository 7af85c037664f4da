"""Dimensions and layout of the MPCC's NLP: the stage variables, their scaling, the parameter vector.

Stage variables (vehicle-mpcc.md §1, §8):

    x = [X, Y, psi, v_x, v_y, r, theta, delta, F_x,F, F_x,R (, S_vv, S_vr, S_rr)]     (10, or 13 with Sigma)
    u = [delta_dot, F_x,F_dot, F_x,R_dot, v_theta]                                   (4)
    s = slacks of the soft constraints at x_k (>= 0)                                 (ns)

Decision variables ``w = [x_0, u_0, s_0, ..., x_{N-1}, u_{N-1}, s_{N-1}, x_N]`` in scaled units (forces in
kN, force rates in 10 kN/s, Sigma in 1e-2 units: physical = scale * scaled). The parameter vector P holds,
in this order, x_0, v_ref, the weights (:data:`WEIGHT_NAMES`), the obstacle slots, the edge slots of every
stage, the local path model of every stage, the learned hook's p_k of every stage and the affine Sigma
step's parameters of the first N_prob stages (:attr:`OCPLayout.p_slices`).
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import numpy as np

from lmpcc.control import costs
from lmpcc.control.params import MPCCParams, MPCCWeights
from lmpcc.control.path import LOCAL_FIELDS
from lmpcc.control.uncertainty import N_SIGMA, SIGMA_NAMES

__all__ = [
    "INPUT_NAMES",
    "NU",
    "NX",
    "STATE_NAMES",
    "WEIGHT_NAMES",
    "OCPLayout",
]

STATE_NAMES = ("X", "Y", "psi", "vx", "vy", "r", "theta", "delta", "fx_front", "fx_rear")
INPUT_NAMES = ("delta_dot", "fx_front_dot", "fx_rear_dot", "v_theta")
IX, IY, IPSI, IVX, IVY, IR, ITHETA, IDELTA, IFXF, IFXR = range(10)
IDDELTA, IDFXF, IDFXR, IVTHETA = range(4)
NX, NU = 10, 4
"""Body + path + actuator states (the Sigma states, when present, follow at NX..NX+2)."""
WEIGHT_NAMES = tuple(f.name for f in fields(MPCCWeights))
"""Weight names in the order of the NLP's weight parameters (the fields of :class:`MPCCWeights`)."""

_X_SCALE = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1e3, 1e3])
_SIGMA_SCALE = 1e-2
_U_SCALE = np.array([1.0, 1e4, 1e4, 1.0])


class OCPLayout:
    """Sizes, index maps, scaling and parameter layout of the MPCC's NLP (module docstring).

    Args:
        params: horizon, slots and options.
        n_lp: length of the learned hook's per-stage parameter vector (0 without one).
        has_sigma: the stages carry the Sigma states (a learned variance and N_prob > 0).

    Attributes:
        N, ts: horizon and stage length [s]; ``nx`` (10 or 13), ``ns`` (slacks per stage) and their parts
        ``n_obs``, ``n_es`` (edge slacks), ``n_fc`` (friction-circle slacks); ``n_edge`` edge slots;
        ``n_lp``; ``n_sl`` (parameters of a stage's affine Sigma step) for the first ``n_prob_sl`` stages;
        ``state_names``; ``x_scale``, ``u_scale``; ``p_slices`` (name -> slice of P) and ``n_p``.
    """

    def __init__(self, params: MPCCParams, n_lp: int, has_sigma: bool) -> None:
        self.params = params
        self.N = params.horizon
        self.ts = params.ts
        self.n_obs = params.max_obstacles
        self.n_edge = params.max_edges
        self.n_fc = 2 if params.friction_circle else 0
        shared = params.edge_slack == "shared" or (params.edge_slack == "auto" and params.solver.stage_sqp)
        self.n_es = min(self.n_edge, 1) if shared else self.n_edge
        """Slacks of a stage's edge rows (``MPCCParams.edge_slack``)."""
        self.ns = self.n_obs + self.n_es + self.n_fc
        self.n_lp = n_lp
        self.has_sigma = has_sigma
        self.nx = NX + (N_SIGMA if has_sigma else 0)
        self.state_names = STATE_NAMES + (SIGMA_NAMES if has_sigma else ())
        self.x_scale = np.concatenate([_X_SCALE, np.full(self.nx - NX, _SIGMA_SCALE)])
        self.u_scale = _U_SCALE.copy()
        affine = has_sigma and params.sigma_dynamics == "affine"
        self.n_sl = (N_SIGMA + N_SIGMA * (NX + NU + N_SIGMA) + NX + NU + N_SIGMA) if affine else 0
        """Per-stage parameters of the affine Sigma step: [f, vec F_x, vec F_u, vec F_S, x_bar, u_bar, S_bar]."""
        self.n_prob_sl = params.n_prob if affine else 0
        self.p_slices = self._parameter_slices()
        self.n_p = max(s.stop for s in self.p_slices.values())
        k = np.arange(self.N + 1)[:, None] * self.stage_size
        self._indices = (k + np.arange(self.nx), k[:-1] + self.nx + np.arange(NU),
                         k[:-1] + self.nx + NU + np.arange(self.ns))

    # ------------------------------------------------------------------------------------------------
    # decision variables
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

    @property
    def v_theta_index(self) -> np.ndarray:
        """Positions of every v_theta in w (its bound depends on v_ref)."""
        return np.array([self.u_index(k).start + IVTHETA for k in range(self.N)])

    def pack(self, X: np.ndarray, U: np.ndarray, S: np.ndarray | None = None) -> np.ndarray:
        """Decision vector (scaled) from physical states (N+1, nx) -- or (N+1, 10), the Sigma states then
        0 --, inputs (N, 4) and slacks (N, ns)."""
        X = np.asarray(X, dtype=float)
        if X.shape[1] < self.nx:
            X = np.hstack([X, np.zeros((X.shape[0], self.nx - X.shape[1]))])
        xi, ui, si = self._indices
        w = np.zeros(self.n_w)
        w[xi] = X[: self.N + 1, : self.nx] / self.x_scale
        w[ui] = np.asarray(U, dtype=float)[: self.N] / self.u_scale
        if self.ns and S is not None:
            w[si] = np.asarray(S, dtype=float)[: self.N]
        return w

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Physical states (N+1, nx), inputs (N, 4) and slacks (N, ns) from a scaled decision vector."""
        w = np.asarray(w, dtype=float).reshape(-1)
        xi, ui, si = self._indices
        S = w[si] if self.ns else np.zeros((self.N, 0))
        return w[xi] * self.x_scale, w[ui] * self.u_scale, S

    def full_state(self, x: np.ndarray) -> np.ndarray:
        """x (10 or nx) as nx values: Sigma_0 = 0 appended to a 10-state."""
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape == (NX,) and self.nx > NX:
            x = np.concatenate([x, np.zeros(self.nx - NX)])
        return x

    # ------------------------------------------------------------------------------------------------
    # parameters
    def _parameter_slices(self) -> dict[str, slice]:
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
        return out

    def scene(self, P: Any, k: int) -> dict[str, Any]:
        """Views of the parameter vector P that stage k reads: ``W`` (name -> weight), ``v_ref``, the
        ``obstacles`` slots, stage k's ``edges`` slots, its local ``path`` model (None with the global one)
        and its ``learned`` parameters (stage N reads stage N-1's)."""
        lay, nef, nl = self.p_slices, len(costs.EDGE_FIELDS), len(LOCAL_FIELDS)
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

    def sigma_step_parameters(self, P: Any, k: int) -> Any:
        """Stage k's parameters of the affine Sigma step (k < n_prob_sl)."""
        return P[self.p_slices["sigma"]][k * self.n_sl : (k + 1) * self.n_sl]

    def parameter_vector(
        self,
        x0: np.ndarray,
        v_ref: float,
        weights: dict[str, float],
        obstacles: np.ndarray,
        edges: np.ndarray,
        path: np.ndarray | None = None,
        learned: np.ndarray | None = None,
        sigma: np.ndarray | None = None,
    ) -> np.ndarray:
        """The NLP parameter vector P (arguments: :meth:`lmpcc.control.mpcc.MPCCFormulation.parameters`;
        ``path`` the (N+1, 12) local path model, with it)."""
        o = "MPCCFormulation.parameters"
        p = np.zeros(self.n_p)
        L = self.p_slices
        x0 = self.full_state(x0)
        if x0.shape != (self.nx,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"{o}: x0 = {x0!r} is invalid: expected {self.nx} finite values {self.state_names}")
        p[L["x0"]] = x0
        p[L["v_ref"]] = v_ref
        missing = [n for n in WEIGHT_NAMES if n not in weights]
        if missing:
            raise ValueError(f"{o}: weights are missing {missing}")
        p[L["weights"]] = [weights[n] for n in WEIGHT_NAMES]
        obstacles = np.asarray(obstacles, dtype=float)
        if obstacles.shape != (self.n_obs, len(costs.OBSTACLE_FIELDS)):
            raise ValueError(f"{o}: obstacles have shape {obstacles.shape}, expected ({self.n_obs}, 7)")
        p[L["obstacles"]] = obstacles.reshape(-1)  # slot-major
        edges = np.asarray(edges, dtype=float)
        if edges.shape != (self.N + 1, self.n_edge, len(costs.EDGE_FIELDS)):
            raise ValueError(
                f"{o}: edges have shape {edges.shape}, expected ({self.N + 1}, {self.n_edge}, {len(costs.EDGE_FIELDS)})"
            )
        p[L["edges"]] = edges.reshape(-1)
        if self.params.path_model == "local":
            p[L["path"]] = np.asarray(path, dtype=float).reshape(-1)
        if self.n_lp:
            arr = np.asarray(learned, dtype=float)
            if arr.shape != (self.N, self.n_lp):
                raise ValueError(f"{o}: learned has shape {arr.shape}, expected ({self.N}, {self.n_lp})")
            p[L["learned"]] = arr.reshape(-1)
        if self.n_sl:
            arr = None if sigma is None else np.asarray(sigma, dtype=float)
            if arr is None or arr.shape != (self.n_prob_sl, self.n_sl) or not np.all(np.isfinite(arr)):
                raise ValueError(
                    f"{o}: sigma = {None if arr is None else arr.shape} is invalid: expected "
                    f"({self.n_prob_sl}, {self.n_sl}) finite values (sigma_parameters)"
                )
            p[L["sigma"]] = arr.reshape(-1)
        return p
