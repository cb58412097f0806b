"""Regression tests for defects found by fuzzing (issue 16), one per item."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from reachmpc.control.lowlevel import cruise_lqr_gain
from reachmpc.mission.config import ConfigError
from reachmpc.mission.scenario import load_scenario
from reachmpc.sim.simulate import channel_config
from reachmpc.vehicle.discretize import linearize, zoh
from reachmpc.vehicle.model import LAUV, REMUS100


def _cruise(p, dt):
    x0 = np.array([0.0, 0.0, 0.0, p.u_cruise, 0.0, 0.0])
    return zoh(*linearize(x0, np.array([p.trim_thrust(p.u_cruise), 0.0]), p), dt)


@pytest.mark.parametrize("dt", [0.05, 0.5])
def test_cruise_gain_for_a_vehicle_without_linear_damping(dt):
    """REMUS 100 has no linear damping: its cruise linearisation conserves sway momentum
    (an uncontrollable mode at 1) and the plain DARE has no stabilising solution at T = 0.5."""
    D = _cruise(REMUS100, dt)
    K = cruise_lqr_gain(REMUS100, dt, (0.02, 0.2))
    rho = np.sort(np.abs(np.linalg.eigvals(D.Phi - D.Psi @ K)))
    assert np.all(np.isfinite(K))
    assert rho[-1] == pytest.approx(1.0, abs=1e-9)  # the conserved mode, untouched
    assert rho[-2] < 1.0  # every other mode stabilised
    # the conserved combination: left null vector of Phi - I and Psi
    w = np.array([0, 0, REMUS100.m11 * REMUS100.u_cruise, 0, REMUS100.m22, 0.0])
    np.testing.assert_allclose(w @ D.Psi, 0.0, atol=1e-12)
    np.testing.assert_allclose(w @ D.Phi, w, atol=1e-9)


def test_cruise_gain_of_a_damped_vehicle_is_the_plain_lqr():
    D = _cruise(LAUV, 0.5)
    Q, R = np.diag([1.0, 1.0, 10.0, 5.0, 1.0, 1.0]), np.diag([0.02, 0.2])
    P = solve_discrete_are(D.Phi, D.Psi, Q, R)
    K = np.linalg.solve(R + D.Psi.T @ P @ D.Psi, D.Psi.T @ P @ D.Phi)
    np.testing.assert_array_equal(cruise_lqr_gain(LAUV, 0.5, (0.02, 0.2)), K)


def test_mission_shorter_than_one_sampling_period_is_refused():
    with pytest.raises(ConfigError, match=r"duration.*sampling period"):
        load_scenario({"duration": 0.2, "mpc": {"T": 0.5}})
    assert load_scenario({"duration": 0.5, "mpc": {"T": 0.5}}).duration == 0.5


def test_channel_jitter_and_duplicates_from_the_scenario():
    sc = load_scenario({"channel": {"mode": "delay", "delay": 0.1, "jitter_std": 0.05, "duplicate_prob": 0.2}})
    cfg = channel_config(sc)
    assert cfg.jitter_std == 0.05 and cfg.duplicate_prob == 0.2
    for bad in ({"jitter_std": -1.0}, {"duplicate_prob": 1.5}):
        with pytest.raises(ConfigError, match=list(bad)[0]):
            load_scenario({"channel": bad})
