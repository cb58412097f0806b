"""One-step reach polytopes of the full model (seed eq. 2.7), checked both ways."""

import numpy as np
import pytest

from reachmpc.vehicle.model import LAUV
from reachmpc.reachset.reach_sets import candidate_controls, compute_reach_sets, convex_hull, effort_cost, simulate_sequences

DELTA, SUB = 0.5, 5
AXES = (np.array([0.2, 1.0, 1.8]), np.array([-0.3, 0.0, 0.3]), np.array([-0.5, 0.0, 0.5]))
# Stated tolerance: endpoints of any admissible piecewise-constant control lie inside the
# 2-segment, 5x5-level polytope up to 1.5 % of its largest extent (worst measured: 1.1 % for
# 10-segment bang-bang sequences; the 2-segment family cannot switch at arbitrary times).
REL_TOL = 0.015


@pytest.fixture(scope="module")
def reach():
    return compute_reach_sets(LAUV, AXES, (LAUV.trim_thrust(1.0), 0.0), (0.02, 0.2), DELTA, SUB)


def test_candidates_cover_the_box_corners():
    c = candidate_controls(LAUV, 2, 5)
    assert c.shape == (625, 2, 2)
    for corner in [(0.0, -4.4), (12.0, -4.4), (0.0, 4.4), (12.0, 4.4)]:
        assert np.any(np.all(np.isclose(c, corner), axis=(1, 2)))
    assert c[..., 0].min() == LAUV.tau_u_min and c[..., 1].max() == LAUV.tau_r_max


def test_effort_is_the_exact_integral():
    c = np.array([[[4.8, 0.0], [4.8, 0.0]], [[12.0, 4.4], [0.0, 0.0]]])
    e = effort_cost(c, (4.8, 0.0), (0.02, 0.2), DELTA)
    assert e[0] == 0.0
    assert e[1] == pytest.approx(0.25 * (0.02 * 7.2**2 + 0.2 * 4.4**2) + 0.25 * 0.02 * 4.8**2)


def test_hull_of_a_box_is_the_box():
    pts = np.array(np.meshgrid([0, 2], [0, 1], [0, 3], indexing="ij")).reshape(3, -1).T.astype(float)
    h = convex_hull(np.vstack([pts, [[1.0, 0.5, 1.5]]]))
    assert len(h.b) == 6 and set(h.vertices) == set(range(8))
    assert h.violation(np.array([1.0, 0.5, 1.5])) == pytest.approx(-0.5)
    assert h.violation(np.array([2.5, 0.5, 1.5])) == pytest.approx(0.5)


@pytest.mark.parametrize("cell", [(0, 0, 0), (1, 1, 1), (2, 2, 2), (1, 0, 2), (2, 1, 0)])
def test_random_admissible_controls_land_inside(reach, cell):
    rng = np.random.default_rng(sum(cell))
    h = reach.hull(cell)
    x0 = np.zeros(6)
    x0[3:] = [a[i] for a, i in zip(AXES, cell)]
    extent = np.ptp(reach.endpoints[cell][:, :3], axis=0).max()
    n, S = 400, 10
    uniform = np.stack([rng.uniform(0, 12, (n, S)), rng.uniform(-4.4, 4.4, (n, S))], -1)
    bang = np.stack([rng.choice([0.0, 12.0], (n, S)), rng.choice([-4.4, 4.4], (n, S))], -1)
    for ctrl in (uniform, bang):
        ends = simulate_sequences(LAUV, x0, ctrl, DELTA, 1)
        assert h.violation(ends[:, :3]).max() <= REL_TOL * extent
    # and a control far outside the actuator box does leave the polytope (the test can fail)
    wild = np.tile([[40.0, 15.0]], (1, 2, 1))
    assert h.violation(simulate_sequences(LAUV, x0, wild, DELTA, SUB)[:, :3]).max() > REL_TOL * extent


def test_each_vertex_is_reached_by_its_stored_control(reach):
    for cell in [(0, 0, 0), (2, 2, 2), (1, 2, 0)]:
        h = reach.hull(cell)
        x0 = np.zeros(6)
        x0[3:] = [a[i] for a, i in zip(AXES, cell)]
        sim = simulate_sequences(LAUV, x0, reach.controls[h.vertices], DELTA, SUB)
        np.testing.assert_allclose(sim, reach.endpoints[cell][h.vertices], atol=1e-12)
        assert np.abs(h.violation(sim[:, :3])).max() < 1e-9  # on the boundary
        assert reach.effort[h.vertices].shape == (len(h.vertices),)


def test_padding_is_harmless(reach):
    F = reach.hull_A.shape[-2]
    for cell in np.ndindex(*reach.hull_nfacets.shape):
        nf = reach.hull_nfacets[cell]
        assert np.all(reach.hull_A[cell][nf:] == 0) and np.all(reach.hull_b[cell][nf:] == 0)
        assert nf <= F and np.all(reach.hull_vertices[cell][reach.hull_nvertices[cell]:] == -1)


def test_fine_candidates_near_trim_are_constant_and_inside_the_box():
    from reachmpc.vehicle.model import LAUV
    from reachmpc.reachset.reach_sets import candidate_controls

    trim = (LAUV.trim_thrust(1.0), 0.0)
    base = candidate_controls(LAUV, 2, 5)
    both = candidate_controls(LAUV, 2, 5, fine_u=(-0.3, 0.0, 0.3), fine_r=(-0.1, 0.0, 0.1), tau_trim=trim)
    fine = both[len(base):]
    assert np.array_equal(both[: len(base)], base)
    assert len(fine) == 9  # none of trim + offsets coincides with a 5 x 5 box node
    assert np.all(fine[:, 0] == fine[:, 1])  # constant over the step
    assert np.all(fine >= LAUV.tau_lb) and np.all(fine <= LAUV.tau_ub)
    assert np.any(np.all(np.isclose(fine[:, 0], trim), -1))
