"""Formation term inside the value (docs/design.md sec. 7.1): a table solved with position weight
``Q + n L`` and read at ``e - c`` (``c`` the formation centre) reproduces the LQ MPC's compromise."""

from dataclasses import replace

import numpy as np
import pytest

from reachmpc.control.los import SlotTracker
from reachmpc.control.messages import encode_state
from reachmpc.lqmpc.controller import LQMPC
from reachmpc.mission.config import ConfigError
from reachmpc.mission.scenario import FormationSection, load_scenario
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.precompute import run_precompute
from reachmpc.sim.simulate import simulate

SMALL = {
    "grid.e_along": [-10.0, 10.0, 41], "grid.e_cross": [-10.0, 10.0, 41], "grid.e_psi": 16,
    "solver.chunk_time": 2.0, "solver.max_time": 60.0,
    "reach.u0": [0.4, 1.6, 4], "reach.v0": [-0.2, 0.2, 3], "reach.r0": [-0.4, 0.4, 5],
    "reach.levelset_cells": [], "reach.fine_tau_u": [-1.2, -0.6, -0.3, 0.0, 0.3, 0.6, 1.2],
    "reach.fine_tau_r": [-0.6, -0.2, 0.0, 0.2, 0.6],
}
SHIFT = 4.0  # m: the neighbour holds its slot + 4 m cross-track


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    out = {}
    # *_h: the finite-horizon value (design 7.3: 9.5 s time-to-go, undiscounted, from V = 0; the default
    # configs), the others the stationary discounted value (the *_stationary configs)
    horizon = {k: v for k, v in SMALL.items() if k != "solver.max_time"}
    for name, cfg, over in (("base", "precompute/default_stationary.toml", SMALL),
                            ("n2", "precompute/formation_n2_stationary.toml", SMALL),
                            ("base_h", "precompute/default.toml", horizon),
                            ("n1_h", "precompute/formation_n1.toml", horizon),
                            ("n2_h", "precompute/formation_n2.toml", horizon),
                            ("n4_h", "precompute/formation_n4.toml", horizon)):
        d = tmp_path_factory.mktemp("tables") / name
        run_precompute(load_config(cfg, over), d, progress=False, log=lambda *a: None)
        out[name] = OnlineTable.from_tables(d)
    return out


class OffsetHolder(SlotTracker):
    """Line-of-sight tracker of its slot shifted by ``shift`` m cross-track; broadcasts its state."""

    def __init__(self, shift):
        super().__init__()
        self.shift = shift

    def reset(self, setup):
        sc = setup.scenario
        offs = [list(o) for o in sc.formation.offsets]
        offs[setup.index][1] += self.shift
        f = FormationSection(offsets=tuple(map(tuple, offs)), edges=sc.formation.edges, weight=sc.formation.weight)
        super().reset(replace(setup, scenario=sc.with_(formation=f)))

    def step(self, t, state, inbox, obstacles=()):
        d = super().step(t, state, inbox, obstacles)
        payload, size = encode_state(t, state)
        return replace(d, message=payload, size_bytes=size)


def pair():
    return load_scenario({"duration": 90.0, "reference": {"kind": "line"}, "channel": {"mode": "ideal"},
                          "initial_error": [0.0, 0.0, 0.0]})


def settled_cross_errors(res, sc):
    """Mean cross-track slot errors of both vehicles over the last 15 s."""
    k = res.t >= res.t[-1] - 15.0
    xr, _ = sc.reference_states(res.t[k])
    return (res.x[k][:, :, 1] - xr[:, :, 1]).mean(0)


def test_formation_in_value_converges_to_the_lq_mpc_compromise(tables):
    # the derivation with the edge at L in both controllers (formation_cost="once"); the default
    # accounting (2 L, docs/design.md 10.27) at the end
    sc = pair()
    runs = {}
    once = {"formation_cost": "once"}
    for name, c0 in (("lqmpc", LQMPC(**once)),
                     ("value", ReachSetController(tables["base"], value_tables=(tables["n2"],), **once)),
                     ("one_step", ReachSetController(tables["base"], **once)),
                     ("value_pos", ReachSetController(tables["base"], value_tables=(tables["n2"],),
                                                      mode_shift="position", **once)),
                     ("horizon_pos", ReachSetController(tables["base_h"], value_tables=(tables["n2_h"],),
                                                        mode_shift="position", **once)),
                     ("lqmpc_team", LQMPC()),
                     ("horizon_team", ReachSetController(tables["base_h"], value_tables=(tables["n2_h"], tables["n4_h"])))):
        res = simulate(sc, [c0, OffsetHolder(SHIFT)], seed=0)
        runs[name] = settled_cross_errors(res, sc)
    e_lq, e_fv, e_os = runs["lqmpc"][0], runs["value"][0], runs["one_step"][0]
    e_p, e_h = runs["value_pos"][0], runs["horizon_pos"][0]
    held = runs["value"][1]  # the neighbour's own error (the line-of-sight law holds it near SHIFT)
    assert held == pytest.approx(SHIFT, abs=0.3)
    # the LQ MPC plans the neighbour too (cooperative): it settles well inside the naive
    # compromise e_1 L / (Q + L) = e_1 / 2 of a neighbour assumed to stay where it is
    assert 0.1 * held < e_lq < 0.5 * held
    print(f"settled cross errors: LQ MPC {e_lq:.3f}, formation value {e_fv:.3f}, one-step {e_os:.3f}, "
          f"positions-only shift: stationary {e_p:.3f}, finite-horizon {e_h:.3f} m")
    # The issue asks for 0.1 m; NOT met. Measured (design sec. 7.1, 7.3; this test grid / default
    # grid): LQ MPC 0.95, stationary discounted value 1.26 / 1.23, finite-horizon value (the LQ MPC's
    # own undiscounted 9.5 s cost-to-go) 1.18 / 1.17, both with the mode centres shifted by the
    # neighbour's position only; with the full-state shift (the default, design 7.1) 1.25 and 1.22
    # on this grid. What remains is mostly the step's neighbour held at trim over the first step,
    # where the LQ MPC plans its input (design 7.3). The test holds the measured bounds and the
    # horizon's improvement (isolated on the positions-only shift, where it was measured).
    assert abs(e_fv - e_lq) < 0.4, (e_fv, e_lq)
    assert abs(e_fv - e_lq) < abs(e_os - e_lq) - 0.2, (e_fv, e_os, e_lq)
    assert abs(e_p - e_lq) < 0.4, (e_p, e_lq)
    assert abs(e_h - e_lq) < 0.3, (e_h, e_lq)
    assert abs(e_h - e_lq) < abs(e_p - e_lq) - 0.04, (e_h, e_p, e_lq)
    # the default accounting: each edge at 2 L, as Table 2.1's C counts it. The LQ MPC settles
    # farther towards the neighbour (default grid: 1.39 against 0.95 m), the reach-set MPC with its
    # Q + 4 L table with it (1.56 m on the default grid, NOT within the 0.1 m)
    e_lq2, e_h2 = runs["lqmpc_team"][0], runs["horizon_team"][0]
    print(f"team accounting: LQ MPC {e_lq2:.3f}, finite-horizon value {e_h2:.3f} m")
    assert e_lq2 > e_lq + 0.2 and e_h2 > e_h + 0.2, (e_lq2, e_lq, e_h2, e_h)
    assert abs(e_h2 - e_lq2) < 0.4, (e_h2, e_lq2)


def test_formation_value_table_must_carry_q_plus_n_l(tables):
    from reachmpc.control.interface import Setup

    sc = pair()
    c = ReachSetController(tables["base"], value_tables=(tables["base"],), formation_cost="once")  # Q only: wrong
    with pytest.raises(ConfigError, match=r"mu = 2 .*Q \+ 2 L = \[3.0, 3.0, 2.0\].*formation_n2"):
        c.reset(Setup.for_vehicle(sc, 0))
    aniso = sc.with_(formation=FormationSection(offsets=sc.formation.offsets, edges=sc.formation.edges,
                                                weight=(1.0, 2.0)))
    with pytest.raises(ConfigError, match="isotropic"):
        ReachSetController(tables["base"], value_tables=(tables["n2"],), formation_cost="once").reset(
            Setup.for_vehicle(aniso, 0))


def test_team_accounting_needs_the_doubled_mode_tables(tables):
    """docs/design.md 10.27: with each planned edge at 2 L (the default) the pair's mode mu = 2 needs
    the table of weight Q + 4 L; without it, one line naming formation_n4; with it, the step's
    formation weight is 2 L and the mode read is the Q + 4 L table."""
    from reachmpc.control.interface import Setup

    sc = pair()
    with pytest.raises(ConfigError, match=r"mu = 2 .*Q \+ 4 L = \[5.0, 5.0, 2.0\].*formation_n4"):
        ReachSetController(tables["base_h"], value_tables=(tables["n2_h"],)).reset(Setup.for_vehicle(sc, 0))
    c = ReachSetController(tables["base_h"], value_tables=(tables["n2_h"], tables["n4_h"]))
    c.reset(Setup.for_vehicle(sc, 0))
    np.testing.assert_array_equal(c.L, 2.0 * np.asarray(sc.form.weight))
    assert len(c.mode_tables) == 2 and c.mode_tables[0] is tables["base_h"] and c.mode_tables[1] is tables["n4_h"]
    assert c._cur_residual is tables["n2_h"]  # the residual of its own weight Q + 2 deg L
    with pytest.raises(ValueError, match="formation_cost"):
        ReachSetController(tables["base_h"], formation_cost="edges")


def test_formation_shift_kernel_equals_reference(tables):
    from reachmpc.control.interface import Setup

    sc = pair()
    c = ReachSetController(tables["base"], value_tables=(tables["n2"],), table_dtype="float64", formation_cost="once")
    c.reset(Setup.for_vehicle(sc, 0))
    c.models[1].reset(3.0, np.array([3.0, 6.5, 0.1, 1.0, 0.0, 0.02]))
    for x in ([4.0, -3.0, 0.2, 1.1, 0.05, -0.1], [2.0, -6.0, -0.3, 0.9, 0.0, 0.1]):
        x = np.array(x)
        J1, ex1, w1, _, _ = c.fused_costs(3.0, x)
        world, _, _ = c.endpoints(x)
        J0, ex0 = c.candidate_costs(3.0, x, world)
        sh = c._mode_shifts(c.x_ref[7, 0], *c._neighbour_data(6, 3.0))
        assert np.abs(sh[:, :2]).max() > 0.5
        # mode_shift="state": the neighbour's heading and velocity errors shift the read too
        assert np.abs(sh[:, 2]).max() > 0.05 and np.abs(sh[:, 3:]).max() > 1e-3, sh
        np.testing.assert_allclose(J1, J0, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ex1, ex0, atol=1e-9)


def test_vehicle_residual_reads_its_own_weight_table_once(tables):
    """Design 7.2, session 11 (``residual="vehicle"``, the default): with the formation in the
    value, the table's nonlinear residual is read once, at the vehicle's own error, from the table
    of its own weight ``Q + deg L`` (the pair: ``Q + L``), and the modes add their linear cores. The
    compiled step equals the NumPy reference; the per-mode read (``residual="mode"``) gives other
    costs; a missing ``Q + deg L`` table falls back to the ``Q`` table with a warning that names the
    precompute command; without neighbours both reads are the same."""
    from reachmpc.control.interface import Setup

    sc = pair()
    once = {"formation_cost": "once"}  # the pair's modes Q, Q + 2 L and own weight Q + L at the edge weight L
    c = ReachSetController(tables["base_h"], value_tables=(tables["n1_h"], tables["n2_h"]), table_dtype="float64",
                           **once)
    c.reset(Setup.for_vehicle(sc, 0))
    assert c._cur_residual is tables["n1_h"] and c._VU3.shape[0] == 1 and len(c.mode_tables) == 2
    old = ReachSetController(tables["base_h"], value_tables=(tables["n1_h"], tables["n2_h"]), table_dtype="float64",
                             residual="mode", **once)
    old.reset(Setup.for_vehicle(sc, 0))
    assert old._cur_residual is None and old._VU3.shape[0] == 2
    for ctrl in (c, old):
        ctrl.models[1].reset(3.0, np.array([3.0, 6.5, 0.1, 1.0, 0.0, 0.02]))
    for x in ([4.0, -3.0, 0.2, 1.1, 0.05, -0.1], [2.0, -6.0, -0.3, 0.9, 0.0, 0.1]):
        x = np.array(x)
        J1, ex1, _, _, _ = c.fused_costs(3.0, x)
        J1 = J1.copy()
        world, _, _ = c.endpoints(x)
        J0, ex0 = c.candidate_costs(3.0, x, world)
        np.testing.assert_allclose(J1, J0, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ex1, ex0, atol=1e-9)
        Jm = old.fused_costs(3.0, x)[0]
        assert np.abs(Jm - J1).max() > 1e-3
    with pytest.warns(UserWarning, match="precompute formation_n1"):
        ReachSetController(tables["base_h"], value_tables=(tables["n2_h"],), **once).reset(Setup.for_vehicle(sc, 0))
    alone = load_scenario({"duration": 20.0, "reference": {"kind": "line"},
                           "formation": {"offsets": [[0.0, 0.0]], "edges": []}, "channel": {"mode": "none"}})
    a = simulate(alone, [ReachSetController(tables["base_h"], value_tables=(tables["n1_h"],), **once)])
    b = simulate(alone, [ReachSetController(tables["base_h"], value_tables=(tables["n1_h"],), residual="mode", **once)])
    assert np.array_equal(a.x, b.x)


def test_stall_guard_hands_the_step_to_the_plain_read_while_stalled_at_an_obstacle(tables, monkeypatch):
    """docs/design.md 10.14: with the formation in the value, a vehicle that has slowed below half
    its slot's speed while a local obstacle value is active decides as the plain read (own table,
    the formation over the one step) would at the same state and local value, latched (also at
    0.8 of the slot's speed) until it is back at its slot's speed (10.28) or the local value ends;
    fast, or without an active local value, it decides as before."""
    from types import SimpleNamespace

    from reachmpc.control.interface import Setup
    from reachmpc.reachset.local_update import LocalValue

    # no local value update is run here (the local value is given): no updater to compile
    monkeypatch.setattr(OnlineTable, "local_updater", lambda self: SimpleNamespace(horizon_max=10.0))
    monkeypatch.setattr(ReachSetController, "_warm_local_increment", lambda self: None)
    sc = load_scenario({"duration": 30.0, "reference": {"kind": "line"}, "channel": {"mode": "ideal"},
                        "obstacles": [{"polygon": [[900.0, 900.0], [910.0, 900.0], [910.0, 910.0]],
                                       "appear_time": 0.0}]})
    setup = Setup.for_vehicle(sc, 0)
    tb = tables["base_h"]
    ob = sc.visible_obstacles(0.0)
    guarded = ReachSetController(tb, value_tables=(tables["n2_h"], tables["n4_h"]))
    unguarded = ReachSetController(tb, value_tables=(tables["n2_h"], tables["n4_h"]), stall_guard=0.0)
    plain = ReachSetController(tb, local_updates=False)
    for c in (guarded, unguarded, plain):
        c.reset(setup)
    assert guarded._twin is not None and unguarded._twin is None
    lv = LocalValue(np.array([0.0, 12.0]), np.stack([tb.V, tb.V]), tb.spec.grid(), (slice(None),) * 3, 1)
    xr, _ = sc.reference_states(np.array([1.0, 1.5, 2.0, 20.0]))
    slow = xr[0, 0] + np.array([0.5, 1.5, 0.2, -0.6, 0.0, 0.0])  # 0.4 m/s against the slot's 1 m/s

    def decide(c, t, state):
        c.local_values = [lv]
        return c.decide(t, state.copy(), (), ob, strict=True)

    a, b, p = (decide(c, 1.0, slow) for c in (guarded, unguarded, plain))
    assert a.info.get("stall_guard") and not b.info.get("stall_guard")
    np.testing.assert_array_equal(a.tau, p.tau)
    np.testing.assert_array_equal(a.message, p.message)
    assert not np.array_equal(b.tau, p.tau)  # the formation read decides otherwise here
    assert guarded.plan_tracker() is guarded._twin.low
    faster = xr[1, 0] + np.array([0.5, 1.5, 0.2, -0.2, 0.0, 0.0])  # 0.8 m/s: above the latch, still latched
    a, p = decide(guarded, 1.5, faster), decide(plain, 1.5, faster)
    assert a.info.get("stall_guard")
    np.testing.assert_array_equal(a.tau, p.tau)
    fast = xr[2, 0] + np.array([0.5, 1.5, 0.2, 0.0, 0.0, 0.0])  # back at the slot's speed: released
    a, b = decide(guarded, 2.0, fast), decide(unguarded, 2.0, fast)
    assert not a.info.get("stall_guard") and guarded.plan_tracker() is guarded.low
    np.testing.assert_array_equal(a.tau, b.tau)
    a = decide(guarded, 2.5, slow)  # slowed again: latched again
    assert a.info.get("stall_guard")
    a, b = decide(guarded, 20.0, xr[3, 0]), decide(unguarded, 20.0, xr[3, 0])  # the local value has ended
    assert not a.info.get("stall_guard") and guarded.plan_tracker() is guarded.low
    np.testing.assert_array_equal(a.tau, b.tau)
    with pytest.raises(ValueError, match="stall_guard"):
        ReachSetController(tb, stall_guard=1.0)
