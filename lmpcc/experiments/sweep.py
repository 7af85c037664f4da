"""``lmpcc sweep``: the highest entry speed at which each controller passes a scenario.

Example::

    lmpcc sweep --scenario dlc dlc-ca --controller mpcc oracle --speeds 50:80:5 --bisect --out runs/sweep

Every (scenario, controller, seed, speed) is one :func:`lmpcc.experiments.simulate.simulate` run,
executed by :class:`lmpcc.experiments.runner.Runner`: in local worker processes (``--jobs``, default all
cores; an embedded Dask ``LocalCluster``) or on an existing Dask cluster (``--scheduler tcp://HOST:PORT``);
the results come back to this process and are written here. Each run has its own folder
``<out>/<scenario>/<controller>/seed<k>/<speed>kmh-<hash>/`` (log.parquet, summary.json, run.png,
spec.json, result.json), keyed by a hash of its full :class:`SimulationSpec`
(:mod:`lmpcc.experiments.cache`): a rerun reuses every run that completed with the same spec (``--force``
redoes them), so an interrupted sweep, bisection included, resumes where it stopped. SIGINT / SIGTERM
stop the workers, write the partial summary (``complete`` false) and exit 130 / 143.

Near the limit, pass or fail can turn on millimetres and so on the sensor noise (measured on the
DLC: the baseline MPCC's limit was 70, 67 and 68 km/h at seeds 0, 1, 2); ``--seeds`` runs every
speed (and bisection) at each seed and reports the limit per seed and its spread.

Limit speed. Passing need not be monotone in speed, so two numbers are reported per
(scenario, controller):

- ``limit_kmh``: the highest grid speed below which every grid speed passes (the first failure sets
  the limit); with ``--bisect`` it is refined between that speed and the first failing one down to
  ``--resolution`` km/h (default 1), assuming pass/fail is monotone inside that interval;
- ``highest_pass_kmh``: the highest speed that passed anywhere in the sweep.

``summary.json`` keys: ``scenarios``, ``controllers``, ``plant``, ``vehicle`` (the car's name or null),
``speeds_kmh`` (the grid), ``bisect``, ``resolution_kmh``, ``seed`` (null with several), ``seeds``, ``mu``, ``solver``, ``model`` (the
L-MPCC's model directory or null), ``export``, ``variance``, ``estimator``,
``sensors`` (the sensor settings, :class:`lmpcc.sim.SensorParams`), ``jobs``,
``scheduler`` (address or null), ``complete`` (false when stopped by a signal, or when runs could not run:
a cluster that lost its workers; exit 1 then), ``interrupted`` (``SIGINT`` / ``SIGTERM`` or null),
``stopped`` (why it is incomplete, or null), ``command`` (``sweep``), ``files`` (the files of the folder's
top it wrote: summary.json, table.txt), ``runs_cached`` / ``runs_done`` / ``runs_error`` (runs reused from the cache, run
now, raised), ``runs_incomplete`` (scenario, controller, seed, speed_kmh, state of each run not completed),
``wall_time`` [s]; ``limits``: per (scenario, controller) ``limit_kmh_by_seed`` ({seed: limit}),
``limit_kmh_min`` (null if some seed has no limit), ``limit_kmh_median``, ``limit_kmh_max``; and
``results``: a list with,
per (scenario, controller, seed): ``scenario``, ``controller``, ``seed``, ``limit_kmh``, ``first_fail_kmh``,
``highest_pass_kmh`` (null when nothing passed / failed), and ``runs``: per speed ``speed_kmh``,
``passed``, ``status`` (a run status of :mod:`lmpcc.control.closed_loop`, or ``error`` when the run
raised; ``reason`` then holds the exception), ``reason``, ``x_first`` [m], ``boundary``, ``side``,
``peak_sideslip`` [rad],
``mean_speed_dlc`` [m/s], ``solve_time_median`` [s], ``n_fallbacks``, ``state`` (``cached`` | ``done`` |
``error``), ``folder`` (relative to ``--out``).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc.config import check_range
from lmpcc.experiments.simulate import (
    CONTROLLERS,
    PLANTS,
    SCENARIOS,
    SPEED_RANGE_KMH,
    SimulationSpec,
    add_model_arguments,
    add_plant_and_solver_arguments,
    sensors_from_args,
    vehicle_from_args,
)
from lmpcc.sim.sensors import SensorParams

MAX_RUNS_WITHOUT_YES = 1000
"""Grids of more runs than this need ``--yes`` (``yes=True``)."""

MAX_SPEEDS = 1_000_000
"""``--speeds`` lists longer than this are refused outright."""

__all__ = ["format_table", "limit_speed", "parse_seeds", "parse_speeds", "register", "run", "run_sweep"]


def parse_speeds(text: str) -> list[float]:
    """``"50:80:5"`` -> [50, 55, ..., 80] (inclusive), ``"55,60,72"`` -> [55, 60, 72] [km/h]."""
    text = text.strip()
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise ValueError
            lo, hi, step = parts
            if not (step > 0 and hi >= lo):
                raise ValueError
            n = math.floor((hi - lo) / step + 1e-9)
            if n >= MAX_SPEEDS:
                raise OverflowError
            speeds = [round(lo + i * step, 6) for i in range(int(n) + 1)]
        else:
            speeds = sorted({float(p) for p in text.split(",") if p.strip()})
    except OverflowError:
        raise ValueError(
            f"--speeds = {text!r} is invalid: more than {MAX_SPEEDS} speeds; use a larger STEP"
        ) from None
    except ValueError:
        raise ValueError(
            f"--speeds = {text!r} is invalid: expected LOW:HIGH:STEP (HIGH >= LOW, STEP > 0) "
            "or a comma list, in km/h"
        ) from None
    if not speeds:
        raise ValueError(f"--speeds = {text!r} is invalid: no speed given")
    lo, hi = SPEED_RANGE_KMH
    for s in speeds:
        if not (math.isfinite(s) and lo < s <= hi):
            raise ValueError(f"--speeds: {s:g} km/h is invalid: allowed range ({lo:g}, {hi:g}] km/h")
    return speeds


def limit_speed(passed: dict[float, bool]) -> tuple[float | None, float | None, float | None]:
    """(limit, first failure, highest pass) of a {speed: passed} map; see the module docstring."""
    speeds = sorted(passed)
    limit = first_fail = None
    for s in speeds:
        if passed[s]:
            limit = s
        else:
            first_fail = s
            break
    passing = [s for s in speeds if passed[s]]
    return limit, first_fail, (max(passing) if passing else None)


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` or ``"0:4"`` (inclusive) -> sorted distinct sensor-noise seeds (integers >= 0)."""
    try:
        if ":" in text:
            lo, hi = (int(p) for p in text.split(":"))
            seeds = list(range(lo, hi + 1))
        else:
            seeds = sorted({int(p) for p in text.split(",") if p.strip()})
    except ValueError:
        raise ValueError(f"--seeds = {text!r} is invalid: expected a comma list or LOW:HIGH of integers") from None
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds = {text!r} is invalid: expected at least one integer >= 0")
    return seeds


def _layout(spec: SimulationSpec) -> str:
    """Readable part of a run's folder: ``<scenario>/<controller>/seed<k>/<speed>kmh`` (the spec hash is
    appended by the cache)."""
    return f"{spec.scenario}/{spec.controller}/seed{spec.seed}/{spec.speed_kmh:g}kmh"


_ROW_KEYS = ("x_first", "boundary", "side", "peak_sideslip", "mean_speed_dlc", "solve_time_median", "n_fallbacks")


def _row(spec: SimulationSpec, record: Any, out: Path | None) -> dict[str, Any]:
    """The sweep's line for one run: from its simulate summary, or an ``error`` line when it raised."""
    folder = None
    if record.folder is not None:
        folder = str(record.folder.relative_to(out)) if out is not None else str(record.folder)
    summary = record.result
    if summary is None:
        return {"speed_kmh": spec.speed_kmh, "passed": False, "status": "error", "reason": record.error,
                **{k: None for k in _ROW_KEYS}, "state": record.state, "folder": folder}
    if "metrics" not in summary:  # a stand-in task's own row
        return {**summary, "state": record.state, "folder": folder}
    m, tr = summary["metrics"], summary["track"]
    return {
        "speed_kmh": spec.speed_kmh,
        "passed": bool(summary["passed"]),
        "status": summary["status"],
        "reason": summary["reason"],
        "x_first": tr["x_first"],
        "boundary": tr["boundary"] or None,
        "side": tr["side"] or None,
        "peak_sideslip": m["peak_sideslip"],
        "mean_speed_dlc": m["mean_speed_dlc"],
        "solve_time_median": m["solve_time_median"],
        "n_fallbacks": m["n_fallbacks"],
        "state": record.state,
        "folder": folder,
    }


def _holding_out(fn: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
    """Run ``fn`` with its ``out`` folder checked and locked (:class:`lmpcc.experiments.output.OutputFolder`):
    a summary.json or table.txt there that a sweep did not write is refused, and so is a folder another
    process is writing, before any run."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> dict[str, Any]:
        if kwargs.get("out") is None:
            return fn(*args, **kwargs)
        from lmpcc.experiments.output import OutputFolder

        with OutputFolder(kwargs["out"], "sweep", whole=False):
            return fn(*args, **kwargs)

    return wrapper


@_holding_out
def run_sweep(
    scenarios: Sequence[str],
    controllers: Sequence[str],
    speeds: Iterable[float],
    *,
    plant: str = "highfidelity",
    bisect: bool = False,
    resolution: float = 1.0,
    jobs: int | None = None,
    seed: int | Sequence[int] = 0,
    t_max: float | None = None,
    mu: float | None = None,
    solver: str = "ipopt",
    detection_range: float | None = None,
    sensors: Any = None,
    estimator: str = "kf",
    model: str | Path | None = None,
    export: str = "linearised",
    variance: str = "latent",
    codegen: bool = False,
    max_failures: int | None = None,
    vehicle: Any = None,
    time_budget_ms: float | None = None,
    out: str | Path | None = None,
    progress: bool = True,
    scheduler: str | None = None,
    force: bool = False,
    yes: bool = False,
    log: Callable[[str], None] | None = None,
    task: Callable[[SimulationSpec], Any] | None = None,
) -> dict[str, Any]:
    """Run the grid (and the bisections) and return the sweep summary (module docstring keys).

    Runs go through :class:`lmpcc.experiments.runner.Runner` with the cache in ``out``: a run already
    complete there with the same spec is reused (``force`` redoes it). ``scheduler`` sends the runs to a
    Dask cluster; otherwise ``jobs`` local processes (default: all cores; 1: in this process). ``task``
    replaces :func:`~lmpcc.experiments.simulate.simulate_task` (tests). Every spec is built, and so
    checked, before the first run.
    """
    from lmpcc.experiments.cache import RunCache
    from lmpcc.experiments.runner import Runner
    from lmpcc.experiments.simulate import simulate_task
    from lmpcc.sim.vehicles import vehicle_label

    check_range("sweep", "resolution", resolution, 0.0, 250.0, unit="km/h")
    if jobs is None:
        jobs = os.cpu_count() or 1
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or jobs < 1:
        raise ValueError(f"--jobs = {jobs!r} is invalid: expected an integer >= 1 (default: all cores)")
    grid = sorted({float(s) for s in speeds})
    if not grid:
        raise ValueError("--speeds: no speed given")
    seeds = [int(seed)] if isinstance(seed, (int, np.integer)) else sorted({int(k) for k in seed})
    if not seeds or min(seeds) < 0:
        raise ValueError(f"seed = {seed!r} is invalid: expected integers >= 0")
    if not scenarios or not controllers:
        raise ValueError("sweep: give at least one --scenario and one --controller")
    by_seed = len(seeds) > 1
    n_grid = len(scenarios) * len(controllers) * len(seeds) * len(grid)
    if n_grid > MAX_RUNS_WITHOUT_YES and not yes:
        raise ValueError(
            f"sweep: the grid has {n_grid} runs ({len(scenarios)} scenario(s) x {len(controllers)} controller(s) x "
            f"{len(seeds)} seed(s) x {len(grid)} speed(s)), more than {MAX_RUNS_WITHOUT_YES}: "
            "pass --yes to run it"
        )
    out_path = Path(out) if out is not None else None

    # --detection-range applies to the obstacle course; with only courses it does not apply to, the spec
    # refuses it as `simulate` does.
    has_obstacles = "dlc-ca" in scenarios

    def make_spec(s: str, c: str, k: int, v: float) -> SimulationSpec:
        dr = detection_range if (s == "dlc-ca" or not has_obstacles) else None
        lm = c == "lmpcc"
        return SimulationSpec(scenario=s, speed_kmh=v, controller=c, plant=plant, seed=k, t_max=t_max, mu=mu,
                              solver=solver, detection_range=dr, sensors=sensors, estimator=estimator,
                              model=str(model) if lm and model is not None else None, export=export,
                              variance=variance, codegen=codegen, max_failures=max_failures,
                              vehicle=vehicle, time_budget_ms=time_budget_ms)

    grid_keys = [(s, c, k, v) for s in scenarios for c in controllers for k in seeds for v in grid]
    grid_specs = [make_spec(*key) for key in grid_keys]  # refuses a bad option before any run
    wall0 = time.perf_counter()
    runs: dict[tuple[str, str, int], dict[float, dict[str, Any]]] = {
        (s, c, k): {} for s in scenarios for c in controllers for k in seeds
    }
    incomplete: list[dict[str, Any]] = []
    counts = {"cached": 0, "done": 0, "error": 0}
    cache = RunCache(out_path, layout=_layout) if out_path is not None else None
    runner = Runner(cache, jobs=int(jobs), scheduler=scheduler, force=force, progress=progress, desc="sweep",
                    log=log)

    def execute(keys_speeds: list[tuple[str, str, int, float]], specs: list[SimulationSpec] | None = None) -> None:
        specs = specs or [make_spec(*key) for key in keys_speeds]
        records = runner.run(specs, task or simulate_task)
        for (s, c, k, v), spec, rec in zip(keys_speeds, specs, records):
            if rec.state in counts:
                counts[rec.state] += 1
                runs[(s, c, k)][v] = _row(spec, rec, out_path)
            else:
                incomplete.append({"scenario": s, "controller": c, "seed": k, "speed_kmh": v, "state": rec.state})

    with runner:
        execute(grid_keys, grid_specs)
        while bisect and runner.interrupted is None and runner.lost is None:
            # Bisection rounds run all (scenario, controller, seed) together, one speed each; the runs
            # already in the cache come back from it, so an interrupted bisection resumes where it was.
            pending = []
            for key, by_speed in runs.items():
                limit, first_fail, _ = limit_speed({v: r["passed"] for v, r in by_speed.items()})
                if limit is None or first_fail is None or first_fail - limit <= resolution + 1e-9:
                    continue
                mid = limit + resolution * math.floor((first_fail - limit) / (2 * resolution) + 0.5)
                mid = min(max(mid, limit + resolution), first_fail - resolution)
                if mid in by_speed:
                    continue
                pending.append((key[0], key[1], key[2], round(mid, 6)))
            if not pending:
                break
            execute(pending)

    from lmpcc import interrupt

    stopped = runner.interrupted
    results = []
    for (s, c, k), by_speed in runs.items():
        limit, first_fail, highest = limit_speed({v: r["passed"] for v, r in by_speed.items()})
        results.append(
            {
                "scenario": s,
                "controller": c,
                "seed": k,
                "limit_kmh": limit,
                "first_fail_kmh": first_fail,
                "highest_pass_kmh": highest,
                "runs": [by_speed[v] for v in sorted(by_speed)],
            }
        )
    summary = {
        "command": "sweep",
        "scenarios": list(scenarios),
        "controllers": list(controllers),
        "plant": plant,
        "vehicle": vehicle_label(vehicle),
        "speeds_kmh": grid,
        "bisect": bisect,
        "resolution_kmh": resolution,
        "seed": seeds[0] if not by_seed else None,
        "seeds": seeds,
        "mu": mu,
        "solver": solver,
        "estimator": estimator,
        "model": None if model is None else str(model),
        "export": export,
        "variance": variance,
        "sensors": (sensors if sensors is not None else SensorParams()).to_dict(),
        "detection_range": detection_range,
        "jobs": int(jobs),
        "scheduler": scheduler,
        "complete": stopped is None and not incomplete,
        "interrupted": interrupt.signal_name(stopped) or None,
        "stopped": interrupt.signal_name(stopped) or runner.lost or (f"{len(incomplete)} run(s) not run"
                                                                       if incomplete else None),
        "runs_cached": counts["cached"],
        "runs_done": counts["done"],
        "runs_error": counts["error"],
        "runs_incomplete": incomplete,
        "wall_time": time.perf_counter() - wall0,
        "results": results,
        "limits": _limits_over_seeds(results, scenarios, controllers),
    }
    if out_path is not None:
        import json

        from lmpcc.io import atomic_write_many, plain_json

        summary["files"] = ["summary.json", "table.txt"]
        # both or neither: a full disk must not leave a new table beside the old summary
        atomic_write_many({out_path / "summary.json": (json.dumps(plain_json(summary), indent=2) + "\n").encode(),
                           out_path / "table.txt": (format_table(summary) + "\n").encode()})
    return summary


def _limits_over_seeds(
    results: list[dict[str, Any]], scenarios: Sequence[str], controllers: Sequence[str]
) -> list[dict[str, Any]]:
    """Per (scenario, controller): the limit at each seed and its min / median / max over the seeds (a
    seed whose lowest speed already failed counts as no limit: null, and the statistics use the rest)."""
    out = []
    for s in scenarios:
        for c in controllers:
            by_seed = {r["seed"]: r["limit_kmh"] for r in results if r["scenario"] == s and r["controller"] == c}
            vals = [v for v in by_seed.values() if v is not None]
            out.append(
                {
                    "scenario": s,
                    "controller": c,
                    "limit_kmh_by_seed": {str(k): v for k, v in sorted(by_seed.items())},
                    "limit_kmh_min": min(vals) if len(vals) == len(by_seed) else None,
                    "limit_kmh_median": float(np.median(vals)) if vals else None,
                    "limit_kmh_max": max(vals) if vals else None,
                }
            )
    return out


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:g}"


def format_table(summary: dict[str, Any]) -> str:
    """Plain-text table: one line per (scenario, controller[, seed]) with the limit speeds and the runs;
    with several seeds, the limit's min / median / max over them below."""
    multi = len(summary.get("seeds", [0])) > 1
    lines = [
        f"{'scenario':<8} {'controller':<10} {'seed':>4} {'limit':>7} {'1st fail':>8} {'max pass':>8}"
        "  runs (km/h: result)",
        "-" * 100,
    ]
    for r in summary["results"]:
        cells = []
        for run_ in r["runs"]:
            if run_["passed"]:
                mark = "pass"
            elif run_["status"] == "completed":
                mark = f"off@{run_['x_first']:.1f}" if run_["x_first"] is not None else "off"
            else:
                mark = run_["status"]
            cells.append(f"{run_['speed_kmh']:g}:{mark}")
        lines.append(
            f"{r['scenario']:<8} {r['controller']:<10} {r['seed']:>4} {_fmt(r['limit_kmh']):>7} "
            f"{_fmt(r['first_fail_kmh']):>8} {_fmt(r['highest_pass_kmh']):>8}  {' '.join(cells)}"
        )
    if multi:
        lines.append("")
        lines.append(f"{'scenario':<8} {'controller':<10} limit over seeds: min / median / max [km/h]")
        for agg in summary["limits"]:
            lines.append(
                f"{agg['scenario']:<8} {agg['controller']:<10} {_fmt(agg['limit_kmh_min'])} / "
                f"{_fmt(agg['limit_kmh_median'])} / {_fmt(agg['limit_kmh_max'])}"
            )
    lines.append("limit = highest speed with every lower tested speed passing; speeds in km/h")
    if summary.get("complete") is False:
        missing = summary.get("runs_incomplete", [])
        why = f"stopped by {summary['interrupted']}" if summary.get("interrupted") else summary.get("stopped")
        lines.append(
            f"INCOMPLETE: {why}; {summary.get('runs_cached', 0)} run(s) from the "
            f"cache, {summary.get('runs_done', 0)} run(s) completed now, {len(missing)} not completed: "
            + ", ".join(f"{m['scenario']}/{m['controller']}/seed{m['seed']}/{m['speed_kmh']:g}" for m in missing)
            + "; rerun the same command to resume"
        )
    return "\n".join(lines)


def _arg_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """``parse`` for argparse: its own message reaches the user (not "invalid parse_speeds value")."""

    def wrapped(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    wrapped.__name__ = parse.__name__
    return wrapped


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="highest entry speed each controller passes, over a speed range (parallel runs)",
        description=(
            "Run a speed range for each scenario and controller in parallel processes (or on a Dask cluster, "
            "--scheduler) and report the highest passing speed (table.txt and summary.json in --out; keys in "
            "lmpcc.experiments.sweep). Runs already complete in --out with the same spec are reused."
        ),
    )
    p.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=["dlc"], help="course(s)")
    p.add_argument("--controller", nargs="+", choices=CONTROLLERS, default=["mpcc"], help="controller(s)")
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    p.add_argument(
        "--speeds",
        type=_arg_type(parse_speeds),
        default=parse_speeds("50:80:5"),
        help="entry speeds [km/h]: LOW:HIGH:STEP (inclusive) or a comma list (default: 50:80:5)",
    )
    p.add_argument(
        "--bisect", action="store_true", help="refine the limit between the last pass and first failure"
    )
    p.add_argument("--resolution", type=float, default=1.0, help="bisection resolution [km/h] (default: 1)")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes, >= 1 (default: all cores)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run on an existing Dask cluster, e.g. tcp://HOST:8786 ('dask scheduler', 'dask worker ADDRESS'); "
        "results come back here and are written to --out (default: local processes)",
    )
    p.add_argument("--force", action="store_true", help="redo runs already complete in --out")
    p.add_argument("--yes", action="store_true", help=f"run grids of more than {MAX_RUNS_WITHOUT_YES} runs")
    seed = p.add_mutually_exclusive_group()
    seed.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default: 0)")
    seed.add_argument(
        "--seeds",
        type=_arg_type(parse_seeds),
        default=None,
        help="several sensor-noise seeds, e.g. 0,1,2 or 0:4: every speed runs at each, the limit is "
        "reported per seed and as min / median / max",
    )
    p.add_argument("--t-max", type=float, default=None, help="simulated-time limit per run [s]")
    add_plant_and_solver_arguments(p)
    add_model_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys

    from lmpcc import interrupt

    with interrupt.stop_on_signals():
        summary = run_sweep(
            args.scenario,
            args.controller,
            args.speeds,
            plant=args.plant,
            bisect=args.bisect,
            resolution=args.resolution,
            jobs=args.jobs,
            seed=args.seeds if args.seeds is not None else args.seed,
            t_max=args.t_max,
            mu=args.mu,
            solver=args.solver,
            detection_range=args.detection_range,
            sensors=sensors_from_args(args),
            estimator=args.estimator,
            model=args.model,
            export=args.export,
            variance=args.variance,
            codegen=args.codegen,
            max_failures=args.max_failures,
            vehicle=vehicle_from_args(args),
            time_budget_ms=args.time_budget,
            out=args.out,
            progress=not args.no_progress,
            scheduler=args.scheduler,
            force=args.force,
            yes=args.yes,
            log=lambda text: print(f"lmpcc sweep: {text}", file=sys.stderr, flush=True),
        )
        print(format_table(summary))
        print(f"wrote {args.out / 'summary.json'}")
    if not summary["complete"]:
        if interrupt.requested() is None:  # not stopped by a signal: runs could not run (a lost cluster)
            print(f"lmpcc sweep: incomplete: {summary['stopped']}", file=sys.stderr)
            return 1
        return interrupt.exit_code() or 130
    return 0
