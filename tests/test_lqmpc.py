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
    c = LQMPC(solver="osqp", osqp_settings=dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polishing=True))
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
    c = LQMPC(solver="osqp", osqp_settings=dict(max_iter=1))
    c.reset(Setup.for_vehicle(sc, 0))
    x = sc.initial_states()[0]
    d0 = c.step(0.0, x, [])
    assert d0.fallback and d0.info["status"] != "solved"
    assert d0.fallback == "qp_" + d0.info["status"].replace(" ", "_")
    prev = c.plan_tau.copy()
    d1 = c.step(sc.mpc.T, x, [])
    assert d1.fallback and d1.info["n_fallback"] == 2
    np.testing.assert_allclose(d1.tau, np.clip(prev[0, 1], LAUV.tau_lb, LAUV.tau_ub))
    res = simulate(sc.with_(duration=5.0), lambda i: LQMPC(solver="osqp", osqp_settings=dict(max_iter=1)))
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
    with pytest.raises(ValueError, match="scaling must be 'once' or 'osqp'"):
        LQMPC(scaling="ruiz")


# --- issue 10: the compiled path against the reference path -----------------------------------

def test_compiled_rollout_matches_reference():
    """nominal_rollout (numba) equals the Python loop of plan_frame_error + linearize + zoh to
    1e-9, with saturated corrections and a heading that wraps."""
    from reachmpc.control.lowlevel import cruise_lqr_gain
    from reachmpc.lqmpc.rollout import nominal_rollout, nominal_rollout_reference

    rng = np.random.default_rng(4)
    K = cruise_lqr_gain(LAUV, 0.5, (0.02, 0.2))
    for nV, N in ((1, 5), (3, 20), (2, 40)):
        x0 = rng.normal(size=(nV, 6)) * [3, 3, 0.3, 0.1, 0.05, 0.05] + [0, 0, 3.1, 1.0, 0, 0]
        tgt = np.cumsum(np.tile([0.5, 0, 0, 0, 0, 0], (nV, N, 1)), axis=1) + [0, 0, 3.1, 1.0, 0, 0]
        tgt = tgt + rng.normal(size=(nV, N, 6)) * 0.3
        ts = np.tile([LAUV.trim_thrust(1.0), 0.0], (nV, N, 1)) + rng.normal(size=(nV, N, 2)) * 4
        new = nominal_rollout(x0, tgt, ts, K, LAUV, (0.05, -0.1), 0.5)
        ref = nominal_rollout_reference(x0, tgt, ts, K, LAUV, (0.05, -0.1), 0.5)
        assert np.any(ref[1] == LAUV.tau_ub) or np.any(ref[1] == LAUV.tau_lb)
        for a, b in zip(new, ref):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def _vectors_loop(c, m, xbar, tau_nom):
    """q, l, u built per edge, block and obstacle in Python loops (the pre-issue-10 code)."""
    from reachmpc.vehicle.frames import wrap_angle

    N, nV, sc = c.N, c.nV, c.sc
    # the objective's edge weight: 2 L by default (formation_cost="team", docs/design.md 10.27)
    Q, R, L = np.asarray(sc.cost.Q), np.asarray(sc.cost.R), c.form_factor * np.asarray(sc.form.weight)
    xr = c.xref[m + 1 : m + N + 1].transpose(1, 0, 2)
    tr = c.tref[m : m + N].transpose(1, 0, 2)
    xb = xbar[:, 1:]
    q = np.zeros(c.nz)
    e = xb[..., :3] - xr[..., :3]
    e[..., 2] = wrap_angle(e[..., 2])
    q[c.X[:, :, :3]] = 2 * Q * e
    q[c.U] = 2 * R * (tau_nom - tr)
    for a, b in c.edges:
        f = (xb[a, :, :2] - xb[b, :, :2]) - c.dref[(a, b)][m + 1 : m + N + 1]
        q[c.X[a, :, :2]] += 2 * L * f
        q[c.X[b, :, :2]] -= 2 * L * f
    l, u = np.zeros(c.nz), np.zeros(c.nz)
    l[c.U], u[c.U] = c.p.tau_lb - tau_nom, c.p.tau_ub - tau_nom
    l[c.Sb], u[c.Sb] = c.xb_lb - xb[..., 3:], c.xb_ub - xb[..., 3:]
    l[c.So], u[c.So] = -np.inf, np.inf
    for o, ob in enumerate(c.obstacles):
        if ob is None:
            continue
        for b in range(nV):
            sigma = c._sides[b, o]  # chosen by the vectorised call just before
            n_k, b_k = ob.halfplanes(xb[b, :, :2], starboard_normal(xr[b, :, 2]), sigma)
            l[c.So[b, :, o]] = b_k - np.einsum("ij,ij->i", n_k, xb[b, :, :2])
    return q, l, u


def test_vectorised_qp_vectors_match_loops():
    """The vectorised q, l, u (triangle: three edges, obstacle seen) equal the per-edge and
    per-block loops, and the in-place matrix write equals the permuted concatenation."""
    sc = load_scenario(scenario_path("triangle_obstacle"))
    c = LQMPC(solver="osqp")
    c.reset(Setup.for_vehicle(sc, 0))
    rng = np.random.default_rng(2)
    m = 90  # the obstacle is in view at t = 45 s
    t = m * sc.mpc.T
    xbar = c.xref[m : m + c.N + 1].transpose(1, 0, 2) + rng.normal(size=(c.nV, c.N + 1, 6)) * 0.5
    tau_nom = c.tref[m : m + c.N].transpose(1, 0, 2) + rng.normal(size=(c.nV, c.N, 2))
    c._see(sc.visible_obstacles(t))
    assert c.obstacles[0] is not None and len(c.edges) == 3
    q, l, u, nrm = c._vectors(t, m, xbar, tau_nom)
    q2, l2, u2 = _vectors_loop(c, m, xbar, tau_nom)
    np.testing.assert_allclose(q, q2, rtol=1e-13, atol=1e-12)
    np.testing.assert_array_equal(l, l2)
    np.testing.assert_array_equal(u, u2)
    Phi, Psi = rng.normal(size=(c.nV, c.N, 6, 6)), rng.normal(size=(c.nV, c.N, 6, 2))
    np.testing.assert_array_equal(c.qp.write_A(Phi, Psi, nrm).copy(), c.qp.A_values(Phi, Psi, nrm))


@pytest.mark.parametrize("scenario,vehicle", [("side_by_side", 0), ("side_by_side", 1), ("triangle_obstacle", 2)])
def test_compiled_qp_vectors_equal_the_numpy_statement(scenario, vehicle):
    """The compiled q, l, u (:func:`reachmpc.lqmpc.assembly.qp_vectors`) equal the vectorised
    NumPy statement it replaced, on perturbed nominals with headings across the wrap, for a pair
    (one edge) and a triangle with the obstacle in view (three edges, obstacle rows), and without
    any edge (a formation of one); the compiled matrix scatter equals the permuted values."""
    sc = load_scenario(scenario_path(scenario))
    if vehicle == 1:  # one vehicle, no formation edge
        sc = sc.with_(formation=type(sc.formation)(offsets=((0.0, 0.0),), edges=(), weight=sc.formation.weight))
    c = LQMPC(solver="osqp")
    c.reset(Setup.for_vehicle(sc, 0))
    rng = np.random.default_rng(7 + vehicle)
    m = 90
    t = m * sc.mpc.T
    for trial in range(3):
        xbar = c.xref[m : m + c.N + 1].transpose(1, 0, 2) + rng.normal(size=(c.nV, c.N + 1, 6)) * (0.5 + trial)
        xbar[..., 2] += np.pi * trial  # heading errors across the wrap
        tau_nom = c.tref[m : m + c.N].transpose(1, 0, 2) + rng.normal(size=(c.nV, c.N, 2))
        if scenario == "triangle_obstacle":
            c._see(sc.visible_obstacles(t))
            assert c.obstacles[0] is not None
        sides = c._sides.copy()
        q, l, u, nrm = c._vectors(t, m, xbar, tau_nom)
        c._sides[:] = sides  # the passing sides as the first call found them
        q2, l2, u2, nrm2 = c._vectors_numpy(t, m, xbar, tau_nom)
        np.testing.assert_allclose(q, q2, rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(l, l2)
        np.testing.assert_array_equal(u, u2)
        np.testing.assert_array_equal(nrm, nrm2)
    Phi, Psi = rng.normal(size=(c.nV, c.N, 6, 6)), rng.normal(size=(c.nV, c.N, 6, 2))
    np.testing.assert_array_equal(c.qp.write_A(Phi, Psi, nrm).copy(), c.qp.A_values(Phi, Psi, nrm))


def test_shifted_warm_start_moves_each_step_forward():
    sc = side_by_side(mpc=MPCSection(horizon=4, T=0.5))
    c = LQMPC(solver="osqp")
    c.reset(Setup.for_vehicle(sc, 0))
    z = np.arange(c.nz, dtype=float)
    for s in (1, 2, 9):
        w = c.qp.shifted(z, s)
        for idx in (c.X, c.U, c.Sb):
            k = np.minimum(np.arange(c.N) + s, c.N - 1)
            np.testing.assert_array_equal(w[idx], z[idx[:, k]])


@pytest.mark.parametrize("scenario,noise", [("side_by_side", (0.0, 0.25)), ("triangle_obstacle", (0.0, 0.1))])
def test_closed_loop_unchanged_within_qp_tolerance(scenario, noise):
    """The new path (compiled rollout, shifted warm start, OSQP_SETTINGS, the equilibration
    computed once) against the old one (NumPy rollout, zero primal warm start, the old settings,
    OSQP's equilibration at every update) on a fixed seed: both solve every
    QP to the same tolerance (1e-4), so trajectories agree to well below the formation scale
    and the metrics to 0.1 %."""
    from reachmpc.lqmpc.controller import OSQP_SETTINGS_BEFORE
    from reachmpc.mission.scenario import NoiseSection

    sc = load_scenario(scenario_path(scenario)).with_(duration=50.0, noise=NoiseSection(*noise))
    new = simulate(sc, lambda i: LQMPC(solver="osqp"), seed=3)
    old = simulate(sc, lambda i: LQMPC(solver="osqp", rollout="reference", warm_start="zero", scaling="osqp",
                                      osqp_settings=OSQP_SETTINGS_BEFORE), seed=3)
    assert_closed_loops_agree(new, old)


def assert_closed_loops_agree(new, old):
    """Two runs of the same mission and seed whose QPs are solved to within 1e-4 of each other:
    no fallback, positions within 1 cm, headings within 1 mrad, every metric within 0.1 %, the
    same collisions."""
    assert new.fallback_count == old.fallback_count == 0
    assert np.max(np.abs(new.x[..., :2] - old.x[..., :2])) < 1e-2
    assert np.max(np.abs(new.x[..., 2] - old.x[..., 2])) < 1e-3
    mn, mo = metrics(new), metrics(old)
    for k in mn:
        assert abs(mn[k] - mo[k]) <= 1e-3 * abs(mo[k]) + 1e-9, (k, mn[k], mo[k])
    assert new.collisions == old.collisions


def test_ruiz_equilibration_balances_the_kkt_columns():
    """qp.ruiz_equilibration, the scaling the LQ MPC's QP is set up with once: on a problem whose
    variables and rows span twelve orders of magnitude, the passes drive every column of the
    scaled KKT matrix ``[[c D P D, D A' E], [E A D, 0]]`` and every row of ``E A D`` to unit
    infinity norm (the fixed point of Ruiz's iteration), with ``P``'s mean column norm 1."""
    import scipy.sparse as sps

    from reachmpc.lqmpc.qp import ruiz_equilibration

    rng = np.random.default_rng(0)
    n, m = 30, 40
    s = 10.0 ** rng.uniform(-3, 3, n)
    M = rng.normal(size=(n, n))
    P = (M @ M.T) * np.outer(s, s)
    A = sps.random(m, n, density=0.2, random_state=1).toarray() * 10.0 ** rng.uniform(-3, 3, (m, 1)) * s

    def spread(passes):
        D, E, c = ruiz_equilibration(sps.csc_matrix(P), sps.csc_matrix(A), passes)
        assert np.all(D > 0) and np.all(E > 0) and c > 0
        Ps, As = c * D[:, None] * P * D[None, :], E[:, None] * A * D[None, :]
        col = np.maximum(np.abs(Ps).max(0), np.abs(As).max(0))
        row = np.abs(As).max(1)[np.abs(A).max(1) > 0]
        assert np.mean(np.abs(Ps).max(0)) == pytest.approx(1.0)
        return col, row

    col0 = np.maximum(np.abs(P).max(0), np.abs(A).max(0))
    assert col0.max() / col0.min() > 1e5
    col, row = spread(40)
    assert 0.9 < col.min() and col.max() < 1.2
    assert 0.8 < row.min() and row.max() < 1.0 + 1e-9
    col3, _ = spread(3)  # the passes the controller uses: already within a factor of 20
    assert col3.max() / col3.min() < 20.0


@pytest.mark.parametrize("scenario", ["side_by_side", "triangle_obstacle"])
def test_fixed_equilibration_returns_the_unscaled_solution_and_duals(scenario):
    """The QP scaled once at setup (``scaling="once"``, the default) and OSQP's own equilibration
    at every update (``"osqp"``) solve the same first QP of a mission, solved tightly, to the
    same primal and dual solution: the fixed scaling is undone on the way out, duals included."""
    sc = load_scenario(scenario_path(scenario))
    tight = dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=200000, polishing=True)
    out = {}
    for s in ("once", "osqp"):
        c = LQMPC(solver="osqp", osqp_settings=tight, scaling=s)
        c.reset(Setup.for_vehicle(sc, 0))
        d = c.step(0.0, sc.initial_states()[0], [])
        assert not d.fallback
        out[s] = c.qp_data()[-1], c.qp_dual(), c.qp.prescale
    assert out["once"][2] and not out["osqp"][2]
    np.testing.assert_allclose(out["once"][0], out["osqp"][0], atol=1e-6)
    np.testing.assert_allclose(out["once"][1], out["osqp"][1], atol=1e-5 * max(1.0, np.abs(out["osqp"][1]).max()))


# ------------------------------------------------------------------ issue 13: OSQP's C output
def _lq(sc):
    c = LQMPC(solver="osqp")
    c.reset(Setup.for_vehicle(sc, 0))
    return c


def test_osqp_kkt_message_never_reaches_the_terminal_and_is_counted(capfd, monkeypatch):
    """A matrix update OSQP cannot factorise (Phi scaled by 1e200: the KKT pivots overflow) makes
    its C code print "new KKT matrix is not quasidefinite"; the controller keeps it off fd 1 and 2,
    counts it, falls back to the shifted plan with a valid command, and the next step solves."""
    import osqp

    sc = side_by_side(duration=10.0)
    probe = _lq(sc)
    bad = probe.qp._Ax.copy()
    bad[probe.qp._pos_phi] *= 1e200
    # the unguarded call does print (so the property below is not vacuous) ...
    flag = probe.qp._ext.update_data_mat(P_x=None, P_i=None, A_x=bad, A_i=None)
    out = capfd.readouterr()
    assert flag and "not quasidefinite" in out.out + out.err

    c = _lq(sc)
    x0 = sc.initial_states()[0]
    d0 = c.decide(0.0, x0, [])
    assert d0.fallback is None and c.osqp_statuses == {"solved": 1}
    real = c.qp.write_A
    monkeypatch.setattr(c.qp, "write_A", lambda *a: real(*a) * np.where(
        np.isin(np.arange(c.qp._Ax.size), c.qp._pos_phi), 1e200, 1.0))
    d1 = c.decide(0.5, x0, [])
    out = capfd.readouterr()
    assert out.out == "" and out.err == ""  # ... the guarded one does not
    assert d1.fallback == "qp_kkt_not_quasidefinite" and c.osqp_statuses["kkt_not_quasidefinite"] == 1
    assert np.all(np.isfinite(d1.tau)) and np.all(d1.tau >= LAUV.tau_lb) and np.all(d1.tau <= LAUV.tau_ub)
    assert d1.info["osqp_statuses"]["kkt_not_quasidefinite"] == 1
    monkeypatch.setattr(c.qp, "write_A", real)
    d2 = c.decide(1.0, x0, [])
    assert d2.fallback is None and c.qp.update_ok and c.osqp_statuses["solved"] >= 2
    assert sum(c.osqp_statuses.values()) == c.n_solves == 3  # 2 solves + 1 refused update (no solve)
    assert isinstance(osqp.OSQP, type)  # the module-level import is the one the QP uses
    import sys

    assert sys.stdout is not c.qp._quiet.sink  # restored


def test_osqp_statuses_count_every_solve_of_a_mission():
    sc = side_by_side(duration=10.0)
    ctrls = [_lq(sc) for _ in range(sc.n)]
    res = simulate(sc, ctrls)
    for c in ctrls:
        assert sum(c.osqp_statuses.values()) == c.n_solves > 0
    n_fb = sum(bool(f) for step in res.fallbacks for f in step)
    assert sum(c.osqp_statuses.get("solved", 0) for c in ctrls) == sum(c.n_solves for c in ctrls) - n_fb


def test_sqp_iterations_converge_to_a_fixed_point_of_the_linearisation():
    """``sqp_iterations = n``: each pass re-linearises (2.4) about the plan the one before solved, so
    the plans of n and n + 1 passes approach each other (sequential QP converging on the nonlinear
    MPC's optimum); 1 pass is the default controller, bit for bit. From 3 m off and 0.5 rad of
    heading error (measured: the first plan change 0.47 N, the fourth 0.0074 N)."""
    from reachmpc.mission.scenario import FormationSection

    sc = side_by_side(formation=FormationSection(offsets=((0.0, -5.0),), edges=()), initial_error=(0.0, 3.0, 0.5))
    x0 = sc.initial_states()[0]
    plans = []
    for n in range(1, 6):
        c = LQMPC(sqp_iterations=n)
        c.reset(Setup.for_vehicle(sc, 0))
        c.decide(0.0, x0)
        plans.append(c.plan_tau[0].copy())
    d = [np.abs(b - a).max() for a, b in zip(plans, plans[1:])]
    assert d[0] > 0.05  # the re-linearisation matters this far from the reference
    assert d[3] < 0.1 * d[0] and d[2] < 0.5 * d[0]
    ref = LQMPC()  # the default: one pass
    ref.reset(Setup.for_vehicle(sc, 0))
    ref.decide(0.0, x0)
    np.testing.assert_array_equal(ref.plan_tau[0], plans[0])
    for bad in (0, 1.5, True, "3"):
        with pytest.raises(ValueError, match="sqp_iterations"):
            LQMPC(sqp_iterations=bad)
