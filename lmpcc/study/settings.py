"""What the paper's study runs: its controllers (as data), :class:`StudySettings` and the runs they name.

The controllers are data (:data:`CONTROLLERS`, :func:`controller_fields`): ``mpcc``, ``lmpcc-gp`` and
``lmpcc-stp``, the last two ``SimulationSpec(controller="lmpcc", model=<trained folder>)``; the ``oracle``
(:data:`BOUND`) predicts with the plant's own physics. A build whose ``SimulationSpec`` has no ``model`` field
(no L-MPCC) runs the study with the baseline and the oracle and marks the L-MPCC rows "not available in this
build" (:func:`lmpcc_available`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lmpcc.config import check_range
from lmpcc.simulation.spec import PLANTS, SOLVER_CHOICES, SimulationSpec

__all__ = [
    "BOUND",
    "CONTROLLERS",
    "FULL",
    "HEADLINE_SCENARIO",
    "MODELS",
    "MODEL_OF",
    "QUICK",
    "SCENARIOS",
    "StudySettings",
    "controller_fields",
    "critical_speed",
    "lmpcc_available",
    "sim_spec",
]

CONTROLLERS: tuple[str, ...] = ("mpcc", "lmpcc-gp", "lmpcc-stp")
"""The study's controllers (labels), in the order of every table and figure."""
BOUND = "oracle"
"""The MPCC that predicts with the plant's own physics: the bound in ``limits.png``."""
MODEL_OF: dict[str, str] = {"lmpcc-gp": "gp", "lmpcc-stp": "stp"}
"""The trained model (``lmpcc train --model``) behind each L-MPCC label."""
MODELS: tuple[str, ...] = ("gp", "stp")
"""The trained models, one per L-MPCC label."""
SCENARIOS: tuple[str, ...] = ("dlc", "dlc-ca")
"""The courses of the sweeps."""
HEADLINE_SCENARIO = "dlc-ca"
"""The course of the closed-loop runs and of Fig. 1."""


def lmpcc_available() -> bool:
    """Whether this build's ``simulate`` can run the L-MPCC (``SimulationSpec`` has a ``model`` field)."""
    from lmpcc.simulation import spec

    return "model" in {f.name for f in dataclasses.fields(SimulationSpec)} and "lmpcc" in spec.CONTROLLERS


def controller_fields(label: str, models: Mapping[str, Path | str] | None = None) -> dict[str, Any]:
    """The :class:`SimulationSpec` fields of a controller label: ``mpcc`` / ``oracle`` as they are, an L-MPCC
    label the ``lmpcc`` controller with its trained model folder."""
    if label in ("mpcc", "oracle"):
        return {"controller": label}
    if label in MODEL_OF:
        if not lmpcc_available():
            raise ValueError(f"controller {label!r} is not available in this build (SimulationSpec has no 'model')")
        kind = MODEL_OF[label]
        if not models or kind not in models or models[kind] is None:
            raise ValueError(f"controller {label!r} needs the trained {kind!r} model, which is missing")
        return {"controller": "lmpcc", "model": str(Path(models[kind]).resolve())}
    raise ValueError(f"controller = {label!r} is invalid: allowed {', '.join(map(repr, CONTROLLERS + (BOUND,)))}")


@dataclass(frozen=True)
class StudySettings:
    """The study's settings (speeds in km/h as named, the rest SI).

    Attributes:
        plant: ``highfidelity`` or ``commonroad``.
        seeds: sensor-noise seeds of the sweeps (the closed-loop runs use the first).
        solver: MPCC solver of the sweeps and closed-loop runs (``ipopt`` | ``rti`` | ...).
        collect_solver: solver of the baseline MPCC that collects the training and test logs.
        headline_kmh: the paper's headline speed on DLC-CA (65 km/h).
        sweep_speeds_kmh: the sweeps' speed grid; refined by bisection to ``resolution_kmh``.
        resolution_kmh: bisection resolution [km/h].
        n_dict: dictionary points per channel of GP and STP.
        max_iter: optimiser iterations of the hyperparameter fits.
        detection_range: DLC-CA obstacle detection range [m] (None: the scenario's 15 m).
        estimator: the controllers' state (``kf`` | ``ideal`` | ``raw``).
        stp_min_deg_free: lower bound of the STP's Student-t nu (>= 2; :class:`TrainSpec.min_deg_free`).
        stp_init: starts of the STP's hyperparameter fit (:attr:`TrainSpec.init`). Default ``"both"``, as
            ``lmpcc train``: the GP's optimum and the fixed values, the higher log posterior kept
            (docs/fitting.md; docs/results.md has the four-seed measurement behind it).
        vehicle: the car (:attr:`lmpcc.simulation.spec.SimulationSpec.vehicle`): None (the plant's own),
            a name of :data:`lmpcc.sim.vehicles.VEHICLES` or :class:`VehicleParams`. ``bmw320i`` on the
            high-fidelity plant trains models that fit the commonroad plant's controller (the transfer study).
        t_max: simulated-time limit of every run [s] (:attr:`SimulationSpec.t_max`); None: each run drives the
            whole course. A few seconds make a smoke test of the pipeline (every stage and output in about a
            minute) whose numbers mean nothing: the runs end in ``timeout`` on the run-up.
    """

    plant: str = "highfidelity"
    seeds: tuple[int, ...] = (0, 1, 2)
    solver: str = "ipopt"
    collect_solver: str = "ipopt"
    headline_kmh: float = 65.0
    sweep_speeds_kmh: tuple[float, ...] = (60.0, 65.0, 70.0, 75.0)
    resolution_kmh: float = 1.0
    n_dict: int = 300
    max_iter: int = 100
    detection_range: float | None = None
    estimator: str = "kf"
    stp_min_deg_free: float = 2.0
    stp_init: str = "both"
    vehicle: Any = None
    t_max: float | None = None

    def __post_init__(self) -> None:
        o = type(self).__name__
        if self.plant not in PLANTS:
            raise ValueError(f"{o}.plant = {self.plant!r} is invalid: allowed {', '.join(map(repr, PLANTS))}")
        try:  # the simulator's check of the car on this plant, with its message
            SimulationSpec(plant=self.plant, vehicle=self.vehicle)
        except ValueError as exc:
            raise ValueError(str(exc).replace("SimulationSpec.", f"{o}.")) from None
        for name in ("solver", "collect_solver"):
            if getattr(self, name) not in SOLVER_CHOICES:
                raise ValueError(f"{o}.{name} = {getattr(self, name)!r} is invalid: allowed "
                                 f"{', '.join(map(repr, SOLVER_CHOICES))}")
        seeds = tuple(sorted({int(s) for s in self.seeds}))
        if not seeds or seeds[0] < 0:
            raise ValueError(f"{o}.seeds = {self.seeds!r} is invalid: expected at least one integer >= 0")
        object.__setattr__(self, "seeds", seeds)
        speeds = tuple(sorted({float(v) for v in self.sweep_speeds_kmh}))
        if not speeds:
            raise ValueError(f"{o}.sweep_speeds_kmh = {self.sweep_speeds_kmh!r} is invalid: give at least one speed")
        object.__setattr__(self, "sweep_speeds_kmh", speeds)
        for v in speeds + (self.headline_kmh,):
            SimulationSpec(scenario="dlc-ca", speed_kmh=v)  # the simulator's speed range, with its message
        check_range(o, "resolution_kmh", self.resolution_kmh, 0.0, 100.0, unit="km/h")
        if isinstance(self.n_dict, bool) or not isinstance(self.n_dict, int) or not 2 <= self.n_dict <= 5000:
            raise ValueError(f"{o}.n_dict = {self.n_dict!r} is invalid: expected an integer in [2, 5000]")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or not 1 <= self.max_iter <= 10000:
            raise ValueError(f"{o}.max_iter = {self.max_iter!r} is invalid: expected an integer in [1, 10000]")
        if self.detection_range is not None:
            check_range(o, "detection_range", self.detection_range, 0.0, 1e4, unit="m")
        if self.t_max is not None:
            check_range(o, "t_max", self.t_max, 0.0, 1e4, unit="s")
        check_range(o, "stp_min_deg_free", self.stp_min_deg_free, 2.0, 1e3, low_open=False)
        from lmpcc.learn.spec import INITS

        if self.stp_init not in INITS:
            raise ValueError(f"{o}.stp_init = {self.stp_init!r} is invalid: allowed {', '.join(map(repr, INITS))}")


FULL = StudySettings()
"""The full study: three seeds, 5 km/h grid bisected to 1 km/h, IPOPT, 300-point dictionaries."""


QUICK = StudySettings(seeds=(0,), solver="rti", sweep_speeds_kmh=(55.0, 65.0), resolution_kmh=5.0)
"""``--quick``: one seed, the speeds 55 and 65 km/h bisected to 5 km/h (at most three runs per course and
controller) and the real-time-iteration solver for the sweeps and closed loops. The data and the models are the
full study's (IPOPT logs, 300-point dictionaries, 100 optimiser iterations): smaller models and RTI-collected
logs made the prediction worse."""


def sim_spec(label: str, scenario: str, speed_kmh: float, seed: int, settings: StudySettings,
             models: Mapping[str, Path | str] | None = None) -> SimulationSpec:
    """The closed-loop run of controller ``label``; the same spec as the sweeps build for that run, so the
    two share cached runs."""
    return SimulationSpec(
        scenario=scenario,
        speed_kmh=float(speed_kmh),
        plant=settings.plant,
        vehicle=settings.vehicle,
        seed=int(seed),
        solver=settings.solver,
        detection_range=settings.detection_range if scenario == "dlc-ca" else None,
        estimator=settings.estimator,
        t_max=settings.t_max,
        **controller_fields(label, models),
    )


def critical_speed(sweep_summary: Mapping[str, Any], scenario: str = HEADLINE_SCENARIO,
                   controller: str = "mpcc") -> float | None:
    """The lowest speed at which ``controller`` fails at every seed of a sweep summary: the highest
    first-failing speed over the seeds (each seed fails from its first failure on, the bisection's
    monotonicity); None when some seed never failed or no result is there."""
    firsts = [r.get("first_fail_kmh") for r in sweep_summary.get("results", [])
              if r.get("scenario") == scenario and r.get("controller") == controller]
    if not firsts or any(v is None for v in firsts):
        return None
    return float(max(firsts))
