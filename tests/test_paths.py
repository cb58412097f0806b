"""Controllers usable outside simulate() (issue 14 item 8): any path as the reference, no fixed end,
the same grid tolerance and input checks in both MPCs, Decision.planned_state."""

import math

import numpy as np
import pytest

from reachmpc.control.interface import Setup
from reachmpc.lqmpc.controller import LQMPC
from reachmpc.mission.paths import (GRID_TOLERANCE, CallableReference, WaypointReference, lawnmower,
                                    sample_index, with_path)
from reachmpc.mission.reference import path_heading
from reachmpc.mission.scenario import load_scenario
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.precompute import run_precompute
from reachmpc.sim.metrics import metrics
from reachmpc.sim.simulate import simulate
from reachmpc.vehicle.model import rk4_step
from small_table import SMALL  # the shared small test table (tests/small_table.py)



@pytest.fixture(scope="module")
def table(tmp_path_factory):
    out = tmp_path_factory.mktemp("tables") / "small"
    run_precompute(load_config("precompute/default.toml", SMALL), out, progress=False, log=lambda *a: None)
    return OnlineTable.from_tables(out)


def test_waypoint_path_is_smooth_at_speed_with_the_turn_radius():
    wp = WaypointReference(((0, 0), (100, 0), (100, 80), (0, 150)), speed=1.2, turn_radius=15.0)
    t = np.linspace(-10.0, wp.length / 1.2 + 30.0, 40001)
    p, pd, pdd = wp.path(t)
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.linalg.norm(pd, axis=1), 1.2, rtol=1e-12)
    np.testing.assert_allclose((p[2:] - p[:-2]) / (2 * dt), pd[1:-1], atol=2e-3)  # pdot is p's derivative
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) <= 1.2 * dt * (1 + 1e-9)  # continuous
    _, rate = path_heading(pd, pdd)
    assert np.max(np.abs(rate)) == pytest.approx(1.2 / 15.0)  # arcs at the turn radius, no kinks
    # the 90 deg corner is cut by rho (sqrt 2 - 1): the path passes that far from the waypoint
    assert np.min(np.linalg.norm(p - (100.0, 0.0), axis=1)) == pytest.approx(15.0 * (math.sqrt(2) - 1), abs=1e-3)
    # no fixed end: on along the last leg's direction
    d = np.array([-100.0, 70.0]) / math.hypot(100.0, 70.0)
    np.testing.assert_allclose(p[-1], np.array([0.0, 150.0]) + 30.0 * 1.2 * d, atol=1e-9)
    with pytest.raises(ValueError, match="too short"):
        WaypointReference(((0, 0), (10, 0), (10, 10)), turn_radius=20.0).pieces


def test_lawnmower_legs_and_callable_reference():
    lm = lawnmower(origin=(5.0, 5.0), heading=0.0, leg_length=100.0, spacing=30.0, legs=3)
    w = np.array(lm.waypoints)
    np.testing.assert_allclose(w[:, 1], [5, 5, 35, 35, 65, 65])  # legs 30 m apart, to starboard (east)
    assert lm.turn_radius == 15.0 and lm.length == pytest.approx(3 * 100 - 4 * 15 + 2 * math.pi * 15)
    omega, R = 0.01, 100.0
    circ = CallableReference(lambda t: R * np.stack([np.sin(omega * t), 1 - np.cos(omega * t)], -1))
    t = np.linspace(0, 300, 7)
    p, pd, pdd = circ.path(t)
    np.testing.assert_allclose(pd, R * omega * np.stack([np.cos(omega * t), np.sin(omega * t)], -1), atol=1e-6)
    np.testing.assert_allclose(pdd, R * omega**2 * np.stack([-np.sin(omega * t), np.cos(omega * t)], -1), atol=1e-6)


def test_lq_mpc_follows_a_lawnmower_past_the_mission_duration():
    sc = load_scenario(None).with_(duration=60.0)
    psc = with_path(sc, lawnmower(leg_length=40.0, spacing=30.0, legs=2))
    res = simulate(psc, [LQMPC(), LQMPC()])  # through the survey's first U-turn
    assert metrics(res)["TM"] < 10.0 and np.all(np.isfinite(res.x))
    err = np.linalg.norm(res.x[-200:, :, :2] - res.x_ref[-200:, :, :2], axis=-1)
    assert err.max() < 1.0
    c = LQMPC()
    c.reset(Setup.for_vehicle(sc.with_(duration=10.0), 0))
    x = sc.initial_states()[0]
    for t in (0.0, 11.0, 40.0):  # 1 s and 30 s past the end: the reference is extended
        x_ref, _ = sc.reference_states(t)
        d = c.step(t, list(x_ref[0]), [])
        assert np.all(np.isfinite(d.tau)) and d.planned_state.shape == (6,)


def test_planned_state_is_the_plans_state_one_period_ahead():
    """Open loop on the LQ MPC's own linear model: applying its first input for T from the state
    lands near planned_state (the ZOH model and (2.1) agree to a few cm over one period)."""
    sc = load_scenario(None)
    c = LQMPC(inner_gain=False)
    c.reset(Setup.for_vehicle(sc, 0))
    x = sc.initial_states()[0]
    d = c.step(0.0, x, [])
    y = x.copy()
    for _ in range(sc.substeps):
        y = rk4_step(y, d.tau, sc.dt, sc.params)
    np.testing.assert_allclose(d.planned_state[:2], y[:2], atol=0.05)


def test_both_mpcs_accept_the_same_times_and_states(table):
    sc = load_scenario({"duration": 5.0, "reference": {"kind": "line"},
                        "formation": {"offsets": [[0.0, 0.0]], "edges": []}, "channel": {"mode": "none"}})
    x_ref, _ = sc.reference_states(0.0)
    x = x_ref[0] + np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    T = sc.mpc.T
    for ctrl in (LQMPC(), ReachSetController(table)):
        ctrl.reset(Setup.for_vehicle(sc, 0))
        d_arr = ctrl.step(0.0, x, [])
        ctrl.reset(Setup.for_vehicle(sc, 0))
        d_list = ctrl.step(0.0 + 0.5 * GRID_TOLERANCE * T, list(x), [])  # a list, a hair off the grid
        np.testing.assert_array_equal(d_arr.tau, d_list.tau)
        assert d_arr.planned_state is not None
        # the reach-set endpoint is (2.1) over T under the chosen inputs: ahead of x along the line
        assert 0.2 < d_arr.planned_state[0] - x[0] < 1.0
        for t, state, msg in ((0.3 * T, x, "not on the sampling grid"), (-T, x, "before the mission start"),
                              (T, x[:4], "6 numbers"), (T, "x", "6 numbers"), ("now", x, "number of seconds")):
            with pytest.raises(ValueError, match=msg):
                ctrl.step(t, state, [])
        d = ctrl.step(25.0 + 5.0, x_ref[0] + [30.0, 0, 0, 0, 0, 0], [])  # 25 s past the end
        assert np.all(np.isfinite(d.tau))
    assert sample_index(3 * T + 1e-12, T) == 3
