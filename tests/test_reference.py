"""Reference trajectories and formation slots."""

import numpy as np

from reachmpc.vehicle.model import LAUV, dynamics
from reachmpc.mission.reference import Formation, SineReference, slot_states


def test_sine_travels_along_track_at_nominal_speed():
    ref = SineReference(speed=1.0, amplitude=20.0, wavelength=200.0, heading=0.3)
    t = np.linspace(0, 200, 2001)
    p, pd, _ = ref.path(t)
    d = np.array([np.cos(0.3), np.sin(0.3)])
    assert np.allclose(pd @ d, 1.0)
    # analytic derivative matches finite differences of the path
    assert np.allclose(np.gradient(p, t, axis=0)[1:-1], pd[1:-1], atol=1e-3)


def test_slot_states_are_kinematically_consistent():
    ref = SineReference()
    t = np.linspace(0, 100, 10001)
    x, _ = slot_states(ref, (0.0, 5.0), t, LAUV)
    # position rate equals R(psi) [u, 0]
    vel = np.gradient(x[:, :2], t, axis=0)
    body = np.stack([x[:, 3] * np.cos(x[:, 2]), x[:, 3] * np.sin(x[:, 2])], -1)
    assert np.max(np.abs(vel[5:-5] - body[5:-5])) < 1e-3
    assert np.allclose(np.gradient(np.unwrap(x[:, 2]), t)[5:-5], x[5:-5, 5], atol=1e-4)


def test_feedforward_holds_straight_cruise():
    from reachmpc.mission.reference import LineReference

    x, tau = slot_states(LineReference(speed=1.2), (0.0, 0.0), np.array([5.0]), LAUV)
    assert np.allclose(dynamics(x, tau, LAUV)[..., 3:], 0.0, atol=1e-9)


def test_formations():
    tri = Formation.triangle(10.0)
    o = np.asarray(tri.offsets)
    dists = [np.linalg.norm(o[i] - o[j]) for i, j in tri.edges]
    assert np.allclose(dists, 10.0)
    assert tri.neighbours(0) == [1, 2]
    line = Formation.line_abreast(10, neighbours=2)
    assert max(len(line.neighbours(i)) for i in range(10)) == 4
    ref = SineReference()
    pair = Formation.side_by_side(10.0)
    d = pair.desired_offset(ref, 0, 1, np.array([0.0, 50.0]))
    assert np.allclose(np.linalg.norm(d, axis=-1), 10.0)


def test_slot_heading_is_the_reference_states_heading_on_and_off_the_sampling_grid():
    """Scenario.slot_heading (the message check's slot heading) reads one slot off the grid: it must
    give exactly reference_states' heading there, and the sampled reference's on the grid."""
    from reachmpc.mission.scenario import load_scenario, scenario_path

    for name in ("side_by_side", "survey_sharp", "formation5"):
        sc = load_scenario(scenario_path(name))
        times = list(np.random.default_rng(1).uniform(0.0, sc.duration, 25)) + [0.0, sc.mpc.T, 7 * sc.mpc.T]
        for t in times:
            xr, _ = sc.reference_states(float(t))
            for j in range(sc.form.n):
                assert sc.slot_heading(float(t), j) == float(xr[j, 2]), (name, t, j)
