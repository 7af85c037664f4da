"""The study's verdicts as a machine-readable table, and a study's comparison with a reference one.

Every ``report.md`` ends with its verdicts in a *verdict block*, and ``docs/results.md`` holds the full
study's (the reference of the main job, ``reproduce --quick``). The block is a Markdown table between two
HTML comments, so it renders as a table and a program finds it::

    <!-- lmpcc:verdicts study=full plant=highfidelity solver=ipopt seeds=0,1,2 critical_kmh=69 -->
    | claim | verdict |
    |---|---|
    | 1 | partly holds |
    | 2 | holds |
    ...
    <!-- /lmpcc:verdicts -->

- the opening comment's ``key=value`` words (no spaces in a value) describe the study: ``study`` (``full`` or
  ``quick``), ``plant``, ``vehicle`` (omitted: the plant's own car), ``solver``, ``seeds``, ``critical_kmh``
  (``none`` without a critical speed); others are kept and ignored;
- one row per claim: its number (1-6) in the first column, its verdict (:data:`lmpcc.study.report.VERDICTS`,
  optionally in ``**bold**``) in the second; further columns are ignored;
- a file may hold several blocks (one per plant): :func:`reference_for` takes the full study's of the plant and
  car asked for.

:func:`compare` gives ``summary.json``'s ``reference`` (keys in :func:`compare`) and :func:`format_comparison`
the sentence of ``report.md``: "the same verdicts as docs/results.md", or each difference named.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_REFERENCE", "VerdictTable", "compare", "format_comparison", "read_verdict_tables",
           "reference_for", "verdict_block"]

DEFAULT_REFERENCE = Path(__file__).resolve().parents[2] / "docs" / "results.md"
"""``docs/results.md`` of the source tree this package runs from (a clone or an editable install)."""

_OPEN = re.compile(r"<!--\s*lmpcc:verdicts\b(?P<attrs>[^>]*?)-->")
_CLOSE = re.compile(r"<!--\s*/lmpcc:verdicts\s*-->")


@dataclass(frozen=True)
class VerdictTable:
    """One verdict block: the opening comment's ``attrs``, ``verdicts`` (claim number -> verdict) and the
    ``line`` (1-based) where it starts."""

    attrs: dict[str, str]
    verdicts: dict[int, str]
    line: int = 0
    source: str = ""

    @property
    def critical_kmh(self) -> float | None:
        value = self.attrs.get("critical_kmh")
        try:
            return None if value in (None, "none", "") else float(value)
        except ValueError:
            return None


def verdict_block(claim_list: Sequence[Mapping[str, Any]], attrs: Mapping[str, Any]) -> str:
    """The verdict block (module docstring) of ``claim_list`` with the opening comment's ``attrs``
    (a None value is written ``none``; spaces are not allowed in values)."""
    words = []
    for k, v in attrs.items():
        text = "none" if v is None else (f"{v:g}" if isinstance(v, float) else str(v))
        if not re.fullmatch(r"[A-Za-z0-9_.,:+/-]+", text):
            raise ValueError(f"verdict_block: attribute {k}={text!r} is invalid: a value is one word")
        words.append(f"{k}={text}")
    lines = [f"<!-- lmpcc:verdicts {' '.join(words)} -->", "| claim | verdict |", "|---|---|"]
    lines += [f"| {c['number']} | {c['verdict']} |" for c in claim_list]
    lines.append("<!-- /lmpcc:verdicts -->")
    return "\n".join(lines)


def read_verdict_tables(text: str, source: str = "") -> list[VerdictTable]:
    """Every verdict block of a Markdown text. A block without its closing comment, a row whose claim is not
    1-6, a verdict not in :data:`lmpcc.study.report.VERDICTS` or a claim listed twice is a ``ValueError``
    naming the line."""
    from lmpcc.study.report import VERDICTS

    where = source or "the text"
    lines = text.splitlines()
    tables: list[VerdictTable] = []
    i = 0
    while i < len(lines):
        m = _OPEN.search(lines[i])
        if not m:
            i += 1
            continue
        start = i + 1
        attrs = dict(w.split("=", 1) for w in m.group("attrs").split() if "=" in w)
        verdicts: dict[int, str] = {}
        i += 1
        while i < len(lines) and not _CLOSE.search(lines[i]):
            row = lines[i].strip()
            i += 1
            if not row.startswith("|"):
                continue
            cells = [c.strip() for c in row.strip("|").split("|")]
            if len(cells) < 2 or cells[0].lower() == "claim" or set(cells[0]) <= set("-: "):
                continue
            if not cells[0].isdigit() or not 1 <= int(cells[0]) <= 6:
                raise ValueError(f"{where}, line {i}: verdict row {row!r}: the claim is not a number 1-6")
            verdict = cells[1].strip("*").strip()
            if verdict not in VERDICTS:
                raise ValueError(f"{where}, line {i}: verdict {cells[1]!r} is invalid: allowed "
                                 f"{', '.join(map(repr, VERDICTS))}")
            if int(cells[0]) in verdicts:
                raise ValueError(f"{where}, line {i}: claim {cells[0]} is listed twice")
            verdicts[int(cells[0])] = verdict
        if i >= len(lines):
            raise ValueError(f"{where}, line {start}: the verdict block has no closing <!-- /lmpcc:verdicts -->")
        tables.append(VerdictTable(attrs, verdicts, start, source))
        i += 1
    return tables


def reference_for(path: str | Path, plant: str, vehicle: str | None = None) -> VerdictTable | None:
    """The full study's verdict block for ``plant`` and ``vehicle`` (None: the plant's own car) in the file
    ``path``; None when the file has none. A file that cannot be read or holds a broken block raises
    (``OSError`` / ``ValueError``)."""
    path = Path(path)
    tables = read_verdict_tables(path.read_text(encoding="utf-8"), str(path))
    for t in tables:
        if (t.attrs.get("study") == "full" and t.attrs.get("plant") == plant
                and t.attrs.get("vehicle", "none") == (vehicle or "none")):
            return t
    return None


def compare(claim_list: Sequence[Mapping[str, Any]], path: str | Path | None, *, plant: str,
            vehicle: str | None = None, critical_kmh: float | None = None) -> dict[str, Any]:
    """``summary.json``'s ``reference``: this study's verdicts against the full study's in ``path``.

    Keys: ``file`` (the path or null), ``found`` (a full-study block for this plant and car was read),
    ``error`` (why not, or null), ``attrs`` (the block's opening words), ``same`` (every claim has the same
    verdict; null when not found), ``differences`` (per differing claim ``claim``, ``ours``, ``reference``),
    ``critical_speed_kmh`` (ours) and ``reference_critical_speed_kmh`` (the block's ``critical_kmh``)."""
    out: dict[str, Any] = {"file": None if path is None else str(path), "found": False, "error": None,
                           "attrs": None, "same": None, "differences": [], "critical_speed_kmh": critical_kmh,
                           "reference_critical_speed_kmh": None}
    if path is None:
        out["error"] = "no reference file given"
        return out
    try:
        table = reference_for(path, plant, vehicle)
    except FileNotFoundError:
        out["error"] = f"{path} does not exist (the study runs outside the source tree)"
        return out
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"
        return out
    if table is None:
        car = f" with the {vehicle} car" if vehicle else ""
        out["error"] = f"{path} has no full-study verdict block for the {plant} plant{car}"
        return out
    ours = {int(c["number"]): c["verdict"] for c in claim_list}
    diffs = [{"claim": n, "ours": ours.get(n), "reference": table.verdicts.get(n)}
             for n in sorted(set(ours) | set(table.verdicts)) if ours.get(n) != table.verdicts.get(n)]
    out.update(found=True, attrs=dict(table.attrs), same=not diffs, differences=diffs,
               reference_critical_speed_kmh=table.critical_kmh)
    return out


def format_comparison(cmp: Mapping[str, Any], claim_list: Sequence[Mapping[str, Any]] = ()) -> list[str]:
    """``report.md``'s section on the reference: one sentence, and the differences with their reasons."""
    name = cmp.get("file") or "the reference"
    shown = _shown_name(name)
    lines = ["## Against the full study", ""]
    if not cmp.get("found"):
        return lines + [f"Not compared: {cmp.get('error')}."]
    ours_crit, ref_crit = cmp.get("critical_speed_kmh"), cmp.get("reference_critical_speed_kmh")
    crit = (f"the critical speed is {_kmh(ours_crit)} here, {_kmh(ref_crit)} there"
            if ours_crit != ref_crit else f"the same critical speed, {_kmh(ours_crit)}")
    if cmp.get("same"):
        return lines + [f"**The same verdicts as {shown}** (claims 1-6; {crit})."]
    reasons = {int(c["number"]): c.get("reason") for c in claim_list}
    lines.append(f"**{len(cmp['differences'])} verdict(s) differ from {shown}** ({crit}):")
    lines.append("")
    for d in cmp["differences"]:
        why = reasons.get(d["claim"])
        lines.append(f"- claim {d['claim']}: **{d['ours']}** here, **{d['reference']}** in {shown}"
                     + (f" (here: {why})" if why else ""))
    return lines


def _kmh(v: float | None) -> str:
    return "none" if v is None else f"{v:g} km/h"


def _shown_name(name: str) -> str:
    """``docs/results.md`` for the source tree's own file, else the path as given."""
    with contextlib.suppress(OSError):  # an unresolvable path is shown as given
        if Path(name).resolve() == DEFAULT_REFERENCE:
            return "docs/results.md"
    return name
