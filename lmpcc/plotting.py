"""Shared figure helpers: courses (lanes, cones, edges, obstacles), footprints, tyre curves, saving.

Figures are built on :class:`matplotlib.figure.Figure` directly (no pyplot state, no display needed)
and saved atomically with :func:`save_figure`. Units on the axes: metres, degrees for angles, kN for
forces (the package's numbers stay SI; only the axis scaling changes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Polygon, Rectangle

from lmpcc.io import atomic_path

__all__ = ["draw_footprints", "draw_scenario", "new_figure", "plot_force_vs_slip", "plot_xy", "save_figure"]


def new_figure(nrows: int = 1, ncols: int = 1, *, width: float = 6.4, height: float = 4.0,
               **kwargs: Any) -> tuple[Figure, Any]:
    """A figure of ``width x height`` inches per panel, with its axes (an array when more than one)."""
    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=True, **kwargs)
    return fig, axes


def save_figure(fig: Figure, path: str | Path, *, dpi: int = 130) -> Path:
    """Write ``fig`` to ``path`` atomically (format from the suffix, e.g. ``.png``, ``.pdf``)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    return path


def draw_scenario(ax: Axes, scenario: Any, *, reference: bool = True, lanes: bool = True,
                  x_range: tuple[float, float] | None = None) -> Axes:
    """Draw a :class:`lmpcc.scenarios.Scenario`: lane outlines, cones, edges, obstacles, reference.

    ``x_range`` clips infinite edges and sets the x limits (default: start to end of the course).
    """
    x0, x1 = x_range if x_range is not None else (scenario.x_start, scenario.x_end)
    if lanes:
        for lane in scenario.lanes:
            ax.add_patch(Rectangle((lane.x_start, lane.y_right), lane.length, lane.width, fill=False,
                                   ls="--", lw=0.8, ec="0.6"))
    cones = scenario.cone_array()
    if cones.size:
        ax.plot(cones[:, 0], cones[:, 1], ls="none", marker="^", ms=4, color="tab:orange", label="cones")
    for k, edge in enumerate(scenario.edges):
        xa, xb = max(edge.x_start, x0), min(edge.x_end, x1)
        if xb > xa:
            ax.plot([xa, xb], [edge.y, edge.y], color="k", lw=1.2, label="edges" if k == 0 else None)
    for k, ob in enumerate(scenario.obstacles):
        ax.add_patch(Polygon(ob.corners(), closed=True, fc="tab:red", ec="darkred", alpha=0.35,
                             label="obstacles" if k == 0 else None))
        ax.annotate(ob.name, (ob.x_centre, ob.y_centre), ha="center", va="center", fontsize=8)
    if reference:
        ax.plot(scenario.reference_x, scenario.reference_y, ls=":", color="tab:blue", lw=1, label="reference")
    ax.set_xlim(x0, x1)
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    return ax


def draw_footprints(ax: Axes, X: Sequence[float], Y: Sequence[float], psi: Sequence[float], length: float,
                    width: float, *, every: int = 10, color: str = "tab:green", alpha: float = 0.25) -> Axes:
    """Outline the body rectangle at every ``every``-th pose."""
    from lmpcc.scenarios.track_check import footprint_corners

    corners = footprint_corners(np.asarray(X)[::every], np.asarray(Y)[::every], np.asarray(psi)[::every],
                                length, width)
    for c in corners:
        ax.add_patch(Polygon(c, closed=True, fill=False, ec=color, alpha=alpha, lw=0.8))
    return ax


def plot_xy(ax: Axes, X: Sequence[float], Y: Sequence[float], *, label: str | None = None, **style: Any) -> Axes:
    """CG path in the road frame."""
    ax.plot(X, Y, label=label, **style)
    return ax


def plot_force_vs_slip(ax: Axes, alpha: Sequence[float], force: Sequence[float], *, label: str | None = None,
                       curve: bool = True, **style: Any) -> Axes:
    """Lateral force [kN] against slip angle [deg]; ``curve=False`` draws markers (measured points)."""
    a = np.degrees(np.asarray(alpha, dtype=float))
    f = np.asarray(force, dtype=float) / 1e3
    if curve:
        order = np.argsort(a)
        ax.plot(a[order], f[order], label=label, **style)
    else:
        style.setdefault("marker", "o")
        style.setdefault("ls", "none")
        ax.plot(a, f, label=label, **style)
    ax.set_xlabel("slip angle [deg]")
    ax.set_ylabel("lateral force [kN]")
    ax.grid(True, alpha=0.3)
    return ax


def degrees(x: float) -> float:
    """Radians to degrees (for labels)."""
    return x * 180.0 / math.pi
