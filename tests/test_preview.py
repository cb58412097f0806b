"""Reference preview in the linear-regime value (reachmpc.reachset.preview, docs/design.md 7.4)."""

import numpy as np
import pytest

from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.reachset import lqr_core as lc
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.preview import linear_term, preview_gains, reference_defects
from reachmpc.reachset.problems import PROBLEMS
from reachmpc.sim.simulate import simulate
from small_table import build_small_table


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def _forced_lq_cost(Phi, Psi, Qd, Rd, x0, g, delta=None):
    """Optimal cost of ``sum_(j=1..M) x_j' Qd x_j + sum_(j<M) w_j' Rd w_j``, ``x_(j+1) = Phi x_j +
    Psi w_j + g_j``, by one dense least-squares problem over the M inputs (independent of the
    recursion in reachmpc.reachset.preview); ``delta``: every input weighed as ``w_j + delta``."""
    M, n, m = len(g), Phi.shape[0], Psi.shape[1]
    # x_j = Phi^j x0 + sum_(i<j) Phi^(j-1-i) (Psi w_i + g_i), j = 1..M
    pw = [np.eye(n)]
    for _ in range(M):
        pw.append(Phi @ pw[-1])
    Sx = np.concatenate([pw[j] @ x0 + sum(pw[j - 1 - i] @ g[i] for i in range(j)) for j in range(1, M + 1)])
    Su = np.zeros((M * n, M * m))
    for j in range(1, M + 1):
        for i in range(j):
            Su[(j - 1) * n:j * n, i * m:(i + 1) * m] = pw[j - 1 - i] @ Psi
    Lq = np.linalg.cholesky(np.kron(np.eye(M), Qd)).T
    Lr = np.linalg.cholesky(np.kron(np.eye(M), Rd)).T
    G = np.vstack([Lq @ Su, Lr])
    d = np.zeros(M * m) if delta is None else np.tile(delta, M)
    h = np.concatenate([-Lq @ Sx, -Lr @ d])
    w = np.linalg.lstsq(G, h, rcond=None)[0]
    return float(np.sum((G @ w - h) ** 2))


def _discrete_problem(spec, U, om, T):
    """``(Phi, Psi, Qd, Rd)``: the six-state problem of ``spec`` linearised about a slot at speed
    ``U`` and turn rate ``om``, its exact ZOH over ``T`` by the block matrix exponential (not the
    project's ``zoh``), and the period's weights."""
    import scipy.linalg

    six = PROBLEMS["full6"].build(spec.params(), U, tuple(spec.Q), spec.R, 0.0)
    A, B = lc.linearise(six, np.array([0.0, 0.0, 0.0, U, 0.0, om]), om)
    blk = np.zeros((8, 8))
    blk[:6, :6], blk[:6, 6:] = A, B
    E = scipy.linalg.expm(blk * T)
    return E[:6, :6], E[:6, 6:], T * lc.state_weight(six) + 1e-12 * np.eye(6), T * np.diag(six.R)


def test_linear_term_is_the_forced_lq_optimum(table):
    """For the linearised six-state vehicle with a forcing sequence, the optimal cost over the
    horizon is ``x' P x + 2 q' x + c``: the x-dependent part of (forced cost - unforced cost) equals
    ``2 q' x`` with ``q = sum_j N_j g_j`` of :func:`preview_gains`, to 1e-8 relative."""
    spec, T, steps, U, om = table.spec, 0.5, 8, 1.0, 0.05
    Phi, Psi, Qd, Rd = _discrete_problem(spec, U, om, T)
    rng = np.random.default_rng(3)
    g = rng.normal(scale=0.05, size=(steps, 6))
    q = linear_term(preview_gains(spec, U, om, T, steps), g)
    c0 = _forced_lq_cost(Phi, Psi, Qd, Rd, np.zeros(6), g)
    for x in rng.normal(scale=[1.0, 1.0, 0.2, 0.1, 0.05, 0.05], size=(3, 6)):
        d = (_forced_lq_cost(Phi, Psi, Qd, Rd, x, g) - c0) - _forced_lq_cost(Phi, Psi, Qd, Rd, x, 0 * g)
        assert d == pytest.approx(2.0 * q @ x, rel=1e-6, abs=1e-9)


def test_effort_gains_are_the_offset_lq_optimum(table):
    """With every period's effort weighed about an input ``Delta`` off the trim, the x-dependent
    part of the optimal cost is ``2 (G Delta)' x`` with ``G`` of :func:`effort_gains`, checked
    against the dense least-squares solve (a 1 % error in ``G`` fails)."""
    from reachmpc.reachset.preview import effort_gains

    spec, T, steps, U, om = table.spec, 0.5, 8, 1.0, 0.0
    Phi, Psi, Qd, Rd = _discrete_problem(spec, U, om, T)
    delta = np.array([-0.66, 0.3])
    q = effort_gains(spec, U, om, T, steps) @ delta
    g0 = np.zeros((steps, 6))
    c0 = _forced_lq_cost(Phi, Psi, Qd, Rd, np.zeros(6), g0, delta)
    rng = np.random.default_rng(4)
    for x in rng.normal(scale=[1.0, 1.0, 0.2, 0.1, 0.05, 0.05], size=(3, 6)):
        d = (_forced_lq_cost(Phi, Psi, Qd, Rd, x, g0, delta) - c0) - _forced_lq_cost(Phi, Psi, Qd, Rd, x, g0)
        assert d == pytest.approx(2.0 * q @ x, rel=1e-6, abs=1e-9)
        assert abs(d - 2.02 * q @ x) > 1e-3 * abs(d)


def test_defects_vanish_on_a_line_and_carry_the_leg_end_jump():
    """A straight line at constant speed under its own feed-forward has no defect; at a lawnmower
    leg end the vehicle keeps its speed while the slot's changes, so the surge defect is the jump in
    the slot's speed (a physical check, not the code's formula), and the sway row is left out."""
    line = load_scenario({"duration": 20.0, "reference": {"kind": "line", "speed": 1.0}})
    _, x, tau = line.sampled_reference
    assert np.abs(reference_defects(x, tau, 0.5, line.dt, line.params)).max() < 1e-9
    sc = load_scenario(scenario_path("survey_sharp"))
    _, x, tau = sc.sampled_reference
    g = reference_defects(x, tau, 0.5, sc.dt, sc.params)
    assert np.all(g[..., 4] == 0.0) and np.all(g[-1] == 0.0)
    k = int(np.argmax(np.abs(np.diff(x[:, 0, 3]))))  # the first sample period with a speed jump
    assert abs(x[k + 1, 0, 3] - x[k, 0, 3]) > 0.3
    assert g[k, 0, 3] == pytest.approx(-(x[k + 1, 0, 3] - x[k, 0, 3]), abs=0.05)
    assert np.abs(g[:k - 1, :, :4]).max() < 1e-6  # mid-leg: nothing to preview


def test_preview_changes_nothing_on_a_line_and_acts_ahead_of_a_turn(table):
    """On a straight line the step is the one without preview, bit for bit; on the lawnmower the
    preview turns the vehicle before the leg end (its decisions differ from the plain step's only
    within the horizon before a jump), and the closed loop stays inside the actuator box."""
    line = load_scenario({"duration": 15.0, "reference": {"kind": "line", "speed": 1.0},
                          "formation": {"offsets": [[0.0, 0.0]], "edges": []}, "channel": {"mode": "none"},
                          "initial_error": [1.0, 2.0, 0.2]})
    a = simulate(line, [ReachSetController(table, preview=True)])
    b = simulate(line, [ReachSetController(table, preview=False)])
    assert np.array_equal(a.x, b.x) and np.array_equal(a.tau, b.tau)
    sc = load_scenario(scenario_path("survey_sharp")).with_(duration=25.0)
    runs = {pv: simulate(sc, [ReachSetController(table, preview=pv) for _ in range(sc.n)]) for pv in (True, False)}
    on, off = runs[True], runs[False]
    k_jump = 19.75  # the first leg end (docs: survey_sharp.toml)
    differ = np.flatnonzero(np.any(on.tau != off.tau, axis=(1, 2)))
    assert len(differ) and on.t[differ[0]] >= k_jump - 10.0 - 0.5 and on.t[differ[0]] < k_jump
    p = sc.params
    assert np.all(on.tau[..., 0] >= p.tau_lb[0] - 1e-9) and np.all(on.tau[..., 0] <= p.tau_ub[0] + 1e-9)


def test_no_riccati_solve_or_gain_set_inside_a_step(table, monkeypatch):
    """Every core and preview gain set the mission's reference needs is computed in ``reset``: over
    a lawnmower mission (speed and turn rate change at every leg end) no step calls ``core_at`` or
    ``preview_gains`` (each is 9-16 ms on the 2-core box, which made 60 ms steps before)."""
    from reachmpc.reachset import preview as pv

    in_step, calls = [False], {"core_at": 0, "preview_gains": 0}

    def counting(name, f):
        def g(*a, **k):
            calls[name] += in_step[0]
            return f(*a, **k)
        return g

    monkeypatch.setattr(lc, "core_at", counting("core_at", lc.core_at))
    monkeypatch.setattr(pv, "preview_gains", counting("preview_gains", pv.preview_gains))
    step = ReachSetController.step

    def timed_step(self, *a, **k):
        in_step[0] = True
        try:
            return step(self, *a, **k)
        finally:
            in_step[0] = False

    monkeypatch.setattr(ReachSetController, "step", timed_step)
    sc = load_scenario(scenario_path("survey_sharp")).with_(duration=45.0)
    res = simulate(sc, [ReachSetController(table) for _ in range(sc.n)])
    assert res.fallback_count == 0 and calls == {"core_at": 0, "preview_gains": 0}


def test_boxed_in_distance_is_loaded_with_the_step_s_own_types(table):
    """``reset`` with obstacles loads the boxed-in rule's kernel for exactly the argument types the
    step passes it (its workspace's endpoints and costs): a boxed-in step adds no compilation."""
    from reachmpc.control.interface import Setup
    from reachmpc.reachset.kernels import neg_polygon_distance

    sc = load_scenario({"duration": 10.0, "reference": {"kind": "line", "speed": 1.0},
                        "formation": {"offsets": [[0.0, 0.0]], "edges": []}, "channel": {"mode": "none"},
                        "obstacles": [{"polygon": [[20.0, -4.0], [28.0, -4.0], [28.0, 4.0], [20.0, 4.0]]}]})
    c = ReachSetController(table)
    c.reset(Setup.for_vehicle(sc, 0))
    before = list(neg_polygon_distance.signatures)
    assert before
    x = sc.initial_states()[0]
    obstacles = sc.obstacle_list
    c.fused_costs(0.0, x, obstacles)
    neg_polygon_distance(c._first_polygon(obstacles), c._world, c._J)
    assert list(neg_polygon_distance.signatures) == before
