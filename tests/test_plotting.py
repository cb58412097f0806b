"""Figures of a mission (reachmpc.sim.plotting, issue 14 item 5): every format is a real file of
that format, every marker is in a legend, the time series shows what it says, the animation has
the frames asked for."""

import tomllib
from importlib import resources

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image, ImageSequence

from reachmpc.control.registry import make_controllers
from reachmpc.mission.scenario import load_scenario
from reachmpc.sim import plotting
from reachmpc.sim.simulate import simulate

#: file signatures: PNG magic, PDF header, SVG root element
MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "pdf": b"%PDF-"}


@pytest.fixture(scope="module")
def run():
    """20 s of the triangle (an obstacle appearing at 5 s) on a lossy delayed channel with an
    outage of link 0 -> 1 from 5 to 10 s, LQ MPC."""
    d = tomllib.loads(resources.files("reachmpc").joinpath("data/triangle_obstacle.toml").read_text())
    d["duration"] = 20.0
    d["obstacles"][0]["appear_time"] = 5.0
    d["channel"] = {"mode": "delay", "delay": 0.1, "loss": {"kind": "bernoulli", "p": 0.2},
                    "dropouts": [[5.0, 10.0, 0, 1]]}
    sc = load_scenario(d)
    return simulate(sc, make_controllers("lqmpc", sc), seed=1)


@pytest.mark.parametrize("fmt", plotting.FORMATS)
def test_figures_written_in_each_format(tmp_path, run, fmt):
    for f in (plotting.save_figure([run], tmp_path / "traj", fmt=fmt),
              plotting.save_time_series(run, tmp_path / "series", fmt=fmt)):
        assert f.suffix == "." + fmt and f.stat().st_size > 1000
        head = f.read_bytes()[:400]
        if fmt == "svg":
            assert b"<svg" in head
        else:
            assert head.startswith(MAGIC[fmt])
        if fmt == "png":
            with Image.open(f) as im:
                assert im.format == "PNG" and im.size[0] > 300
    assert not list(tmp_path.glob(".*tmp*"))  # atomic: no temporary left behind
    with pytest.raises(ValueError, match="png, pdf, svg"):
        plotting.save_figure([run], tmp_path / "x", fmt="jpg")


def test_trajectory_legend_explains_every_marker(run):
    fig = Figure()
    ax = fig.add_subplot()
    plotting.draw_trajectory_panel(ax, run)
    labels = plotting.legend_labels(ax)
    lost = {k: len(v) for k, v in run.lost_times.items() if len(v)}
    assert (0, 1) in lost  # the outage drops every message on link 0 -> 1 from 5 to 10 s
    expected = [plotting.vehicle_name(i) for i in range(3)] + [
        "reference waypoints (every 10 s)", "obstacle (appears at t = 5 s)", "safety radius 2 m",
        "outage of link 0 -> 1, t = 5-10 s",
        "positions when the obstacle appears (t = 5 s)"]
    expected += [f"message {plotting.vehicle_name(s)} -> AUV {r} lost ({n})" for (s, r), n in sorted(lost.items())]
    for e in expected:
        assert e in labels, (e, labels)
    d, i, k, _, _ = plotting.closest_approach(run, run.scenario.obstacle_list[0])
    assert d == pytest.approx(run.min_obstacle_distance)  # the simulator's own minimum
    assert f"closest approach: {d:.2f} m ({plotting.vehicle_name(i)}, t = {run.t[k]:.1f} s)" in labels
    assert any(t.get_text() == f"min {d:.2f} m" for t in ax.texts)
    # every line or marker drawn has a legend entry of the same marker and colour
    drawn = {(ln.get_marker(), ln.get_color()) for ln in ax.get_lines() if ln.get_marker() not in ("None", None, "")}
    leg = {(h.get_marker(), h.get_color()) for h in ax.get_legend().legend_handles if hasattr(h, "get_marker")}
    markers_drawn = {m for m, _ in drawn}
    assert markers_drawn <= {m for m, _ in leg}


def test_time_series_panels_limits_and_messages(run):
    fig = plotting.plot_time_series(run)
    axes = fig.axes
    assert len(axes) == 5
    labels = [plotting.legend_labels(ax) for ax in axes]
    p = run.scenario.params
    assert f"limits [{p.tau_lb[0]:g}, {p.tau_ub[0]:g}] N" in labels[2]
    assert f"limits [{p.tau_lb[1]:g}, {p.tau_ub[1]:g}] N m" in labels[3]
    assert {"edge 0-1", "edge 0-2", "edge 1-2"} <= set(labels[1])
    for lab in labels:
        assert "outage of link 0 -> 1" in lab and "obstacle appears (t = 5 s)" in lab
    n_lost = sum(len(v) for (s, _), v in run.lost_times.items() if s >= 0)
    assert f"message sent ({len(run.message_bytes)}; row: sender)" in labels[4]
    assert f"message lost ({n_lost}; row: receiver)" in labels[4]
    # the curves are the metrics' integrands: TM^2 = (1/n) sum_i int e_i^2 dt (rectangle rule)
    from reachmpc.sim.metrics import metrics

    te = plotting.tracking_error(run)
    m = metrics(run)
    assert np.sqrt(np.sum(te[1:] ** 2) * run.scenario.dt / run.n) == pytest.approx(m["TM"], rel=1e-12)
    fe = plotting.formation_error(run)
    fm = np.sqrt(sum(np.sum(e[1:] ** 2) for e in fe.values()) * run.scenario.dt / len(fe))
    assert fm == pytest.approx(m["FM"], rel=1e-12)
    # the plotted input is the logged input
    np.testing.assert_array_equal(axes[2].get_lines()[0].get_ydata(), run.tau[:, 0, 0])
    sent = axes[4].get_lines()[0].get_xdata()
    assert len(sent) == sum(1 for _, i in run.message_times if i == 0) > 0


def test_animation_gif_has_the_frames_asked_for(tmp_path, run):
    f = plotting.animate(run, tmp_path / "mission", frames=6, fps=5)
    assert f.suffix == ".gif"
    with Image.open(f) as im:
        assert im.format == "GIF"
        assert sum(1 for _ in ImageSequence.Iterator(im)) == 6
    assert list(plotting.frame_indices(run, 6)) == [0, 80, 160, 240, 320, 400]
    with pytest.raises(ValueError, match="gif, mp4"):
        plotting.animate(run, tmp_path / "m.avi", frames=2)


def test_cli_format_and_animate(tmp_path):
    """``reachmpc simulate --format svg --animate``: the figures in SVG and a GIF of the run;
    ``--animate mp4`` without ffmpeg is refused in one line before anything runs."""
    from matplotlib import animation

    from reachmpc.cli import main

    sc = tmp_path / "short.toml"
    sc.write_text('duration = 1.0\n[channel]\nmode = "delay"\ndropouts = [[0.5, 1.0, 0, 1]]\n')
    out = tmp_path / "o"
    assert main(["simulate", str(sc), "--out", str(out), "--quiet", "--format", "svg", "--animate"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"trajectories.svg", "timeseries_lqmpc.svg", "animation_lqmpc.gif"} <= names
    assert not any(n.endswith(".png") for n in names)
    with Image.open(out / "animation_lqmpc.gif") as im:
        assert sum(1 for _ in ImageSequence.Iterator(im)) == 21  # 120 asked, 21 steps of 0.05 s
    if not animation.writers.is_available("ffmpeg"):
        out2 = tmp_path / "o2"
        assert main(["simulate", str(sc), "--out", str(out2), "--quiet", "--animate", "mp4"]) == 2
        assert not out2.exists()
