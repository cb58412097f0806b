"""The rollout beside the control loop (docs/design.md 10.26, ``ReachSetController(rollout_beside=
True)``): a job made at the step at ``t`` from the planned state is flown one period ahead and its
advice applied at ``t + T``. In simulated time (the simulator's ``wait_background``) it is the same
closed loop as the job run inline, in a thread the same as either, and a step never waits for it;
the advice is the least corrected cost over the flown candidates; the guard drops it where the
state the step sees is not the one it was flown from."""

import time

import numpy as np
import pytest

from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.rollout import Rollout
from reachmpc.sim.simulate import simulate
from small_table import build_small_table

RO = dict(rollout=4, rollout_periods=3, rollout_beyond=0.0, rollout_beside=True)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def _scenario(duration=3.0):
    return load_scenario(scenario_path("side_by_side")).with_(duration=duration)


def _pair(table, duration=3.0, **kw):
    sc = _scenario(duration)
    ctrls = [ReachSetController(table, **kw) for _ in range(2)]
    return sc, simulate(sc, ctrls, seed=0), ctrls


def _advised(res):
    return [inf["rollout"] for row in res.infos[1:] for inf in row if inf.get("rollout", {}).get("beside")]


def test_simulated_time_is_the_inline_job(table):
    """The simulator runs each job in wait_background before the step it is for; with
    background_updates off the job runs inline at the end of the step that made it: the same
    inputs, so the same closed loop bit for bit. Advice reaches the steps after the first and
    changes some of them (the transient of the pair), and none is late."""
    _, sim, cs = _pair(table, **RO, rollout_budget=None)
    _, inl, ci = _pair(table, **RO, rollout_budget=None, background_updates=False)
    np.testing.assert_array_equal(sim.x, inl.x)
    adv = _advised(sim)
    assert adv and any(a["applied"] for a in adv)
    assert all(c.rollout_late == 0 and c.rollout_failed == 0 for c in cs + ci)
    # the first step has no step before it to start a job: it runs the rollout inline
    assert all("rollout" in inf and "beside" not in inf["rollout"] for inf in sim.infos[0])
    # and the advice does change the closed loop: the inline rollout's, one period later
    _, plain, _ = _pair(table)
    assert not np.array_equal(sim.x, plain.x)


def test_the_advice_is_the_least_corrected_cost():
    """Rollout.apply: the flown candidate of least J + correction among the finite totals, the
    step's own choice where none is finite."""
    adv = {"top": np.array([3, 0, 5]), "corr": np.array([0.5, 2.0, -1.0])}
    J = np.array([1.0, 0.2, 9.0, 0.4, 9.0, 2.0])
    assert Rollout.apply(adv, J, 1) == 3  # totals 0.9, 3.0, 1.0
    J[3] = np.inf
    assert Rollout.apply(adv, J, 1) == 5  # 3.0 against 1.0
    J[[0, 5]] = np.inf
    assert Rollout.apply(adv, J, 1) == 1


def _drive(table, wait, steps=6, **kw):
    """The pair stepped by hand as on a vehicle (no wait_background): ``wait`` True waits for
    each vehicle's job before its next step (a vehicle whose period leaves the job time), False
    steps at once. Each step's message is delivered at the next step; each vehicle flies its plan
    exactly (its next state is the planned one). Returns the controllers and, per step,
    ``(tau, info, step wall s)``."""
    from reachmpc.control.interface import Setup
    from reachmpc.sim.channel import Message

    sc = _scenario(steps * 0.5)
    cs = [ReachSetController(table, **{**RO, "rollout_budget": None, **kw}) for _ in range(2)]
    for i, c in enumerate(cs):
        c.reset(Setup.for_vehicle(sc, i))
    x = [np.array(v, float) for v in sc.initial_states()]
    inbox, out = [[], []], []
    for m in range(steps):
        t = m * sc.mpc.T
        sent = [[], []]
        for i, c in enumerate(cs):
            if wait and c._ro_job is not None and c._ro_job.future is not None:
                c._ro_job.future.result()
            t0 = time.perf_counter()
            d = c.decide(t, x[i], inbox[i], ())
            out.append((d.tau.copy(), d.info, time.perf_counter() - t0))
            if d.message is not None:
                sent[1 - i].append(Message(sender=i, receiver=1 - i, send_time=t, payload=d.message,
                                           size_bytes=0, arrival_time=t))
            x[i] = d.planned_state
        inbox = sent
    return cs, out


def test_a_thread_gives_the_same_advice_and_never_blocks_a_step(table):
    """On a vehicle (no simulator) the job runs in the controller's rollout thread: waited for,
    the commands are those of the job run inline, step by step; not waited for, a step that finds
    its job unfinished goes on without it (counted late), in far less time than a job takes."""
    cw, got = _drive(table, wait=True)
    assert all(c._ro_worker is not None and c.rollout_late == 0 for c in cw)
    _, ref = _drive(table, wait=False, background_updates=False)
    np.testing.assert_array_equal(np.array([o[0] for o in got]), np.array([o[0] for o in ref]))
    assert any(inf.get("rollout", {}).get("applied") for _, inf, _ in got)
    # long jobs (24 periods, 8 candidates): the steps that find theirs unfinished do not wait for
    # it (they may wait for the GIL the job's Python holds, a few ms at most)
    cl, late = _drive(table, wait=False, rollout=8, rollout_periods=24)
    assert sum(c.rollout_late for c in cl) > 0
    late_steps = [dt for _, inf, dt in late if inf.get("rollout", {}).get("late")]
    _, done = _drive(table, wait=True, steps=3, rollout=8, rollout_periods=24)
    jobs = [inf["rollout"]["wall_ms"] * 1e-3 for _, inf, _ in done if "wall_ms" in inf.get("rollout", {})]
    assert late_steps and jobs and max(late_steps) < 0.5 * min(jobs), (late_steps, jobs)


def test_the_guard_drops_advice_flown_from_another_state(table):
    """A step whose state differs from the planned state its job was flown from by more than
    rollout_guard velocity cells drops the advice (counted) and takes its own choice: here the
    surge speed two cells off the plan's."""
    from reachmpc.control.interface import Setup

    sc = _scenario(2.0)
    c = ReachSetController(table, **RO, rollout_budget=None, background_updates=False)
    c.reset(Setup.for_vehicle(sc, 0))
    d0 = c.decide(0.0, np.array(sc.initial_states()[0], float), [], ())
    assert c._ro_job is not None and c._ro_job.advice is not None
    x1 = d0.planned_state.copy()
    x1[3] += 2.0 * (c._vax[0][1] - c._vax[0][0])
    d1 = c.decide(0.5, x1, [], ())
    assert d1.info["rollout"] == {"beside": True, "discarded": True} and c.rollout_discarded == 1


def test_bad_options_fail_in_one_line(table):
    with pytest.raises(ValueError, match="rollout_beside"):
        ReachSetController(table, rollout_beside=1)
    with pytest.raises(ValueError, match="rollout_guard"):
        ReachSetController(table, rollout_guard=0.0)
