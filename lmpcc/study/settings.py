"""What the paper's study runs: its controllers (as data), :class:`StudySettings` and the runs they name.

The controllers are data (:data:`CONTROLLERS`, :func:`controller_fields`): ``mpcc``, ``lmpcc-gp`` and
``lmpcc-stp``, the last two ``SimulationSpec(controller="lmpcc", model=<trained folder>)``; the ``oracle``
(:data:`BOUND`) predicts with the plant's own physics. A build whose ``SimulationSpec`` has no ``model`` field
(no L-MPCC) runs the study with the baseline and the oracle and marks the L-MPCC rows "not available in this
build" (:func:`lmpcc_available`). The ablations (:data:`ABLATIONS`) are each L-MPCC with one part of the
learned model taken away: ``<label>-mean`` (the learned mean only: no variance cost) and ``<label>-var`` (the
variance cost only: zero learned mean, the model's variance kept).

Two searches for the sweeps' limits (:class:`StudySettings`): the full study's grid (``sweep_speeds_kmh``)
bisected to ``resolution_kmh``; or, with ``window_kmh``, a search that starts at each controller's
``start_kmh`` and steps outward (1, 1, 2, 4 ... x the resolution) until it has a pass below a failure, then
bisects, never leaving the window (:func:`lmpcc.study.sweep.next_speed`). A limit found right at a window
edge is a bound, not a value, and the report says so.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lmpcc.config import check_range
from lmpcc.simulation.spec import PLANTS, SOLVER_CHOICES, SimulationSpec

__all__ = [
    "ABLATIONS",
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
ABLATIONS: dict[str, tuple[str, dict[str, str]]] = {
    "lmpcc-gp-mean": ("lmpcc-gp", {"variance": "none"}),
    "lmpcc-gp-var": ("lmpcc-gp", {"mean": "zero"}),
    "lmpcc-stp-mean": ("lmpcc-stp", {"variance": "none"}),
    "lmpcc-stp-var": ("lmpcc-stp", {"mean": "zero"}),
}
"""Ablation label -> (the L-MPCC it takes apart, the :class:`SimulationSpec` fields that do it): ``-mean`` keeps
the learned mean and drops the variance cost, ``-var`` keeps the variance cost with a zero learned mean."""


def lmpcc_available() -> bool:
    """Whether this build's ``simulate`` can run the L-MPCC (``SimulationSpec`` has a ``model`` field)."""
    from lmpcc.simulation import spec

    return "model" in {f.name for f in dataclasses.fields(SimulationSpec)} and "lmpcc" in spec.CONTROLLERS


def controller_fields(label: str, models: Mapping[str, Path | str] | None = None) -> dict[str, Any]:
    """The :class:`SimulationSpec` fields of a controller label: ``mpcc`` / ``oracle`` as they are, an L-MPCC
    label the ``lmpcc`` controller with its trained model folder, an ablation (:data:`ABLATIONS`) its L-MPCC's
    fields with the part it takes away."""
    if label in ("mpcc", "oracle"):
        return {"controller": label}
    if label in ABLATIONS:
        parent, change = ABLATIONS[label]
        return {**controller_fields(parent, models), **change}
    if label in MODEL_OF:
        if not lmpcc_available():
            raise ValueError(f"controller {label!r} is not available in this build (SimulationSpec has no 'model')")
        kind = MODEL_OF[label]
        if not models or kind not in models or models[kind] is None:
            raise ValueError(f"controller {label!r} needs the trained {kind!r} model, which is missing")
        return {"controller": "lmpcc", "model": str(Path(models[kind]).resolve())}
    allowed = CONTROLLERS + (BOUND,) + tuple(ABLATIONS)
    raise ValueError(f"controller = {label!r} is invalid: allowed {', '.join(map(repr, allowed))}")


@dataclass(frozen=True)
class StudySettings:
    """The study's settings (speeds in km/h as named, the rest SI).

    Attributes:
        plant: ``highfidelity`` or ``commonroad``.
        seeds: sensor-noise seeds of the sweeps (the closed-loop runs use the first).
        solver: MPCC solver of the sweeps and closed-loop runs (``rti``, the fast path, by default; ``ipopt``
            the paper's reference solver; ...).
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
        scenarios: the courses of the sweeps (``dlc-ca`` always: the critical speed and claim 5 are on it).
        window_kmh: (low, high) [km/h]: search each limit inside this window from ``start_kmh`` (module
            docstring) instead of bisecting the grid ``sweep_speeds_kmh``; None: the grid.
        start_kmh: ((controller label, speed [km/h]), ...): where the window search of a controller starts
            (a mapping is accepted); a label not listed starts at the window's centre.
        bound: sweep and run the oracle MPCC (the bound of ``limits.png``; no claim needs it).
        paper_case: run the closed loops at the paper's ``headline_kmh`` beside the critical speed (no claim
            needs them when the critical speed is found; they are the fallback when it is not).
        ablations: add the ablations (:data:`ABLATIONS`) to the closed loops at the critical speed.
    """

    plant: str = "highfidelity"
    seeds: tuple[int, ...] = (0, 1, 2)
    solver: str = "rti"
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
    scenarios: tuple[str, ...] = SCENARIOS
    window_kmh: tuple[float, float] | None = None
    start_kmh: tuple[tuple[str, float], ...] = ()
    bound: bool = True
    paper_case: bool = True
    ablations: bool = True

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
        self._check_search(o)

    def _check_search(self, o: str) -> None:
        """The courses, the window search and the switches (normalised: courses in :data:`SCENARIOS`' order,
        ``start_kmh`` as sorted pairs)."""
        courses = tuple(self.scenarios) if isinstance(self.scenarios, (tuple, list)) else ()
        if not courses or any(c not in SCENARIOS for c in courses) or HEADLINE_SCENARIO not in courses:
            raise ValueError(f"{o}.scenarios = {self.scenarios!r} is invalid: expected courses of "
                             f"{', '.join(map(repr, SCENARIOS))} including {HEADLINE_SCENARIO!r}")
        object.__setattr__(self, "scenarios", tuple(c for c in SCENARIOS if c in courses))
        for name in ("bound", "paper_case", "ablations"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{o}.{name} = {getattr(self, name)!r} is invalid: expected true or false")
        starts = self.start_kmh.items() if isinstance(self.start_kmh, Mapping) else self.start_kmh
        try:
            starts = tuple(sorted((str(k), float(v)) for k, v in starts))
        except (TypeError, ValueError):
            raise ValueError(f"{o}.start_kmh = {self.start_kmh!r} is invalid: expected (controller, km/h) "
                             "pairs") from None
        object.__setattr__(self, "start_kmh", starts)
        if self.window_kmh is None:
            if starts:
                raise ValueError(f"{o}.start_kmh = {self.start_kmh!r} is invalid without window_kmh: the grid "
                                 "search starts from sweep_speeds_kmh")
            return
        try:
            lo, hi = (float(v) for v in self.window_kmh)
        except (TypeError, ValueError):
            raise ValueError(f"{o}.window_kmh = {self.window_kmh!r} is invalid: expected (low, high) "
                             "in km/h") from None
        for v in (lo, hi):
            SimulationSpec(scenario="dlc-ca", speed_kmh=v)  # the simulator's speed range, with its message
        if not hi - lo >= self.resolution_kmh:
            raise ValueError(f"{o}.window_kmh = {self.window_kmh!r} is invalid: expected low < high, at least "
                             f"resolution_kmh = {self.resolution_kmh:g} km/h apart")
        object.__setattr__(self, "window_kmh", (lo, hi))
        for label, v in starts:
            if label not in CONTROLLERS + (BOUND,):
                raise ValueError(f"{o}.start_kmh: controller {label!r} is invalid: allowed "
                                 f"{', '.join(map(repr, CONTROLLERS + (BOUND,)))}")
            if not lo <= v <= hi:
                raise ValueError(f"{o}.start_kmh: {label} starts at {v:g} km/h, outside window_kmh = "
                                 f"({lo:g}, {hi:g})")

    def start_for(self, label: str) -> float:
        """Where the window search of controller ``label`` starts [km/h]: its ``start_kmh``, else the
        window's centre on the resolution's grid from the window's low end."""
        if self.window_kmh is None:
            raise ValueError("start_for: the study has no window_kmh (it bisects sweep_speeds_kmh)")
        given = dict(self.start_kmh)
        if label in given:
            return given[label]
        lo, hi = self.window_kmh
        return round(lo + self.resolution_kmh * math.floor((hi - lo) / (2 * self.resolution_kmh)), 6)

    @property
    def searched_kmh(self) -> tuple[float, float]:
        """(lowest, highest) speed the sweeps may test [km/h]: the window, or the grid's ends."""
        if self.window_kmh is not None:
            return self.window_kmh
        return min(self.sweep_speeds_kmh), max(self.sweep_speeds_kmh)


FULL = StudySettings()
"""The full study: three seeds, 5 km/h grid bisected to 1 km/h, the fast path (RTI; ``--solver ipopt`` runs
the paper's solver, whose verdicts docs/results.md compares), 300-point dictionaries, logs collected with
IPOPT."""


QUICK = StudySettings(
    solver="rti",
    scenarios=(HEADLINE_SCENARIO,),
    window_kmh=(64.0, 74.0),
    start_kmh=(("mpcc", 66.0), ("lmpcc-gp", 69.0), ("lmpcc-stp", 69.0)),
    bound=False,
    paper_case=False,
)
"""``--quick``: the questions of the full study with the fewest runs. Three seeds and the real-time-iteration
solver; only the DLC-CA sweeps (the critical speed and claim 5 are on DLC-CA), each limit searched at 1 km/h
inside 64-74 km/h, around the full study's critical speed (67 km/h on the fast path, 69 with IPOPT: docs/results.md). Each search starts at
the controller's median DLC-CA limit on the fast path with this version's models (MPCC 66, L-MPCC+GP 69,
L-MPCC+STP 69 km/h; docs/results.md, the quick main job): when the limits reproduce, a search costs two runs
per seed (the limit passes, 1 km/h more fails); when they do not, it steps outward and bisects, so the answer
does not depend on the start (pass / fail taken as monotone in speed, as the bisection does). The closed loops run at the critical speed only, for every
controller and the ablations; no oracle bound, no DLC sweeps, no 65 km/h case. A critical speed or a limit at
a window edge is reported as outside the window, and the claims it decides as not tested. The data and the
models are the full study's (IPOPT logs, 300-point dictionaries, 100 optimiser iterations): smaller models
and RTI-collected logs made the prediction worse."""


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


def critical_speed_status(sweep_summary: Mapping[str, Any], scenario: str = HEADLINE_SCENARIO,
                          controller: str = "mpcc") -> tuple[float | None, str]:
    """(:func:`critical_speed`, where it stands): ``found``; ``above`` (some seed never failed: the critical
    speed is above every speed that seed tested, value None); ``at or below`` (the seed that sets it failed
    at every speed it tested, so the critical speed is this value or lower); ``none`` (no result)."""
    cells = [r for r in sweep_summary.get("results", [])
             if r.get("scenario") == scenario and r.get("controller") == controller]
    if not cells:
        return None, "none"
    value = critical_speed(sweep_summary, scenario, controller)
    if value is None:
        return None, "above"
    setting = [r for r in cells if r.get("first_fail_kmh") == value]
    if all(r.get("limit_kmh") is None for r in setting):
        return value, "at or below"
    return value, "found"
