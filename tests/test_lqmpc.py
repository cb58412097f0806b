"""Tests of the decentralised LQ MPC (seed sec. 2.3): QP vs brute force, fallback, neighbour
prediction through the channel, closed loop (tracking, obstacle avoidance)."""

import numpy as np
import pytest
import shapely
from scipy.optimize import minimize

from reachmpc.control.interface import Setup
from reachmpc.vehicle.discretize import linearize
from reachmpc.lqmpc.controller import LQMPC
from reachmpc.sim.metrics import metrics
from reachmpc.vehicle.model import LAUV
from reachmpc.lqmpc.obstacles import HalfPlaneObstacle, starboard_normal
from reachmpc.mission.scenario import ChannelSection, MPCSection, load_scenario, scenario_path
from reachmpc.sim.simulate import simulate


def side_by_side(**changes):
    return load_scenario(scenario_path("side_by_side")).with_(**changes)


def test_batched_expm_matches_scipy():
    from scipy.linalg import expm

    from reachmpc.vehicle.discretize import expm_batched

    rng = np.random.default_rng(0)
    x = rng.normal(size=(7, 6))
    x[:, 3] += 1.0
    tau = rng.normal(size=(7, 2))
    A, B, c = linearize(x, tau, LAUV)
    M = np.zeros((7, 9, 9))
    M[:, :6, :6], M[:, :6, 6:8], M[:, :6, 8] = A, B, c
    for h in (0.05, 0.5, 5.0):
        np.testing.assert_allclose(expm_batched(h * M), expm(h * M), atol=1e-11, rtol=1e-11)


def test_qp_matches_brute_force():
    """OSQP (tight tolerances) and SLSQP agree on the same small QP with active bounds."""
    sc = side_by_side(initial_error=(0.0, 6.0, 0.8), mpc=MPCSection(horizon=3, T=0.5))
    c = LQMPC(osqp_settings=dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polishing=True))
    c.reset(Setup.for_vehicle(sc, 0))
    d = c.step(0.0, sc.initial_states()[0], [])
    assert not d.fallback
    P, q, A, l, u, z_osqp = c.qp_data()
    eq = np.isclose(l, u)
    lo = ~eq & np.isfinite(l)
    hi = ~eq & np.isfinite(u)
    cons = [{"type": "eq", "fun": lambda z: A[eq] @ z - l[eq], "jac": lambda z: A[eq]},
            {"type": "ineq", "fun": lambda z: A[lo] @ z - l[lo], "jac": lambda z: A[lo]},
            {"type": "ineq", "fun": lambda z: u[hi] - A[hi] @ z, "jac": lambda z: -A[hi]}]
    res = minimize(lambda z: 0.5 * z @ P @ z + q @ z, np.zeros(q.size), jac=lambda z: P @ z + q,
                   constraints=cons, method="SLSQP", options=dict(ftol=1e-14, maxiter=1000))
    assert res.success, res.message
    # the test is only meaningful if some input bound is active
    Az = A @ z_osqp
    assert np.any(
                  np.isclose(Az[c.U.ravel()], l[c.U.ravel()], atol=1e-6) | np.isclose(Az[c.U.ravel()], u[c.U.ravel()], atol=1e-6))
    np.testing.assert_allclose(z_osqp, res.x, atol=1e-4)


def test_fallback_uses_shifted_plan_and_counts():
    sc = side_by_side()
    c = LQMPC(osqp_settings=dict(max_iter=1))
    c.reset(Setup.for_vehicle(sc, 0))
    x = sc.initial_states()[0]
    d0 = c.step(0.0, x, [])
    assert d0.fallback and d0.info["status"] != "solved"
    assert d0.fallback == "qp_" + d0.info["status"].replace(" ", "_")
    prev = c.plan_tau.copy()
    d1 = c.step(sc.mpc.T, x, [])
    assert d1.fallback and d1.info["n_fallback"] == 2
    np.testing.assert_allclose(d1.tau, np.clip(prev[0, 1], LAUV.tau_lb, LAUV.tau_ub))
    res = simulate(sc.with_(duration=5.0), lambda i: LQMPC(osqp_settings=dict(max_iter=1)))
    assert sum(bool(fb) for step in res.fallbacks for fb in step) == 2 * len(res.infos)
    assert res.fallback_count == 2 * len(res.infos)
    assert np.all(np.isfinite(res.x))


@pytest.mark.parametrize("predict", [True, False])
def test_delay_channel_neighbour_estimate(predict):
    """Vehicle 0 gets vehicle 1's messages one period late (0.1 s delay, read at the next step):
    with prediction its estimate is the true neighbour state; without, the stale one."""
    sc = side_by_side(duration=10.0, channel=ChannelSection(mode="delay", delay=0.1, predict=predict))
    res = simulate(sc, lambda i: LQMPC())
    S = sc.substeps
    for m in range(2, len(res.infos)):
        info = res.infos[m][0]
        assert info["neighbour_source"][1] == ("predicted" if predict else "stale")
        est = info["neighbour_estimates"][1]
        true, stale = res.x[m * S, 1], res.x[(m - 1) * S, 1]
        e_est, e_stale = np.linalg.norm(est[:2] - true[:2]), np.linalg.norm(stale[:2] - true[:2])
        if predict:
            assert e_est < 0.02 and e_est < 0.1 * e_stale
        else:
            np.testing.assert_allclose(est, stale, atol=1e-5)


def test_no_communication_assumes_reference_slots():
    sc = side_by_side(duration=3.0, channel=ChannelSection(mode="none"))
    res = simulate(sc, lambda i: LQMPC())
    for m, step in enumerate(res.infos):
        assert step[1]["neighbour_source"][0] == "reference"
        np.testing.assert_allclose(step[1]["neighbour_estimates"][0], res.x_ref[m * sc.substeps, 0], atol=1e-9)


def test_closed_loop_tracks_without_noise():
    res = simulate(side_by_side(duration=80.0), lambda i: LQMPC())
    m = metrics(res)
    err = np.linalg.norm(res.x[-1, :, :2] - res.x_ref[-1, :, :2], axis=-1)
    assert np.all(err < 0.05), err
    assert m["TM"] < 4.0 and m["FM"] < 5.0  # dominated by the 3 m initial offset
    assert not any(fb for step in res.fallbacks for fb in step) and res.fallback_count == 0


def test_triangle_avoids_obstacle():
    sc = load_scenario(scenario_path("triangle_obstacle"))
    res = simulate(sc, lambda i: LQMPC())
    r = sc.obstacles[0].safety_radius
    assert res.collisions == 0
    assert res.min_obstacle_distance > r
    # the obstacle really was in the way, and the formation recovers behind it
    assert np.min(np.abs(res.x_ref[:, :, 1])) < 4.0
    assert np.all(np.linalg.norm(res.x[-1, :, :2] - res.x_ref[-1, :, :2], axis=-1) < 0.5)


def test_halfplanes_separate_and_pick_side():
    ob = HalfPlaneObstacle.from_polygon(shapely.box(70, -4, 78, 4), 3.0)
    grown = shapely.box(70, -4, 78, 4).buffer(3.0, quad_segs=8)
    pts = np.array([[60.0, 0.0], [74.0, 9.0], [90.0, 0.0]])
    nu = starboard_normal(np.zeros(3))
    for sigma in (1, -1):
        n, b = ob.halfplanes(pts, nu, sigma)
        assert np.all(sigma * (n @ nu[0]) > 0.7)  # normals point to the chosen side
        vs = np.asarray(grown.exterior.coords)
        assert np.all(vs @ n.T <= b + 1e-9)  # the grown polygon lies outside each half-plane


def test_bad_options_raise():
    with pytest.raises(ValueError, match="u_bounds"):
        LQMPC(u_bounds=(1.0, 0.0))
    with pytest.raises(ValueError, match="obstacle_margin"):
        LQMPC(obstacle_margin=-1.0)
