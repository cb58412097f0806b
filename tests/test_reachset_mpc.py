"""The online reach-set MPC step (2.7): pose transform, fallback, closed loop."""

import math

import numpy as np
import pytest

from reachmpc.control.interface import Setup
from reachmpc.vehicle.model import rk4_step
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.precompute import run_precompute
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.mission.scenario import load_scenario
from reachmpc.sim.simulate import simulate
from small_table import SMALL  # the shared small test table (tests/small_table.py)



@pytest.fixture(scope="module")
def table(tmp_path_factory):
    out = tmp_path_factory.mktemp("tables") / "small"
    run_precompute(load_config("precompute/default.toml", SMALL), out, progress=False, log=lambda *a: None)
    return OnlineTable.from_tables(out)


def line_scenario(heading=0.0, origin=(0.0, 0.0), **kw):
    d = {"duration": 30.0, "reference": {"kind": "line", "heading": heading, "origin": list(origin)},
         "formation": {"offsets": [[0.0, 0.0]], "edges": []}, "channel": {"mode": "none"}}
    d.update(kw)
    return load_scenario(d)


def controller(table, sc):
    c = ReachSetController(table)
    c.reset(Setup.for_vehicle(sc, 0))
    return c


def slot_to_world(sc, t, e):
    """World state whose slot-frame error at time t is e = (e_along, e_cross, e_psi, u, v, r)."""
    xr, _ = sc.reference_states(t)
    s = xr[0]
    c, si = math.cos(s[2]), math.sin(s[2])
    return np.array([s[0] + c * e[0] - si * e[1], s[1] + si * e[0] + c * e[1], s[2] + e[2], *e[3:]])


@pytest.mark.parametrize("heading, origin", [(0.7, (30.0, -12.0)), (-2.5, (-100.0, 40.0))])
def test_rotated_translated_pose_gives_the_same_control(table, heading, origin):
    e = np.array([1.5, -2.0, 0.3, 1.1, 0.05, -0.1])
    t = 5.0
    ref = line_scenario()
    rot = line_scenario(heading, origin)
    d0 = controller(table, ref).step(t, slot_to_world(ref, t, e), [])
    d1 = controller(table, rot).step(t, slot_to_world(rot, t, e), [])
    assert d0.info["vertex"] == d1.info["vertex"]
    assert d0.info["predicted_cost"] == pytest.approx(d1.info["predicted_cost"], rel=1e-9)


@pytest.mark.parametrize("current", [(0.0, 0.0), (0.25, -0.15)])
def test_table_candidates_agree_with_solving_in_that_pose(table, current):
    # "Solving in that pose": simulate every candidate with the full model (2.1) from the actual
    # world state and rank the same cost (2.7). The table's rotated/translated, velocity-blended
    # endpoints must give the same choice, or one whose direct cost is within interpolation
    # tolerance of the direct optimum. With a water current the table (built without one) is
    # displaced by current x Delta (issue 9 item 5): the same agreement must hold.
    sc = line_scenario(0.9, (5.0, 7.0), current=list(current))
    t = 4.0
    for e in ([2.0, 1.0, -0.4, 0.9, 0.0, 0.05], [-1.0, -3.0, 0.8, 1.3, -0.1, -0.2],
              [0.5, 0.2, 0.1, 1.0, 0.0, 0.0]):
        x = slot_to_world(sc, t, np.array(e))
        c = controller(table, sc)
        world, _, _ = c.endpoints(x)
        ctr = c.table.controls
        xs = np.repeat(x[None, :], len(ctr), 0)
        S = ctr.shape[1]
        for s in range(S):
            for _ in range(5):
                xs = rk4_step(xs, ctr[:, s], c.T / S / 5, sc.params, current)
        assert np.max(np.hypot(*(world[:, :2] - xs[:, :2]).T)) < 0.02  # m after one 0.5 s step
        J_tab, _ = c.candidate_costs(t, x, world)
        J_dir, _ = c.candidate_costs(t, x, xs)
        k_tab, k_dir = int(np.argmin(J_tab)), int(np.argmin(J_dir))
        assert J_dir[k_tab] - J_dir[k_dir] <= 0.03 * (np.median(J_dir) - J_dir[k_dir]) + 1e-9


def test_outside_the_table_falls_back_and_says_so(table):
    sc = line_scenario()
    c = controller(table, sc)
    x = slot_to_world(sc, 2.0, np.array([35.0, 0.0, 0.0, 1.0, 0.0, 0.0]))  # 35 m ahead: table is +-10 m
    d = c.step(2.0, x, [])
    assert d.fallback == "extended_value" and d.info["outside"]
    # the extended value steers back: the chosen endpoint is closer to the slot than the start
    world, _, _ = c.endpoints(x)
    slot = c.x_ref[int(round(2.0 / c.T)) + 1, 0, :2]
    start = c.x_ref[int(round(2.0 / c.T)), 0, :2]
    assert np.hypot(*(world[d.info["vertex"], :2] - slot)) < np.hypot(*(x[:2] - start))
    p = sc.params
    assert np.all(d.tau >= p.tau_lb) and np.all(d.tau <= p.tau_ub) and np.all(np.isfinite(d.tau))
    assert c.n_fallback == 1


def test_closed_loop_converges_to_the_slot(table):
    sc = line_scenario(initial_error=[0.0, 3.0, 0.0], duration=40.0)
    res = simulate(sc, lambda i: ReachSetController(table))
    err = np.linalg.norm(res.x[-1, 0, :2] - res.x_ref[-1, 0, :2])
    assert err < 0.5
    assert res.fallback_count == 0


@pytest.mark.parametrize("change, field", [({"mpc": {"T": 1.0}}, "mpc.T"),
                                           ({"cost": {"Q": [5.0, 1.0, 2.0]}}, "cost.Q"),
                                           ({"vehicle": {"name": "REMUS100"}}, "vehicle.name")])
def test_table_must_match_the_scenario(table, change, field):
    from reachmpc.mission.config import ConfigError

    sc = line_scenario(**change)
    with pytest.raises(ConfigError, match=field + ": the reach-set table was built for"):
        controller(table, sc)


def assert_fused_equals_reference(tb, n, scale, **options):
    """The numba kernel and the NumPy reference agree on n perturbed states of vehicle 1 of the
    pair (vehicle 1 has a neighbour, so the formation term is exercised)."""
    from reachmpc.mission.scenario import scenario_path

    sc = load_scenario(scenario_path("side_by_side"))
    c = ReachSetController(tb, **{"table_dtype": "float64", **options})  # the reference's own float64 arrays
    c.reset(Setup.for_vehicle(sc, 1))
    rng = np.random.default_rng(0)
    for k in range(n):
        t = 0.5 * (10 + 7 * k)
        xr, _ = sc.reference_states(t)
        x = xr[1] + rng.normal(scale=scale)
        J1, ex1, w1, _, _ = c.fused_costs(t, x)
        world, _, _ = c.endpoints(x)
        J2, ex2 = c.candidate_costs(t, x, world)
        assert np.max(np.abs(J1 - J2)) < 1e-9 * max(1.0, np.abs(J2).max())
        assert np.array_equal(ex1 > 0, ex2 > 0) and np.allclose(w1, world, atol=1e-12)


@pytest.mark.parametrize("lqr_core", [True, False])
def test_fused_kernel_equals_reference_costs(table, lqr_core):
    """Both value reads: the linear-regime core (default) and the velocity-consistency term."""
    assert_fused_equals_reference(table, 5, [1.0, 1.0, 0.2, 0.1, 0.05, 0.05], lqr_core=lqr_core)


def test_kernel_transforms_agree_with_frames(table):
    """The numba kernel's inline body->world and world->slot copies equal reachmpc.vehicle.frames."""
    from reachmpc.mission.scenario import scenario_path
    from reachmpc.reachset.kernels import blend_cells, cell_weights
    from reachmpc.vehicle.frames import body_to_world, to_slot, wrap_angle

    sc = load_scenario(scenario_path("side_by_side"))
    c = ReachSetController(table, table_dtype="float64")
    c.reset(Setup.for_vehicle(sc, 0))
    rng = np.random.default_rng(3)
    for k in range(4):
        t = 0.5 * (8 + 11 * k)
        xr, _ = sc.reference_states(t)
        x = xr[0] + rng.normal(scale=[2.0, 2.0, 3.0, 0.1, 0.05, 0.05])
        _, _, world, _, _ = c.fused_costs(t, x)
        corners, w, _ = cell_weights(table.vel_axes, x[3:6])
        ref = body_to_world(x, blend_cells(table.endpoints, corners, w))
        np.testing.assert_allclose(world, ref, rtol=0, atol=1e-12)
        e = to_slot(world, c.x_ref[int(round(t / c.T)) + 1, 0])
        np.testing.assert_array_equal(e, c._error(world, c.x_ref[int(round(t / c.T)) + 1, 0]))
        assert np.all((e[:, 2] >= -np.pi) & (e[:, 2] < np.pi))
        np.testing.assert_array_equal(wrap_angle(e[:, 2]), e[:, 2])


def test_neighbour_prediction_through_the_delay(table):
    from reachmpc.control.messages import Message, encode_state
    from reachmpc.mission.scenario import scenario_path

    sc = load_scenario(scenario_path("side_by_side")).with_(
        channel=load_scenario({"channel": {"mode": "delay", "delay": 0.1}}).channel)
    c = ReachSetController(table)
    c.reset(Setup.for_vehicle(sc, 1))
    xr, _ = sc.reference_states(10.0)
    x0 = xr[0] + np.array([0.3, -0.2, 0.05, 0.05, 0.02, 0.03])
    k = len(c.table.controls) - 3  # a fine candidate (constant input near trim)
    plan = c.table.controls[k]
    payload, size = encode_state(10.0, x0, plan, c.T / c.S)
    c._read_inbox([Message(0, 1, 10.0, payload, size, 10.1)])
    # truth: the sender applies its plan for one period, then trim (what the model assumes)
    x = x0.copy()
    n_seg = int(round(c.T / c.S / 0.025))  # RK4 steps per segment of the plan (S segments over T)
    for tau in plan:
        for _ in range(n_seg):
            x = rk4_step(x, tau, 0.025, sc.params)
    for tau in c.table.controls[c.k_trim]:
        for _ in range(n_seg):
            x = rk4_step(x, tau, 0.025, sc.params)
    pred = c._neighbour_position(0, int(round(10.5 / c.T)) + 1, 11.0)
    stale = x0[:2]
    assert np.linalg.norm(pred - x[:2]) < 0.05
    assert np.linalg.norm(stale - x[:2]) > 0.5


# ------------------------------------------------------------------ yaw4 (yaw-rate state in V)
YAW4_SMALL = {**SMALL, "grid.e_psi": 12, "grid.r": [-0.5, 0.5, 5], "solver.max_time": 6.0}


def test_yaw4_dynamics_are_the_model_at_zero_sway():
    from reachmpc.vehicle.model import dynamics
    from reachmpc.reachset.precompute import make_setup

    pr = make_setup(load_config("precompute/yaw4.toml")).problem
    assert pr.kind == "yaw4" and pr.ndim == 4 and pr.u_ub[1] == pr.params.tau_r_max == -pr.u_lb[1]
    rng = np.random.default_rng(0)
    x = rng.uniform([-5, -5, -3, -0.5], [5, 5, 3, 0.5], (200, 4))
    w = rng.uniform(pr.u_lb, pr.u_ub, (200, 2))
    om = rng.uniform(-0.02, 0.02, (200, 1))
    zero = np.zeros(200)
    f = dynamics(np.column_stack([zero, zero, x[:, 2], pr.U_s + w[:, 0], zero, x[:, 3]]),
                 np.column_stack([zero, w[:, 1]]), pr.params)
    ref = np.column_stack([f[:, 0] - pr.U_s + om[:, 0] * x[:, 1], f[:, 1] - om[:, 0] * x[:, 0],
                           f[:, 2] - om[:, 0], f[:, 5]])
    assert np.max(np.abs(pr.rhs(x, w, om) - ref)) < 1e-12


@pytest.fixture(scope="module")
def yaw4_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("tables") / "yaw4"
    run_precompute(load_config("precompute/yaw4.toml", YAW4_SMALL), out, progress=False, log=lambda *a: None)
    return OnlineTable.from_tables(out)


def test_yaw4_table_fused_equals_reference_and_closes_the_loop(yaw4_table):
    tb = yaw4_table
    assert tb.V.ndim == 4 and tb.state_cols == (0, 1, 2, 5) and tb.u_opt is None
    assert_fused_equals_reference(tb, 4, [1.0, 1.0, 0.2, 0.1, 0.05, 0.1])
    res = simulate(line_scenario(initial_error=[0.0, 2.0, 0.0], duration=15.0), lambda i: ReachSetController(tb))
    assert res.fallback_count == 0
    assert np.all(np.isfinite(res.x))


def test_water_current_is_held_without_a_standing_offset(table):
    """Issue 9 item 5: a 0.25 m/s cross current the table was not built for. The step displaces
    every endpoint by current x Delta and reads V at the crab angle that holds the slot; without
    that the vehicle settles about 0.9 m off its track (default table), with it within 0.15 m, as
    the LQ MPC (whose model carries the current) does."""
    from reachmpc.vehicle.frames import to_slot

    sc = line_scenario(current=[0.0, 0.25], duration=60.0)
    res = simulate(sc, lambda i: ReachSetController(table))
    e = to_slot(res.x[:, 0], res.x_ref[:, 0])
    half = e[len(e) // 2:]
    assert abs(half[:, 1].mean()) < 0.15 and abs(half[:, 0].mean()) < 0.15
    c = ReachSetController(table, table_dtype="float64")
    c.reset(Setup.for_vehicle(sc, 0))
    rng = np.random.default_rng(2)
    for k in range(3):  # the compiled step and the NumPy reference agree with a current
        t = 0.5 * (6 + 9 * k)
        xr, _ = sc.reference_states(t)
        x = xr[0] + rng.normal(scale=[0.5, 0.5, 0.1, 0.05, 0.02, 0.02])
        J1, _, w1, _, _ = c.fused_costs(t, x)
        world, _, _ = c.endpoints(x)
        J2, _ = c.candidate_costs(t, x, world)
        assert np.max(np.abs(J1 - J2)) < 1e-9 * max(1.0, np.abs(J2).max())
        np.testing.assert_allclose(w1, world, atol=1e-12)


def test_known_current_effort_offset_holds_the_slot_as_the_lq_mpc(table, monkeypatch):
    """Docs/design.md 7.4, "The effort offset": a known current along the track lowers the thrust
    that holds the slot below the reference's feed-forward, about which the effort is weighed.
    Weighed over the step's first period only, a little more thrust always looks cheaper and the
    vehicle settles ahead of its slot (the default table: 0.092 m); with the offset's linear term
    in the value over the horizon it settles where the LQ MPC does (the LQ MPC's QP carries the
    same effort over its whole horizon), and without that term measurably further ahead."""
    from reachmpc.lqmpc.controller import LQMPC
    from reachmpc.vehicle.frames import to_slot

    sc = line_scenario(current=[0.15, 0.0], duration=60.0)

    def along(res):
        e = to_slot(res.x[:, 0], res.x_ref[:, 0])
        return float(e[res.t >= 40.0, 0].mean())

    lq = along(simulate(sc, lambda i: LQMPC()))
    rs = along(simulate(sc, lambda i: ReachSetController(table)))
    monkeypatch.setattr(ReachSetController, "_effort_offset_reset", lambda self, slots, steps: None)
    off = along(simulate(sc, lambda i: ReachSetController(table)))
    assert abs(rs - lq) < 0.02, (rs, lq)
    assert off - lq > 2.0 * abs(rs - lq) + 0.02, (off, rs, lq)


def test_estimated_current_removes_the_standing_offset_of_both_mpcs(table):
    """An unseen steady current of 0.1 m/s north and east (the biased Table 2.1 cells' noise mean,
    no variance), acoustic fixes every period: without an estimate both MPCs settle about 0.3 m
    ahead of and 0.45 m beside the slot (no disturbance state); with ``[navigation]
    estimate_current`` the fixes' innovations estimate it, both controllers' models carry it
    (Controller.set_current), and the offset goes (offset-free MPC)."""
    from reachmpc.lqmpc.controller import LQMPC
    from reachmpc.vehicle.frames import to_slot

    def offset(est, make):
        sc = line_scenario(duration=60.0, noise={"mean": 0.1, "variance": 0.0, "entry": "velocity"},
                           channel={"mode": "ideal"},
                           navigation={"kind": "acoustic_fix", "estimate_current": est, "current_time_constant": 8.0})
        res = simulate(sc, lambda i: make())
        e = to_slot(res.x[:, 0], res.x_ref[:, 0])[res.t >= 45.0]
        return float(np.hypot(e[:, 0].mean(), e[:, 1].mean()))

    for make in (LQMPC, lambda: ReachSetController(table)):
        off, on = offset(False, make), offset(True, make)
        assert off > 0.3 and on < 0.05, (off, on)


def test_set_current_equals_a_known_current(table):
    """A current handed over with ``set_current`` (the navigation's estimate, every step) is the
    same to the step as the scenario's known current: endpoints' drift, crab read and effort
    offset (computed per step instead of per mission) give the same costs at the same state."""
    known = line_scenario(current=[0.12, -0.05], duration=20.0)
    still = line_scenario(duration=20.0)
    a = ReachSetController(table, table_dtype="float64")
    a.reset(Setup.for_vehicle(known, 0))
    b = ReachSetController(table, table_dtype="float64")
    b.reset(Setup.for_vehicle(still, 0))
    b.set_current((0.12, -0.05))
    rng = np.random.default_rng(5)
    for k in range(3):
        t = 0.5 * (4 + 7 * k)
        xr, _ = known.reference_states(t)
        x = xr[0] + rng.normal(scale=[0.5, 0.5, 0.1, 0.05, 0.02, 0.02])
        Ja = a.fused_costs(t, x)[0].copy()
        Jb = b.fused_costs(t, x)[0].copy()
        np.testing.assert_allclose(Jb, Ja, rtol=1e-12, atol=1e-12)
    assert a._preview_q(10)[0] == 1.0  # the offset is on (a straight line has no preview)


def test_any_finite_current_keeps_both_commands_in_the_box(table):
    """``set_current`` with random currents, some beyond the vehicle's speed (3 m/s): both MPCs'
    steps still return a finite command inside the actuator box (a fallback is allowed, an
    exception or an out-of-box command is not)."""
    from reachmpc.lqmpc.controller import LQMPC

    sc = line_scenario(duration=30.0)
    p, rng = sc.params, np.random.default_rng(0)
    for c in (ReachSetController(table), LQMPC()):
        c.reset(Setup.for_vehicle(sc, 0))
        x = sc.initial_states()[0]
        for k in range(20):
            c.set_current(rng.normal(scale=1.0, size=2) * (3.0 if k % 5 == 0 else 0.3))
            tau = c.decide(0.5 * k, x, []).tau
            assert np.all(np.isfinite(tau)) and np.all(tau >= p.tau_lb - 1e-9) and np.all(tau <= p.tau_ub + 1e-9)


def test_second_step_of_one_candidate_is_the_one_step(table):
    """``second_step=1`` expands only the one-step argmin, so it chooses it: the closed loop of the
    side-by-side pair (formation term, neighbour messages, preview on the sine) is the default's
    to the last bit."""
    from reachmpc.mission.scenario import scenario_path

    sc = load_scenario(scenario_path("side_by_side")).with_(duration=8.0)
    runs = [simulate(sc, [ReachSetController(table, second_step=n, second_step_beyond=0.0) for _ in range(2)], seed=3)
            for n in (0, 1)]
    np.testing.assert_array_equal(runs[0].x, runs[1].x)
    np.testing.assert_array_equal(runs[0].tau, runs[1].tau)


def test_second_step_runs_only_beyond_its_radius(table):
    """The second step looks ahead only where the tracking cost rate e'Qe exceeds that of a
    ``second_step_beyond`` metre offset: with a radius beyond every error of the mission the closed
    loop is the one step's to the last bit, with 0 it looks ahead at every step, and the default
    (1 m) on the pair's 3 m start does so in the transient only."""
    from reachmpc.mission.scenario import scenario_path

    sc = load_scenario(scenario_path("side_by_side")).with_(duration=8.0)

    def run(**kw):
        cs = [ReachSetController(table, **kw) for _ in range(2)]
        res = simulate(sc, cs, seed=3)
        return res, sum(1 for row in res.infos for inf in row if inf.get("second_step")), sum(len(r) for r in res.infos)

    one, n_one, steps = run(second_step=0)
    far, n_far, _ = run(second_step=4, second_step_beyond=1e6)
    every, n_every, _ = run(second_step=4, second_step_beyond=0.0)
    default, n_default, _ = run()
    assert n_one == n_far == 0
    np.testing.assert_array_equal(one.x, far.x)
    assert n_every == steps  # every step of both vehicles
    assert 0 < n_default < n_every
    slot = default.x_ref[:, :, :2]
    err = np.hypot(*(default.x[:, :, :2] - slot).transpose(2, 0, 1))
    assert err[0].max() > 1.0  # the 3 m start is beyond the radius


def test_step_reports_its_phases_inside_its_wall_time(table):
    """Each step's info carries the wall time of its compiled pass and, where the second step ran,
    of the second step (the speed benchmark's phases, issue 10 item 5): positive, and together
    within the step's own wall time as the simulator measured it; no second-step time without
    the second step."""
    from reachmpc.mission.scenario import scenario_path

    sc = load_scenario(scenario_path("side_by_side")).with_(duration=3.0)
    for beyond in (0.0, 1e6):
        res = simulate(sc, [ReachSetController(table, second_step=4, second_step_beyond=beyond) for _ in range(2)],
                       seed=1)
        for m, row in enumerate(res.infos):
            for i, inf in enumerate(row):
                assert inf["t_pass_ms"] > 0.0
                assert ("t_second_ms" in inf) == bool(inf.get("second_step")) == (beyond == 0.0)
                assert inf["t_pass_ms"] + inf.get("t_second_ms", 0.0) <= 1e3 * res.step_times[m, i]


def test_second_step_stage_is_the_step_cost_without_the_value(table):
    """The stage the second step keeps (:meth:`ReachSetController._stage_costs`) is the cost (2.7)
    over the first period alone: the effort of each candidate's inputs about the slot's
    feed-forward plus the trapezoid of the tracking cost on the start and end errors, computed
    here from the candidates, the NumPy endpoints and the slot frame (one vehicle, a line:
    no formation term, no preview); the expanded candidates' two-step costs are that stage plus
    the best cost from their endpoints, and every other candidate is out."""
    from reachmpc.vehicle.frames import to_slot

    sc = line_scenario()
    c = ReachSetController(table, second_step=5, table_dtype="float64")  # the NumPy endpoints are float64
    c.reset(Setup.for_vehicle(sc, 0))
    rng = np.random.default_rng(11)
    for trial in range(3):
        t = 0.5 * (4 + 3 * trial)
        k_ref = int(round(t / c.T))
        x = c.x_ref[k_ref, 0] + rng.normal(scale=[1.5, 1.5, 0.4, 0.1, 0.05, 0.05])
        J, excess, world, _, _ = c.fused_costs(t, x)
        stage = c._stage_costs(k_ref, J)
        ref_world, _, _ = c.endpoints(x)
        e0 = to_slot(x[None], c.x_ref[k_ref, 0])[0]
        e1 = to_slot(ref_world, c.x_ref[k_ref + 1, 0])
        Q, R = np.asarray(sc.cost.Q), np.asarray(sc.cost.R)
        dtau = table.controls - c.tau_ref[k_ref, 0]
        effort = (dtau ** 2 @ R).sum(axis=1) * (c.T / table.controls.shape[1])
        track = 0.5 * c.T * ((e0[:3] ** 2 @ Q) + (e1[:, :3] ** 2 @ Q))
        np.testing.assert_allclose(stage, effort + track, rtol=1e-9, atol=1e-9)
        J1, world1 = J.copy(), world.copy()  # the workspace's: the second passes overwrite them
        J2, _, w2 = c._second_step(t, (), J, excess, world, stage)
        np.testing.assert_array_equal(w2, world1)
        top = np.argsort(J1)[:5]
        assert np.isfinite(J2[top]).all() and np.isinf(np.delete(J2, top)).all()
        k = int(top[0])
        best = c.fused_costs(t + c.T, world1[k])[0].min()
        np.testing.assert_allclose(J2[k], stage[k] + c.beta * best, rtol=1e-12)


def test_second_step_option_checked(table):
    for bad in (-1, 1.5, True, "4"):
        with pytest.raises(ValueError, match="second_step"):
            ReachSetController(table, second_step=bad)
    for bad in (-0.1, math.inf, math.nan, True):
        with pytest.raises(ValueError, match="second_step_beyond"):
            ReachSetController(table, second_step_beyond=bad)
    assert ReachSetController(table, refine_iters=2).second_step == 0  # the refinement replaces it
    assert ReachSetController(table, interpolate=True).second_step == 0


def test_second_step_at_the_end_of_the_sampled_reference(table):
    """The second pass reads the slot one sample beyond the step's own: at the last sample the
    controller holds it extends the reference first (issue 14 item 8: the path has no fixed end)."""
    sc = line_scenario(duration=5.0)
    c = ReachSetController(table)
    c.reset(Setup.for_vehicle(sc, 0))
    k = len(c.ref_times) - 2  # the last step whose own slots (k, k + 1) are covered
    t = k * c.T
    x = sc.reference_states(t)[0][0] + np.array([0.0, 3.0, 0.0, 0.0, 0.0, 0.0])
    d = c.step(t, x, [])
    assert d.info.get("second_step") and np.all(np.isfinite(d.tau))
    assert len(c.ref_times) > k + 2
