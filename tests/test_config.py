"""Bad scenario input: one clear error line naming the field (issue: bad input)."""

import subprocess
import sys

import pytest

from reachmpc.mission.config import ConfigError
from reachmpc.mission.scenario import load_scenario


@pytest.mark.parametrize(
    "data, field",
    [
        ({"durration": 10.0}, "durration: unknown key"),
        ({"mpc": {"horizon": "ten"}}, "mpc.horizon: expected an integer"),
        ({"mpc": {"T": float("nan")}}, "mpc.T: must be a finite number"),
        ({"vehicle": {"overrides": {"m": -18.0}}}, "vehicle.overrides: vehicle parameter 'm' must be > 0"),
        ({"formation": {"offsets": [], "edges": []}}, "formation.offsets: empty formation"),
        ({"formation": {"edges": [[0, 5]]}}, "formation.edges[0]"),
        ({"cost": {"R": [0.0, 1.0]}}, "cost.R: weights must be > 0"),
        ({"channel": {"mode": "radio"}}, "channel.mode: must be one of"),
        ({"mpc": {"T": 0.33}}, "mpc.T: sampling period must be a whole multiple of dt"),
        ({"obstacles": [{"polygon": [[0, 0], [1, 1]]}]}, "obstacles[0].polygon"),
        ({"vehicle": {"name": "NAUV9"}}, "unknown vehicle 'NAUV9'"),
    ],
)
def test_bad_scenarios_name_the_field(data, field):
    with pytest.raises(ConfigError) as ei:
        sc = load_scenario(data)
        sc.params  # vehicle errors surface when the parameters are built
    assert field in str(ei.value)
    assert "\n" not in str(ei.value)


def test_embedded_scenarios_load():
    from reachmpc.mission.scenario import scenario_path

    for name in ("side_by_side", "triangle_obstacle", "dropouts"):
        sc = load_scenario(scenario_path(name))
        assert sc.n >= 2 and sc.params.m > 0


def test_cli_reports_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('duration = 10.0\n[mpc]\nhorizon = -3\n')
    r = subprocess.run([sys.executable, "-m", "reachmpc.cli", "simulate", str(bad), "--controller", "los",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0
    assert "mpc.horizon" in r.stderr and "Traceback" not in r.stderr


def test_cli_missing_file(tmp_path):
    r = subprocess.run([sys.executable, "-m", "reachmpc.cli", "simulate", str(tmp_path / "nope.toml"),
                        "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "does not exist" in r.stderr


@pytest.mark.parametrize("controller", ["los", "lqmpc"])
def test_cli_simulate_writes_metrics_and_figure(tmp_path, controller):
    good = tmp_path / "s.toml"
    good.write_text('duration = 10.0\n')
    r = subprocess.run([sys.executable, "-m", "reachmpc.cli", "simulate", str(good), "--controller", controller,
                        "--out", str(tmp_path / "o"), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    import json

    data = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert set(data["metrics"]) == {"TM", "FM", "CM", "C"}
    assert (tmp_path / "o" / "trajectories.png").stat().st_size > 1000
    if controller == "lqmpc":  # it talks: the channel counters of both links are reported
        assert set(data["channel"]["links"]) == {"0->1", "1->0"}
        assert data["channel"]["total"]["sent"] == 2 * 20
