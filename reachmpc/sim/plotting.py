"""Figures in the style of the seed's Figs. 2.2 and 2.3, written as PNG.

The seed's conventions (section 2.3, last paragraph): solid lines are actual trajectories, '+'
the reference trajectory waypoints (Fig. 2.2); in Fig. 2.3 (right) the dropouts of the red
vehicle's reception from the green one are marked 'o' and the trajectory with dropouts is
dash-dot. Vehicle ``i`` has colour ``COLOURS[i]`` (0 green, 1 red, as in the seed). Every marker
gets a legend entry (:func:`legend`).

:func:`save_figure` draws on a bare :class:`matplotlib.figure.Figure` (Agg canvas), so it works
headless and never changes the global pyplot backend (notebooks keep their inline plots).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely
import shapely.ops
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

COLOURS = ("tab:green", "tab:red", "tab:blue", "tab:orange", "tab:purple", "tab:brown")
NAMES = ("green", "red", "blue", "orange", "purple", "brown")


def vehicle_name(i: int) -> str:
    return f"AUV {i} ({NAMES[i % len(NAMES)]})"


def plot_trajectories(ax, res, waypoint_every: float = 10.0, style="-", label_prefix="", lost=True,
                      waypoints=True, lw=1.4):
    """Actual trajectories as lines (``style``), reference waypoints as '+' every
    ``waypoint_every`` s (Fig. 2.2); obstacles shaded with their safety radius dotted; lost
    messages marked 'o' at the receiver's position when they were sent (Fig. 2.3 right).

    ``lost``: True (every link), False, or a list of ``(sender, receiver)`` links to mark.
    Returns the legend handles of what was drawn (lines carry their own labels).
    """
    sc = res.scenario
    handles = []
    stride = max(1, int(round(waypoint_every / sc.dt)))
    for i in range(res.n):
        col = COLOURS[i % len(COLOURS)]
        # NED: x north (up on the page), y east (right): plot (y, x)
        (h,) = ax.plot(res.x[:, i, 1], res.x[:, i, 0], style, color=col, lw=lw,
                       label=f"{label_prefix}{vehicle_name(i)}")
        handles.append(h)
        if waypoints:
            ax.plot(res.x_ref[::stride, i, 1], res.x_ref[::stride, i, 0], "+", color=col, ms=7, mew=1.2)
    if waypoints:
        handles.append(Line2D([], [], ls="none", marker="+", color="k", ms=7, mew=1.2,
                              label=f"reference waypoints (every {waypoint_every:g} s)"))
    for ob in sc.obstacle_list:
        xs, ys = ob.polygon.exterior.xy
        ax.fill(ys, xs, color="0.4", alpha=0.6)
        gx, gy = ob.grown.exterior.xy
        ax.plot(gy, gx, ":", color="0.2", lw=1.0)
        handles.append(Patch(color="0.4", alpha=0.6, label=f"obstacle (appears at t = {ob.appear_time:g} s)"))
        handles.append(Line2D([], [], ls=":", color="0.2", label=f"safety radius {ob.safety_radius:g} m"))
    links = [] if lost is False else (list(res.lost_times) if lost is True else [tuple(k) for k in lost])
    for s, r in links:
        times = np.asarray(res.lost_times.get((s, r), []))
        if len(times) == 0:
            continue
        k = np.clip(np.round(times / sc.dt).astype(int), 0, len(res.t) - 1)
        col = COLOURS[r % len(COLOURS)]
        ax.plot(res.x[k, r, 1], res.x[k, r, 0], "o", mfc="none", color=col, ms=6, mew=1.0)
        handles.append(Line2D([], [], ls="none", marker="o", mfc="none", color=col, ms=6,
                              label=f"message {vehicle_name(s)} -> AUV {r} lost ({len(times)})"))
    ax.set_xlabel("y east [m]")
    ax.set_ylabel("x north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    return handles


def mark_obstacle_events(ax, res):
    """Mark where the vehicles were when each obstacle appeared ('x') and the closest approach
    of any vehicle to it (a segment to the nearest obstacle point, annotated with the distance
    and time). Returns the legend handles."""
    sc = res.scenario
    handles = []
    for ob in sc.obstacle_list:
        k0 = min(int(round(ob.appear_time / sc.dt)), len(res.t) - 1)
        for i in range(res.n):
            ax.plot(res.x[k0, i, 1], res.x[k0, i, 0], "x", color=COLOURS[i % len(COLOURS)], ms=8, mew=1.6)
        handles.append(Line2D([], [], ls="none", marker="x", color="k", ms=8, mew=1.6,
                              label=f"positions when the obstacle appears (t = {ob.appear_time:g} s)"))
        pts = shapely.points(res.x[k0:, :, 0], res.x[k0:, :, 1])
        d = shapely.distance(ob.polygon, pts)
        kk, i = np.unravel_index(int(np.argmin(d)), d.shape)
        p = res.x[k0 + kk, i, :2]
        q = shapely.ops.nearest_points(ob.polygon, shapely.Point(*p))[0]
        ax.plot([p[1], q.y], [p[0], q.x], "-", color="k", lw=1.2)
        ax.plot(p[1], p[0], "s", mfc="none", color="k", ms=6)
        handles.append(Line2D([], [], ls="-", marker="s", mfc="none", color="k", ms=6,
                              label=f"closest approach: {d[kk, i]:.2f} m ({vehicle_name(i)}, "
                                    f"t = {res.t[k0 + kk]:.1f} s)"))
    return handles


def legend(ax, handles, **kw):
    """A legend of exactly ``handles`` (every marker drawn explained once)."""
    kw.setdefault("fontsize", 8)
    return ax.legend(handles=handles, **kw)


def save_figure(results, path, titles=None, suptitle=None):
    """One panel per result, side by side; writes ``path`` (PNG) and returns it."""
    results = list(results)
    fig = Figure(figsize=(5.2 * len(results), 6.0))
    axes = fig.subplots(1, len(results), squeeze=False)
    for k, (ax, res) in enumerate(zip(axes[0], results)):
        legend(ax, plot_trajectories(ax, res), loc="best")
        if titles:
            ax.set_title(titles[k], fontsize=10)
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    return path
