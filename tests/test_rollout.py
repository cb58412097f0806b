"""The rollout of the reach-set step (docs/design.md 10.23, reachmpc/reachset/rollout.py): with
one candidate it is the step itself; it never applies a candidate whose rollout costs more than
another's it flew; a neighbour without messages is held at its slot; bad options fail in one line."""

import numpy as np
import pytest

from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.sim.simulate import simulate
from small_table import build_small_table


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def _pair(table, duration=3.0, **kw):
    sc = load_scenario(scenario_path("side_by_side")).with_(duration=duration)
    ctrls = [ReachSetController(table, **kw) for _ in range(2)]
    return sc, simulate(sc, ctrls, seed=0), ctrls


def test_one_candidate_is_the_step_itself(table):
    """rollout = 1 flies the step's own argmin only: the closed loop is the plain step's, bit for
    bit, and every step reports its rollout."""
    _, plain, _ = _pair(table)
    _, one, _ = _pair(table, rollout=1, rollout_periods=2, rollout_beyond=0.0)
    np.testing.assert_array_equal(one.x, plain.x)
    runs = [inf["rollout"] for row in one.infos for inf in row if "rollout" in inf]
    assert len(runs) >= len(one.infos)  # both vehicles at nearly every step (beyond 0)
    assert all(r["candidates"] == 1 and not r["changed"] for r in runs)


def test_the_applied_candidate_has_the_least_rollout_cost(table):
    """At a mid-transient state the rollout applies the candidate whose flown cost is the least
    of the M it flew, and that differs from the step's own choice here (the transient of the
    Table 2.1 pair, vehicle 1 answering vehicle 0's 3 m offset)."""
    sc, res, ctrls = _pair(table, duration=2.0, rollout=6, rollout_periods=3, rollout_beyond=0.0)
    c = ctrls[1]
    ro = c._rollout
    t = 1.5  # the mission's last step: vehicle 1's model of vehicle 0 is stamped at or before it
    state = res.x[int(round(t / sc.dt)), 1]
    J, _, world, _, _ = c.fused_costs(t, state)
    J, world = J.copy(), world.copy()
    k0 = int(np.argmin(J))
    k, info = ro.choose(t, state, J, world, k0)
    nbr = ro.neighbour_states(t)
    assert nbr, "vehicle 1 holds vehicle 0's message by then"
    top = ro.candidates(J, k0)  # their choice: test_candidates_spread_over_the_box_in_order_of_cost
    assert len(top) == 6 and top[0] == k0
    costs = {q: ro.cost(t, state, nbr, c.table.controls[q], world[q].copy()) for q in top}
    assert k in costs and costs[k] == min(costs.values())
    assert info["rollout"]["cost"] == pytest.approx(costs[k], rel=1e-12)


def test_the_deadline_flies_the_steps_own_choice_first_and_stops(table):
    """A deadline already passed leaves only the step's own choice flown: the closed loop is the
    plain step's, bit for bit, each rollout reports itself truncated after one candidate; with no
    deadline (None) every candidate is flown, and a 0.8 T deadline this short rollout never meets
    gives that closed loop exactly."""
    _, plain, _ = _pair(table, duration=2.0)
    _, late, _ = _pair(table, duration=2.0, rollout=6, rollout_periods=3, rollout_beyond=0.0, rollout_budget=0.0)
    np.testing.assert_array_equal(late.x, plain.x)
    runs = [inf["rollout"] for row in late.infos for inf in row if "rollout" in inf]
    assert runs and all(r["candidates"] == 1 and r["truncated"] and not r["changed"] for r in runs)
    _, free, _ = _pair(table, duration=2.0, rollout=6, rollout_periods=3, rollout_beyond=0.0, rollout_budget=None)
    _, timed, _ = _pair(table, duration=2.0, rollout=6, rollout_periods=3, rollout_beyond=0.0)
    runs = [inf["rollout"] for row in free.infos for inf in row if "rollout" in inf]
    assert runs and all(r["candidates"] == 6 and not r["truncated"] for r in runs)
    assert any(r["changed"] for r in runs)  # so the deadline's closed loop above is a different one
    np.testing.assert_array_equal(timed.x, free.x)


def test_candidates_spread_over_the_box_in_order_of_cost(table):
    """The candidates flown: the step's own choice, then by the one-step cost those more than
    ``spread`` from every one taken (inputs over the actuator limits), none skipped without a
    nearer one taken before it; spread 0: the M of least cost."""
    sc, _, ctrls = _pair(table, duration=1.0, rollout=8, rollout_periods=2, rollout_spread=0.3)
    ro, p = ctrls[1]._rollout, sc.params
    u = table.controls[:, 0, :] / np.array([p.tau_u_max, p.tau_r_max])
    rng = np.random.default_rng(3)
    for _ in range(20):
        J = rng.normal(size=len(table.controls))
        J[rng.random(J.size) < 0.3] = np.inf
        k0 = int(rng.choice(np.flatnonzero(np.isfinite(J))))
        top = ro.candidates(J, k0)
        assert top[0] == k0 and len(top) == len(set(top)) and len(top) <= 8
        assert all(np.isfinite(J[q]) for q in top)
        dist = np.hypot(*(u[top][:, None, :] - u[top][None, :, :]).transpose(2, 0, 1))
        assert np.all(dist[~np.eye(len(top), dtype=bool)] > 0.3)
        for a, b in zip(top[1:], top[2:]):  # taken in order of cost after the first
            assert J[a] <= J[b]
        last = J[top[-1]] if len(top) == 8 else np.inf
        for q in np.flatnonzero(np.isfinite(J) & (J < last)):  # each cheaper one skipped: too near one taken
            if q not in top:
                assert np.min(np.hypot(*(u[top] - u[q]).T)) <= 0.3
        ro.spread = 0.0
        ranked = [int(q) for q in np.argsort(J, kind="stable") if np.isfinite(J[q]) and q != k0]
        assert ro.candidates(J, k0) == [k0] + ranked[:7]
        ro.spread = 0.3


def test_far_is_per_member(table):
    """The rollout runs while any member (the vehicle or a neighbour with data) is more than
    `rollout_beyond` metres off its slot, and not on the slots; without a neighbour's message it
    flies the vehicle alone, the neighbour held at its slot (the step's own assumption)."""
    sc, res, ctrls = _pair(table, duration=1.5, rollout=2, rollout_periods=1, rollout_beyond=1.0)
    ro = ctrls[1]._rollout
    xr, _ = sc.reference_at(1.0)
    assert not ro.far(1.0, xr[1], {0: (xr[0], np.zeros((1, 2)))})
    off = xr[0].copy()
    off[1] += 1.5
    assert ro.far(1.0, xr[1], {0: (off, np.zeros((1, 2)))})
    J = np.zeros(len(ctrls[1].table.controls))
    J[7] = -1.0
    for m in ctrls[1].models.values():
        m.stamp = None  # no message from the neighbour
    assert ro.neighbour_states(1.0) == {}
    assert ro.choose(1.0, xr[1], J, np.zeros((len(J), 6)), 7) == (7, {})  # on its slot: no rollout
    calls = []
    orig = ro._shadow
    ro._shadow = lambda j, *a: calls.append(j) or orig(j, *a)
    x = xr[1] + np.array([5.0, 0, 0, 0, 0, 0])
    J, _, world, _, _ = ctrls[1].fused_costs(1.0, x)
    J, world = J.copy(), world.copy()
    k, info = ro.choose(1.0, x, J, world, int(np.argmin(J)))
    assert info["rollout"]["candidates"] == 2 and calls and set(calls) == {1}  # the vehicle alone


def test_no_rollout_while_a_neighbours_data_is_stale(table):
    """A neighbour's data older than 2 T (a dropout) is an open-loop prediction: the step's own
    choice stands, however far off the vehicle is; with data within 2 T the rollout runs."""
    sc, res, ctrls = _pair(table, duration=1.5, rollout=2, rollout_periods=1, rollout_beyond=1.0)
    c = ctrls[1]
    ro, m = c._rollout, c.models[0]
    assert m.stamp is not None
    t = m.stamp + 2.0 * sc.mpc.T
    x = sc.reference_at(t)[0][1] + np.array([5.0, 0, 0, 0, 0, 0])
    J, _, world, _, _ = c.fused_costs(t, x)
    J, world = J.copy(), world.copy()
    k0 = int(np.argmin(J))
    k, info = ro.choose(t, x, J, world, k0)
    assert "rollout" in info  # 2 T old: within the grace
    t2 = t + sc.mpc.T
    J, _, world, _, _ = c.fused_costs(t2, x)
    assert ro.stale(t2, ro.neighbour_states(t2))
    assert ro.choose(t2, x, J.copy(), world.copy(), 3) == (3, {})


def test_a_neighbour_without_data_is_at_its_slot_in_the_stage_cost(table):
    """The formation term of an edge to a member the vehicle has no data of weighs the flown
    member's offset from its own slot: the same as flying that neighbour exactly on its slot."""
    sc, _, ctrls = _pair(table, duration=1.0, rollout=2, rollout_periods=1)
    ro = ctrls[1]._rollout
    xr, tr = sc.reference_at(1.0)
    x1 = xr[1] + np.array([0.7, -1.2, 0.1, 0.0, 0.0, 0.0])
    alone = ro.stage(1.0, {1: x1}, {1: tr[1] + 0.5})
    on_slot = ro.stage(1.0, {1: x1, 0: xr[0]}, {1: tr[1] + 0.5, 0: tr[0]})
    assert alone == pytest.approx(on_slot, rel=1e-12)
    L = np.asarray(sc.form.weight)
    track = ro.stage(1.0, {1: x1}, {1: tr[1] + 0.5}) - 2.0 * sc.mpc.T * float(np.sum(L * (x1[:2] - xr[1][:2]) ** 2))
    assert track == pytest.approx(sc.mpc.T * (np.sum(np.asarray(sc.cost.Q)[:2] * (x1[:2] - xr[1][:2]) ** 2)
                                              + sc.cost.Q[2] * 0.1 ** 2 + np.sum(np.asarray(sc.cost.R) * 0.25)),
                                  rel=1e-9)


def test_a_failing_or_diverging_rollout_keeps_the_step(table, monkeypatch):
    """The rollout is a look-ahead: a rollout that raises, or whose costs are not finite, leaves
    the step's own choice (and says so), never the vehicle in safe hold."""
    sc, res, ctrls = _pair(table, duration=2.0, rollout=4, rollout_periods=2, rollout_beyond=0.0)
    c = ctrls[1]
    ro = c._rollout
    state = res.x[int(round(1.5 / sc.dt)), 1]
    J, _, world, _, _ = c.fused_costs(1.5, state)
    J, world = J.copy(), world.copy()
    k0 = int(np.argmin(J))
    monkeypatch.setattr(ro, "cost", lambda *a: float("nan"))
    assert ro.choose(1.5, state, J, world, k0)[0] == k0

    def boom(*a):
        raise ValueError("state must be a finite array")

    monkeypatch.setattr(ro, "cost", boom)
    k, info = ro.choose(1.5, state, J, world, k0)
    assert k == k0 and "ValueError" in info["rollout"]["error"]


def test_stage_is_the_cost_of_2_3(table):
    """The rollout's stage cost at a sampling instant is (2.3)'s, as the metrics define it:
    tracking (wrapped heading), effort about the feed-forward, and each formation edge counted both
    ways with the desired offset ``d^ij(t)``."""
    from reachmpc.vehicle.frames import wrap_angle

    sc, _, ctrls = _pair(table, duration=1.0, rollout=2, rollout_periods=1)
    ro = ctrls[0]._rollout
    rng = np.random.default_rng(2)
    t = 0.5
    xr, tr = sc.reference_at(t)
    xs = {j: xr[j] + rng.normal(scale=[2.0, 2.0, 3.0, 0.2, 0.1, 0.1]) for j in (0, 1)}
    taus = {j: tr[j] + rng.normal(scale=[2.0, 1.0]) for j in (0, 1)}
    Q, R, L = np.asarray(sc.cost.Q), np.asarray(sc.cost.R), np.asarray(sc.form.weight)
    want = 0.0
    for j in (0, 1):
        e = xr[j][:3] - xs[j][:3]
        e[2] = wrap_angle(e[2])
        want += np.sum(e * e * Q) + np.sum((taus[j] - tr[j]) ** 2 * R)
    for i, j in sc.form.edges:
        f = (xs[i][:2] - xs[j][:2]) - sc.form.desired_offset(sc.ref, i, j, np.array([t]))[0]
        want += 2.0 * np.sum(f * f * L)
    assert ro.stage(t, xs, taus) == pytest.approx(sc.mpc.T * want, rel=1e-12)


@pytest.mark.parametrize("kw, what", [({"rollout": -1}, "rollout"), ({"rollout": 2.5}, "rollout"),
                                      ({"rollout": 4, "rollout_periods": 0}, "rollout_periods"),
                                      ({"rollout_beyond": -1.0}, "rollout_beyond"),
                                      ({"rollout_beyond": float("nan")}, "rollout_beyond"),
                                      ({"rollout_budget": 1.5}, "rollout_budget"),
                                      ({"rollout_budget": -0.1}, "rollout_budget"),
                                      ({"rollout_budget": "fast"}, "rollout_budget"),
                                      ({"rollout_spread": -0.1}, "rollout_spread"),
                                      ({"rollout_spread": float("inf")}, "rollout_spread")])
def test_bad_options_are_one_line_errors(table, kw, what):
    with pytest.raises(ValueError, match=what):
        ReachSetController(table, **kw)


def test_no_deadline_from_the_command_line(table):
    """`--option rollout_budget=inf` (TOML has no null) is no deadline, as None is."""
    from reachmpc.cli import parse_options

    opts = parse_options(["rollout=4", "rollout_budget=inf"], "reachset")
    assert opts == {"rollout": 4, "rollout_budget": float("inf")}
    assert ReachSetController(table, **opts).rollout_budget is None
    assert ReachSetController(table, rollout=4).rollout_budget == 0.8


def test_the_shadows_fly_under_the_owners_current(table):
    """A current the navigation estimates reaches the owner (Controller.set_current) and its
    rollout's shadows alike: the rollout's model is the step's."""
    _, _, ctrls = _pair(table, duration=1.0, rollout=2, rollout_periods=1)
    c = ctrls[1]
    c.set_current((0.07, -0.04))
    assert c._rollout.shadows and all(s.current == (0.07, -0.04) for s in c._rollout.shadows.values())
    assert all(np.allclose(s._drift, c._drift) for s in c._rollout.shadows.values())
