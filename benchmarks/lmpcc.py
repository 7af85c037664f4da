"""Benchmark: the L-MPCC's cost per step against the baseline MPCC, on the DLC-CA closed loop.

Not part of the test run. From the repository root::

    .venv/bin/python benchmarks/lmpcc.py --gp models/gp --stp models/stp --out results/bench_lmpcc
    .venv/bin/python benchmarks/lmpcc.py --stp models/stp --solvers rti --exports linearised   # the fast path
    .venv/bin/python benchmarks/lmpcc.py --stp models/stp --solvers rti --exports linearised --codegen both
    .venv/bin/python benchmarks/lmpcc.py --stp models/stp --solvers rti --exports linearised --codegen on \
        --rti-sqp stage sqpmethod     # the stage-wise SQP against CasADi's sqpmethod, in one run
    .venv/bin/python benchmarks/lmpcc.py --stp models/stp --solvers rti --exports linearised --codegen on \
        --time-budget-ms none 40      # without and with a 40 ms budget per solve

Set-up: one closed-loop run per configuration of ``lmpcc.scenarios`` ``dlc-ca`` at ``--speed-kmh`` on the
high-fidelity double-track plant (``lmpcc simulate``'s plant, sensors seeded by ``--seed``), for the
baseline MPCC and for the L-MPCC with each given model (``--gp``: L-MPCC+GP, ``--stp``: L-MPCC+STP), each
export (``linearised``, ``closed_form``) and each solver (``rti``, ``ipopt``), all in this one process,
one after the other. Threads are pinned to one (OPENBLAS/OMP/MKL) before numpy/casadi are imported. The
machine may be shared: the CPU times (process time of the solver call) are less sensitive to other
processes than the wall times.

Per configuration (``summary.json`` in ``--out``, and a table on stdout):

    build_s                   controller construction + NLP/solver build (first reset; with --codegen the
                              compile of a new NLP structure, or the load of the cached library) [s]
    codegen                   whether the NLP derivatives ran as compiled C
    rti_sqp                   the RTI's SQP (``--rti-sqp``): ``stage`` (lmpcc.control.sqp) or ``sqpmethod``
    time_budget_ms            rti: ``SolverParams.time_budget`` (``--time-budget-ms``) or None
    time_budget_steps         steps whose solve the budget ended (status ``ok:time_budget`` or ``time budget``)
    passed, status, fallbacks the run's outcome
    solve_ms                  wall time of the solver call: median / p95 / max
    solve_cpu_ms              process CPU time of the solver call: median / p95 / max
    step_ms                   wall time of the whole controller call (projection, the learned and Sigma
                              parameters' refresh, solve): median / p95 / max
    hook_ms                   the refresh of the learned (and Sigma) parameters: median / max
    variance_vs_obstacle      max over the steps with prioritisation lambda > 0.5 of cost_variance /
                              cost_obstacle, and max cost_variance / q_obs over the run (q_sigma tuning)
    latency_ms                wall time until the command is ready (step_ms without the diagnostics computed
                              after it: cost terms and learned means along the plan): median / p95 / max
    targets                   fast path: step median <= 10 ms and max < 50 ms (met_median, met_max), and the
                              same for the latency (latency_met_median, latency_met_max)
"""

from __future__ import annotations

import os
import sys

# this file is named like the package: keep its folder off the import path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

TARGET_MEDIAN_MS = 10.0
TARGET_MAX_MS = 50.0


def _stats(values: np.ndarray) -> dict[str, float | None]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(1e3 * np.median(v)), "p95": float(1e3 * np.percentile(v, 95)), "max": float(1e3 * v.max())}


RTI_SQP = {"stage": {}, "sqpmethod": {"sqp_convexify": "regularize"}}
"""``--rti-sqp``: the fast path's SQP, lmpcc's stage-wise one (the default) or CasADi's sqpmethod (the
convexification of RTI revision 1, with per-slot edge slacks; the iteration rule of the current RTI)."""


def run_config(name: str, model: str | None, export: str, solver: str, args: argparse.Namespace,
               codegen: bool = False, rti_sqp: str = "stage", budget_ms: float | None = None) -> dict[str, Any]:
    """One closed-loop DLC-CA run of a configuration; the measured numbers."""
    from lmpcc.control.closed_loop import run
    from lmpcc.scenarios import get_scenario
    from lmpcc.simulation import fast_path_edge_slots, make_controller, make_plant

    plant = make_plant("highfidelity", seed=args.seed)
    extra = {} if args.detection_range is None else {"detection_range": args.detection_range}
    scenario = get_scenario("dlc-ca", args.speed_kmh / 3.6, plant.params, **extra)
    t0 = time.perf_counter()
    ctrl = make_controller(
        "mpcc" if model is None else "lmpcc", plant, solver=solver, max_obstacles=len(scenario.obstacles),
        model=model, export=export, codegen=codegen,
        solver_options=({**RTI_SQP[rti_sqp], **({} if budget_ms is None else {"time_budget": budget_ms / 1e3})}
                        if solver == "rti" else None),
        max_edges=fast_path_edge_slots(scenario, plant) if solver == "rti" else None,  # as lmpcc simulate sizes them
    )
    from lmpcc.sim.plant import PlantInitialState

    st = scenario.start
    ctrl.reset(scenario, plant.reset(PlantInitialState(X=st.X, Y=st.Y, psi=st.psi, vx=st.vx, vy=st.vy, r=st.r), seed=args.seed))
    build = time.perf_counter() - t0  # model load, hook and NLP/solver build
    res = run(ctrl, plant, scenario, ts=0.05, t_max=args.t_max, seed=args.seed, progress=False)
    cl, log = res.controller_log, res.log
    lam = cl["prioritisation"].to_numpy(float)
    active = lam > 0.5
    q_obs = float(ctrl.params.weights.q_obs)
    var, obs = cl["cost_variance"].to_numpy(float), cl["cost_obstacle"].to_numpy(float)
    step = _stats(cl["wall_time"])
    latency = _stats(cl["latency"])
    out = {
        "controller": name,
        "model": model,
        "export": export if model is not None else None,
        "solver": solver,
        "rti_sqp": rti_sqp if solver == "rti" else None,
        "time_budget_ms": budget_ms if solver == "rti" else None,
        "time_budget_steps": int(log["status"].astype(str).str.contains("time budget|time_budget").sum()),
        "codegen": codegen,
        "build_s": build,
        "status": res.status,
        "passed": bool(res.passed),
        "steps": int(len(log)),
        "fallbacks": int(log["fallback"].astype(bool).sum()),
        "mean_iterations": float(log["iterations"].mean()) if len(log) else None,
        "solve_ms": _stats(log["solve_time"]),
        "solve_cpu_ms": _stats(cl["solve_cpu_time"]),
        "step_ms": step,
        "latency_ms": latency,
        "hook_ms": {k: v for k, v in _stats(cl["hook_time"]).items() if k != "p95"},
        "variance_vs_obstacle": {
            "max_ratio_when_prioritised": float(np.max(var[active] / np.maximum(obs[active], 1e-12))) if active.any() else None,
            "max_variance_over_q_obs": float(np.nanmax(var) / q_obs) if var.size else None,
            "max_cost_variance": float(np.nanmax(var)) if var.size else None,
        },
        "q_sigma": [float(ctrl.params.weights.q_sigma_vy), float(ctrl.params.weights.q_sigma_r)],
    }
    if solver == "rti":
        out["targets"] = {
            "step_median_ms_max": TARGET_MEDIAN_MS,
            "step_max_ms_max": TARGET_MAX_MS,
            "met_median": step["median"] is not None and step["median"] <= TARGET_MEDIAN_MS,
            "met_max": step["max"] is not None and step["max"] < TARGET_MAX_MS,
            "latency_met_median": latency["median"] is not None and latency["median"] <= TARGET_MEDIAN_MS,
            "latency_met_max": latency["max"] is not None and latency["max"] < TARGET_MAX_MS,
        }
    return out


def _fmt(s: dict[str, Any]) -> str:
    return "/".join("-" if s.get(k) is None else f"{s[k]:.1f}" for k in ("median", "p95", "max") if k in s)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--gp", type=str, default=None, help="exact-GP model directory (L-MPCC+GP)")
    p.add_argument("--stp", type=str, default=None, help="STP model directory (L-MPCC+STP)")
    p.add_argument("--speed-kmh", type=float, default=55.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--t-max", type=float, default=None, help="simulated-time limit per run [s]")
    p.add_argument("--detection-range", type=float, default=None)
    p.add_argument("--solvers", nargs="+", default=["rti", "ipopt"], choices=("rti", "ipopt", "sqp", "fatrop"))
    p.add_argument("--exports", nargs="+", default=["linearised", "closed_form"], choices=("linearised", "closed_form"))
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--codegen", choices=("off", "on", "both"), default="off",
                   help="NLP derivatives compiled to C (SolverParams.codegen): off, on, or both (each config twice)")
    p.add_argument("--rti-sqp", nargs="+", default=["stage"], choices=tuple(RTI_SQP),
                   help="the RTI's SQP: stage (lmpcc.control.sqp, default) and/or sqpmethod (CasADi; the whole-Hessian shift of RTI revision 1)")
    p.add_argument("--time-budget-ms", type=lambda v: None if v == "none" else float(v), nargs="+", default=[None],
                   help="rti: SolverParams.time_budget per solve [ms], or none (several: one configuration each; "
                        "default none)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    configs = []
    modes = {"off": [False], "on": [True], "both": [False, True]}[args.codegen]
    for solver in args.solvers:
        for sqp in (args.rti_sqp if solver == "rti" else ["stage"]):
            for budget in (args.time_budget_ms if solver == "rti" else [None]):
                for cg in modes:
                    if not args.no_baseline:
                        configs.append(("mpcc", None, "-", solver, cg, sqp, budget))
                    for label, model in (("lmpcc+gp", args.gp), ("lmpcc+stp", args.stp)):
                        if model is None:
                            continue
                        for export in args.exports:
                            configs.append((label, model, export, solver, cg, sqp, budget))
    results = []
    print(f"{'controller':<10} {'export':<12} {'solver':<6} {'sqp':<9} {'C':<2} {'pass':<5} {'fb':>3} {'it':>4}  "
          "solve ms med/p95/max   solve CPU ms          step ms (incl. params)  latency ms              hook ms med/max  "
          "build s  var/obs  budget ms (steps)")
    for name, model, export, solver, cg, sqp, budget in configs:
        r = run_config(name, model, export, solver, args, codegen=cg, rti_sqp=sqp, budget_ms=budget)
        results.append(r)
        vo = r["variance_vs_obstacle"]["max_ratio_when_prioritised"]
        budget_txt = "-" if budget is None else f"{budget:g} ({r['time_budget_steps']})"
        print(f"{name:<10} {export:<12} {solver:<6} {sqp if solver == 'rti' else '-':<9} {'y' if cg else 'n':<2} {str(r['passed']):<5} {r['fallbacks']:>3} "
              f"{(r['mean_iterations'] or 0):>4.2f}  {_fmt(r['solve_ms']):<22} {_fmt(r['solve_cpu_ms']):<21} "
              f"{_fmt(r['step_ms']):<23} {_fmt(r['latency_ms']):<23} {_fmt(r['hook_ms']):<16} {r['build_s'] or 0:>7.1f}  "
              f"{'-' if vo is None else f'{vo:.3f}':<7}  {budget_txt}", flush=True)
        if args.out is not None:  # after every configuration: an interrupted benchmark keeps what it measured
            from lmpcc.io import write_json

            args.out.mkdir(parents=True, exist_ok=True)
            write_json(args.out / "summary.json", {"config": vars(args) | {"out": str(args.out)}, "results": results})
    if args.out is not None:
        print(f"wrote {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
