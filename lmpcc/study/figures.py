"""The study's figures: ``fig1.png`` (the paper's Fig. 1), ``mismatch.png`` and ``limits.png``.

Each function takes plain data (run logs as DataFrames, prediction frames, the limits dict of
:func:`lmpcc.study.report.limits_from_sweeps`), so they are tested on small synthetic inputs.
Controllers have fixed colours (:data:`STYLE`) in every figure.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["STYLE", "plot_fig1", "plot_limits", "plot_mismatch", "study_figures"]

STYLE: dict[str, dict[str, Any]] = {
    "mpcc": {"color": "tab:purple", "ls": "-", "label": "MPCC"},
    "lmpcc-gp": {"color": "tab:blue", "ls": "-", "label": "L-MPCC+GP"},
    "lmpcc-stp": {"color": "tab:green", "ls": "-", "label": "L-MPCC+STP"},
    "oracle": {"color": "0.45", "ls": "--", "label": "oracle MPCC (bound)"},
}
G = 9.81


def _style(label: str) -> dict[str, Any]:
    return STYLE.get(label, {"color": "tab:brown", "ls": "-", "label": label})


def plot_fig1(runs: Mapping[str, Any], outcomes: Mapping[str, str], scenario: Any, path: str | Path, *,
              title: str = "", length: float = 4.8, width: float = 1.85) -> Path:
    """The paper's Fig. 1: the course (cones, obstacles, road edges) with every controller's path and its
    footprint where it left the track, then v_x, v_y, sideslip, the g-g diagram, F_x, yaw rate and
    steering over X, and a legend panel with each controller's outcome. ``runs``: label -> run log."""
    from lmpcc.control.metrics import dlc_span
    from lmpcc.plotting import draw_footprints, draw_scenario, save_figure
    from matplotlib.figure import Figure

    fig = Figure(figsize=(17, 10.5), layout="constrained")
    gs = fig.add_gridspec(3, 4, height_ratios=[1.25, 1, 1])
    ax_tr = fig.add_subplot(gs[0, :])
    span = dlc_span(scenario)
    x_lo = max(float(scenario.x_start), (span[0] - 25.0) if span else float(scenario.x_start))
    x_hi = min(float(scenario.x_end), (span[1] + 40.0) if span else float(scenario.x_end))
    draw_scenario(ax_tr, scenario, x_range=(x_lo, x_hi), reference=False)
    panels = [fig.add_subplot(gs[1 + i // 4, i % 4]) for i in range(8)]
    ax_vx, ax_vy, ax_beta, ax_gg, ax_fx, ax_r, ax_delta, ax_info = panels
    for label, log in runs.items():
        st = _style(label)
        kw = {"color": st["color"], "ls": st["ls"], "lw": 1.4}
        X = log["true_X"].to_numpy(float)
        ax_tr.plot(X, log["true_Y"].to_numpy(float), label=st["label"], **kw)
        fail_x = outcomes.get(f"{label}:x_first")
        if fail_x is not None and np.isfinite(fail_x) and X.size:
            k = int(min(np.searchsorted(X, float(fail_x)), X.size - 1))
            draw_footprints(ax_tr, [X[k]], [log["true_Y"].iloc[k]], [log["true_psi"].iloc[k]], length, width,
                            every=1, color=st["color"], alpha=1.0)
            ax_tr.plot([X[k]], [log["true_Y"].iloc[k]], marker="x", color="tab:red", ms=9, mew=2)
        ax_vx.plot(X, log["true_vx"] * 3.6, **kw)
        ax_vy.plot(X, log["true_vy"], **kw)
        ax_beta.plot(X, np.degrees(log["true_beta"]), **kw)
        ax_gg.plot(log["true_ay"] / G, log["true_ax"] / G, **{**kw, "lw": 1.0})
        ax_fx.plot(X, (log["true_fx_front"] + log["true_fx_rear"]) / 1e3, **kw)
        ax_r.plot(X, np.degrees(log["true_r"]), **kw)
        ax_delta.plot(X, np.degrees(log["true_delta"]), **kw)
    ax_tr.legend(loc="upper left", fontsize=9, ncol=4)
    ax_tr.set_title(title, fontsize=12)
    ys = [e.y for e in scenario.edges] or [-2.0, 6.0]
    ax_tr.set_ylim(min(ys) - 1.5, max(ys) + 2.5)  # the road and room for the legend
    mu = 1.0
    th = np.linspace(0, 2 * math.pi, 200)
    ax_gg.plot(mu * np.cos(th), mu * np.sin(th), color="0.7", lw=0.8, ls=":")
    ax_gg.set_aspect("equal", adjustable="datalim")
    for ax, ylabel in ((ax_vx, "v_x [km/h]"), (ax_vy, "v_y [m/s]"), (ax_beta, "sideslip β [deg]"),
                       (ax_fx, "F_x total [kN]"), (ax_r, "yaw rate r [deg/s]"), (ax_delta, "steering δ [deg]")):
        ax.set_ylabel(ylabel)
        ax.set_xlabel("X [m]")
        ax.set_xlim(x_lo, x_hi)
        ax.grid(alpha=0.3)
    ax_gg.set_xlabel("a_y [g]")
    ax_gg.set_ylabel("a_x [g]")
    ax_gg.set_title("g-g diagram (circle: 1 g)", fontsize=9)
    ax_gg.grid(alpha=0.3)
    ax_info.axis("off")
    y = 0.95
    ax_info.text(0.0, y, "outcome", fontsize=11, weight="bold", transform=ax_info.transAxes, va="top")
    import textwrap

    y -= 0.12
    for label in list(runs) + [k for k in outcomes if ":" not in k and k not in runs]:
        st = _style(label)
        # a long reason (e.g. why a controller was not run) is cut to three lines: results.md has it whole
        lines = textwrap.wrap(f"{st['label']}: {outcomes.get(label, '')}", width=52)
        if len(lines) > 3:
            lines = lines[:3]
            lines[-1] = lines[-1][:49] + "..."
        ax_info.text(0.0, y, "\n".join(lines), color=st["color"], fontsize=9, transform=ax_info.transAxes,
                     va="top")
        y -= 0.07 * len(lines) + 0.05
    return save_figure(fig, path, dpi=100)


def plot_mismatch(frames: Mapping[str, Any], path: str | Path) -> Path:
    """Per channel (rows) and test run (columns): true mismatch, measured target and each model's mean with
    its 2σ (latent) band. ``frames``: model kind -> the evaluate stage's prediction frame."""
    from lmpcc.plotting import new_figure, save_figure

    channels = (("dfy_front", "ΔF_y,F [kN]", 1e-3), ("dfy_rear", "ΔF_y,R [kN]", 1e-3), ("dr", "Δr [rad/s]", 1.0))
    first = next(iter(frames.values()), None)
    runs = [] if first is None else sorted({(int(r), s, float(v)) for r, s, v in
                                             zip(first["run"], first["scenario"], first["speed_kmh"])})
    ncol = max(len(runs), 1)
    fig, axes = new_figure(3, ncol, width=7.5, height=2.6)
    axes = np.asarray(axes).reshape(3, ncol)
    colours = {"gp": STYLE["lmpcc-gp"]["color"], "stp": STYLE["lmpcc-stp"]["color"]}
    for j, (run, scen, speed) in enumerate(runs):
        for i, (ch, ylabel, scale) in enumerate(channels):
            ax = axes[i, j]
            vals = []
            for n, (kind, fr) in enumerate(frames.items()):
                sub = fr[fr["run"] == run]
                if f"{ch}_mean" not in sub:
                    continue
                t = sub["t"].to_numpy(float)
                if n == 0:
                    y = sub[f"{ch}_target"].to_numpy(float) * scale
                    truth = sub[f"{ch}_true"].to_numpy(float) * scale
                    ax.plot(t, y, ".", color="0.6", ms=2.5, label="measured target")
                    ax.plot(t, truth, "-", color="k", lw=1.3, label="true mismatch")
                    vals += [y, truth]
                mu = sub[f"{ch}_mean"].to_numpy(float) * scale
                sd = np.sqrt(np.maximum(sub[f"{ch}_var"].to_numpy(float), 0.0)) * scale
                c = colours.get(kind, "tab:brown")
                ax.fill_between(t, mu - 2 * sd, mu + 2 * sd, color=c, alpha=0.18, label=f"{kind.upper()} ± 2σ")
                ax.plot(t, mu, "-", color=c, lw=1.3, label=f"{kind.upper()} mean")
                vals.append(mu)
            v = np.concatenate([a[np.isfinite(a)] for a in vals]) if vals else np.array([])
            if v.size:
                lo, hi = np.percentile(v, [0.5, 99.5])
                pad = 0.15 * max(hi - lo, 1e-9)
                ax.set_ylim(lo - pad, hi + pad)
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(f"test run: {scen} {speed:g} km/h")
            if i == 2:
                ax.set_xlabel("t [s]")
    fig.suptitle("Mismatch on the test runs: true (plant) and measured target vs each model's mean ± 2σ (latent)",
                 fontsize=11)
    if runs:
        axes[0, 0].legend(loc="upper left", fontsize=8, ncol=3)
    else:
        axes[0, 0].text(0.5, 0.5, "no model evaluated", ha="center", transform=axes[0, 0].transAxes)
    return save_figure(fig, path, dpi=100)


def plot_limits(limits: Mapping[str, Mapping[str, Any]], path: str | Path, *, grid_kmh: Sequence[float] = (),
                headline_kmh: float | None = 65.0) -> Path:
    """Highest passing speed per controller (x) and course (panel): one dot per seed, a bar at the median;
    controllers not run say "n/a". ``limits``: :func:`lmpcc.study.report.limits_from_sweeps`."""
    from lmpcc.plotting import new_figure, save_figure

    courses = (("dlc", "DLC (ISO 3888-2)"), ("dlc-ca", "DLC-CA (obstacles)"))
    fig, axes = new_figure(1, 2, width=6.0, height=4.2, sharey=True)
    labels = list(limits)
    for ax, (course, name) in zip(axes, courses):
        for i, label in enumerate(labels):
            st = _style(label)
            lim = (limits[label] or {}).get(course) or {}
            by_seed = {int(k): v for k, v in (lim.get("limit_kmh_by_seed") or {}).items()}
            if not lim.get("available"):
                ax.text(i, 0.22, "n/a\n(not run)", ha="center", va="center", fontsize=8, color="0.4",
                        transform=ax.get_xaxis_transform())
                continue
            vals = [v for v in by_seed.values() if v is not None]
            if not vals:
                low = lim.get("lowest_tested_kmh")
                ax.text(i, 0.22, "failed at the\nlowest tested\nspeed" + (f" ({low:g})" if low is not None else ""),
                        ha="center", va="center", fontsize=8,
                        color=st["color"], transform=ax.get_xaxis_transform())
                continue
            jitter = np.linspace(-0.12, 0.12, len(vals)) if len(vals) > 1 else np.zeros(1)
            ax.plot(i + jitter, vals, "o", color=st["color"], ms=7, alpha=0.85,
                    label="limit at one seed" if i == 0 else None)
            med = lim.get("limit_kmh_median")
            if med is not None:
                ax.plot([i - 0.25, i + 0.25], [med, med], color=st["color"], lw=2.5,
                        label="median over seeds" if i == 0 else None)
                ax.annotate(f"{med:g}", (i + 0.27, med), va="center", fontsize=9, color=st["color"])
        if grid_kmh:
            top = "top of the searched speeds (every tested speed passed)"
            ax.axhline(max(grid_kmh), color="0.6", ls=":", lw=1.2, label=top if course == "dlc" else None)
        if headline_kmh is not None and course == "dlc-ca":
            ax.axhline(headline_kmh, color="tab:red", ls="--", lw=0.8, label=f"paper's headline {headline_kmh:g} km/h")
        ax.set_xticks(range(len(labels)), [_style(lb)["label"].replace(" (bound)", "\n(bound)") for lb in labels],
                      fontsize=9)
        ax.set_xlim(-0.5, len(labels) - 0.5)
        if grid_kmh:
            ax.set_ylim(min(grid_kmh) - 6.0, max(grid_kmh) + 3.0)
        ax.set_title(name)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("highest passing entry speed [km/h]")
    handles, names = [], []
    for ax in axes:
        for h, n in zip(*ax.get_legend_handles_labels()):
            if n not in names:
                handles.append(h)
                names.append(n)
    fig.legend(handles, names, loc="outside lower center", ncol=4, fontsize=9)
    return save_figure(fig, path, dpi=110)


def study_figures(context: Mapping[str, Any], rows: Sequence[Mapping[str, Any]], limits: Mapping[str, Any],
                  case: str) -> list[str]:
    """Write the three figures of a study into ``context['out']``; returns their names."""
    import pandas as pd

    from lmpcc.scenarios import get_scenario

    out = Path(context["out"])
    runs, outcomes = {}, {}
    speed = context["closed_loop"].get("speeds_kmh", {}).get(case)
    for r in rows:
        if r["case"] != case:
            continue
        label = r["controller"]
        if not r.get("available"):
            outcomes[label] = str(r.get("status"))
            continue
        log_file = out / r["folder"] / "log.parquet" if r.get("folder") else None
        if log_file is not None and log_file.is_file():
            runs[label] = pd.read_parquet(log_file)
        if r.get("passed"):
            outcomes[label] = "passed"
        elif r.get("x_first_m") is not None:
            outcomes[label] = f"left at x = {r['x_first_m']:.0f} m\n({r.get('boundary')}, {r.get('side')})"
            outcomes[f"{label}:x_first"] = r["x_first_m"]
        else:
            reason = str(r.get("reason") or "").replace("controller raised ", "")
            outcomes[label] = f"{r.get('status')}: {reason}" if reason else str(r.get("status"))
    # the course and the footprints of the study's car (ISO 3888-2 lane widths follow the car's width)
    from lmpcc.study.report import plant_title
    from lmpcc.simulation.plants import make_plant

    settings = context["settings"]
    params = make_plant(context["plant"], vehicle=getattr(settings, "vehicle", None)).params
    scenario = get_scenario("dlc-ca", (speed or 65.0) / 3.6, params)
    plot_fig1(runs, outcomes, scenario, out / "fig1.png",
              title=f"DLC-CA at {speed:g} km/h ({'critical speed' if case == 'critical' else 'paper headline'}), "
                    f"{plant_title(context)}, seed {settings.seeds[0]}" if speed else "",
              length=params.length, width=params.width)
    frames = {}
    for kind, folder in (context.get("evaluated_folders") or {}).items():
        ev = context["evaluated"].get(kind) or {}
        if not ev.get("failed") and ev.get("predictions"):
            frames[kind] = pd.read_parquet(Path(folder) / ev["predictions"])
    plot_mismatch(frames, out / "mismatch.png")
    plot_limits(limits, out / "limits.png", grid_kmh=context["settings"].searched_kmh,
                headline_kmh=context.get("headline_speed_kmh"))
    return ["fig1.png", "mismatch.png", "limits.png"]
