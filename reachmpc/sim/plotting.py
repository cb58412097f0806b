"""Figures of a mission (a :class:`~reachmpc.sim.simulate.SimResult`) in the style of the seed's
Figs. 2.2 and 2.3, a time series, and an animation; written as PNG, PDF or SVG (issue 14 item 5).

The seed's conventions (section 2.3, last paragraph): solid lines are actual trajectories, '+'
the reference trajectory waypoints (Fig. 2.2); in Fig. 2.3 (right) the dropouts of the red
vehicle's reception from the green one are marked 'o' and the trajectory with dropouts is
dash-dot. Vehicle ``i`` has colour ``COLOURS[i]`` (0 green, 1 red, as in the seed). Every marker
gets a legend entry (:func:`legend`): '+' waypoints, 'o' lost messages, the obstacle with its
appearance time, the scheduled outages (shaded), the closest approach with its distance.

* :func:`plot_trajectories`, :func:`mark_obstacle_events`, :func:`shade_outages` draw on one
  Axes (also used by ``benchmarks/figures.py`` for Figs. 2.2 and 2.3);
* :func:`save_figure`: one trajectory panel per run;
* :func:`plot_time_series` / :func:`save_time_series`: tracking and formation error, both inputs
  against their limits ``tau_lb`` / ``tau_ub``, messages sent and lost on a timeline;
* :func:`animate`: the mission as a GIF (Pillow's writer, which ships with matplotlib's Pillow
  dependency) or an MP4 (needs ``ffmpeg`` on the PATH).

Everything draws on bare :class:`matplotlib.figure.Figure` objects (Agg canvas), so it works
headless and never changes the global pyplot backend (notebooks keep their inline plots). Files
are written through a temporary name and renamed (a reader never sees half a figure).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import shapely
import shapely.ops
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

COLOURS = ("tab:green", "tab:red", "tab:blue", "tab:orange", "tab:purple", "tab:brown")
NAMES = ("green", "red", "blue", "orange", "purple", "brown")
#: Figure file formats (``--format``).
FORMATS = ("png", "pdf", "svg")
#: Animation file formats (``--animate``): gif always, mp4 with ffmpeg.
ANIMATION_FORMATS = ("gif", "mp4")
OUTAGE_COLOUR = "tab:red"


def vehicle_name(i: int) -> str:
    return f"AUV {i} ({NAMES[i % len(NAMES)]})"


def outages(sc) -> list:
    """The scenario's scheduled outages ``[(t_start, t_end, sender, receiver), ...]``
    (``channel.dropouts``), clipped to the mission."""
    return [(float(a), float(min(b, sc.duration)), int(s), int(r)) for a, b, s, r in sc.channel.dropouts
            if a < sc.duration]


def plot_trajectories(ax, res, waypoint_every: float = 10.0, style="-", label_prefix="", lost=True,
                      waypoints=True, lw=1.4, outage=True):
    """Actual trajectories as lines (``style``), reference waypoints as '+' every
    ``waypoint_every`` s (Fig. 2.2); obstacles shaded with their safety radius dotted; lost
    messages marked 'o' at the receiver's position when they were sent (Fig. 2.3 right); with
    ``outage``, the receiver's path during each scheduled outage under a wide pale band.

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
    if outage:
        handles += shade_outages(ax, res)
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


def shade_outages(ax, res):
    """On a trajectory plot: the receiver's path during each scheduled outage under a wide pale
    band. Returns the legend handles (one per outage)."""
    sc = res.scenario
    handles = []
    for t0, t1, s, r in outages(sc):
        k0, k1 = (int(np.clip(round(v / sc.dt), 0, len(res.t) - 1)) for v in (t0, t1))
        ax.plot(res.x[k0:k1 + 1, r, 1], res.x[k0:k1 + 1, r, 0], "-", color=OUTAGE_COLOUR, lw=9, alpha=0.15,
                solid_capstyle="butt")
        handles.append(Line2D([], [], color=OUTAGE_COLOUR, lw=9, alpha=0.15,
                              label=f"outage of link {s} -> {r}, t = {t0:g}-{t1:g} s"))
    return handles


def shade_outages_t(ax, sc, label=True):
    """On a time axis: each scheduled outage as a shaded span. Returns the legend handles."""
    handles = []
    for t0, t1, s, r in outages(sc):
        ax.axvspan(t0, t1, color=OUTAGE_COLOUR, alpha=0.12, lw=0)
        if label:
            handles.append(Patch(color=OUTAGE_COLOUR, alpha=0.12, label=f"outage of link {s} -> {r}"))
    return handles


def mark_obstacle_times(ax, sc):
    """On a time axis: a vertical line when each obstacle appears. Returns the legend handles."""
    handles = []
    for ob in sc.obstacle_list:
        if ob.appear_time <= sc.duration:
            ax.axvline(ob.appear_time, color="0.3", ls="--", lw=1.0)
            handles.append(Line2D([], [], color="0.3", ls="--", lw=1.0,
                                  label=f"obstacle appears (t = {ob.appear_time:g} s)"))
    return handles


def closest_approach(res, ob):
    """``(distance m, vehicle, step index, vehicle point, nearest obstacle point)`` of the closest
    approach of any vehicle to obstacle ``ob`` once it has appeared."""
    sc = res.scenario
    k0 = min(int(round(ob.appear_time / sc.dt)), len(res.t) - 1)
    pts = shapely.points(res.x[k0:, :, 0], res.x[k0:, :, 1])
    d = shapely.distance(ob.polygon, pts)
    kk, i = np.unravel_index(int(np.argmin(d)), d.shape)
    p = res.x[k0 + kk, i, :2]
    q = shapely.ops.nearest_points(ob.polygon, shapely.Point(*p))[0]
    return float(d[kk, i]), int(i), int(k0 + kk), p, (q.x, q.y)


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
        d, i, k, p, q = closest_approach(res, ob)
        ax.plot([p[1], q[1]], [p[0], q[0]], "-", color="k", lw=1.2)
        ax.plot(p[1], p[0], "s", mfc="none", color="k", ms=6)
        ax.annotate(f"min {d:.2f} m", (p[1], p[0]), xytext=(8, -12), textcoords="offset points", fontsize=8)
        handles.append(Line2D([], [], ls="-", marker="s", mfc="none", color="k", ms=6,
                              label=f"closest approach: {d:.2f} m ({vehicle_name(i)}, t = {res.t[k]:.1f} s)"))
    return handles


def legend(ax, handles, **kw):
    """A legend of exactly ``handles`` (every marker drawn explained once)."""
    kw.setdefault("fontsize", 8)
    return ax.legend(handles=handles, **kw)


def legend_labels(ax) -> list[str]:
    """The texts of ``ax``'s legend (empty without one), e.g. to check every marker is explained."""
    leg = ax.get_legend()
    return [] if leg is None else [t.get_text() for t in leg.get_texts()]


def figure_path(path, fmt: str | None = None) -> Path:
    """``path`` with the suffix of ``fmt`` (png | pdf | svg); without ``fmt``, ``path``'s own
    suffix, which must be one of those."""
    path = Path(path)
    fmt = (fmt or path.suffix.lstrip(".") or "png").lower()
    if fmt not in FORMATS:
        raise ValueError(f"figure format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    return path.with_suffix("." + fmt)


def save(fig, path, fmt: str | None = None, dpi: int = 110) -> Path:
    """Write ``fig`` to ``path`` as ``fmt`` (:func:`figure_path`), atomically. Returns the path."""
    out = figure_path(path, fmt)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
    fig.savefig(tmp, dpi=dpi, format=out.suffix[1:])
    os.replace(tmp, out)
    return out


def draw_trajectory_panel(ax, res, title=None):
    """One complete trajectory panel of a run: trajectories, waypoints, obstacles, outages, lost
    messages, obstacle events and the closest approach, and the legend of all of them."""
    handles = plot_trajectories(ax, res)
    handles += mark_obstacle_events(ax, res)
    legend(ax, handles, loc="best", fontsize=7)
    if title:
        ax.set_title(title, fontsize=10)


def save_figure(results, path, titles=None, suptitle=None, fmt: str | None = None):
    """One trajectory panel per result (:func:`draw_trajectory_panel`), side by side; writes
    ``path`` (format from ``fmt`` or its suffix, :data:`FORMATS`) and returns it."""
    results = list(results)
    fig = Figure(figsize=(5.2 * len(results), 6.0))
    axes = fig.subplots(1, len(results), squeeze=False)
    for k, (ax, res) in enumerate(zip(axes[0], results)):
        draw_trajectory_panel(ax, res, titles[k] if titles else None)
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    return save(fig, path, fmt)


# ---------------------------------------------------------------------------- time series


def tracking_error(res) -> np.ndarray:
    """``||p_i - p_ref,i||`` (K+1, n), m: the integrand of TM (:mod:`reachmpc.sim.metrics`)."""
    return np.hypot(*np.moveaxis(res.x[:, :, :2] - res.x_ref[:, :, :2], -1, 0))


def formation_error(res) -> dict:
    """``{(i, j): ||(p_i - p_j) - d^ij||}`` (K+1,) per formation edge, m: the integrand of FM."""
    sc = res.scenario
    out = {}
    for i, j in sc.form.edges:
        d = sc.form.desired_offset(sc.ref, i, j, res.t)
        out[(i, j)] = np.hypot(*((res.x[:, i, :2] - res.x[:, j, :2]) - d).T)
    return out


def plot_formation_error(ax, res, style="-", label_prefix="", colour=None, lw=1.2, edges=None):
    """Formation error of each edge (or of ``edges``) over time. Returns the line handles."""
    handles = []
    for k, ((i, j), e) in enumerate(formation_error(res).items()):
        if edges is not None and (i, j) not in edges:
            continue
        col = colour or COLOURS[(k + res.n) % len(COLOURS)]
        (h,) = ax.plot(res.t, e, style, color=col, lw=lw, label=f"{label_prefix}edge {i}-{j}")
        handles.append(h)
    ax.set_ylabel("formation error [m]")
    return handles


def plot_messages(ax, res):
    """Messages on a timeline, one row per vehicle: each message sent a '|' tick, each lost one
    an 'o' on the receiver's row at its send time, each frame a full modem queue dropped an 'x'
    on the sender's row (:attr:`ChannelConfig.queue_limit`). Returns the legend handles."""
    handles = []
    times = np.asarray(res.message_times, dtype=float).reshape(-1, 2) if getattr(res, "message_times", None) \
        else np.empty((0, 2))
    for i in range(res.n):
        ts = times[times[:, 1] == i, 0]
        ax.plot(ts, np.full(len(ts), i), "|", color=COLOURS[i % len(COLOURS)], ms=7)
    handles.append(Line2D([], [], ls="none", marker="|", color="k", ms=7,
                          label=f"message sent ({len(times)}; row: sender)"))
    n_lost = 0
    for (s, r), ts in sorted(res.lost_times.items()):
        ts = np.asarray(ts, dtype=float)
        if s < 0 or len(ts) == 0:  # the navigation station's fixes are not vehicle messages
            continue
        n_lost += len(ts)
        ax.plot(ts, np.full(len(ts), r) + 0.25, "o", mfc="none", color=COLOURS[r % len(COLOURS)], ms=5)
    handles.append(Line2D([], [], ls="none", marker="o", mfc="none", color="k", ms=5,
                          label=f"message lost ({n_lost}; row: receiver)"))
    n_drop = 0
    for (s, r), ts in sorted(getattr(res, "queue_dropped_times", {}).items()):
        ts = np.asarray(ts, dtype=float)
        if s < 0 or len(ts) == 0:
            continue
        n_drop += len(ts)
        ax.plot(ts, np.full(len(ts), s) - 0.25, "x", color=COLOURS[s % len(COLOURS)], ms=5)
    if n_drop:
        handles.append(Line2D([], [], ls="none", marker="x", color="k", ms=5,
                              label=f"dropped by a full modem queue ({n_drop}; row: sender)"))
    ax.set_yticks(range(res.n))
    ax.set_yticklabels([f"AUV {i}" for i in range(res.n)])
    ax.set_ylim(-0.6, res.n - 0.4)
    return handles


def plot_time_series(res, title=None) -> Figure:
    """Five panels over time: tracking error per vehicle, formation error per edge, surge thrust
    ``tau_u`` and yaw moment ``tau_r`` against their limits ``tau_lb`` / ``tau_ub`` (dashed), and
    the messages sent and lost. Scheduled outages are shaded and obstacle appearances marked in
    every panel; every panel has a legend of what it shows."""
    sc = res.scenario
    p = sc.params
    fig = Figure(figsize=(10, 11))
    FigureCanvasAgg(fig)
    axes = fig.subplots(5, 1, sharex=True)
    te = tracking_error(res)
    hs = [axes[0].plot(res.t, te[:, i], color=COLOURS[i % len(COLOURS)], lw=1.1, label=vehicle_name(i))[0]
          for i in range(res.n)]
    axes[0].set_ylabel("tracking error [m]")
    panels = [hs, plot_formation_error(axes[1], res)]
    tk = res.t[:res.tau.shape[0]]
    for ax, k, name, unit in ((axes[2], 0, "tau_u", "N"), (axes[3], 1, "tau_r", "N m")):
        hs = [ax.step(tk, res.tau[:, i, k], where="post", color=COLOURS[i % len(COLOURS)], lw=1.0,
                      label=vehicle_name(i))[0] for i in range(res.n)]
        lo, hi = float(p.tau_lb[k]), float(p.tau_ub[k])
        ax.axhline(lo, color="k", ls="--", lw=0.9)
        ax.axhline(hi, color="k", ls="--", lw=0.9)
        hs.append(Line2D([], [], color="k", ls="--", lw=0.9, label=f"limits [{lo:g}, {hi:g}] {unit}"))
        ax.set_ylabel(f"{name} [{unit}]")
        panels.append(hs)
    panels.append(plot_messages(axes[4], res))
    for ax, hs in zip(axes, panels):
        hs = hs + shade_outages_t(ax, sc) + mark_obstacle_times(ax, sc)
        ax.grid(True, lw=0.3)
        legend(ax, hs, loc="upper right", fontsize=7, ncol=min(3, len(hs)))
    axes[-1].set_xlabel("t [s]")
    axes[-1].set_xlim(res.t[0], res.t[-1])
    fig.suptitle(title or f"{sc.name}: {res.controller}", fontsize=11)
    fig.tight_layout()
    return fig


def save_time_series(res, path, fmt: str | None = None, title=None) -> Path:
    """:func:`plot_time_series` written to ``path`` (:func:`save`)."""
    return save(plot_time_series(res, title), path, fmt)


# ---------------------------------------------------------------------------- animation


def animation_path(path, fmt: str | None = None) -> Path:
    """``path`` with the suffix of ``fmt`` (gif | mp4), else its own suffix (gif if none)."""
    path = Path(path)
    fmt = (fmt or path.suffix.lstrip(".") or "gif").lower()
    if fmt not in ANIMATION_FORMATS:
        raise ValueError(f"animation format must be one of {', '.join(ANIMATION_FORMATS)}, got {fmt!r}")
    return path.with_suffix("." + fmt)


def check_animation_path(path, fmt: str | None = None) -> Path:
    """:func:`animation_path`, refusing mp4 when ffmpeg is not installed (before any work)."""
    from matplotlib import animation

    out = animation_path(path, fmt)
    if out.suffix == ".mp4" and not animation.writers.is_available("ffmpeg"):
        raise ValueError("mp4 animation needs ffmpeg on the PATH; install it or write a gif")
    return out


def frame_indices(res, frames: int) -> np.ndarray:
    """``frames`` simulation steps, evenly spaced from the first to the last (at most all)."""
    K = len(res.t)
    if int(frames) != frames or frames < 1:
        raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
    return np.unique(np.round(np.linspace(0, K - 1, min(int(frames), K))).astype(int))


def animate(res, path, frames: int = 120, fps: int = 12, fmt: str | None = None, trail: float = 30.0) -> Path:
    """Animate a mission: each vehicle's last ``trail`` s of path and its position (a triangle
    pointing along its heading), the reference slots ('+'), obstacles once they appear, lost
    messages ('o') as they happen, and the time (with any outage in progress) in the title.

    ``frames`` frames at ``fps``; GIF through matplotlib's Pillow writer, MP4 through ffmpeg
    (a clear error if it is not installed). Returns the path written."""
    from matplotlib import animation

    out = check_animation_path(path, fmt)
    sc = res.scenario
    idx = frame_indices(res, frames)
    fig = Figure(figsize=(6.4, 6.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    pad = 10.0
    xy = np.concatenate([res.x[:, :, :2].reshape(-1, 2), res.x_ref[:, :, :2].reshape(-1, 2)]
                        + [np.column_stack(ob.polygon.exterior.xy) for ob in sc.obstacle_list])
    ax.set_xlim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
    ax.set_ylim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("y east [m]")
    ax.set_ylabel("x north [m]")
    ax.grid(True, lw=0.3)
    handles = []
    trails, heads, refs, lost_marks = [], [], [], []
    for i in range(res.n):
        col = COLOURS[i % len(COLOURS)]
        trails.append(ax.plot([], [], "-", color=col, lw=1.4, label=vehicle_name(i))[0])
        heads.append(ax.plot([], [], ls="none", marker=(3, 0, 0), color=col, ms=10)[0])
        refs.append(ax.plot([], [], "+", color=col, ms=9, mew=1.4)[0])
        lost_marks.append(ax.plot([], [], "o", mfc="none", color=col, ms=6)[0])
        handles.append(trails[-1])
    handles.append(Line2D([], [], ls="none", marker="+", color="k", ms=9, label="reference slot"))
    handles.append(Line2D([], [], ls="none", marker=(3, 0, 0), color="k", ms=9, label="vehicle (heading)"))
    obs = []
    for ob in sc.obstacle_list:
        xs, ys = ob.polygon.exterior.xy
        (patch,) = ax.fill(ys, xs, color="0.4", alpha=0.6)
        patch.set_visible(False)
        obs.append((ob, patch))
        handles.append(Patch(color="0.4", alpha=0.6, label=f"obstacle (appears at t = {ob.appear_time:g} s)"))
    lost = [(r, np.asarray(ts, float)) for (s, r), ts in sorted(res.lost_times.items()) if s >= 0 and len(ts)]
    if lost:
        handles.append(Line2D([], [], ls="none", marker="o", mfc="none", color="k", ms=6,
                              label=f"message lost (last {trail:g} s, at the receiver)"))
    legend(ax, handles, loc="upper right", fontsize=7)
    title = ax.set_title("", fontsize=10)
    ntrail = max(1, int(round(trail / sc.dt)))
    outs = outages(sc)

    def draw(k):
        t = res.t[k]
        for i in range(res.n):
            k0 = max(0, k - ntrail)
            trails[i].set_data(res.x[k0:k + 1, i, 1], res.x[k0:k + 1, i, 0])
            # NED heading psi turns clockwise from north; on the page (east right, north up)
            # marker (3, 0, a) points north at a = 0 and turns counter-clockwise by a degrees
            heads[i].set_data([res.x[k, i, 1]], [res.x[k, i, 0]])
            heads[i].set_marker((3, 0, -np.degrees(res.x[k, i, 2])))
            refs[i].set_data([res.x_ref[k, i, 1]], [res.x_ref[k, i, 0]])
        for m in lost_marks:
            m.set_data([], [])
        for r, ts in lost:
            ks = np.round(ts[(ts <= t) & (ts > t - trail)] / sc.dt).astype(int)
            old_y, old_x = lost_marks[r].get_data()
            lost_marks[r].set_data(np.concatenate([old_y, res.x[ks, r, 1]]),
                                   np.concatenate([old_x, res.x[ks, r, 0]]))
        for ob, patch in obs:
            patch.set_visible(ob.appear_time <= t)
        active = [f"link {s}->{r} out" for t0, t1, s, r in outs if t0 <= t < t1]
        title.set_text(f"{sc.name}: {res.controller}, t = {t:6.1f} s" + (f"  ({', '.join(active)})" if active else ""))
        return trails + heads + refs + lost_marks + [title]

    anim = animation.FuncAnimation(fig, draw, frames=list(idx), blit=False, repeat=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
    writer = animation.PillowWriter(fps=fps) if out.suffix == ".gif" else animation.FFMpegWriter(fps=fps)
    anim.save(str(tmp), writer=writer, dpi=80)
    os.replace(tmp, out)
    return out


# ---------------------------------------------------------------------------- the CLI's figures


def write_mission_figures(results: dict, out, stem: str, fmt: str = "png", animation: str | None = None,
                          titles=None) -> list[Path]:
    """What ``reachmpc run`` / ``simulate`` write for ``results = {controller: SimResult}``:
    ``out/STEM.FMT`` (one trajectory panel per controller), ``out/timeseries_CONTROLLER.FMT`` and,
    with ``animation`` (gif | mp4), ``out/animation_CONTROLLER.EXT``. Returns the paths written."""
    out = Path(out)
    if animation is not None:
        check_animation_path(out / "a", animation)  # refuse a bad format before drawing anything
    written = [save_figure(list(results.values()), out / stem, titles=titles, fmt=fmt)]
    for name, res in results.items():
        written.append(save_time_series(res, out / f"timeseries_{name}", fmt))
    for name, res in results.items():
        if animation is not None:
            written.append(animate(res, out / f"animation_{name}", fmt=animation))
    return written
