"""Figures 2.2 and 2.3 of the seed, as PNG, for the LQ MPC and the reach-set MPC.

* ``fig_2_2.png``: the pair with communication and noise, (mean 0, variance 0.25) and
  (mean 0.1, variance 0.02) side by side; lines are trajectories, '+' reference waypoints.
* ``fig_2_3.png``: left, the triangle avoiding an obstacle that appears mid-mission (grey, its
  safety radius dotted); right, the pair with random dropouts of the link 0 -> 1 plus one long
  outage (dash-dot, lost messages 'o' at the receiver) against the same run without dropouts.

    python benchmarks/figures.py [--out figures] [--quick] [--controller lqmpc|reachset|both] [--json PATH]

With ``both`` (default) each figure is written once per controller (``fig_2_2_lqmpc.png``, ...).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.sim.metrics import metrics  # noqa: E402
from reachmpc.sim.plotting import plot_trajectories  # noqa: E402
from reachmpc.mission.scenario import ChannelSection, NoiseSection, load_scenario, scenario_path  # noqa: E402
from reachmpc.sim.simulate import simulate  # noqa: E402


CONTROLLER = {"name": "lqmpc", "make": factory("lqmpc"), "title": "LQ MPC"}
RUNS: dict = {}


def run(sc, seed=None, tag=None):
    res = simulate(sc, CONTROLLER["make"](sc), seed=seed)
    if tag:
        RUNS[f"{CONTROLLER['name']}/{tag}"] = {**metrics(res), "collisions": res.collisions,
                                               "min_obstacle_distance": res.min_obstacle_distance}
    return res


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def figure_2_2(out: Path, duration: float | None) -> Path:
    base = load_scenario(scenario_path("side_by_side")).with_(channel=ChannelSection(mode="ideal"))
    if duration:
        base = base.with_(duration=duration)
    fig, axes = plt.subplots(1, 2, figsize=(10, 6.5), sharey=True)
    for ax, (mean, var) in zip(axes, ((0.0, 0.25), (0.1, 0.02))):
        res = run(base.with_(noise=NoiseSection(mean, var)), seed=1, tag=f"fig_2_2 ({mean:g}, {var:g})")
        plot_trajectories(ax, res)
        ax.set_title(f"communication, noise mean {mean:g}, variance {var:g}", fontsize=10)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"Fig. 2.2: side-by-side pair, {CONTROLLER['title']} (lines: actual, +: reference waypoints)",
                 fontsize=11)
    return _save(fig, out / f"fig_2_2_{CONTROLLER['name']}.png")


def figure_2_3(out: Path, duration: float | None) -> Path:
    tri = load_scenario(scenario_path("triangle_obstacle"))
    drop = load_scenario(scenario_path("dropouts"))
    if duration:
        drop = drop.with_(duration=duration)
    r_tri = run(tri, tag="triangle_obstacle")
    r_drop = run(drop, tag="dropouts")
    r_clean = run(drop.with_(channel=replace(drop.channel, dropouts=(), loss=replace(drop.channel.loss, kind="none"))))
    fig, axes = plt.subplots(1, 2, figsize=(11, 7), gridspec_kw={"width_ratios": [1, 1.15]})
    ax = axes[0]
    plot_trajectories(ax, r_tri, waypoint_every=5.0)
    ob = tri.obstacles[0]
    ax.set_title(f"triangle, obstacle appears at t = {ob.appear_time:g} s\n"
                 f"min distance {r_tri.min_obstacle_distance:.2f} m > safety radius {ob.safety_radius:g} m",
                 fontsize=10)
    ax.set_ylim(40, 120)
    ax.legend(fontsize=8, loc="lower left")
    ax = axes[1]
    plot_trajectories(ax, r_clean, lost=False, label_prefix="no dropouts: ")
    plot_trajectories(ax, r_drop, style="-.", label_prefix="dropouts: ")
    n_lost = sum(len(v) for v in r_drop.lost_times.values())
    t0, t1, s, r = drop.channel.dropouts[0]
    ax.set_title(f"pair: random dropouts on both links + outage of link {s} -> {r}, {t0:g}-{t1:g} s\n"
                 f"({n_lost} messages lost, 'o'); dash-dot: with dropouts", fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Fig. 2.3: obstacle avoidance (left) and communication dropouts (right), {CONTROLLER['title']}",
                 fontsize=11)
    return _save(fig, out / f"fig_2_3_{CONTROLLER['name']}.png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="figures", help="output folder (default: figures)")
    ap.add_argument("--quick", action="store_true", help="100 s missions for the pair")
    ap.add_argument("--controller", choices=("lqmpc", "reachset", "both"), default="both")
    ap.add_argument("--table", default=str(ROOT / "tables" / "default"),
                    help="reach-set table (reused if valid, else built with the default config)")
    ap.add_argument("--json", default=None, help="write the figures' paths and each run's metrics here")
    args = ap.parse_args(argv)
    out = Path(args.out)
    duration = 100.0 if args.quick else None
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
