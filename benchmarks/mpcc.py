"""Benchmark: solve times of the MPCC fast path against IPOPT on the same closed-loop run.

Not part of the test run (about 1-3 minutes). Run from the repository root::

    PYTHONPATH=. /work/venv/bin/python benchmarks/mpcc.py --out results/bench_mpcc
    PYTHONPATH=. /work/venv/bin/python benchmarks/mpcc.py --speed-kmh 60 --candidates   # + sqp/osqp/qrqp/FATROP

Set-up: the ISO 3888-2 double lane change (``lmpcc.scenarios.dlc``) at ``--speed-kmh`` on the nominal
plant, i.e. the single-track model with the *exact* piecewise Fiala tyre (the MPC predicts with the
smooth one), RK4 with 5 sub-steps per 50 ms controller step; no noise, so any difference between the
solvers is theirs. The **driving** controller is the fast path (default: ``SolverParams.rti()``,
CasADi ``sqpmethod`` with HPIPM, one iteration per call and more only while infeasible); its command goes to the plant. Every other solver
(IPOPT, and with ``--candidates`` the other fast-path options) runs as a **shadow** on exactly the same
measurement at every step, with its own warm start from its own previous solution; its command is only
compared with the driving one. Both take the actuator states from the measurement
(``actuator_source="measured"``), so every solver sees the same initial state. Each solver's time is the
wall time of its ``nlpsol`` call alone.

Threads are pinned to one (OPENBLAS_NUM_THREADS, OMP_NUM_THREADS) before numpy/casadi are imported. The
machine may be shared: trust the ratio (the solvers run interleaved on the same steps) over the times.

``summary.json`` (in ``--out``) keys:
    config            command-line settings, horizon N, T_s
    run               steps, status (completed / loss_of_control / failed), track_passed, track (first
                      violation: x, boundary, side), max_abs_e_con_m, min_vx_mps, wall_time_s
    solvers           per solver name: settings, build_time_s, n, median_ms, p95_ms, max_ms (wall time of
                      the solver call), cpu {median_ms, p95_ms, max_ms} (process CPU time), mean_iterations,
                      fallbacks (failed/late solves), statuses (counts), command_rms_vs_driver
                      (delta [rad], fx_front [N], fx_rear [N]; 0 for the driver)
    ratio             ipopt/fast for the median, p95 and max solve times (wall), and under "cpu" (CPU)
    targets           {"fast_median_ms_max": 10, "fast_max_ms_max": 50}, met_median, met_max
"""

from __future__ import annotations

import os
import sys

# benchmarks/lmpcc.py is named like the package: keep this folder off the import path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse
import collections
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from lmpcc.control.controller import ControllerFailure, MPCCController
from lmpcc.control.params import MPCCParams, SolverParams
from lmpcc.io import write_json
from lmpcc.scenarios import check_footprint, dlc
from lmpcc.vehicle.params import VehicleParams
from lmpcc.vehicle.single_track import SingleTrack

TARGET_MEDIAN_MS = 10.0
TARGET_MAX_MS = 50.0


def solver_set(args: argparse.Namespace) -> dict[str, SolverParams]:
    """The driving fast path first, then IPOPT, then (optionally) the other candidates."""
    extra = {} if args.fast_tol_du is None else {"sqp_tol_du": args.fast_tol_du}
    fast = SolverParams.rti(qpsol=args.qpsol, max_iter=args.fast_iter, **extra)
    out = {"fast": fast, "ipopt": SolverParams(name="ipopt")}
    if args.candidates:
        out.update(
            {
                "rti_fixed_1": SolverParams(name="sqp", qpsol="hpipm", max_iter=1, sqp_max_infeasibility=0.1),
                "sqp_hpipm_2": SolverParams(name="sqp", qpsol="hpipm", max_iter=2),
                "sqp_osqp_2": SolverParams(name="sqp", qpsol="osqp", max_iter=2),
                "sqp_qrqp_2": SolverParams(name="sqp", qpsol="qrqp", max_iter=2),
                "sqp_static_loads": fast,
                "fatrop": SolverParams(name="fatrop", max_iter=100),
            }
        )
    return out


def measurement(t: float, x: np.ndarray, u: np.ndarray) -> SimpleNamespace:
    return SimpleNamespace(
        t=t,
        X=x[0],
        Y=x[1],
        psi=x[2],
        vx=x[3],
        vy=x[4],
        r=x[5],
        delta=u[0],
        fx_front=u[1],
        fx_rear=u[2],
        ax=float("nan"),
    )


def stats_ms(times: list[float]) -> dict[str, float]:
    a = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "max_ms": float(a.max())}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speed-kmh", type=float, default=60.0, help="DLC entry speed [km/h] (default 60)")
    ap.add_argument("--qpsol", default="hpipm", choices=("hpipm", "osqp", "qrqp"), help="fast-path QP solver")
    ap.add_argument(
        "--fast-iter",
        type=int,
        default=3,
        help="largest number of SQP iterations of the fast path (default 3; it stops at feasibility)",
    )
    ap.add_argument(
        "--fast-tol-du",
        type=float,
        default=None,
        help="dual-infeasibility tolerance of the fast path (default: SolverParams.rti()'s)",
    )
    ap.add_argument(
        "--edge-margin",
        type=float,
        default=MPCCParams().edge_margin,
        help="MPCCParams.edge_margin of every solver [m] (default: the MPCCParams default)",
    )
    ap.add_argument("--candidates", action="store_true", help="also shadow-run the other fast-path options")
    ap.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (0: run to x_end)")
    ap.add_argument("--out", default="results/bench_mpcc", help="output directory for summary.json")
    args = ap.parse_args(argv)

    veh = VehicleParams()
    sc = dlc(veh.width, args.speed_kmh / 3.6)
    base = MPCCParams()
    plant = SingleTrack(veh, tyre="exact")
    solvers = solver_set(args)
    ctrls = {}
    t_build = {}
    for name, sp in solvers.items():
        lt = "static" if name == "sqp_static_loads" else base.load_transfer
        t0 = time.perf_counter()
        ctrls[name] = MPCCController(
            SingleTrack(veh, tyre="smooth"),
            MPCCParams(solver=sp, load_transfer=lt, edge_margin=args.edge_margin, max_obstacles=len(sc.obstacles)),
            name=name,
            actuator_source="measured",
        )
        t_build[name] = time.perf_counter() - t0

    x = sc.start.as_array()
    u = np.zeros(3)
    m0 = measurement(0.0, x, u)
    for c in ctrls.values():
        t0 = time.perf_counter()
        c.reset(sc, m0)
        t_build[c.name] += time.perf_counter() - t0

    times = {n: [] for n in ctrls}
    cpu = {n: [] for n in ctrls}
    iters = {n: [] for n in ctrls}
    status = {n: collections.Counter() for n in ctrls}
    fallbacks = {n: 0 for n in ctrls}
    cmd_err = {n: [] for n in ctrls}
    alive = {n: True for n in ctrls}
    states, e_con = [x.copy()], []
    run_status, reason = "completed", ""
    wall0 = time.perf_counter()
    max_steps = args.max_steps or 10**9
    k = 0
    while x[0] < sc.x_end and k < max_steps:
        t = k * base.ts
        m = measurement(t, x, u)
        driver_cmd = None
        for name, c in ctrls.items():
            if not alive[name]:
                continue
            try:
                r = c.solve(m, t)
            except ControllerFailure as exc:
                alive[name] = False
                status[name][f"terminal: {exc.reason}"] += 1
                if name == "fast":
                    run_status, reason = "failed", str(exc)
                continue
            times[name].append(r.solve_time)
            cpu[name].append(r.solve_cpu_time)
            iters[name].append(r.iterations)
            status[name][r.status.split(" (")[0]] += 1
            fallbacks[name] += int(r.fallback)
            cmd = r.command.as_array()
            if name == "fast":
                driver_cmd = cmd
                e_con.append(r.e_con)
            elif driver_cmd is not None:
                cmd_err[name].append(cmd - driver_cmd)
        if driver_cmd is None:
            break
        u = driver_cmd
        x = np.asarray(plant.step(x, u, None, base.ts, substeps=5))
        states.append(x.copy())
        if not np.all(np.isfinite(x)) or abs(np.arctan2(x[4], x[3])) > 0.35:
            run_status, reason = "loss_of_control", f"spin or non-finite state at t = {t:.2f} s"
            break
        k += 1
        if k % 50 == 0:
            print(f"  step {k}: X = {x[0]:.1f} m, Y = {x[1]:.2f} m, v_x = {x[3]:.2f} m/s", flush=True)
    wall = time.perf_counter() - wall0

    S = np.array(states)
    track = check_footprint(sc, S[:, 0], S[:, 1], S[:, 2], veh.length, veh.width)
    summary_solvers = {}
    for name, sp in solvers.items():
        if not times[name]:
            continue
        err = np.array(cmd_err[name]) if cmd_err[name] else np.zeros((1, 3))
        summary_solvers[name] = {
            "settings": {
                "name": sp.name,
                "qpsol": sp.qpsol if sp.name == "sqp" else None,
                "max_iter": sp.max_iter,
                "load_transfer": "static" if name == "sqp_static_loads" else base.load_transfer,
            },
            "build_time_s": t_build[name],
            "n": len(times[name]),
            **stats_ms(times[name]),
            "cpu": stats_ms(cpu[name]),
            "mean_iterations": float(np.mean(iters[name])),
            "fallbacks": fallbacks[name],
            "statuses": dict(status[name]),
            "command_rms_vs_driver": dict(
                zip(("delta", "fx_front", "fx_rear"), np.sqrt(np.mean(err**2, axis=0)).tolist())
            ),
        }
    fast, ipopt = summary_solvers.get("fast"), summary_solvers.get("ipopt")
    ratio = {}
    if fast and ipopt:
        ratio = {k_: ipopt[k_] / fast[k_] for k_ in ("median_ms", "p95_ms", "max_ms")}
        ratio["cpu"] = {k_: ipopt["cpu"][k_] / fast["cpu"][k_] for k_ in ("median_ms", "p95_ms", "max_ms")}
    summary = {
        "config": {
            **vars(args),
            "horizon": base.horizon,
            "ts": base.ts,
            "plant": "single-track, exact Fiala, RK4 5x10 ms",
        },
        "run": {
            "steps": k,
            "status": run_status,
            "reason": reason,
            "track_passed": bool(track.passed),
            "track": {"x_first": track.x_first, "boundary": track.boundary, "side": track.side},
            "max_abs_e_con_m": float(np.max(np.abs(e_con))) if e_con else None,
            "min_vx_mps": float(S[:, 3].min()),
            "wall_time_s": wall,
        },
        "solvers": summary_solvers,
        "ratio": ratio,
        "targets": {
            "fast_median_ms_max": TARGET_MEDIAN_MS,
            "fast_max_ms_max": TARGET_MAX_MS,
            "met_median": bool(fast and fast["median_ms"] <= TARGET_MEDIAN_MS),
            "met_max": bool(fast and fast["max_ms"] < TARGET_MAX_MS),
        },
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "summary.json", summary)

    print(f"\nDLC at {args.speed_kmh:g} km/h, {k} steps, run {run_status}, track passed: {track.passed}")
    print(
        f"{'solver [ms]':18s} {'median':>8s} {'p95':>8s} {'max':>8s} {'cpu med':>8s} {'iters':>6s} {'fallb':>5s}"
        "  cmd RMS vs driver"
    )
    for name, s in summary_solvers.items():
        c = s["command_rms_vs_driver"]
        print(
            f"{name:18s} {s['median_ms']:8.2f} {s['p95_ms']:8.2f} {s['max_ms']:8.2f} {s['cpu']['median_ms']:8.2f} "
            f"{s['mean_iterations']:6.2f} "
            f"{s['fallbacks']:5d}  delta {c['delta']:.4f} rad, Fx {c['fx_front']:.0f}/{c['fx_rear']:.0f} N"
        )
    if ratio:
        print(
            f"IPOPT / fast: median {ratio['median_ms']:.2f}x, p95 {ratio['p95_ms']:.2f}x, max {ratio['max_ms']:.2f}x"
        )
    print(
        f"targets: median <= {TARGET_MEDIAN_MS:g} ms: {summary['targets']['met_median']}, "
        f"max < {TARGET_MAX_MS:g} ms: {summary['targets']['met_max']}"
    )
    print(f"wrote {out / 'summary.json'}")
    return summary


if __name__ == "__main__":
    main()
