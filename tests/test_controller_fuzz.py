"""Fuzz of the Controller boundary (issue 13, item 1): generated states, times and messages.

Properties, for the LQ MPC, the reach-set MPC (small table) and the LOS tracker:

* non-strict (the control loop): no exception, every command two finite numbers inside the
  actuator box, every outgoing message finite, the fast loop finite and inside the box too;
  an input known to be invalid gives the safe command with ``Decision.fallback`` naming it;
* strict: an input known to be invalid raises one :class:`ControllerInputError` line (never a
  silent accept); any other refusal is one line of ``ControllerInputError`` /
  ``ControllerOutputError``;
* a bad message is dropped and counted, never stored.

Bounded examples in the default run; ``-m slow`` runs 600 calls per controller.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from reachmpc.control.interface import (ControllerInputError, ControllerOutputError, Decision, Setup,
                                        safe_command)
from reachmpc.control.messages import Message, encode_state
from reachmpc.control.registry import factory
from reachmpc.mission.scenario import load_scenario, scenario_path

from small_table import build_small_table

SC = load_scenario(scenario_path("side_by_side")).with_(duration=10.0)
P = SC.params
T = SC.mpc.T
BAD_FLOATS = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e12]


@pytest.fixture(scope="module")
def table_dir(tmp_path_factory):
    return build_small_table(tmp_path_factory.mktemp("fuzz") / "small")


#: the reach-set MPC with its rollout at every step (docs/design.md 10.23-10.24): the look-ahead flies
#: the fuzzed neighbour messages it keeps, so it is fuzzed too
ROLLOUT = {"rollout": 3, "rollout_periods": 2, "rollout_beyond": 0.0}


def make(name, table_dir):
    opts = {"table": str(table_dir)} if name.startswith("reachset") else {}
    if name == "reachset_rollout":
        name, opts = "reachset", {**opts, **ROLLOUT}
    c = factory(name, **opts)(SC)[0]
    c.reset(Setup.for_vehicle(SC, 0))
    return c


# ---------------------------------------------------------------------------------- strategies
def _ref(k):
    xr, _ = SC.reference_at(k * T)
    return xr[0]


@st.composite
def states(draw, k):
    """(state, known_bad): a perturbed reference state, or garbage."""
    kind = draw(st.sampled_from(["good", "good", "bad_value", "shape", "heading", "type"]))
    x = _ref(k) + np.array(draw(st.lists(st.floats(-3, 3), min_size=6, max_size=6))) * [3, 3, 1, 0.3, 0.1, 0.2]
    if kind == "good":
        return x, False
    if kind == "heading":
        x[2] += draw(st.sampled_from([1e3, -1e5, 1e6, 2 * math.pi * 7]))
        return x, False  # a large but finite heading is wrapped, not refused
    if kind == "bad_value":
        x[draw(st.integers(0, 5))] = draw(st.sampled_from(BAD_FLOATS))
        return x, True
    if kind == "shape":
        return np.zeros(draw(st.sampled_from([0, 5, 7, 12]))), True
    return draw(st.sampled_from([None, "abc", {"x": 1}, [[1, 2], [3]]])), True


@st.composite
def messages(draw, k):
    """(message, known_bad)."""
    t = k * T
    kind = draw(st.sampled_from(["good", "good", "nan", "length", "future", "inf_stamp", "sender",
                                 "plan_dt", "huge_state", "object"]))
    stamp = max(0.0, t - T * draw(st.integers(0, 4)))
    x1, _ = SC.reference_at(stamp)
    x = x1[1] + np.array(draw(st.lists(st.floats(-2, 2), min_size=6, max_size=6))) * [2, 2, 0.5, 0.2, 0.1, 0.1]
    plan = np.tile(SC.reference_at(stamp)[1][1], (4, 1))
    payload, size = encode_state(stamp, x, plan, T)
    sender, bad = 1, kind != "good"
    if kind == "nan":
        payload[draw(st.integers(0, payload.size - 1))] = draw(st.sampled_from(BAD_FLOATS[:3]))
    elif kind == "length":
        payload = payload[: draw(st.sampled_from([0, 3, 7, 9]))]
    elif kind == "future":
        payload[0] = t + draw(st.sampled_from([1.0, 100.0, 1e9]))
    elif kind == "inf_stamp":
        payload[0] = draw(st.sampled_from([math.inf, -math.inf, -5.0]))
    elif kind == "sender":
        sender = draw(st.sampled_from([0, 2, 7, -1]))
    elif kind == "plan_dt":
        payload[1] = draw(st.sampled_from([0.0, -0.5, 1e9]))
    elif kind == "huge_state":
        payload[2 + draw(st.sampled_from([0, 3, 5]))] = 1e9
    elif kind == "object":
        return "not a message", True
    return Message(sender, 0, stamp, payload, size, t), bad


@st.composite
def calls(draw):
    """A short sequence of boundary calls: (t, state, inbox, known_bad)."""
    ks = sorted(draw(st.lists(st.integers(0, int(SC.duration / T) - 1), min_size=1, max_size=4)))
    out = []
    for k in ks:
        t = k * T
        state, bad = draw(states(k))
        tkind = draw(st.sampled_from(["grid"] * 6 + ["jitter", "off", "nan", "negative", "back"]))
        if tkind == "jitter":
            t += draw(st.floats(-1e-4, 1e-4))
        elif tkind == "off":
            t += 0.37 * T
            bad = True
        elif tkind == "nan":
            t, bad = draw(st.sampled_from([math.nan, math.inf, "3"])), True
        elif tkind == "negative":
            t, bad = -T, True
        elif tkind == "back" and out:
            t, bad = -1.0, True  # marker: replaced below by a time before the previous one
        inbox = [draw(messages(k)) for _ in range(draw(st.integers(0, 3)))]
        out.append([t, state, inbox, bad])
    for j, c in enumerate(out):
        if c[0] == -1.0 and j:
            prev = [o[0] for o in out[:j] if isinstance(o[0], float) and math.isfinite(o[0]) and o[0] >= 0]
            c[0] = (max(prev) - T) if prev and max(prev) >= T else -T
    return out


# ---------------------------------------------------------------------------------- properties
def _valid(tau):
    tau = np.asarray(tau, float)
    return tau.shape == (2,) and np.all(np.isfinite(tau)) and np.all(tau >= P.tau_lb) and np.all(tau <= P.tau_ub)


def run_loop(c, seq, counts):
    """Non-strict: the control loop never raises, never emits NaN."""
    for t, state, inbox, bad in seq:
        try:
            d = c.decide(t, state, [m for m, _ in inbox], ())
        except Exception as exc:  # noqa: BLE001 - counted: the property is that there are none
            counts["exceptions"] += 1
            counts["last"] = f"{type(exc).__name__}: {exc}"
            continue
        assert isinstance(d, Decision)
        if not _valid(d.tau):
            counts["nan_commands"] += 1
        if d.message is not None and not np.all(np.isfinite(d.message)):
            counts["nan_messages"] += 1
        if bad and not (d.fallback or "").startswith("safe:"):
            counts["silent_accepts"] += 1
        if not bad:
            known_bad_msgs = sum(b for _, b in inbox)
            if d.dropped_messages < known_bad_msgs:
                counts["bad_messages_kept"] += 1
        x = np.asarray(state, float) if not bad else np.zeros(6)
        for s in range(3):
            tau = c.inner(float(t) + s * SC.dt if isinstance(t, float) and math.isfinite(t) else 0.0,
                          x, d.tau)
            if not _valid(tau):
                counts["nan_inner"] += 1
        counts["calls"] += 1


def run_strict(c, seq, counts):
    for t, state, inbox, bad in seq:
        bad_any = bad or any(b for _, b in inbox)
        try:
            d = c.decide(t, state, [m for m, _ in inbox], (), strict=True)
        except ControllerInputError as exc:
            assert "\n" not in str(exc) and str(exc)
            counts["refused"] += 1
            continue
        except ControllerOutputError as exc:
            assert "\n" not in str(exc) and str(exc)
            counts["step_errors"] += 1
            continue
        except Exception as exc:  # noqa: BLE001
            counts["unclear"] += 1
            counts["last"] = f"{type(exc).__name__}: {exc}"
            continue
        if bad_any:
            counts["silent_accepts"] += 1
        assert _valid(d.tau)


CONTROLLERS = ["lqmpc", "reachset", "los"]


def _fuzz(name, table_dir, n):
    counts = {k: 0 for k in ("calls", "exceptions", "nan_commands", "nan_messages", "silent_accepts",
                             "bad_messages_kept", "nan_inner")}
    strict = {k: 0 for k in ("refused", "step_errors", "unclear", "silent_accepts")}

    @settings(max_examples=n, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(calls())
    def check(seq):
        run_loop(make(name, table_dir), seq, counts)
        run_strict(make(name, table_dir), seq, strict)

    check()
    print(f"\nfuzz {name}: loop {counts}, strict {strict}")
    assert counts["calls"] > 0
    for k in ("exceptions", "nan_commands", "nan_messages", "silent_accepts", "bad_messages_kept", "nan_inner"):
        assert counts[k] == 0, (k, counts)
    assert strict["unclear"] == 0 and strict["silent_accepts"] == 0, strict
    assert strict["refused"] > 0


@pytest.mark.parametrize("name", CONTROLLERS + ["reachset_rollout"])
def test_controller_boundary_fuzz(name, table_dir):
    _fuzz(name, table_dir, 25)


@pytest.mark.slow
@pytest.mark.parametrize("name", CONTROLLERS)
def test_controller_boundary_fuzz_long(name, table_dir):
    _fuzz(name, table_dir, 250)


# ---------------------------------------------------------------------------------- targeted
@pytest.mark.parametrize("name", CONTROLLERS)
def test_time_must_not_go_back(name, table_dir):
    """Issue 16 item 9: a step at a time before the last one is refused alike by every controller."""
    c = make(name, table_dir)
    x0 = SC.initial_states()[0]
    c.decide(2.0, x0, [])
    with pytest.raises(ControllerInputError, match="time must not go back"):
        c.decide(1.0, x0, [], strict=True)
    d = c.decide(1.0, x0, [])
    assert d.fallback == "safe:time_went_back" and np.array_equal(d.tau, safe_command(c.setup))
    assert d.message is None
    assert np.array_equal(c.inner(1.05, x0, d.tau), d.tau)  # the fast loop holds the safe command
    d = c.decide(2.5, x0, [])  # the mission goes on
    assert d.fallback is None or not d.fallback.startswith("safe:")


def test_near_grid_times_are_snapped_and_alike(table_dir):
    for name in CONTROLLERS:
        a, b = make(name, table_dir), make(name, table_dir)
        x0 = SC.initial_states()[0]
        da, db = a.decide(1.0, x0, []), b.decide(1.0 + 2e-4, list(x0), [])
        np.testing.assert_array_equal(da.tau, db.tau)


def test_a_bad_message_is_dropped_and_never_stored(table_dir):
    c = make("lqmpc", table_dir)
    xr, _ = SC.reference_at(0.0)
    payload, size = encode_state(0.0, xr[1])
    good = Message(1, 0, 0.0, payload, size, 0.0)
    inf_stamp = payload.copy()
    inf_stamp[0] = 1e9  # "in the future": would poison the model (no later message is newer)
    bad = Message(1, 0, 0.0, inf_stamp, size, 0.0)
    d = c.decide(0.0, xr[0], [bad, good])
    assert d.dropped_messages == 1 and c.message_drops["future_stamp"] == 1
    assert c.models[1].stamp == 0.0  # the good one was stored, the bad one was not
    d = c.decide(0.5, xr[0], [Message(1, 0, 0.5, encode_state(0.5, xr[1])[0], size, 0.5)])
    assert d.dropped_messages == 0 and c.models[1].stamp == 0.5
