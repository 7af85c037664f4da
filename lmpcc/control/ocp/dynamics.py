"""The stage dynamics ``x_{k+1} = F(x_k, u_k, p_k)`` of the MPCC (acados' "model").

One explicit RK4 step of length T_s of the body model ``rhs(x6, [delta, F_xF, F_xR], d_k, a_x,k)``
(paper eq. 1) with theta_dot = v_theta and the actuator rates, d_k = the learned mean at (x_k, u_k) held
over the stage, a_x,k the *nominal* model's a_x at the stage start (the loads the targets use), plus the
model's per-step correction e_r dr (Delta r placement ``"stage"``). With a learned variance the Sigma
states follow their own step (:mod:`lmpcc.control.ocp.sigma`) for k < N_prob and are held after.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import casadi as ca

from lmpcc.control.learned.hook import LearnedHook
from lmpcc.control.ocp.layout import IDDELTA, IDELTA, IDFXF, IDFXR, IFXF, IFXR, IVTHETA, NU, NX, OCPLayout
from lmpcc.control.params import MPCCParams
from lmpcc.vehicle.integrators import rk4_step
from lmpcc.vehicle.params import VehicleParams

__all__ = ["PredictionModel", "StageDynamics"]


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


class StageDynamics:
    """The stage map of the module docstring as CasADi functions (physical units).

    Args:
        model: the prediction model (:class:`PredictionModel`).
        params: MPCC parameters (T_s, load transfer, Sigma options).
        hook: the learned door (None: the nominal model).
        layout: the NLP's dimensions.

    Attributes:
        stage_map: ``(x (10), u (4), p_learned) -> x_next (10)``, the body, path and actuator states.
        mismatch: ``(x (10), p_learned) -> d (3)``, the learned mean the stage map holds (0 without a hook).
        sigma: the Sigma part (:class:`lmpcc.control.ocp.sigma.SigmaPropagation`) or None.
        step: ``(x (nx), u, p_learned) -> x_next (nx)``: the full stage, Sigma propagated.
        step_hold: the same with Sigma held (the stages past N_prob).
        step_affine: ``(x, u, p_learned, p_sigma) -> x_next`` with the affine Sigma step (or None).
    """

    def __init__(self, model: Any, params: MPCCParams, hook: LearnedHook | None, layout: OCPLayout) -> None:
        self.model = model
        self.params = params
        self.hook = hook
        self.layout = layout
        self.vehicle: VehicleParams = model.params
        self._build_body()
        self.sigma = None
        self.step_affine = None
        if not layout.has_sigma:
            self.step_hold = self.step
            return
        from lmpcc.control.ocp.sigma import SigmaPropagation

        self.sigma = SigmaPropagation(self, params, layout)
        self._build_full()

    # ------------------------------------------------------------------------------------------------
    # model pieces (symbolic or numeric)
    def learned(self, x6: Any, u3: Any, pk: Any) -> tuple[Any, Any]:
        """(mean d (3x1) or None, var (2x1) or None) of the learned door at a stage."""
        if self.hook is None:
            return None, None
        return self.hook.evaluate(x6, u3, pk if self.layout.n_lp else None)

    def ax(self, x6: Any, u3: Any, d: Any = None) -> Any:
        """a_x for the load transfer: the *nominal* model's longitudinal specific force with static loads
        inside (None: static loads). The learned mean is left out on purpose: the mismatch targets
        compute their normal loads with the same function (:func:`lmpcc.data.targets.model_normal_loads`),
        so a learned dF_y is added to a force evaluated at the loads it was learned at."""
        if self.params.load_transfer == "static":
            return None
        fn = getattr(self.model, "longitudinal_acceleration", None)
        if not callable(fn):
            return None
        return fn(x6, u3, None, None)

    def normal_loads(self, ax: Any) -> tuple[Any, Any]:
        fn = getattr(self.model, "normal_loads", None)
        if callable(fn):
            return fn(ax)
        return self.vehicle.static_load_front, self.vehicle.static_load_rear

    def lateral_forces(self, x6: Any, u3: Any, ax: Any) -> tuple[Any, Any]:
        fn = getattr(self.model, "lateral_forces", None)
        if not callable(fn):
            raise ValueError(
                "MPCCParams.friction_circle = True is invalid for this model: it has no lateral_forces(x, u, ax)"
            )
        return fn(x6, u3, ax)

    def stage_correction(self, d: Any) -> Any:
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

    def body_step(self, x: Any, u: Any, d: Any, ax: Any) -> Any:
        """x_{k+1} (10) of the body/path/actuator states: RK4 with d and a_x held, plus the stage correction."""
        x_next = rk4_step(lambda xx, uu: self.augmented_rhs(xx, uu, d, ax), x, u, self.params.ts, 1)
        return x_next + self.stage_correction(d)

    # ------------------------------------------------------------------------------------------------
    # the maps
    def _build_body(self) -> None:
        xs_ = ca.SX.sym("x", NX)
        us_ = ca.SX.sym("u", NU)
        pl_ = ca.SX.sym("p_learned", self.layout.n_lp)
        u3_ = ca.vertcat(xs_[IDELTA], xs_[IFXF], xs_[IFXR])
        d_, _ = self.learned(xs_[0:6], u3_, pl_)
        # d and a_x are evaluated at the stage start and held over the RK4 step (one extra tyre evaluation
        # per stage instead of one per RK4 sub-stage)
        ax_ = self.ax(xs_[0:6], u3_, d_)
        x_next = self.body_step(xs_, us_, d_, ax_)
        self.stage_map = ca.Function(
            "mpcc_stage", [xs_, us_, pl_], [x_next], ["x", "u", "p_mismatch"], ["x_next"]
        )
        self.mismatch = ca.Function(
            "mpcc_mismatch", [xs_, pl_], [d_ if d_ is not None else ca.DM.zeros(3)], ["x", "p_mismatch"], ["d"]
        )
        xf_ = ca.SX.sym("xf", self.layout.nx)
        if not self.layout.has_sigma:
            self.step = ca.Function("mpcc_stage_dynamics", [xf_, us_, pl_], [self.stage_map(xf_, us_, pl_)])

    def _build_full(self) -> None:
        xf_ = ca.SX.sym("xf", self.layout.nx)
        us_ = ca.SX.sym("u", NU)
        pl_ = ca.SX.sym("p_learned", self.layout.n_lp)
        sig = self.sigma
        if self.layout.n_sl:
            ps_ = ca.SX.sym("p_sigma", self.layout.n_sl)
            sig_aff = sig.affine_step(xf_[:NX], us_, xf_[NX:], ps_)
            self.step_affine = ca.Function(
                "mpcc_stage_dynamics_affine", [xf_, us_, pl_, ps_], [ca.vertcat(self.stage_map(xf_[:NX], us_, pl_), sig_aff)]
            )
        self.step = ca.Function(
            "mpcc_stage_dynamics",
            [xf_, us_, pl_],
            [ca.vertcat(self.stage_map(xf_[:NX], us_, pl_), sig.sigma_map(xf_[:NX], us_, pl_, xf_[NX:]))],
        )
        # past N_prob the covariance is held (and not penalised)
        self.step_hold = ca.Function(
            "mpcc_stage_dynamics_hold", [xf_, us_, pl_], [ca.vertcat(self.stage_map(xf_[:NX], us_, pl_), xf_[NX:])]
        )

    def for_stage(self, k: int) -> ca.Function:
        """The stage map of stage k: Sigma propagated for k < N_prob, held after."""
        return self.step if k < self.params.n_prob else self.step_hold
