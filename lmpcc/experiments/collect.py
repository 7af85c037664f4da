"""``lmpcc collect``: drive the paper's training and test manoeuvres and write a data folder of run logs.

Example::

    lmpcc collect --out data/paper                       # the paper's 5 runs, baseline MPCC, high-fidelity plant
    lmpcc collect --runs dlc:55 dlc:65 dlc-ca:58 --plant commonroad --seeds 0,1 --out data/more

Every (manoeuvre, seed) is one :func:`lmpcc.experiments.simulate.simulate` run with the baseline MPCC (or
``--controller``), executed in parallel worker processes (``--jobs``). A run that fails (leaves the track,
loses control) is kept: its log up to the end is training data like any other and its summary says how it
ended; a run that raised is listed with status ``error``. The folder is what ``lmpcc train --logs DIR
--split paper`` and ``lmpcc evaluate-models --logs DIR --split paper`` take as it is:

- ``<scenario>_<speed>kmh[_seed<k>]/log.parquet``, ``summary.json``, ``run.png`` per run;
- ``summary.json``: ``command``, ``plant``, ``controller``, ``solver``, ``estimator``, ``sensors`` (the
  sensor settings), ``seeds``, ``runs`` (per run ``scenario``, ``speed_kmh``, ``seed``, ``folder``,
  ``status``, ``passed``, ``reason``, ``state_estimate`` (estimator error against the plant) and
  ``n_steps``), ``wall_time`` [s].

Default manoeuvres (:data:`PAPER_RUNS`): the paper's training set (DLC 55 and 80 km/h, DLC-CA 55 km/h) and
test set (DLC 60 km/h, DLC-CA 60 km/h).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from lmpcc.data.dataset import PAPER_TEST_RUNS, PAPER_TRAIN_RUNS, RunKey
from lmpcc.experiments.simulate import CONTROLLERS, PLANTS, SCENARIOS, SimulationSpec, add_plant_and_solver_arguments
from lmpcc.io import write_json

__all__ = ["PAPER_RUNS", "collect", "parse_runs", "register", "run"]

PAPER_RUNS: tuple[RunKey, ...] = PAPER_TRAIN_RUNS + PAPER_TEST_RUNS
"""The paper's training and test manoeuvres."""


def parse_runs(items: Sequence[str]) -> tuple[RunKey, ...]:
    """``SCENARIO:SPEED_KMH`` items (e.g. ``dlc-ca:60``) as :class:`RunKey`; a malformed item, unknown
    scenario or speed outside the simulator's range is a ValueError naming it."""
    out = []
    for item in items:
        scen, sep, speed = str(item).partition(":")
        if not sep:
            raise ValueError(f"--runs {item!r} is invalid: expected SCENARIO:SPEED_KMH, e.g. dlc-ca:60")
        if scen not in SCENARIOS:
            raise ValueError(f"--runs {item!r} is invalid: scenario {scen!r}; allowed {', '.join(SCENARIOS)}")
        try:
            v = float(speed)
        except ValueError:
            raise ValueError(f"--runs {item!r} is invalid: speed {speed!r} is not a number (km/h)") from None
        SimulationSpec(scenario=scen, speed_kmh=v)  # range check with its own message
        out.append(RunKey(scen, v))
    if not out:
        raise ValueError("--runs: give at least one SCENARIO:SPEED_KMH")
    return tuple(out)


def _folder_name(key: RunKey, seed: int, by_seed: bool) -> str:
    return f"{key.scenario}_{key.speed_kmh:g}kmh" + (f"_seed{seed}" if by_seed else "")


def _worker(item: tuple[SimulationSpec, str]) -> dict[str, Any]:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from lmpcc.experiments.simulate import simulate

    spec, folder = item
    row: dict[str, Any] = {"scenario": spec.scenario, "speed_kmh": spec.speed_kmh, "seed": spec.seed, "folder": folder}
    try:
        s = simulate(spec, folder, progress=False)
    except Exception as exc:  # noqa: BLE001 -- one broken run must not lose the others; it is reported
        row.update(status="error", passed=False, reason=f"{type(exc).__name__}: {exc}", state_estimate=None, n_steps=0)
        return row
    row.update(
        status=s["status"],
        passed=bool(s["passed"]),
        reason=s["reason"],
        state_estimate=s.get("state_estimate"),
        n_steps=int(s["metrics"].get("n_steps") or 0) if isinstance(s.get("metrics"), dict) else 0,
    )
    return row


def collect(
    out: str | Path,
    runs: Sequence[RunKey] = PAPER_RUNS,
    *,
    base: SimulationSpec | None = None,
    seeds: Sequence[int] = (0,),
    jobs: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run every manoeuvre of ``runs`` at every seed with the settings of ``base`` (controller, plant,
    solver, sensors, estimator; its scenario, speed and seed are replaced) and write the data folder
    ``out`` (module docstring). Returns the summary."""
    from lmpcc.experiments.sweep import _map

    base = SimulationSpec() if base is None else base
    seeds = sorted({int(s) for s in seeds})
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds = {seeds!r} is invalid: expected integers >= 0")
    if jobs is not None and jobs < 1:
        raise ValueError(f"--jobs = {jobs!r} is invalid: must be >= 1")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} is invalid: it is a file, expected a folder")
    out.mkdir(parents=True, exist_ok=True)
    by_seed = len(seeds) > 1
    items = [
        (replace(base, scenario=k.scenario, speed_kmh=k.speed_kmh, seed=s), str(out / _folder_name(k, s, by_seed)))
        for k in runs
        for s in seeds
    ]
    wall0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(items), desc="collect", unit="run")
    try:
        rows = _map(_worker, items, jobs or os.cpu_count() or 1, bar)
    finally:
        if bar is not None:
            bar.close()
    for row in rows:
        row["folder"] = os.path.relpath(row["folder"], out)
    summary = {
        "command": "collect",
        "plant": base.plant,
        "controller": base.controller,
        "solver": base.solver,
        "estimator": base.estimator,
        "sensors": _sensor_dict(base),
        "seeds": seeds,
        "runs": rows,
        "wall_time": time.perf_counter() - wall0,
    }
    write_json(out / "summary.json", summary)
    return summary


def _sensor_dict(spec: SimulationSpec) -> dict[str, Any]:
    from lmpcc.sim.sensors import SensorParams

    return (spec.sensors if spec.sensors is not None else SensorParams()).to_dict()


def format_table(summary: dict[str, Any]) -> str:
    lines = [f"{'run':28s} {'status':16s} {'passed':>6s} {'v_y est. RMS':>13s}  reason", "-" * 90]
    for r in summary["runs"]:
        est = r.get("state_estimate") or {}
        vy = est.get("vy_rms")
        lines.append(
            f"{r['folder']:28s} {r['status']:16s} {str(r['passed']):>6s} "
            f"{'-' if vy is None else f'{1e3 * vy:9.1f} mm/s':>13s}  {r['reason']}"
        )
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "collect",
        help="drive the paper's training and test manoeuvres (or --runs) and write a data folder of run logs",
        description=__doc__.split("\n\n")[0] + " Keys of summary.json in lmpcc.experiments.collect.",
    )
    p.add_argument("--runs", nargs="+", default=None, metavar="SCENARIO:KMH",
                   help="manoeuvres (default: the paper's dlc:55 dlc:80 dlc-ca:55 dlc:60 dlc-ca:60)")
    p.add_argument("--controller", choices=CONTROLLERS, default="mpcc", help="controller (default: the baseline mpcc)")
    p.add_argument("--plant", choices=PLANTS, default="highfidelity", help="plant (default: highfidelity)")
    p.add_argument("--seeds", default="0", help="sensor-noise seeds, comma-separated (default 0)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--ts", type=float, default=0.05, help="controller sampling time [s] (default: 0.05)")
    add_plant_and_solver_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="data folder")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lmpcc.experiments.simulate import sensors_from_args
    from lmpcc.experiments.sweep import parse_seeds

    runs = parse_runs(args.runs) if args.runs is not None else PAPER_RUNS
    base = SimulationSpec(
        controller=args.controller,
        plant=args.plant,
        ts=args.ts,
        mu=args.mu,
        solver=args.solver,
        detection_range=None,
        sensors=sensors_from_args(args),
        estimator=args.estimator,
    )
    if args.detection_range is not None:
        base = replace(base, scenario="dlc-ca", detection_range=args.detection_range)
        if any(k.scenario != "dlc-ca" for k in runs):
            raise ValueError("--detection-range is invalid here: it applies to dlc-ca only, and --runs has dlc runs")
    summary = collect(args.out, runs, base=base, seeds=parse_seeds(args.seeds), jobs=args.jobs,
                      progress=not args.no_progress)
    print(format_table(summary))
    print(f"lmpcc collect: wrote {args.out} ({len(summary['runs'])} runs) in {summary['wall_time']:.0f} s")
    return 0
