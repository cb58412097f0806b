"""Closed-loop simulator: reproducibility, noise injection, command checks, metrics formulas."""

import numpy as np
import pytest

from reachmpc.control.interface import Controller, Decision
from reachmpc.control.los import SlotTracker
from reachmpc.sim.metrics import metrics
from reachmpc.vehicle.model import rk4_step
from reachmpc.mission.scenario import load_scenario
from reachmpc.sim.simulate import simulate


def short(**over):
    d = {"duration": 20.0, "noise": {"mean": 0.0, "variance": 0.1}}
    d.update(over)
    return load_scenario(d)


def test_same_seed_identical_different_seed_differs():
    sc = short()
    a = simulate(sc, lambda i: SlotTracker())
    b = simulate(sc, lambda i: SlotTracker())
    c = simulate(sc, lambda i: SlotTracker(), seed=1)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.tau, b.tau)
    assert not np.array_equal(a.x, c.x)


class Hold(Controller):
    """Holds a fixed command: lets the test integrate the same motion by hand."""

    name = "hold"

    def __init__(self, tau):
        self.tau = np.asarray(tau, float)

    def step(self, t, state, inbox, obstacles=()):
        return Decision(self.tau)


def test_noise_enters_body_accelerations_held_over_T():
    sc = short(noise={"mean": 0.1, "variance": 0.02}, duration=2.0)
    tau = np.array([4.0, 0.0])
    res = simulate(sc, lambda i: Hold(tau))
    # Re-draw the same stream and integrate by hand.
    ss = np.random.SeedSequence(sc.seed)
    rng = np.random.default_rng(ss.spawn(2)[0])
    x = sc.initial_states()
    for m in range(int(sc.duration / sc.mpc.T)):
        acc = np.zeros((sc.n, 6))
        acc[:, 3:] = rng.normal(0.1, np.sqrt(0.02), size=(sc.n, 3))
        for _ in range(sc.substeps):
            x = rk4_step(x, np.tile(tau, (sc.n, 1)), sc.dt, sc.params, sc.current, acc)
    assert np.array_equal(res.x[-1], x)


class Wild(Controller):
    def __init__(self, tau):
        self.tau = tau

    def step(self, t, state, inbox, obstacles=()):
        return Decision(np.asarray(self.tau, float))


@pytest.mark.parametrize("tau, match", [([1e3, 0.0], "actuator box"),
                                        ([np.nan, 0.0], "not two finite numbers"),
                                        ([1.0], "not two finite numbers")])
def test_bad_commands_are_refused(tau, match):
    """The Controller boundary (issue 13) replaces a bad command by the safe command (trim thrust
    of the reference speed, zero yaw moment) and records why; strict mode raises one line."""
    from reachmpc.control.interface import ControllerOutputError

    sc = short(duration=1.0)
    res = simulate(sc, lambda i: Wild(tau))
    p = sc.params
    safe = [np.clip(p.trim_thrust(sc.reference.speed), p.tau_u_min, p.tau_u_max), 0.0]
    assert np.array_equal(res.tau, np.broadcast_to(safe, res.tau.shape))
    assert all(f == "safe:invalid_command" for step in res.fallbacks for f in step)
    strict = Wild(tau)
    strict.strict = True
    with pytest.raises(ControllerOutputError, match=match):
        simulate(sc, [strict, Wild(tau)])


def test_metrics_of_a_known_offset():
    sc = short(noise={"mean": 0.0, "variance": 0.0}, duration=10.0)
    res = simulate(sc, lambda i: SlotTracker())
    # Replace the trajectory by the reference shifted 2 m north for both vehicles.
    res.x = res.x_ref.copy()
    res.x[..., 0] += 2.0
    res.tau = res.tau_ref[:-1].copy()
    m = metrics(res)
    assert m["TM"] == pytest.approx(2.0 * np.sqrt(10.0), rel=1e-9)
    assert m["FM"] == pytest.approx(0.0, abs=1e-9)
    assert m["CM"] == pytest.approx(0.0, abs=1e-12)
    n_samples = int(sc.duration / sc.mpc.T)
    assert m["C"] == pytest.approx(sc.n * n_samples * 4.0 * sc.cost.Q[0], rel=1e-9)


def test_obstacle_distance_and_collisions_are_logged():
    sc = load_scenario({"duration": 30.0, "reference": {"kind": "line"},
                        "obstacles": [{"polygon": [[10, -8], [14, -8], [14, -2], [10, -2]],
                                       "appear_time": 0.0}]})
    res = simulate(sc, lambda i: SlotTracker())
    assert res.collisions > 0 and res.min_obstacle_distance == 0.0


def test_tracker_converges_without_noise():
    sc = load_scenario({"duration": 120.0})
    res = simulate(sc, lambda i: SlotTracker())
    err = np.linalg.norm(res.x[-1, :, :2] - res.x_ref[-1, :, :2], axis=-1)
    assert np.all(err < 1.0)


def test_compiled_simulator_matches_the_numpy_path(monkeypatch):
    """The closed loop with the compiled substeps, RK4 and lower layer equals the per-step loop on
    the NumPy definitions (model.rk4_step, PlanTracker.command_reference) to 1e-9 (the plan's
    compiled ZOH agrees with NumPy's zoh to 1e-12, not to the bit), noise and obstacle on; the
    LQ MPC is the controller (it uses the shared PlanTracker and is deterministic)."""
    import reachmpc.sim.simulate as S
    from reachmpc.control.lowlevel import PlanTracker
    from reachmpc.control.registry import factory
    from reachmpc.mission.scenario import scenario_path

    from reachmpc.mission.scenario import NoiseSection

    sc = load_scenario(scenario_path("triangle_obstacle")).with_(duration=44.0,
                                                                 noise=NoiseSection(mean=0.0, variance=0.1))
    assert sc.obstacles[0].appear_time < 45.0
    make = factory("lqmpc")
    fast = simulate(sc, make(sc), seed=7)
    monkeypatch.setattr(S, "BATCHED", False)  # every substep through the hooks below
    monkeypatch.setattr(S, "rk4_all", lambda x, tau, dt, p, cur, acc, prm: rk4_step(x, tau, dt, p, cur, acc))
    monkeypatch.setattr(PlanTracker, "command", PlanTracker.command_reference)
    ref = simulate(sc, make(sc), seed=7)
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-9)  # the plan's ZOH: compiled vs NumPy, 1e-12
    np.testing.assert_allclose(fast.tau, ref.tau, rtol=0, atol=1e-9)
    assert abs(fast.min_obstacle_distance - ref.min_obstacle_distance) < 1e-9


@pytest.mark.parametrize("nav,mode", [("acoustic_fix", "acoustic"), ("acoustic_fix", "delay"), ("fix", "ideal"),
                                      ("dead_reckoning", "none")])
def test_batched_substeps_bit_identical_to_the_per_step_path(monkeypatch, nav, mode):
    """The compiled run of the substeps between fixes (simulate._substeps) gives the closed loop of
    the per-step path bit for bit: states, inputs, the navigation's errors and fix counts, under a
    held random current, a lossy delayed jittered fix channel and fix errors (LQ MPC: it uses the
    shared PlanTracker and is deterministic)."""
    from dataclasses import replace

    import reachmpc.sim.simulate as S
    from reachmpc.control.registry import factory
    from reachmpc.mission.scenario import LossSection, scenario_path

    base = load_scenario(scenario_path("side_by_side")).with_(duration=20.0)
    sc = base.with_(noise=replace(base.noise, mean=0.05, variance=0.05, entry="velocity"),
                    channel=replace(base.channel, mode=mode, jitter_std=0.05, loss=LossSection(kind="bernoulli", p=0.3)),
                    navigation=replace(base.navigation, kind=nav, fix_std=0.2))
    make = factory("lqmpc")
    calls = []
    monkeypatch.setattr(S, "_substeps", lambda *a, _f=S._substeps: calls.append(a[1] - a[0]) or _f(*a))
    fast = simulate(sc, make(sc), seed=4)
    assert sum(calls) > 0.5 * fast.tau.shape[0]  # most substeps ran compiled
    monkeypatch.setattr(S, "BATCHED", False)
    ref = simulate(sc, make(sc), seed=4)
    np.testing.assert_array_equal(fast.x, ref.x)
    np.testing.assert_array_equal(fast.tau, ref.tau)
    assert fast.navigation == ref.navigation


def test_batched_substeps_stop_before_a_non_finite_estimate():
    """_substeps hands a step whose estimate is not finite back to the guarded per-step path: it
    returns that step and leaves the state, the log and the navigation untouched."""
    import reachmpc.sim.simulate as S
    from reachmpc.control.lowlevel import PlanTracker
    from reachmpc.vehicle.model import LAUV, packed_params

    n, Sn, dt = 2, 10, 0.05
    trs = [PlanTracker(LAUV, dt, 0.5, (0.02, 0.2)) for _ in range(n)]
    x = np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 5.0, 0.0, 1.0, 0.0, 0.0]])
    for tr, xi in zip(trs, x):
        tr.plan(0.0, xi, np.array([[LAUV.trim_thrust(1.0), 0.3]]))
    plans = [tr.period_plan() for tr in trs]
    t0, XS, TAUS = np.array([q[0] for q in plans]), np.stack([q[1] for q in plans]), np.stack([q[2] for q in plans])
    K = np.stack([tr.K for tr in trs])
    xs, taus, acc = np.zeros((Sn + 1, n, 6)), np.zeros((Sn, n, 2)), np.zeros((Sn, n, 6))
    z3, z2 = np.zeros((1, 1, 2)), np.zeros((1, 2))
    args = (dt, t0, XS, TAUS, K, LAUV.tau_lb, LAUV.tau_ub, np.ones(n, bool))
    xa = x.copy()
    assert S._substeps(0, 4, *args, xa, np.empty((n, 6)), xs, taus, acc, 0, packed_params(LAUV), 0.0, 0.0,
                       0, z3, z2, z2, False, z2, xa, z3) == 4
    assert np.all(xs[1:5] != 0.0) and not np.array_equal(xa, x)
    xb = x.copy()
    xh = x.copy()
    xh[1, 0] = np.nan
    xs[:] = 0.0
    assert S._substeps(0, 4, *args, xb, np.empty((n, 6)), xs, taus, acc, 0, packed_params(LAUV), 0.0, 0.0,
                       1, np.zeros((11, n, 2)), x[:, :2].copy(), np.zeros((n, 2)), False, np.zeros((n, 2)), xh,
                       np.zeros((11, n, 2))) == 0
    np.testing.assert_array_equal(xb, x)
    assert np.all(xs == 0.0)


def test_reference_states_memo_and_shared_setups():
    """Scenario.reference_states is memoised per scenario object: the same numbers as a fresh
    object, each call a fresh copy (a caller may write into it), not pickled; the simulator's
    re-indexed Setup equals Setup.for_vehicle for every vehicle."""
    import pickle

    from reachmpc.control.interface import Controller, Decision, Setup
    from reachmpc.mission.scenario import scenario_path

    sc = load_scenario(scenario_path("formation5"))
    t = np.linspace(0.0, sc.duration, 301)
    a = sc.reference_states(t)
    a[0][:] = np.nan  # the caller's copy
    b = sc.reference_states(t)
    fresh = sc.with_(seed=sc.seed).reference_states(t)
    for u, v in zip(b, fresh):
        np.testing.assert_array_equal(u, v)
    for s in (0.0, 3.25, np.float64(3.25)):  # scalars too
        for u, v in zip(sc.reference_states(s), sc.with_(seed=sc.seed).reference_states(s)):
            np.testing.assert_array_equal(u, v)
    assert "_reference_cache" in sc.__dict__
    assert "_reference_cache" not in pickle.loads(pickle.dumps(sc)).__dict__
    for k in range(12):  # bounded
        sc.reference_states(t + k)
    assert len(sc.__dict__["_reference_cache"]) == sc.REFERENCE_CACHE

    seen = []

    class Rec(Controller):
        name = "rec"

        def reset(self, setup):
            super().reset(setup)
            seen.append(setup)

        def step(self, t, state, inbox, obstacles=()):
            return Decision(tau=np.array([self.setup.params.trim_thrust(1.0), 0.0]))

    simulate(sc.with_(duration=1.0), lambda i: Rec())
    assert [s.index for s in seen] == list(range(sc.n))
    assert all(s == Setup.for_vehicle(sc.with_(duration=1.0), s.index) for s in seen)
    assert len({id(s.scenario) for s in seen}) == 1  # one scenario object for the run
