"""Which part of a learned model carries an L-MPCC's gain: the ablations at the critical speed.

Each L-MPCC runs three ways in the closed loop at the critical speed (:data:`lmpcc.study.settings.ABLATIONS`):
whole, with its learned mean only (no variance cost) and with its variance cost only (zero learned mean, the
model's variance kept). At the critical speed the baseline fails, so an L-MPCC's gain is that it passes. The
rule (:data:`RULE`) names the part the pass comes from; the peak sideslip then says how much of the whole
controller's improvement on the baseline each part keeps:

    share = (beta_MPCC - beta_part) / (beta_MPCC - beta_whole)     [%; 100: as much as the whole, 0: none]

with beta the peak |sideslip| of each closed loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["RULE", "format_ablations", "read_ablations"]

RULE = ("At the critical speed the baseline fails, so an L-MPCC's gain is its pass. It comes from the **learned "
        "mean** when the mean-only L-MPCC passes and the variance-only one fails, from the **variance cost** in "
        "the reverse case, from **both together** when neither passes alone, and from **either part** when each "
        "passes alone; then the part with the larger sideslip share carries more of it. When the whole L-MPCC "
        "fails there is **no gain** to attribute. Sideslip share = (β_MPCC − β_part) / (β_MPCC − β_whole), "
        "β the peak sideslip of the closed loop; shares that add up to less than 90 % say that the parts work "
        "together (the whole does more than the two alone).")
"""The rule of :func:`read_ablations`, as ``report.md`` states it."""

_PARTS = (("whole", ""), ("mean", "-mean"), ("var", "-var"))
NAMES = {"lmpcc-gp": "L-MPCC+GP", "lmpcc-stp": "L-MPCC+STP"}


def _row(rows: Sequence[Mapping[str, Any]], label: str, case: str) -> Mapping[str, Any] | None:
    r = next((r for r in rows if r.get("controller") == label and r.get("case") == case), None)
    return r if r is not None and r.get("available") and r.get("status") != "error" else None


def _share(base: float | None, part: float | None, whole: float | None) -> float | None:
    if None in (base, part, whole) or not math.isfinite(base - whole) or base - whole <= 0:
        return None
    return 100.0 * (base - part) / (base - whole)


def read_ablations(rows: Sequence[Mapping[str, Any]], case: str = "critical") -> list[dict[str, Any]]:
    """Per L-MPCC (``lmpcc-gp``, ``lmpcc-stp``) the ablation reading of the closed-loop rows of ``case``:
    ``controller``, ``passed`` (``whole`` / ``mean`` / ``var``: bool or None when not run),
    ``peak_sideslip_rad`` (same keys, and ``mpcc``), ``sideslip_share_pct`` (``mean`` / ``var``, module
    docstring), ``source`` (``learned mean`` / ``variance cost`` / ``both together`` / ``either part`` /
    ``no gain`` / ``not run``) and ``reading`` (one sentence)."""
    base = _row(rows, "mpcc", case)
    out = []
    for label, name in NAMES.items():
        got = {part: _row(rows, label + suffix, case) for part, suffix in _PARTS}
        passed = {p: (None if r is None else bool(r.get("passed"))) for p, r in got.items()}
        beta = {p: (None if r is None else r.get("peak_sideslip_rad")) for p, r in got.items()}
        beta["mpcc"] = None if base is None else base.get("peak_sideslip_rad")
        share = {p: _share(beta["mpcc"], beta[p], beta["whole"]) for p in ("mean", "var")}
        source, reading = _verdict(name, passed, share, base)
        out.append({"controller": label, "passed": passed, "peak_sideslip_rad": beta,
                    "sideslip_share_pct": share, "source": source, "reading": reading})
    return out


def _verdict(name: str, passed: Mapping[str, bool | None], share: Mapping[str, float | None],
             base: Mapping[str, Any] | None) -> tuple[str, str]:
    """(source, sentence) by :data:`RULE`."""
    if None in passed.values() or base is None:
        return "not run", f"{name}: an ablation or the baseline was not run"
    if base.get("passed"):
        return "no gain", f"{name}: the baseline passes here, so there is no gain to attribute"
    if not passed["whole"]:
        return "no gain", f"{name} fails at this speed: no gain to attribute"
    pct = {p: ("-" if v is None else f"{v:.0f} %") for p, v in share.items()}
    kept = f"sideslip share: mean only {pct['mean']}, variance only {pct['var']}{_sum_note(share)}"
    if passed["mean"] and not passed["var"]:
        return "learned mean", (f"{name}: the gain comes from the learned mean (mean only passes, variance only "
                                f"fails; {kept})")
    if passed["var"] and not passed["mean"]:
        return "variance cost", (f"{name}: the gain comes from the variance cost (variance only passes, mean only "
                                 f"fails; {kept})")
    if not passed["mean"] and not passed["var"]:
        return "both together", f"{name}: the gain needs both parts (neither passes alone; {kept})"
    m, v = share["mean"], share["var"]
    more = "" if m is None or v is None or m == v else ("; the mean carries more" if m > v else
                                                        "; the variance cost carries more")
    return "either part", f"{name}: either part alone passes ({kept}{more})"


def _sum_note(share: Mapping[str, float | None]) -> str:
    """What the two shares say together: below 100 % the whole does more than its parts."""
    m, v = share["mean"], share["var"]
    if m is None or v is None:
        return ""
    return f"; the shares add up to {m + v:.0f} %" + (" (the parts work together)" if m + v < 90 else "")


def format_ablations(reading: Sequence[Mapping[str, Any]], speed_kmh: float | None, seed: int,
                     case: str = "critical") -> list[str]:
    """``report.md``'s ablation section: a table and the reading of each L-MPCC."""
    at = "" if speed_kmh is None else f" at {speed_kmh:g} km/h"
    where = "the critical speed" if case == "critical" else "the paper's headline speed: no critical speed"
    lines = ["## Which part carries the gain (ablations)", "",
             f"DLC-CA{at} ({where}), seed {seed}: each L-MPCC whole, with its learned mean only (no "
             "variance cost) and with its variance cost only (zero learned mean).", "",
             "| controller | whole | mean only | variance only | peak β whole / mean / var / MPCC [°] | source |",
             "|---|---|---|---|---|---|"]

    def res(v: bool | None) -> str:
        return "not run" if v is None else ("passed" if v else "failed")

    def deg(v: float | None) -> str:
        return "-" if v is None else f"{math.degrees(v):.1f}"

    for r in reading:
        p, b = r["passed"], r["peak_sideslip_rad"]
        lines.append(f"| {NAMES[r['controller']]} | {res(p['whole'])} | {res(p['mean'])} | {res(p['var'])} "
                     f"| {deg(b['whole'])} / {deg(b['mean'])} / {deg(b['var'])} / {deg(b['mpcc'])} "
                     f"| **{r['source']}** |")
    lines += [""] + [f"- {r['reading']}." for r in reading] + ["", f"Rule: {RULE}"]
    return lines
