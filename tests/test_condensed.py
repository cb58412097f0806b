"""The condensed form of the LQ MPC's QP (reachmpc/lqmpc/condensed.py) against the sparse QP it
condenses: the same objective on the dynamics' solution set, the same equality-constrained optimum
(from the sparse QP's KKT system, solved independently), and the soft rows equal to the states."""

import numpy as np
import pytest

from reachmpc.control.interface import Setup
from reachmpc.lqmpc.condensed import condense, soft_rows
from reachmpc.lqmpc.controller import LQMPC
from reachmpc.mission.scenario import MPCSection, load_scenario, scenario_path


def _qp_after_one_step(name, horizon=8):
    """The sparse QP of vehicle 0's first step (3 m and 0.3 rad off its slot), its layout, and the
    dynamics read off its rows."""
    sc = load_scenario(scenario_path(name)).with_(mpc=MPCSection(horizon=horizon, T=0.5))
    c = LQMPC(solver="osqp")  # its sparse QP, condensed below
    c.reset(Setup.for_vehicle(sc, 0))
    x = sc.initial_states()[0] + np.array([1.0, 3.0, 0.3, 0.1, 0.05, 0.02])
    d = c.step(0.0, x, [])
    assert d.fallback is None
    P, q, A, l, u, _ = c.qp_data()
    X, U, Sb, So = c.qp.X, c.qp.U, c.qp.Sb, c.qp.So
    nV, N = X.shape[:2]
    Phi, Psi = np.zeros((nV, N, 6, 6)), np.zeros((nV, N, 6, 2))
    for b in range(nV):
        for k in range(N):
            assert np.allclose(A[np.ix_(X[b, k], X[b, k])], -np.eye(6))  # -dx_{k+1}
            Psi[b, k] = A[np.ix_(X[b, k], U[b, k])]
            if k:
                Phi[b, k] = A[np.ix_(X[b, k], X[b, k - 1])]
    W = P[np.ix_(X[:, 0].ravel(), X[:, 0].ravel())].copy()
    PU = np.diag(P)[U[0, 0]].copy()
    return dict(P=P, q=q, A=A, l=l, u=u, X=X, U=U, Sb=Sb, So=So, Phi=Phi, Psi=Psi, W=W, PU=PU, nV=nV, N=N)


def _condensed(d):
    nV, N = d["nV"], d["N"]
    nw = nV * N * 2
    H, f, G = np.full((nw, nw), np.nan), np.full(nw, np.nan), np.zeros((nV, N, N, 6, 2))
    condense(d["Phi"], d["Psi"], d["W"], d["PU"], np.ascontiguousarray(d["q"][d["X"]]),
             np.ascontiguousarray(d["q"][d["U"]]), H, f, G)
    return H, f, G


def _sparse_z(d, G, w):
    """The sparse QP's variables for inputs ``w``: states from ``G``, slacks zero."""
    nV, N = d["nV"], d["N"]
    z = np.zeros(d["q"].size)
    z[d["U"].ravel()] = w
    z[d["X"].ravel()] = np.einsum("bkjrc,bjc->bkr", G, w.reshape(nV, N, 2)).ravel()
    return z


@pytest.mark.parametrize("name", ["side_by_side", "triangle_obstacle"])  # 2 and 3 coupled blocks
def test_condensed_qp_is_the_sparse_qp_on_the_dynamics(name):
    d = _qp_after_one_step(name)
    H, f, G = _condensed(d)
    assert np.all(np.isfinite(H)) and np.allclose(H, H.T, atol=1e-12)
    assert np.linalg.eigvalsh(H).min() > 0
    eq = d["X"].ravel()  # the dynamics rows (rows mirror the variables)
    rng = np.random.default_rng(0)
    for _ in range(3):
        w = rng.normal(size=f.size)
        z = _sparse_z(d, G, w)
        assert np.abs(d["A"][eq] @ z).max() < 1e-11  # G's states solve the dynamics
        sparse_obj = 0.5 * z @ d["P"] @ z + d["q"] @ z
        dense_obj = 0.5 * w @ H @ w + f @ w
        assert dense_obj == pytest.approx(sparse_obj, rel=1e-11, abs=1e-9)
    # the equality-constrained optimum of the sparse QP (its KKT system, states and inputs free,
    # slacks at zero) has the condensed optimum -H^-1 f as its inputs
    keep = np.concatenate([d["X"].ravel(), d["U"].ravel()])
    P, q, Aeq = d["P"][np.ix_(keep, keep)], d["q"][keep], d["A"][np.ix_(eq, keep)]
    n, m = keep.size, eq.size
    K = np.block([[P, Aeq.T], [Aeq, np.zeros((m, m))]])
    sol = np.linalg.solve(K, np.concatenate([-q, np.zeros(m)]))
    u_kkt = sol[d["X"].size : n]
    np.testing.assert_allclose(np.linalg.solve(H, -f), u_kkt, rtol=1e-8, atol=1e-9)


def test_soft_rows_are_the_predicted_velocities_and_half_plane_values():
    d = _qp_after_one_step("triangle_obstacle")
    H, f, G = _condensed(d)
    nV, N = d["nV"], d["N"]
    nO = d["So"].shape[2]
    assert nO == 1
    rng = np.random.default_rng(1)
    nrm = rng.normal(size=(nV, N, nO, 2))
    rows = np.full((nV * N * (3 + nO), f.size), np.nan)
    soft_rows(G, nrm, rows)
    w = rng.normal(size=f.size)
    dx = np.einsum("bkjrc,bjc->bkr", G, w.reshape(nV, N, 2))
    v = rows @ w
    np.testing.assert_allclose(v[: nV * N * 3], dx[..., 3:].ravel(), atol=1e-12)
    np.testing.assert_allclose(v[nV * N * 3 :], np.einsum("bkoc,bkc->bko", nrm, dx[..., :2]).ravel(), atol=1e-12)


# ------------------------------------------------- the controller's default QP solver (DAQP)
TIGHT = dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=400000, polishing=True)


def _both(sc, t, state, obstacles=()):
    """The same first step by the condensed DAQP solve and by OSQP solved tightly on the sparse QP."""
    out = {}
    for solver, kw in (("daqp", {}), ("osqp", {"osqp_settings": TIGHT, "polish": "always"})):
        c = LQMPC(solver=solver, **kw)
        c.reset(Setup.for_vehicle(sc, 0))
        d = c.step(t, state, [], obstacles)
        assert d.fallback is None, (solver, d.fallback)
        out[solver] = c
    return out["daqp"], out["osqp"]


def test_daqp_step_is_the_sparse_qp_optimum_with_soft_rows_binding():
    """Above the soft surge bound (2.0 against 1.6 m/s) and beside an obstacle whose half-plane
    the nominal cuts, soft rows bind (their slacks are non-zero at the optimum): the condensed
    solve with its lazily added rows gives the tightly solved sparse QP's plan."""
    sc = load_scenario(scenario_path("side_by_side"))
    x = sc.initial_states()[0] + np.array([0.0, 2.0, 0.2, 1.0, 0.0, 0.0])  # u = 2.0 m/s
    dq, oq = _both(sc, 0.0, x)
    assert dq.qp.last_rows > 0 and dq.qp.statuses == {"solved": 1}
    np.testing.assert_allclose(dq.plan_tau, oq.plan_tau, atol=1e-5)
    np.testing.assert_allclose(dq.plan_x, oq.plan_x, atol=1e-5)
    tri = load_scenario(scenario_path("triangle_obstacle"))
    t = 60.0
    xr, _ = tri.reference_at(t)
    obs = tri.visible_obstacles(t)
    assert obs
    dq, oq = _both(tri, t, np.asarray(xr[0], float) + np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.0]), obs)
    assert dq.qp.last_rows > 0
    z = dq.qp.solve()[0]  # the same QP again, the slacks read off the solution
    assert np.abs(z[dq.So.ravel()]).max() > 1e-3  # an obstacle slack is non-zero at the optimum
    np.testing.assert_allclose(dq.plan_tau, oq.plan_tau, atol=1e-5)


def test_lazy_rows_give_the_same_optimum_from_any_starting_set():
    """The lazily added soft rows are exact: starting from no row, from every row, or from a
    random half gives the same optimum (a row left out and satisfied changes nothing)."""
    tri = load_scenario(scenario_path("triangle_obstacle"))
    t = 60.0
    xr, _ = tri.reference_at(t)
    c = LQMPC(solver="daqp")
    c.reset(Setup.for_vehicle(tri, 0))
    c.step(t, np.asarray(xr[0], float) + np.array([0.0, 0.3, 0.0, 1.0, 0.0, 0.0]), [], tri.visible_obstacles(t))
    qp = c.qp
    rng = np.random.default_rng(3)
    sols = []
    for start in (np.zeros(0, np.int64), np.arange(qp.nsoft), np.flatnonzero(rng.random(qp.nsoft) < 0.5)):
        qp._active = start
        z, _, info = qp.solve()
        assert info.status == "solved"
        sols.append(z)
    for z in sols[1:]:
        np.testing.assert_allclose(z, sols[0], atol=1e-7)


def test_rows_beyond_max_rounds_fail_the_qp_and_the_step_falls_back_to_the_shifted_plan():
    """With the re-solves capped below what the QP needs (soft rows binding from an empty start),
    the condensed QP reports ``row_rounds_exceeded`` instead of a wrong optimum, and the
    controller falls back as for any unsolved QP: named reason, the shifted previous plan, finite
    and inside the input box; the next solvable step solves again."""
    tri = load_scenario(scenario_path("triangle_obstacle"))
    t = 60.0
    xr, _ = tri.reference_at(t)
    c = LQMPC(solver="daqp")
    c.reset(Setup.for_vehicle(tri, 0))
    x = np.asarray(xr[0], float) + np.array([0.0, 0.3, 0.0, 1.0, 0.0, 0.0])
    d = c.step(t, x, [], tri.visible_obstacles(t))
    assert d.fallback is None
    before = c.plan_tau.copy()
    c.qp.max_rounds, c.qp._active = 1, np.zeros(0, np.int64)  # one box-only solve: violates soft rows
    d = c.step(t + c.T, x, [], tri.visible_obstacles(t + c.T))
    assert d.fallback == "qp_row_rounds_exceeded" and c.qp.statuses["row_rounds_exceeded"] == 1
    np.testing.assert_array_equal(c.plan_tau[:, :-1], before[:, 1:])  # the previous plan, one period on
    assert np.all(np.isfinite(d.tau)) and np.all(np.isfinite(c.plan_tau))
    assert np.all(c.plan_tau >= c._lb - 1e-12) and np.all(c.plan_tau <= c._ub + 1e-12)
    c.qp.max_rounds = 8
    assert c.step(t + 2 * c.T, x, [], tri.visible_obstacles(t + 2 * c.T)).fallback is None


@pytest.mark.parametrize("scenario,noise", [("side_by_side", (0.0, 0.25)), ("triangle_obstacle", (0.0, 0.1))])
def test_daqp_closed_loop_equals_osqp_within_its_tolerance(scenario, noise):
    """The condensed QP solved by DAQP against OSQP on the sparse QP (1e-4) on a fixed seed:
    the trajectories agree to well below the formation scale and the metrics to 0.1 %."""
    from test_lqmpc import assert_closed_loops_agree

    from reachmpc.mission.scenario import NoiseSection
    from reachmpc.sim.simulate import simulate

    sc = load_scenario(scenario_path(scenario)).with_(duration=50.0, noise=NoiseSection(*noise))
    assert_closed_loops_agree(simulate(sc, lambda i: LQMPC(solver="daqp"), seed=3),
                              simulate(sc, lambda i: LQMPC(solver="osqp"), seed=3))


def test_auto_takes_daqp_for_a_pair_and_osqp_for_three_blocks_but_with_an_obstacle_in_view():
    from reachmpc.lqmpc.condensed import CondensedQP
    from reachmpc.lqmpc.controller import CONDENSED_MAX_VARIABLES
    from reachmpc.lqmpc.qp import SparseQP

    for name, solver, cls in (("side_by_side", "daqp", CondensedQP), ("triangle_obstacle", "osqp", SparseQP)):
        sc = load_scenario(scenario_path(name))
        c = LQMPC()
        c.reset(Setup.for_vehicle(sc, 0))
        assert (c.nV * c.N * 2 <= CONDENSED_MAX_VARIABLES) == (solver == "daqp")
        assert c.qp_solver == solver and isinstance(c.qp, cls)
    # the triangle (three blocks) with its obstacle in view: DAQP for that step, OSQP after it
    t = 60.0
    xr, _ = sc.reference_at(t)
    d = c.step(t, np.asarray(xr[0], float), [], sc.visible_obstacles(t))
    assert d.fallback is None and d.info["qp_solver"] == "daqp" and isinstance(c.qp, CondensedQP)
    d = c.step(t + 0.5, np.asarray(sc.reference_at(t + 0.5)[0][0], float), [], ())
    assert d.fallback is None and d.info["qp_solver"] == "daqp"  # the obstacle stays in view once seen
    c = LQMPC(solver="daqp")  # forced
    c.reset(Setup.for_vehicle(sc, 0))
    assert c.qp_solver == "daqp" and isinstance(c.qp, CondensedQP)


def test_auto_with_an_obstacle_keeps_daqp_up_to_five_blocks_and_only_osqp_beyond():
    """The obstacle rule's size limit (CONDENSED_MAX_VARIABLES_OBSTACLE): the centre vehicle of a
    line abreast with two neighbours each side (five blocks, 200 inputs) keeps both solvers, with
    three each side (seven blocks, 280 inputs) only OSQP; without an obstacle both only OSQP."""
    from reachmpc.lqmpc.controller import CONDENSED_MAX_VARIABLES_OBSTACLE
    from reachmpc.mission.reference import Formation
    from reachmpc.mission.scenario import FormationSection

    tri = load_scenario(scenario_path("triangle_obstacle"))
    for n, k, kinds in ((5, 2, {"osqp", "daqp"}), (7, 3, {"osqp"})):
        line = Formation.line_abreast(n, spacing=10.0, neighbours=k)
        for obstacles, want in ((tri.obstacles, kinds), ((), {"osqp"})):
            sc = tri.with_(formation=FormationSection(offsets=line.offsets, edges=line.edges), obstacles=obstacles)
            c = LQMPC()
            c.reset(Setup.for_vehicle(sc, n // 2))
            assert c.nV == 2 * k + 1 and set(c._qps) == want, (n, k, obstacles)
            assert (c.nV * c.N * 2 <= CONDENSED_MAX_VARIABLES_OBSTACLE) == ("daqp" in kinds)


def test_solver_option_and_sparse_only_introspection_are_checked():
    with pytest.raises(ValueError, match="solver"):
        LQMPC(solver="cvxopt")
    sc = load_scenario(scenario_path("side_by_side"))
    c = LQMPC()
    c.reset(Setup.for_vehicle(sc, 0))
    c.step(0.0, sc.initial_states()[0], [])
    with pytest.raises(ValueError, match="solver='osqp'"):
        c.qp_data()
    d = c.qp.condensed()
    assert d["H"].shape == (c.nV * c.N * 2,) * 2 and np.all(d["lb"] <= d["ub"])
