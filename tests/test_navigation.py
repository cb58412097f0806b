"""Navigation (issue 11): dead reckoning, acoustic position fixes, what the controller is told,
and where the process noise enters."""

import numpy as np
import pytest

from reachmpc.control.interface import Controller, Decision
from reachmpc.control.los import SlotTracker
from reachmpc.mission.config import ConfigError
from reachmpc.mission.scenario import load_scenario
from reachmpc.sim.experiments import (NOISES, SEED_TABLE, Cell, CellResult, Interpretation, RunResult,
                                      check_conclusions, ratio_comparison)
from reachmpc.sim.simulate import simulate
from reachmpc.vehicle.model import rk4_step

DRIFT = 0.1  # m/s, north and east: |drift| = 0.1 sqrt(2) m/s


def scenario(nav="fix", mode="ideal", mean=0.0, variance=0.0, entry="velocity", hold="period", duration=20.0,
             **navkw):
    return load_scenario({"duration": duration, "noise": {"mean": mean, "variance": variance, "entry": entry,
                                                          "hold": hold},
                          "channel": {"mode": mode, "delay": 0.1}, "navigation": {"kind": nav, **navkw}})


class Spy(Controller):
    """A line-of-sight tracker that records every state it is handed."""

    name = "spy"

    def __init__(self):
        self.inner_ctrl = SlotTracker()
        self.seen_step, self.seen_inner = [], []

    def reset(self, setup):
        super().reset(setup)
        self.inner_ctrl.reset(setup)

    def step(self, t, state, inbox, obstacles=()):
        self.seen_step.append((t, state.copy()))
        return self.inner_ctrl.step(t, state, inbox, obstacles)

    def inner(self, t, state, tau):
        self.seen_inner.append((t, state.copy()))
        return tau


def test_dead_reckoning_without_noise_equals_the_fix():
    a = simulate(scenario("fix"), lambda i: SlotTracker())
    b = simulate(scenario("dead_reckoning"), lambda i: SlotTracker())
    # the integral of the measured velocities is the true position up to rounding
    assert b.navigation["max_error_m"] < 1e-9
    assert np.max(np.abs(a.x - b.x)) < 1e-8


def test_constant_drift_grows_the_dead_reckoning_error_linearly():
    # A constant current the velocity sensors cannot see: x_true - x_DR = drift * t exactly
    # (whatever the controller does).
    sc = scenario("dead_reckoning", mean=DRIFT, variance=0.0)
    spy = [Spy(), Spy()]
    res = simulate(sc, spy)
    for i in range(sc.n):
        t = np.array([t for t, _ in spy[i].seen_step])
        est = np.array([s for _, s in spy[i].seen_step])
        k = np.round(t / sc.dt).astype(int)
        err = res.x[k, i, :2] - est[:, :2]
        np.testing.assert_allclose(err, DRIFT * t[:, None] * np.ones(2), atol=1e-9)
    assert res.navigation["max_error_m"] == pytest.approx(DRIFT * np.sqrt(2) * sc.duration, rel=1e-9)


def test_ideal_fixes_reset_the_estimate_every_fix_period():
    sc = scenario("acoustic_fix", mean=DRIFT, fix_period=0.5)
    spy = [Spy(), Spy()]
    res = simulate(sc, spy)
    drift = DRIFT * np.sqrt(2)
    assert res.navigation["max_error_m"] == pytest.approx(drift * (0.5 - sc.dt), rel=1e-6)
    for i in range(sc.n):  # fixes arrive at the sampling instants: the step sees the truth
        for t, s in spy[i].seen_step:
            np.testing.assert_allclose(s[:2], res.x[int(round(t / sc.dt)), i, :2], atol=1e-9)
    per_vehicle = int(round(sc.duration / 0.5)) + 1
    assert res.navigation["fixes_sent"] == res.navigation["fixes_used"] == sc.n * per_vehicle


def test_no_communication_means_no_fixes_the_open_loop_case():
    a = simulate(scenario("acoustic_fix", mode="none", mean=DRIFT), lambda i: SlotTracker())
    b = simulate(scenario("dead_reckoning", mode="none", mean=DRIFT), lambda i: SlotTracker())
    assert a.navigation["fixes_used"] == 0
    assert np.array_equal(a.x, b.x)


def test_delayed_fixes_are_carried_forward_by_dead_reckoning():
    drift = DRIFT * np.sqrt(2)
    pred = simulate(scenario("acoustic_fix", mode="delay", mean=DRIFT), lambda i: SlotTracker())
    # with prediction the error is the unseen drift since the fix was taken (< period + delay)
    assert pred.navigation["max_error_m"] == pytest.approx(drift * (0.5 + 0.1 - 0.05), rel=1e-6)
    stale = simulate(scenario("acoustic_fix", mode="delay", mean=DRIFT, predict=False), lambda i: SlotTracker())
    # without, the 0.1 s old position is taken as now: about 0.1 s of 1 m/s travel behind
    assert stale.navigation["max_error_m"] > 0.1 + drift * 0.1
    assert stale.navigation["rms_error_m"] > 1.5 * pred.navigation["rms_error_m"]


def test_lost_fixes_are_not_used():
    sc = load_scenario({"duration": 20.0, "noise": {"mean": DRIFT, "entry": "velocity"},
                        "channel": {"mode": "ideal", "loss": {"kind": "bernoulli", "p": 0.5}},
                        "navigation": {"kind": "acoustic_fix"}})
    res = simulate(sc, lambda i: SlotTracker())
    nav = res.navigation
    assert 0.3 * nav["fixes_sent"] < nav["fixes_used"] < 0.7 * nav["fixes_sent"]
    ideal = simulate(scenario("acoustic_fix", mean=DRIFT), lambda i: SlotTracker())
    assert nav["max_error_m"] > ideal.navigation["max_error_m"] + 0.5 * DRIFT


@pytest.mark.parametrize("nav", ["dead_reckoning", "acoustic_fix"])
def test_the_controller_never_sees_the_true_state(nav):
    sc = scenario(nav, mode="delay", mean=DRIFT, variance=0.02)
    spy = [Spy(), Spy()]
    res = simulate(sc, spy)
    for i in range(sc.n):
        for t, s in spy[i].seen_step[1:] + spy[i].seen_inner[1:]:
            true = res.x[int(round(t / sc.dt)), i]
            assert not np.allclose(s[:2], true[:2], atol=1e-6), f"vehicle {i} saw the true position at t={t}"
            np.testing.assert_array_equal(s[2:], true[2:])  # heading and velocities are measured


def test_fix_navigation_hands_the_true_state():
    sc = scenario("fix", mean=DRIFT, variance=0.02)
    spy = [Spy(), Spy()]
    res = simulate(sc, spy)
    for t, s in spy[1].seen_step + spy[1].seen_inner:
        np.testing.assert_array_equal(s, res.x[int(round(t / sc.dt)), 1])


class Hold(Controller):
    name = "hold"

    def step(self, t, state, inbox, obstacles=()):
        return Decision(np.array([4.0, 0.0]))


@pytest.mark.parametrize("hold", ["period", "step"])
def test_velocity_noise_is_a_current_on_the_kinematics(hold):
    sc = scenario("fix", mean=0.1, variance=0.02, entry="velocity", hold=hold, duration=2.0)
    res = simulate(sc, lambda i: Hold())
    rng = np.random.default_rng(np.random.SeedSequence(sc.seed).spawn(2)[0])
    x = sc.initial_states()
    tau = np.tile([4.0, 0.0], (sc.n, 1))
    for m in range(int(round(sc.duration / sc.mpc.T))):
        w = rng.normal(0.1, np.sqrt(0.02), size=(sc.n, 2)) if hold == "period" else None
        for _ in range(sc.substeps):
            acc = np.zeros((sc.n, 6))
            acc[:, :2] = w if hold == "period" else rng.normal(0.1, np.sqrt(0.02), size=(sc.n, 2))
            x = rk4_step(x, tau, sc.dt, sc.params, sc.current, acc)
    assert np.array_equal(res.x[-1], x)
    # a current changes the ground track, not the water-relative velocities: same u, v, r as without
    calm = simulate(scenario("fix", entry="velocity", duration=2.0), lambda i: Hold())
    np.testing.assert_allclose(res.x[:, :, 2:], calm.x[:, :, 2:], atol=1e-12)


def test_acceleration_noise_held_or_white_changes_the_velocities():
    a = simulate(scenario("fix", variance=0.1, entry="acceleration", hold="step", duration=2.0), lambda i: Hold())
    calm = simulate(scenario("fix", entry="acceleration", duration=2.0), lambda i: Hold())
    assert np.max(np.abs(a.x[:, :, 3:] - calm.x[:, :, 3:])) > 1e-3


@pytest.mark.parametrize("data, match", [
    ({"noise": {"entry": "position"}}, "noise.entry"),
    ({"noise": {"hold": "forever"}}, "noise.hold"),
    ({"navigation": {"kind": "gps"}}, "navigation.kind"),
    ({"navigation": {"fix_period": 0.07}}, "navigation.fix_period"),
    ({"navigation": {"fix_std": -1.0}}, "navigation.fix_std"),
    ({"navigation": {"estimate_current": True}}, "navigation.estimate_current"),
    ({"navigation": {"kind": "acoustic_fix", "current_time_constant": 0.0}}, "navigation.current_time_constant"),
])
def test_bad_navigation_and_noise_keys_are_refused(data, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario(data)


def test_cell_applies_its_interpretation_and_keeps_the_base_otherwise():
    base = scenario("acoustic_fix", entry="velocity", hold="step")
    sc = Cell("delay", (0.1, 0.02), predict=False).scenario(base)
    assert (sc.navigation.kind, sc.noise.entry, sc.noise.hold) == ("acoustic_fix", "velocity", "step")
    assert not sc.navigation.predict and not sc.channel.predict
    sc = Cell("none", (0.0, 0.1), interpretation=Interpretation("fix", "acceleration")).scenario(base)
    assert Interpretation.of(sc) == Interpretation("fix", "acceleration", "period")
    assert (sc.noise.mean, sc.noise.variance, sc.channel.mode) == (0.0, 0.1, "none")


def _fake_results(c_of):
    """CellResults whose every metric is ``c_of(row, noise)``."""
    out = {}
    for row, predict in (("none", True), ("ideal", True), ("delay", True), ("delay", False)):
        for nz in NOISES:
            cell = Cell(row, nz, predict=predict)
            v = c_of(cell.row, nz)
            out[cell.label] = CellResult.from_runs(cell, [0], [RunResult(0, dict(TM=v, FM=v, CM=v, C=v), 0, True)])
    cell = Cell("ideal", (0.0, 0.0))
    out[cell.label] = CellResult.from_runs(cell, [0], [RunResult(0, dict(TM=1.0, FM=1.0, CM=1.0, C=1.0), 0, True)])
    return out


def test_ratio_comparison_is_zero_on_the_seeds_own_table():
    seed = _fake_results(lambda row, nz: SEED_TABLE.get(row, SEED_TABLE["delay"])[nz][3]
                         * (1.1 if row == "delay-nopred" else 1.0))
    r = ratio_comparison(seed)
    assert r["score"] == pytest.approx(0.0, abs=1e-12)
    assert r["comm"]["0,0.1"]["ours"] == pytest.approx(524.9 / 48.4)
    assert {c["id"]: c["holds"] for c in check_conclusions(seed)} == {"1a": True, "1b": True, "2": True,
                                                                       "3a": True, "3b": True}
    doubled = _fake_results(lambda row, nz: SEED_TABLE.get(row, SEED_TABLE["delay"])[nz][3]
                            * (2.0 if row == "none" else 1.0) * (1.1 if row == "delay-nopred" else 1.0))
    assert ratio_comparison(doubled)["comm"]["0,0.25"]["log10_error"] == pytest.approx(np.log10(2.0))


@pytest.mark.parametrize("nav,mode,predict,est", [("acoustic_fix", "delay", True, False),
                                                  ("acoustic_fix", "delay", False, False),
                                                  ("acoustic_fix", "none", True, False),
                                                  ("dead_reckoning", "ideal", True, False),
                                                  ("acoustic_fix", "delay", True, True)])
def test_compiled_navigation_bit_identical_to_the_numpy_statement(monkeypatch, nav, mode, predict, est):
    """Navigation.propagate (compiled dead reckoning and estimate, the fix channel polled only
    when something can arrive) equals propagate_reference (the NumPy statements) bit for bit:
    the whole closed loop, the estimate errors and the fix counts, under a random current, a
    lossy delayed fix channel with jitter, and a fix error."""
    from dataclasses import replace

    from reachmpc.mission.scenario import ChannelSection, LossSection
    from reachmpc.sim.navigation import Navigation

    sc = scenario(nav, mode=mode, mean=0.05, variance=0.02, hold="step", duration=30.0, fix_std=0.3)
    sc = sc.with_(channel=replace(sc.channel, jitter_std=0.07, loss=LossSection(kind="bernoulli", p=0.3)),
                  navigation=replace(sc.navigation, predict=predict, estimate_current=est))
    assert isinstance(sc.channel, ChannelSection)
    fast = simulate(sc, lambda i: SlotTracker(), seed=11)
    monkeypatch.setattr(Navigation, "propagate", Navigation.propagate_reference)
    ref = simulate(sc, lambda i: SlotTracker(), seed=11)
    np.testing.assert_array_equal(fast.x, ref.x)
    np.testing.assert_array_equal(fast.tau, ref.tau)
    assert fast.navigation == ref.navigation
    if nav == "acoustic_fix" and mode != "none":
        assert 0 < fast.navigation["fixes_used"] < fast.navigation["fixes_sent"]  # some fixes lost
        assert fast.navigation["max_error_m"] > 0.0


class CurrentSpy(Spy):
    """A :class:`Spy` that also records the current it is given (Controller.set_current)."""

    def reset(self, setup):
        super().reset(setup)
        self.currents = []

    def step(self, t, state, inbox, obstacles=()):
        self.currents.append((t, self.current))
        return super().step(t, state, inbox, obstacles)


def test_current_estimate_converges_geometrically_to_an_unseen_steady_current():
    """Exact fixes every period without delay, an unseen steady current ``w``: each fix's
    innovation is ``(w - c_hat) Delta`` (the dead reckoning integrated ``c_hat`` since the last
    fix), so the estimate the controller is given at step ``m`` is ``w (1 - (1 - alpha)^m)``,
    ``alpha = Delta / tau_c`` (navigation module docstring), to rounding; and the position
    estimate error shrinks with it."""
    tau_c = 5.0
    sc = scenario("acoustic_fix", mean=DRIFT, duration=30.0, estimate_current=True, current_time_constant=tau_c)
    spies = [CurrentSpy(), CurrentSpy()]
    res = simulate(sc, spies)
    alpha = sc.mpc.T / tau_c
    for spy in spies:
        assert len(spy.currents) == round(sc.duration / sc.mpc.T)
        for t, c in spy.currents:
            m = round(t / sc.mpc.T)
            np.testing.assert_allclose(c, DRIFT * (1.0 - (1.0 - alpha) ** m) * np.ones(2), atol=1e-9)
    off = simulate(scenario("acoustic_fix", mean=DRIFT, duration=30.0), lambda i: SlotTracker())
    assert res.navigation["rms_error_m"] < 0.5 * off.navigation["rms_error_m"]
    m_end = round(sc.duration / sc.mpc.T)
    np.testing.assert_allclose(res.navigation["current_estimate_m_s"],
                               DRIFT * (1.0 - (1.0 - alpha) ** m_end) * np.ones((sc.n, 2)), atol=1e-9)
    assert "current_estimate_m_s" not in off.navigation


def test_current_estimate_without_noise_stays_zero():
    """Nothing unseen moves the vehicles: every innovation is zero (to rounding), the estimate
    stays zero, and the closed loop is the one without estimation."""
    spies = [CurrentSpy(), CurrentSpy()]
    res = simulate(scenario("acoustic_fix", mode="delay", estimate_current=True), spies)
    plain = simulate(scenario("acoustic_fix", mode="delay"), lambda i: SlotTracker())
    assert max(abs(v) for spy in spies for _, c in spy.currents for v in c) < 1e-9
    np.testing.assert_allclose(res.x, plain.x, atol=1e-8)


def test_set_current_refuses_bad_values_naming_them():
    from reachmpc.control.validation import ControllerInputError
    from reachmpc.control.interface import Setup

    spy = Spy()
    with pytest.raises(ControllerInputError, match="before set_current"):
        spy.set_current((0.1, 0.0))
    spy.reset(Setup.for_vehicle(scenario(), 0))
    for bad in ([np.nan, 0.0], [1.0], "north"):
        with pytest.raises(ControllerInputError, match="set_current expects two finite numbers"):
            spy.set_current(bad)
    spy.set_current((0.1, -0.2))
    assert spy.current == (0.1, -0.2)


def test_interpretation_with_the_current_estimate_round_trips():
    ip = Interpretation.parse("acoustic_fix+current/velocity/step")
    sc = Cell("ideal", (0.1, 0.02), interpretation=ip).scenario(scenario())
    assert (sc.navigation.kind, sc.navigation.estimate_current) == ("acoustic_fix", True)
    assert Interpretation.of(sc) == ip
    plain = Cell("ideal", (0.1, 0.02), interpretation=Interpretation.parse("acoustic_fix/velocity/step"))
    assert not plain.scenario(sc).navigation.estimate_current
