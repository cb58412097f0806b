"""The argmin moved to the vertex of its grid neighbours' parabolas (ReachSetController(interpolate=True),
docs/design.md 10.9): exact on a separable quadratic, inside the box and the neighbours' interval."""

import numpy as np
import pytest

from reachmpc.mission.scenario import load_scenario
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.refine import grid_vertex, input_grid_neighbours
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.sim.simulate import simulate
from small_table import build_small_table


def _grid():
    u = np.array([0.0, 1.5, 2.0, 2.6, 3.5, 6.0])  # non-uniform on purpose
    r = np.array([-4.4, -1.0, -0.3, 0.0, 0.4, 1.3, 4.4])
    c = np.array([[a, b] for a in u for b in r])
    return u, r, c[:, None, :]


def test_grid_neighbours_are_the_nearest_along_each_axis():
    u, r, controls = _grid()
    nb = input_grid_neighbours(controls)
    c = controls[:, 0]
    for k, (ul, uh, rl, rh) in enumerate(nb):
        iu, ir = np.flatnonzero(u == c[k, 0])[0], np.flatnonzero(r == c[k, 1])[0]
        assert (ul < 0) == (iu == 0) and (uh < 0) == (iu == len(u) - 1)
        assert (rl < 0) == (ir == 0) and (rh < 0) == (ir == len(r) - 1)
        if ul >= 0:
            assert c[ul, 1] == c[k, 1] and c[ul, 0] == u[iu - 1]
        if rh >= 0:
            assert c[rh, 0] == c[k, 0] and c[rh, 1] == r[ir + 1]


def test_vertex_is_exact_on_a_separable_quadratic_and_moves_the_endpoint_linearly():
    u, r, controls = _grid()
    c = controls[:, 0]
    nb = input_grid_neighbours(controls)
    star = np.array([2.3, 0.17])
    J = 3.0 * (c[:, 0] - star[0]) ** 2 + 7.0 * (c[:, 1] - star[1]) ** 2
    world = np.zeros((len(c), 6))
    world[:, 0], world[:, 1] = 2.0 * c[:, 0], -0.5 * c[:, 1]  # endpoints linear in the input
    k = int(np.argmin(J))
    tau, end = grid_vertex(nb[k], c, J, world, k)
    np.testing.assert_allclose(tau[0], star, atol=1e-12)
    np.testing.assert_allclose(end[:2], [2.0 * star[0], -0.5 * star[1]], atol=1e-12)
    J2 = J.copy()
    J2[nb[k][0]] = np.inf  # a rejected neighbour: no move
    assert grid_vertex(nb[k], c, J2, world, k) is None


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def test_interpolated_inputs_stay_in_the_box_and_between_candidates(table):
    sc = load_scenario({"duration": 20.0, "reference": {"kind": "sine", "speed": 1.0},
                        "formation": {"offsets": [[0.0, -5.0]], "edges": []}, "channel": {"mode": "none"},
                        "initial_error": [0.0, 2.0, 0.0]})
    c = ReachSetController(table, interpolate=True)
    res = simulate(sc, [c])
    p = sc.params
    taus = res.tau[::sc.substeps, 0]
    assert np.all(np.isfinite(taus))
    assert np.all(taus >= p.tau_lb - 1e-9) and np.all(taus <= p.tau_ub + 1e-9)
    cand = table.controls[:, 0]
    off_grid = [t for t in taus if not np.any(np.all(np.abs(cand - t) < 1e-9, axis=1))]
    assert len(off_grid) > len(taus) // 2  # it does move the inputs off the candidate grid
