"""Fuzz of the acoustic channel (issue 13, item 5): generated parameters and message streams.

Properties: a generated :class:`ChannelConfig` (loss model, delay, bit rate, jitter, duplicates,
dropout schedule; garbage mixed in) is refused with one ``ValueError`` / ``TypeError`` line naming
the bad parameter, or accepted with finite nominal delays; a generated stream of sends and receives
through an accepted channel (bare, and wrapped in :class:`reachmpc.sim.faults.FaultyChannel`)
raises only one-line ``ValueError`` for a bad send, never hands out a message before its arrival
time or one that was not sent, keeps payloads intact (unless damaged on purpose), and conserves
messages at every point: per link ``sent - lost - dropped + duplicated == delivered + in_flight +
waiting`` (half-duplex queues), with
finite loss rates in [0, 1] (:class:`reachmpc.sim.channel.LinkStats`).
"""

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from reachmpc.sim.channel import (AcousticChannel, Bernoulli, ChannelConfig, DuneRange, GilbertElliott,
                                  NoLoss)
from reachmpc.sim.faults import PayloadFaults

from fuzz_util import fuzz_settings, long_run, one_line

NAN, INF = math.nan, math.inf
#: garbage for every parameter (non-finite, negative, not a number); ``maybe_bad`` adds more per kind
BAD = [NAN, INF, -INF, -1.0, -1e-9, "0.5", [0.1], True]


def maybe_bad(good, name, bad_names, extra=(None,)):
    """``good`` mostly, a garbage value 1 in 20 (its parameter name recorded in ``bad_names``)."""
    @st.composite
    def pick(draw):
        if draw(st.integers(0, 19)) == 0:
            bad_names.append(name)
            return draw(st.sampled_from(BAD + list(extra)))
        return draw(good)
    return pick()


@st.composite
def channel_configs(draw):
    """``(kwargs builder, parameter names made bad)``: building may raise."""
    bad: list = []
    kw = {}
    kw["sound_speed"] = draw(maybe_bad(st.floats(10.0, 1e4), "sound_speed", bad, (None, 0.0)))
    kw["bit_rate"] = draw(maybe_bad(st.one_of(st.none(), st.floats(1.0, 1e5)), "bit_rate", bad, (0.0,)))
    kw["fixed_delay"] = draw(maybe_bad(st.one_of(st.none(), st.floats(0.0, 5.0)), "fixed_delay", bad, ()))
    kw["jitter_std"] = draw(maybe_bad(st.floats(0.0, 3.0), "jitter_std", bad))
    kw["duplicate_prob"] = draw(maybe_bad(st.floats(0.0, 1.0), "duplicate_prob", bad, (None, 1.5)))
    kw["enabled"] = draw(st.booleans() | st.just(True))
    kind = draw(st.sampled_from(["none", "bernoulli", "ge", "dune"]))
    prob = st.floats(0.0, 1.0)
    pb = (None, 1.5)
    if kind == "bernoulli":
        kw["loss"] = ("bernoulli", {"p_loss": draw(maybe_bad(prob, "p_loss", bad, pb))})
    elif kind == "ge":
        ge = {k: draw(maybe_bad(prob, k, bad, pb)) for k in ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad")}
        if ge["p_good_to_bad"] == 0 and ge["p_bad_to_good"] == 0:
            bad.append("p_good_to_bad")  # a chain that never moves: refused
        kw["loss"] = ("ge", ge)
    elif kind == "dune":
        kw["loss"] = ("dune", {k: draw(maybe_bad(st.floats(1.0, 5000.0), k, bad, (None, 0.0))) for k in
                               ("sigma_d", "sigma_s", "max_range")})
    else:
        kw["loss"] = ("none", {})
    sched = {}
    for _ in range(draw(st.integers(0, 2))):
        link = draw(st.tuples(st.integers(0, 3), st.integers(0, 3)))
        a = draw(st.floats(0.0, 20.0))
        b = a + draw(st.floats(0.0, 10.0))
        if draw(st.integers(0, 7)) == 0:
            bad.append("dropout")
            a, b = draw(st.sampled_from([(b + 1.0, a), (NAN, 1.0), (0.0, NAN), ("x", 1.0)]))
        sched.setdefault(link, []).append((a, b))
    kw["dropout_schedule"] = sched
    return kw, bad


LOSSES = {"none": NoLoss, "bernoulli": Bernoulli, "ge": GilbertElliott, "dune": DuneRange}


def build(kw):
    kind, args = kw["loss"]
    return ChannelConfig(**{**kw, "loss": LOSSES[kind](**args)})


@st.composite
def streams(draw):
    """Sends (sender, receiver, dt since the last event, distance, size, payload) and receives."""
    ev = []
    for _ in range(draw(st.integers(1, 40))):
        dt = draw(st.sampled_from([0.0, 0.05, 0.5, 2.0]) | st.floats(0.0, 3.0))
        if draw(st.integers(0, 2)):
            s, r = draw(st.integers(0, 2)), draw(st.integers(0, 2))
            dist = draw(st.floats(0.0, 4000.0) | st.sampled_from([NAN, INF, -1.0]) if draw(st.integers(0, 9)) == 0
                        else st.floats(0.0, 4000.0))
            size = draw(st.integers(1, 200) if draw(st.integers(0, 9)) else st.sampled_from([0, -3, 2.5, 10**6]))
            ev.append(("send", dt, s, r, dist, size, draw(st.integers(0, 10**6))))
        else:
            ev.append(("recv", dt, draw(st.integers(0, 2))))
    return ev


def _conserved(ch):
    st_ = ch.stats()
    for ls in [st_.total, *st_.links.values()]:
        c = ls.counts()
        assert all(isinstance(c[k], int) and c[k] >= 0 for k in c if k != "loss_rate"), c
        # half-duplex modems (queued frames wait for the transmitter; a bounded queue drops)
        assert c["sent"] - c["lost"] - c["dropped"] + c["duplicated"] == c["delivered"] + c["in_flight"] + c["waiting"], c
        assert math.isfinite(c["loss_rate"]) and 0.0 <= c["loss_rate"] <= 1.0, c
    return st_


def run_stream(ch, events, faulty):
    t = 0.0
    sent = {}  # (sender, receiver, seq) -> (send time, payload)
    seqs = {}  # per link: the sequence number of its next accepted send (a queued frame returns None)
    for ev in events:
        t += ev[1]
        if ev[0] == "send":
            _, _, s, r, dist, size, tag = ev
            payload = np.array([t, 0.0, float(tag), s, r, 1.0, 2.0, 3.0])
            bad = not (isinstance(dist, float) and math.isfinite(dist) and dist >= 0) or not (
                isinstance(size, int) and size > 0)
            try:
                m = ch.send(s, r, t, payload, size, dist)
            except ValueError as exc:
                one_line(str(exc))
                assert bad, (exc, ev)
                continue
            assert not bad or not ch.config.enabled, ("accepted a bad send", ev)
            if ch.config.enabled:
                seq = seqs.get((s, r), 0)
                seqs[(s, r)] = seq + 1
                sent[(s, r, seq)] = (t, payload)
            if m is not None:
                assert m.arrival_time >= t and math.isfinite(m.arrival_time)
                assert sent[(s, r, m.seq)][0] == t
        else:
            got = ch.receive(ev[2], t)
            for m in got:
                assert m.receiver == ev[2] and m.arrival_time <= t
                key = (m.sender, m.receiver, m.seq)
                assert key in sent, "delivered a message that was not sent"
                t0, p = sent[key]
                assert m.send_time == t0 and m.arrival_time >= t0
                if not faulty:
                    np.testing.assert_array_equal(m.payload, p)
        _conserved(ch)
    # drain: everything in flight arrives eventually (finite arrival times)
    for r in range(3):
        assert math.isfinite(ch.next_arrival(r)) or ch.pending(r) == 0
        ch.receive(r, math.inf)
    st_ = _conserved(ch)
    assert st_.total.in_flight == 0
    return st_


def _fuzz(n):
    counts = {"refused": 0, "accepted": 0, "messages": 0, "damaged": 0}

    @fuzz_settings(n)
    @given(channel_configs(), streams(), st.integers(0, 2**32 - 1), st.booleans())
    def check(cfg_bad, events, seed, faulty):
        kw, bad = cfg_bad
        try:
            cfg = build(kw)
        except (ValueError, TypeError) as exc:
            msg = one_line(str(exc))
            assert bad, ("refused a good config", kw, msg)
            assert any(b in msg for b in bad), (msg, bad)
            counts["refused"] += 1
            return
        assert not bad, ("accepted a bad config", kw, bad)
        for d in (0.0, 150.0, 3000.0):
            assert math.isfinite(cfg.nominal_delay(d, 32)) and cfg.nominal_delay(d, 32) >= 0
        counts["accepted"] += 1
        rng = np.random.default_rng(seed)
        ch = AcousticChannel(cfg, rng)
        if faulty:
            ch = PayloadFaults(0.5, 2, 0.2).wrap(ch, np.random.default_rng(seed + 1))
        st_ = run_stream(ch, events, faulty)
        counts["messages"] += st_.total.sent
        if faulty:
            f = ch.fault_counts()
            assert f["corrupted"] + f["truncated"] <= 2 * st_.total.delivered
            counts["damaged"] += f["corrupted"] + f["truncated"]

    check()
    print(f"\nchannel fuzz: {counts}")
    assert counts["refused"] > 0 and counts["accepted"] > 0 and counts["messages"] > 0


def test_channel_fuzz():
    _fuzz(100)


@pytest.mark.slow
def test_channel_fuzz_long():
    _fuzz(long_run(4000))


def test_fault_wrapper_keeps_clean_messages_and_damages_the_wire_image():
    """Without faults the wrapper hands over the very messages; with every message corrupted by
    one bit flip, the decoded payload differs from the sent one in exactly one field."""
    from reachmpc.control.messages import encode_state
    from reachmpc.sim.faults import from_wire, to_wire

    payload, size = encode_state(12.5, np.array([1.0, -2.0, 0.3, 1.1, 0.01, -0.02]), np.full((4, 2), 0.25), 0.5)
    np.testing.assert_array_equal(from_wire(to_wire(payload)), payload)
    assert len(to_wire(payload)) == size  # the wire image is the message's size on the channel
    clean = PayloadFaults().wrap(AcousticChannel(ChannelConfig(fixed_delay=0.0)), np.random.default_rng(0))
    m = clean.send(0, 1, 0.0, payload, size, 10.0)
    assert clean.receive(1, 0.0)[0] is m
    ch = PayloadFaults(corrupt_prob=1.0, bit_flips=1).wrap(AcousticChannel(ChannelConfig(fixed_delay=0.0)),
                                                          np.random.default_rng(1))
    changed = []
    for k in range(50):
        ch.send(0, 1, float(k), payload, size, 10.0)
        got = ch.receive(1, float(k))[0].payload
        assert got.shape == payload.shape
        with np.errstate(invalid="ignore"):
            changed.append(int(np.sum(~((got == payload) | (np.isnan(got) & np.isnan(payload))))))
    assert ch.fault_counts()["corrupted"] == 50
    # one flipped bit changes one field, or none (a NaN bit pattern flipped to another NaN)
    assert set(changed) <= {0, 1} and sum(changed) >= 45
    tr = PayloadFaults(truncate_prob=1.0).wrap(AcousticChannel(ChannelConfig(fixed_delay=0.0)),
                                               np.random.default_rng(2))
    tr.send(0, 1, 0.0, payload, size, 10.0)
    assert tr.receive(1, 0.0)[0].payload.size < payload.size


@pytest.mark.parametrize("kw, field", [
    ({"fixed_delay": INF}, "fixed_delay"),  # before: accepted, messages never arrived
    ({"jitter_std": INF}, "jitter_std"),  # before: accepted, infinite arrival times
    ({"sound_speed": "1500"}, "sound_speed"),  # before: TypeError '>' not supported ...
    ({"bit_rate": [100.0]}, "bit_rate"),
    ({"duplicate_prob": True}, "duplicate_prob"),  # before: taken as 1
    ({"dropout_schedule": {(0, 1): [("x", 1.0)]}}, "dropout_schedule"),  # before: could not convert ...
    ({"dropout_schedule": {("a", 1): [(0.0, 1.0)]}}, "dropout_schedule"),
    ({"loss": lambda: DuneRange(sigma_d=INF)}, "DuneRange.sigma_d"),
])
def test_channel_parameters_found_by_the_fuzzer(kw, field):
    with pytest.raises(ValueError) as e:
        ChannelConfig(**{k: v() if callable(v) else v for k, v in kw.items()})
    assert one_line(str(e.value)).startswith(field), str(e.value)
