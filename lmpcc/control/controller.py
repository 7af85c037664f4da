"""The MPCC controller: measurement in, actuator command out, with warm start and a safe fallback.

Per call (``solve(measurement, t)``):

1. build the augmented initial state x_0 = [X, Y, psi, v_x, v_y, r, theta, delta, F_xF, F_xR]: the pose and
   velocities from the measurement, theta by projecting (X, Y) onto the path (Newton from the previous
   plan's theta_1, global search as fallback), and the actuator states from the previous command (the
   model has no actuator lag; ``actuator_source="measured"`` takes the measured ones instead). An actuator
   with a lag to compensate (``MPCCParams.steer_lag`` / ``fx_lag`` > 0) always starts from its measured
   value: the plan then describes the actual actuator, and step 5 inverts the lag;
2. prioritisation lambda from the TTC with the nearest obstacle ahead in the vehicle's lateral band,
   effective weights q_con (1 - 0.95 lambda) and q_obs lambda (when prioritisation is on);
3. edges per stage at the x positions of the shifted previous plan, obstacle slots, hook parameters;
4. solve the pre-built NLP from the shifted previous primal-dual solution;
5. on success send (delta, F_xF, F_xR) of the predicted x_1 -- through the inverse of the first-order lag
   for a compensated actuator (:func:`lag_compensated_command`). On a failed, non-finite, raising or late
   solve send the same entries of the shifted previous plan instead (``fallback=True``, the status says
   why); after ``max_consecutive_failures`` such calls in a row raise :class:`ControllerFailure` (the
   closed loop records it as a failed run with the reason).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lmpcc.control import costs
from lmpcc.control.learned.hook import LearnedHook
from lmpcc.control.mpcc import MPCCFormulation
from lmpcc.control.ocp.layout import (
    IDELTA,
    IFXF,
    IFXR,
    IPSI,
    ITHETA,
    IVTHETA,
    IVX,
    IX,
    IY,
    NX,
    STATE_NAMES,
    WEIGHT_NAMES,
)
from lmpcc.control.ocp.stage import COST_TERMS
from lmpcc.control.params import MPCCParams
from lmpcc.control.path import ReferencePath
from lmpcc.control.solvers import NLPSolver, SolveOutput

__all__ = ["Command", "ControlResult", "ControllerFailure", "MPCCController", "lag_compensated_command"]


@dataclass(frozen=True)
class Command:
    """Actuator command for the plant: road-wheel angle [rad], axle longitudinal forces [N]."""

    delta: float
    fx_front: float
    fx_rear: float

    def as_array(self) -> np.ndarray:
        return np.array([self.delta, self.fx_front, self.fx_rear])

    def as_tuple(self) -> tuple[float, float, float]:
        return (float(self.delta), float(self.fx_front), float(self.fx_rear))

    def __iter__(self):
        # plants accept any (delta, fx_front, fx_rear) sequence; control does not import the plant's type
        return iter(self.as_tuple())


@dataclass(frozen=True)
class ControlResult:
    """Outcome of one controller call.

    Attributes:
        command: what the plant should apply until the next call.
        status: ``"ok"`` / ``"ok:max_iter (...)"`` on success; on fallback the reason: ``"failed: <solver
            status>"``, ``"late: <time> s"``, ``"exception: <message>"``.
        solve_time: wall time of the solver call [s].
        iterations: solver iterations.
        predicted: (N+1, 10) predicted augmented states (:data:`STATE_NAMES`) of the plan in use.
        fallback: True when the command comes from the shifted previous plan.
        cost_terms: value of each term of :data:`COST_TERMS` at the plan in use.
        inputs: (N, 4) planned inputs [delta_dot, F_xF_dot, F_xR_dot, v_theta].
        theta: projected arc length of the measurement [m].
        e_con: contouring error of the measurement [m].
        prioritisation: lambda in [0, 1].
        ttc: time to collision used for lambda [s] (inf without an obstacle ahead).
        consecutive_failures: fallbacks in a row including this call.
        wall_time: wall time of the whole call (projection, parameters, solve) [s].
        solve_cpu_time: process CPU time of the solver call [s].
        infeasibility: largest constraint violation of the solver's result (scaled units; NaN if none).
        learned_mean: (N, 3) learned mismatch [dF_yF N, dF_yR N, dr rad/s] at the stages of the plan in use
            (as the NLP saw it; empty without a learned hook).
        sigma: (N+1, 3) propagated [S_vv, S_vr, S_rr] of (v_y, r) along the plan [(m/s)^2, m/s rad/s,
            (rad/s)^2] (empty without a variance).
        hook_time: wall time of the learned parameters' refresh [s] (part of ``wall_time``).
        latency: wall time from the call to the command being ready [s]: projection, parameters and solve,
            without the diagnostics computed after it (cost terms, learned means along the plan), which a
            vehicle would log off the control path. ``wall_time`` includes them.
    """

    command: Command
    status: str
    solve_time: float
    iterations: int
    predicted: np.ndarray
    fallback: bool
    cost_terms: dict[str, float] = field(default_factory=dict)
    inputs: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    theta: float = math.nan
    e_con: float = math.nan
    prioritisation: float = 0.0
    ttc: float = math.inf
    consecutive_failures: int = 0
    wall_time: float = 0.0
    solve_cpu_time: float = 0.0
    infeasibility: float = math.nan
    learned_mean: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sigma: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    hook_time: float = 0.0
    latency: float = 0.0


class ControllerFailure(RuntimeError):
    """Raised by :meth:`MPCCController.solve` after too many consecutive failed solves.

    Attributes:
        reason: what the last failures were.
        t: time of the call [s].
    """

    def __init__(self, reason: str, t: float) -> None:
        super().__init__(f"MPCC terminal failure at t = {t:.3f} s: {reason}")
        self.reason = reason
        self.t = t


def _meas(m: Any, name: str, default: float | None = None) -> float:
    v = getattr(m, name, default)
    if v is None:
        raise ValueError(f"MPCCController: measurement has no field {name!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"MPCCController: measurement.{name} = {v!r} is invalid: must be finite")
    return v


def lag_compensated_command(target: float, current: float, tau: float, ts: float) -> float:
    """Command c, held for ``ts``, that drives a first-order lag a' = (c - a) / tau from ``current`` to
    ``target``: a(ts) = c + (a(0) - c) e^{-ts/tau}, so c = (target - e^{-ts/tau} current) / (1 - e^{-ts/tau});
    ``tau`` = 0 (no lag) gives c = target. Units of the actuator; tau, ts in s."""
    if tau <= 0.0:
        return float(target)
    decay = math.exp(-ts / tau)
    return float((target - decay * current) / (1.0 - decay))


class MPCCController:
    """Model predictive contouring controller over a scenario's reference path.

    Args:
        model: prediction model (see :class:`lmpcc.control.ocp.dynamics.PredictionModel`).
        params: MPCC parameters (defaults: vehicle-mpcc.md §7).
        learned: the learned door (:class:`lmpcc.control.learned.LearnedHook`) -- the L-MPCC; None: the
            baseline.
        name: label for logs.
        path_resolution: arc-length spacing of the reference spline [m].
        path_method: ``"pchip"`` (default; no overshoot between gate centres) or ``"cubic"``.
        actuator_source: ``"command"`` (x_0's delta, F_x = last command) or ``"measured"``.

    The NLP and its solver are built in the first :meth:`reset`. With the local path model (default) they
    do not depend on the path, so later resets, on any scenario, reuse them; with the global model a new
    reference path means a rebuild. A reset leaves nothing of the previous run: the closed loop after it is
    the one a new controller would drive (:mod:`lmpcc.simulation.controller_pool` reuses controllers so).
    """

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the predicted states (10, or 13 with the Sigma states)."""
        f = self.formulation
        return f.layout.state_names if f is not None else STATE_NAMES

    def __init__(
        self,
        model: Any,
        params: MPCCParams | None = None,
        *,
        learned: LearnedHook | None = None,
        name: str = "mpcc",
        path_resolution: float = 0.5,
        path_method: str = "pchip",
        actuator_source: str = "command",
    ) -> None:
        self.params = MPCCParams() if params is None else params
        if not isinstance(self.params, MPCCParams):
            raise ValueError(f"MPCCController: params = {params!r} is invalid: expected MPCCParams")
        if actuator_source not in ("command", "measured"):
            raise ValueError(
                f"MPCCController: actuator_source = {actuator_source!r} is invalid: allowed 'command', 'measured'"
            )
        if path_method not in ("pchip", "cubic"):
            raise ValueError(
                f"MPCCController: path_method = {path_method!r} is invalid: allowed 'pchip', 'cubic'"
            )
        self.model = model
        self.learned = learned
        self.name = name
        self.path_resolution = path_resolution
        self.path_method = path_method
        self.actuator_source = actuator_source
        self.formulation: MPCCFormulation | None = None
        self.solver: NLPSolver | None = None
        self._path_key: tuple | None = None
        self.scenario: Any = None
        self.path: ReferencePath | None = None

    # ------------------------------------------------------------------------------------------------
    @property
    def vehicle(self):
        return self.model.params

    def build(self, path: ReferencePath) -> None:
        """Build the formulation and the solver for ``path`` (called by :meth:`reset`); a first compile of the
        derivatives (``SolverParams.codegen``) is announced on stderr (:func:`lmpcc.control.codegen.announced`)."""
        from lmpcc.control.codegen import announced
        from lmpcc.control.fastcall import BufferedCall

        self.path = path
        f = self.formulation = MPCCFormulation(self.model, path, self.params, learned=self.learned)
        # diagnostics after every step: numpy in and out without DM conversions
        self._mean_call = BufferedCall(f.dynamics.mismatch.map(f.layout.N), squeeze=False)
        self._terms_call = BufferedCall(f.assembly.cost_terms)
        nlp = f.assembly
        keep = None if self.params.solver.sigma_curvature else ~nlp.sigma_rows
        with announced(f"{self.name}'s NLP ({f.layout.N} stages)"):
            self.solver = NLPSolver(
                nlp.nlp, nlp.lbg, nlp.ubg, self.params.solver, nlp.structure, curvature_rows=keep,
                residuals=nlp.gauss_newton_residuals, stages=nlp.stage_problems,
            )
            if f.sigma is not None:
                f.sigma.prepare()

    def reset(self, scenario: Any, measurement: Any) -> None:
        """Start a run: (re)build for the scenario's reference if needed, initialise the plan."""
        ref = np.asarray(scenario.reference, dtype=float)
        key = (tuple(map(tuple, ref)), self.path_resolution, self.path_method)
        if key != self._path_key or self.formulation is None:
            path = ReferencePath(
                ref[:, 0], ref[:, 1], resolution=self.path_resolution, method=self.path_method
            )
            if self.formulation is not None and self.params.path_model == "local":
                # the NLP does not contain the path: keep the built solver
                self.formulation.set_path(path)
                self.path = path
            else:
                self.build(path)
            self._path_key = key
        self.scenario = scenario
        self.v_ref = float(scenario.v_ref)
        self.obstacles = tuple(getattr(scenario, "obstacles", ()) or ())
        self.edges = tuple(getattr(scenario, "edges", ()) or ())
        prio = self.params.prioritisation
        self.prioritise = bool(getattr(scenario, "prioritisation", False)) if prio is None else prio
        self.detection_range = getattr(scenario, "detection_range", None)
        self._known = None  # forces the slots to be rebuilt for this scenario
        self._event_left = 0
        self._update_obstacles(float(_meas(measurement, "X", 0.0)))
        self._last_command = np.array(
            [
                _meas(measurement, "delta", 0.0),
                min(_meas(measurement, "fx_front", 0.0), 0.0),
                _meas(measurement, "fx_rear", 0.0),
            ]
        )
        self._failures = 0
        self._last_status = ""
        self.solver.reset()
        self._lam: tuple[np.ndarray, np.ndarray] | None = None
        self._theta: float | None = None
        self._X = None
        self._pl = None
        x0 = self._initial_state(measurement)
        self._X, self._U, self._S = self._initial_guess(x0)
        # The first refresh of the learned and Sigma parameters prepares the posteriors' prediction terms
        # and the Sigma maps (several times a later refresh); done here, it does not count in the first
        # control step.
        pl = self._learned_params(self._X, self._U)
        self.formulation.sigma_parameters(self._X, self._U, pl)

    # ------------------------------------------------------------------------------------------------
    def _initial_state(self, m: Any) -> np.ndarray:
        path = self.path
        X, Y = _meas(m, "X"), _meas(m, "Y")
        guess = None if self._theta is None else self._theta
        proj = path.project(X, Y, guess)
        self._theta = proj.theta
        self._e_con = proj.e_con
        psi = _meas(m, "psi")
        ref_psi = (
            float(self._X[1, IPSI])
            if getattr(self, "_X", None) is not None
            else float(path.heading(proj.theta))
        )
        psi = psi + 2.0 * math.pi * round((ref_psi - psi) / (2.0 * math.pi))
        last = self._last_command
        if self.actuator_source == "measured":
            act = np.array([_meas(m, "delta", 0.0), _meas(m, "fx_front", 0.0), _meas(m, "fx_rear", 0.0)])
        else:
            act = last.copy()
        if self.params.steer_lag > 0.0:
            act[0] = _meas(m, "delta", float(last[0]))
        if self.params.fx_lag > 0.0:
            act[1] = _meas(m, "fx_front", float(last[1]))
            act[2] = _meas(m, "fx_rear", float(last[2]))
        # a measured actuator just past a bound of the plan (e.g. a few newtons of front drive from the
        # wheel dynamics) would make the NLP infeasible at x_0
        lim = self.vehicle.limits
        act = np.array(
            [
                float(np.clip(act[0], -lim.steer_max, lim.steer_max)),
                min(float(act[1]), 0.0),
                min(float(act[2]), lim.fx_rear_drive_max),
            ]
        )
        return np.array(
            [
                X,
                Y,
                psi,
                _meas(m, "vx"),
                _meas(m, "vy", 0.0),
                _meas(m, "r", 0.0),
                proj.theta,
                act[0],
                act[1],
                act[2],
            ]
        )

    def _initial_guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        L = self.formulation.layout
        N, ts = L.N, L.ts
        v = max(x0[IVX], self.params.vx_min)
        th = np.clip(x0[ITHETA] + v * ts * np.arange(N + 1), 0.0, self.path.length)
        xr, yr = self.path.position(th)
        phi = self.path.heading(th)
        phi = phi + 2.0 * math.pi * np.round((x0[IPSI] - phi[0]) / (2.0 * math.pi))
        Xg = np.zeros((N + 1, L.nx))
        Xg[:, IX], Xg[:, IY], Xg[:, IPSI] = xr, yr, phi
        Xg[:, IVX] = v
        Xg[:, ITHETA] = th
        Xg[:, IDELTA] = np.clip(
            self.vehicle.L * self.path.curvature(th),
            -self.vehicle.limits.steer_max,
            self.vehicle.limits.steer_max,
        )
        Xg[:, IFXF] = x0[IFXF]
        Xg[:, IFXR] = x0[IFXR]
        Xg[0, :NX] = x0
        Ug = np.zeros((N, 4))
        Ug[:, IVTHETA] = v
        return Xg, Ug, np.zeros((N, L.ns))

    def _shift(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The previous plan advanced by one stage; the last stage repeats the last input and is predicted
        with the last stage's learned parameters of the previous call (mean included)."""
        L = self.formulation.layout
        X, U, S = self._X, self._U, self._S
        pl = np.zeros(L.n_lp) if self._pl is None else self._pl[-1]
        dyn = self.formulation.dynamics.for_stage(L.N - 1)
        x_last = np.asarray(dyn(X[-1], U[-1], pl)).reshape(-1)
        Xs = np.vstack([X[1:], x_last[None, :]])
        Us = np.vstack([U[1:], U[-1:]])
        Ss = np.vstack([S[1:], S[-1:]]) if S.size else S
        return Xs, Us, Ss

    def _shift_duals(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self._lam is None:
            return None
        return self.formulation.assembly.shift_duals(*self._lam)

    def _weights(self, lam: float) -> dict[str, float]:
        w = self.params.weights
        out = {n: float(getattr(w, n)) for n in WEIGHT_NAMES}
        if self.prioritise:
            out["q_con"] = w.q_con * (1.0 - self.params.con_reduction * lam)
            out["q_obs"] = w.q_obs * lam
        return out

    def _learned_params(self, X: np.ndarray, U: np.ndarray) -> np.ndarray | None:
        """(N, n_lp) learned parameters at the stages of the plan X (N+1, nx), U (N, 4), or None."""
        return self.formulation.learned_parameters(X[:-1, :NX], U)

    # ------------------------------------------------------------------------------------------------
    @property
    def known_obstacles(self) -> tuple:
        """The scenario's obstacles the controller currently knows of (see ``Scenario.detection_range``)."""
        return tuple(self._known or ())

    def _update_obstacles(self, x: float) -> None:
        """Obstacles known at vehicle position ``x``: all of them, or those within the scenario's detection
        range of the vehicle's front (once seen, an obstacle stays known)."""
        if self.detection_range is None:
            known = self.obstacles
        else:
            front = x + 0.5 * self.vehicle.length
            seen = self._known or ()
            known = tuple(ob for ob in self.obstacles if ob in seen or ob.x_min - front <= self.detection_range)
        if known != self._known:
            if len(known) > len(self._known or ()):
                self._event_left = self.params.solver.event_steps  # a new obstacle: SolverParams.event_calls
            self._known = known
            veh = self.vehicle
            self._obstacle_slots = costs.obstacle_slots(
                known,
                self.params.max_obstacles,
                veh.length,
                veh.width,
                self.params.obstacle_margin,
                self.params.obstacle_discs,
                self.params.obstacle_order,
            )

    def solve(self, measurement: Any, t: float | None = None) -> ControlResult:
        """One control step; see the module docstring."""
        if self.formulation is None or self.solver is None:
            raise RuntimeError("MPCCController.solve called before reset(scenario, measurement)")
        t_call = time.perf_counter()
        t = float(getattr(measurement, "t", 0.0) if t is None else t)
        f, prm = self.formulation, self.params
        x0 = self._initial_state(measurement)
        Xs, Us, Ss = self._shift()
        Xw, theta_bar, lam, ttc = self._warm_plan(x0, Xs)
        veh = self.vehicle
        edges = costs.edge_slots(self.edges, Xw[:, IX], prm.max_edges, 0.5 * veh.length)
        t_hook = time.perf_counter()
        pl, ps, hook_note = self._refresh(Xw, Us)
        hook_time = time.perf_counter() - t_hook
        p = f.parameters(x0, self.v_ref, self._weights(lam), self._obstacle_slots, edges, pl, theta_bar, ps)
        lbw, ubw = f.bounds(self.v_ref, theta_bar)
        w0 = np.clip(f.layout.pack(Xw, Us, Ss), lbw, ubw)
        out, ok, status = self._run_solver(w0, p, lbw, ubw)
        w_used = self._take_plan(out, ok, Xs, Us, Ss)
        status += hook_note
        self._last_status = status
        cmd = self._command(self._X[1], x0)
        self._last_command = cmd
        latency = time.perf_counter() - t_call  # the command is ready; what follows is diagnostics
        self._theta = float(self._X[1, ITHETA])
        diagnostics = self._diagnostics(w_used, p, pl)
        result = ControlResult(
            command=Command(*(float(v) for v in cmd)),
            status=status,
            solve_time=float(out.solve_time) if out is not None else 0.0,
            iterations=int(out.iterations) if out is not None else 0,
            predicted=self._X.copy(),
            fallback=not ok,
            inputs=self._U.copy(),
            theta=float(x0[ITHETA]),
            e_con=float(self._e_con),
            prioritisation=float(lam),
            ttc=float(ttc),
            consecutive_failures=self._failures,
            solve_cpu_time=float(out.cpu_time) if out is not None else 0.0,
            infeasibility=float(out.infeasibility) if out is not None else math.nan,
            hook_time=hook_time,
            latency=latency,
            wall_time=time.perf_counter() - t_call,
            **diagnostics,
        )
        if self._failures >= prm.solver.max_consecutive_failures:
            raise ControllerFailure(
                f"{self._failures} consecutive failed solves (limit {prm.solver.max_consecutive_failures}); "
                f"last status: {status}",
                t,
            )
        return result

    def _warm_plan(self, x0: np.ndarray, Xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The shifted plan started at the measurement (Sigma_0 = 0, theta re-anchored at the projection),
        the local path model's expansion points theta_bar, the prioritisation lambda and the TTC."""
        prm, veh = self.params, self.vehicle
        Xw = Xs.copy()
        Xw[0, :NX] = x0
        if self.formulation.layout.nx > NX:
            Xw[0, NX:] = 0.0  # Sigma_0 = 0
        self._update_obstacles(float(x0[IX]))
        ttc = costs.time_to_collision(x0[IX], x0[IY], x0[IVX], self._known, veh.length, veh.width)
        lam = costs.prioritisation_lambda(ttc, prm.ttc_threshold, prm.ttc_scale) if self.prioritise else 0.0
        # Expansion points of the local path model: the shifted plan's theta, re-anchored at the projection.
        theta_bar = np.clip(Xs[:, ITHETA] - Xs[0, ITHETA] + x0[ITHETA], 0.0, self.path.length)
        Xw[:, ITHETA] = theta_bar
        return Xw, theta_bar, lam, ttc

    def _refresh(self, Xw: np.ndarray, Us: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """The learned and affine-Sigma parameters at the warm plan (a status note when the learned
        refresh failed and the previous ones are kept); the plan's Sigma set to the propagated one."""
        hook_note = ""
        try:
            pl = self._learned_params(Xw, Us)
        except Exception as exc:  # noqa: BLE001 -- a broken refresh keeps the previous stage parameters
            if self._pl is None:
                raise
            pl = np.vstack([self._pl[1:], self._pl[-1:]])
            hook_note = f" (learned parameters kept from the last step: {type(exc).__name__}: {exc})"
        self._pl = pl
        ps = self.formulation.sigma_parameters(Xw, Us, pl)
        if ps is not None:
            # warm start on the exactly propagated Sigma along the shifted plan (held after N_prob)
            nk = ps.shape[0]
            Xw[:nk, NX:] = ps[:, -3:]
            Xw[nk:, NX:] = ps[-1, :3]
        return pl, ps, hook_note

    def _run_solver(self, w0: np.ndarray, p: np.ndarray, lbw: np.ndarray, ubw: np.ndarray
                    ) -> tuple[SolveOutput | None, bool, str]:
        """(output, success, status) of the solver from w0 and the shifted duals; a raising back-end or a
        late solve is a failure."""
        prm = self.params
        duals = self._shift_duals()
        out: SolveOutput | None = None
        try:
            extra = prm.solver.event_calls if self._event_left > 0 else 0
            self._event_left = max(0, self._event_left - 1)
            out = self.solver.solve(w0, p, lbw, ubw, *(duals if duals is not None else (None, None)),
                                    extra_calls=extra)
            ok = out.success
            if ok:
                status = out.status if out.status.startswith("ok") else "ok"
            else:
                status = f"failed: {out.status}"
            if ok and out.solve_time > prm.solver.max_solve_time:
                ok, status = False, f"late: {out.solve_time:.4f} s > {prm.solver.max_solve_time:g} s"
        except Exception as exc:  # noqa: BLE001 -- a raising back-end is one more failed solve
            ok, status = False, f"exception: {type(exc).__name__}: {exc}"
        return out, ok, status

    def _take_plan(self, out: SolveOutput | None, ok: bool, Xs: np.ndarray, Us: np.ndarray, Ss: np.ndarray
                   ) -> np.ndarray:
        """Keep the solution as the plan (its duals when sane) or, after a failure, the shifted previous
        plan; returns the decision vector of the plan in use."""
        layout = self.formulation.layout
        if ok:
            assert out is not None
            self._X, self._U, self._S = layout.unpack(out.w)
            # a QP solver that lost its way can return finite primal iterates with absurd multipliers;
            # warm starting from those would poison the next solves, so such duals are dropped
            lam_ok = all(
                np.all(np.isfinite(v)) and np.max(np.abs(v), initial=0.0) < 1e8
                for v in (out.lam_x, out.lam_g)
            )
            self._lam = (out.lam_x, out.lam_g) if lam_ok else None
            self._failures = 0
            return out.w
        self._failures += 1
        self._X, self._U, self._S = Xs, Us, Ss
        return layout.pack(Xs, Us, Ss)

    def _command(self, x1: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """(delta, F_xF, F_xR) of the plan's x_1, through the inverse lag of a compensated actuator and
        clipped to the limits."""
        prm, lim = self.params, self.vehicle.limits
        ts = prm.ts
        return np.array(
            [
                float(np.clip(lag_compensated_command(x1[IDELTA], x0[IDELTA], prm.steer_lag, ts),
                              -lim.steer_max, lim.steer_max)),
                float(min(lag_compensated_command(x1[IFXF], x0[IFXF], prm.fx_lag, ts), 0.0)),
                float(min(lag_compensated_command(x1[IFXR], x0[IFXR], prm.fx_lag, ts), lim.fx_rear_drive_max)),
            ]
        )

    def _diagnostics(self, w_used: np.ndarray, p: np.ndarray, pl: np.ndarray | None) -> dict[str, Any]:
        """The cost terms, the learned means and the propagated Sigma of the plan in use."""
        f = self.formulation
        terms = self._terms_call(w_used, p)[0].reshape(-1)
        learned_mean = np.zeros((0, 3))
        if f.hook is not None:
            plm = np.zeros((f.layout.N, 0)) if pl is None else pl
            learned_mean = self._mean_call(self._X[:-1, :NX].T, plm.T)[0].T
        sigma = self._X[:, NX:].copy() if f.layout.nx > NX else np.zeros((0, 3))
        return {
            "cost_terms": {n: float(v) for n, v in zip(COST_TERMS, terms)},
            "learned_mean": learned_mean,
            "sigma": sigma,
        }

    # ------------------------------------------------------------------------------------------------
    def model_lateral_forces(self, measurement: Any, command: Any = None) -> tuple[float, float] | None:
        """The prediction model's (F_y,F, F_y,R) [N] at the measured state and actuator values.

        Uses the load transfer the NLP uses (the model's a_x at that state) and includes the learned mean
        when a parameter-free mismatch hook is plugged in, i.e. the forces the controller's model
        predicts. None when the model has no ``lateral_forces``.
        """
        fn = getattr(self.model, "lateral_forces", None)
        if not callable(fn):
            return None
        x6 = np.array([_meas(measurement, n, 0.0) for n in ("X", "Y", "psi", "vx", "vy", "r")])
        if command is not None and getattr(measurement, "delta", None) is None:
            u3 = np.array([float(command.delta), float(command.fx_front), float(command.fx_rear)])
        else:
            u3 = np.array(
                [
                    _meas(measurement, "delta", 0.0),
                    _meas(measurement, "fx_front", 0.0),
                    _meas(measurement, "fx_rear", 0.0),
                ]
            )
        d = None
        f = self.formulation
        if f is not None and f.hook is not None:
            # the learned mean as the NLP's stage 0 sees it (linearised: this call's stage-0 parameters)
            p0 = None if not f.layout.n_lp or self._pl is None else self._pl[0]
            mean, _ = f.hook.evaluate(x6, u3, p0)
            d = np.asarray(mean, dtype=float).reshape(-1)
        # the load transfer as the NLP computes it (the model's own a_x), not the measured a_x
        ax = self.formulation.dynamics.ax(x6, u3, d) if self.formulation is not None else None
        fy_f, fy_r = fn(x6, u3, None if ax is None else float(ax))
        fy_f, fy_r = float(fy_f), float(fy_r)
        if d is not None:
            fy_f, fy_r = fy_f + float(d[0]), fy_r + float(d[1])
        return fy_f, fy_r

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """Current plan: states (N+1, 10) and inputs (N, 4)."""
        return self._X.copy(), self._U.copy()
