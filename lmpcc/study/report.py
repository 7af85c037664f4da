"""The study's results table, the paper's claims against our numbers, and the report files.

Everything here works on plain data (the stage results of :mod:`lmpcc.study.reproduce`), so it is
tested on synthetic numbers. SI inside; km/h and degrees only in the Markdown.

Closed-loop rows (:data:`RESULT_COLUMNS`, also ``results.csv``): ``controller``, ``case`` (``paper``: the
paper's 65 km/h, ``critical``: the lowest speed at which the baseline fails at every seed), ``scenario``,
``speed_kmh``, ``available`` (false: the controller is not in this build, or its model failed to train),
``state`` (run ``cached`` / ``done`` / ``error`` / ``not available``), ``status``, ``passed``, ``x_first_m``,
``boundary``, ``side`` (where the car first left the track), ``rms_true_fy_front_N``, ``rms_true_fy_rear_N``,
``rms_true_r_radps`` (RMS over the run of the plant's true value minus the controller model's prediction,
learned mean included; r: true r(t_k+1) minus the one-step prediction), ``rms_meas_*`` (the same against the
measurements, :func:`lmpcc.control.metrics.mismatch_rms`), ``red_true_*_vs_mpcc_pct`` and
``red_true_*_vs_gp_pct`` (100 (1 - RMS / RMS of the MPCC or L-MPCC+GP row of the same case)),
``peak_sideslip_rad`` (max |beta|), ``peak_vy_mps``, ``peak_lateral_acceleration_mps2``, ``mean_speed_dlc_mps``
(mean v_x inside the manoeuvre), ``peak_ax_after_mps2`` (max a_x after the last gate: regaining speed),
``solve_time_median_s``, ``solve_time_max_s``, ``limit_<course>_kmh_min`` / ``_median`` / ``_max`` (highest
passing speed over the seeds, ``dlc`` and ``dlc_ca``), ``folder`` (the run, relative to the study).
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "RESULT_COLUMNS",
    "VERDICTS",
    "add_reductions",
    "assemble_rows",
    "claims",
    "closed_loop_row",
    "format_report",
    "format_results_md",
    "results_csv",
]

CHANNELS = ("fy_front", "fy_rear", "r")
CHANNEL_UNITS = {"fy_front": "N", "fy_rear": "N", "r": "radps"}
MODEL_CHANNEL = {"fy_front": "dfy_front", "fy_rear": "dfy_rear", "r": "dr"}
COURSES = (("dlc", "dlc"), ("dlc-ca", "dlc_ca"))
VERDICTS = ("holds", "partly holds", "does not hold", "not tested")
NOT_AVAILABLE = "not available in this build"

RESULT_COLUMNS: tuple[str, ...] = (
    ("controller", "case", "scenario", "speed_kmh", "available", "state", "status", "reason", "passed", "x_first_m",
     "boundary", "side")
    + tuple(f"rms_true_{c}_{CHANNEL_UNITS[c]}" for c in CHANNELS)
    + tuple(f"rms_meas_{c}_{CHANNEL_UNITS[c]}" for c in CHANNELS)
    + tuple(f"red_true_{c}_vs_mpcc_pct" for c in CHANNELS)
    + tuple(f"red_true_{c}_vs_gp_pct" for c in CHANNELS)
    + ("peak_sideslip_rad", "peak_vy_mps", "peak_lateral_acceleration_mps2", "mean_speed_dlc_mps",
       "peak_ax_after_mps2", "solve_time_median_s", "solve_time_max_s")
    + tuple(f"limit_{c}_kmh_{s}" for _, c in COURSES for s in ("min", "median", "max"))
    + ("folder",)
)

LABEL = {"mpcc": "MPCC", "lmpcc-gp": "L-MPCC+GP", "lmpcc-stp": "L-MPCC+STP", "oracle": "oracle MPCC",
         "lmpcc-gp-mean": "L-MPCC+GP, mean only", "lmpcc-gp-var": "L-MPCC+GP, variance only",
         "lmpcc-stp-mean": "L-MPCC+STP, mean only", "lmpcc-stp-var": "L-MPCC+STP, variance only"}


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _rms(v: np.ndarray) -> float | None:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v * v))) if v.size else None


def _empty_row(label: str, case: str, scenario: str, speed_kmh: float | None) -> dict[str, Any]:
    row: dict[str, Any] = {k: None for k in RESULT_COLUMNS}
    row.update(controller=label, case=case, scenario=scenario, speed_kmh=speed_kmh)
    return row


def unavailable_row(label: str, case: str, scenario: str, speed_kmh: float | None, why: str = NOT_AVAILABLE) -> dict[str, Any]:
    """The row of a controller that was not run (not in this build, or its model failed)."""
    row = _empty_row(label, case, scenario, speed_kmh)
    row.update(available=False, state="not available", status=why, passed=None)
    return row


def log_metrics(log: Any, x_out: float | None) -> dict[str, float | None]:
    """From a run log: true-mismatch RMS per channel, peak |v_y| and the peak a_x after ``x_out`` [m]."""
    out: dict[str, float | None] = {}
    fyf = log["true_fy_front"].to_numpy(float) - log["model_fy_front"].to_numpy(float)
    fyr = log["true_fy_rear"].to_numpy(float) - log["model_fy_rear"].to_numpy(float)
    r = log["true_r"].to_numpy(float)[1:] - log["model_r_next"].to_numpy(float)[:-1]
    for c, v in zip(CHANNELS, (fyf, fyr, r)):
        out[f"rms_true_{c}_{CHANNEL_UNITS[c]}"] = _rms(v)
    vy = np.abs(log["true_vy"].to_numpy(float))
    out["peak_vy_mps"] = float(np.nanmax(vy)) if vy.size else None
    ax = log["true_ax"].to_numpy(float)
    after = log["true_X"].to_numpy(float) > x_out if x_out is not None else np.zeros(ax.size, bool)
    out["peak_ax_after_mps2"] = float(np.nanmax(ax[after])) if after.any() else None
    return out


def _x_out(scenario: str, speed: float) -> float | None:
    from lmpcc.control.metrics import dlc_span
    from lmpcc.scenarios import get_scenario
    from lmpcc.vehicle.params import VehicleParams

    span = dlc_span(get_scenario(scenario, speed, VehicleParams()))
    return None if span is None else span[1]


def closed_loop_row(label: str, case: str, spec: Any, summary: Mapping[str, Any] | None, folder: Path | None,
                    root: Path, state: str, error: str | None = None) -> dict[str, Any]:
    """One row of the results (module docstring) from a run's simulate summary and its log; a run that
    raised is a row with status ``error``."""
    row = _empty_row(label, case, spec.scenario, float(spec.speed_kmh))
    row.update(available=True, state=state, folder=os.path.relpath(folder, root) if folder is not None else None)
    if summary is None:
        row.update(status="error", reason=error, passed=False)
        return row
    m, tr = summary.get("metrics") or {}, summary.get("track") or {}
    row.update(
        status=summary.get("status"), reason=summary.get("reason"), passed=bool(summary.get("passed")),
        x_first_m=_num(tr.get("x_first")),
        boundary=tr.get("boundary") or None, side=tr.get("side") or None,
        peak_sideslip_rad=_num(m.get("peak_sideslip")),
        peak_lateral_acceleration_mps2=_num(m.get("peak_lateral_acceleration")),
        mean_speed_dlc_mps=_num(m.get("mean_speed_dlc")), solve_time_median_s=_num(m.get("solve_time_median")),
        solve_time_max_s=_num(m.get("solve_time_max")),
        **{f"rms_meas_{c}_{CHANNEL_UNITS[c]}": _num(m.get(f"rms_mismatch_{c}")) for c in CHANNELS},
    )
    log_file = None if folder is None else Path(folder) / "log.parquet"
    if log_file is not None and log_file.is_file():
        import pandas as pd

        row.update(log_metrics(pd.read_parquet(log_file), _x_out(spec.scenario, spec.speed_kmh / 3.6)))
    return row


def _reduction(value: float | None, ref: float | None) -> float | None:
    if value is None or ref is None or ref <= 0:
        return None
    return 100.0 * (1.0 - value / ref)


def add_reductions(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Fill ``red_true_*_vs_mpcc_pct`` / ``_vs_gp_pct`` against the MPCC / L-MPCC+GP row of the same case."""
    for row in rows:
        for ref_label, tag in (("mpcc", "mpcc"), ("lmpcc-gp", "gp")):
            ref = next((r for r in rows if r["controller"] == ref_label and r["case"] == row["case"]), None)
            for c in CHANNELS:
                key = f"rms_true_{c}_{CHANNEL_UNITS[c]}"
                val = _reduction(row.get(key), ref.get(key) if ref else None)
                row[f"red_true_{c}_vs_{tag}_pct"] = None if row["controller"] == ref_label else val
    return rows


def add_limits(rows: list[dict[str, Any]], limits: Mapping[str, Mapping[str, Any]]) -> None:
    """Copy the sweeps' limits (``limits[controller][course]`` -> min/median/max) into the rows."""
    for row in rows:
        for course, tag in COURSES:
            lim = (limits.get(row["controller"]) or {}).get(course) or {}
            for s in ("min", "median", "max"):
                row[f"limit_{tag}_kmh_{s}"] = _num(lim.get(f"limit_kmh_{s}"))


def limits_from_sweeps(sweeps: Mapping[str, Mapping[str, Any]], labels: Sequence[str],
                       top_kmh: float | None = None) -> dict[str, Any]:
    """``{controller: {course: {limit_kmh_by_seed, limit_kmh_min/median/max, available, lowest_tested_kmh,
    median_at_top, gap_closed_pct}}}``; ``median_at_top``: the median is ``top_kmh``, the highest speed the
    search could test (the grid's or the window's top), so it is a lower bound."""
    out: dict[str, Any] = {}
    for label in labels:
        res = sweeps.get(label)
        out[label] = {}
        for course, _ in COURSES:
            agg = next((a for a in (res or {}).get("limits", []) if a["scenario"] == course), None)
            tested = [run["speed_kmh"] for r in (res or {}).get("results", []) if r.get("scenario") == course
                      for run in r.get("runs", [])]
            out[label][course] = {"available": agg is not None,
                                  "lowest_tested_kmh": min(tested) if tested else None,
                                  **{k: (agg or {}).get(k) for k in ("limit_kmh_by_seed", "limit_kmh_min",
                                                                     "limit_kmh_median", "limit_kmh_max")}}
            med = _num(out[label][course]["limit_kmh_median"])
            out[label][course]["median_at_top"] = bool(top_kmh is not None and med is not None
                                                       and med >= top_kmh - 1e-9)
    add_gap_closed(out)
    return out


def add_gap_closed(limits: dict[str, Any], baseline: str = "mpcc", bound: str = "oracle") -> None:
    """Per controller and course ``gap_closed_pct``: the share of the gap between the baseline's and the
    bound's median limit that the controller's median limit closes, 100 (L - B) / (O - B) [%]; None where
    a median is missing or the bound is not above the baseline (and for the baseline and the bound)."""
    for label, by_course in limits.items():
        for course, lim in by_course.items():
            value = None
            if label not in (baseline, bound):
                b = _num(((limits.get(baseline) or {}).get(course) or {}).get("limit_kmh_median"))
                o = _num(((limits.get(bound) or {}).get(course) or {}).get("limit_kmh_median"))
                c = _num(lim.get("limit_kmh_median"))
                if None not in (b, o, c) and o > b:
                    value = 100.0 * (c - b) / (o - b)
            lim["gap_closed_pct"] = value


# ---- claims --------------------------------------------------------------------------------------------
PAPER = {
    1: "Baseline MPCC leaves the track on the right at ≈ 130 m; L-MPCC+GP and L-MPCC+STP avoid both obstacles "
       "and stay on the road (DLC-CA, 65 km/h)",
    2: "L-MPCC+STP vs MPCC: RMS mismatch F_y,F −33.14 %, F_y,R −24.85 %, r −60.61 %",
    3: "L-MPCC+STP vs L-MPCC+GP: RMS mismatch F_y,F −20.14 %, F_y,R −11.85 %, r −61.33 %",
    4: "L-MPCC+STP: peak lateral velocity and sideslip −76 % vs L-MPCC+GP, at an overall higher speed",
    5: "L-MPCC+STP performs the evasive manoeuvre at an 8.5 % higher velocity than the MPCC",
    6: "L-MPCC+STP has a lower longitudinal acceleration when it regains speed after the manoeuvre",
}
PAPER_REDUCTIONS = {2: (33.14, 24.85, 60.61), 3: (20.14, 11.85, 61.33)}


def _row(rows: Sequence[Mapping[str, Any]], label: str, case: str) -> Mapping[str, Any] | None:
    r = next((r for r in rows if r["controller"] == label and r["case"] == case), None)
    return r if r is not None and r.get("available") and r.get("status") != "error" else None


def _claim(n: int, ours: str, verdict: str, reason: str) -> dict[str, Any]:
    assert verdict in VERDICTS, verdict
    return {"number": n, "claim": PAPER[n], "paper": PAPER[n], "ours": ours, "verdict": verdict, "reason": reason}


def _deg(v: float | None) -> str:
    return "-" if v is None else f"{math.degrees(v):.2f}°"


def _kmh(v: float | None) -> str:
    return "-" if v is None else f"{3.6 * v:.1f} km/h"


def _where(r: Mapping[str, Any]) -> str:
    if r.get("passed"):
        return "passed"
    if r.get("x_first_m") is not None:
        return f"left at x = {r['x_first_m']:.0f} m ({r.get('boundary')}, {r.get('side')})"
    if r.get("status") == "error":
        return f"run raised: {str(r.get('reason'))[:120]}"
    # "controller raised ControllerFailure: MPCC terminal failure at t = ...: N consecutive failed solves
    # (limit N); last status: ...": the failure and its time say it; the solver's last status is in the run
    reason = str(r.get("reason") or "").replace("controller raised ControllerFailure: ", "").split("; last status")[0]
    return f"failed ({reason[:100]})" if reason else f"failed ({r.get('status')})"


_MISSING = ("L-MPCC not run (not in this build, its model failed to train, or the model is for another "
            "vehicle: see results.md)")


def claims(rows: Sequence[Mapping[str, Any]], limits: Mapping[str, Any], case: str = "critical",
           speed_kmh: float | None = None) -> list[dict[str, Any]]:
    """The paper's claims 1-6 (vehicle-mpcc.md §10) against the closed-loop rows of ``case`` and the
    sweeps' limits: one record per claim with ``ours``, ``verdict`` (:data:`VERDICTS`) and ``reason``."""
    at = f" at {speed_kmh:g} km/h" if speed_kmh is not None else ""
    base, gp, stp = (_row(rows, c, case) for c in ("mpcc", "lmpcc-gp", "lmpcc-stp"))
    return [_claim_1(base, gp, stp, at), *_claims_2_3(base, gp, stp, at), _claim_4(gp, stp), _claim_5(limits),
            _claim_6(base, gp, stp)]


def _claim_1(base: Mapping[str, Any] | None, gp: Mapping[str, Any] | None, stp: Mapping[str, Any] | None,
             at: str) -> dict[str, Any]:
    """Pass / fail and where."""
    if base is None:
        return _claim(1, "baseline not run", "not tested", "no baseline run")
    b = _where(base)
    right_130 = (not base["passed"] and base.get("side") == "right" and base.get("x_first_m") is not None
                 and abs(base["x_first_m"] - 130.0) <= 15.0)
    if gp is None or stp is None:
        part = "matches" if right_130 else "differs" if not base["passed"] else "does not hold"
        return _claim(1, f"MPCC{at}: {b}", "not tested", _MISSING + "; the baseline part " + part)
    ours = f"MPCC{at}: {b}; L-MPCC+GP: {_where(gp)}; L-MPCC+STP: {_where(stp)}"
    learned_pass = [bool(gp["passed"]), bool(stp["passed"])]
    if not base["passed"] and all(learned_pass):
        verdict = "holds" if right_130 else "partly holds"
        reason = "" if right_130 else "the baseline fails, but not on the right at ≈ 130 m"
    elif not base["passed"] and any(learned_pass):
        verdict, reason = "partly holds", "only one of the learned controllers passes"
    else:
        verdict = "does not hold"
        reason = "the baseline passes" if base["passed"] else "neither learned controller passes"
    return _claim(1, ours, verdict, reason)


def _claims_2_3(base: Mapping[str, Any] | None, gp: Mapping[str, Any] | None, stp: Mapping[str, Any] | None,
                at: str) -> list[dict[str, Any]]:
    """The true-mismatch RMS reductions of the STP against the baseline (2) and the GP (3)."""
    out = []
    for n, ref, tag in ((2, base, "mpcc"), (3, gp, "gp")):
        if stp is None or ref is None:
            out.append(_claim(n, "-", "not tested", _MISSING))
            continue
        reds = [stp.get(f"red_true_{c}_vs_{tag}_pct") for c in CHANNELS]
        ours = ", ".join(f"{name} {'-' if v is None else f'{-v:+.1f} %'}"
                         for name, v in zip(("F_y,F", "F_y,R", "r"), reds))
        known = [v for v in reds if v is not None]
        lower = sum(v > 0 for v in known)
        if len(known) == 3 and lower == 3:
            close = all(abs(v - p) <= 0.5 * p for v, p in zip(known, PAPER_REDUCTIONS[n]))
            verdict = "holds"
            reason = "every channel reduced" + ("; magnitudes within ±50 % of the paper's" if close else
                                                  "; magnitudes differ from the paper's")
        elif lower:
            verdict, reason = "partly holds", f"{lower} of {len(known)} channels reduced"
        else:
            verdict, reason = "does not hold", "no channel reduced" if known else "no mismatch RMS"
        out.append(_claim(n, ours + f" (true mismatch, each in its own closed loop{at})", verdict, reason))
    return out


def _claim_4(gp: Mapping[str, Any] | None, stp: Mapping[str, Any] | None) -> dict[str, Any]:
    """Peak v_y and sideslip against the GP, at a higher speed."""
    if stp is None or gp is None:
        return _claim(4, "-", "not tested", _MISSING)
    vals = {k: (stp.get(k), gp.get(k)) for k in ("peak_sideslip_rad", "peak_vy_mps", "mean_speed_dlc_mps")}
    red = {k: _reduction(a, b) for k, (a, b) in vals.items() if k != "mean_speed_dlc_mps"}
    faster = None if None in vals["mean_speed_dlc_mps"] else vals["mean_speed_dlc_mps"][0] > vals["mean_speed_dlc_mps"][1]
    lower = [v is not None and v > 0 for v in red.values()]
    pct = {k: ("-" if v is None else f"{-v:+.0f} %") for k, v in red.items()}
    ours = (f"peak abs(β) {_deg(vals['peak_sideslip_rad'][0])} vs {_deg(vals['peak_sideslip_rad'][1])} "
            f"({pct['peak_sideslip_rad']}), peak abs(v_y) {pct['peak_vy_mps']}; "
            f"mean speed in the DLC {_kmh(vals['mean_speed_dlc_mps'][0])} vs {_kmh(vals['mean_speed_dlc_mps'][1])}")
    if all(lower) and faster:
        verdict, reason = "holds", "lower peaks at a higher mean speed"
    elif any(lower) or faster:
        verdict = "partly holds"
        reason = "lower peaks but not faster" if all(lower) else ("faster, peaks not lower" if faster and not any(lower)
                                                                      else "mixed")
    else:
        verdict, reason = "does not hold", "higher peaks and not faster"
    return _claim(4, ours, verdict, reason)


def _claim_5(limits: Mapping[str, Any]) -> dict[str, Any]:
    """The limit-speed gain on DLC-CA."""
    lim_b = (limits.get("mpcc") or {}).get("dlc-ca") or {}
    lim_s = (limits.get("lmpcc-stp") or {}).get("dlc-ca") or {}
    vb, vs = _num(lim_b.get("limit_kmh_median")), _num(lim_s.get("limit_kmh_median"))
    if vs is None or vb is None:
        def _lim(v: float | None, lim: Mapping[str, Any]) -> str:
            if v is not None:
                return f"{v:g} km/h"
            low = lim.get("lowest_tested_kmh")
            return f"< {low:g} km/h" if low is not None else "-"

        return _claim(5, f"median limit on DLC-CA: MPCC {_lim(vb, lim_b)}"
                         + (f", L-MPCC+STP {_lim(vs, lim_s)}" if lim_s.get("available") else ""),
                      "not tested", _MISSING if not lim_s.get("available") else
                      "a controller failed at the lowest tested speed: lower the sweep's speeds")
    gain = 100.0 * (vs / vb - 1.0)
    ours = f"median limit on DLC-CA: L-MPCC+STP {vs:g} km/h vs MPCC {vb:g} km/h ({gain:+.1f} %)"
    # a median at the top of the searched speeds is a lower bound: the gain is then only bounded
    if lim_b.get("median_at_top"):
        return _claim(5, ours.replace(f"MPCC {vb:g}", f"MPCC ≥ {vb:g}"), "not tested",
                      "the baseline's median limit is the highest speed searched: raise the sweep's speeds")
    if lim_s.get("median_at_top"):
        ours = (ours.replace(f"STP {vs:g} km/h", f"STP ≥ {vs:g} km/h")
                .replace(f"({gain:+.1f} %)", f"(≥ {gain:+.1f} %)"))
        if gain < 4.0:
            return _claim(5, ours, "not tested", "L-MPCC+STP's median limit is the highest speed searched and "
                                                 "the gain up to it is below the rule's 4 %: raise the speeds")
    if gain >= 4.0:
        verdict, reason = "holds", "a gain of at least half the paper's"
    elif gain > 0:
        verdict, reason = "partly holds", "a smaller gain than the paper's"
    else:
        verdict, reason = "does not hold", "no gain"
    return _claim(5, ours, verdict, reason)


def _claim_6(base: Mapping[str, Any] | None, gp: Mapping[str, Any] | None,
             stp: Mapping[str, Any] | None) -> dict[str, Any]:
    """The longitudinal acceleration when regaining speed after the manoeuvre."""
    if stp is None or base is None or gp is None:
        return _claim(6, "-", "not tested", _MISSING)
    a = {k: r.get("peak_ax_after_mps2") for k, r in (("stp", stp), ("mpcc", base), ("gp", gp))}
    names = {"mpcc": "MPCC", "gp": "GP"}
    others = [k for k in ("mpcc", "gp") if a[k] is not None]
    if a["stp"] is None or not others:
        text = ("L-MPCC+STP did not reach the run-out" if a["stp"] is None
                else "neither MPCC nor L-MPCC+GP reached the run-out")
        return _claim(6, text, "not tested", "a run ended before the last gate")
    else:
        # the controllers that reached the run-out: a car that left the track has no speed to regain
        ours = (f"peak a_x after the manoeuvre: STP {a['stp']:.2f}, "
                + ", ".join(f"{names[k]} {a[k]:.2f}" for k in others) + " m/s²"
                + "".join(f"; {names[k]} did not reach the run-out" for k in ("mpcc", "gp") if k not in others))
        # lower by more than AX_TOLERANCE: a car that hardly brakes regains ~0.01 m/s^2 either way
        n_lower = sum(a["stp"] < a[k] - AX_TOLERANCE for k in others)
        if len(others) == 2:
            verdict = {2: "holds", 1: "partly holds", 0: "does not hold"}[n_lower]
            reason = "" if n_lower == 2 else f"lower than {n_lower} of the 2 others (by > {AX_TOLERANCE:g} m/s²)"
        else:
            verdict = "partly holds" if n_lower else "does not hold"
            reason = (f"compared with {names[others[0]]} only"
                      + ("" if n_lower else f"; not lower by > {AX_TOLERANCE:g} m/s²"))
        return _claim(6, ours, verdict, reason)


AX_TOLERANCE = 0.05
"""Claim 6: peak a_x differences up to this [m/s^2] count as equal."""


SETUP_DIFFERENCES = (
    "Plant: our double-track plant with Magic-Formula combined-slip tyres, load transfer and actuator lags "
    "(or the commonroad multi-body model), not the paper's vehicle / simulator.",
    "Weights, horizon and solver settings are ours (lmpcc.control.params.MPCCParams); the paper does not give "
    "all of them.",
    "Sensors: simulated test-vehicle sensors with noise and outliers and a kinematic Kalman filter for the "
    "state; the paper assumes measured v_y and r.",
    "Obstacles: known within 15 m of the car's front and kept away by discs covering the body, not the "
    "paper's CG-point ellipse.",
    "Δr is added at the end of each stage (x+ = Φ + e_r Δr), not in eq. (1)'s coupling terms.",
    "Mismatch RMS against the plant's true forces and yaw rate (simulation), beside the measured ones.",
)


# ---- tables and files ----------------------------------------------------------------------------------
def plant_title(context: Mapping[str, Any]) -> str:
    """``"<plant> plant"``, with the car when the study chose one (``--vehicle``)."""
    car = context.get("vehicle")
    return f"{context['plant']} plant" + (f" driving the {car} car" if car else "")


def _f(v: Any, spec: str, scale: float = 1.0) -> str:
    x = _num(v)
    return "-" if x is None else format(scale * x, spec)


def format_results_md(rows: Sequence[Mapping[str, Any]], evaluation: Mapping[str, Any], limits: Mapping[str, Any],
                      context: Mapping[str, Any]) -> str:
    """``results.md``: closed-loop rows, limit speeds and the offline model evaluation."""
    s = context["settings"]
    lines = [f"# Results ({'quick' if context.get('quick') else 'full'} study, {plant_title(context)})", ""]
    crit = context.get("critical_speed_kmh")
    lines.append(f"Seeds {', '.join(map(str, s.seeds))}; solver {s.solver}; critical speed "
                 f"{'-' if crit is None else f'{crit:g} km/h'}"
                 f" (lowest DLC-CA speed at which the baseline fails at every seed); closed-loop runs on DLC-CA at "
                 f"seed {s.seeds[0]}.")
    if not context.get("lmpcc_available"):
        lines.append("")
        lines.append(f"**L-MPCC+GP and L-MPCC+STP: {NOT_AVAILABLE}** (this build's simulate has no L-MPCC); "
                     "their models are trained and evaluated offline below.")
    lines += ["", "## Closed loop", "",
              "| controller | case | speed [km/h] | result | RMS true ΔF_y,F / ΔF_y,R [N] | RMS true Δr [rad/s] "
              "| vs MPCC F,R,r [%] | vs GP F,R,r [%] | RMS measured F / R [N], r [rad/s] | peak β [°] | peak a_y [m/s²] "
              "| mean v in DLC [km/h] | solve median / max [ms] |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r.get("available"):
            lines.append(f"| {LABEL.get(r['controller'], r['controller'])} | {r['case']} | {_f(r['speed_kmh'], 'g')} "
                         f"| {r['status']} | | | | | | | | | |")
            continue
        red = lambda tag: " / ".join(_f(r.get(f"red_true_{c}_vs_{tag}_pct"), "+.1f", -1.0) for c in CHANNELS)  # noqa: E731
        lines.append(
            f"| {LABEL.get(r['controller'], r['controller'])} | {r['case']} | {_f(r['speed_kmh'], 'g')} | {_where(r)} "
            f"| {_f(r['rms_true_fy_front_N'], '.0f')} / {_f(r['rms_true_fy_rear_N'], '.0f')} "
            f"| {_f(r['rms_true_r_radps'], '.4f')} | {red('mpcc')} | {red('gp')} "
            f"| {_f(r['rms_meas_fy_front_N'], '.0f')} / {_f(r['rms_meas_fy_rear_N'], '.0f')}, "
            f"{_f(r['rms_meas_r_radps'], '.4f')} | {_f(r['peak_sideslip_rad'], '.2f', 180 / math.pi)} "
            f"| {_f(r['peak_lateral_acceleration_mps2'], '.2f')} | {_f(r['mean_speed_dlc_mps'], '.1f', 3.6)} "
            f"| {_f(r['solve_time_median_s'], '.0f', 1e3)} / {_f(r['solve_time_max_s'], '.0f', 1e3)} |")
    lines += ["", "Reductions are of the RMS of the true mismatch (plant minus the controller's model incl. the "
              "learned mean); negative = lower than the reference.", "",
              "## Highest passing speed [km/h] (min / median / max over seeds)", "",
              "| controller | DLC | DLC-CA |", "|---|---|---|"]
    for label, by_course in limits.items():
        cells = []
        for course, _ in COURSES:
            lim = by_course.get(course) or {}
            if course not in s.scenarios:
                cells.append("not swept (no claim needs it)")
            elif not lim.get("available"):
                cells.append((context.get("unavailable") or {}).get(label, NOT_AVAILABLE))
            elif lim.get("limit_kmh_median") is None and lim.get("lowest_tested_kmh") is not None:
                cells.append(f"< {lim['lowest_tested_kmh']:g} (failed at the lowest tested speed)")
            else:
                text = " / ".join(_f(lim.get(f"limit_kmh_{k}"), "g") for k in ("min", "median", "max"))
                if _num(lim.get("limit_kmh_max")) is not None and lim["limit_kmh_max"] >= s.searched_kmh[1]:
                    text += " (top of the searched speeds reached: at least this)"
                cells.append(text)
        lines.append(f"| {LABEL.get(label, label)} | {cells[0]} | {cells[1]} |")
    gaps = [(label, [((by_course.get(course) or {}).get("gap_closed_pct")) for course, _ in COURSES])
            for label, by_course in limits.items()]
    gaps = [(label, g) for label, g in gaps if any(v is not None for v in g)]
    if gaps:
        lines += ["", "Share of the gap between the baseline's and the oracle's median limit that a controller's "
                  "median limit closes [%] (100: as far as the bound; a limit at the top of the grid makes it a "
                  "lower bound; where the oracle's median is within a few km/h of the baseline's the share is "
                  "large and says little):", "", "| controller | DLC | DLC-CA |", "|---|---|---|"]
        lines += [f"| {LABEL.get(label, label)} | {_f(g[0], '.0f')} | {_f(g[1], '.0f')} |" for label, g in gaps]
    search = search_text(s)
    lines += ["", f"{search[0].upper()}{search[1:]}; the oracle MPCC predicts with the plant's own physics (the "
              "bound).",
              "", "## Mismatch models on the test runs (DLC 60, DLC-CA 60 km/h; offline)", "",
              "| model | channel | RMS true, nominal | RMS true, learned | reduction [%] | RMS measured, nominal "
              "| learned | reduction [%] | 2σ coverage |", "|---|---|---|---|---|---|---|---|---|"]
    for kind, ev in evaluation.items():
        if ev.get("failed"):
            lines.append(f"| {kind.upper()} | - | failed: {ev.get('error')} | | | | | | |")
            continue
        for ch, m in (ev.get("metrics") or {}).items():
            lines.append(f"| {kind.upper()} | {ch} [{m.get('unit')}] | {_f(m.get('rms_nominal_true'), '.4g')} "
                         f"| {_f(m.get('rmse_true'), '.4g')} | {_f(m.get('reduction_true_pct'), '.1f')} "
                         f"| {_f(m.get('rms_nominal'), '.4g')} | {_f(m.get('rmse'), '.4g')} "
                         f"| {_f(m.get('rmse_reduction_pct'), '.1f')} | {_f(m.get('coverage_2sigma'), '.2f')} |")
    return "\n".join(lines) + "\n"


def search_text(s: Any) -> str:
    """How the sweeps searched the limits, in words."""
    if s.window_kmh is not None:
        lo, hi = s.window_kmh
        starts = ", ".join(f"{LABEL.get(k, k)} {v:g}" for k, v in _in_table_order(s.start_kmh))
        return (f"limits searched on {', '.join(c.upper() for c in s.scenarios)} inside {lo:g}-{hi:g} km/h to "
                f"{s.resolution_kmh:g} km/h" + (f", starting at {starts} km/h" if starts else ""))
    return (f"sweep grid {', '.join(f'{v:g}' for v in s.sweep_speeds_kmh)} km/h on "
            f"{', '.join(c.upper() for c in s.scenarios)}, bisected to {s.resolution_kmh:g} km/h")


def format_report(claim_list: Sequence[Mapping[str, Any]], context: Mapping[str, Any], case_speed: float | None,
                  *, scope: Mapping[str, Sequence[str]] | None = None, sections: Sequence[Sequence[str]] = (),
                  block: str | None = None) -> str:
    """``report.md``: each claim beside our numbers, with its verdict and reason, and the set-up differences.

    ``scope``: ``left_out`` (what the study does not do that the full study does) and ``edge_notes`` (where
    its window search could not place a speed; :mod:`lmpcc.study.scope`); ``sections``: further sections
    (the comparison with the full study, the ablations) as lines; ``block``: the machine-readable verdicts
    (:func:`lmpcc.study.reference.verdict_block`), last."""
    lines = [f"# The paper's claims against this study ({plant_title(context)}"
             f"{', models from ' + str(context['models_from']) if context.get('models_from') else ''})", ""]
    at = '' if case_speed is None else f' ({case_speed:g} km/h)'
    if context.get("critical_speed_kmh") is not None:
        where = (f"Claims 1-4 and 6 are judged on DLC-CA at the critical speed{at}, where our baseline fails at "
                 "every seed (the paper's 65 km/h is the headline where its baseline fails; our set-up's limit "
                 "differs)")
    else:
        where = (f"Claims 1-4 and 6 are judged on DLC-CA at the paper's headline speed{at}: our baseline passed "
                 "every tested speed at some seed, so this set-up has no critical speed in the grid")
    lines.append(where + "; claim 5 on the sweeps' median limit speeds. A qualitative reproduction (ordering, "
                 "pass/fail) is expected, not matching digits.")
    s = context["settings"]
    lines += ["", f"Study settings: seeds {', '.join(map(str, s.seeds))}; MPCC solver {s.solver} (logs collected "
              f"with {s.collect_solver}); {search_text(s)}; dictionaries of {s.n_dict} points, {s.max_iter} "
              "optimiser iterations."]
    scope = scope or {}
    for note in scope.get("edge_notes") or ():
        lines += ["", f"**Outside the window:** {note}"]
    if scope.get("left_out"):
        what = "The quick study" if context.get("quick") else "This study"
        lines += ["", f"{what} leaves out or does otherwise than the full study (`lmpcc reproduce`):", ""]
        lines += [f"- {item};" for item in scope["left_out"]]
        lines[-1] = lines[-1][:-1] + "."
    lines += ["", "| # | paper | ours | verdict | reason |", "|---|---|---|---|---|"]
    for c in claim_list:
        lines.append(f"| {c['number']} | {c['paper']} | {c['ours']} | **{c['verdict']}** | {c['reason'] or '-'} |")
    for section in sections:
        lines += [""] + list(section)
    lines += ["", "## Set-up differences that matter", ""] + [f"- {d}" for d in SETUP_DIFFERENCES]
    if block:
        lines += ["", "## Verdicts (machine-readable, lmpcc.study.reference)", "", block]
    return "\n".join(lines) + "\n"


def results_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """``results.csv``: :data:`RESULT_COLUMNS`, SI (units in the column names), empty = not available."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(RESULT_COLUMNS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in RESULT_COLUMNS})
    return buf.getvalue()


def assemble_rows(context: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The closed-loop rows of every controller and case, unavailable ones included, in table order; the
    ablations (``context['ablations']``) where they ran, after the controllers."""
    closed = context["closed_loop"]
    speeds = closed.get("speeds_kmh", {})
    got = {(r["controller"], r["case"]): r for r in closed.get("rows", []) if r is not None}
    rows = []
    ablations = list(context.get("ablations") or ())
    for label in list(context["controllers"]) + ablations:
        for case, v in speeds.items():
            if (label, case) in got:
                rows.append(dict(got[(label, case)]))
            elif label in ablations:
                continue
            else:
                why = (context.get("unavailable") or {}).get(label, NOT_AVAILABLE)
                rows.append(unavailable_row(label, case, "dlc-ca", v, why))
    return add_reductions(rows)


def _in_table_order(pairs: Any) -> list[tuple[str, float]]:
    """(controller, value) pairs in the order of the tables (:data:`lmpcc.study.settings.CONTROLLERS`)."""
    from lmpcc.study.settings import BOUND, CONTROLLERS

    order = list(CONTROLLERS) + [BOUND]
    return sorted(pairs, key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order))
