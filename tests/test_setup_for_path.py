"""Issue 14 item 8, bullet by bullet, for both MPCs: a controller set up from a path alone
(``Setup.for_path``, no scenario file) in the caller's own loop (RK4 of (2.1), as a user's vehicle
simulator would), past any end, ``t`` within a tolerance of the grid, array-like states, and one
clear error for anything else."""

import array
import math

import numpy as np
import pytest
from small_table import build_small_table

from reachmpc.control.interface import ControllerInputError, Setup
from reachmpc.lqmpc.controller import LQMPC
from reachmpc.mission.paths import WaypointReference, lawnmower
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.vehicle.model import LAUV, REMUS100, rk4_step


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("forpath") / "small"))


def _controllers(table):
    return {"lqmpc": lambda: LQMPC(), "reachset": lambda: ReachSetController(table)}


PATHS = {
    "waypoints": [(0.0, 0.0), (60.0, 0.0), (60.0, 60.0)],  # a list of (north, east) points
    "callable": lambda t: np.stack([np.asarray(t, float), 0.1 * np.asarray(t, float)], -1),
    "sine": "sine",
    "line": "line",
    "lawnmower": lawnmower(leg_length=30.0, spacing=40.0, legs=2),  # U-turn from t = 30 s
}


@pytest.mark.parametrize("kind", list(PATHS))
def test_both_mpcs_follow_any_path_set_up_from_the_path_alone(table, kind):
    """The vehicle starts 2 m off the path; both MPCs bring it within 0.4 m of its reference and
    keep it there (the reference is (2.1)-consistent: slot_states of the path). Measured over the
    last 15 s, on the waypoints' corner (the largest): LQ MPC below 0.3 m, reach-set 0.34 m with the
    linear-regime core (0.29 m with the velocity-consistency read); elsewhere 0.05-0.07 m."""
    for name, make in _controllers(table).items():
        setup = Setup.for_path(PATHS[kind])
        sc = setup.scenario
        assert sc.n == 1 and setup.index == 0 and not setup.communicate
        c = make()
        c.reset(setup)
        xr, _ = sc.reference_states(0.0)
        x = xr[0] + np.array([0.0, 2.0, 0.0, 0.0, 0.0, 0.0])
        err = []
        for k in range(90):  # 45 s: through the lawnmower's U-turn and the waypoints' corner
            t = k * sc.mpc.T
            d = c.decide(t, x, strict=True)
            assert d.fallback is None and d.planned_state.shape == (6,)
            for _ in range(sc.substeps):
                x = rk4_step(x, d.tau, sc.dt, sc.params)
            xr, _ = sc.reference_states(t + sc.mpc.T)
            err.append(float(np.linalg.norm(x[:2] - xr[0, :2])))
        assert max(err[-30:]) < 0.4, (kind, name, max(err[-30:]))


def test_for_path_defaults_and_overrides():
    s = Setup.for_path("line")
    sc = s.scenario
    assert (sc.mpc.T, sc.mpc.horizon, sc.cost.Q, sc.cost.R) == (0.5, 20, (1.0, 1.0, 2.0), (0.02, 0.2))
    assert s.params == LAUV and sc.channel.mode == "none" and sc.obstacles == ()
    mine = LAUV.replace(name="my_auv", m=21.0)
    for p in (REMUS100, mine):
        assert Setup.for_path("line", params=p).params == p
    s = Setup.for_path([(0, 0), (100, 0)], T=0.33, N_p=7, Q=(2, 2, 1), R=[0.1, 0.1], speed=1.4)
    sc = s.scenario
    assert sc.mpc.T == 0.33 and sc.mpc.horizon == 7 and sc.substeps * sc.dt == pytest.approx(0.33)
    assert sc.cost.Q == (2.0, 2.0, 1.0) and sc.reference.speed == 1.4
    _, pd, _ = sc.ref.path(np.array([10.0]))
    assert np.linalg.norm(pd) == pytest.approx(1.4)  # waypoints travelled at the given speed
    wp = WaypointReference(((0, 0), (50, 0), (50, 50)), speed=0.8, turn_radius=10.0)
    assert Setup.for_path(wp).scenario.ref is wp and Setup.for_path(wp).scenario.reference.speed == 0.8


def test_both_mpcs_run_far_past_any_end(table):
    """No fixed end: steps at 1.5x and 20x the cached span give finite commands and a planned
    state within a metre of the reference one period ahead (the vehicle is on its reference)."""
    for name, make in _controllers(table).items():
        for path in ("sine", lawnmower(leg_length=40.0, spacing=40.0, legs=2)):
            setup = Setup.for_path(path)
            sc = setup.scenario
            for t in (1.5 * sc.duration, 20.0 * sc.duration):
                c = make()
                c.reset(setup)
                xr, _ = sc.reference_states(t)
                d = c.decide(t, xr[0], strict=True)
                assert d.fallback is None and np.all(np.isfinite(d.tau))
                ahead, _ = sc.reference_states(t + sc.mpc.T)
                assert np.linalg.norm(d.planned_state[:2] - ahead[0, :2]) < 1.0, (name, t)


def test_both_mpcs_take_t_near_the_grid_alike_and_refuse_it_off_the_grid(table):
    setup = Setup.for_path("sine")
    T = setup.scenario.mpc.T
    xr, _ = setup.scenario.reference_states(10 * T)
    x = xr[0] + np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    reasons = {}
    for name, make in _controllers(table).items():
        taus = []
        for t in (10 * T, 10 * T + 5e-4 * T, 10 * T - 5e-4 * T):  # within the boundary's 1e-3 T
            c = make()
            c.reset(setup)
            d = c.decide(t, x, strict=True)
            taus.append(d.tau)
        np.testing.assert_allclose(taus[1], taus[0], rtol=0, atol=1e-9)  # snapped onto the grid
        np.testing.assert_allclose(taus[2], taus[0], rtol=0, atol=1e-9)
        c = make()
        c.reset(setup)
        with pytest.raises(ControllerInputError, match="grid") as e:
            c.decide(10.3 * T, x, strict=True)
        assert "\n" not in str(e.value)
        c = make()
        c.reset(setup)
        reasons[name] = c.decide(10.3 * T, x).fallback  # not strict: the safe command, named
    assert reasons == {"lqmpc": "safe:off_grid", "reachset": "safe:off_grid"}


def test_both_mpcs_take_array_likes_and_refuse_anything_else_in_one_line(table):
    setup = Setup.for_path("line")
    xr, _ = setup.scenario.reference_states(0.0)
    x = xr[0] + np.array([0.0, 1.5, 0.1, 0.0, 0.0, 0.0])
    for name, make in _controllers(table).items():
        ref = None
        for state in (x, list(x), tuple(x), array.array("d", x), [int(v) if v == int(v) else v for v in x]):
            c = make()
            c.reset(setup)
            tau = c.decide(0.0, state, strict=True).tau
            ref = tau if ref is None else ref
            np.testing.assert_array_equal(tau, ref)
        for bad in ("x", {"x": 1.0}, list(x[:5]), [math.nan] * 6, None):
            c = make()
            c.reset(setup)
            with pytest.raises(ControllerInputError, match="state") as e:
                c.decide(0.0, bad, strict=True)
            assert "\n" not in str(e.value)
            assert c.decide(0.0, bad).fallback == "safe:invalid_state"  # not strict: the safe command
    for bad, field in ((42, "path"), ("circle", "sine"), ([1.0, 2.0, 3.0], "path"), ([[0, 0, 0]], "path")):
        with pytest.raises(ValueError, match=field):
            Setup.for_path(bad)
    with pytest.raises(ValueError, match="params"):
        Setup.for_path("line", params="LAUV")
