"""Scenario semantics (issue 13, item 2): impossible missions are one line naming the field."""

import math

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from reachmpc.control.validation import steady_speed
from reachmpc.mission.config import ConfigError
from reachmpc.mission.scenario import Scenario, load_scenario
from reachmpc.vehicle.model import LAUV


def refused(d, field):
    with pytest.raises(ConfigError) as e:
        load_scenario(d)
    msg = str(e.value)
    assert msg.startswith(field) and "\n" not in msg, msg
    return msg


def test_duplicate_formation_edges():
    refused({"formation": {"offsets": [[0, -5], [0, 5]], "edges": [[0, 1], [1, 0]]}}, "formation.edges[1]")
    refused({"formation": {"offsets": [[0, -5], [0, 5]], "edges": [[0, 1], [0, 1]]}}, "formation.edges[1]")


def test_reference_speed_above_full_thrust():
    u_full = steady_speed(LAUV)
    # the physical law: thrust at that speed equals the drag (trim) and is exactly tau_u_max
    assert LAUV.trim_thrust(u_full) == pytest.approx(LAUV.tau_u_max, rel=1e-12)
    line = {"reference": {"kind": "line"}, "formation": {"offsets": [[0, 0]], "edges": []}}
    assert load_scenario({**line, "reference": {"kind": "line", "speed": 0.999 * u_full}})
    msg = refused({**line, "reference": {"kind": "line", "speed": 1.01 * u_full}}, "reference.speed")
    assert f"{u_full:.3g} m/s" in msg


def test_dropouts_must_name_existing_links_and_ordered_windows():
    refused({"channel": {"dropouts": [[10.0, 20.0, 0, 5]]}}, "channel.dropouts[0]")
    refused({"channel": {"dropouts": [[10.0, 20.0, 1, 1]]}}, "channel.dropouts[0]")
    tri = {"formation": {"offsets": [[5, 0], [-3, -5], [-3, 5]], "edges": [[0, 1], [0, 2]]}}
    msg = refused({**tri, "channel": {"dropouts": [[10.0, 20.0, 1, 2]]}}, "channel.dropouts[0]")
    assert "not a formation edge" in msg
    refused({"channel": {"dropouts": [[30.0, 20.0, 0, 1]]}}, "channel.dropouts[0]")
    assert load_scenario({"channel": {"dropouts": [[10.0, 20.0, 1, 0]]}})


def test_vehicle_starting_inside_an_obstacle():
    x, y = load_scenario({}).initial_states()[1, :2]
    box = [[x - 1, y - 1], [x + 1, y - 1], [x + 1, y + 1], [x - 1, y + 1]]
    msg = refused({"obstacles": [{"polygon": box, "appear_time": 50.0}]}, "obstacles[0]")
    assert "vehicle 1" in msg
    assert load_scenario({"obstacles": [{"polygon": [[30, -3], [32, -3], [32, -1]], "appear_time": 5.0}]})


def test_missions_too_large_for_memory_say_how_much():
    sc = load_scenario(None)
    per_s = sc.log_bytes() / sc.duration
    long = math.ceil(2.5e9 / per_s)
    msg = refused({"duration": float(long)}, "duration")
    assert "GB of logs" in msg
    refused({"mpc": {"horizon": 400_000}}, "mpc.horizon")


def test_unreadable_and_non_utf8_files(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes('name = "caf\u00e9"\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match=r"not UTF-8 text \(byte 0xe9 at offset 11\)"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="is a folder"):
        load_scenario(tmp_path)
    q = tmp_path / "locked.toml"
    q.write_text('name = "x"\n')
    q.chmod(0)
    try:
        try:
            open(q).close()
            readable = True  # running as root: permissions do not apply
        except PermissionError:
            readable = False
        if not readable:
            with pytest.raises(ConfigError, match="cannot read the file"):
                load_scenario(q)
    finally:
        q.chmod(0o644)


def test_key_with_a_trailing_space():
    msg = refused({"mpc": {"T ": 0.5}}, "mpc.'T '")
    assert "trailing space" in msg and "'T'" in msg
    refused({" duration": 10.0}, "' duration'")


# ------------------------------------------------------------------------ fuzz
BASE = {"duration": 20.0, "dt": 0.05, "reference": {"kind": "sine", "speed": 1.0},
        "formation": {"offsets": [[0.0, -5.0], [0.0, 5.0]], "edges": [[0, 1]]},
        "mpc": {"horizon": 10, "T": 0.5}, "channel": {"mode": "delay", "delay": 0.1}}
PATHS = [("duration",), ("dt",), ("seed",), ("reference", "speed"), ("reference", "kind"),
         ("reference", "wavelength"), ("formation", "edges"), ("formation", "offsets"), ("mpc", "T"),
         ("mpc", "horizon"), ("mpc", "control_horizon"), ("cost", "Q"), ("cost", "R"), ("channel", "dropouts"),
         ("channel", "mode"), ("channel", "delay"), ("channel", "jitter_std"), ("noise", "variance"),
         ("vehicle", "name"), ("vehicle", "overrides"), ("obstacles",), ("current",), ("initial_error",),
         ("mpc", "T "), ("bogus",)]
VALUES = st.one_of(st.floats(0.05, 50.0), st.integers(1, 30), st.floats(0.05, 50.0), st.none(), st.booleans(), st.integers(-10**9, 10**9),
                   st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6),
                   st.lists(st.integers(-3, 3), max_size=4), st.lists(st.floats(-100, 100), max_size=4),
                   st.lists(st.lists(st.floats(-50, 50), min_size=2, max_size=4), max_size=4),
                   st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
                   st.sampled_from(["LAUV", "REMUS100", "line", "sine", "none", "acoustic",
                                    [[10.0, 5.0, 0, 1]], [[1.0, 2.0, 0, 3]], [[0, 1], [1, 0]],
                                    [{"polygon": [[-1, -3], [1, -3], [1, -1]]}], {"m": -1.0}, 1e-9, 1e7]))


def _set(d, path, v):
    import copy

    d = copy.deepcopy(d)
    cur = d
    for k in path[:-1]:
        cur = cur.setdefault(k, {}) if isinstance(cur.get(k, {}), dict) else {}
    cur[path[-1]] = v
    return d


def _fuzz(n):
    counts = {"accepted": 0, "refused": 0}

    @settings(max_examples=n, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(st.tuples(st.sampled_from(PATHS), VALUES), min_size=1, max_size=3))
    def check(edits):
        d = BASE
        for path, v in edits:
            d = _set(d, path, v)
        try:
            sc = load_scenario(d)
        except ConfigError as exc:
            msg = str(exc)
            assert msg and "\n" not in msg
            counts["refused"] += 1
            return
        # an accepted mission is a possible one
        assert isinstance(sc, Scenario) and sc.duration >= sc.mpc.T and sc.log_bytes() <= Scenario.MAX_LOG_BYTES
        assert len({tuple(sorted(e)) for e in sc.formation.edges}) == len(sc.formation.edges)
        assert all(t0 <= t1 for t0, t1, *_ in sc.channel.dropouts)
        counts["accepted"] += 1

    check()
    print(f"\nscenario fuzz: {counts}")
    assert counts["refused"] > 0 and counts["accepted"] > 0


def test_scenario_fuzz():
    _fuzz(150)


@pytest.mark.slow
def test_scenario_fuzz_long():
    _fuzz(3000)


def test_obstacle_appearing_on_a_slot_is_warned_about():
    """Issue 13: an obstacle that appears on top of a vehicle's slot is an unavoidable collision;
    a person might mean it, so one warning line naming the obstacle, the vehicle and the fix."""
    import warnings as w

    d = {"reference": {"kind": "line", "speed": 1.0}, "formation": {"offsets": [[0.0, 0.0]], "edges": []},
         "duration": 30.0,
         "obstacles": [{"polygon": [[9.0, -1.0], [11.0, -1.0], [11.0, 1.0], [9.0, 1.0]], "appear_time": 10.0}]}
    with pytest.warns(UserWarning, match=r"obstacles\[0\]: appears at t = 10 s on vehicle 0's slot") as rec:
        load_scenario(d)
    assert "\n" not in str(rec[0].message) and "appear earlier or move it" in str(rec[0].message)
    d["obstacles"][0]["appear_time"] = 0.5  # appears 9 m ahead: avoidable, no warning
    with w.catch_warnings():
        w.simplefilter("error")
        load_scenario(d)
