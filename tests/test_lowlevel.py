"""The lower layer of the two-layer framework: plan prediction and tracking."""

import numpy as np

from reachmpc.control.lowlevel import PlanTracker, plan_frame_error
from reachmpc.vehicle.model import LAUV, rk4_step

DT, T = 0.05, 0.5
R = (0.02, 0.2)


def run(tracker, x0, taus, accel):
    tracker.plan(0.0, x0, taus)
    x = x0.copy()
    dev = []
    for k in range(10):
        tau = tracker.command(k * DT, x)
        assert np.all(tau >= LAUV.tau_lb) and np.all(tau <= LAUV.tau_ub)
        x = rk4_step(x, tau, DT, LAUV, accel=accel)
        if tracker.enabled:
            dev.append(np.linalg.norm(plan_frame_error(tracker.xs[k + 1], x)[:3]))
    return x, dev


def test_planned_states_match_the_nonlinear_motion_without_disturbance():
    x0 = np.array([0.0, 0.0, 0.3, 1.0, 0.05, 0.02])
    taus = np.array([[6.0, 1.0], [4.0, -0.5]])
    tr = PlanTracker(LAUV, DT, T, R)
    x, dev = run(tr, x0, taus, None)
    assert max(dev) < 2e-3  # the affine ZOH prediction is second-order accurate over 0.5 s


def test_inner_loop_rejects_a_disturbance():
    x0 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    taus = np.array([[LAUV.trim_thrust(1.0), 0.0]] * 2)
    accel = np.array([0, 0, 0, 0.2, 0.3, 0.4])
    closed = PlanTracker(LAUV, DT, T, R)
    x_c, _ = run(closed, x0, taus, accel)
    closed.plan(0.0, x0, taus)
    closed._predict()
    x_ref = closed.xs[-1]
    x_o, _ = run(PlanTracker(LAUV, DT, T, R, enabled=False), x0, taus, accel)
    err_c = np.linalg.norm(plan_frame_error(x_ref, x_c)[[0, 1, 2, 5]])
    err_o = np.linalg.norm(plan_frame_error(x_ref, x_o)[[0, 1, 2, 5]])
    assert err_c < 0.75 * err_o


def test_compiled_command_matches_numpy():
    """PlanTracker.command (compiled: one ZOH + plan call, the gain law) equals command_reference
    (NumPy linearize + zoh and loop, plan_frame_error, K @ e, clip) to 1e-11, including saturated
    commands and wrapped headings; the planned states to 1e-12 m."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        fast, ref = (PlanTracker(LAUV, DT, T, R) for _ in range(2))
        x0 = rng.normal(size=6) * [5.0, 5.0, 3.0, 0.3, 0.2, 0.2] + [0, 0, 0, 1.0, 0, 0]
        taus = rng.uniform([-2.0, -6.0], [14.0, 6.0], size=(3, 2))
        fast.plan(0.0, x0, taus)
        ref.plan(0.0, x0, taus)
        for k in range(10):
            x = x0 + rng.normal(size=6) * [1.0, 1.0, 3.5, 0.2, 0.2, 0.2]
            np.testing.assert_allclose(fast.command(k * DT, x), ref.command_reference(k * DT, x), rtol=0, atol=1e-11)
        np.testing.assert_allclose(fast.xs, ref.xs, rtol=0, atol=1e-12)


def test_cached_gain_equals_a_fresh_solution():
    """The per-process gain cache hands out copies equal to a fresh DARE solution."""
    from reachmpc.control.lowlevel import cruise_lqr_gain, cruise_lqr_gain_uncached
    from reachmpc.vehicle.model import PARAMETER_SETS

    for p in PARAMETER_SETS.values():
        K = cruise_lqr_gain(p, DT, R)
        np.testing.assert_array_equal(K, cruise_lqr_gain_uncached(p, DT, R))
        K[:] = 0.0  # a caller's copy: the cache is untouched
        np.testing.assert_array_equal(cruise_lqr_gain(p, DT, R), cruise_lqr_gain_uncached(p, DT, R))
        assert not np.array_equal(cruise_lqr_gain(p, DT, R, Q=(1, 1, 1, 1, 1, 1)), cruise_lqr_gain(p, DT, R))


def test_batched_fast_layer_equals_each_tracker_and_flags_non_finite_estimates():
    """track_all (the simulator's one call per dt for every vehicle) writes each tracker's own
    command bit for bit, and hands a vehicle whose estimate is not finite back (use cleared)."""
    from reachmpc.control.lowlevel import track_all

    rng = np.random.default_rng(5)
    n, S = 4, 10
    trs = [PlanTracker(LAUV, DT, T, R) for _ in range(n)]
    t0 = 2.0
    for tr in trs:
        x0 = rng.normal(size=6) * [5.0, 5.0, 3.0, 0.3, 0.2, 0.2] + [0, 0, 0, 1.0, 0, 0]
        tr.plan(t0, x0, rng.uniform([-2.0, -6.0], [14.0, 6.0], size=(2, 2)))
    plans = [tr.period_plan() for tr in trs]
    T0 = np.array([p[0] for p in plans])
    XS, TAUS = np.stack([p[1] for p in plans]), np.stack([p[2] for p in plans])
    K = np.stack([tr.K for tr in trs])
    for s in range(S):
        tk = t0 + s * DT
        x_hat = rng.normal(size=(n, 6)) * [1.0, 1.0, 3.5, 0.2, 0.2, 0.2] + XS[:, s]
        x_hat[2, 1] = np.nan if s == 3 else x_hat[2, 1]
        use, out = np.ones(n, bool), np.full((n, 2), -7.0)
        bad = track_all(tk, DT, T0, XS, TAUS, K, LAUV.tau_lb, LAUV.tau_ub, x_hat, use, out)
        assert bad == (1 if s == 3 else 0)
        for i, tr in enumerate(trs):
            if s == 3 and i == 2:
                assert not use[i]
                continue
            assert use[i]
            np.testing.assert_array_equal(out[i], tr.command(tk, x_hat[i]))


def test_simulated_fast_layer_equals_the_guarded_per_vehicle_path():
    """The simulator's batched fast layer changes nothing: the LQ MPC's trajectories, commands and
    fast-layer fallbacks equal those of the same controller stepped through its guarded inner()
    one vehicle at a time (plan_tracker() -> None), also with a non-finite planned state."""
    from reachmpc.lqmpc.controller import LQMPC
    from reachmpc.mission.scenario import load_scenario, scenario_path
    from reachmpc.sim.simulate import simulate

    class PerVehicle(LQMPC):
        def plan_tracker(self):
            return None

    sc = load_scenario(scenario_path("side_by_side")).with_(duration=12.0)
    a = simulate(sc, [LQMPC() for _ in range(sc.n)], seed=2)
    b = simulate(sc, [PerVehicle() for _ in range(sc.n)], seed=2)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.tau, b.tau)

    class Blind(LQMPC):  # a non-finite planned state at one dt: the fast layer falls back like inner()
        periods = 0

        def plan_tracker(self):
            tr = super().plan_tracker()
            self.periods += 1
            if tr is not None and self.setup.index == 1 and self.periods == 6:
                tr.period_plan()  # predicted now, then damaged
                tr.xs[4, 0] = np.nan
            return tr

    class BlindPerVehicle(Blind):
        def plan_tracker(self):
            Blind.plan_tracker(self)
            return None

    ca, cb = [Blind() for _ in range(sc.n)], [BlindPerVehicle() for _ in range(sc.n)]
    a, b = simulate(sc, ca, seed=2), simulate(sc, cb, seed=2)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.tau, b.tau)
    assert [c.inner_fallbacks for c in ca] == [c.inner_fallbacks for c in cb] == [0, 1]
