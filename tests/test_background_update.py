"""The local value update beside the control loop (issue 10 item 3): the step that sees an
obstacle does not wait for the update, the new value is swapped in at a step boundary once usable
in simulated time, untouched vehicles skip the update, and a failed update is survived."""

import time

import numpy as np
import pytest

from reachmpc.mission.scenario import load_scenario
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.sim.simulate import simulate
from small_table import build_small_table


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def scenario(duration=8.0):
    """Two vehicles 60 m apart on a line; an obstacle 8 m ahead of vehicle 0 appears at t = 1 s."""
    return load_scenario({"duration": duration, "reference": {"kind": "line", "speed": 1.0},
                          "formation": {"offsets": [[0.0, 0.0], [0.0, 60.0]], "edges": [[0, 1]]},
                          "channel": {"mode": "ideal"},
                          "obstacles": [{"polygon": [[8.0, -1.0], [10.0, -1.0], [10.0, 1.0], [8.0, 1.0]],
                                         "appear_time": 1.0, "safety_radius": 1.0}]})


def run(table, **kw):
    ctrls = [ReachSetController(table, **kw) for _ in range(2)]
    return simulate(scenario(), ctrls), ctrls


def test_value_swapped_in_after_the_latency_budget(table):
    res, ctrls = run(table, update_latency=2.0)
    (rec,) = res.local_updates
    assert rec.vehicle == 0 and rec.stats["t_start"] == 1.0 and rec.t == rec.stats["t_usable"] == 3.0
    assert rec.stats["background"] and rec.stats["latency_mode"] == "2.0"
    assert res.infos[2][0].get("local_update_started")  # t = 1.0: started, not waited for
    # until the swap the closed loop is the one without any update (same V, same rejection)
    ref = simulate(scenario(), [ReachSetController(table, local_updates=False) for _ in range(2)])
    k = int(round(3.0 / res.scenario.dt))
    np.testing.assert_array_equal(res.x[: k + 1], ref.x[: k + 1])
    again, _ = run(table, update_latency=2.0)  # a fixed budget is deterministic
    np.testing.assert_array_equal(res.x, again.x)


def test_inline_update_is_usable_at_once(table):
    res, _ = run(table, background_updates=False)
    (rec,) = res.local_updates
    assert rec.t == rec.stats["t_start"] == rec.stats["t_usable"] == 1.0 and not rec.stats["background"]


def test_untouched_vehicle_skips_the_update(table):
    res, ctrls = run(table, update_latency=0.5)
    assert [c.updates_skipped for c in ctrls] == [0, 1]
    assert [r.vehicle for r in res.local_updates] == [0]


def test_step_does_not_wait_for_a_slow_update(table, monkeypatch):
    """An update that takes 1.5 s of wall time: the step that starts it returns at once, the
    steps go on, and with the measured latency the value is usable 1.5 s (3 steps) later."""
    from reachmpc.reachset.local_update import LocalUpdater

    real = LocalUpdater.update

    def slow(self, *a, **k):
        time.sleep(1.5)
        return real(self, *a, **k)

    monkeypatch.setattr(LocalUpdater, "update", slow)
    res, _ = run(table, update_latency="measured")
    assert res.step_times[2, 0] < 0.75  # the obstacle step: submit only (1.5 s update)
    (rec,) = res.local_updates
    w = rec.stats["worker_wall_s"]
    assert w >= 1.5 and 1.0 + w - 1e-9 <= rec.t <= 1.0 + w + 0.5


def test_failed_update_is_counted_and_survived(table, monkeypatch):
    from reachmpc.reachset.local_update import LocalUpdater

    def boom(self, *a, **k):
        raise RuntimeError("solver diverged")

    monkeypatch.setattr(LocalUpdater, "update", boom)
    res, ctrls = run(table, update_latency=0.5)
    assert ctrls[0].updates_failed == 1 and not res.local_updates
    assert sum(f == "local_update_failed" for step in res.fallbacks for f in step) == 1
    assert res.collisions == 0 and np.all(np.isfinite(res.x))


@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="per-thread nice is Linux's")
def test_update_runs_at_lower_priority_and_xla_threads_are_restored(table, monkeypatch):
    """issue 10 item 3: the worker thread runs the update update_nice steps of nice below the
    control loop, XLA's pool threads too while it runs, and they are restored afterwards."""
    import os
    import threading

    from reachmpc.reachset import background as rc
    from reachmpc.reachset.local_update import LocalUpdater

    real, seen = LocalUpdater.update, {}
    main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    def probe(self, *a, **k):
        seen["worker"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        seen["xla"] = {tid: os.getpriority(os.PRIO_PROCESS, tid) for tid in rc._xla_threads()}
        return real(self, *a, **k)

    monkeypatch.setattr(LocalUpdater, "update", probe)
    xla_before = {tid: os.getpriority(os.PRIO_PROCESS, tid) for tid in rc._xla_threads()}
    res, _ = run(table, update_latency=0.5, update_nice=7)
    assert len(res.local_updates) == 1
    assert seen["worker"] == min(19, main_nice + 7)
    if rc._PRIO["restore_ok"]:
        assert all(seen["xla"][tid] == min(19, n + 7) for tid, n in xla_before.items() if tid in seen["xla"])
        assert {tid: os.getpriority(os.PRIO_PROCESS, tid) for tid in xla_before} == xla_before
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_nice  # the control loop's own
    with pytest.raises(ValueError, match="update_nice"):
        ReachSetController(table, update_nice=25)
