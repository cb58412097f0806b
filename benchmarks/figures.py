"""Figures 2.2 and 2.3 of the seed, as PNG, PDF or SVG, for the LQ MPC and the reach-set MPC.

* ``fig_2_2.png``: two panels, the pair with communication and noise (mean 0, variance 0.25) and
  (mean 0.1, variance 0.02); solid lines are actual trajectories, '+' reference waypoints.
* ``fig_2_3.png``: left, the triangle avoiding an obstacle that appears mid-mission (grey, its
  safety radius dotted; 'x' where the vehicles were when it appeared, the closest approach drawn
  and annotated); right, the pair with random dropouts of the red vehicle's (1) reception from
  the green one (0) plus one long outage (dash-dot, lost messages 'o' at the receiver) against the
  same run without dropouts (solid).

Both under the embedded scenarios' navigation and noise entry (docs/design.md section 4).

    python benchmarks/figures.py [--out figures] [--quick] [--controller lqmpc|reachset|both]
        [--format png|pdf|svg] [--json PATH]

With ``both`` (default) each figure is written once per controller (``fig_2_2_lqmpc.png``, ...).
Every panel is drawn by :mod:`reachmpc.sim.plotting` (the functions the CLI's figures use).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from matplotlib.figure import Figure

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.sim.experiments import use_jax_compilation_cache  # noqa: E402

use_jax_compilation_cache()  # before JAX is imported (the local value update's programs)

from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.sim.metrics import metrics  # noqa: E402
from reachmpc.sim.experiments import Interpretation  # noqa: E402
from reachmpc.sim.plotting import (COLOURS, FORMATS, legend, mark_obstacle_events, plot_formation_error,  # noqa: E402
                                   plot_trajectories, save, shade_outages_t, vehicle_name)
from reachmpc.mission.scenario import load_scenario, scenario_path  # noqa: E402
from reachmpc.sim.simulate import simulate  # noqa: E402


CONTROLLER = {"name": "lqmpc", "make": factory("lqmpc"), "title": "LQ MPC"}
FORMAT = {"fmt": "png"}
RUNS: dict = {}


def run(sc, seed=None, tag=None):
    res = simulate(sc, CONTROLLER["make"](sc), seed=seed)
    if tag:
        RUNS[f"{CONTROLLER['name']}/{tag}"] = {**metrics(res), "collisions": res.collisions,
                                               "min_obstacle_distance": res.min_obstacle_distance}
    return res


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    return save(fig, path, FORMAT["fmt"], dpi=120)


def figure_2_2(out: Path, duration: float | None) -> Path:
    """Two panels: the pair with communication and noise (0, 0.25) and (0.1, 0.02)."""
    base = load_scenario(scenario_path("side_by_side"))
    base = base.with_(channel=replace(base.channel, mode="ideal"))
    if duration:
        base = base.with_(duration=min(duration, 40.0))
    fig = Figure(figsize=(11, 8))
    axes = fig.subplots(1, 2, sharey=True)
    for ax, (mean, var) in zip(axes, ((0.0, 0.25), (0.1, 0.02))):
        sc = base.with_(noise=replace(base.noise, mean=mean, variance=var))
        res = run(sc, seed=1, tag=f"fig_2_2 ({mean:g}, {var:g})")
        handles = plot_trajectories(ax, res)
        m = metrics(res)
        ax.set_title(f"communication, noise mean {mean:g}, variance {var:g}\n"
                     f"TM {m['TM']:.1f}, FM {m['FM']:.1f}, C {m['C']:.0f}", fontsize=10)
        legend(ax, handles, loc="lower right", title="solid: actual trajectory", title_fontsize=8)
    fig.suptitle(f"Fig. 2.2: side-by-side pair, {CONTROLLER['title']}; {Interpretation.of(base).label}",
                 fontsize=11)
    return _save(fig, out / f"fig_2_2_{CONTROLLER['name']}.png")


def figure_2_3(out: Path, duration: float | None) -> Path:
    """Left: the triangle and the obstacle; right: the pair with and without dropouts of the red
    vehicle's (1) reception from the green one (0)."""
    tri = load_scenario(scenario_path("triangle_obstacle"))
    drop = load_scenario(scenario_path("dropouts"))
    if duration:
        drop = drop.with_(duration=duration)
    r_tri = run(tri, tag="triangle_obstacle")
    r_drop = run(drop, tag="dropouts")
    r_clean = run(drop.with_(channel=replace(drop.channel, dropouts=(), loss=replace(drop.channel.loss, kind="none"))),
                  tag="dropouts (none)")
    fig = Figure(figsize=(14, 9))
    gs = fig.add_gridspec(3, 2, width_ratios=[1, 1.1])
    ax = fig.add_subplot(gs[:, 0])
    handles = plot_trajectories(ax, r_tri, waypoint_every=5.0)
    handles += mark_obstacle_events(ax, r_tri)
    ob = tri.obstacles[0]
    ax.set_title(f"triangle of three; obstacle appears at t = {ob.appear_time:g} s\n"
                 f"min distance {r_tri.min_obstacle_distance:.2f} m (safety radius {ob.safety_radius:g} m), "
                 f"collisions {r_tri.collisions}", fontsize=10)
    ax.set_ylim(30, 125)
    legend(ax, handles, loc="upper left", fontsize=7)
    ax = fig.add_subplot(gs[:2, 1])
    t0, t1, s, r = drop.channel.dropouts[0]
    h_clean = plot_trajectories(ax, r_clean, lost=False, label_prefix="no dropouts (solid): ", lw=1.2,
                                outage=False)
    h_drop = plot_trajectories(ax, r_drop, style="-.", label_prefix="dropouts (dash-dot): ", lost=[(s, r)],
                               waypoints=False, lw=1.6)
    lost = r_drop.lost_times.get((s, r), [])
    m_c, m_d = metrics(r_clean), metrics(r_drop)
    ax.set_title(f"dropouts of {vehicle_name(r)}'s reception from {vehicle_name(s)}: random bursts + outage "
                 f"{t0:g}-{t1:g} s\n({len(lost)} lost, 'o'); FM {m_d['FM']:.1f} with, {m_c['FM']:.1f} without",
                 fontsize=10)
    legend(ax, h_clean + h_drop, loc="lower right", fontsize=7)
    ax = fig.add_subplot(gs[2, 1])  # the transient and the recovery, over time
    edge = [(min(s, r), max(s, r))]
    hs = plot_formation_error(ax, r_clean, label_prefix="no dropouts (solid): ", colour="0.45", edges=edge)
    hs += plot_formation_error(ax, r_drop, "-.", label_prefix="dropouts (dash-dot): ", colour=COLOURS[r], lw=1.6,
                               edges=edge)
    hs += shade_outages_t(ax, drop)
    (h,) = ax.plot(lost, [0.0] * len(lost), "o", mfc="none", color=COLOURS[r], ms=5,
                   label=f"message {vehicle_name(s)} -> AUV {r} lost")
    ax.set_xlabel("t [s]")
    ax.grid(True, lw=0.3)
    legend(ax, hs + [h], fontsize=7, loc="upper right", ncol=2)
    fig.suptitle(f"Fig. 2.3: obstacle avoidance (left) and communication dropouts (right), {CONTROLLER['title']}",
                 fontsize=11)
    return _save(fig, out / f"fig_2_3_{CONTROLLER['name']}.png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="figures", help="output folder (default: figures)")
    ap.add_argument("--quick", action="store_true", help="short missions (CI): the pair of Fig. 2.2 40 s, the dropouts 100 s")
    ap.add_argument("--controller", choices=("lqmpc", "reachset", "both"), default="both")
    ap.add_argument("--table", default=str(ROOT / "tables" / "default"),
                    help="reach-set table (reused if valid, else built with the default config)")
    ap.add_argument("--format", choices=FORMATS, default="png", help="figure file format (default: png)")
    ap.add_argument("--json", default=None, help="write the figures' paths and each run's metrics here")
    args = ap.parse_args(argv)
    FORMAT["fmt"] = args.format
    out = Path(args.out)
    duration = 100.0 if args.quick else None  # dropouts: the outage is at 60-90 s
    names = ("lqmpc", "reachset") if args.controller == "both" else (args.controller,)
    written = []
    for name in names:
        if name == "reachset":
            from reachmpc.reachset.precompute import ensure_table, load_config
            folder, _ = ensure_table(load_config(None), args.table, progress=False, log=lambda *a: None)
            CONTROLLER.update(name="reachset", make=factory("reachset", table=str(folder)), title="reach-set MPC")
        else:
            CONTROLLER.update(name="lqmpc", make=factory("lqmpc"), title="LQ MPC")
        for f in (figure_2_2(out, duration), figure_2_3(out, duration)):
            print(f"wrote {f}")
            written.append(str(f))
    if args.json:
        Path(args.json).write_text(json.dumps({"figures": written, "runs": RUNS}, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
