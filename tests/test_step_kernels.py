"""The compiled reach-set step (issue 10 item 2) against its reference implementations:
cell weights, the neighbour flow map, obstacle rejection (shapely), the local value increment
(LocalValue.evaluate) and the whole step with an obstacle in view."""

import numpy as np
import pytest
import shapely

from reachmpc import hjb
from reachmpc.control.interface import Setup
from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.kernels import blend_cells, cell_weights, reject_inside
from reachmpc.reachset.local_update import LocalValue
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.step_kernels import cell3, flow_steps, nearest_control, pack_obstacles
from reachmpc.vehicle.frames import body_to_world
from small_table import build_small_table


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def pair_controller(table, index=1, **kw):
    sc = load_scenario(scenario_path("side_by_side"))
    c = ReachSetController(table, **{"table_dtype": "float64", **kw})  # the reference's float64 arrays
    c.reset(Setup.for_vehicle(sc, index))
    return sc, c


def test_cell3_equals_cell_weights(table):
    rng = np.random.default_rng(0)
    ax = [np.asarray(a, float) for a in table.vel_axes]
    lo = np.array([a[0] for a in ax]) - 0.3
    hi = np.array([a[-1] for a in ax]) + 0.3
    idx, w = np.empty(8, np.int64), np.empty(8)
    shape = table.endpoints.shape[:3]
    for q in rng.uniform(lo, hi, size=(300, 3)):
        corners, wr, clamped = cell_weights(table.vel_axes, q)
        n, cl = cell3(*ax, *q, idx, w)
        assert n == len(corners) and bool(cl) == clamped
        np.testing.assert_array_equal(idx[:n], np.ravel_multi_index(tuple(np.array(corners).T), shape))
        np.testing.assert_array_equal(w[:n], wr)


def test_flow_steps_equals_table_lookup_and_pose_transform(table):
    """n steps of the compiled flow = n times (blend the cells' endpoints, body -> world)."""
    rng = np.random.default_rng(1)
    ends = np.ascontiguousarray(table.endpoints.reshape((-1,) + table.endpoints.shape[3:]).transpose(0, 2, 1))
    ax = [np.asarray(a, float) for a in table.vel_axes]
    K = table.controls.shape[0]
    out = np.empty(6)
    for _ in range(40):
        x = np.array([*rng.normal(scale=50.0, size=2), rng.uniform(-7, 7), rng.uniform(0.2, 1.8),
                      rng.normal(scale=0.1), rng.normal(scale=0.3)])
        k0, k1, n = int(rng.integers(K)), int(rng.integers(K)), int(rng.integers(0, 4))
        ref = x.copy()
        for s in range(n):
            corners, w, _ = cell_weights(table.vel_axes, ref[3:6])
            body = blend_cells(table.endpoints[..., k0 if s == 0 else k1, :], corners, w)
            ref = body_to_world(ref, body[None, :])[0]
        drift = rng.normal(scale=0.1, size=2)
        np.testing.assert_allclose(flow_steps(ends, *ax, x, k0, k1, n, np.zeros(2), out), ref, rtol=0, atol=1e-12)
        got = flow_steps(ends, *ax, x, k0, k1, n, drift, out)  # a current: the same path, displaced
        np.testing.assert_allclose(got[:2], ref[:2] + n * drift, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[2:], ref[2:], rtol=0, atol=1e-12)


def test_nearest_control_is_the_argmin(table):
    rng = np.random.default_rng(2)
    C = table.controls
    for _ in range(20):
        plan = C[rng.integers(len(C))] + rng.normal(scale=0.05, size=C.shape[1:])
        plan = np.vstack([plan, rng.normal(size=(3, 2))])  # a longer plan: its first S entries count
        assert nearest_control(C, plan) == int(np.argmin(((C - plan[: C.shape[1]]) ** 2).sum((1, 2))))


def test_reject_inside_agrees_with_shapely():
    """Even-odd point-in-polygon on the packed rings = shapely.contains_xy (endpoint or midpoint),
    for a grown box, a concave polygon with a hole and a multipolygon."""
    ring = shapely.Polygon([(0, 0), (10, 0), (10, 10), (5, 4), (0, 10)], holes=[[(3, 1), (6, 1), (6, 2.5), (3, 2.5)]])
    polys = [shapely.box(20, -4, 28, 4).buffer(2.0), ring,
             shapely.MultiPolygon([shapely.box(-20, -20, -15, -15), shapely.box(-12, -20, -10, -15)])]
    packed = pack_obstacles(polys)
    rng = np.random.default_rng(3)
    state = np.array([2.0, -3.0, 0, 1, 0, 0])
    world = np.zeros((4000, 6))
    world[:, :2] = rng.uniform([-25, -25], [35, 15], size=(4000, 2))
    J = np.zeros(4000)
    n = reject_inside(packed, state, world, J, 0.0)
    mid = 0.5 * (state[:2] + world[:, :2])
    want = np.zeros(4000, bool)
    for g in polys:
        want |= shapely.contains_xy(g, world[:, 0], world[:, 1]) | shapely.contains_xy(g, mid[:, 0], mid[:, 1])
    assert want.sum() > 300 and n == want.sum()
    np.testing.assert_array_equal(np.isinf(J), want)
    # with a look-ahead: also the point each endpoint reaches coasting 3 s on its own velocity
    world[:, 2] = rng.uniform(-np.pi, np.pi, 4000)
    world[:, 3], world[:, 4] = rng.uniform(0.0, 1.5, 4000), rng.uniform(-0.2, 0.2, 4000)
    c, sn = np.cos(world[:, 2]), np.sin(world[:, 2])
    lx, ly = world[:, 0] + 3.0 * (c * world[:, 3] - sn * world[:, 4]), world[:, 1] + 3.0 * (sn * world[:, 3] + c * world[:, 4])
    for g in polys:
        want |= shapely.contains_xy(g, lx, ly)
    J = np.zeros(4000)
    n = reject_inside(packed, state, world, J, 3.0)
    assert n == want.sum()
    np.testing.assert_array_equal(np.isinf(J), want)


def test_reject_inside_near_the_boundary_agrees_with_shapely():
    """The raster's boundary cells (reference point, crossings of the cell's edges) decide as
    shapely does where the candidates of a vehicle skimming a grown obstacle lie: points within a
    few cm of the boundary of a rounded box, a rotated concave polygon with a hole, a
    multipolygon, and the vertices' own neighbourhoods; and the same with the rasters off (the
    even-odd test over every edge)."""
    rot = shapely.affinity.rotate(shapely.Polygon([(0, 0), (10, 0), (10, 10), (5, 4), (0, 10)],
                                                  holes=[[(3, 1), (6, 1), (6, 2.5), (3, 2.5)]]), 23.0)
    polys = [shapely.box(20, -4, 28, 4).buffer(2.0, quad_segs=4), rot,
             shapely.MultiPolygon([shapely.box(-20, -20, -15, -15), shapely.box(-12, -20, -10, -15)])]
    rng = np.random.default_rng(11)
    pts = []
    for g in polys:
        b = g.boundary
        d = rng.uniform(0, b.length, 3000)
        on = shapely.get_coordinates(shapely.line_interpolate_point(b, d))
        pts.append(on + rng.normal(0, 0.03, on.shape))  # within a few cm either side
        v = shapely.get_coordinates(b)
        pts.append(np.repeat(v, 20, 0) + rng.normal(0, 1e-3, (20 * len(v), 2)))
    pts = np.vstack(pts)
    world = np.zeros((len(pts), 6))
    world[:, :2] = pts
    state = world[0, :].copy()  # midpoints: between the first point and each
    mid = 0.5 * (state[:2] + pts)
    want = np.zeros(len(pts), bool)
    for g in polys:
        want |= shapely.contains_xy(g, pts[:, 0], pts[:, 1]) | shapely.contains_xy(g, mid[:, 0], mid[:, 1])
    # a point within 1e-9 m of an edge may go either way (boundary points aside, as shapely's)
    near = np.zeros(len(pts), bool)
    for g in polys:
        near |= shapely.distance(g.boundary, shapely.points(pts)) < 1e-9
        near |= shapely.distance(g.boundary, shapely.points(mid)) < 1e-9
    for raster in (True, False):
        packed = pack_obstacles(polys, raster=raster)
        assert (packed[7].shape[0] > 100) == raster  # boundary cells only with rasters
        J = np.zeros(len(pts))
        reject_inside(packed, state, world, J, 0.0)
        np.testing.assert_array_equal(np.isinf(J)[~near], want[~near])
        assert want.sum() > 1000 and (~want).sum() > 1000
    assert pack_obstacles(polys) is pack_obstacles(list(polys))  # one packing per process


def test_reject_inside_crowded_cell_takes_the_even_odd_test():
    """A cell whose four reference offsets all lie on the boundary (a notch drawn through them)
    is marked for the even-odd test, and points in it are still decided as shapely does."""
    offs = [(0.2713, 0.7187), (0.3299, 0.3101), (0.5371, 0.4629), (0.7919, 0.2281)]
    notch = [(10.0 + fx, 10.0 + fy) for fx, fy in offs]  # cell (10, 10) of the 64 x 64 raster
    poly = shapely.Polygon([(0, 0), (64, 0), (64, 64), (0, 64), *notch])
    assert poly.is_valid and poly.bounds == (0.0, 0.0, 64.0, 64.0)
    packed = pack_obstacles([poly])
    assert packed[6][10 * 64 + 10] == -3
    rng = np.random.default_rng(5)
    pts = rng.uniform(10.0, 11.0, size=(4000, 2))
    world = np.zeros((len(pts), 6))
    world[:, :2] = pts
    J = np.zeros(len(pts))
    reject_inside(packed, np.array([-100.0, -100.0, 0, 0, 0, 0]), world, J, 0.0)  # midpoints outside
    want = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
    assert 100 < want.sum() < len(pts) - 100
    np.testing.assert_array_equal(np.isinf(J), want)


def test_step_with_obstacle_equals_the_reference_path(table):
    """With an obstacle in view the compiled step gives the costs of candidate_costs + _reject
    (the NumPy/shapely reference): same rejected set, same finite costs to 1e-9."""
    from reachmpc.mission.scenario import Obstacle

    sc, c = pair_controller(table)
    rng = np.random.default_rng(4)
    for k in range(4):
        t = 0.5 * (10 + 7 * k)
        xr, _ = sc.reference_states(t)
        x = xr[1] + rng.normal(scale=[0.5, 0.5, 0.1, 0.05, 0.02, 0.02])
        w2, ends, _ = c.endpoints(x)
        ym = float(np.median(w2[:, 1]))  # an obstacle edge through the middle of the reach set
        ob = Obstacle(polygon=shapely.box(x[0] - 3.0, ym + 0.0037, x[0] + 3.0, ym + 3.0), appear_time=0.0,
                      safety_radius=0.0011)
        J1, _, world, _, nrej = c.fused_costs(t, x, (ob,))
        J1 = J1.copy()
        J2, _ = c.candidate_costs(t, x, w2)
        J2, nrej2 = c._reject(J2, x, w2, ends, (ob,))
        assert nrej == nrej2 and 0 < nrej < len(J1)
        np.testing.assert_array_equal(np.isinf(J1), np.isinf(J2))
        fin = np.isfinite(J2)
        assert np.max(np.abs(J1[fin] - J2[fin])) < 1e-9 * max(1.0, np.abs(J2[fin]).max())


def test_local_increment_equals_local_value_evaluate(table):
    """The compiled local value increment = LocalValue.evaluate minus the table value, clipped at
    zero, as candidate_costs adds it (a synthetic update: a bump on a sub-box of the table)."""
    sc, c = pair_controller(table)
    tb = c.table
    cv = [tb.lo[a] + tb.dx[a] * np.arange(tb.V.shape[a]) for a in range(3)]
    win = (slice(4, 15), slice(3, 16), slice(None))
    sub = [v[s] for v, s in zip(cv, win)]
    g = hjb.Grid.from_bounds([s[0] for s in sub[:2]] + [tb.lo[2]], [s[-1] for s in sub[:2]] + [tb.lo[2] + tb.dx[2] * tb.V.shape[2]],
                             [len(s) for s in sub], periodic=[2])
    base = tb.V[win]
    Z = np.stack(np.meshgrid(*[np.asarray(s) for s in sub], indexing="ij"), -1)
    bump = 40.0 * np.exp(-((Z[..., 0] - 0.5) ** 2 + (Z[..., 1] + 0.5) ** 2) / 4.0)
    times = np.array([2.0, 6.0, 12.0])
    values = np.stack([base + bump, base + 0.5 * bump - 1.0, base])
    lv = LocalValue(times=times, values=values, grid=g, window=win, layer=1)
    c.local_values = [lv]
    rng = np.random.default_rng(5)
    hits = 0
    for t in (2.5, 4.0, 8.5):
        xr, _ = sc.reference_states(t)
        x = xr[1] + rng.normal(scale=[0.5, 0.5, 0.1, 0.05, 0.02, 0.02])
        J1, _, world, _, _ = c.fused_costs(t, x)
        J1 = J1.copy()
        c._add_local(lv, t + c.T, J1)
        w2, _, _ = c.endpoints(x)
        J2, _ = c.candidate_costs(t, x, w2)
        J0, _, _, _, _ = c.fused_costs(t, x)
        hits += int(np.sum(J1 != J0))
        assert np.max(np.abs(J1 - J2)) < 1e-9 * max(1.0, np.abs(J2).max())
    assert hits > 50  # the bump was actually met


def test_float32_table_read_equals_float64_to_float32_rounding(table):
    """Issue 10: the step reads the reach endpoints and the interleaved value / optimal-command
    table stored in float32 (``table_dtype``, the default; arithmetic in float64). Against the
    float64 read: endpoints within float32 rounding of the body-frame endpoint (<= 4 eps32 of its
    size), costs within 4 eps32 of the cost scale, the same rejected set with an obstacle in view,
    the same neighbour prediction to float32 rounding; and every controller on the table shares
    one copy of the arrays (more vehicles, no more memory to read)."""
    from reachmpc.mission.scenario import Obstacle

    sc, c64 = pair_controller(table)
    _, c32 = pair_controller(table, table_dtype="float32")
    _, c32b = pair_controller(table, index=0, table_dtype="float32")
    assert c32._ends_flat.dtype == np.float32 and c32._ends_flat is c32b._ends_flat
    assert c32._VU3 is c32b._VU3 and c32._VU3.dtype == np.float32 and c64._VU3.dtype == np.float64
    eps = float(np.finfo(np.float32).eps)
    size = float(np.abs(table.endpoints[..., :2]).max())
    rng = np.random.default_rng(7)
    for k in range(6):
        t = 0.5 * (10 + 5 * k)
        xr, _ = sc.reference_states(t)
        x = xr[1] + rng.normal(scale=[0.5, 0.5, 0.1, 0.05, 0.02, 0.02])
        w2, _, _ = c64.endpoints(x)
        ob = Obstacle(polygon=shapely.box(x[0] - 3.0, float(np.median(w2[:, 1])) + 0.01, x[0] + 3.0, x[1] + 4.0),
                      appear_time=0.0, safety_radius=0.0)
        J64, _, W64, _, n64 = (np.array(v, copy=True) for v in c64.fused_costs(t, x, (ob,)))
        J32, _, W32, _, n32 = c32.fused_costs(t, x, (ob,))
        assert np.abs(W32 - W64).max() <= 4 * eps * max(size, 1.0)
        assert n32 == n64 and 0 < n32 < len(J32)
        np.testing.assert_array_equal(np.isinf(J32), np.isinf(J64))
        fin = np.isfinite(J64)
        assert np.abs(J32[fin] - J64[fin]).max() <= 4 * eps * np.abs(J64[fin]).max()
        assert np.abs(J64[fin] - J64[fin].min()).max() > 1e3 * 4 * eps * np.abs(J64[fin]).max()  # not trivial
        p64 = flow_steps(c64._ends_flat, *c64._vax, x, 5, c64.k_trim, 3, c64._drift, np.empty(6))
        p32 = flow_steps(c32._ends_flat, *c32._vax, x, 5, c32.k_trim, 3, c32._drift, np.empty(6))
        assert np.abs(p32 - p64).max() <= 3 * 4 * eps * max(size, 1.0)


def test_sincos_many_agrees_with_libm():
    """The vectorisable sin / cos of the core's coupling (kernels.sincos_many) against math.sin /
    math.cos: absolute error within one float64 epsilon of 1, and within 1 ulp wherever the value
    is not near a zero (range reduction by pi / 2 in two parts)."""
    import math

    from reachmpc.reachset.kernels import sincos_many

    rng = np.random.default_rng(7)
    x = np.concatenate([rng.uniform(-10.0, 10.0, 20000), np.linspace(-4 * np.pi, 4 * np.pi, 4001),
                        [0.0, -0.0, 1e-300, np.pi / 4, -np.pi / 4, np.pi / 2, np.pi, 3 * np.pi / 4]])
    s, c = np.empty_like(x), np.empty_like(x)
    sincos_many(x, s, c)
    rs, rc = np.array([math.sin(v) for v in x]), np.array([math.cos(v) for v in x])
    assert np.max(np.abs(s - rs)) <= 2.3e-16 and np.max(np.abs(c - rc)) <= 2.3e-16
    for got, ref in ((s, rs), (c, rc)):
        m = np.abs(ref) > 1e-2
        assert np.all(np.abs(got[m] - ref[m]) <= np.spacing(np.abs(ref[m])))


def test_wrap_pi_is_pythons_floor_modulo():
    """The fmod-free heading wrap equals (a + pi) % (2 pi) - pi bit for bit where |a + pi| < 4 pi."""
    from reachmpc.reachset.kernels import _wrap_pi

    rng = np.random.default_rng(8)
    a = np.concatenate([rng.uniform(-5 * np.pi, 3 * np.pi - 1e-9, 20000),
                        [-np.pi, np.pi, 0.0, np.nextafter(np.pi, 0), -3 * np.pi, np.nextafter(-np.pi, 0)]])
    got = np.array([_wrap_pi(v) for v in a])
    np.testing.assert_array_equal(got, (a + np.pi) % (2 * np.pi) - np.pi)


def test_fused_step_argmin_is_numpy_argmin(table):
    """The step's one compiled call returns np.argmin of the costs it wrote (first of ties)."""
    sc, c = pair_controller(table)
    rng = np.random.default_rng(9)
    for k in range(5):
        t = 0.5 * (4 + 5 * k)
        xr, _ = sc.reference_states(t)
        x = xr[1] + rng.normal(scale=[0.8, 0.8, 0.2, 0.05, 0.02, 0.02])
        J, _, _, _, _ = c.fused_costs(t, x)
        assert int(c._kbest) == int(np.argmin(J))


def test_two_pass_read_equals_interp_bit_for_bit():
    """kernels._interp3_v (the core's two-pass value read) gives kernels._interp's values and
    squared excess exactly, inside and outside the box, periodic heading axis wrapped."""
    from reachmpc.reachset.kernels import _interp, _interp3_v

    rng = np.random.default_rng(10)
    shape = np.array([9, 7, 12], np.int64)
    V = rng.normal(size=tuple(shape)).astype(np.float32)
    lo, dx = np.array([-4.0, -3.0, -np.pi]), np.array([1.0, 1.0, 2 * np.pi / 12])
    per = np.array([False, False, True])
    pts = rng.uniform([-7, -5, -9], [7, 5, 9], size=(3000, 3))
    a, ea = np.empty(3000), np.empty(3000)
    _interp(V.ravel(), shape, lo, dx, per, pts, a, ea)
    b, eb = np.empty(3000), np.empty(3000)
    _interp3_v(V.ravel(), shape, lo, dx, per, pts, b, eb, np.empty((6, 3000), np.int64), np.empty((6, 3000)))
    assert (ea > 0).sum() > 500
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ea, eb)


@pytest.mark.parametrize("predict, mode_shift", [(True, "state"), (False, "state"), (True, "position")])
def test_neighbour_data_equals_the_python_prediction(table, predict, mode_shift):
    """The compiled prediction of every neighbour (kernels.neighbour_data) equals the per-neighbour
    Python of _neighbour_position bit for bit: no data (the slot), the flow map over 1-6 steps with
    and without a shared plan (stale data relaxed toward the slot), a plan of another period (the
    LQ MPC's, integrated by the model) and predict=False (the stale state)."""
    from reachmpc.control.messages import Message, encode_state

    from reachmpc.mission.reference import Formation
    from reachmpc.mission.scenario import FormationSection

    line = Formation.line_abreast(3, spacing=10.0, neighbours=2)
    sc = load_scenario(scenario_path("side_by_side"))
    sc = sc.with_(formation=FormationSection(offsets=line.offsets, edges=line.edges))
    c = ReachSetController(table, table_dtype="float64", predict_neighbours=predict, mode_shift=mode_shift)
    c.reset(Setup.for_vehicle(sc, 1))
    c2 = ReachSetController(table, table_dtype="float64", predict_neighbours=predict, mode_shift=mode_shift)
    c2.reset(Setup.for_vehicle(sc, 1))  # the prediction inside the step's one compiled call (fused_step)
    assert c2._nb_fused
    c.formation_value = True  # the heading / velocity errors are computed too (mode_shift "state")
    c._nb_par[5] = float(mode_shift == "state")
    rng = np.random.default_rng(4)
    checked = 0
    for step in range(12):
        t = step * c.T
        k_ref = int(round(t / c.T))
        inbox = []
        for j in c.nbrs:
            if rng.uniform() < 0.3 or t == 0:
                continue  # no message this step (the data age; some neighbours have none yet)
            stamp = max(0.0, t - c.T * int(rng.integers(1, 7)))
            x = c.x_ref[int(round(stamp / c.T)), j] + rng.normal(scale=[1.0, 1.0, 0.2, 0.1, 0.05, 0.05])
            kind = rng.integers(3)
            if kind == 0:
                plan, dt = c.table.controls[int(rng.integers(len(c.table.controls)))], c.T / c.S
            elif kind == 1:
                plan, dt = rng.uniform(-1, 1, size=(5, 2)), c.T  # the LQ MPC's period
            else:
                plan, dt = None, None
            payload, size = encode_state(stamp, x, plan, dt)
            inbox.append(Message(j, 1, stamp, payload, size, stamp + 0.1))
        c._read_inbox(inbox)
        c2._read_inbox(inbox)
        c2._nbr_pos[:] = np.nan
        c2.fused_costs(t, c.x_ref[k_ref, 1] + 0.1)
        c._nbr_err[:] = np.nan
        pos, dd = (a.copy() for a in c._neighbour_data(k_ref, t))
        err = c._nbr_err.copy()
        c._nbr_err[:] = np.nan
        pos_r, dd_r = c._neighbour_data_ref(k_ref, t)
        np.testing.assert_array_equal(pos, pos_r)
        np.testing.assert_array_equal(c2._nbr_pos, pos_r)
        np.testing.assert_array_equal(dd, dd_r)
        if mode_shift == "state":
            np.testing.assert_array_equal(err, c._nbr_err)
        checked += 1
    assert checked == 12 and c._nb_int[0].max() >= 1


def test_neg_polygon_distance_is_shapelys():
    """The boxed-in rule's compiled distance equals -shapely.distance (points inside, on the
    boundary and outside; a polygon with a hole; the grown, rounded obstacle of the missions)."""
    from reachmpc.reachset.step_kernels import neg_polygon_distance

    rng = np.random.default_rng(7)
    box = shapely.Polygon([(20, -4), (28, -4), (28, 4), (20, 4)])
    holed = shapely.Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], [[(3, 3), (6, 3), (6, 7), (3, 7)]])
    for poly in (box, box.buffer(2.0, quad_segs=4), holed):
        lo, hi = np.array(poly.bounds[:2]) - 6, np.array(poly.bounds[2:]) + 6
        pts = np.vstack([rng.uniform(lo, hi, size=(2000, 2)), np.asarray(poly.exterior.coords)[:, :2]])
        world = np.zeros((len(pts), 6))
        world[:, :2] = pts
        got = neg_polygon_distance(pack_obstacles([poly]), world, np.empty(len(pts)))
        ref = -shapely.distance(poly, shapely.points(pts[:, 0], pts[:, 1]))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
        assert (got == 0).sum() > 100 and (got < -1).sum() > 100  # inside and well outside both met


def test_clip_rows_is_np_clip():
    from reachmpc.control.neighbours import _clip_rows

    rng = np.random.default_rng(8)
    lb, ub = np.array([-10.0, -2.0]), np.array([10.0, 2.0])
    for _ in range(200):
        a = rng.normal(scale=12.0, size=(int(rng.integers(1, 25)), 2))
        a[rng.uniform(size=a.shape) < 0.05] = np.nan
        b = a.copy()
        _clip_rows(b, lb, ub)
        np.testing.assert_array_equal(b, np.clip(a, lb, ub))


def test_kept_effort_and_the_candidate_payload_equal_a_fresh_computation(table):
    """The effort kept while tau_ref is unchanged gives the J of a controller that computes it
    afresh (the same tau_ref twice, then another; the sine's feed-forward varies), and the step's
    message built from the candidates' pre-rounded plans is encode_state's payload bit for bit."""
    from reachmpc.control.messages import encode_state

    sc, c = pair_controller(table)
    rng = np.random.default_rng(9)
    for t in (2.0, 2.0, 2.5, 7.0, 7.0):
        k = int(round(t / c.T))
        x = c.x_ref[k, 1] + rng.normal(scale=[1.0, 1.0, 0.1, 0.1, 0.02, 0.02])
        J = c.fused_costs(t, x)[0].copy()
        hit = c._eff_key[0] == 1.0 and c._eff_key[1] == c.tau_ref[k, 1, 0]
        _, fresh = pair_controller(table)
        np.testing.assert_array_equal(J, fresh.fused_costs(t, x)[0])
        assert hit
        d = c.step(t, x, [])
        ref, size = encode_state(t, x, c.plan, c.T / c.S)
        np.testing.assert_array_equal(d.message, ref)
        assert d.size_bytes == size


@pytest.mark.parametrize("mode_shift", ["position", "state"])
def test_second_step_in_one_call_equals_one_pass_per_row(table, mode_shift):
    """kernels.fused_step with rows (the second step's passes in one compiled call, the neighbours
    predicted once) gives for each row the minimum of the costs of its one pass from that start,
    bit for bit: a neighbour's message predicted over several periods, the obstacle rejection on
    and off, rows in any order, either read of the core; no message written."""
    from reachmpc.control.messages import Message, encode_state
    from reachmpc.mission.scenario import Obstacle
    from reachmpc.reachset.kernels import fused_step

    sc, c = pair_controller(table, mode_shift=mode_shift)
    rng = np.random.default_rng(12)
    for trial in range(4):
        # the core's read is decided once per step (_set_near): the same for every start here,
        # the body-frame read (every start within 100 m) and the slot-frame one (none) in turn
        c.body_core_within = 100.0 if trial < 2 else 0.0
        t = 0.5 * (6 + 5 * trial)
        k_ref = int(round(t / c.T))
        stamp = t - c.T * int(rng.integers(1, 4))
        xn = c.x_ref[int(round(stamp / c.T)), 0] + rng.normal(scale=[1.0, 1.0, 0.2, 0.1, 0.05, 0.05])
        payload, size = encode_state(stamp, xn, c.table.controls[int(rng.integers(len(c.table.controls)))], c.T / c.S)
        c._read_inbox([Message(0, 1, stamp, payload, size, stamp + 0.1)])
        x = c.x_ref[k_ref, 1] + rng.normal(scale=[1.5, 1.5, 0.3, 0.1, 0.05, 0.05])
        w2, _, _ = c.endpoints(x)
        ym = float(np.median(w2[:, 1]))
        ob = Obstacle(polygon=shapely.box(x[0] - 3.0, ym + 0.5, x[0] + 3.0, ym + 4.0), appear_time=0.0,
                      safety_radius=0.01)
        obstacles = (ob,) if trial % 2 else ()
        starts = c.fused_costs(t, x, obstacles)[2].copy()
        rows = rng.choice(len(starts), size=5, replace=False).astype(np.int64)
        t1 = t + c.T
        want = [float(np.min(c.fused_costs(t1, starts[k], obstacles)[0])) for k in rows]
        got = np.full(len(rows), np.nan)
        msg = np.full(10, -7.0)
        out = fused_step(starts[rows[0]], t1, msg, rows, starts, got, *c._pass_args(t1, obstacles))
        np.testing.assert_array_equal(got, want)
        assert np.isfinite(got).all() and (msg == -7.0).all() and out[2] == -1
