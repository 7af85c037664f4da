"""``lmpcc sweep``: the highest entry speed at which each controller passes a scenario.

Example::

    lmpcc sweep --scenario dlc dlc-ca --controller mpcc oracle --speeds 50:80:5 --bisect --out runs/sweep

Every (scenario, controller, speed) is one :func:`lmpcc.experiments.simulate.simulate` run, executed
in parallel worker processes (``--jobs``, default all cores). Each run writes its own folder
``<out>/<scenario>/<controller>/<speed>kmh/`` (log.parquet, summary.json, run.png); with several
``--seeds`` ``<out>/<scenario>/<controller>/seed<k>/<speed>kmh/``.

Near the limit, pass or fail can turn on millimetres and so on the sensor noise (measured on the
DLC: the baseline MPCC's limit was 70, 67 and 68 km/h at seeds 0, 1, 2); ``--seeds`` runs every
speed (and bisection) at each seed and reports the limit per seed and its spread.

Limit speed. Passing need not be monotone in speed, so two numbers are reported per
(scenario, controller):

- ``limit_kmh``: the highest grid speed below which every grid speed passes (the first failure sets
  the limit); with ``--bisect`` it is refined between that speed and the first failing one down to
  ``--resolution`` km/h (default 1), assuming pass/fail is monotone inside that interval;
- ``highest_pass_kmh``: the highest speed that passed anywhere in the sweep.

``summary.json`` keys: ``scenarios``, ``controllers``, ``plant``, ``speeds_kmh`` (the grid),
``bisect``, ``resolution_kmh``, ``seed`` (null with several), ``seeds``, ``mu``, ``solver``, ``model``
(the L-MPCC's model directory or null), ``export``, ``variance``, ``estimator``,
``sensors`` (the sensor settings, :class:`lmpcc.sim.SensorParams`), ``jobs``,
``wall_time`` [s]; ``limits``: per (scenario, controller) ``limit_kmh_by_seed`` ({seed: limit}),
``limit_kmh_min`` (null if some seed has no limit), ``limit_kmh_median``, ``limit_kmh_max``; and
``results``: a list with,
per (scenario, controller, seed): ``scenario``, ``controller``, ``seed``, ``limit_kmh``, ``first_fail_kmh``,
``highest_pass_kmh`` (null when nothing passed / failed), and ``runs``: per speed ``speed_kmh``,
``passed``, ``status`` (a run status of :mod:`lmpcc.control.closed_loop`, or ``error`` when the run
raised; ``reason`` then holds the exception), ``reason``, ``x_first`` [m], ``boundary``, ``side``,
``peak_sideslip`` [rad],
``mean_speed_dlc`` [m/s], ``solve_time_median`` [s], ``n_fallbacks``, ``folder``.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc.experiments.simulate import (
    CONTROLLERS,
    PLANTS,
    SCENARIOS,
    SimulationSpec,
    add_model_arguments,
    add_plant_and_solver_arguments,
    sensors_from_args,
)
from lmpcc.sim.sensors import SensorParams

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
            n = int(math.floor((hi - lo) / step + 1e-9))
            speeds = [round(lo + i * step, 6) for i in range(n + 1)]
        else:
            speeds = sorted({float(p) for p in text.split(",") if p.strip()})
    except ValueError:
        raise ValueError(
            f"--speeds = {text!r} is invalid: expected LOW:HIGH:STEP (HIGH >= LOW, STEP > 0) "
            "or a comma list, in km/h"
        ) from None
    if not speeds:
        raise ValueError(f"--speeds = {text!r} is invalid: no speed given")
    for s in speeds:
        if not 10.0 <= s <= 250.0:
            raise ValueError(f"--speeds: {s:g} km/h is invalid: allowed range [10, 250] km/h")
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


def _folder(out: Path | None, spec: SimulationSpec, by_seed: bool = False) -> Path | None:
    if out is None:
        return None
    base = out / spec.scenario / spec.controller
    if by_seed:
        base = base / f"seed{spec.seed}"
    return base / f"{spec.speed_kmh:g}kmh"


def _worker(args: tuple[SimulationSpec, str | None]) -> dict[str, Any]:
    # Runs in a fresh process: one BLAS thread each, no progress bar; errors become failed runs.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from lmpcc.experiments.simulate import simulate

    spec, folder = args
    try:
        summary = simulate(spec, folder, progress=False)
    except Exception as exc:  # noqa: BLE001 -- one broken run must not kill the sweep; it is reported
        return {
            "speed_kmh": spec.speed_kmh,
            "passed": False,
            "status": "error",
            "reason": f"{type(exc).__name__}: {exc}",
            "x_first": None,
            "boundary": None,
            "side": None,
            "peak_sideslip": None,
            "mean_speed_dlc": None,
            "solve_time_median": None,
            "n_fallbacks": None,
            "folder": folder,
        }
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
        "folder": folder,
    }


def _map(fn: Callable, items: list, jobs: int, bar: Any = None) -> list:
    """``[fn(i) for i in items]`` over ``jobs`` worker processes (one pool), in item order."""
    results: list = [None] * len(items)
    if jobs <= 1 or len(items) <= 1:
        for k, item in enumerate(items):
            results[k] = fn(item)
            if bar is not None:
                bar.update(1)
        return results
    # spawn: CasADi and torch state must not be shared through fork.
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(items)), mp_context=ctx) as pool:
        futures = {pool.submit(fn, item): k for k, item in enumerate(items)}
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            if bar is not None:
                bar.update(1)
    return results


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
    model: str | Path | None = None,
    export: str = "linearised",
    variance: str = "latent",
    sensors: Any = None,
    estimator: str = "kf",
    out: str | Path | None = None,
    progress: bool = True,
    worker: Callable[[tuple[SimulationSpec, str | None]], dict[str, Any]] = _worker,
) -> dict[str, Any]:
    """Run the grid (and the bisections) and return the sweep summary (module docstring keys)."""
    if resolution <= 0:
        raise ValueError(f"--resolution = {resolution!r} is invalid: must be > 0 km/h")
    if "lmpcc" in controllers and model is None:
        raise ValueError("--model is required with --controller lmpcc (a directory written by lmpcc train)")
    jobs = jobs or os.cpu_count() or 1
    if jobs < 1:
        raise ValueError(f"--jobs = {jobs!r} is invalid: must be >= 1")
    grid = sorted({float(s) for s in speeds})
    seeds = [int(seed)] if isinstance(seed, (int, np.integer)) else sorted({int(k) for k in seed})
    if not seeds or min(seeds) < 0:
        raise ValueError(f"seed = {seed!r} is invalid: expected integers >= 0")
    by_seed = len(seeds) > 1
    out_path = Path(out) if out is not None else None
    wall0 = time.perf_counter()
    runs: dict[tuple[str, str, int], dict[float, dict[str, Any]]] = {
        (s, c, k): {} for s in scenarios for c in controllers for k in seeds
    }

    def execute(keys_speeds: list[tuple[str, str, int, float]]) -> None:
        specs = [
            SimulationSpec(
                scenario=s,
                speed_kmh=v,
                controller=c,
                plant=plant,
                seed=k,
                t_max=t_max,
                mu=mu,
                solver=solver,
                detection_range=detection_range if s == "dlc-ca" else None,
                model=str(model) if c == "lmpcc" and model is not None else None,
                export=export,
                variance=variance,
                sensors=sensors,
                estimator=estimator,
            )
            for s, c, k, v in keys_speeds
        ]
        items = [(sp, str(_folder(out_path, sp, by_seed)) if out_path else None) for sp in specs]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(items), desc="sweep", unit="run")
        try:
            results = _map(worker, items, jobs, bar)
        finally:
            if bar is not None:
                bar.close()
        for (s, c, k, v), res in zip(keys_speeds, results):
            runs[(s, c, k)][v] = res

    execute([(s, c, k, v) for s in scenarios for c in controllers for k in seeds for v in grid])

    if bisect:
        # Bisection rounds run all (scenario, controller) pairs together, one speed each.
        while True:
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
        "scenarios": list(scenarios),
        "controllers": list(controllers),
        "plant": plant,
        "speeds_kmh": grid,
        "bisect": bisect,
        "resolution_kmh": resolution,
        "seed": seeds[0] if not by_seed else None,
        "seeds": seeds,
        "mu": mu,
        "solver": solver,
        "estimator": estimator,
        "sensors": (sensors if sensors is not None else SensorParams()).to_dict(),
        "detection_range": detection_range,
        "model": None if model is None else str(model),
        "export": export,
        "variance": variance,
        "jobs": jobs,
        "wall_time": time.perf_counter() - wall0,
        "results": results,
        "limits": _limits_over_seeds(results, scenarios, controllers),
    }
    if out_path is not None:
        from lmpcc.io import atomic_write_text, write_json

        write_json(out_path / "summary.json", summary)
        atomic_write_text(out_path / "table.txt", format_table(summary) + "\n")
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
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="highest entry speed each controller passes, over a speed range (parallel runs)",
        description=(
            "Run a speed range for each scenario and controller in parallel processes and report the highest "
            "passing speed (table.txt and summary.json in --out; keys in lmpcc.experiments.sweep)."
        ),
    )
    p.add_argument("--scenario", nargs="+", choices=SCENARIOS, default=["dlc"], help="course(s)")
    p.add_argument("--controller", nargs="+", choices=CONTROLLERS, default=["mpcc"], help="controller(s)")
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    p.add_argument(
        "--speeds",
        type=parse_speeds,
        default=parse_speeds("50:80:5"),
        help="entry speeds [km/h]: LOW:HIGH:STEP (inclusive) or a comma list (default: 50:80:5)",
    )
    p.add_argument(
        "--bisect", action="store_true", help="refine the limit between the last pass and first failure"
    )
    p.add_argument("--resolution", type=float, default=1.0, help="bisection resolution [km/h] (default: 1)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    seed = p.add_mutually_exclusive_group()
    seed.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default: 0)")
    seed.add_argument(
        "--seeds",
        type=parse_seeds,
        default=None,
        help="several sensor-noise seeds, e.g. 0,1,2 or 0:4: every speed runs at each, the limit is "
        "reported per seed and as min / median / max (run folders get a seed<k> level)",
    )
    p.add_argument("--t-max", type=float, default=None, help="simulated-time limit per run [s]")
    add_plant_and_solver_arguments(p)
    add_model_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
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
        model=args.model,
        export=args.export,
        variance=args.variance,
        sensors=sensors_from_args(args),
        estimator=args.estimator,
        out=args.out,
        progress=not args.no_progress,
    )
    print(format_table(summary))
    print(f"wrote {args.out / 'summary.json'}")
    return 0
