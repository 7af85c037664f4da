"""The figure of one run (``run.png`` of a run folder)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["plot_run"]


def plot_run(
    result: Any, scenario: Any, path: str | Path, *, title: str = "", length: float = 4.8, width: float = 1.85
) -> Path:
    """Figure of a run: course and trajectory (top, the footprint at the first violation in red),
    speeds, angles (steering command and actual, sideslip), forces; written atomically."""
    import numpy as np

    from lmpcc.plotting import draw_footprints, draw_scenario, new_figure, save_figure

    log, traj = result.log, result.trajectory
    fig, axes = new_figure(4, 1, width=10.0, height=2.6, gridspec_kw={"height_ratios": [2.0, 1, 1, 1]})
    ax = axes[0]
    lanes = tuple(getattr(scenario, "lanes", ()) or ())
    # The manoeuvre with some run-up and run-out: where the track can be left.
    x_lo = (min(g.x_start for g in lanes) - 30.0) if lanes else float(scenario.x_start)
    x_hi = (max(g.x_end for g in lanes) + 30.0) if lanes else float(scenario.x_end)
    draw_scenario(
        ax, scenario, x_range=(max(x_lo, float(scenario.x_start)), min(x_hi, float(scenario.x_end)))
    )
    ax.plot(traj["X"], traj["Y"], color="tab:blue", lw=1.5, label="CG (plant)")
    if len(traj):
        draw_footprints(ax, traj["X"], traj["Y"], traj["psi"], length, width, every=25)
    track = result.track
    if track is not None and not track.passed and 0 <= track.index < len(traj):
        row = traj.iloc[int(track.index)]
        draw_footprints(
            ax, [row["X"]], [row["Y"]], [row["psi"]], length, width, every=1, color="tab:red", alpha=1.0
        )
        ax.annotate(
            f"{track.kind}: {track.boundary} ({track.side})",
            (row["X"], row["Y"]),
            fontsize=8,
            xytext=(5, 12),
            textcoords="offset points",
            color="tab:red",
        )
    ax.legend(loc="upper left", fontsize=7, ncol=3)
    ax.set_title(title, fontsize=10)

    t = log["t"].to_numpy(float)
    axes[1].plot(t, log["true_vx"] * 3.6, label="v_x true")
    axes[1].plot(t, log["meas_vx"] * 3.6, lw=0.6, alpha=0.7, label="v_x measured")
    axes[1].plot(t, log["true_vy"] * 3.6, label="v_y true")
    axes[1].axhline(scenario.v_ref * 3.6, color="0.5", ls="--", lw=0.8, label="v_ref")
    axes[1].set_ylabel("speed [km/h]")
    axes[2].plot(t, np.degrees(log["cmd_delta"]), label="delta command")
    axes[2].plot(t, np.degrees(log["true_delta"]), label="delta actual")
    axes[2].plot(t, np.degrees(log["true_beta"]), label="sideslip beta")
    axes[2].set_ylabel("angle [deg]")
    axes[3].plot(t, log["cmd_fx_front"] / 1e3, label="F_x,F command")
    axes[3].plot(t, log["cmd_fx_rear"] / 1e3, label="F_x,R command")
    axes[3].plot(t, log["true_fy_front"] / 1e3, lw=0.8, label="F_y,F true")
    axes[3].plot(t, log["true_fy_rear"] / 1e3, lw=0.8, label="F_y,R true")
    axes[3].set_ylabel("force [kN]")
    axes[3].set_xlabel("t [s]")
    fb = log["fallback"].to_numpy(bool)
    for a in axes[1:]:
        for tf in t[fb]:
            a.axvline(tf, color="tab:red", alpha=0.2, lw=0.8)
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=4)
    return save_figure(fig, path, dpi=110)
