"""Formation images in the obstacle local value update (docs/design.md sec. 7.1.1;
reachmpc.reachset.local_update, ``members`` / ``image_weight``).

Small kinematic 3-state table (31 x 31 x 16, 1 m cells, the triangle scenario's LAUV, Q, R,
discount 0.1 1/s, solved once per module). Two wings side by side (slots at y = +3 and y = -3 m)
move along +x at 1 m/s; a grown obstacle spanning y = -4..5 m (wider than their spacing, off
centre by 0.5 m) blocks both paths.
"""

import numpy as np
import pytest
import shapely

from reachmpc.mission.scenario import load_scenario
from small_table import triangle_local_updater

U = 1.0


def slot(y):
    """A slot on the line y = const, moving along +x at U (vectorised)."""
    def pose(tau):
        tau = np.asarray(tau, float)
        return np.stack([U * tau, np.full_like(tau, y)], -1), np.zeros_like(tau)
    return pose


OBSTACLE = shapely.box(12.0, -3.0, 15.0, 4.0).buffer(1.0, quad_segs=4)  # grown: y -4..5, x 11..16


@pytest.fixture(scope="module")
def updater():
    return triangle_local_updater("full")[-1]


def depth_shapely(poly, pts):
    """Penetration depth of points (N, 2) into ``poly``: + inside, - outside (shapely distances)."""
    P = shapely.points(pts[:, 0], pts[:, 1])
    d = shapely.distance(poly.boundary, P)
    return np.where(shapely.contains_xy(poly, pts[:, 0], pts[:, 1]), d, -d)


@pytest.mark.parametrize("w, r", [(1.0, 0.0), (0.3, 0.0), (1.0, 1.5)])
def test_image_constraint_is_the_max_over_members(updater, w, r):
    """c_k(e) = max(depth of the own slot + e, w x (depth of each member's slot + e - r)) over chunk k's
    samples, against shapely's distances computed point by point, where the signed distance is exact
    (within 1 m of the obstacle's box; farther out both are negative)."""
    up = updater
    g = up.grid
    own, members = slot(3.0), (slot(-3.0), slot(8.0))
    H, n = 8.0, 4
    C, ns = up._constraints(g, OBSTACLE, (own,) + members, 4.0, H, n, np.float64, image_weight=w, image_margin=r)
    cv = g.coordinate_vectors
    E = np.stack(np.meshgrid(cv[0], cv[1], indexing="ij"), -1).reshape(-1, 2)
    ref = np.full((n, E.shape[0]), -np.inf)
    raw = np.full((n, E.shape[0]), -np.inf)  # the depth of the term that attains the max
    for k in range(n):
        for tau in 4.0 + (k + np.linspace(0.0, 1.0, ns)) * up.chunk:
            for j, pose in enumerate((own,) + members):
                p, _ = pose(np.array([tau]))
                d = depth_shapely(OBSTACLE, E + p[0])  # heading 0: the slot frame is the world's axes
                v = d if j == 0 else w * (d - r)
                raw[k] = np.where(v > ref[k], d, raw[k])
                ref[k] = np.maximum(ref[k], v)
    got = C[..., 0].reshape(n, -1)
    exact = raw > -1.0  # inside, or within 1 m, where the signed distance is exact (farther: a lower bound)
    assert exact.sum() > 200
    np.testing.assert_allclose(got[exact], ref[exact], atol=1e-9)
    assert np.all((got[~exact] < 0) == (ref[~exact] < 0))
    # the images matter: without members the constraint is the own obstacle's alone, and smaller
    C0, _ = up._constraints(g, OBSTACLE, own, 4.0, H, n, np.float64)
    assert np.all(C0 <= C + 1e-12) and np.any(C0 < C - 0.5)


def side_chosen(lv, t0, t_end, dt=0.5):
    """Greedy closed loop on the local value in the slot frame (e_along, e_cross, e_psi): each step
    picks (u, r) from a small set minimising dt x e'Qe + V(t + dt, e'); returns e_cross where
    |e_cross| is largest (its sign is the side the vehicle passes the obstacle on)."""
    Q = np.array([1.0, 1.0, 2.0])
    controls = [(u, r) for u in (0.6, 1.0, 1.4) for r in (-0.3, 0.0, 0.3)]
    e, t, path = np.zeros(3), t0, []
    while t < t_end:
        best = None
        for u, r in controls:
            n = e + dt * np.array([u * np.cos(e[2]) - U, u * np.sin(e[2]), r])
            n[2] = (n[2] + np.pi) % (2 * np.pi) - np.pi
            J = dt * float(np.sum(Q[:2] * e[:2] ** 2)) + float(lv.value(t + dt, n[None])[0])
            if best is None or J < best[0]:
                best = (J, n)
        e, t = best[1], t + dt
        path.append(e[1])
    path = np.asarray(path)
    return float(path[np.argmax(np.abs(path))])


def test_wings_choose_the_same_side_with_images(updater):
    """The obstacle blocks both wings' paths. Alone, each wing's value sends it to its nearer side
    (the +3 m wing up, the -3 m wing down: the formation splits); with each other's slot as a
    member (the obstacle's images) both values are the same function of e and both go down (the
    union of the images ends 1 m nearer below)."""
    up, t0 = updater, 0.0
    A, B = slot(3.0), slot(-3.0)
    alone = [up.update(OBSTACLE, A, t0, np.zeros(3)), up.update(OBSTACLE, B, t0, np.zeros(3))]
    joint = [up.update(OBSTACLE, A, t0, np.zeros(3), members=(B,)),
             up.update(OBSTACLE, B, t0, np.zeros(3), members=(A,))]
    t_end = t0 + 20.0
    sa = [side_chosen(lv, t0, t_end) for lv in alone]
    sj = [side_chosen(lv, t0, t_end) for lv in joint]
    assert sa[0] > 0.5 and sa[1] < -0.5, sa  # split
    assert sj[0] < -0.5 and sj[1] < -0.5, sj  # same side (below)
    # the joint values are the same function of e (same constraint, same grid) up to solver round-off
    a, b = joint[0], joint[1]
    assert a.stats["members"] == 2 and np.allclose(a.times, b.times)
    np.testing.assert_allclose(a.values[0], b.values[0], atol=1e-6 * float(np.ptp(a.values[0])))


def test_members_bad_input(updater):
    with pytest.raises(ValueError, match="members\\[0\\]"):
        updater.update(OBSTACLE, slot(3.0), 0.0, np.zeros(3), members=(3.0,))
    with pytest.raises(ValueError, match="image_margin"):
        updater.update(OBSTACLE, slot(3.0), 0.0, np.zeros(3), members=(slot(-3.0),), image_margin=-1.0)
    with pytest.raises(ValueError, match="image_weight"):
        updater.update(OBSTACLE, slot(3.0), 0.0, np.zeros(3), members=(slot(-3.0),), image_weight=0.0)


def test_controller_option_passes_the_neighbours_as_members(tmp_path_factory):
    """``ReachSetController(formation_obstacles=True)``: each vehicle's update carries its
    neighbours' slots (the local value's ``stats["members"]``), and a vehicle whose own slot path never comes near
    the obstacle still updates, because its neighbour's does (its image); off: it skips."""
    from reachmpc.reachset.controller import ReachSetController
    from reachmpc.reachset.online_table import OnlineTable
    from reachmpc.sim.simulate import simulate
    from small_table import build_small_table

    table = OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))
    sc = load_scenario({"duration": 4.0, "reference": {"kind": "line", "speed": 1.0},
                        "formation": {"offsets": [[0.0, 0.0], [0.0, 60.0]], "edges": [[0, 1]]},
                        "channel": {"mode": "ideal"},
                        "obstacles": [{"polygon": [[8.0, -1.0], [10.0, -1.0], [10.0, 1.0], [8.0, 1.0]],
                                       "appear_time": 1.0, "safety_radius": 1.0}]})
    runs = {}
    for on in (False, True):
        ctrls = [ReachSetController(table, update_latency=0.5, formation_obstacles=on) for _ in range(2)]
        runs[on] = (simulate(sc, ctrls), ctrls)
    res, ctrls = runs[False]
    assert [c.updates_skipped for c in ctrls] == [0, 1] and [r.vehicle for r in res.local_updates] == [0]
    assert ctrls[0].local_values[0].stats["members"] == 1
    res, ctrls = runs[True]
    assert [c.updates_skipped for c in ctrls] == [0, 0]
    assert sorted(r.vehicle for r in res.local_updates) == [0, 1]
    assert [c.local_values[0].stats["members"] for c in ctrls] == [2, 2]
    assert res.collisions == 0
    with pytest.raises(ValueError, match="image_weight"):
        ReachSetController(table, formation_obstacles=True, image_weight=2.0)
