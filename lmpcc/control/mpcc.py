"""The MPCC optimal-control problem: its parts composed into one formulation, built once, solved many times.

The OCP in the form acados describes it, one part each (:mod:`lmpcc.control.ocp`):

- dimensions and layout of w and of the parameters (:class:`~lmpcc.control.ocp.layout.OCPLayout`);
- stage dynamics ``x_{k+1} = F(x_k, u_k, p_k)`` (:class:`~lmpcc.control.ocp.dynamics.StageDynamics`), with
  the learned door (:class:`lmpcc.control.learned.LearnedHook`) in it;
- the propagation of Sigma over [v_y, r] (:class:`~lmpcc.control.ocp.sigma.SigmaPropagation`);
- stage constraints ``h(x_k, s_k, p_k) >= 0`` and stage cost ``l(x_k, u_k, s_k, p_k)`` (paper eq. 2)
  (:class:`~lmpcc.control.ocp.stage.MPCCStage`);
- the NLP stacked from the stages (:class:`~lmpcc.control.ocp.assembly.AssembledNLP`).

All weights, v_ref, the obstacles, the per-stage edges, the local path model and the learned parameters
are NLP parameters, so the solver is built once and reused for any scenario.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lmpcc.control.learned.hook import LearnedHook
from lmpcc.control.ocp.assembly import AssembledNLP
from lmpcc.control.ocp.dynamics import StageDynamics
from lmpcc.control.ocp.layout import OCPLayout
from lmpcc.control.ocp.stage import MPCCStage
from lmpcc.control.params import MPCCParams
from lmpcc.control.path import ReferencePath
from lmpcc.vehicle.params import VehicleParams

__all__ = ["MPCCFormulation"]


class MPCCFormulation:
    """Symbolic NLP of the MPCC over a reference path (module docstring).

    Args:
        model: prediction model (:class:`lmpcc.control.ocp.dynamics.PredictionModel`), e.g.
            ``SingleTrack(params, tyre="smooth")``, or an oracle wrapping the plant's physics with the same
            ``rhs`` signature.
        path: the reference path.
        params: horizon, weights and options.
        learned: the learned door (:class:`lmpcc.control.learned.LearnedHook`); None: the nominal model.

    Attributes:
        layout: :class:`~lmpcc.control.ocp.layout.OCPLayout` (dimensions, indices, pack / unpack).
        dynamics: :class:`~lmpcc.control.ocp.dynamics.StageDynamics` (the stage maps).
        sigma: :class:`~lmpcc.control.ocp.sigma.SigmaPropagation` or None (no variance).
        stage: :class:`~lmpcc.control.ocp.stage.MPCCStage` (constraints and cost).
        assembly: :class:`~lmpcc.control.ocp.assembly.AssembledNLP` (the stacked NLP, its bounds and structure).
        hook, model, path, params, vehicle.
    """

    def __init__(
        self,
        model: Any,
        path: ReferencePath,
        params: MPCCParams | None = None,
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
        if learned is not None and not isinstance(learned, LearnedHook):
            raise ValueError(f"MPCCFormulation: learned = {learned!r} is invalid: expected LearnedHook or None")
        self.hook = learned
        self.model = model
        self.path = path
        self.params = params
        self.vehicle: VehicleParams = model.params
        n_lp = learned.n_params if learned is not None else 0
        has_sigma = bool(learned is not None and learned.n_var > 0 and params.n_prob > 0)
        self.layout = OCPLayout(params, n_lp, has_sigma)
        self.dynamics = StageDynamics(model, params, learned, self.layout)
        self.sigma = self.dynamics.sigma
        self.stage = MPCCStage(self.dynamics, path, params, self.layout)
        self.assembly = AssembledNLP(self.layout, self.stage)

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
        self.stage.path = path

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
            weights: every name of :data:`lmpcc.control.ocp.layout.WEIGHT_NAMES` (effective, after
                prioritisation).
            obstacles: (max_obstacles, 7) from :func:`costs.obstacle_slots`.
            edges: (N+1, max_edges, 9) from :func:`costs.edge_slots`.
            learned: (N, n_lp) per-stage parameters of the learned hook (when it has any).
            theta_bar: (N+1,) expansion points of the local path model [m] (required with it).
            sigma: (N_prob, n_sl) parameters of the affine Sigma step (:meth:`sigma_parameters`; required with
                ``sigma_dynamics = "affine"`` and a variance).
        """
        local = None
        if self.params.path_model == "local":
            N = self.layout.N
            tb = None if theta_bar is None else np.asarray(theta_bar, dtype=float).reshape(-1)
            if tb is None or tb.shape != (N + 1,) or not np.all(np.isfinite(tb)):
                raise ValueError(
                    f"MPCCFormulation.parameters: theta_bar = {theta_bar!r} is invalid: expected {N + 1} finite values"
                )
            local = self.path.local_parameters(tb)
        return self.layout.parameter_vector(x0, v_ref, weights, obstacles, edges, local, learned, sigma)

    def bounds(self, v_ref: float, theta_bar: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds (scaled) for this call (:meth:`lmpcc.control.ocp.assembly.AssembledNLP.bounds`)."""
        return self.assembly.bounds(v_ref, self.path.length, theta_bar)

    def learned_parameters(self, X: np.ndarray, U: np.ndarray) -> np.ndarray | None:
        """(N, n_lp) learned parameters at the plan's stage states X (N, 10) and inputs U (N, 4), or None
        without a parametrised hook."""
        if self.hook is None or self.layout.n_lp == 0:
            return None
        return self.hook.stage_parameters(X, U)

    def sigma_parameters(self, X: np.ndarray, U: np.ndarray, p_learned: np.ndarray | None = None) -> np.ndarray | None:
        """(N_prob, n_sl) parameters of the affine Sigma step around the plan
        (:meth:`lmpcc.control.ocp.sigma.SigmaPropagation.parameters`); None without it."""
        if self.sigma is None:
            return None
        return self.sigma.parameters(X, U, p_learned)

    def rollout(self, x0: np.ndarray, U: np.ndarray, p_learned: np.ndarray | None = None) -> np.ndarray:
        """States (len(U)+1, nx) from x0 (10 or nx; Sigma_0 = 0) under inputs U with the stage dynamics
        (the model the NLP sees); ``p_learned`` (len(U), n_lp) the per-stage learned parameters."""
        X = [self.layout.full_state(x0)]
        for k, u in enumerate(U):
            pm = np.zeros(self.layout.n_lp) if p_learned is None else p_learned[min(k, len(p_learned) - 1)]
            X.append(np.asarray(self.dynamics.for_stage(k)(X[-1], u, pm)).reshape(-1))
        return np.stack(X)
