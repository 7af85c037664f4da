"""Closed-loop simulation: a controller at its sampling time drives a plant through a scenario.

Timing. At t_k = k T_s the controller receives the plant's :class:`Measurement` (noisy sensors, never
the true state) and returns a command; the plant holds it (zero-order hold) over [t_k, t_k + T_s)
and integrates at its own internal step. The plant is advanced in ``check_dt`` chunks so that its true
pose is sampled densely (100 Hz by default) for the footprint track check
(:func:`lmpcc.scenarios.check_footprint`); only the measurement after the last chunk reaches the
controller.

Ending. The run ends

- ``completed``: the CG passed the scenario's ``x_end``;
- ``loss_of_control``: the plant raised :class:`lmpcc.sim.PlantFailure` (spin, NaN, divergence); its
  time and reason are kept;
- ``failed``: the controller raised (a terminal failure; a failed solve that the controller handles by
  a fallback command is *not* terminal: it is logged with ``fallback = True`` and the run goes on), or
  returned no command;
- ``timeout``: ``t_max`` elapsed before ``x_end``;
- ``interrupted``: SIGINT or SIGTERM arrived (checked once per controller step, :mod:`lmpcc.interrupt`;
  the solve in flight finishes first); the log so far is kept.

State estimate. The controller never sees the raw sensors' v_x, v_y, r: ``estimator``
(:class:`lmpcc.estimation.StateEstimator`, default the causal kinematic Kalman filter) replaces them at
every step, and the log keeps both (``meas_*`` and ``est_*``); :meth:`RunResult.summary` reports the
estimate's error against the plant's truth.

A run *passes* when it completed and the footprint never left the track nor touched an obstacle.
Every controller step is one row of the log (:mod:`lmpcc.data.log`), including the step at which the
run ended.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pandas as pd

from lmpcc import interrupt
from lmpcc.config import check_range
from lmpcc.control.diagnostics import controller_row
from lmpcc.data import log as runlog

__all__ = ["STATUSES", "Controller", "FaultInjector", "RunResult", "estimator_errors", "run"]

STATUSES = ("completed", "loss_of_control", "failed", "timeout", "interrupted")
"""Possible values of :attr:`RunResult.status`."""


class Controller(Protocol):
    """What the closed loop needs from a controller (see :mod:`lmpcc.control.controller`)."""

    def reset(self, scenario: Any, measurement: Any) -> None: ...

    def solve(self, measurement: Any, t: float) -> Any: ...


@dataclass
class RunResult:
    """Outcome of :func:`run`.

    Attributes:
        log: one row per controller step, columns :data:`lmpcc.data.log.LOG_COLUMNS`.
        trajectory: the plant's true pose sampled every ``check_dt`` (columns t, X, Y, psi, vx, vy, r).
        status: one of :data:`STATUSES`.
        reason: why the run ended (human-readable).
        t_end: plant time at the end [s].
        track: the footprint check on ``trajectory`` (``TrackCheck``).
        metadata: scenario / controller / plant / speed / versions, as written to the log file.
        wall_time: wall-clock duration of the run [s].
        controller_log: one row per controller step of the controller's diagnostics (prioritisation, every
            cost term, learned means and propagated variances along the horizon, timings;
            :mod:`lmpcc.control.diagnostics`).
    """

    log: pd.DataFrame
    trajectory: pd.DataFrame
    status: str
    reason: str
    t_end: float
    track: Any
    metadata: dict[str, Any] = field(default_factory=dict)
    wall_time: float = 0.0
    controller_rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def controller_log(self) -> pd.DataFrame:
        return pd.DataFrame(self.controller_rows)

    @property
    def passed(self) -> bool:
        """Completed, and the footprint stayed on the track and off the obstacles."""
        return self.status == "completed" and bool(getattr(self.track, "passed", False))

    def summary(self) -> dict[str, Any]:
        """How the run ended: ``status``, ``reason``, ``passed``, ``t_end`` [s], ``n_steps``,
        ``n_fallbacks``, ``track`` (the footprint check as a dict), ``wall_time`` [s] and ``estimator``
        (:func:`estimator_errors`)."""
        return {
            "estimator": estimator_errors(self.log, self.metadata.get("estimator")),
            "status": self.status,
            "reason": self.reason,
            "passed": self.passed,
            "t_end": self.t_end,
            "n_steps": len(self.log),
            "n_fallbacks": int(self.log["fallback"].astype(bool).sum()) if len(self.log) else 0,
            "track": self.track.to_dict() if hasattr(self.track, "to_dict") else None,
            "wall_time": self.wall_time,
        }


class FaultInjector:
    """Wrap a controller and make chosen steps fail, to test how a closed loop copes.

    Args:
        controller: the wrapped controller.
        fail_steps: controller step indices (0-based) to fail.
        mode: ``"fallback"``: the step returns the previous command with ``fallback=True`` and status
            ``"injected_failure"`` (what a controller does after a failed solve); ``"raise"``: the
            step raises ``RuntimeError`` (a terminal controller failure).
    """

    def __init__(self, controller: Any, fail_steps: Iterable[int], mode: str = "fallback") -> None:
        if mode not in ("fallback", "raise"):
            raise ValueError(f"FaultInjector.mode = {mode!r} is invalid: allowed 'fallback', 'raise'")
        self.controller = controller
        self.fail_steps = frozenset(int(s) for s in fail_steps)
        self.mode = mode
        self._k = 0
        self._last: Any = None
        self.name = f"{getattr(controller, 'name', type(controller).__name__)}+faults"

    def __getattr__(self, item: str) -> Any:
        # Everything else (state_names, model hooks, ...) is the wrapped controller's.
        if item == "controller":  # not yet set (copy, unpickling): no recursion
            raise AttributeError(item)
        return getattr(self.controller, item)

    def reset(self, scenario: Any, measurement: Any) -> None:
        self._k = 0
        self._last = None
        self.controller.reset(scenario, measurement)

    def solve(self, measurement: Any, t: float) -> Any:
        k = self._k
        self._k += 1
        if k in self.fail_steps:
            if self.mode == "raise":
                raise RuntimeError(f"injected controller failure at step {k}")
            if self._last is not None:
                import dataclasses

                return dataclasses.replace(
                    self._last, status="injected_failure", fallback=True, solve_time=0.0, iterations=0
                )
        result = self.controller.solve(measurement, t)
        self._last = result
        return result


def _field(obj: Any, name: str) -> float:
    value = getattr(obj, name, math.nan)
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _truth_row(truth: Any) -> dict[str, float]:
    row = {f"true_{n}": _field(truth, n) for n in runlog.MEASURED_SIGNALS}
    row["true_beta"] = math.atan2(row["true_vy"], row["true_vx"]) if np.isfinite(row["true_vx"]) else math.nan
    return row


def _measurement_row(meas: Any, est: Any) -> dict[str, float]:
    row = {f"meas_{n}": _field(meas, n) for n in runlog.MEASURED_SIGNALS}
    row.update({f"est_{n}": _field(est, n) for n in runlog.ESTIMATED_STATES})
    return row


def estimator_errors(log: pd.DataFrame, setting: Any = None) -> dict[str, Any]:
    """The state estimate's error against the plant: ``mode`` (the estimator's), and per state
    (``vx``, ``vy``, ``r``) ``<state>_rms`` and ``<state>_max`` of est - true over the run [SI]."""
    out: dict[str, Any] = {"mode": (setting or {}).get("mode") if isinstance(setting, dict) else setting}
    for n in ("vx", "vy", "r"):
        e = (log[f"est_{n}"] - log[f"true_{n}"]).to_numpy(dtype=float) if len(log) else np.zeros(0)
        e = e[np.isfinite(e)]
        out[f"{n}_rms"] = float(np.sqrt(np.mean(e * e))) if e.size else None
        out[f"{n}_max"] = float(np.max(np.abs(e))) if e.size else None
    return out


def _model_outputs(controller: Any, meas: Any, result: Any) -> tuple[float, float, float]:
    """The controller model's (F_y,F, F_y,R) at the measurement and its one-step r prediction."""
    fy_f = fy_r = r_next = math.nan
    hook = getattr(controller, "model_lateral_forces", None)
    if callable(hook):
        forces = hook(meas, result.command)
        if forces is not None:
            fy_f, fy_r = (float(v) for v in forces)
    predicted = np.asarray(getattr(result, "predicted", np.zeros((0, 0))), dtype=float)
    names = tuple(getattr(controller, "state_names", ()) or ())
    if predicted.ndim == 2 and predicted.shape[0] >= 2 and "r" in names:
        r_next = float(predicted[1, names.index("r")])
    return fy_f, fy_r, r_next


def _default_t_max(scenario: Any) -> float:
    distance = float(scenario.x_end) - float(scenario.x_start)
    return 1.5 * max(distance, 1.0) / max(float(scenario.v_ref), 1.0) + 5.0


def run(
    controller: Any,
    plant: Any,
    scenario: Any,
    *,
    ts: float = 0.05,
    t_max: float | None = None,
    initial_state: Any = None,
    seed: int | None = None,
    check_dt: float = 0.01,
    progress: bool = True,
    metadata: dict[str, Any] | None = None,
    vehicle: Any = None,
    estimator: Any = None,
) -> RunResult:
    """Simulate ``controller`` on ``plant`` through ``scenario`` and log every controller step.

    Args:
        controller: has ``reset(scenario, measurement)`` and ``solve(measurement, t) -> ControlResult``.
        plant: a :class:`lmpcc.sim.Plant` (``reset``, ``step(command, dt)``, ``true_state()``, ``time``).
        scenario: a :class:`lmpcc.scenarios.Scenario`.
        ts: controller sampling time T_s [s].
        t_max: simulated-time limit [s]; default 1.5 x the scenario length at v_ref plus 5 s.
        initial_state: the plant's :class:`PlantInitialState`; default the scenario's ``start`` (pose and
            velocities, straight wheels, cruise drive force).
        seed: seed of the plant's sensor noise (None: the plant's default).
        check_dt: plant sampling interval for the footprint check [s]; T_s must be a multiple of it.
        progress: show a tqdm bar (simulated time).
        metadata: extra run metadata (scenario, controller, plant, speed ...) stored with the log.
        vehicle: parameters giving the footprint length and width; default ``plant.params``.
        estimator: a :class:`lmpcc.estimation.StateEstimator` (or its mode name); default ``"kf"``.
    """
    n_sub, t_max, vehicle = _checked_timing(ts, check_dt, t_max, scenario, plant, vehicle)
    estimator = _estimator(estimator)
    estimator.reset()
    wall0 = time.perf_counter()
    meas = plant.reset(_initial_state(scenario) if initial_state is None else initial_state, seed=seed)
    est = estimator.estimate(meas, plant.true_state())
    controller.reset(scenario, est)
    rec = _Recorder(plant)
    truth = rec.sample_truth()
    n_steps = int(math.ceil(t_max / ts - 1e-9))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, desc=str(getattr(scenario, "name", "run")), unit="step", leave=False)
    status, reason = "timeout", f"t_max = {t_max:g} s reached before x_end = {float(scenario.x_end):g} m"
    stops = interrupt.stop_on_signals()
    stops.__enter__()
    try:
        for k in range(n_steps):
            if interrupt.requested() is not None:
                status = "interrupted"
                reason = f"{interrupt.signal_name(interrupt.requested())} received; stopped at t = {plant.time:.3f} s"
                break
            command, failure = rec.control_step(controller, k, float(plant.time), truth, meas, est)
            if failure is not None:
                status, reason = "failed", failure
                break
            stepped = rec.hold(plant, command, n_sub, check_dt)
            if isinstance(stepped, str):
                status, reason = "loss_of_control", stepped
                break
            meas, truth = stepped
            est = estimator.estimate(meas, truth)
            if bar is not None:
                bar.update(1)
            if _field(truth, "X") >= float(scenario.x_end):
                status, reason = "completed", f"x_end = {float(scenario.x_end):g} m reached"
                break
    finally:
        stops.__exit__(None, None, None)
        if bar is not None:
            bar.close()
    return rec.result(controller, plant, scenario, vehicle, estimator, status, reason,
                      {"ts": ts, "check_dt": check_dt}, metadata, time.perf_counter() - wall0)


def _checked_timing(ts: float, check_dt: float, t_max: float | None, scenario: Any, plant: Any, vehicle: Any
                    ) -> tuple[int, float, Any]:
    """(plant chunks per controller step, t_max, the footprint's vehicle) after checking them."""
    check_range("run", "ts", ts, 0.0, 1.0, unit="s")
    check_range("run", "check_dt", check_dt, 0.0, ts, high_open=False, unit="s")
    n_sub = int(round(ts / check_dt))
    if abs(n_sub * check_dt - ts) > 1e-9 * ts:
        raise ValueError(f"run: ts = {ts!r} s is not a multiple of check_dt = {check_dt!r} s")
    t_max = _default_t_max(scenario) if t_max is None else t_max
    check_range("run", "t_max", t_max, 0.0, 1e5, unit="s")
    vehicle = vehicle if vehicle is not None else getattr(plant, "params", None)
    if vehicle is None:
        raise ValueError("run: vehicle is required when the plant has no .params (footprint size)")
    return n_sub, t_max, vehicle


def _estimator(estimator: Any) -> Any:
    from lmpcc.estimation import StateEstimator

    if estimator is None or isinstance(estimator, str):
        estimator = StateEstimator("kf" if estimator is None else estimator)
    if not callable(getattr(estimator, "estimate", None)):
        raise ValueError(f"run: estimator = {estimator!r} is invalid: expected a StateEstimator or a mode name")
    return estimator


def _initial_state(scenario: Any) -> Any:
    """The plant's initial state at the scenario's start (pose and velocities)."""
    from lmpcc.sim.plant import PlantInitialState

    st = scenario.start
    return PlantInitialState(X=st.X, Y=st.Y, psi=st.psi, vx=st.vx, vy=st.vy, r=st.r)


class _Recorder:
    """The log rows, controller rows and dense true trajectory of one run, and its two half-steps."""

    def __init__(self, plant: Any) -> None:
        self.plant = plant
        self.rows: list[dict[str, Any]] = []
        self.ctrl_rows: list[dict[str, Any]] = []
        self.traj: list[tuple[float, ...]] = []

    def sample_truth(self) -> Any:
        truth = self.plant.true_state()
        self.traj.append(
            (float(self.plant.time),) + tuple(_field(truth, n) for n in ("X", "Y", "psi", "vx", "vy", "r"))
        )
        return truth

    def control_step(self, controller: Any, k: int, t: float, truth: Any, meas: Any, est: Any
                     ) -> tuple[Any, str | None]:
        """Call the controller on the estimate and log the step: (command, None), or (None, why the run
        failed) when it raised or returned no command (the step is logged either way)."""
        row: dict[str, Any] = {"t": t, "step": k}
        row.update(_truth_row(truth))
        row.update(_measurement_row(meas, est))
        try:
            result = controller.solve(est, t)
        except Exception as exc:  # noqa: BLE001 -- any controller error ends the run, recorded
            reason = f"controller raised {type(exc).__name__}: {exc}"
            self.rows.append(_fill_failed(row, reason))
            return None, reason
        command = getattr(result, "command", None)
        if command is None:
            reason = f"controller returned no command (status {getattr(result, 'status', '?')!r})"
            self.rows.append(_fill_failed(row, reason))
            return None, reason
        predicted = np.asarray(getattr(result, "predicted", np.zeros((0, 0))), dtype=float)
        if predicted.ndim != 2:
            predicted = predicted.reshape(0, 0)
        fy_f, fy_r, r_next = _model_outputs(controller, est, result)
        row.update(
            cmd_delta=_field(command, "delta"),
            cmd_fx_front=_field(command, "fx_front"),
            cmd_fx_rear=_field(command, "fx_rear"),
            predicted=predicted.ravel(),
            predicted_nx=int(predicted.shape[1]) if predicted.size else 0,
            model_fy_front=fy_f,
            model_fy_rear=fy_r,
            model_r_next=r_next,
            status=str(getattr(result, "status", "")),
            solve_time=float(getattr(result, "solve_time", math.nan)),
            iterations=int(getattr(result, "iterations", 0) or 0),
            fallback=bool(getattr(result, "fallback", False)),
        )
        self.rows.append(row)
        self.ctrl_rows.append(controller_row(result, t, k))
        return command, None

    def hold(self, plant: Any, command: Any, n_sub: int, check_dt: float) -> tuple[Any, Any] | str:
        """Hold ``command`` on the plant for n_sub chunks of check_dt, sampling the truth after each:
        (the last measurement, the last truth), or why the plant failed."""
        from lmpcc.sim.plant import ActuatorCommand, PlantFailure

        row = self.rows[-1]
        # Any command type with delta / fx_front / fx_rear reaches the plant as an ActuatorCommand.
        actuator = (
            command
            if isinstance(command, ActuatorCommand)
            else ActuatorCommand(row["cmd_delta"], row["cmd_fx_front"], row["cmd_fx_rear"])
        )
        try:
            for _ in range(n_sub):
                meas = plant.step(actuator, check_dt)
                truth = self.sample_truth()
        except PlantFailure as exc:
            return (
                f"plant failure at t = {float(getattr(exc, 't', plant.time)):.3f} s: "
                f"{getattr(exc, 'reason', str(exc))}"
            )
        return meas, truth

    def result(self, controller: Any, plant: Any, scenario: Any, vehicle: Any, estimator: Any, status: str,
               reason: str, timing: dict[str, float], metadata: dict[str, Any] | None, wall_time: float
               ) -> RunResult:
        """The :class:`RunResult`: the footprint check on the dense trajectory, the log and its metadata."""
        from lmpcc.scenarios import check_footprint

        trajectory = pd.DataFrame(self.traj, columns=["t", "X", "Y", "psi", "vx", "vy", "r"])
        finite = trajectory.dropna(subset=["X", "Y", "psi"])
        track = check_footprint(
            scenario,
            finite["X"].to_numpy(),
            finite["Y"].to_numpy(),
            finite["psi"].to_numpy(),
            float(vehicle.length),
            float(vehicle.width),
        )
        frame = pd.DataFrame(self.rows, columns=runlog.column_names()) if self.rows else runlog.empty_log()
        meta = {
            "scenario": getattr(scenario, "name", type(scenario).__name__),
            "controller": getattr(controller, "name", type(controller).__name__),
            "plant": getattr(plant, "name", type(plant).__name__),
            **timing,
            "predicted_states": list(getattr(controller, "state_names", ()) or ()),
            "estimator": estimator.to_dict() if hasattr(estimator, "to_dict") else str(estimator),
            "sensors": _sensor_settings(plant),
            "status": status,
            "reason": reason,
        }
        meta.update(metadata or {})
        return RunResult(
            log=frame,
            trajectory=trajectory,
            status=status,
            reason=reason,
            t_end=float(plant.time),
            track=track,
            metadata=meta,
            wall_time=wall_time,
            controller_rows=self.ctrl_rows,
        )


def _sensor_settings(plant: Any) -> Any:
    sensors = getattr(plant, "sensors", None)
    params = getattr(sensors, "params", None)
    return params.to_dict() if hasattr(params, "to_dict") else None


def _fill_failed(row: dict[str, Any], reason: str) -> dict[str, Any]:
    # The step at which the controller gave up is logged too, with no command.
    row.update(
        cmd_delta=math.nan,
        cmd_fx_front=math.nan,
        cmd_fx_rear=math.nan,
        predicted=np.zeros(0),
        predicted_nx=0,
        model_fy_front=math.nan,
        model_fy_rear=math.nan,
        model_r_next=math.nan,
        status=f"failed: {reason}",
        solve_time=math.nan,
        iterations=0,
        fallback=False,
    )
    return row
