"""The highest entry speed at which each controller passes a scenario, over a speed grid and seeds.

::

    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.sweep import run_sweep

    base = SimulationSpec(solver="rti", plant="highfidelity")            # every run's other settings
    summary = run_sweep(base, [50, 55, 60, 65, 70], scenarios=["dlc", "dlc-ca"], controllers=["mpcc", "oracle"],
                        seeds=[0, 1, 2], bisect=True, out="runs/sweep")

Every (scenario, controller, seed, speed) is one :func:`lmpcc.simulation.runs.simulate` run of ``base`` with
those four fields replaced (the model only for ``lmpcc``, the detection range only on ``dlc-ca`` when the grid
has it), executed by :class:`lmpcc.study.runner.Runner`: in local worker processes (``jobs``, default all
cores; an embedded Dask ``LocalCluster``) or on an existing Dask cluster (``scheduler="tcp://HOST:PORT"``);
the results come back to this process and are written here. Each run has its own folder
``<out>/<scenario>/<controller>/seed<k>/<speed>kmh-<hash>/`` (log.parquet, summary.json, run.png,
spec.json, result.json), keyed by a hash of its full :class:`SimulationSpec` (:mod:`lmpcc.study.cache`): a
rerun reuses every run that completed with the same spec (``force`` redoes them), so an interrupted sweep,
bisection included, resumes where it stopped. SIGINT / SIGTERM stop the workers and write the partial
summary (``complete`` false).

A *window* (``window=(low, high)``, with ``bisect``) makes the grid a set of start speeds: a cell (scenario,
controller, seed) that has no failure yet steps up from its highest pass, one that has no pass yet steps down
from its lowest failure, by 1, 1, 2, 4, ... x ``resolution`` and never past the window's edges, until it has a
pass below a failure; then it bisects as above (:func:`next_speed`). Started near the limit, a cell costs two
runs; started far from it, a few more, with the same answer when pass / fail is monotone in speed. A cell that
passes at ``high`` has the limit ``high`` (at least), one that fails at ``low`` has none (below the window).

Near the limit, pass or fail can turn on millimetres and so on the sensor noise; ``seeds`` runs every speed
(and bisection) at each seed and reports the limit per seed and its spread.

Limit speed. Passing need not be monotone in speed, so two numbers are reported per
(scenario, controller):

- ``limit_kmh``: the highest grid speed below which every grid speed passes (the first failure sets
  the limit); with ``bisect`` it is refined between that speed and the first failing one down to
  ``resolution`` km/h (default 1), assuming pass/fail is monotone inside that interval;
- ``highest_pass_kmh``: the highest speed that passed anywhere in the sweep.

``summary.json`` keys: ``scenarios``, ``controllers``, ``plant``, ``vehicle`` (the car's name or null),
``speeds_kmh`` (the grid, or with a window the start speeds), ``bisect``, ``resolution_kmh``, ``window_kmh``
([low, high] or null), ``seed`` (null with several), ``seeds``, ``mu``,
``solver``, ``model`` (the L-MPCC's model directory or null), ``export``, ``variance``, ``estimator``,
``sensors`` (the sensor settings, :class:`lmpcc.sim.SensorParams`), ``detection_range``, ``jobs``,
``scheduler`` (address or null), ``complete`` (false when stopped by a signal, or when runs could not run:
a cluster that lost its workers), ``interrupted`` (``SIGINT`` / ``SIGTERM`` or null),
``stopped`` (why it is incomplete, or null), ``command`` (``sweep``), ``files`` (the files of the folder's
top it wrote: summary.json, table.txt), ``runs_cached`` / ``runs_done`` / ``runs_error`` (runs reused from the
cache, run now, raised), ``runs_incomplete`` (scenario, controller, seed, speed_kmh, state of each run not
completed), ``wall_time`` [s]; ``limits``: per (scenario, controller) ``limit_kmh_by_seed`` ({seed: limit}),
``limit_kmh_min`` (null if some seed has no limit), ``limit_kmh_median``, ``limit_kmh_max``; and
``results``: a list with,
per (scenario, controller, seed): ``scenario``, ``controller``, ``seed``, ``limit_kmh``, ``first_fail_kmh``,
``highest_pass_kmh`` (null when nothing passed / failed), and ``runs``: per speed ``speed_kmh``,
``passed``, ``status`` (a run status of :mod:`lmpcc.control.closed_loop`, or ``error`` when the run
raised; ``reason`` then holds the exception), ``reason``, ``x_first`` [m], ``boundary``, ``side``,
``peak_sideslip`` [rad],
``mean_speed_dlc`` [m/s], ``solve_time_median`` [s], ``n_fallbacks``, ``state`` (``cached`` | ``done`` |
``error``), ``folder`` (relative to ``out``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc.config import check_range
from lmpcc.simulation.spec import SPEED_RANGE_KMH, SimulationSpec

MAX_RUNS_WITHOUT_YES = 1000
"""Grids of more runs than this need ``yes=True`` (``--yes``)."""

MAX_SPEEDS = 1_000_000
"""``--speeds`` lists longer than this are refused outright."""

__all__ = ["format_table", "limit_speed", "next_speed", "parse_seeds", "parse_speeds", "remaining_runs", "run_sweep"]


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


def next_speed(passed: Mapping[float, bool], resolution: float,
               window: tuple[float, float] | None = None) -> float | None:
    """The next speed [km/h] to run in one cell with the results ``passed`` ({speed: passed}), or None when
    the cell is done (module docstring).

    With a pass below a failure (:func:`limit_speed`'s limit and first failure) the midpoint, on the
    ``resolution`` grid from the limit, until the two are ``resolution`` apart. Without one: None, unless a
    ``window`` lets the cell step outward: up from the highest pass when nothing failed, down from the lowest
    failure when the lowest speed failed, by max(``resolution``, the span tested so far), clamped to the
    window; None once the cell stands at the window's edge."""
    limit, first_fail, _ = limit_speed(dict(passed))
    if limit is not None and first_fail is not None:
        if first_fail - limit <= resolution + 1e-9:
            return None
        mid = limit + resolution * math.floor((first_fail - limit) / (2 * resolution) + 0.5)
        mid = round(min(max(mid, limit + resolution), first_fail - resolution), 6)
        return None if mid in passed else mid
    if window is None or not passed:
        return None
    lo, hi = window
    speeds = sorted(passed)
    span = speeds[-1] - speeds[0]
    if first_fail is None:  # every tested speed passed: up
        top = speeds[-1]
        return None if top >= hi - 1e-9 else round(min(top + max(resolution, span), hi), 6)
    bottom = speeds[0]  # the lowest tested speed failed: down
    return None if bottom <= lo + 1e-9 else round(max(bottom - max(resolution, span), lo), 6)


def remaining_runs(passed: Mapping[float, bool], resolution: float,
                   window: tuple[float, float] | None = None) -> int:
    """An estimate of the runs one cell still needs (the progress display's): the bisection's steps between
    its limit and first failure, or, when it still steps outward in a window, two (one step and one
    bisection)."""
    limit, first_fail, _ = limit_speed(dict(passed))
    if limit is not None and first_fail is not None:
        gap = (first_fail - limit) / resolution
        return 0 if gap <= 1 + 1e-9 else math.ceil(math.log2(gap) - 1e-9)
    return 2 if next_speed(passed, resolution, window) is not None else 0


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
    """Run ``fn`` with its ``out`` folder checked and locked (:class:`lmpcc.output_folder.OutputFolder`):
    a summary.json or table.txt there that a sweep did not write is refused, and so is a folder another
    process is writing, before any run."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> dict[str, Any]:
        if kwargs.get("out") is None:
            return fn(*args, **kwargs)
        from lmpcc.output_folder import OutputFolder

        with OutputFolder(kwargs["out"], "sweep", whole=False):
            return fn(*args, **kwargs)

    return wrapper


class _Grid:
    """The runs of one sweep: the grid's (scenario, controller, seed) cells, their specs and their rows."""

    def __init__(self, base: SimulationSpec, scenarios: Sequence[str], controllers: Sequence[str],
                 seeds: Sequence[int], out: Path | None) -> None:
        self.base = base
        self.scenarios, self.controllers, self.seeds = list(scenarios), list(controllers), list(seeds)
        self.out = out
        # the detection range applies to the obstacle course; with only courses it does not apply to, the
        # spec refuses it as `simulate` does
        self.has_obstacles = "dlc-ca" in self.scenarios
        self.runs: dict[tuple[str, str, int], dict[float, dict[str, Any]]] = {
            (s, c, k): {} for s in self.scenarios for c in self.controllers for k in self.seeds
        }
        self.incomplete: list[dict[str, Any]] = []
        self.counts = {"cached": 0, "done": 0, "error": 0}

    def spec(self, s: str, c: str, k: int, v: float) -> SimulationSpec:
        b = self.base
        dr = b.detection_range if (s == "dlc-ca" or not self.has_obstacles) else None
        model = str(b.model) if c == "lmpcc" and b.model is not None else None
        return dataclasses.replace(b, scenario=s, speed_kmh=v, controller=c, seed=k, detection_range=dr, model=model)

    def execute(self, runner: Any, task: Callable[[SimulationSpec], Any], keys: list[tuple[str, str, int, float]],
                specs: list[SimulationSpec] | None = None) -> None:
        specs = specs or [self.spec(*key) for key in keys]
        records = runner.run(specs, task)
        for (s, c, k, v), spec, rec in zip(keys, specs, records):
            if rec.state in self.counts:
                self.counts[rec.state] += 1
                self.runs[(s, c, k)][v] = _row(spec, rec, self.out)
            else:
                self.incomplete.append({"scenario": s, "controller": c, "seed": k, "speed_kmh": v, "state": rec.state})

    def passed(self, key: tuple[str, str, int]) -> dict[float, bool]:
        return {v: r["passed"] for v, r in self.runs[key].items()}

    def next_round(self, resolution: float, window: tuple[float, float] | None) -> list[tuple[str, str, int, float]]:
        """The next speed of every cell not yet done (:func:`next_speed`). All cells run together, one speed
        each; runs already in the cache come back from it, so an interrupted search resumes where it was."""
        pending = []
        for key in self.runs:
            v = next_speed(self.passed(key), resolution, window)
            if v is not None:
                pending.append((key[0], key[1], key[2], v))
        return pending

    def runs_left(self, resolution: float, window: tuple[float, float] | None) -> int:
        """The runs the cells still need, estimated (:func:`remaining_runs`)."""
        return sum(remaining_runs(self.passed(key), resolution, window) for key in self.runs)

    def results(self) -> list[dict[str, Any]]:
        results = []
        for (s, c, k), by_speed in self.runs.items():
            limit, first_fail, highest = limit_speed({v: r["passed"] for v, r in by_speed.items()})
            results.append({"scenario": s, "controller": c, "seed": k, "limit_kmh": limit,
                            "first_fail_kmh": first_fail, "highest_pass_kmh": highest,
                            "runs": [by_speed[v] for v in sorted(by_speed)]})
        return results


def _checked_grid(speeds: Iterable[float], scenarios: Sequence[str],
                  controllers: Sequence[str], seeds: int | Sequence[int], resolution: float, jobs: int | None,
                  yes: bool) -> tuple[list[float], list[int], int]:
    """(speed grid, seeds, jobs) after the checks every sweep makes before its first run."""
    check_range("sweep", "resolution", resolution, 0.0, 250.0, unit="km/h")
    if jobs is None:
        jobs = os.cpu_count() or 1
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or jobs < 1:
        raise ValueError(f"--jobs = {jobs!r} is invalid: expected an integer >= 1 (default: all cores)")
    grid = sorted({float(s) for s in speeds})
    if not grid:
        raise ValueError("--speeds: no speed given")
    seed_list = [int(seeds)] if isinstance(seeds, (int, np.integer)) else sorted({int(k) for k in seeds})
    if not seed_list or min(seed_list) < 0:
        raise ValueError(f"seed = {seeds!r} is invalid: expected integers >= 0")
    if not scenarios or not controllers:
        raise ValueError("sweep: give at least one --scenario and one --controller")
    n_grid = len(scenarios) * len(controllers) * len(seed_list) * len(grid)
    if n_grid > MAX_RUNS_WITHOUT_YES and not yes:
        raise ValueError(
            f"sweep: the grid has {n_grid} runs ({len(scenarios)} scenario(s) x {len(controllers)} controller(s) x "
            f"{len(seed_list)} seed(s) x {len(grid)} speed(s)), more than {MAX_RUNS_WITHOUT_YES}: "
            "pass --yes to run it"
        )
    return grid, seed_list, int(jobs)


@_holding_out
def run_sweep(
    base: SimulationSpec,
    speeds: Iterable[float],
    *,
    scenarios: Sequence[str] | None = None,
    controllers: Sequence[str] | None = None,
    seeds: int | Sequence[int] | None = None,
    bisect: bool = False,
    resolution: float = 1.0,
    jobs: int | None = None,
    out: str | Path | None = None,
    progress: bool = True,
    scheduler: str | None = None,
    force: bool = False,
    yes: bool = False,
    log: Callable[[str], None] | None = None,
    task: Callable[[SimulationSpec], Any] | None = None,
    window: tuple[float, float] | None = None,
    tracker: Any = None,
) -> dict[str, Any]:
    """Run the grid (and the bisections) and return the sweep summary (module docstring keys).

    ``window=(low, high)`` [km/h] (with ``bisect``): the grid's speeds are where each cell starts, and the
    cells step outward inside the window (module docstring). ``tracker`` (:class:`lmpcc.study.progress.RunTracker`)
    is told the runs expected (revised after every round) and each run as it ends.

    ``base`` holds every run's settings; each run replaces its scenario, controller, seed and speed with a
    point of the grid (``scenarios``, ``controllers`` and ``seeds`` default to the base's own). Runs go
    through :class:`lmpcc.study.runner.Runner` with the cache in ``out``: a run already complete there with
    the same spec is reused (``force`` redoes it). ``scheduler`` sends the runs to a Dask cluster; otherwise
    ``jobs`` local processes (default: all cores; 1: in this process). ``task`` replaces
    :func:`~lmpcc.study.tasks.simulate_task` (tests). Every spec is built, and so checked, before the
    first run.
    """
    from lmpcc.study.cache import RunCache
    from lmpcc.study.runner import Runner
    from lmpcc.study.tasks import simulate_task

    scenarios = [base.scenario] if scenarios is None else list(scenarios)
    controllers = [base.controller] if controllers is None else list(controllers)
    grid, seed_list, jobs = _checked_grid(speeds, scenarios, controllers, base.seed if seeds is None else seeds,
                                          resolution, jobs, yes)
    window = _checked_window(window, grid, bisect)
    out_path = Path(out) if out is not None else None
    cells = _Grid(base, scenarios, controllers, seed_list, out_path)
    grid_keys = [(s, c, k, v) for s in scenarios for c in controllers for k in seed_list for v in grid]
    grid_specs = [cells.spec(*key) for key in grid_keys]  # refuses a bad option before any run
    wall0 = time.perf_counter()
    cache = RunCache(out_path, layout=_layout) if out_path is not None else None
    runner = Runner(cache, jobs=jobs, scheduler=scheduler, force=force, progress=progress, desc="sweep", log=log,
                    tracker=tracker)
    n_runs = len(grid_keys)
    with runner:
        if tracker is not None:
            # before any result: the grid, and with a window a step and a bisection per cell
            tracker.expect(n_runs + (2 * len(cells.runs) if window is not None else 0))
        cells.execute(runner, task or simulate_task, grid_keys, grid_specs)
        while bisect and runner.interrupted is None and runner.lost is None:
            pending = cells.next_round(resolution, window)
            if not pending:
                break
            n_runs += len(pending)
            if tracker is not None:
                tracker.expect(n_runs + max(0, cells.runs_left(resolution, window) - len(pending)))
            cells.execute(runner, task or simulate_task, pending)
    if tracker is not None:
        tracker.expect(n_runs)
    summary = _summary(cells, runner, grid, bisect, resolution, jobs, scheduler, wall0)
    summary["window_kmh"] = None if window is None else list(window)
    if out_path is not None:
        import json

        from lmpcc.io import atomic_write_many, plain_json

        summary["files"] = ["summary.json", "table.txt"]
        # both or neither: a full disk must not leave a new table beside the old summary
        atomic_write_many({out_path / "summary.json": (json.dumps(plain_json(summary), indent=2) + "\n").encode(),
                           out_path / "table.txt": (format_table(summary) + "\n").encode()})
    return summary


def _checked_window(window: Any, grid: list[float], bisect: bool) -> tuple[float, float] | None:
    """``window`` as (low, high) after its checks: a search (``bisect``) whose start speeds lie inside it."""
    if window is None:
        return None
    try:
        lo, hi = (float(v) for v in window)
    except (TypeError, ValueError):
        raise ValueError(f"window = {window!r} is invalid: expected (low, high) in km/h") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"window = {window!r} is invalid: expected low < high in km/h")
    if not bisect:
        raise ValueError("window is invalid without bisect: the window bounds the search for each limit")
    outside = [v for v in grid if not lo <= v <= hi]
    if outside:
        raise ValueError(f"--speeds: {outside[0]:g} km/h is outside the window [{lo:g}, {hi:g}] km/h")
    return lo, hi


def _summary(cells: _Grid, runner: Any, grid: list[float], bisect: bool, resolution: float, jobs: int,
             scheduler: str | None, wall0: float) -> dict[str, Any]:
    """The sweep's summary (module docstring), without ``files``."""
    from lmpcc import interrupt
    from lmpcc.sim.sensors import SensorParams
    from lmpcc.sim.vehicles import vehicle_label

    b, stopped, incomplete = cells.base, runner.interrupted, cells.incomplete
    results = cells.results()
    return {
        "command": "sweep",
        "scenarios": list(cells.scenarios),
        "controllers": list(cells.controllers),
        "plant": b.plant,
        "vehicle": vehicle_label(b.vehicle),
        "speeds_kmh": grid,
        "bisect": bisect,
        "resolution_kmh": resolution,
        "seed": cells.seeds[0] if len(cells.seeds) == 1 else None,
        "seeds": cells.seeds,
        "mu": b.mu,
        "solver": b.solver,
        "estimator": b.estimator,
        "model": None if b.model is None else str(b.model),
        "export": b.export,
        "variance": b.variance,
        "sensors": (b.sensors if b.sensors is not None else SensorParams()).to_dict(),
        "detection_range": b.detection_range,
        "jobs": int(jobs),
        "scheduler": scheduler,
        "complete": stopped is None and not incomplete,
        "interrupted": interrupt.signal_name(stopped) or None,
        "stopped": interrupt.signal_name(stopped) or runner.lost or (f"{len(incomplete)} run(s) not run"
                                                                       if incomplete else None),
        "runs_cached": cells.counts["cached"],
        "runs_done": cells.counts["done"],
        "runs_error": cells.counts["error"],
        "runs_incomplete": incomplete,
        "wall_time": time.perf_counter() - wall0,
        "results": results,
        "limits": _limits_over_seeds(results, cells.scenarios, cells.controllers),
    }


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
