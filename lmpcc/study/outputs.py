"""A study's output files from its stage results: the figures, ``results.md``, ``results.csv`` and ``report.md``.

The tables and claims are :mod:`lmpcc.study.report`'s, the figures :mod:`lmpcc.study.figures`'; this module
writes them together and returns what ``summary.json`` of ``lmpcc reproduce`` holds of them.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lmpcc.study import ablation, figures, reference, scope
from lmpcc.study.report import (
    SETUP_DIFFERENCES,
    add_limits,
    assemble_rows,
    claims,
    format_report,
    format_results_md,
    limits_from_sweeps,
    results_csv,
)

__all__ = ["build_outputs"]


def build_outputs(context: Mapping[str, Any]) -> dict[str, Any]:
    """Write the figures, results.md/.csv and report.md into ``context['out']``; return the summary data."""
    from dataclasses import asdict

    from lmpcc.io import atomic_write_text

    out = Path(context["out"])
    settings = context["settings"]
    rows = assemble_rows(context)
    limits = limits_from_sweeps(context["sweeps"], list(context["controllers"]), top_kmh=settings.searched_kmh[1])
    add_limits(rows, limits)
    speeds = context["closed_loop"].get("speeds_kmh", {})
    case = "critical" if "critical" in speeds else "paper"
    critical = (context.get("critical_speed_kmh"), context.get("critical_status") or "found")
    claim_list = scope.censor_claims(claims(rows, limits, case=case, speed_kmh=speeds.get(case)), settings,
                                     critical, speeds.get(case))
    reach = {"left_out": scope.left_out(settings), "edge_notes": scope.edge_notes(settings, critical, limits)}
    readings = ablation.read_ablations(rows, case) if context.get("ablations") else []
    cmp = reference.compare(claim_list, context.get("reference"), plant=context["plant"],
                            vehicle=context.get("vehicle"), critical_kmh=context.get("critical_speed_kmh"))
    sections = [reference.format_comparison(cmp, claim_list)]
    if readings:
        sections.append(ablation.format_ablations(readings, speeds.get(case), settings.seeds[0], case))
    block = reference.verdict_block(claim_list, _block_attrs(context, reach))
    atomic_write_text(out / "results.md", format_results_md(rows, context["evaluated"], limits, context))
    atomic_write_text(out / "results.csv", results_csv(rows))
    atomic_write_text(out / "report.md", format_report(claim_list, context, speeds.get(case), scope=reach,
                                                       sections=sections, block=block))
    ablated = set(context.get("ablations") or ())
    figs = figures.study_figures(context, [r for r in rows if r["controller"] not in ablated], limits, case)
    evaluation = {k: (v.get("metrics") if not v.get("failed") else None) for k, v in context["evaluated"].items()}
    return {
        "quick": bool(context.get("quick")),
        "settings": asdict(settings),
        "plant": context["plant"],
        "vehicle": context.get("vehicle"),
        "models_from": context.get("models_from"),
        "lmpcc_available": bool(context.get("lmpcc_available")),
        "controllers": list(context["controllers"]),
        "bound": context["bound"],
        "models": {k: {"folder": context["model_folders"].get(k), "failed": bool(v.get("failed")),
                       "error": v.get("error")} for k, v in context["trained"].items()},
        "evaluation": evaluation,
        "critical_speed_kmh": context.get("critical_speed_kmh"),
        "critical_status": critical[1],
        "headline_speed_kmh": context.get("headline_speed_kmh"),
        "claims_case": case,
        "closed_loop": rows,
        "limits": limits,
        "claims": claim_list,
        "ablations": readings,
        "reference": cmp,
        "scope": reach,
        "setup_differences": list(SETUP_DIFFERENCES),
        "files": ["fig1.png", "mismatch.png", "limits.png", "results.md", "results.csv", "report.md",
                  "summary.json"] + [f for f in figs if f not in ("fig1.png", "mismatch.png", "limits.png")],
    }


def _block_attrs(context: Mapping[str, Any], reach: Mapping[str, Any]) -> dict[str, Any]:
    """The verdict block's words: ``study`` is ``full`` only for the full study's settings (``custom`` for
    other settings, ``quick`` for ``--quick``), so that only a full study's block is a reference."""
    s = context["settings"]
    kind = "quick" if context.get("quick") else ("full" if not reach["left_out"] else "custom")
    attrs: dict[str, Any] = {"study": kind, "plant": context["plant"]}
    if context.get("vehicle"):
        attrs["vehicle"] = context["vehicle"]
    attrs.update(solver=s.solver, seeds=",".join(map(str, s.seeds)), critical_kmh=context.get("critical_speed_kmh"))
    return attrs
