"""One closed-loop run of a :class:`~lmpcc.simulation.spec.SimulationSpec`, and its run folder.

::

    from lmpcc.simulation import SimulationSpec, simulate, simulate_run

    summary = simulate(SimulationSpec(scenario="dlc-ca", speed_kmh=60, solver="rti"), out="runs/ca60")
    run = simulate_run(SimulationSpec(speed_kmh=55))         # in memory: run.result.log is the DataFrame

What ``lmpcc simulate`` runs. Output folder:

- ``log.parquet``: one row per controller step (schema :mod:`lmpcc.data.log`, metadata included);
- ``controller.arrow``: per step the controller's diagnostics -- prioritisation lambda, every cost term,
  the learned means and the propagated sigma^2_vy, sigma^2_r along the horizon, timings
  (:mod:`lmpcc.control.diagnostics`);
- ``summary.json``: the keys below;
- ``run.png`` (``SimulationSpec.figure``, on by default; ``lmpcc sweep`` only with ``--figures``): the
  trajectory with cones, lanes, edges, obstacles and the footprint at the first violation; speeds;
  steering and longitudinal forces.

The folder must be new, empty or an earlier ``simulate`` run's (a model folder, a cache's run folder or a
user's files are refused before the run: :class:`lmpcc.output_folder.OutputFolder`), and it is
replaced as a whole, so a rerun leaves only the new run's files.

``summary.json`` keys (SI units unless the key says ``_kmh``):

- ``command`` (``simulate``); ``scenario``, ``controller``, ``plant``: names; ``vehicle``: the car's name (null: the plant's own;
  ``custom``: a vehicle file), ``vehicle_params``: the nominal :class:`VehicleParams` every controller
  was given (``lmpcc train`` reads them from the logs); ``speed_kmh`` (entry speed as given), ``speed`` [m/s];
  ``seed``; ``noise_stream`` (``seed`` or ``run``: :attr:`SimulationSpec.noise_stream`) and ``sensor_seed``,
  the seed of the run's noise stream (also ``sensors.seed``); ``mu`` (plant friction override or null); ``solver``; ``detection_range`` [m] (dlc-ca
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

import math
import platform
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lmpcc.simulation.controller_pool import POOL, structure_key
from lmpcc.simulation.controllers import fast_path_edge_slots, make_controller, mpcc_params
from lmpcc.simulation.plants import make_plant
from lmpcc.simulation.spec import SimulationSpec

__all__ = ["SimulatedRun", "simulate", "simulate_run", "write_run"]


@dataclass
class SimulatedRun:
    """One run in memory: the closed loop's ``result`` (:class:`lmpcc.control.closed_loop.RunResult`: the log
    DataFrame, the trajectory, the track check), ``summary`` (summary.json's keys, module docstring; ``files``
    empty until the run is written), the ``scenario`` and the ``plant`` it drove."""

    result: Any
    summary: dict[str, Any]
    scenario: Any
    plant: Any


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
    spec: SimulationSpec, out: str | Path | None = None, *, progress: bool = True, figure: bool | None = None,
    reuse: bool = True,
) -> dict[str, Any]:
    """Run ``spec``; with ``out`` write log.parquet, summary.json and run.png there (``figure``: None follows
    ``spec.figure``). Returns the summary. ``reuse``: :func:`simulate_run`'s.

    ``out`` is checked and locked before the run (:class:`lmpcc.output_folder.OutputFolder`): a folder
    holding files ``simulate`` did not write (a model folder, a user's files) is refused, and so is one
    another process is writing. The run's files are built beside it and replace it as a whole, so a rerun
    (say a pursuit run into an MPCC run's folder) leaves only the new run's files, and a full disk or an
    error while writing leaves the old folder as it was."""
    if out is None:
        return _simulate(spec, None, progress=progress, figure=figure, reuse=reuse)
    from lmpcc.output_folder import OutputFolder

    with OutputFolder(out, "simulate") as folder:
        return _simulate(spec, folder.replace, progress=progress, figure=figure, reuse=reuse)


def simulate_run(spec: SimulationSpec, *, progress: bool = True, reuse: bool = True) -> SimulatedRun:
    """Build the plant, scenario and controller of ``spec`` and run the closed loop (nothing is written).

    ``reuse``: take the controller from :data:`lmpcc.simulation.controller_pool.POOL`, where an earlier run of
    this process with the same NLP structure left it (the same closed loop, without building it again);
    False builds a new one and keeps nothing."""
    from lmpcc.control.closed_loop import run as closed_loop
    from lmpcc.estimation import StateEstimator
    from lmpcc.scenarios import get_scenario

    plant = make_plant(spec.plant, mu=spec.mu, seed=spec.sensor_seed, sensors=spec.sensors, vehicle=spec.vehicle)
    extra = {} if spec.detection_range is None else {"detection_range": spec.detection_range}
    scenario = get_scenario(spec.scenario, spec.speed, plant.params, **extra)
    key, build = _controller_recipe(spec, plant, scenario)
    with POOL.lease(key if reuse else None, build) as controller:
        run_fields = _run_fields(spec, plant, scenario, controller)
        meta = {**run_fields, "versions": _versions()}
        result = closed_loop(
            controller,
            plant,
            scenario,
            ts=spec.ts,
            t_max=spec.t_max,
            seed=spec.sensor_seed,
            progress=progress,
            metadata=meta,
            estimator=StateEstimator(spec.estimator),
        )
    return SimulatedRun(result, _summary(spec, run_fields, meta["versions"], result, scenario, plant), scenario, plant)


def _controller_recipe(spec: SimulationSpec, plant: Any, scenario: Any) -> tuple[str | None, Callable[[], Any]]:
    """(structure key, builder) of the run's controller (:mod:`lmpcc.simulation.controller_pool`)."""
    options = dict(
        ts=spec.ts,
        solver=spec.solver,
        max_obstacles=len(scenario.obstacles),
        max_edges=fast_path_edge_slots(scenario, plant) if spec.solver == "rti" else None,
        codegen=spec.codegen,
        max_failures=spec.max_failures,
        solver_options=None if spec.time_budget_ms is None else {"time_budget": spec.time_budget_ms / 1e3},
    )
    learned = dict(model=spec.model, export=spec.export, variance=spec.variance, mean=spec.mean,
                   estimator=spec.estimator)
    key = None
    if spec.controller != "pursuit":
        params = mpcc_params(options["ts"], options["solver"], plant, options["max_obstacles"], options["codegen"],
                             options["max_failures"], options["solver_options"], options["max_edges"])
        key = structure_key(spec.controller, plant, params, **learned)
        options["codegen"] = params.solver.codegen  # resolved once: the key and the build agree

    def build() -> Any:
        return make_controller(spec.controller, plant, **options, **learned)

    return key, build


def _run_fields(spec: SimulationSpec, plant: Any, scenario: Any, controller: Any) -> dict[str, Any]:
    """What the run was: the summary's first keys, also the log's metadata."""
    from lmpcc.config import to_dict
    from lmpcc.sim.vehicles import vehicle_label

    return {
        "scenario": spec.scenario,
        "controller": spec.controller,
        "plant": spec.plant,
        "vehicle": vehicle_label(spec.vehicle),
        "vehicle_params": to_dict(plant.params),
        "speed_kmh": spec.speed_kmh,
        "speed": spec.speed,
        "seed": spec.seed,
        "noise_stream": spec.noise_stream,
        "sensor_seed": spec.sensor_seed,
        "mu": spec.mu,
        "solver": spec.solver,
        "detection_range": spec.detection_range,
        "obstacle_detection_range": getattr(scenario, "detection_range", None),
        "controller_params": _controller_params(controller),
        "model": _model_fields(controller, spec),
        "estimator": spec.estimator,
        "sensors": plant.sensors.params.to_dict(),
    }


def _summary(spec: SimulationSpec, run_fields: dict[str, Any], versions: dict[str, str], result: Any, scenario: Any,
             plant: Any) -> dict[str, Any]:
    """summary.json of a run (module docstring), ``files`` still empty."""
    from lmpcc.control.metrics import scenario_metrics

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
        "versions": versions,
        "files": {},
    }
    if spec.time_budget_ms is not None:
        st = result.log["status"].astype(str) if len(result.log) else None
        summary["time_budget"] = {
            "ms": spec.time_budget_ms,
            "steps": 0 if st is None else int(st.str.contains("time_budget|time budget").sum()),
        }
    return summary


def _simulate(spec: SimulationSpec, destination: Any, *, progress: bool, figure: bool | None, reuse: bool
              ) -> dict[str, Any]:
    """:func:`simulate`; ``destination()`` (when given) is a context that yields the folder to write into."""
    run = simulate_run(spec, progress=progress, reuse=reuse)
    if destination is not None:
        with destination() as out:
            write_run(out, run, spec, figure=figure)
    return run.summary


def write_run(out: Path, run: SimulatedRun, spec: SimulationSpec, *, figure: bool | None = None) -> None:
    """The run's files in the folder ``out`` (module docstring); ``run.summary["files"]`` lists them (the
    folder's ownership marker). ``figure``: draw run.png (None: ``spec.figure``); drawing takes about as
    long as the solves of a run, so sweeps draw only when asked."""
    from lmpcc.data.log import write_log, write_summary

    figure = spec.figure if figure is None else bool(figure)
    summary, result, plant = run.summary, run.result, run.plant
    write_log(out / "log.parquet", result.log, result.metadata)
    summary["files"]["log"] = "log.parquet"
    if any(math.isfinite(r.get("cost_contouring", math.nan)) for r in result.controller_rows):
        from lmpcc.control.diagnostics import write_controller_log

        write_controller_log(out / "controller.arrow", result.controller_rows)
        summary["files"]["controller_log"] = "controller.arrow"
    if figure:
        from lmpcc.simulation.plot import plot_run

        plot_run(
            result,
            run.scenario,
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
