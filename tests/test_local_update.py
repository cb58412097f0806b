"""Obstacle local value update (reachmpc.reachset.local_update; docs/local_update.md).

A small kinematic 3-state table (31 x 31 x 16, 1 m cells, the triangle scenario's LAUV, Q, R,
discount 0.1 1/s) is solved once per module; the slot moves along +x at 1 m/s; the obstacle is a
4 x 4 m box grown by 1 m that reaches the slot after 5 s.
"""

import dataclasses

import numpy as np
import pytest
import shapely

from reachmpc import hjb
from reachmpc.reachset.geometry import scenario_slot_pose, signed_distance
from reachmpc.reachset.local_update import LocalUpdater, RegionError
from reachmpc.mission.scenario import load_scenario, scenario_path
from small_table import triangle_local_updater

SETTINGS = hjb.SolverSettings(scheme="eno2", rk_order=2)
DISCOUNT = 0.1


def line_pose(tau):
    tau = np.asarray(tau, float)
    return np.stack([tau, np.zeros_like(tau)], -1), np.zeros_like(tau)


def box(x0, y0, x1, y1, grow=1.0):
    return shapely.box(x0, y0, x1, y1).buffer(grow, quad_segs=4)


@pytest.fixture(scope="module")
def setup():
    return triangle_local_updater("report")


@pytest.fixture(scope="module")
def pair(setup):
    *_, up = setup
    obs = box(6, -2, 10, 2)
    return obs, up.update(obs, line_pose, 0.0, np.zeros(3)), up.full_resolve(obs, line_pose, 0.0, np.zeros(3))


def test_window_and_horizon(setup, pair):
    _, _, grid, V, up = setup
    obs, lv, _ = pair
    assert up.sub_shape == (19, 19, 16) and lv.grid == up.sub_grid
    assert lv.grid.lo[0] == pytest.approx(-9.0) and lv.grid.hi[1] == pytest.approx(9.0)
    # front of the grown obstacle (x = 11) must be 6 m (the region's rear interior edge) behind the slot
    assert lv.stats["horizon_s"] == pytest.approx(18.0)
    # chunk="auto": the time the obstacle takes to cross one 1 m cell at the slot's 1 m/s
    assert up.chunk == pytest.approx(1.0)
    assert lv.stats["chunks"] == 18 and len(lv.times) == 19
    assert lv.report["fits"] and lv.report["e0_inside"] and lv.report["touches"]
    assert lv.stats["region_fraction"] == pytest.approx(19 * 19 / 31 / 31)


def test_local_matches_full_resolve(setup, pair):
    """Inside the region, away from the held layer and outside the obstacle footprint (+1 cell),
    the local update agrees with a re-solve on the whole table grid."""
    _, _, grid, V, up = setup
    obs, lv, fv = pair
    # at the update time t0 (what the controller uses first): within 8 % of the V range; at the
    # current error e0 = 0 (all headings): within 2 %; mean over the window's time and interior: 2 %
    A, Vw, _ = _agrees_with_full(up, lv, fv, obs, V, (9, 9))
    # the terminal slice is the old table on both
    np.testing.assert_array_equal(A[-1], Vw)


def test_second_obstacle_compiles_nothing(setup):
    *_, up = setup
    n = hjb.compiled_count()
    lv = up.update(box(4, 1, 7, 4), line_pose, 3.0, np.array([0.5, -0.5, 0.1]))
    fv = up.full_resolve(shapely.Polygon([(8, -3), (12, 0), (8, 3)]).buffer(0.5), line_pose, 1.0)
    assert hjb.compiled_count() == n
    assert lv.stats["chunks"] >= 1 and fv.stats["grid"] == "full"


def test_value_raised_in_footprint_unchanged_elsewhere(setup, pair):
    _, _, grid, V, up = setup
    obs, lv, _ = pair
    Vw = V[up.window].astype(float)
    A = lv.values.astype(float)
    rng = float(Vw.max() - Vw.min())
    # an obstacle only adds cost (up to the stationarity residual of the table)
    assert (A - Vw).min() > -0.01 * rng
    # inside the slot-frame footprint at t0 (obstacle at e_along 5..9 of the window, |e_cross| <= 3)
    cv = up.sub_grid.coordinate_vectors
    ia = np.flatnonzero((cv[0] > 6) & (cv[0] < 8))
    ic = np.flatnonzero(np.abs(cv[1]) < 1.5)
    blk = np.ix_(ia, ic, np.arange(16))
    assert np.all(A[0][blk] >= up.constraint_scale * 0.99 - 1e-3)
    assert np.all(A[0][blk] > Vw[blk] + 0.5 * rng)
    # after the horizon: the table itself; just before it (obstacle behind the slot): ahead of the
    # slot nothing changes
    np.testing.assert_array_equal(A[-1], Vw)
    ahead = cv[0] >= 3.0  # >= 8 m ahead of the obstacle
    assert np.abs(A[-2][ahead] - Vw[ahead]).max() < 0.01 * rng
    # interpolation: the table at the nodes, linear in time, and the blend with the table
    z = np.array([[0.0, 0.0, 0.0], [2.0, -3.0, 0.5]])
    k = 3
    table = lambda p: hjb.interpolate(grid, V, p)[0]
    assert np.allclose(lv.value(lv.times[k], z[:1]), A[k][9, 9, 8], rtol=1e-6)
    mid = lv.value(0.5 * (lv.times[k] + lv.times[k + 1]), z)
    assert np.allclose(mid, 0.5 * (lv.value(lv.times[k], z) + lv.value(lv.times[k + 1], z)), rtol=1e-6)
    far = np.array([[12.0, 0.0, 0.0]])
    assert not lv.inside(far)[0] and lv.inside(z).all()
    assert lv.evaluate(lv.t_end + 1.0, z, table) == pytest.approx(table(z))
    assert lv.evaluate(1.0, far, table) == pytest.approx(table(far))
    # an obstacle far to the side never enters the region: no solve, the old V
    side = up.update(box(5, 40, 9, 44), line_pose, 0.0, np.zeros(3))
    assert not side.report["touches"] and side.stats["steps"] == 0
    np.testing.assert_array_equal(side.values[0], Vw)


def test_overflow_policies(setup):
    sc, problem, grid, V, up = setup
    wide = box(6, -7, 10, 7)  # spans e_cross +-8 m: the paths around it leave the region
    lv = up.update(wide, line_pose, 0.0, np.zeros(3))
    assert not lv.report["fits"] and not lv.report["lateral_fits"] and lv.stats["grid"] == "sub"
    strict = LocalUpdater(problem, grid, V, discount=DISCOUNT, sub_shape=(19, 19, None), settings=SETTINGS,
                          dynamics=up.dynamics, on_overflow="raise")
    with pytest.raises(RegionError, match="e_cross"):
        strict.update(wide, line_pose, 0.0, np.zeros(3))
    with pytest.raises(RegionError, match="e0"):
        strict.update(box(6, -2, 10, 2), line_pose, 0.0, np.array([8.0, 0.0, 0.0]))


def test_bad_input(setup):
    *_, up = setup
    obs = box(6, -2, 10, 2)
    with pytest.raises(ValueError, match="obstacle: empty"):
        up.update(shapely.Polygon(), line_pose, 0.0, np.zeros(3))
    with pytest.raises(ValueError, match="obstacle: expected"):
        up.update([(0, 0), (1, 0), (1, 1)], line_pose, 0.0, np.zeros(3))
    with pytest.raises(ValueError, match="e0: contains NaN"):
        up.update(obs, line_pose, 0.0, np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match=r"e0: expected"):
        up.update(obs, line_pose, 0.0, np.zeros(2))
    with pytest.raises(ValueError, match="t0"):
        up.update(obs, line_pose, float("inf"), np.zeros(3))
    with pytest.raises(ValueError, match="slot_pose: returned non-finite"):
        up.update(obs, lambda t: (np.array([np.nan, 0.0]), 0.0), 0.0, np.zeros(3))
    with pytest.raises(ValueError, match="sub_shape"):
        LocalUpdater(up.problem, up.grid, up.V, discount=DISCOUNT, sub_shape=(7, 7, None), dynamics=up.dynamics)
    with pytest.raises(ValueError, match="discount"):
        LocalUpdater(up.problem, up.grid, up.V, discount=float("nan"), dynamics=up.dynamics)


def test_signed_distance_and_scenario_pose():
    poly = shapely.box(0, 0, 2, 2)
    pts = np.array([[1.0, 1.0], [3.0, 1.0], [1.0, 0.5], [10.0, 10.0]])
    sd = signed_distance(poly, pts)
    assert sd[:3] == pytest.approx([-1.0, 1.0, -0.5])
    assert 0 < sd[3] <= np.hypot(8, 8) + 1e-12
    sc = load_scenario(scenario_path("triangle_obstacle"))
    p, psi = scenario_slot_pose(sc, 0)(np.array([0.0, 40.0]))
    assert p[1] == pytest.approx([45.77, 0.0]) and psi == pytest.approx([0.0, 0.0])


def _agrees_with_full(up, lv, fv, obs, V, e_node):
    """``lv`` (a window's update) against the whole-grid re-solve ``fv`` over the same
    horizon, with test_local_matches_full_resolve's bounds (``e_node``: the window's node of
    ``e = 0`` in the position axes). Returns the window's values, the old V on it and its range."""
    A, B = lv.values.astype(float), fv.values[(slice(None),) + lv.window].astype(float)
    Vw = V[lv.window]
    rng = float(Vw.max() - Vw.min())
    C, _ = up._constraints(lv.grid, obs, line_pose, 0.0, lv.stats["horizon_s"], lv.stats["chunks"], np.float64)
    band = np.concatenate([C > -1.0, np.zeros((1,) + C.shape[1:], bool)])
    inner = np.zeros(A.shape[1:], bool)
    inner[lv.interior] = True
    d = np.abs(A - B)
    assert d[0][inner & ~band[0]].max() < 0.08 * rng
    assert d[0][e_node + (slice(None),)].max() < 0.02 * rng
    assert np.mean([d[k][inner & ~band[k]].mean() for k in range(len(lv.times))]) < 0.02 * rng
    return A, Vw, rng


def test_obstacle_beside_the_slot_uses_a_side_window(setup):
    """An obstacle passing beside the slot (e_cross 2..6.5 m) does not fit the centred window
    laterally; the side window of the same shape shifted 4 nodes across takes it (compiled at
    warmup: nothing compiles), and agrees with the re-solve on the whole grid as the centred window
    does (test_local_matches_full_resolve's bounds)."""
    _, _, grid, V, up = setup
    obs = box(6, 3, 10, 5.5)
    n = hjb.compiled_count()
    lv = up.update(obs, line_pose, 0.0, np.zeros(3))
    assert hjb.compiled_count() == n
    assert lv.stats["grid"] == "side+" and lv.report["window"] == "side+" and lv.report["fits"]
    assert any("e_cross" in r for r in lv.report["centre_reasons"])
    assert lv.grid.shape == up.sub_grid.shape and lv.grid.lo[1] == pytest.approx(-5.0)
    fv = up.full_resolve(obs, line_pose, 0.0, np.zeros(3))
    A, Vw, rng = _agrees_with_full(up, lv, fv, obs, V, (9, 5))  # e = 0: e_cross node 5 of [-5, 13]
    # the obstacle raised V in its footprint (e_along 6..10, e_cross 3..5.5 at t0)
    cv = lv.grid.coordinate_vectors
    blk = np.ix_(np.flatnonzero((cv[0] > 6.5) & (cv[0] < 9.5)), np.flatnonzero((cv[1] > 3.5) & (cv[1] < 5)),
                 np.arange(16))
    assert np.all(A[0][blk] > Vw[blk] + 0.5 * rng)
    # without side windows the same obstacle does not fit (reported, centred window)
    plain = LocalUpdater(up.problem, grid, V, discount=DISCOUNT, sub_shape=(19, 19, None), settings=SETTINGS,
                         dynamics=up.dynamics, on_overflow="raise", side_shift=0)
    with pytest.raises(RegionError, match="e_cross"):
        plain.update(obs, line_pose, 0.0, np.zeros(3))
    with pytest.raises(ValueError, match="side_shift"):
        LocalUpdater(up.problem, grid, V, discount=DISCOUNT, dynamics=up.dynamics, side_shift=-1)


def test_obstacle_on_the_slot_path_uses_the_rear_window(setup):
    """An obstacle the slot itself runs into: the centred window extended back along the path (a
    sixth of its nodes: 3 m here; the front edge the centred one's), so a vehicle that falls behind
    its slot while it detours stays inside the updated region (docs/design.md sec. 10.16-10.17);
    its horizon runs until the obstacle is behind the rear window's region; it agrees with the
    re-solve on the whole grid as the centred window does. An error ahead of the slot keeps the
    rear window (its front is the centred one's); an obstacle beside the path keeps the windows as
    before."""
    sc, problem, grid, V, up0 = setup
    up = LocalUpdater(problem, grid, V, discount=DISCOUNT, sub_shape=(19, 19, None), settings=SETTINGS,
                      dynamics=up0.dynamics, on_overflow="report")
    up.warmup(full=False)
    obs = box(6, -2, 10, 2)
    lv = up.update(obs, line_pose, 0.0, np.zeros(3))
    assert lv.stats["grid"] == "rear" and lv.report["window"] == "rear" and lv.report["blocks_slot"]
    assert lv.report["fits"] and lv.grid.shape == (22,) + up.sub_grid.shape[1:]
    assert lv.grid.lo[0] == pytest.approx(-12.0) and lv.grid.hi[0] == pytest.approx(up.sub_grid.hi[0]) == 9.0
    # the grown obstacle's front (x = 11) more than 9 m (the rear interior edge) behind the slot:
    # after 20 s, sampled every 0.25 s, in whole 1 s chunks (the centred window: 18 s)
    assert lv.stats["horizon_s"] == pytest.approx(21.0)
    fv = up.full_resolve(obs, line_pose, 0.0, np.zeros(3))  # the reference: the same 21 s, whole grid
    assert fv.stats["horizon_s"] == pytest.approx(21.0)
    _agrees_with_full(up, lv, fv, obs, V, (12, 9))  # e = 0: e_along node 12 of the window [-12, 9]
    # the vehicle 8 m behind its slot: inside the rear window's interior, outside the centred one's
    assert lv.inside(np.array([[-8.0, 0.0, 0.0]]))[0] and not up0.update(obs, line_pose, 0.0).inside(
        np.array([[-8.0, 0.0, 0.0]]))[0]
    # a vehicle 5 m ahead of its slot: inside the rear window's interior (<= 6 m, as the centred one)
    ahead = up.update(obs, line_pose, 0.0, np.array([5.0, 0.0, 0.0]))
    assert ahead.stats["grid"] == "rear" and ahead.stats["horizon_s"] == pytest.approx(21.0)
    # 7 m ahead: outside both interiors; on_overflow="report" updates the centred window, unfit
    far = up.update(obs, line_pose, 0.0, np.array([7.0, 0.0, 0.0]))
    assert far.stats["grid"] == "sub" and not far.report["fits"]
    # beside the path the slot never enters the obstacle: the side window, as without a rear window
    side = up.update(box(6, 3, 10, 5.5), line_pose, 0.0, np.zeros(3))
    assert side.stats["grid"] == "side+" and not up.blocks_slot(
        box(6, 3, 10, 5.5), *up._horizon(box(6, 3, 10, 5.5), (line_pose,), 0.0)[2:], 30.0, 0.0)
    with pytest.raises(ValueError, match="rear_shift"):
        LocalUpdater(problem, grid, V, discount=DISCOUNT, dynamics=up0.dynamics, rear_shift=-1)


def test_chunk_is_the_time_to_cross_one_cell(setup):
    """``chunk="auto"`` (docs/design.md 10.28): ``min(2 s, dx / U_s)``, the time the obstacle takes
    to cross one position cell in the slot frame, so a chunk's swept footprint is at most one cell
    longer than the obstacle; a given chunk is kept; a bad one is refused in one line."""
    sc, problem, grid, V, up0 = setup
    dx = min(grid.spacings[0], grid.spacings[1])
    assert up0.chunk == pytest.approx(min(2.0, dx / problem.U_s))
    fast = dataclasses.replace(problem, U_s=4.0 * problem.U_s)  # four cells a second: a quarter
    assert LocalUpdater(fast, grid, V, discount=DISCOUNT, dynamics=up0.dynamics).chunk == pytest.approx(dx / fast.U_s)
    slow = dataclasses.replace(problem, U_s=0.1 * problem.U_s)  # capped at 2 s
    assert LocalUpdater(slow, grid, V, discount=DISCOUNT, dynamics=up0.dynamics).chunk == pytest.approx(2.0)
    assert LocalUpdater(problem, grid, V, discount=DISCOUNT, dynamics=up0.dynamics, chunk=2.0).chunk == 2.0
    # the swept footprint of one chunk: the obstacle (4 m long, grown 1 m) lengthened by U_s chunk
    obs = box(6, -2, 10, 2)
    H, _, taus, *_ = up0._horizon(obs, (line_pose,), 0.0)
    C, _ = up0._constraints(up0.sub_grid, obs, (line_pose,), 0.0, H, int(round(H / up0.chunk)), np.float64)
    e_along = up0.sub_grid.coordinate_vectors[0]
    inside = C[0][:, up0.sub_grid.shape[1] // 2, 0] > 0  # e_cross = 0, the first chunk
    span = e_along[inside].max() - e_along[inside].min() if inside.any() else 0.0
    assert span <= 6.0 + problem.U_s * up0.chunk + dx + 1e-9
    for bad in ("fast", -1.0, float("nan")):
        with pytest.raises(ValueError, match="chunk: must be a finite number > 0 or 'auto'"):
            LocalUpdater(problem, grid, V, discount=DISCOUNT, dynamics=up0.dynamics, chunk=bad)
