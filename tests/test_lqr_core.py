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

        out = tmp_path_factory.mktemp("t") / "n2"
        run_precompute(load_config(ROOT / "precompute/formation_n2.toml", SMALL), out, progress=False,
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
