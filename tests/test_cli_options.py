"""``reachmpc simulate --option KEY=VALUE``: controller constructor options from the command line
(parsed as TOML values, checked against the controller's constructor, recorded in metrics.json)."""

import json

import pytest

from reachmpc.cli import main, parse_options
from reachmpc.control.registry import CONTROLLERS
from reachmpc.mission.config import ConfigError
from reachmpc.mission.scenario import scenario_path


def test_values_are_read_as_toml_else_as_text():
    got = parse_options(["solver=osqp", "plan_steps=4", "slack_weight=1e3", "inner_gain=false",
                         "u_bounds=[0.0, 1.4]", 'polish = "always"'], "lqmpc")
    assert got == {"solver": "osqp", "plan_steps": 4, "slack_weight": 1000.0, "inner_gain": False,
                   "u_bounds": [0.0, 1.4], "polish": "always"}
    assert type(got["plan_steps"]) is int and type(got["slack_weight"]) is float
    assert parse_options(["second_step=0"], "reachset") == {"second_step": 0}
    assert parse_options(None, "los") == {}


def test_the_option_names_are_the_constructors_keywords():
    import inspect

    from reachmpc.lqmpc.controller import LQMPC

    names = CONTROLLERS["lqmpc"].option_names()
    assert set(names) == set(inspect.signature(LQMPC.__init__).parameters) - {"self"}
    assert "table" not in CONTROLLERS["reachset"].option_names()  # the factory's own argument
    assert "second_step" in CONTROLLERS["reachset"].option_names()


@pytest.mark.parametrize("pairs,match", [
    (["solvr=osqp"], "not an option of lqmpc; its options: .*solver"),
    (["solver"], "expected KEY=VALUE"),
    (["=osqp"], "expected KEY=VALUE"),
    (["solver=osqp", "solver=daqp"], "given twice"),
])
def test_bad_options_are_one_line_errors(pairs, match):
    with pytest.raises(ConfigError, match=match):
        parse_options(pairs, "lqmpc")


def _short(tmp_path):
    p = tmp_path / "short.toml"
    p.write_text(scenario_path("side_by_side").read_text().replace("duration = 200.0", "duration = 5.0"))
    return p


def test_simulate_passes_the_options_to_the_controller_and_records_them(tmp_path, capsys):
    sc = _short(tmp_path)
    assert main(["simulate", str(sc), "--out", str(tmp_path / "a"), "--quiet"]) == 0
    assert main(["simulate", str(sc), "--out", str(tmp_path / "b"), "--quiet",
                 "--option", "plan_steps=4", "--option", "solver=osqp"]) == 0
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert "options" not in a and b["options"] == {"plan_steps": 4, "solver": "osqp"}
    # the plan in each message is plan_steps inputs long: 4 instead of the default 8 (two numbers of
    # 2 bytes each per input, reachmpc.control.messages)
    assert b["max_message_bytes"] == a["max_message_bytes"] - 4 * 2 * 2
    assert b["metrics"]["TM"] == pytest.approx(a["metrics"]["TM"], rel=0.05)  # shorter plans, solver to tolerance


def test_simulate_refuses_a_value_the_controller_refuses_in_one_line(tmp_path, capsys):
    rc = main(["simulate", str(_short(tmp_path)), "--out", str(tmp_path / "c"), "--quiet",
               "--option", "solver=cvxopt"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "--option: lqmpc: solver must be 'auto', 'osqp' or 'daqp', got 'cvxopt'" in err
    assert main(["simulate", str(_short(tmp_path)), "--out", str(tmp_path / "d"), "--quiet",
                 "--controller", "los", "--option", "second_step=0"]) == 2
    assert "not an option of los" in capsys.readouterr().err


def test_run_options_go_to_the_named_controller():
    from reachmpc.cli import parse_run_options

    got = parse_run_options(["lqmpc.solver=osqp", "los.k_u=0.5", "lqmpc.u_bounds=[0.0, 1.4]"], ["lqmpc", "los"])
    assert got == {"lqmpc": {"solver": "osqp", "u_bounds": [0.0, 1.4]}, "los": {"k_u": 0.5}}
    assert parse_run_options(None, ["lqmpc", "reachset"]) == {"lqmpc": {}, "reachset": {}}
    with pytest.raises(ConfigError, match="not among --controllers"):
        parse_run_options(["reachset.second_step=0"], ["lqmpc", "los"])
    with pytest.raises(ConfigError, match="expected CONTROLLER.KEY=VALUE"):
        parse_run_options(["solver=osqp"], ["lqmpc"])
    with pytest.raises(ConfigError, match="not an option of los"):
        parse_run_options(["los.solver=osqp"], ["lqmpc", "los"])


def test_run_records_each_controllers_options(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", str(_short(tmp_path)), "--controllers", "lqmpc", "los", "--out", str(out), "--quiet",
                 "--option", "lqmpc.plan_steps=4"]) == 0
    d = json.loads((out / "metrics.json").read_text())
    assert d["controllers"]["lqmpc"]["options"] == {"plan_steps": 4} and "options" not in d["controllers"]["los"]
    assert d["controllers"]["lqmpc"]["max_message_bytes"] == 48  # a 4-input plan in each message
