"""The project's default plant: the double-track model behind the :class:`~lmpcc.sim.plant.Plant` interface.

``step(command, dt)`` holds the command (zero-order hold) and integrates the model of
:mod:`lmpcc.sim.double_track` with classical RK4 at ``n = ceil(dt / step)`` equal sub-steps of length
``dt / n <= step`` (1 ms by default), so any controller sampling time works. After every sub-step the state
is checked (non-finite values, divergence, spin; see :mod:`lmpcc.sim.plant`), and the first failing
sub-step raises :class:`~lmpcc.sim.plant.PlantFailure` with its time.

With ``engine = "casadi"`` (default) the RK4 step is a CasADi function of the symbolic right-hand side,
mapped over the sub-steps (``mapaccum``), so one call integrates a whole controller step; ``"numpy"``
evaluates the same equations with numpy (slow, used to cross-check).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from lmpcc.sim import double_track as dtm
from lmpcc.sim.params import DoubleTrackParams
from lmpcc.sim.plant import (
    SensedPlant,
    ActuatorCommand,
    Measurement,
    PlantFailure,
    PlantInitialState,
    PlantTruth,
    check_command,
    check_dt,
    find_failure,
)
from lmpcc.sim.sensors import Sensors
from lmpcc.vehicle.backend import NUMPY
from lmpcc.vehicle.integrators import rk4_step
from lmpcc.vehicle.params import VehicleParams

__all__ = ["DoubleTrackPlant", "DoubleTrackTruth"]


DoubleTrackTruth = PlantTruth
"""The double-track plant's truth (:class:`~lmpcc.sim.plant.PlantTruth`; ``state`` is the 15-vector of
:data:`lmpcc.sim.double_track.STATE_NAMES`)."""


def _named_state(x: np.ndarray) -> dict[str, float]:
    d = {n: float(v) for n, v in zip(dtm.STATE_NAMES, x)}
    d["beta"] = float(math.atan2(d["vy"], d["vx"])) if np.all(np.isfinite(x[[dtm.VX, dtm.VY]])) else math.nan
    return d


class DoubleTrackPlant(SensedPlant):
    """Double-track plant with Magic Formula tyres, wheel spin, actuator lags and noisy sensors.

    Args:
        params: plant configuration (default :class:`DoubleTrackParams()`: the sedan on mu = 1).

    Attributes:
        name: ``"double_track"``.
        params: the nominal :class:`VehicleParams` (what an MPC for this car should use).
        config: the full :class:`DoubleTrackParams`.
        model: the :class:`~lmpcc.sim.double_track.DoubleTrack` model.
    """

    name = "double_track"

    def __init__(self, params: DoubleTrackParams | None = None):
        config = DoubleTrackParams() if params is None else params
        if not isinstance(config, DoubleTrackParams):
            raise ValueError(f"DoubleTrackPlant: params = {params!r} is invalid: expected DoubleTrackParams")
        self.config = config
        self.params: VehicleParams = config.vehicle
        self.model = dtm.DoubleTrack(config)
        self.sensors = Sensors(config.sensors)
        self._maps: dict[int, ca.Function] = {}
        if config.engine == "casadi":
            x, u, h = ca.SX.sym("x", dtm.N_STATE), ca.SX.sym("u", dtm.N_INPUT), ca.SX.sym("h")
            self._rk4 = ca.Function("rk4", [x, u, h], [rk4_step(self.model.rhs, x, u, h)])
            self._outputs = self.model.casadi_outputs()
        self._x = self.model.initial_state()
        self._u = self._x[[dtm.DELTA, dtm.FXF, dtm.FXR]].copy()
        self._t = 0.0
        self._failure: PlantFailure | None = None
        self._truth: DoubleTrackTruth | None = None

    def __repr__(self) -> str:
        return f"DoubleTrackPlant(t={self._t:.3f}, engine={self.config.engine!r})"

    @property
    def time(self) -> float:
        """Current simulated time [s]."""
        return self._t

    # ------------------------------------------------------------------------------------------------
    def reset(self, x0: PlantInitialState | None = None, seed: int | None = None) -> Measurement:
        """Start at ``x0`` (default straight at 20 m/s) with t = 0; the command is held at the initial
        actuator state until the first step; the sensor noise restarts from ``seed`` (default the config's)."""
        self._x = self.model.initial_state(x0)
        self._u = self._x[[dtm.DELTA, dtm.FXF, dtm.FXR]].copy()
        self._t = 0.0
        self._failure = None
        self._truth = None
        self.sensors.reset(seed)
        self._check(self._x[None, :], 0.0, 0.0)
        return self.measure()

    def step(self, command: ActuatorCommand, dt: float) -> Measurement:
        """Hold ``command`` for ``dt`` [s] (RK4 sub-steps <= ``config.step``); return the new measurement.

        Raises :class:`PlantFailure` (and keeps raising it until :meth:`reset`) when the car spins, a
        state becomes non-finite or diverges.
        """
        if self._failure is not None:
            raise self._failure
        u = np.array(check_command(command, "DoubleTrackPlant.step"))
        h_total = check_dt(dt, "DoubleTrackPlant.step")
        n = max(1, int(math.ceil(h_total / self.config.step - 1e-9)))
        h = h_total / n
        if self.config.engine == "casadi":
            f = self._maps.get(n)
            if f is None:
                f = self._rk4.mapaccum("rk4_n", n)
                self._maps[n] = f
            with np.errstate(all="ignore"):
                traj = np.array(f(self._x, u, h)).T  # (n, 15)
        else:
            traj = np.empty((n, dtm.N_STATE))
            x = self._x
            with np.errstate(all="ignore"):
                for k in range(n):
                    x = rk4_step(lambda s, c: self.model.rhs(s, c, NUMPY), x, u, h)
                    traj[k] = x
        self._check(traj, self._t, h)
        self._x = traj[-1].copy()
        self._u = u
        self._t = self._t + h_total
        self._truth = None
        return self.measure()

    # ------------------------------------------------------------------------------------------------
    def _evaluate_truth(self) -> PlantTruth:
        x, u = self._x, self._u
        if self.config.engine == "casadi":
            y = np.array(self._outputs(x, u)).ravel()
            fz, kap, alp, fx, fy = (tuple(float(v) for v in y[4 * i: 4 * i + 4]) for i in range(5))
            ax, ay = float(y[20]), float(y[21])
        else:
            out = self.model.evaluate(x, u, NUMPY)
            fz, kap, alp, fx, fy = (tuple(float(v) for v in q) for q in (out.fz, out.kappa, out.alpha, out.fx, out.fy))
            ax, ay = float(out.ax), float(out.ay)
        return PlantTruth(
            t=self._t,
            X=float(x[dtm.X]),
            Y=float(x[dtm.Y]),
            psi=float(x[dtm.PSI]),
            vx=float(x[dtm.VX]),
            vy=float(x[dtm.VY]),
            r=float(x[dtm.R]),
            ax=ax,
            ay=ay,
            delta=float(x[dtm.DELTA]),
            fx_front=fx[0] + fx[1],
            fx_rear=fx[2] + fx[3],
            fy_front=fy[0] + fy[1],
            fy_rear=fy[2] + fy[3],
            beta=float(math.atan2(x[dtm.VY], x[dtm.VX])),
            fz=fz,
            kappa=kap,
            alpha=alp,
            fx_wheel=fx,
            fy_wheel=fy,
            omega=tuple(float(v) for v in x[dtm.OMEGA_FL: dtm.OMEGA_RR + 1]),
            command=tuple(float(v) for v in u),
            state=x.copy(),
        )

    def _check(self, traj: np.ndarray, t0: float, h: float) -> None:
        """Raise PlantFailure at the first sub-step of ``traj`` (rows at t0 + (k+1) h) that fails."""
        c = self.config
        wheel_speed = np.max(np.abs(traj[:, dtm.OMEGA_FL: dtm.OMEGA_RR + 1]), axis=1) * self.params.wheel_radius
        with np.errstate(all="ignore"):
            finite = np.all(np.isfinite(traj), axis=1)
        found = find_failure(
            traj[:, dtm.VX], traj[:, dtm.VY], traj[:, dtm.R], finite, wheel_speed,
            spin_beta=c.spin_beta, spin_check_speed=c.spin_check_speed, max_yaw_rate=c.max_yaw_rate,
            max_speed=c.max_speed,
        )
        if found is None:
            return
        k, reason = found
        t = t0 + (k + 1) * h if h > 0 else t0
        state = _named_state(traj[k])
        if not finite[k]:
            names = [n for n, v in zip(dtm.STATE_NAMES, traj[k]) if not np.isfinite(v)]
            reason = f"{reason} ({', '.join(names)})"
        self._failure = PlantFailure(t, reason, state)
        # Keep the last good state for inspection.
        if k > 0:
            self._x = traj[k - 1].copy()
        self._t = t
        self._truth = None
        raise self._failure
