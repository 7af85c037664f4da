"""What a study decides and what it leaves out: against the full study, and at the edges of its window.

:func:`left_out` lists what a study (``--quick``, or one with other settings) does not do that the full
study (:data:`lmpcc.study.settings.FULL`) does; :func:`edge_notes` says where a window search
(:attr:`StudySettings.window_kmh`) could not place the critical speed or a limit; :func:`censor_claims` then
marks the claims that rest on it as not tested, so that a quick study never gives a verdict the window did
not let it measure.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from lmpcc.study.settings import FULL, HEADLINE_SCENARIO, StudySettings

__all__ = ["CLOSED_LOOP_CLAIMS", "censor_claims", "edge_notes", "left_out"]

CLOSED_LOOP_CLAIMS = (1, 2, 3, 4, 6)
"""The claims judged on the closed loops at the critical speed (claim 5: on the sweeps' limits)."""

LABEL = {"mpcc": "MPCC", "lmpcc-gp": "L-MPCC+GP", "lmpcc-stp": "L-MPCC+STP", "oracle": "oracle MPCC"}


def _grid(s: StudySettings) -> str:
    if s.window_kmh is not None:
        lo, hi = s.window_kmh
        starts = ", ".join(f"{LABEL.get(k, k)} {v:g}" for k, v in _in_table_order(s.start_kmh))
        return (f"the limits searched at {s.resolution_kmh:g} km/h inside {lo:g}-{hi:g} km/h"
                + (f" from each controller's start ({starts} km/h)" if starts else ""))
    return (f"the sweep grid {', '.join(f'{v:g}' for v in s.sweep_speeds_kmh)} km/h bisected to "
            f"{s.resolution_kmh:g} km/h")


def left_out(s: StudySettings, full: StudySettings = FULL) -> list[str]:
    """What ``s`` leaves out or does otherwise than ``full``, one sentence each (empty: nothing)."""
    out = []
    if s.seeds != full.seeds:
        out.append(f"seeds {', '.join(map(str, s.seeds))} instead of {', '.join(map(str, full.seeds))}")
    if s.solver != full.solver:
        out.append(f"the {s.solver} solver in the sweeps and closed loops instead of {full.solver}")
    dropped = [c for c in full.scenarios if c not in s.scenarios]
    if dropped:
        out.append(f"the {', '.join(c.upper() for c in dropped)} sweeps (no claim is decided on them)")
    if (s.window_kmh, s.sweep_speeds_kmh, s.resolution_kmh, s.start_kmh) != (
            full.window_kmh, full.sweep_speeds_kmh, full.resolution_kmh, full.start_kmh):
        edge = ("; a limit or critical speed at a window edge is reported as outside the window"
                if s.window_kmh is not None else "")
        out.append(f"{_grid(s)} instead of {_grid(full)}{edge}")
    if full.bound and not s.bound:
        out.append("the oracle MPCC (the bound of limits.png and of the gap-closed shares; no claim needs it)")
    if full.paper_case and not s.paper_case:
        out.append(f"the closed loops at the paper's {full.headline_kmh:g} km/h (the claims are judged at the "
                   "critical speed; they run only when there is none)")
    if full.ablations and not s.ablations:
        out.append("the ablations (which part of the learned model carries the gain)")
    for name, what in (("n_dict", "dictionary points"), ("max_iter", "optimiser iterations"),
                       ("collect_solver", "collecting solver")):
        if getattr(s, name) != getattr(full, name):
            out.append(f"{what}: {getattr(s, name)} instead of {getattr(full, name)}")
    if s.t_max is not None:
        out.append(f"every run cut at {s.t_max:g} s (a smoke test: the numbers mean nothing)")
    return out


def edge_notes(s: StudySettings, critical: tuple[float | None, str], limits: Mapping[str, Any]) -> list[str]:
    """Where the window search (``s.window_kmh``) could not place the critical speed (``critical``:
    :func:`lmpcc.study.settings.critical_speed_status`) or a DLC-CA median limit; empty without a window or
    when everything lies inside it."""
    if s.window_kmh is None:
        return []
    lo, hi = s.window_kmh
    notes = []
    value, status = critical
    if status == "above":
        notes.append(f"The baseline passed the window's top ({hi:g} km/h) at some seed: the critical speed lies "
                     f"above the window, so claims 1-4 and 6 are not tested here (the closed loops ran at the "
                     f"paper's {s.headline_kmh:g} km/h for the figures). Widen the window (--window) or run the "
                     "full study.")
    elif status == "at or below":
        notes.append(f"The baseline failed at the window's lowest speed ({lo:g} km/h) at the seed that sets the "
                     f"critical speed: it is {value:g} km/h or lower, outside the window, so claims 1-4 and 6 are "
                     "not tested here. Widen the window (--window) or run the full study.")
    elif status == "none":
        notes.append("The baseline's DLC-CA sweep has no result: no critical speed.")
    for label, by_course in limits.items():
        lim = (by_course or {}).get(HEADLINE_SCENARIO) or {}
        if not lim.get("available"):
            continue
        med = lim.get("limit_kmh_median")
        if med is None:
            notes.append(f"{LABEL.get(label, label)} failed at the lowest tested speed of its DLC-CA search: its "
                         f"limit lies below the window ({lo:g} km/h).")
        elif med >= hi - 1e-9:
            notes.append(f"{LABEL.get(label, label)}'s median DLC-CA limit is the window's top: at least {hi:g} "
                         "km/h (a lower bound).")
    return notes


def censor_claims(claim_list: Sequence[Mapping[str, Any]], s: StudySettings,
                  critical: tuple[float | None, str], case_speed: float | None = None) -> list[dict[str, Any]]:
    """The claims with those judged on the closed loops marked ``not tested`` when a window search did not
    find the critical speed inside its window (the others unchanged)."""
    out = [dict(c) for c in claim_list]
    if s.window_kmh is None or critical[1] == "found":
        return out
    lo, hi = s.window_kmh
    where = "above" if critical[1] == "above" else "at or below the bottom of"
    for c in out:
        if c["number"] in CLOSED_LOOP_CLAIMS:
            at = "" if case_speed is None else f" (the numbers shown are at {case_speed:g} km/h)"
            c["reason"] = f"the critical speed lies {where} the search window {lo:g}-{hi:g} km/h: not judged{at}"
            c["verdict"] = "not tested"
    return out


def _in_table_order(pairs: Any) -> list[tuple[str, float]]:
    """(controller, value) pairs in the order of the tables (:data:`lmpcc.study.settings.CONTROLLERS`)."""
    from lmpcc.study.settings import BOUND, CONTROLLERS

    order = list(CONTROLLERS) + [BOUND]
    return sorted(pairs, key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order))
