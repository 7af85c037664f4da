"""``lmpcc simulate``: one closed-loop run of a controller on a plant through a scenario.

Example::

    lmpcc simulate --scenario dlc-ca --speed 60 --controller mpcc --plant highfidelity --out runs/ca60

Output folder:

- ``log.parquet``: one row per controller step (schema :mod:`lmpcc.data.log`, metadata included);
- ``controller.arrow``: per step the controller's diagnostics -- prioritisation lambda, every cost term,
  the learned means and the propagated sigma^2_vy, sigma^2_r along the horizon, timings
  (:mod:`lmpcc.control.diagnostics`);
- ``summary.json``: the keys below;
- ``run.png``: the trajectory with cones, lanes, edges, obstacles and the footprint at the first
  violation; speeds; steering and longitudinal forces.

The folder must be new, empty or an earlier ``simulate`` run's (a model folder, a cache's run folder or a
user's files are refused before the run: :class:`lmpcc.experiments.output.OutputFolder`), and it is
replaced as a whole, so a rerun leaves only the new run's files.

``summary.json`` keys (SI units unless the key says ``_kmh``):

- ``command`` (``simulate``); ``scenario``, ``controller``, ``plant``: names; ``vehicle``: the car's name (null: the plant's own;
  ``custom``: a vehicle file), ``vehicle_params``: the nominal :class:`VehicleParams` every controller
  was given (``lmpcc train`` reads them from the logs); ``speed_kmh`` (entry speed as given), ``speed`` [m/s];
  ``seed``; ``mu`` (plant friction override or null); ``solver``; ``detection_range`` [m] (dlc-ca
  override or null); ``obstacle_detection_range`` [m] (the one used; null: obstacles known from the
  start, or no obstacles); ``controller_params`` (the controller's parameters, e.g. every
  :class:`lmpcc.control.params.MPCCParams` field incl. ``steer_lag``/``fx_lag`` [s] and the solver);
  ``ts`` [s] controller sampling time; ``t_max`` [s].
- ``status`` (``completed`` | ``loss_of_control`` | ``failed`` | ``timeout`` | ``interrupted``: SIGINT or
  SIGTERM, the log so far is written and the command exits 130 / 143), ``reason``, ``passed``
  (completed and the footprint stayed on the track and off the obstacles), ``t_end`` [s].
- ``track``: the footprint check (``passed``, ``x_first`` [m] CG x at the first violation,
  ``boundary``, ``kind`` gate/edge/obstacle, ``side``, ``index``, ``excess`` [m], ``n_violating``).
- ``metrics``: :class:`lmpcc.control.metrics.RunMetrics` (peak sideslip [rad], peak lateral
  acceleration [m/s^2], RMS/max contouring error [m], minimum obstacle clearance [m], solve-time
  median/p95/max [s], fallbacks, mean speed in the manoeuvre section [m/s], model-mismatch RMS per
  channel [N, N, rad/s]).
- ``model`` (``lmpcc`` only, else null): ``dir``, ``digest`` (``sha256:`` over model.json and model.pt),
  ``kind`` (stp, gp, ...), ``options`` (:class:`lmpcc.control.learned.LMPCCOptions`).
- ``estimator`` (mode), ``sensors`` (every channel's noise settings and the seed,
  :class:`lmpcc.sim.SensorParams`); ``state_estimate``: the estimate's error against the plant's truth
  over the run, ``vx_rms``, ``vx_max``, ``vy_rms``, ``vy_max`` [m/s], ``r_rms``, ``r_max`` [rad/s].
- ``wall_time`` [s]; ``versions`` (lmpcc, python, numpy, casadi); ``files`` (paths written).
- ``time_budget`` (only with ``--time-budget``): ``ms``, the budget per solve, and ``steps``, the steps whose
  solve it ended.
"""

from __future__ import annotations

import argparse
import math
import platform
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lmpcc.config import check_range
from lmpcc.scenarios.iso3888 import MAX_SPEED as _SCENARIO_MAX_SPEED

__all__ = [
    "CONTROLLERS",
    "PLANTS",
    "SCENARIOS",
    "SimulationSpec",
    "make_controller",
    "make_plant",
    "plot_run",
    "register",
    "run",
    "simulate",
    "simulate_task",
]

CONTROLLERS = ("mpcc", "lmpcc", "pursuit", "oracle")
PLANTS = ("highfidelity", "commonroad")
SCENARIOS = ("dlc", "dlc-ca")
SPEED_RANGE_KMH = (10.0, round(_SCENARIO_MAX_SPEED * 3.6, 6))
"""Entry speeds [km/h] that ``simulate`` and ``sweep`` accept: the half-open interval (10, 180], the
courses' own limit (:data:`lmpcc.scenarios.iso3888.MAX_SPEED`, 50 m/s)."""


def check_speed(owner: str, value: float) -> None:
    """Raise ``ValueError`` unless ``value`` [km/h] is in :data:`SPEED_RANGE_KMH` (one rule for every command)."""
    lo, hi = SPEED_RANGE_KMH
    check_range(owner, "speed_kmh", value, lo, hi, high_open=False, unit="km/h")


SOLVER_CHOICES = ("ipopt", "rti", "sqp", "fatrop")
"""MPCC solver settings: a back-end of :mod:`lmpcc.control.solvers` with its defaults, or ``rti``
(:meth:`lmpcc.control.params.SolverParams.rti`, the adaptive real-time-iteration fast path)."""


@dataclass(frozen=True)
class SimulationSpec:
    """Everything that defines one run (km/h only in ``speed_kmh``; the rest SI).

    Attributes:
        scenario: ``dlc`` or ``dlc-ca``.
        speed_kmh: entry (reference) speed [km/h].
        controller: ``mpcc``, ``pursuit`` or ``oracle``.
        plant: ``highfidelity`` (the project's double-track plant) or ``commonroad`` (multi-body).
        seed: sensor-noise seed.
        t_max: simulated-time limit [s]; ``None``: 1.5 x the course length at the entry speed + 5 s.
        ts: controller sampling time [s].
        mu: tyre-road friction of the plant; ``None`` keeps the plant's default.
        solver: MPCC solver (:data:`SOLVER_CHOICES`; ignored by the pursuit controller).
        detection_range: ``dlc-ca`` only: obstacles become known to the controller within this distance of
            the vehicle's front [m]; ``None``: the scenario's default (15 m).
        model: ``lmpcc`` only (and required there): the trained model directory (``lmpcc train --out``).
        export: ``lmpcc`` only: how the learned terms enter the NLP, ``linearised`` (real time) or
            ``closed_form`` (:mod:`lmpcc.control.learned`).
        variance: ``lmpcc`` only: the Gaussian conversion of the learned variance for the propagated-variance
            cost, ``latent`` | ``capped`` | ``observed`` | ``none`` (no variance cost).
        sensors: the plant's sensor settings (:class:`lmpcc.sim.SensorParams`; its seed is replaced by
            ``seed``); ``None``: the test-vehicle defaults.
        estimator: the state the controller gets (:data:`lmpcc.estimation.ESTIMATORS`): ``kf`` (causal
            kinematic Kalman filter, default), ``ideal`` (the plant's true v_x, v_y, r) or ``raw``.
        codegen: the MPCC's NLP derivatives as compiled C (:attr:`lmpcc.control.params.SolverParams.codegen`;
            ``ipopt`` / ``sqp`` / ``rti``). An execution option: the same numbers, so it is not part of the
            run's cache key.
        max_failures: failed or late MPCC solves in a row after which the controller gives up (a terminal
            failure ends the run); ``None``: :attr:`lmpcc.control.params.SolverParams.max_consecutive_failures`
            (5). Data collection at the limit may want more: the shifted previous plan drives through the
            failures and later solves often succeed again.
        time_budget_ms: ``rti`` only: a wall-time budget per solve [ms]
            (:attr:`lmpcc.control.params.SolverParams.time_budget`); None: none. The run then depends on the
            machine's speed; ``summary.json`` counts the steps the budget ended (``time_budget.steps``).
    """

    scenario: str = "dlc"
    speed_kmh: float = 55.0
    controller: str = "mpcc"
    plant: str = "highfidelity"
    seed: int = 0
    t_max: float | None = None
    ts: float = 0.05
    mu: float | None = None
    solver: str = "ipopt"
    detection_range: float | None = None
    model: str | None = None
    export: str = "linearised"
    variance: str = "latent"
    sensors: Any = None
    estimator: str = "kf"
    codegen: bool = field(default=False, metadata={"cache_key": False})
    max_failures: int | None = field(default=None, metadata={"cache_key": "non_default"})
    vehicle: Any = field(default=None, metadata={"cache_key": "non_default"})
    time_budget_ms: float | None = field(default=None, metadata={"cache_key": "non_default"})

    def __post_init__(self) -> None:
        from lmpcc.estimation import ESTIMATORS
        from lmpcc.sim.sensors import SensorParams

        o = type(self).__name__
        if self.controller == "lmpcc" and not self.model:
            raise ValueError(f"{o}.model = {self.model!r} is invalid: controller 'lmpcc' needs a model directory (--model DIR)")
        if self.model is not None and self.controller != "lmpcc":
            raise ValueError(
                f"{o}.model = {self.model!r} is invalid for controller {self.controller!r}: only 'lmpcc' takes a model"
            )
        from lmpcc.control.learned import EXPORT_CHOICES, VARIANCE_MODES

        if self.variance not in VARIANCE_MODES:
            raise ValueError(
                f"{o}.variance = {self.variance!r} is invalid: allowed {', '.join(map(repr, VARIANCE_MODES))}"
            )
        if self.export not in EXPORT_CHOICES:
            raise ValueError(f"{o}.export = {self.export!r} is invalid: allowed {', '.join(map(repr, EXPORT_CHOICES))}")
        if self.sensors is not None and not isinstance(self.sensors, SensorParams):
            raise ValueError(f"{o}.sensors = {self.sensors!r} is invalid: expected SensorParams or None")
        if self.estimator not in ESTIMATORS:
            raise ValueError(
                f"{o}.estimator = {self.estimator!r} is invalid: allowed {', '.join(map(repr, ESTIMATORS))}"
            )
        if self.detection_range is not None:
            check_range(o, "detection_range", self.detection_range, 0.0, 1e4, unit="m")
            if self.scenario != "dlc-ca":
                raise ValueError(
                    f"{o}.detection_range = {self.detection_range!r} is invalid for scenario {self.scenario!r}: "
                    "only 'dlc-ca' has obstacles"
                )
        for name, allowed in (
            ("scenario", SCENARIOS),
            ("controller", CONTROLLERS),
            ("plant", PLANTS),
            ("solver", SOLVER_CHOICES),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"{o}.{name} = {getattr(self, name)!r} is invalid: "
                    f"allowed {', '.join(map(repr, allowed))}"
                )
        check_speed(o, self.speed_kmh)
        if self.max_failures is not None and (
            isinstance(self.max_failures, bool) or not isinstance(self.max_failures, int)
            or not 1 <= self.max_failures <= 100000
        ):
            raise ValueError(f"{o}.max_failures = {self.max_failures!r} is invalid: expected None or an integer in [1, 100000]")
        if not isinstance(self.codegen, bool):
            raise ValueError(f"{o}.codegen = {self.codegen!r} is invalid: expected True or False")
        if self.time_budget_ms is not None:
            if isinstance(self.time_budget_ms, bool) or not isinstance(self.time_budget_ms, (int, float)) \
                    or not 0 < self.time_budget_ms < math.inf:
                raise ValueError(f"{o}.time_budget_ms = {self.time_budget_ms!r} is invalid: expected None or a time in (0, inf) ms")
            if self.solver != "rti":
                raise ValueError(f"{o}.time_budget_ms = {self.time_budget_ms!r} is invalid with solver = {self.solver!r}: "
                                 "allowed with solver 'rti' only")
        if self.codegen and self.solver == "fatrop":
            raise ValueError(f"{o}.codegen = True is invalid with solver 'fatrop': allowed with 'ipopt', 'sqp', 'rti'")
        if self.vehicle is not None:
            from lmpcc.sim.vehicles import VEHICLES, resolve_vehicle
            from lmpcc.vehicle.params import VehicleParams

            if not isinstance(self.vehicle, VehicleParams) and self.vehicle not in VEHICLES:
                raise ValueError(
                    f"{o}.vehicle = {self.vehicle!r} is invalid: allowed None, {', '.join(map(repr, VEHICLES))} "
                    "or VehicleParams (a file is read into VehicleParams by resolve_vehicle)"
                )
            if self.plant == "commonroad":
                from lmpcc.sim.vehicles import COMMONROAD_IDS, commonroad_id

                if commonroad_id(resolve_vehicle(self.vehicle)) is None:
                    raise ValueError(
                        f"{o}.vehicle = {self.vehicle!r} is invalid for plant 'commonroad': it drives its own cars "
                        f"only ({', '.join(map(repr, COMMONROAD_IDS))})"
                    )
        if self.t_max is not None:
            check_range(o, "t_max", self.t_max, 0.0, 1e4, unit="s")
        check_range(o, "ts", self.ts, 0.0, 1.0, unit="s")
        if self.mu is not None:
            check_range(o, "mu", self.mu, 0.0, 2.0, high_open=False)
            if self.plant == "commonroad":
                raise ValueError(
                    f"{o}.mu = {self.mu!r} is invalid for plant 'commonroad': its tyre data fix the friction"
                )

    @property
    def speed(self) -> float:
        """Entry speed [m/s]."""
        return self.speed_kmh / 3.6

    def cache_inputs(self) -> dict[str, Any] | None:
        """What the run depends on beyond the fields (:func:`lmpcc.experiments.cache.spec_key`): the model
        folder's content, so a model retrained into the same folder is a new run, and with ``rti`` the fast
        path's revision (:data:`lmpcc.control.params.RTI_REVISION`), so a changed algorithm is a new run."""
        out: dict[str, Any] = {}
        if self.solver == "rti":
            from lmpcc.control.params import RTI_REVISION

            out["rti_revision"] = RTI_REVISION
        if self.model:
            from lmpcc.experiments.cache import content_digest

            out["model"] = content_digest(self.model)
        return out or None


def make_plant(name: str, *, mu: float | None = None, seed: int = 0, sensors: Any = None,
               vehicle: Any = None) -> Any:
    """The plant ``name`` (``highfidelity`` | ``commonroad``) with ``sensors`` (default: the test-vehicle
    defaults) seeded by ``seed``.

    ``vehicle`` (:func:`lmpcc.sim.vehicles.resolve_vehicle`: None, a name of
    :data:`lmpcc.sim.vehicles.VEHICLES`, a vehicle file or :class:`VehicleParams`) is the car: on the
    double-track plant any nominal vehicle (default the sedan), on the commonroad plant one of its own
    parameter sets (default the BMW 320i). ``mu`` (double-track plant only) sets the road friction *and*
    the nominal ``tyre.mu`` of the vehicle parameters the controllers are given: the MPC knows the road,
    the mismatch stays structural.
    """
    from lmpcc.sim.factory import make_plant as build
    from lmpcc.sim.vehicles import COMMONROAD_IDS, commonroad_id, resolve_vehicle

    params = resolve_vehicle(vehicle)
    if name == "highfidelity":
        if mu is not None:
            from lmpcc.config import replace
            from lmpcc.vehicle.params import VehicleParams

            base = params if params is not None else VehicleParams()
            params = replace(base, tyre=replace(base.tyre, mu=float(mu)))
        return build("double_track", seed=seed, vehicle=params, sensors=sensors)
    if name == "commonroad":
        if mu is not None:
            raise ValueError("--mu is invalid with --plant commonroad: its tyre data fix the friction")
        if params is None:
            return build("commonroad_mb", seed=seed, sensors=sensors)
        vid = commonroad_id(params)
        if vid is None:
            raise ValueError(
                f"vehicle = {vehicle!r} is invalid with plant 'commonroad': it drives its own cars only "
                f"({', '.join(COMMONROAD_IDS)}); other cars run on --plant highfidelity"
            )
        return build("commonroad_mb", seed=seed, sensors=sensors, vehicle_id=vid)
    raise ValueError(f"plant = {name!r} is invalid: allowed {', '.join(map(repr, PLANTS))}")


def _mpcc_params(ts: float, solver: str, plant: Any = None, max_obstacles: int | None = None,
                 codegen: bool = False, max_failures: int | None = None,
                 solver_options: Mapping[str, Any] | None = None, max_edges: int | None = None) -> Any:
    import dataclasses

    from lmpcc.control.params import MPCCParams, SolverParams
    from lmpcc.sim.factory import actuator_lags

    if solver not in SOLVER_CHOICES:
        raise ValueError(f"solver = {solver!r} is invalid: allowed {', '.join(map(repr, SOLVER_CHOICES))}")
    steer_lag, fx_lag = actuator_lags(plant)
    allowed = {f.name for f in dataclasses.fields(SolverParams)} - {"name"}
    unknown = sorted(set(solver_options or {}) - allowed)
    if unknown:
        raise ValueError(f"solver_options = {dict(solver_options or {})!r} is invalid: {', '.join(unknown)} "
                         f"not a SolverParams field (allowed: {', '.join(sorted(allowed))})")
    sp: dict[str, Any] = {"codegen": codegen, **dict(solver_options or {})}
    if max_failures is not None:
        sp["max_consecutive_failures"] = int(max_failures)
    extra: dict[str, Any] = {}
    if max_obstacles is not None:
        extra["max_obstacles"] = int(max_obstacles)
    if max_edges is not None:
        extra["max_edges"] = int(max_edges)
    return MPCCParams(
        ts=ts,
        solver=SolverParams.rti(**sp) if solver == "rti" else SolverParams(name=solver, **sp),
        steer_lag=steer_lag,
        fx_lag=fx_lag,
        **extra,
    )


def fast_path_edge_slots(scenario: Any, plant: Any) -> int:
    """Road-edge slots of the fast path's NLP for ``scenario``: the most the road ever fills
    (:func:`lmpcc.control.costs.edge_slots_needed`, at least 1), instead of ``MPCCParams.max_edges`` = 6.
    Slots that are never filled are constant rows that only cost HPIPM time: on DLC-CA (2 slots needed)
    the QP took 2.5 instead of 3.0 ms (measured, same run conditions). ``ipopt`` keeps the fixed 6 slots,
    with which the study's cached IPOPT runs were made (an interior point method's iterates see even a
    redundant row through its barrier term)."""
    from lmpcc.control import costs
    from lmpcc.control.params import MPCCParams

    n_max = MPCCParams().max_edges
    return max(1, costs.edge_slots_needed(tuple(getattr(scenario, "edges", ()) or ()), 0.5 * plant.params.length, n_max))


def make_controller(
    name: str,
    plant: Any,
    *,
    ts: float = 0.05,
    solver: str = "ipopt",
    max_obstacles: int | None = None,
    model: str | Path | Any = None,
    export: str = "linearised",
    variance: str = "latent",
    estimator: str | None = None,
    codegen: bool = False,
    max_failures: int | None = None,
    solver_options: Mapping[str, Any] | None = None,
    max_edges: int | None = None,
) -> Any:
    """The controller ``name`` set up for ``plant`` (its nominal parameters and actuator lags; the oracle
    its physics). ``max_obstacles`` sizes the MPCC's obstacle slots (default ``MPCCParams``'s 2);
    :func:`simulate` sizes them to the scenario, since every unused slot still costs its constraint rows
    in each solve (on the DLC, none instead of two: fast-path median 11.8 -> 8.9 ms). ``max_edges`` sizes
    the road-edge slots (default ``MPCCParams``'s 6); :func:`simulate` sizes them to the scenario on the
    fast path (:func:`fast_path_edge_slots`).

    ``lmpcc``: the L-MPCC with the trained ``model`` (a directory or a loaded ``MismatchModel``), built
    by :func:`lmpcc.control.learned.build_lmpcc` with ``export``; the model is checked against
    the plant's nominal parameters (and ``estimator`` when given). ``codegen``: compiled NLP derivatives
    (:attr:`lmpcc.control.params.SolverParams.codegen`); ``max_failures``: failed solves in a row before the
    MPCC gives up (None: the solver default); ``solver_options``: further :class:`SolverParams` fields over
    the solver's defaults (e.g. ``{"sqp_convexify": "regularize"}``: the RTI on CasADi's sqpmethod)."""
    if name == "pursuit":
        from lmpcc.control.pursuit import PursuitController

        return PursuitController(plant.params, ts=ts)
    if name == "mpcc":
        from lmpcc.control.controller import MPCCController
        from lmpcc.vehicle.single_track import SingleTrack

        return MPCCController(SingleTrack(plant.params, tyre="smooth"), _mpcc_params(ts, solver, plant, max_obstacles, codegen, max_failures, solver_options, max_edges), name="mpcc")
    if name == "lmpcc":
        from lmpcc.control.learned import LMPCCOptions, build_lmpcc

        if model is None:
            raise ValueError("controller = 'lmpcc' needs a model (--model DIR, a directory written by lmpcc train)")
        return build_lmpcc(
            model, plant.params, _mpcc_params(ts, solver, plant, max_obstacles, codegen, max_failures, solver_options, max_edges), LMPCCOptions(export=export, variance=variance),
            estimator=estimator,
        )
    if name == "oracle":
        from lmpcc.control.oracle import oracle_controller

        return oracle_controller(plant, ts=ts, params=_mpcc_params(ts, solver, plant, max_obstacles, codegen, max_failures, solver_options, max_edges))
    raise ValueError(f"controller = {name!r} is invalid: allowed {', '.join(map(repr, CONTROLLERS))}")


def _versions() -> dict[str, str]:
    import casadi
    import numpy

    from lmpcc import __version__

    return {
        "lmpcc": __version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "casadi": casadi.__version__,
    }


def _model_fields(controller: Any, spec: SimulationSpec) -> dict[str, Any] | None:
    """The learned model behind an L-MPCC: directory, digest, kind and how it enters the NLP (else None)."""
    if spec.controller != "lmpcc":
        return None
    from dataclasses import asdict

    opts = getattr(controller, "lmpcc_options", None)
    return {
        "dir": getattr(controller, "model_dir", spec.model),
        "digest": getattr(controller, "model_digest", None),
        "kind": getattr(controller, "model_kind", None),
        "options": asdict(opts) if opts is not None else None,
    }


def _controller_params(controller: Any) -> dict[str, Any] | None:
    """The controller's parameter dataclass as a dict (weights, horizon, lags, solver), or None."""
    from dataclasses import is_dataclass

    from lmpcc.config import to_dict

    params = getattr(controller, "params", None)
    return to_dict(params) if params is not None and is_dataclass(params) else None


def simulate(
    spec: SimulationSpec, out: str | Path | None = None, *, progress: bool = True, figure: bool = True
) -> dict[str, Any]:
    """Run ``spec``; with ``out`` write log.parquet, summary.json and run.png there. Returns the summary.

    ``out`` is checked and locked before the run (:class:`lmpcc.experiments.output.OutputFolder`): a folder
    holding files ``simulate`` did not write (a model folder, a user's files) is refused, and so is one
    another process is writing. The run's files are built beside it and replace it as a whole, so a rerun
    (say a pursuit run into an MPCC run's folder) leaves only the new run's files, and a full disk or an
    error while writing leaves the old folder as it was."""
    if out is None:
        return _simulate(spec, None, progress=progress, figure=figure)
    from lmpcc.experiments.output import OutputFolder

    with OutputFolder(out, "simulate") as folder:
        return _simulate(spec, folder.replace, progress=progress, figure=figure)


def _simulate(spec: SimulationSpec, destination: Any, *, progress: bool, figure: bool) -> dict[str, Any]:
    """:func:`simulate`; ``destination()`` (when given) is a context that yields the folder to write into."""
    from lmpcc.control.closed_loop import run as closed_loop
    from lmpcc.control.metrics import scenario_metrics
    from lmpcc.scenarios import get_scenario

    from lmpcc.config import to_dict
    from lmpcc.estimation import StateEstimator
    from lmpcc.sim.vehicles import vehicle_label

    plant = make_plant(spec.plant, mu=spec.mu, seed=spec.seed, sensors=spec.sensors, vehicle=spec.vehicle)
    extra = {} if spec.detection_range is None else {"detection_range": spec.detection_range}
    scenario = get_scenario(spec.scenario, spec.speed, plant.params, **extra)
    controller = make_controller(
        spec.controller,
        plant,
        ts=spec.ts,
        solver=spec.solver,
        max_obstacles=len(scenario.obstacles),
        max_edges=fast_path_edge_slots(scenario, plant) if spec.solver == "rti" else None,
        model=spec.model,
        export=spec.export,
        variance=spec.variance,
        estimator=spec.estimator,
        codegen=spec.codegen,
        max_failures=spec.max_failures,
        solver_options=None if spec.time_budget_ms is None else {"time_budget": spec.time_budget_ms / 1e3},
    )
    run_fields = {
        "scenario": spec.scenario,
        "controller": spec.controller,
        "plant": spec.plant,
        "vehicle": vehicle_label(spec.vehicle),
        "vehicle_params": to_dict(plant.params),
        "speed_kmh": spec.speed_kmh,
        "speed": spec.speed,
        "seed": spec.seed,
        "mu": spec.mu,
        "solver": spec.solver,
        "detection_range": spec.detection_range,
        "obstacle_detection_range": getattr(scenario, "detection_range", None),
        "controller_params": _controller_params(controller),
        "model": _model_fields(controller, spec),
        "estimator": spec.estimator,
        "sensors": plant.sensors.params.to_dict(),
    }
    meta = {**run_fields, "versions": _versions()}
    result = closed_loop(
        controller,
        plant,
        scenario,
        ts=spec.ts,
        t_max=spec.t_max,
        seed=spec.seed,
        progress=progress,
        metadata=meta,
        estimator=StateEstimator(spec.estimator),
    )
    metrics = scenario_metrics(result, scenario, length=plant.params.length, width=plant.params.width)
    summary: dict[str, Any] = {
        "command": "simulate",
        **run_fields,
        "ts": spec.ts,
        "t_max": spec.t_max,
        "status": result.status,
        "reason": result.reason,
        "passed": result.passed,
        "t_end": result.t_end,
        "track": result.track.to_dict(),
        "metrics": metrics.to_dict(),
        "state_estimate": result.summary()["estimator"],
        "wall_time": result.wall_time,
        "versions": meta["versions"],
        "files": {},
    }
    if spec.time_budget_ms is not None:
        st = result.log["status"].astype(str) if len(result.log) else None
        summary["time_budget"] = {
            "ms": spec.time_budget_ms,
            "steps": 0 if st is None else int(st.str.contains("time_budget|time budget").sum()),
        }
    if destination is not None:
        with destination() as out:
            _write_run(out, summary, result, scenario, plant, spec, figure)
    return summary


def _write_run(out: Path, summary: dict[str, Any], result: Any, scenario: Any, plant: Any, spec: SimulationSpec,
               figure: bool) -> None:
    """The run's files in ``out``; ``summary["files"]`` lists them (the folder's ownership marker)."""
    from lmpcc.data.log import write_log, write_summary

    write_log(out / "log.parquet", result.log, result.metadata)
    summary["files"]["log"] = "log.parquet"
    if any(math.isfinite(r.get("cost_contouring", math.nan)) for r in result.controller_rows):
        from lmpcc.control.diagnostics import write_controller_log

        write_controller_log(out / "controller.arrow", result.controller_rows)
        summary["files"]["controller_log"] = "controller.arrow"
    if figure:
        plot_run(
            result,
            scenario,
            out / "run.png",
            title=f"{spec.controller} on {spec.plant}, "
            f"{spec.scenario} at {spec.speed_kmh:g} km/h: {result.status}"
            f"{'' if result.passed else ' (not passed)'}",
            length=plant.params.length,
            width=plant.params.width,
        )
        summary["files"]["figure"] = "run.png"
    summary["files"]["summary"] = "summary.json"
    write_summary(out / "summary.json", summary)


def simulate_task(spec: SimulationSpec) -> Any:
    """:func:`simulate` as a runner task (:mod:`lmpcc.experiments.runner`): the run is written to a
    temporary folder on whichever machine runs it, and its files come back as bytes with the summary
    (:class:`lmpcc.experiments.cache.TaskOutput`)."""
    import contextlib
    import tempfile

    from lmpcc.experiments.cache import TaskOutput

    with tempfile.TemporaryDirectory(prefix="lmpcc-run-") as tmp:
        summary = _simulate(spec, lambda: contextlib.nullcontext(Path(tmp)), progress=False, figure=True)
        files = {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir()) if p.is_file()}
    return TaskOutput(result=summary, files=files)


def plot_run(
    result: Any, scenario: Any, path: str | Path, *, title: str = "", length: float = 4.8, width: float = 1.85
) -> Path:
    """Figure of a run: course and trajectory (top, the footprint at the first violation in red),
    speeds, angles (steering command and actual, sideslip), forces; written atomically."""
    import numpy as np

    from lmpcc.plotting import draw_footprints, draw_scenario, new_figure, save_figure

    log, traj = result.log, result.trajectory
    fig, axes = new_figure(4, 1, width=10.0, height=2.6, gridspec_kw={"height_ratios": [2.0, 1, 1, 1]})
    ax = axes[0]
    lanes = tuple(getattr(scenario, "lanes", ()) or ())
    # The manoeuvre with some run-up and run-out: where the track can be left.
    x_lo = (min(g.x_start for g in lanes) - 30.0) if lanes else float(scenario.x_start)
    x_hi = (max(g.x_end for g in lanes) + 30.0) if lanes else float(scenario.x_end)
    draw_scenario(
        ax, scenario, x_range=(max(x_lo, float(scenario.x_start)), min(x_hi, float(scenario.x_end)))
    )
    ax.plot(traj["X"], traj["Y"], color="tab:blue", lw=1.5, label="CG (plant)")
    if len(traj):
        draw_footprints(ax, traj["X"], traj["Y"], traj["psi"], length, width, every=25)
    track = result.track
    if track is not None and not track.passed and 0 <= track.index < len(traj):
        row = traj.iloc[int(track.index)]
        draw_footprints(
            ax, [row["X"]], [row["Y"]], [row["psi"]], length, width, every=1, color="tab:red", alpha=1.0
        )
        ax.annotate(
            f"{track.kind}: {track.boundary} ({track.side})",
            (row["X"], row["Y"]),
            fontsize=8,
            xytext=(5, 12),
            textcoords="offset points",
            color="tab:red",
        )
    ax.legend(loc="upper left", fontsize=7, ncol=3)
    ax.set_title(title, fontsize=10)

    t = log["t"].to_numpy(float)
    axes[1].plot(t, log["true_vx"] * 3.6, label="v_x true")
    axes[1].plot(t, log["meas_vx"] * 3.6, lw=0.6, alpha=0.7, label="v_x measured")
    axes[1].plot(t, log["true_vy"] * 3.6, label="v_y true")
    axes[1].axhline(scenario.v_ref * 3.6, color="0.5", ls="--", lw=0.8, label="v_ref")
    axes[1].set_ylabel("speed [km/h]")
    axes[2].plot(t, np.degrees(log["cmd_delta"]), label="delta command")
    axes[2].plot(t, np.degrees(log["true_delta"]), label="delta actual")
    axes[2].plot(t, np.degrees(log["true_beta"]), label="sideslip beta")
    axes[2].set_ylabel("angle [deg]")
    axes[3].plot(t, log["cmd_fx_front"] / 1e3, label="F_x,F command")
    axes[3].plot(t, log["cmd_fx_rear"] / 1e3, label="F_x,R command")
    axes[3].plot(t, log["true_fy_front"] / 1e3, lw=0.8, label="F_y,F true")
    axes[3].plot(t, log["true_fy_rear"] / 1e3, lw=0.8, label="F_y,R true")
    axes[3].set_ylabel("force [kN]")
    axes[3].set_xlabel("t [s]")
    fb = log["fallback"].to_numpy(bool)
    for a in axes[1:]:
        for tf in t[fb]:
            a.axvline(tf, color="tab:red", alpha=0.2, lw=0.8)
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=4)
    return save_figure(fig, path, dpi=110)


def add_sensor_arguments(p: argparse.ArgumentParser) -> None:
    """``--sensors FILE``, ``--sensor CHANNEL.FIELD=VALUE`` and ``--estimator``, shared by the commands that
    run the closed loop."""
    from lmpcc.estimation import ESTIMATORS

    p.add_argument(
        "--sensors",
        type=Path,
        default=None,
        metavar="FILE",
        help="sensor settings (TOML/YAML/JSON: a table per channel, e.g. [fy_front] outlier_prob = 0.1; "
        "channels not given keep the test-vehicle defaults of lmpcc.sim.sensors)",
    )
    p.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="CHANNEL.FIELD=VALUE",
        help="override one sensor setting, e.g. --sensor vy.sigma=0.02 --sensor r.outlier_prob=0 "
        "(fields: sigma, bias, outlier_prob, outlier_min, outlier_max, correlation_time [s]); repeatable",
    )
    p.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default="kf",
        help="state the controller gets: kf (kinematic Kalman filter on the sensors, default), "
        "ideal (the plant's true v_x, v_y, r: the paper's idealisation), raw (sensor channels as they are)",
    )


def sensors_from_args(args: argparse.Namespace) -> Any:
    """The :class:`SensorParams` that ``--sensors`` / ``--sensor`` describe (None when neither is given)."""
    from lmpcc.sim.sensors import SensorParams, load_sensor_params, with_overrides

    if getattr(args, "sensors", None) is None and not getattr(args, "sensor", None):
        return None
    base = load_sensor_params(args.sensors) if args.sensors is not None else SensorParams()
    return with_overrides(base, args.sensor)


def vehicle_from_args(args: argparse.Namespace) -> Any:
    """``--vehicle`` for a :class:`SimulationSpec`: None, a preset name as given, or a file read into
    :class:`VehicleParams` (so the run's cache key holds the parameters, not the path)."""
    from lmpcc.sim.vehicles import VEHICLES, resolve_vehicle

    value = getattr(args, "vehicle", None)
    if value is None or value in VEHICLES:
        return value
    return resolve_vehicle(value, "--vehicle")


def add_vehicle_argument(p: argparse.ArgumentParser) -> None:
    from lmpcc.sim.vehicles import VEHICLES

    p.add_argument(
        "--vehicle",
        default=None,
        metavar="NAME|FILE",
        help=f"the car: {', '.join(VEHICLES)} or a vehicle file (TOML/YAML/JSON); default the plant's own "
        "(highfidelity: sedan, commonroad: bmw320i). The same car on both plants gives the same nominal model",
    )


def add_plant_and_solver_arguments(p: argparse.ArgumentParser) -> None:
    """``--vehicle``, ``--mu``, ``--solver``, ``--detection-range`` and the sensor options, shared by
    ``simulate``, ``sweep`` and ``collect``."""
    add_sensor_arguments(p)
    add_vehicle_argument(p)
    p.add_argument("--mu", type=float, default=None, help="plant tyre-road friction (default: the plant's)")
    p.add_argument(
        "--solver",
        choices=SOLVER_CHOICES,
        default="ipopt",
        help="MPCC solver: ipopt (reference), rti (adaptive real-time iteration), sqp, fatrop",
    )
    p.add_argument(
        "--codegen",
        action="store_true",
        help="evaluate the MPCC's NLP derivatives as compiled C (ipopt, sqp, rti; needs a C compiler): the same "
        "numbers, faster solves; the first build of an NLP compiles for minutes, later ones load the cache "
        "($LMPCC_CODEGEN_CACHE, default ~/.cache/lmpcc/codegen)",
    )
    p.add_argument(
        "--time-budget",
        type=float,
        default=None,
        metavar="MS",
        help="rti: wall-time budget per MPCC solve [ms]: no SQP iteration predicted to end after it is started "
        "and the next step continues from the iterate (a hard real-time bound; results then depend on the "
        "machine's speed; default: none)",
    )
    p.add_argument(
        "--max-failures",
        type=int,
        default=None,
        metavar="N",
        help="failed MPCC solves in a row before the controller gives up and the run ends (default 5); "
        "the shifted previous plan drives in between",
    )
    p.add_argument(
        "--detection-range",
        type=float,
        default=None,
        help="dlc-ca: obstacles become known within this distance of the car's front [m] "
        "(default: the scenario's 15 m; a large value makes them known from the start)",
    )


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """``--model`` and ``--export`` of the L-MPCC, shared by ``simulate`` and ``sweep``."""
    from lmpcc.control.learned import EXPORT_CHOICES

    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="lmpcc: trained model directory (lmpcc train --out); exact GP -> L-MPCC+GP, stp -> L-MPCC+STP",
    )
    p.add_argument(
        "--export",
        choices=EXPORT_CHOICES,
        default="linearised",
        help="lmpcc: learned terms in the NLP, linearised (real time, default) or closed_form (exact); "
        "callback is refused with the reason",
    )
    from lmpcc.control.learned import VARIANCE_MODES

    p.add_argument(
        "--variance",
        choices=VARIANCE_MODES,
        default="latent",
        help="lmpcc: variance for the propagated-variance cost: latent sigma_f^2 (default), capped "
        "(+ Student-t noise with nu >= 4), observed (as trained) or none (no variance cost)",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="one closed-loop run of a controller on a plant through a scenario",
        description=(
            "Simulate one closed-loop run and write log.parquet, summary.json (keys in "
            "lmpcc.experiments.simulate) and run.png to --out."
        ),
    )
    p.add_argument("--scenario", choices=SCENARIOS, default="dlc", help="course (default: dlc)")
    p.add_argument("--speed", type=float, required=True, help="entry speed [km/h]")
    p.add_argument("--controller", choices=CONTROLLERS, default="mpcc", help="controller (default: mpcc)")
    add_model_arguments(p)
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default: 0)")
    p.add_argument(
        "--t-max", type=float, default=None, help="simulated-time limit [s] (default: from the course)"
    )
    p.add_argument("--ts", type=float, default=0.05, help="controller sampling time [s] (default: 0.05)")
    add_plant_and_solver_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    spec = SimulationSpec(
        scenario=args.scenario,
        speed_kmh=args.speed,
        controller=args.controller,
        plant=args.plant,
        seed=args.seed,
        t_max=args.t_max,
        ts=args.ts,
        mu=args.mu,
        solver=args.solver,
        detection_range=args.detection_range,
        model=None if args.model is None else str(args.model),
        export=args.export,
        variance=args.variance,
        sensors=sensors_from_args(args),
        estimator=args.estimator,
        codegen=args.codegen,
        max_failures=args.max_failures,
        vehicle=vehicle_from_args(args),
        time_budget_ms=args.time_budget,
    )
    from lmpcc import interrupt

    with interrupt.stop_on_signals():
        summary = simulate(spec, args.out, progress=not args.no_progress)
    m = summary["metrics"]
    tr = summary["track"]
    where = (
        ""
        if tr["passed"]
        else f"; left at x = {tr['x_first']} m ({tr['kind']} {tr['boundary']!r}, {tr['side']})"
    )
    print(
        f"{spec.controller} / {spec.plant} / {spec.scenario} @ {spec.speed_kmh:g} km/h: "
        f"{'PASSED' if summary['passed'] else 'FAILED'} [{summary['status']}: {summary['reason']}{where}]\n"
        f"  peak |beta| {math.degrees(m['peak_sideslip'] or 0.0):.2f} deg, peak |a_y| "
        f"{m['peak_lateral_acceleration'] or 0.0:.2f} m/s^2, "
        f"RMS e_con {m['rms_contouring_error'] or 0.0:.3f} m, "
        f"solve median/p95/max {1e3 * (m['solve_time_median'] or 0.0):.1f}/"
        f"{1e3 * (m['solve_time_p95'] or 0.0):.1f}/{1e3 * (m['solve_time_max'] or 0.0):.1f} ms, "
        f"fallbacks {m['n_fallbacks']}\n"
        f"  state estimate ({spec.estimator}): v_y RMS {1e3 * (summary['state_estimate']['vy_rms'] or 0.0):.1f} "
        f"mm/s (max {1e3 * (summary['state_estimate']['vy_max'] or 0.0):.1f}), r RMS "
        f"{1e3 * (summary['state_estimate']['r_rms'] or 0.0):.1f} mrad/s\n  wrote {args.out}"
    )
    if summary["status"] == "interrupted":
        return interrupt.exit_code() or 130
    return 0
