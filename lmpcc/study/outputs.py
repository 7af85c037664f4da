"""A study's output files from its stage results: the figures, ``results.md``, ``results.csv`` and ``report.md``.

The tables and claims are :mod:`lmpcc.study.report`'s, the figures :mod:`lmpcc.study.figures`'; this module
writes them together and returns what ``summary.json`` of ``lmpcc reproduce`` holds of them.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lmpcc.study import figures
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
    rows = assemble_rows(context)
    limits = limits_from_sweeps(context["sweeps"], list(context["controllers"]))
    add_limits(rows, limits)
    speeds = context["closed_loop"].get("speeds_kmh", {})
    case = "critical" if "critical" in speeds else "paper"
    claim_list = claims(rows, limits, case=case, speed_kmh=speeds.get(case))
    atomic_write_text(out / "results.md", format_results_md(rows, context["evaluated"], limits, context))
    atomic_write_text(out / "results.csv", results_csv(rows))
    atomic_write_text(out / "report.md", format_report(claim_list, context, speeds.get(case)))
    figs = figures.study_figures(context, rows, limits, case)
    evaluation = {k: (v.get("metrics") if not v.get("failed") else None) for k, v in context["evaluated"].items()}
    return {
        "quick": bool(context.get("quick")),
        "settings": asdict(context["settings"]),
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
        "headline_speed_kmh": context.get("headline_speed_kmh"),
        "claims_case": case,
        "closed_loop": rows,
        "limits": limits,
        "claims": claim_list,
        "setup_differences": list(SETUP_DIFFERENCES),
        "files": ["fig1.png", "mismatch.png", "limits.png", "results.md", "results.csv", "report.md",
                  "summary.json"] + [f for f in figs if f not in ("fig1.png", "mismatch.png", "limits.png")],
    }
