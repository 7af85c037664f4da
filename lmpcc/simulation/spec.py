"""What defines one closed-loop run: :class:`SimulationSpec` and the names it chooses from.

A spec is the unit of work of every study: :func:`lmpcc.simulation.runs.simulate` runs one, the runner
(:mod:`lmpcc.study.runner`) many, and its hash (:func:`lmpcc.study.cache.spec_key`) names the run's cached
folder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

from lmpcc.config import check_range
from lmpcc.scenarios.iso3888 import MAX_SPEED as _SCENARIO_MAX_SPEED

__all__ = ["CONTROLLERS", "PLANTS", "SCENARIOS", "SOLVER_CHOICES", "SPEED_RANGE_KMH", "SimulationSpec", "check_speed"]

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
        controller: ``mpcc``, ``lmpcc``, ``pursuit`` or ``oracle`` (:data:`CONTROLLERS`).
        plant: ``highfidelity`` (the project's double-track plant) or ``commonroad`` (multi-body).
        seed: sensor-noise seed.
        noise_stream: which noise the seed gives (:data:`lmpcc.sim.sensors.NOISE_STREAMS`): ``"seed"``
            (default: the seed's own stream, the same for every manoeuvre and speed, so controllers and speeds
            are compared under common random numbers) or ``"run"`` (a stream per seed, manoeuvre and speed,
            :func:`lmpcc.sim.sensors.run_noise_seed`: what ``lmpcc collect`` uses, so that training and test
            runs do not share their noise). :attr:`sensor_seed` is the seed the sensors get.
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
            cost, ``latent`` (default) | ``calibrated`` | ``capped`` | ``observed`` | ``none`` (no variance cost).
        mean: ``lmpcc`` only: ``learned`` (the model's mean in the prediction) or ``zero`` (the variance cost
            only: the study's ablation, :attr:`lmpcc.control.learned.LMPCCOptions.mean`).
        sensors: the plant's sensor settings (:class:`lmpcc.sim.SensorParams`; its seed is replaced by
            ``seed``); ``None``: the test-vehicle defaults.
        estimator: the state the controller gets (:data:`lmpcc.estimation.ESTIMATORS`): ``kf`` (causal
            kinematic Kalman filter, default), ``ideal`` (the plant's true v_x, v_y, r) or ``raw``.
        codegen: the MPCC's NLP derivatives as compiled C (:attr:`lmpcc.control.params.SolverParams.codegen`;
            ``ipopt`` / ``sqp`` / ``rti``): ``"auto"`` (default: compiled when a C compiler is found, else the
            interpreter after one warning), ``True`` or ``False``. An execution option: the same closed loop,
            so it is not part of the run's cache key.
        figure: draw ``run.png`` when the run is written (:func:`lmpcc.simulation.runs.write_run`). An output
            option, not part of the cache key: ``lmpcc simulate`` draws (a person looks at one run),
            ``lmpcc sweep`` only with ``--figures``; a run found in a cache keeps the files it was written
            with.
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
    codegen: bool | str = field(default="auto", metadata={"cache_key": False})
    figure: bool = field(default=True, metadata={"cache_key": False})
    max_failures: int | None = field(default=None, metadata={"cache_key": "non_default"})
    vehicle: Any = field(default=None, metadata={"cache_key": "non_default"})
    time_budget_ms: float | None = field(default=None, metadata={"cache_key": "non_default"})
    mean: str = field(default="learned", metadata={"cache_key": "non_default"})
    noise_stream: str = field(default="seed", metadata={"cache_key": "non_default"})

    CACHE_TYPE_NAME: ClassVar[str] = "lmpcc.experiments.simulate.SimulationSpec"
    """The type name every run's cache key holds (:func:`lmpcc.study.cache.spec_key`): the module this class
    was defined in when the study's runs were first cached. A key, not an import path: it stays, so runs
    cached before the class moved are still found."""

    def __post_init__(self) -> None:
        # one check after the other, in this order: with two bad fields the first one is named
        o = type(self).__name__
        self._check_model(o)
        self._check_sensing(o)
        self._check_names(o)
        self._check_solver(o)
        self._check_vehicle(o)
        self._check_times_and_road(o)

    @property
    def sensor_seed(self) -> int:
        """The seed of this run's sensor-noise stream (:attr:`noise_stream`)."""
        from lmpcc.sim.sensors import run_noise_seed

        return run_noise_seed(self.seed, self.scenario, self.speed_kmh, self.noise_stream)

    def _check_model(self, o: str) -> None:
        if self.controller == "lmpcc" and not self.model:
            raise ValueError(f"{o}.model = {self.model!r} is invalid: controller 'lmpcc' needs a model directory (--model DIR)")
        if self.model is not None and self.controller != "lmpcc":
            raise ValueError(
                f"{o}.model = {self.model!r} is invalid for controller {self.controller!r}: only 'lmpcc' takes a model"
            )
        from lmpcc.control.learned import EXPORT_CHOICES, MEAN_MODES, VARIANCE_MODES

        if self.variance not in VARIANCE_MODES:
            raise ValueError(
                f"{o}.variance = {self.variance!r} is invalid: allowed {', '.join(map(repr, VARIANCE_MODES))}"
            )
        if self.mean not in MEAN_MODES:
            raise ValueError(f"{o}.mean = {self.mean!r} is invalid: allowed {', '.join(map(repr, MEAN_MODES))}")
        if self.mean != "learned" and self.controller != "lmpcc":
            raise ValueError(f"{o}.mean = {self.mean!r} is invalid for controller {self.controller!r}: only 'lmpcc' "
                             "has a learned mean")
        if self.mean == "zero" and self.variance == "none":
            raise ValueError(f"{o}.mean = 'zero' is invalid with variance = 'none': nothing learned would be left")
        if self.export not in EXPORT_CHOICES:
            raise ValueError(f"{o}.export = {self.export!r} is invalid: allowed {', '.join(map(repr, EXPORT_CHOICES))}")

    def _check_sensing(self, o: str) -> None:
        from lmpcc.estimation import ESTIMATORS
        from lmpcc.sim.sensors import SensorParams

        if self.sensors is not None and not isinstance(self.sensors, SensorParams):
            raise ValueError(f"{o}.sensors = {self.sensors!r} is invalid: expected SensorParams or None")
        from lmpcc.sim.sensors import NOISE_STREAMS

        if self.noise_stream not in NOISE_STREAMS:
            raise ValueError(
                f"{o}.noise_stream = {self.noise_stream!r} is invalid: allowed {', '.join(map(repr, NOISE_STREAMS))}"
            )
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

    def _check_names(self, o: str) -> None:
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

    def _check_solver(self, o: str) -> None:
        if self.max_failures is not None and (
            isinstance(self.max_failures, bool) or not isinstance(self.max_failures, int)
            or not 1 <= self.max_failures <= 100000
        ):
            raise ValueError(f"{o}.max_failures = {self.max_failures!r} is invalid: expected None or an integer in [1, 100000]")
        from lmpcc.control.codegen import check_setting

        check_setting(o, self.codegen)
        if not isinstance(self.figure, bool):
            raise ValueError(f"{o}.figure = {self.figure!r} is invalid: expected True or False")
        if self.time_budget_ms is not None:
            if isinstance(self.time_budget_ms, bool) or not isinstance(self.time_budget_ms, (int, float)) \
                    or not 0 < self.time_budget_ms < math.inf:
                raise ValueError(f"{o}.time_budget_ms = {self.time_budget_ms!r} is invalid: expected None or a time in (0, inf) ms")
            if self.solver != "rti":
                raise ValueError(f"{o}.time_budget_ms = {self.time_budget_ms!r} is invalid with solver = {self.solver!r}: "
                                 "allowed with solver 'rti' only")
        if self.codegen is True and self.solver == "fatrop":
            raise ValueError(f"{o}.codegen = True is invalid with solver 'fatrop': allowed with 'ipopt', 'sqp', 'rti'")

    def _check_vehicle(self, o: str) -> None:
        if self.vehicle is None:
            return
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

    def _check_times_and_road(self, o: str) -> None:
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
        """What the run depends on beyond the fields (:func:`lmpcc.study.cache.spec_key`): the model
        folder's content, so a model retrained into the same folder is a new run, and with ``rti`` the fast
        path's revision (:data:`lmpcc.control.params.RTI_REVISION`), so a changed algorithm is a new run."""
        out: dict[str, Any] = {}
        if self.solver == "rti":
            from lmpcc.control.params import RTI_REVISION

            out["rti_revision"] = RTI_REVISION
        if self.model:
            from lmpcc.io import content_digest

            out["model"] = content_digest(self.model)
        return out or None
