"""The issue-9 missions where linearisation is poor (docs/design.md sec. 10.2): they load, they
stress what they claim to stress, and the lawnmower reference is kinematically consistent."""

import math

import numpy as np
import pytest

from reachmpc.mission.config import ConfigError
from reachmpc.mission.reference import slot_states
from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.mission.survey import LawnmowerReference
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.problems import steady_speed, steady_yaw_rate
from reachmpc.vehicle.frames import to_slot

MISSIONS = ("large_error", "survey_sharp", "saturation", "formation5")


@pytest.mark.parametrize("name", MISSIONS)
def test_missions_load_with_finite_references(name):
    sc = load_scenario(scenario_path(name))
    t, x, tau = sc.sampled_reference
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(tau))
    p = sc.params
    # the feed-forward stays within twice the actuator box on the sampling grid: no sample falls
    # within the finite-difference step of a turn-rate jump (which would give a huge spike)
    assert np.all(np.abs(tau[..., 1]) <= 2 * p.tau_r_max) and np.all(tau[..., 0] <= 2 * p.tau_u_max)


def test_large_error_is_many_metres_and_tens_of_degrees():
    sc = load_scenario(scenario_path("large_error"))
    e = to_slot(sc.initial_states()[:1], sc.reference_states(0.0)[0][0])[0]
    assert math.hypot(e[0], e[1]) >= 15.0 - 1e-9
    assert math.radians(60) <= abs(e[2]) <= math.radians(120)


def test_survey_turns_near_the_limits():
    sc = load_scenario(scenario_path("survey_sharp"))
    p = sc.params
    _, x, _ = sc.sampled_reference
    r_ss, u_max = steady_yaw_rate(p), steady_speed(p, p.tau_u_max)
    assert np.abs(x[..., 5]).max() >= 0.5 * r_ss  # slot turn rate >= half the fins' steady limit
    assert x[..., 3].max() >= 0.8 * u_max  # the outer slot near the thrust-limited speed
    assert x[..., 3].max() < u_max and x[..., 3].min() > 0  # but still feasible


def test_saturation_cruises_near_the_thrust_limit():
    sc = load_scenario(scenario_path("saturation"))
    p = sc.params
    assert p.trim_thrust(sc.reference.speed) >= 0.8 * p.tau_u_max
    # its own value table (a table serves one nominal speed): the config's scenario is this one
    cfg = load_config("precompute/saturation.toml")
    assert cfg.scenario == "saturation"


def test_formation5_has_more_than_three_vehicles_on_a_chain():
    sc = load_scenario(scenario_path("formation5"))
    assert sc.n == 5 and max(len(sc.form.neighbours(i)) for i in range(5)) == 2


def test_lawnmower_is_consistent():
    ref = LawnmowerReference(speed=1.2, leg=30.0, turn_radius=4.0)
    t = np.linspace(-5.0, 150.0, 31001)
    p, pd, pdd = ref.path(t)
    assert np.allclose(np.linalg.norm(pd, axis=-1), 1.2)  # constant path speed
    h = t[1] - t[0]
    fd = np.gradient(p, h, axis=0)
    assert np.max(np.abs(fd - pd)[1:-1]) < 1e-3  # pdot is the derivative of p
    psi = np.unwrap(np.arctan2(pd[:, 1], pd[:, 0]))
    rate = np.gradient(psi, h)
    kappa = (pd[:, 0] * pdd[:, 1] - pd[:, 1] * pdd[:, 0]) / 1.2**3
    smooth = np.abs(np.diff(kappa, prepend=kappa[0])) < 1e-9  # away from curvature jumps
    smooth &= np.roll(smooth, 1) & np.roll(smooth, -1)
    assert np.max(np.abs(rate - 1.2 * kappa)[smooth][1:-1]) < 1e-3  # pddot matches the heading rate
    assert set(np.round(np.abs(kappa), 9)) <= {0.0, 0.25}
    # one cycle later the pattern repeats shifted across by four turn radii (two lanes)
    period = (2 * 30.0 + 2 * math.pi * 4.0) / 1.2
    p2, _, _ = ref.path(t[:100] + period)
    assert np.allclose(p2 - p[:100], [0.0, 16.0])
    # t = 0 lies mid-leg, heading along the first leg
    assert np.allclose(ref.path(np.array(0.0))[0], [15.0, 0.0])


def test_lawnmower_slot_speeds_follow_the_turn_radius():
    """A slot ``c`` across the track runs the half-turn on radius ``rho - c`` at ``U (rho - c) / rho``."""
    from reachmpc.vehicle.model import get_params

    ref = LawnmowerReference(speed=1.0, leg=40.0, turn_radius=5.0)
    t_mid_turn = 20.0 + 0.5 * math.pi * 5.0  # t = 0 is 20 m into the 40 m leg
    for c in (-2.5, 2.5):
        x, _ = slot_states(ref, (0.0, c), np.array(t_mid_turn), get_params("LAUV"))
        assert x[3] == pytest.approx((5.0 - c) / 5.0, abs=1e-4)
        assert x[5] == pytest.approx(0.2, abs=1e-4)


def test_lawnmower_needs_its_geometry():
    with pytest.raises(ConfigError, match="reference.leg"):
        load_scenario({"reference": {"kind": "lawnmower", "turn_radius": 5.0}})


def test_stale_neighbour_prediction_relaxes_to_its_slot():
    """Dropouts (docs/design.md sec. 10.1 e): a prediction from data older than ``2 T`` is pulled
    toward the neighbour's slot at the value's discount rate; fresh data is left alone."""
    from types import SimpleNamespace

    from reachmpc.reachset.controller import ReachSetController

    c = ReachSetController.__new__(ReachSetController)
    c.relax_stale, c.T = True, 0.5
    c.table = SimpleNamespace(discount=0.1)
    c.x_ref = np.zeros((3, 2, 6))
    c.x_ref[1, 1, :2] = (10.0, 5.0)  # neighbour 1's slot at step 1
    pred = np.array([14.0, 2.0])
    assert np.allclose(c._relax(pred, 1, 1, 1.0), pred)  # age <= 2 T: unchanged
    errs = [np.linalg.norm(c._relax(pred, 1, 1, a) - (10.0, 5.0)) for a in (1.0, 6.0, 11.0, 101.0)]
    assert errs[1] == pytest.approx(5.0 * math.exp(-0.1 * 5.0))  # exp(-lambda (age - 2T))
    assert errs[0] > errs[1] > errs[2] > errs[3] and errs[3] < 1e-3
    c.relax_stale = False
    assert np.allclose(c._relax(pred, 1, 1, 101.0), pred)


def test_turn_rate_beyond_the_table_is_warned_beyond_the_vehicle_refused(tmp_path):
    """Issue 9 item 5: survey_sharp turns at 0.2 rad/s on a table built for 0.02: served online,
    warned once (naming the covering rebuild); a lawnmower whose inner slot turns faster than the
    vehicle's steady yaw rate r_ss is refused in one line."""
    from small_table import build_small_table
    from reachmpc.reachset.online_table import OnlineTable

    tb = OnlineTable.from_tables(build_small_table(tmp_path / "t"))
    sc = load_scenario(scenario_path("survey_sharp"))
    with pytest.warns(UserWarning, match=r"turns at up to 0.2 rad/s, above the omega_max .*--set solver.omega_max=0.2"):
        tb.check_scenario(sc)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tb.check_scenario(sc)  # once per table and rate
    r_ss = steady_yaw_rate(sc.params)
    from dataclasses import replace

    narrow = replace(sc.formation, offsets=((0.0, -0.3), (0.0, 0.3)))
    tight = sc.with_(reference=replace(sc.reference, turn_radius=0.8 / r_ss), formation=narrow)
    with pytest.raises(ConfigError, match=r"reference: a slot turns at up to .* faster than the LAUV's steady yaw rate"):
        tb.check_scenario(tight)


def test_speed_family_serves_a_faster_mission(tmp_path):
    """Issue 9 item 5: a table serves one slot speed; a family (here 1.0 and 1.4 m/s) serves the
    missions between, the step reading the set nearest the slot's speed. A 1.2 m/s line mission
    starting 2 m off converges to its slot; a 1.6 m/s one is refused naming the speeds and the
    rebuild; without the family the 1.2 m/s mission is refused as before."""
    from small_table import build_small_table
    from reachmpc.control.interface import Setup
    from reachmpc.reachset.controller import ReachSetController
    from reachmpc.reachset.online_table import OnlineTable
    from reachmpc.sim.simulate import simulate

    t10 = OnlineTable.from_tables(build_small_table(tmp_path / "u10"))
    t14 = OnlineTable.from_tables(build_small_table(tmp_path / "u14", **{"solver.speed": 1.4}))
    assert t14.U_s == pytest.approx(1.4) and t14.spec.U_s == pytest.approx(1.4)

    def line(speed):
        return load_scenario({"duration": 40.0, "reference": {"kind": "line", "speed": speed},
                              "formation": {"offsets": [[0.0, 0.0]], "edges": []}, "channel": {"mode": "none"},
                              "initial_error": [0.0, 2.0, 0.0]})

    sc = line(1.2)
    with pytest.raises(ConfigError, match="reference.speed"):
        ReachSetController(t10).reset(Setup.for_vehicle(sc, 0))
    c = ReachSetController(t10, speed_tables=(t14,))
    c.reset(Setup.for_vehicle(sc, 0))
    assert [U for U, _ in c.speed_groups] == [1.0, 1.4]
    res = simulate(sc, [c], seed=0)
    xr, _ = sc.reference_states(res.t[-40:])
    err = np.hypot(*(res.x[-40:, 0, :2] - xr[:, 0, :2]).T)
    assert err.max() < 0.3, err.max()
    c._speed_group(np.array([0, 0, 0, 1.3, 0, 0]))
    assert c._cur_tables[0] is t14
    with pytest.raises(ConfigError, match=r"serve slot speeds \[1.0, 1.4\] m/s, the scenario has 1.6.*--set solver.speed=1.6"):
        ReachSetController(t10, speed_tables=(t14,)).reset(Setup.for_vehicle(line(1.6), 0))
