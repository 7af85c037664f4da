"""Benchmark: a run's metrics with the scalar polygon geometry against the vectorised one, same run.

Not part of the test run (one closed loop, then the metrics a few times; well under a minute). Run from
the repository root::

    PYTHONPATH=. .venv/bin/python benchmarks/metrics.py --out results/bench_metrics
    PYTHONPATH=. .venv/bin/python benchmarks/metrics.py --controller pursuit --speed-kmh 40 --out /tmp/bm

Set-up: one closed loop as ``lmpcc simulate --scenario dlc-ca --speed 60 --controller mpcc --solver rti``
runs it (the same factories), then :func:`lmpcc.control.metrics.scenario_metrics` of that one result is
timed ``--repeat`` times with each geometry, interleaved (old, new, old, new, ...) so that the load of a
shared machine falls on both alike:

- **old**: the obstacle clearance from the scalar definition, one footprint sample and one obstacle at a
  time (``ref_polygon_distance`` of ``tests/test_geometry.py``, the code the metrics ran before the
  geometry was vectorised);
- **new**: :func:`lmpcc.scenarios.geometry.polygon_distance` over all samples of an obstacle at once.

The clearance alone (the footprints of the dense trajectory against every obstacle) is timed the same
way. Both geometries must give the same metrics: the clearances may differ by rounding only.

Threads are pinned to one (OPENBLAS_NUM_THREADS, OMP_NUM_THREADS, MKL_NUM_THREADS) before numpy is
imported. Trust the ratio over the times.

``summary.json`` (in ``--out``) keys:
    config            scenario, speed_kmh, controller, solver, repeat
    run               status, n_steps (log rows), n_samples (trajectory samples the clearance uses),
                      n_obstacles, n_pairs (samples x obstacles), wall_time_s (the closed loop)
    metrics           {old, new}: {median_s, min_s, times_s} of scenario_metrics; ratio_median,
                      ratio_min (old / new)
    clearance         the same for the clearance alone, plus old_m, new_m (the two values) and
                      abs_diff_m
    same_metrics      the two RunMetrics agree: every field equal (NaN equal to NaN), the clearance to
                      1e-12 m
"""

from __future__ import annotations

import os
import sys

# benchmarks/lmpcc.py is named like the package: keep this folder off the import path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse
import importlib.util
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import lmpcc.control.metrics as metrics_module
from lmpcc.control.closed_loop import run as closed_loop
from lmpcc.estimation import StateEstimator
from lmpcc.io import write_json
from lmpcc.scenarios import get_scenario
from lmpcc.scenarios.geometry import polygon_distance
from lmpcc.scenarios.track_check import footprint_corners
from lmpcc.simulation import SimulationSpec, fast_path_edge_slots, make_controller, make_plant

ROOT = Path(__file__).resolve().parent.parent


def scalar_reference() -> Callable[[np.ndarray, np.ndarray], float]:
    """``ref_polygon_distance`` from tests/test_geometry.py (loaded by path: tests/ is no package)."""
    spec = importlib.util.spec_from_file_location("_geometry_reference", ROOT / "tests" / "test_geometry.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.ref_polygon_distance


def closed_loop_run(args: argparse.Namespace) -> tuple[Any, Any, Any, float]:
    """(result, scenario, vehicle params, wall time [s]) of the run ``lmpcc simulate`` makes."""
    spec = SimulationSpec(
        scenario=args.scenario, speed_kmh=args.speed_kmh, controller=args.controller, solver=args.solver
    )
    plant = make_plant(spec.plant, mu=spec.mu, seed=spec.seed, sensors=spec.sensors, vehicle=spec.vehicle)
    scenario = get_scenario(spec.scenario, spec.speed, plant.params)
    if not scenario.obstacles:
        raise SystemExit(f"benchmarks/metrics.py: --scenario {args.scenario} has no obstacles: no clearance to time")
    controller = make_controller(
        spec.controller,
        plant,
        ts=spec.ts,
        solver=spec.solver,
        max_obstacles=len(scenario.obstacles),
        max_edges=fast_path_edge_slots(scenario, plant) if spec.solver == "rti" else None,
        estimator=spec.estimator,
    )
    t0 = time.perf_counter()
    result = closed_loop(
        controller,
        plant,
        scenario,
        ts=spec.ts,
        t_max=spec.t_max,
        seed=spec.seed,
        progress=False,
        estimator=StateEstimator(spec.estimator),
    )
    return result, scenario, plant.params, time.perf_counter() - t0


def interleaved(
    fns: dict[str, Callable[[], Any]], repeat: int
) -> tuple[dict[str, list[float]], dict[str, Any]]:
    """Wall times [s] of each function, called in turn ``repeat`` times, and each one's last value."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    values: dict[str, Any] = {}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            values[k] = fn()
            times[k].append(time.perf_counter() - t0)
    return times, values


def timing(times: dict[str, list[float]]) -> dict[str, Any]:
    """Median and min per geometry and the old/new ratios."""
    out: dict[str, Any] = {
        k: {"median_s": float(np.median(v)), "min_s": float(np.min(v)), "times_s": v}
        for k, v in times.items()
    }
    out["ratio_median"] = out["old"]["median_s"] / out["new"]["median_s"]
    out["ratio_min"] = out["old"]["min_s"] / out["new"]["min_s"]
    return out


def same_metrics(old: Any, new: Any) -> bool:
    """Every field equal (NaN equal to NaN), the clearance to 1e-12 m."""
    a, b = old.to_dict(), new.to_dict()

    def eq(x: Any, y: Any) -> bool:
        both_nan = isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y)
        return both_nan or x == y

    clearance = "min_obstacle_clearance"
    close = eq(a[clearance], b[clearance]) or abs(a[clearance] - b[clearance]) <= 1e-12
    return close and all(eq(a[k], b[k]) for k in a if k != clearance)


def measure(result: Any, scenario: Any, params: Any, repeat: int) -> dict[str, Any]:
    """The ``metrics`` and ``clearance`` parts of summary.json and ``same_metrics``."""
    ref = scalar_reference()
    obstacles = [o.corners() for o in scenario.obstacles]
    traj = result.trajectory.dropna(subset=["X", "Y", "psi"])
    corners = footprint_corners(traj["X"], traj["Y"], traj["psi"], params.length, params.width)

    def scalar_batch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        # what the metrics did before: one footprint sample against one obstacle at a time
        return np.array([ref(c, q) for c in p])

    def metrics_with(geometry: Callable) -> Callable[[], Any]:
        def call() -> Any:
            metrics_module.polygon_distance = geometry
            try:
                return metrics_module.scenario_metrics(
                    result, scenario, length=params.length, width=params.width
                )
            finally:
                metrics_module.polygon_distance = polygon_distance

        return call

    def clearance_with(geometry: Callable) -> Callable[[], float]:
        return lambda: float(min(np.min(geometry(corners, o)) for o in obstacles))

    geometries = {"old": scalar_batch, "new": polygon_distance}
    m_times, m_values = interleaved({k: metrics_with(g) for k, g in geometries.items()}, repeat)
    c_times, c_values = interleaved({k: clearance_with(g) for k, g in geometries.items()}, repeat)
    return {
        "metrics": timing(m_times),
        "clearance": {
            **timing(c_times),
            "old_m": c_values["old"],
            "new_m": c_values["new"],
            "abs_diff_m": abs(c_values["old"] - c_values["new"]),
        },
        "same_metrics": same_metrics(m_values["old"], m_values["new"]),
    }


def report(summary: dict[str, Any], out: Path) -> None:
    cfg, run, mt, cl = summary["config"], summary["run"], summary["metrics"], summary["clearance"]
    print(
        f"{cfg['controller']} / {cfg['scenario']} @ {cfg['speed_kmh']:g} km/h: {run['status']}, "
        f"{run['n_pairs']} footprint-obstacle pairs"
    )
    for name, part in (("metrics", mt), ("clearance", cl)):
        old_ms, new_ms = part["old"]["median_s"] * 1e3, part["new"]["median_s"] * 1e3
        print(
            f"  {name:<10} old {old_ms:8.1f} ms  new {new_ms:8.1f} ms  ratio {part['ratio_median']:.1f}"
            f" (medians of {cfg['repeat']})"
        )
    print(f"  |old - new| clearance {cl['abs_diff_m']:.1e} m; same metrics: {summary['same_metrics']}")
    print(f"  wrote {out / 'summary.json'}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for summary.json")
    ap.add_argument("--scenario", default="dlc-ca")
    ap.add_argument("--speed-kmh", type=float, default=60.0)
    ap.add_argument("--controller", default="mpcc", choices=("mpcc", "pursuit"))
    ap.add_argument("--solver", default="rti")
    ap.add_argument("--repeat", type=int, default=5, help="timed calls per geometry")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat = {args.repeat} is invalid: at least 1")

    result, scenario, params, run_wall = closed_loop_run(args)
    n_samples = int(result.trajectory.dropna(subset=["X", "Y", "psi"]).shape[0])
    summary = {
        "config": {
            "scenario": args.scenario,
            "speed_kmh": args.speed_kmh,
            "controller": args.controller,
            "solver": args.solver,
            "repeat": args.repeat,
        },
        "run": {
            "status": result.status,
            "n_steps": len(result.log),
            "n_samples": n_samples,
            "n_obstacles": len(scenario.obstacles),
            "n_pairs": n_samples * len(scenario.obstacles),
            "wall_time_s": run_wall,
        },
        **measure(result, scenario, params, args.repeat),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "summary.json", summary)
    report(summary, out)
    return summary


if __name__ == "__main__":
    main()
