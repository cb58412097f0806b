"""The slots' reference about the sway a turn holds (ReachSetController(turn_sway=True), docs/design.md
sec. 10.9): VehicleParams.steady_sway in the core's velocity error."""

import numpy as np
import pytest

from reachmpc.mission.scenario import load_scenario
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.sim.simulate import simulate
from reachmpc.vehicle.frames import to_slot
from small_table import build_small_table


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def _single(kind, **more):
    return load_scenario({"duration": 60.0, "reference": {"kind": kind, "speed": 1.0, **more},
                          "formation": {"offsets": [[0.0, -5.0]], "edges": []}, "channel": {"mode": "none"}})


def test_turn_sway_changes_nothing_on_a_line(table):
    """A straight slot does not turn, so its steady sway is zero: the step is bit-identical."""
    sc = _single("line").with_(duration=15.0, initial_error=(1.0, 2.0, 0.2))
    a = simulate(sc, [ReachSetController(table, turn_sway=True)])
    b = simulate(sc, [ReachSetController(table, turn_sway=False)])
    assert np.array_equal(a.x, b.x) and np.array_equal(a.tau, b.tau)


def test_turn_sway_is_the_model_s_and_removes_the_standing_cross_offset_on_the_sine(table):
    """On the seed's sine the reference carries v = 0 while a vehicle on it slides sideways; the
    controller's slot states carry steady_sway(u, r) of (2.1), and the standing cross-track offset
    of the plain read (the value's minimum beside the slot) shrinks: at least threefold with the
    core's slot-frame read everywhere (measured 4.0x on this table), at least 2.5x with the
    default body-frame read near the slot (2.7x: 1.9 against 5.1 cm; docs/design.md 10.25)."""
    sc = _single("sine")
    c = ReachSetController(table)
    res = simulate(sc, [c])
    p = sc.params
    assert np.allclose(c.x_ref[..., 4], p.steady_sway(c.x_ref[..., 3], c.x_ref[..., 5]))
    assert np.max(np.abs(c.x_ref[..., 4])) > 0.01  # the sine's peak turn: about 0.014 m/s
    off = simulate(sc, [ReachSetController(table, turn_sway=False)])

    def cross(r):
        k = np.arange(200, len(r.t) - 1, 10)  # after the first 10 s
        return np.mean([to_slot(r.x[j, 0][None], r.x_ref[j, 0])[0, 1] for j in k])

    assert abs(cross(res)) * 2.5 < abs(cross(off))
    slot_read = simulate(sc, [ReachSetController(table, body_core_within=0.0)])
    slot_off = simulate(sc, [ReachSetController(table, turn_sway=False, body_core_within=0.0)])
    assert abs(cross(slot_read)) * 3 < abs(cross(slot_off))
