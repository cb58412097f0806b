"""The linear-regime core of the value (reachmpc.reachset.lqr_core, docs/design.md 7.2)."""

import math

import numpy as np
import pytest

from reachmpc.control.interface import Setup
from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.reachset import lqr_core as lc
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.problems import PROBLEMS
from reachmpc.vehicle.model import get_params, jacobians
from small_table import build_small_table
from test_reachset_mpc import assert_fused_equals_reference


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def test_scalar_discounted_riccati_closed_form():
    """dx/dt = a x + b w, cost q x^2 + r w^2 discounted at lam: P = r (a' + sqrt(a'^2 + b^2 q / r)) / b^2
    with a' = a - lam / 2 (the stationary HJB equation with V = P x^2)."""
    for a, b, q, r, lam in ((0.0, 1.0, 1.0, 1.0, 0.0), (-0.4, 0.05, 2.0, 0.02, 0.1), (0.3, 2.0, 0.5, 3.0, 0.5)):
        ap = a - lam / 2
        P = lc.discounted_riccati(np.array([[a]]), np.array([[b]]), np.array([[q]]), [r], lam)[0, 0]
        assert P == pytest.approx(r * (ap + math.sqrt(ap * ap + b * b * q / r)) / (b * b), rel=1e-9)


def test_six_state_linearisation_is_the_model_jacobian():
    """The slot-frame full6 problem linearised at the straight cruise equals (2.1)'s analytic
    Jacobian at the trim state (velocity rows; position rows rotated into the slot frame at e = 0)."""
    p = get_params("LAUV")
    U = 1.0
    prob = PROBLEMS["full6"].build(p, U, (1.0, 1.0, 2.0), (0.02, 0.2), 0.0)
    A, B = lc.linearise(prob)
    Am, Bm = jacobians(np.array([0.0, 0.0, 0.0, U, 0.0, 0.0]), np.array([p.trim_thrust(U), 0.0]), p)
    assert np.allclose(A, Am, atol=1e-6) and np.allclose(B, Bm, atol=1e-6)


def test_table_value_near_origin_has_the_riccati_curvature(tmp_path):
    """Independent check of the HJB solve: the kinematic3 value's curvature at e = 0 is the
    discounted LQR ``P3`` of the same problem (least-squares quadratic fit on the nodes within
    1.5 m and 0.4 rad; 0.5 m grid without the adversarial slot turn, 3 s to build). Measured
    (2-core dev box): along 1.11 / cross 2.70 / heading 11.4 / cross-heading 3.32 against P3's
    0.97 / 2.79 / 12.4 / 3.68, and 1.07 / 2.70 / 11.6 / 3.34 on a grid twice as fine."""
    tb = OnlineTable.from_tables(build_small_table(
        tmp_path / "fine", **{"grid.e_along": [-6.0, 6.0, 25], "grid.e_cross": [-6.0, 6.0, 25], "grid.e_psi": 32,
                              "solver.omega_max": 0.0, "solver.max_time": 300.0}))
    P3, _ = lc.cores(tb.spec)
    ea, ec, ep = (g.ravel() for g in np.meshgrid(*tb.grid.coordinate_vectors, indexing="ij"))
    ep = (ep + np.pi) % (2 * np.pi) - np.pi
    m = (np.abs(ea) <= 1.5) & (np.abs(ec) <= 1.5) & (np.abs(ep) <= 0.4)
    X = np.stack([np.ones(m.sum()), ea[m] ** 2, ec[m] ** 2, ep[m] ** 2, 2 * ec[m] * ep[m], ea[m], ec[m], ep[m]], 1)
    coef = np.linalg.lstsq(X, tb.V.ravel()[m], rcond=None)[0]
    for got, want in zip(coef[1:5], (P3[0, 0], P3[1, 1], P3[2, 2], P3[1, 2])):
        assert got == pytest.approx(want, rel=0.2), (coef, P3)


def test_residual_of_an_exactly_quadratic_table_is_zero(table):
    """A table equal to its own linearisation leaves nothing to interpolate: the residual vanishes and
    the online read is the six-state core alone."""
    P_tab, P6 = lc.cores(table.spec)
    import copy

    q = lc.grid_quadratic(P_tab, table.grid.coordinate_vectors, table.periodic)
    fake = copy.copy(table)
    fake.V = q
    D, P6b = lc.residual_table(fake)
    assert np.abs(D).max() < 1e-9 * np.abs(q).max() and np.array_equal(P6, P6b)
    assert np.all(np.linalg.eigvalsh(P6) > 0)


@pytest.mark.parametrize("modes", [False, True])
def test_core_kernel_equals_reference(table, modes, tmp_path_factory):
    """The compiled step with ``lqr_core`` equals the NumPy candidate_costs to 1e-9 (vehicle 1 of the
    pair: formation term; with ``modes`` the formation-in-value tables of sec. 7.1)."""
    sc = load_scenario(scenario_path("side_by_side"))
    vt = ()
    if modes:
        from reachmpc.reachset.job_config import load_config
        from reachmpc.reachset.precompute import run_precompute
        from small_table import ROOT, SMALL

        # the pair's mode at the default accounting: Q + 2 (2 L) (docs/design.md 10.27)
        out = tmp_path_factory.mktemp("t") / "n4"
        run_precompute(load_config(ROOT / "precompute/formation_n4.toml", SMALL), out, progress=False,
                       log=lambda *a: None)
        vt = (OnlineTable.from_tables(out),)
    c = ReachSetController(table, value_tables=vt, table_dtype="float64")
    c.reset(Setup.for_vehicle(sc, 1))
    assert c.lqr_core and c._Vstack.shape[0] == (2 if modes else 1)  # the default read
    assert_fused_equals_reference(table, 4, [1.0, 1.0, 0.2, 0.1, 0.05, 0.05], value_tables=vt)


def test_core_at_the_slot_motion(table):
    """Linearised about the nominal straight cruise the slot-motion core is the straight core; about
    a turning, faster slot it is another positive definite matrix (the rotating frame couples
    along- and cross-track errors)."""
    sp = table.spec
    assert np.allclose(lc.core_at(sp, sp.U_s, 0.0), lc.cores(sp)[1], rtol=1e-6, atol=1e-9)
    P = lc.core_at(sp, 1.5, 0.2)
    assert np.all(np.linalg.eigvalsh(P) > 0) and abs(P[0, 1]) > 1e-3
    assert np.array_equal(lc.core_at(sp, 1.501, 0.2004), P)  # rounded to SPEED_STEP, TURN_STEP: cached


# --- the finite-horizon core (docs/design.md 7.3) ---------------------------------------------------
def test_scalar_finite_riccati_closed_form():
    """Time-to-go ``H``, ``V = 0`` at the horizon: for dx/dt = a x + b w and cost q x^2 + r w^2
    (discount lam, a' = a - lam / 2) the Riccati ODE dP/ds = 2 a' P - b^2 P^2 / r + q, P(0) = 0, has
    P(H) = q sinh(g H) / (g cosh(g H) - a' sinh(g H)), g = sqrt(a'^2 + b^2 q / r); large H gives
    the stationary (discounted) solution."""
    for a, b, q, r, lam, H in ((0.0, 1.0, 1.0, 1.0, 0.0, 0.7), (-0.4, 0.05, 2.0, 0.02, 0.0, 9.5),
                               (0.3, 2.0, 0.5, 3.0, 0.1, 4.0), (-1.0, 0.5, 1.0, 0.2, 0.2, 9.5)):
        ap = a - lam / 2
        g = math.sqrt(ap * ap + b * b * q / r)
        want = q * math.sinh(g * H) / (g * math.cosh(g * H) - ap * math.sinh(g * H))
        P = lc.finite_riccati(np.array([[a]]), np.array([[b]]), np.array([[q]]), [r], H, lam)[0, 0]
        assert P == pytest.approx(want, rel=1e-7)
    A, B, Q, R = np.array([[0.3]]), np.array([[2.0]]), np.array([[0.5]]), [3.0]
    assert lc.finite_riccati(A, B, Q, R, 200.0, 0.1) == pytest.approx(lc.discounted_riccati(A, B, Q, R, 0.1), rel=1e-7)
    with pytest.raises(ValueError, match="horizon"):
        lc.finite_riccati(A, B, Q, R, 0.0)


def _six_state_model():
    p = get_params("LAUV")
    six = PROBLEMS["full6"].build(p, 1.0, (1.0, 1.0, 2.0), (0.02, 0.2), 0.0)
    A, B = lc.linearise(six)
    return A, B, lc.state_weight(six), np.asarray(six.R, float)


def test_six_state_finite_riccati_equals_the_least_squares_optimum():
    """Independent of the Riccati equation: the finite-horizon LQ problem of the linearised vehicle
    (9.5 s, no terminal cost) as one least-squares problem over 190 zero-order-hold inputs of
    0.05 s (stacked prediction matrices, numpy lstsq, rectangle rule) has optimal cost
    ``x0' P(9.5) x0`` to the discretisation's O(dt) (measured: +0.6 % / +0.9 % at 0.05 s,
    +0.3 % / +0.5 % at 0.025 s) for two initial errors with velocities."""
    import scipy.linalg

    A, B, Qx, R = _six_state_model()
    H, n_st = 9.5, 190
    dt = H / n_st
    M = np.zeros((8, 8))
    M[:6, :6], M[:6, 6:] = A * dt, B * dt
    E = scipy.linalg.expm(M)
    Ad, Bd = E[:6, :6], E[:6, 6:]
    # x_k = Ad^k x0 + sum_{j<k} Ad^(k-1-j) Bd w_j, k = 0..n-1 (rectangle rule on [0, H))
    powers = [np.eye(6)]
    for _ in range(n_st):
        powers.append(Ad @ powers[-1])
    Sx = np.concatenate(powers[:n_st])
    Su = np.zeros((n_st, 6, n_st, 2))
    for lag in range(1, n_st):
        k = np.arange(lag, n_st)
        Su[k, :, k - lag, :] = powers[lag - 1] @ Bd
    Su = Su.reshape(6 * n_st, 2 * n_st)
    Wq = np.tile(np.sqrt(np.diag(Qx) * dt), n_st)
    G = np.vstack([Wq[:, None] * Su, np.diag(np.tile(np.sqrt(R * dt), n_st))])  # min |G w - h|^2
    X0 = np.array([[0.0, 3.0, 0.0, 0.0, 0.0, 0.0], [2.0, -1.0, 0.3, 0.2, 0.05, -0.1]]).T
    h = np.vstack([-Wq[:, None] * (Sx @ X0), np.zeros((2 * n_st, 2))])
    w = np.linalg.lstsq(G, h, rcond=None)[0]
    cost = np.sum((G @ w - h) ** 2, axis=0)
    P = lc.finite_riccati(A, B, Qx, R, H)
    want = np.einsum("ik,ij,jk->k", X0, P, X0)
    assert np.all(cost >= want) and np.all(cost < 1.015 * want), (cost, want)


def _pair_step_equilibrium(P_value, reply: bool):
    """Settled cross error of vehicle 0 (neighbour held 4 m off, linearised pair): the reach-set
    step ``min_w0 T w0'R w0 + T/2 y1'Q_J y1 + x1' P x1`` over one ZOH step T = 0.5 s, the
    neighbour's input trim (``reply`` False) or its joint-optimal first input."""
    import scipy.linalg as sl

    A, B, Qx, R = _six_state_model()
    T = 0.5
    AJ, BJ = sl.block_diag(A, A), sl.block_diag(B, B)
    D = np.zeros((2, 12))
    D[0, 0], D[0, 6], D[1, 1], D[1, 7] = 1, -1, 1, -1
    QJ, RJ = sl.block_diag(Qx, Qx) + D.T @ D, np.diag(np.tile(R, 2))
    M = np.zeros((16, 16))
    M[:12, :12], M[:12, 12:] = AJ * T, BJ * T
    E = sl.expm(M)
    Ad, Bd = E[:12, :12], E[:12, 12:]
    W = 0.5 * T * QJ + (P_value(AJ, BJ, QJ, np.diag(RJ)) if callable(P_value) else P_value)
    K = np.linalg.solve(T * RJ + Bd.T @ W @ Bd, Bd.T @ W @ Ad)
    Acl = Ad - Bd[:, 2:] @ K[2:] if reply else Ad
    K0 = np.linalg.solve(T * RJ[:2, :2] + Bd[:, :2].T @ W @ Bd[:, :2], Bd[:, :2].T @ W @ Acl)
    return -4.0 * K0[1, 7] / K0[1, 1], (Ad, Bd, QJ, RJ)


def test_finite_horizon_core_reproduces_the_lq_mpc_compromise_in_the_linear_regime():
    """Design 7.3: the LQ MPC's QP for the linearised pair (20 ZOH steps of 0.5 s, sampled output
    and formation cost, no terminal cost; its first-input gain from the backward Riccati recursion
    of that discrete problem) settles vehicle 0 at the point where its first input is trim. The
    reach-set step on the finite-horizon core ``P(9.5 s)`` with the neighbour's cooperative first
    input gives the same point within 0.01 m; the stationary discounted core, or a neighbour held
    at trim over the step (what the online step predicts), do not (measured: 0.99 LQ, 0.99 finite
    with reply, 1.07 discounted with reply, 1.15 finite held, 1.23 discounted held)."""
    fin = lambda A, B, Q, R: lc.finite_riccati(A, B, Q, R, 9.5)  # noqa: E731
    disc = lambda A, B, Q, R: math.exp(-0.05) * lc.discounted_riccati(A, B, Q, R, 0.1)  # noqa: E731
    e_fin, (Ad, Bd, QJ, RJ) = _pair_step_equilibrium(fin, reply=True)
    P = np.zeros((12, 12))
    for _ in range(20):  # the LQ MPC's 20-step problem, stage y_{k+1}' Q_J y_{k+1} + w_k' R w_k
        Pq = QJ + P
        K = np.linalg.solve(RJ + Bd.T @ Pq @ Bd, Bd.T @ Pq @ Ad)
        P = Ad.T @ Pq @ (Ad - Bd @ K)
    e_lq = -4.0 * K[1, 7] / K[1, 1]
    assert 0.8 < e_lq < 1.1
    assert abs(e_fin - e_lq) < 0.01, (e_fin, e_lq)
    assert abs(_pair_step_equilibrium(disc, reply=True)[0] - e_lq) > 0.05
    assert abs(_pair_step_equilibrium(fin, reply=False)[0] - e_lq) > 0.1


def test_finite_horizon_table_has_the_finite_riccati_curvature(tmp_path):
    """The ``[solver] horizon`` march (2.8) from V = 0 for exactly 9.5 s, undiscounted, against the
    Riccati ODE: the ratio of the fitted curvatures of the finite-horizon and the stationary
    tables (the grid's bias cancels; same fit as above) equals ``P3(9.5 s) / P3(stationary)``.
    Measured (2-core dev box): along 1.10 / cross 1.18 / heading 1.16 / cross-heading 1.18 against
    1.05 / 1.17 / 1.14 / 1.17. The table records what it is: ``spec.horizon``, discount 0, 9.5 s
    of solver time, and the online step's ``beta = 1``."""
    import json

    grid = {"grid.e_along": [-6.0, 6.0, 25], "grid.e_cross": [-6.0, 6.0, 25], "grid.e_psi": 32, "solver.omega_max": 0.0}
    fits, cores = {}, {}
    for tag, cfg, more in (("fin", "precompute/default.toml", {"solver.horizon": 9.5, "solver.discount": 0.0,
                                                               "solver.chunk_time": 2.0}),
                           ("inf", "precompute/default_stationary.toml", {"solver.max_time": 300.0})):
        folder = build_small_table(tmp_path / tag, config=cfg, **grid, **more)
        tb = OnlineTable.from_tables(folder)
        P3, _ = lc.cores(tb.spec)
        ea, ec, ep = (g.ravel() for g in np.meshgrid(*tb.grid.coordinate_vectors, indexing="ij"))
        ep = (ep + np.pi) % (2 * np.pi) - np.pi
        m = (np.abs(ea) <= 1.5) & (np.abs(ec) <= 1.5) & (np.abs(ep) <= 0.4)
        X = np.stack([np.ones(m.sum()), ea[m] ** 2, ec[m] ** 2, ep[m] ** 2, 2 * ec[m] * ep[m], ea[m], ec[m], ep[m]], 1)
        fits[tag] = np.linalg.lstsq(X, tb.V.ravel()[m], rcond=None)[0][1:5]
        cores[tag] = np.array([P3[0, 0], P3[1, 1], P3[2, 2], P3[1, 2]])
        if tag == "fin":
            man = json.loads((folder / "manifest.json").read_text())
            assert tb.spec.horizon == 9.5 and tb.spec.discount == 0.0
            assert man["summary"]["solver_time_s"] == pytest.approx(9.5) and man["summary"]["chunks"] == 5
            c = ReachSetController(tb)
            with pytest.warns(UserWarning, match="omega_max = 0 rad/s"):  # built without the slot's turn
                c.reset(Setup.for_vehicle(load_scenario(scenario_path("side_by_side")), 0))
            assert c.beta == 1.0
    want = cores["fin"] / cores["inf"]
    assert np.all(want[1:] > 1.1)  # the two values differ by more than the tolerance below
    np.testing.assert_allclose(fits["fin"] / fits["inf"], want, atol=0.06)


def test_horizon_config_and_spec_refuse_bad_values(table):
    from reachmpc.mission.config import ConfigError, as_dict
    from reachmpc.reachset.job_config import load_config
    from reachmpc.reachset.spec import TableSpec

    for over, msg in (({"solver.horizon": -1.0}, r"^solver\.horizon: must be > 0 s"),
                      ({"solver.horizon": float("inf")}, r"^solver\.horizon: must be a finite number"),
                      ({"solver.horizon": "long"}, r"^solver\.horizon: expected a number"),
                      ({"solver.discount": 0.0}, r"^solver\.discount: must be > 0 1/s \(0 only with solver\.horizon")):
        with pytest.raises(ConfigError, match=msg):
            load_config("precompute/default_stationary.toml", over)
    cfg = load_config("precompute/default.toml")
    assert cfg.solver.horizon == 9.5 and cfg.solver.discount == 0.0
    # the config digest of a stationary table does not see the new key (tables built before stay valid)
    assert "horizon" not in as_dict(load_config("precompute/default_stationary.toml").solver)
    spec = table.spec.to_dict()
    assert spec["horizon"] == 9.5 and spec["discount"] == 0.0  # the default table is the finite-horizon one
    spec = {**spec, "horizon": None, "discount": 0.1}  # as a stationary table records itself
    assert TableSpec.from_dict(spec).horizon is None
    with pytest.raises(ValueError, match=r"spec\.discount: must be a finite number > 0"):
        TableSpec.from_dict({**spec, "discount": 0.0})
    assert TableSpec.from_dict({**spec, "discount": 0.0, "horizon": 9.5}).horizon == 9.5
    with pytest.raises(ValueError, match=r"spec\.horizon: must be a finite number > 0"):
        TableSpec.from_dict({**spec, "horizon": -2.0})
