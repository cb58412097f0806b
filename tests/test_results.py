"""Saved results (issue 14 items 2 and 6): trajectories readable by xarray with units, one summary
for run and simulate, strict JSON, normal file modes; --version and `reachmpc scenarios`."""

import json
import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from reachmpc import __version__
from reachmpc.control.registry import make_controllers
from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.sim.results import load_trajectory, summary, write_json, write_results, write_trajectory
from reachmpc.sim.simulate import simulate

xr = pytest.importorskip("xarray", reason="xarray is not installed: pip install 'reachmpc[results]'")


@pytest.fixture(scope="module")
def run_lossy():
    """A 10 s pair on a Bernoulli channel (some messages lost), LQ MPC."""
    sc = load_scenario({"duration": 10.0, "channel": {"mode": "delay", "delay": 0.2,
                                                      "loss": {"kind": "bernoulli", "p": 0.3}}})
    return simulate(sc, make_controllers("lqmpc", sc), seed=3)


@pytest.mark.parametrize("fmt", ["netcdf", "npz"])
def test_trajectory_round_trip_with_units(tmp_path, run_lossy, fmt):
    if fmt == "netcdf":
        pytest.importorskip("h5netcdf", reason="h5netcdf is not installed: pip install 'reachmpc[results]'")
    res = run_lossy
    path = write_trajectory(res, tmp_path / "traj", fmt)
    assert path.suffix == (".nc" if fmt == "netcdf" else ".npz")
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~_umask()
    ds = xr.open_dataset(path, engine="h5netcdf") if fmt == "netcdf" else load_trajectory(path)
    for dim in ds.dims:  # every dimension has a coordinate
        assert dim in ds.coords
    np.testing.assert_array_equal(ds["time"].values, res.t)
    np.testing.assert_array_equal(ds["psi"].values, res.x[:, :, 2])
    np.testing.assert_array_equal(ds["y_ref"].values, res.x_ref[:, :, 1])
    np.testing.assert_array_equal(ds["tau_r"].values, res.tau[:, :, 1])
    assert (ds["x"].attrs["units"], ds["r"].attrs["units"], ds["tau_r"].attrs["units"]) == ("m", "rad s-1", "N m")
    assert ds["time"].attrs["units"] == "s"
    # the messages: per-link counts equal the channel's, every lost send time is kept
    st = res.channel_stats
    assert int(ds["link_lost"].sum()) == st.total.lost > 0
    assert int(ds["link_sent"].sum()) == st.total.sent == len(res.message_bytes)  # one neighbour each
    lost = sorted(float(t) for ts in res.lost_times.values() for t in ts)
    np.testing.assert_array_equal(np.sort(ds["lost_time"].values), lost)
    ds.close()


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_json_is_strict_and_summary_is_shared(tmp_path, run_lossy):
    p = write_json(tmp_path / "a.json", {"d": float("inf"), "n": np.float64("nan"), "k": np.int64(3)})
    text = p.read_text()
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}")) == \
        {"d": None, "n": None, "k": 3}
    out = write_results(tmp_path / "o", "lossy", {"lqmpc": run_lossy})
    data = json.loads(out["metrics"].read_text())
    block = data["controllers"]["lqmpc"]
    assert block["channel"]["total"]["lost"] == run_lossy.channel_stats.total.lost
    assert block["min_obstacle_distance"] is None  # no obstacle: inf in memory, null on disk
    assert {k for k in summary(run_lossy)} <= set(block) and data["units"]["TM"] == "m s^0.5"
    assert stat.S_IMODE(out["metrics"].stat().st_mode) == 0o666 & ~_umask()


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "reachmpc.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_cli_version_and_scenarios():
    r = _cli("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"reachmpc {__version__}"
    r = _cli("scenarios")
    assert r.returncode == 0, r.stderr
    names = [ln.split()[0] for ln in r.stdout.splitlines()[1:]]
    from importlib import resources

    shipped = sorted(p.name[:-5] for p in resources.files("reachmpc").joinpath("data").iterdir()
                     if p.name.endswith(".toml"))
    assert names == shipped and {"dropouts", "side_by_side", "triangle_obstacle"} <= set(names)
    for name in names:
        assert scenario_path(name).is_file()  # every listed name loads as SCENARIO


def test_cli_run_and_simulate_report_the_same(tmp_path):
    toml = tmp_path / "s.toml"
    toml.write_text('duration = 5.0\n[channel]\nmode = "delay"\ndelay = 0.2\n')
    r1 = _cli("simulate", str(toml), "--controller", "los", "--out", str(tmp_path / "sim"), "--quiet")
    r2 = _cli("run", str(toml), "--controllers", "los", "--out", str(tmp_path / "run"), "--quiet")
    assert r1.returncode == 0 and r2.returncode == 0, r1.stderr + r2.stderr
    a = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    b = json.loads((tmp_path / "run" / "metrics.json").read_text())
    ka, kb = a["controllers"]["los"], b["controllers"]["los"]
    assert set(ka) == set(kb) and ka["metrics"] == kb["metrics"] and ka["channel"] == kb["channel"]
    assert "min obst [m]" in r2.stdout and "[m s^.5]" in r2.stdout and "[m s^.5]" in r1.stdout
    for d in ("sim", "run"):
        files = [p for p in (tmp_path / d).iterdir()]
        assert any(p.name.startswith("trajectory_los") for p in files)
        for p in files:
            assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~_umask(), p
