"""Figures in the style of the seed's Figs. 2.2 and 2.3, written as PNG.

:func:`save_figure` draws on a bare :class:`matplotlib.figure.Figure` (Agg canvas), so it works
headless and never changes the global pyplot backend (notebooks keep their inline plots).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

COLOURS = ("tab:green", "tab:red", "tab:blue", "tab:orange", "tab:purple", "tab:brown")


def plot_trajectories(ax, res, waypoint_every: float = 10.0, style="-", label_prefix="", lost=True):
    """Actual trajectories as lines, reference waypoints as '+' (Fig. 2.2); obstacles shaded;
    lost messages of each link marked 'o' at the receiver's position (Fig. 2.3 right)."""
    sc = res.scenario
    stride = max(1, int(round(waypoint_every / sc.dt)))
    for i in range(res.n):
        col = COLOURS[i % len(COLOURS)]
        # NED: x north (up on the page), y east (right): plot (y, x)
        ax.plot(res.x[:, i, 1], res.x[:, i, 0], style, color=col, lw=1.4, label=f"{label_prefix}AUV {i}")
        ax.plot(res.x_ref[::stride, i, 1], res.x_ref[::stride, i, 0], "+", color=col, ms=6)
    for ob in sc.obstacle_list:
        xs, ys = ob.polygon.exterior.xy
        ax.fill(ys, xs, color="0.4", alpha=0.6)
        gx, gy = ob.grown.exterior.xy
        ax.plot(gy, gx, ":", color="0.3", lw=0.8)
    if lost:
        for (s, r), times in res.lost_times.items():
            if len(times) == 0:
                continue
            k = np.clip(np.round(np.asarray(times) / sc.dt).astype(int), 0, len(res.t) - 1)
            col = COLOURS[r % len(COLOURS)]
            ax.plot(res.x[k, r, 1], res.x[k, r, 0], "o", mfc="none", color=col, ms=5)
    ax.set_xlabel("y east [m]")
    ax.set_ylabel("x north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)


def save_figure(results, path, titles=None, suptitle=None):
    """One panel per result, side by side; writes ``path`` (PNG) and returns it."""
    results = list(results)
    fig = Figure(figsize=(5.2 * len(results), 6.0))
    axes = fig.subplots(1, len(results), squeeze=False)
    for k, (ax, res) in enumerate(zip(axes[0], results)):
        plot_trajectories(ax, res)
        if titles:
            ax.set_title(titles[k], fontsize=10)
        ax.legend(fontsize=8, loc="best")
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    return path
