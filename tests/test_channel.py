"""Tests of the acoustic channel and the neighbour model (reachmpc.sim.channel)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reachmpc.control.messages import EVOLOGICS_IM_MAX_BYTES, decode_state, encode_state
from reachmpc.sim.channel import AcousticChannel, Bernoulli, ChannelConfig, DuneRange, GilbertElliott, LinkState, NoLoss
from reachmpc.control.neighbours import NeighbourModel
from reachmpc.vehicle.model import LAUV, rk4_step

N_MSG = 10_000
PAYLOAD = np.zeros(7)


def _loss_rate(loss, distance=100.0, size=32, seed=2024, n=N_MSG):
    ch = AcousticChannel(ChannelConfig(loss=loss, fixed_delay=0.0), np.random.default_rng(seed))
    lost = np.array([ch.send(0, 1, float(i), PAYLOAD, size, distance) is None for i in range(n)])
    return lost, ch


# ------------------------------------------------------------------------------ delay


def test_arrival_time_is_propagation_plus_transmission():
    cfg = ChannelConfig(bit_rate=100.0)
    ch = AcousticChannel(cfg, np.random.default_rng(0))
    msg = ch.send(0, 1, 2.0, PAYLOAD, 32, 150.0)
    # 150 m / 1500 m/s = 0.1 s, 32 bytes * 8 / 100 bit/s = 2.56 s
    assert msg.arrival_time == pytest.approx(2.0 + 0.1 + 2.56, abs=1e-12)
    assert msg.delay == pytest.approx(2.66, abs=1e-12)
    # infinite bit rate: propagation only (the seed's 0.1 s at 150 m)
    ch = AcousticChannel(ChannelConfig(), np.random.default_rng(0))
    msg = ch.send(0, 1, 0.0, PAYLOAD, 110, 150.0)
    assert msg.arrival_time == pytest.approx(0.1, abs=1e-15)
    # IMC EstimatedState, 110 bytes at 100 bit/s: 8.8 s (reference file)
    assert cfg.nominal_delay(0.0, 110) == pytest.approx(8.8)
    # fixed delay overrides the propagation model
    ch = AcousticChannel(ChannelConfig(fixed_delay=0.1, bit_rate=100.0), np.random.default_rng(0))
    msg = ch.send(0, 1, 1.0, PAYLOAD, 64, 2000.0)
    assert msg.arrival_time == pytest.approx(1.1, abs=1e-15)


@settings(max_examples=40, deadline=None)
@given(
    d=st.floats(0.0, 3000.0),
    size=st.integers(1, 256),
    rate=st.sampled_from([None, 80.0, 100.0, 5300.0]),
    t=st.floats(0.0, 1e4),
)
def test_arrival_time_formula(d, size, rate, t):
    ch = AcousticChannel(ChannelConfig(bit_rate=rate), np.random.default_rng(0))
    msg = ch.send(3, 4, t, PAYLOAD, size, d)
    expected = t + d / 1500.0 + (0.0 if rate is None else 8.0 * size / rate)
    assert msg.arrival_time == pytest.approx(expected, rel=1e-12, abs=1e-12)
    assert ch.receive(4, msg.arrival_time - 1e-9 * (1 + expected)) == []
    assert ch.receive(4, msg.arrival_time) == [msg]


def test_nothing_received_before_arrival_with_jitter_and_duplicates():
    cfg = ChannelConfig(bit_rate=100.0, jitter_std=0.5, duplicate_prob=0.3, loss=Bernoulli(0.2))
    ch = AcousticChannel(cfg, np.random.default_rng(1))
    rng = np.random.default_rng(2)
    for i in range(300):
        s, r = (int(k) for k in rng.integers(3, size=2))
        ch.send(s, r, 0.1 * i, PAYLOAD, 32, rng.uniform(0, 500))
    got = []
    # half-duplex modems: 100 frames of 2.56 s per sender take 256 s on the air
    for t in np.concatenate([np.arange(0.0, 100.0, 0.05), np.arange(100.0, 400.0, 1.0)]):
        for r in range(3):
            msgs = ch.receive(r, t)
            assert all(m.arrival_time <= t and m.receiver == r for m in msgs)
            assert [m.arrival_time for m in msgs] == sorted(m.arrival_time for m in msgs)
            assert all(m.arrival_time >= m.send_time + 32 * 8 / 100.0 for m in msgs)
            got += msgs
    assert ch.pending() == 0
    tot = ch.stats().total
    assert tot.sent - tot.lost + tot.duplicated == tot.delivered == len(got)


def test_disabled_channel_carries_nothing():
    ch = AcousticChannel(ChannelConfig(enabled=False), np.random.default_rng(0))
    assert ch.send(0, 1, 0.0, PAYLOAD, 32, 10.0) is None
    assert ch.receive(1, 1e9) == [] and ch.stats().total.sent == 0


# ------------------------------------------------------------------------------ losses


def _within_3_sigma(measured, p, n, inflation=1.0):
    sigma = math.sqrt(p * (1 - p) / n * inflation)
    assert abs(measured - p) <= 3 * sigma, (measured, p, sigma)


def test_no_loss():
    lost, _ = _loss_rate(NoLoss(), n=1000)
    assert not lost.any()


@pytest.mark.parametrize("p", [0.05, 0.3, 0.7])
def test_bernoulli_loss_rate(p):
    lost, ch = _loss_rate(Bernoulli(p))
    _within_3_sigma(lost.mean(), p, N_MSG)
    assert ch.stats().links[(0, 1)].loss_rate == lost.mean()
    assert len(ch.dropped_times(0, 1)) == lost.sum()


@pytest.mark.parametrize("p_gb,p_bg", [(0.05, 0.3), (0.1, 0.5)])
def test_gilbert_elliott_stationary_loss_rate_and_bursts(p_gb, p_bg):
    ge = GilbertElliott(p_gb, p_bg)
    lost, _ = _loss_rate(ge)
    p = ge.loss_rate()
    assert p == pytest.approx(p_gb / (p_gb + p_bg))
    # losses follow the state chain, lag-1 correlation rho = 1 - p_gb - p_bg: the variance of the
    # sample mean is inflated by (1 + rho) / (1 - rho)
    rho = 1.0 - p_gb - p_bg
    _within_3_sigma(lost.mean(), p, N_MSG, inflation=(1 + rho) / (1 - rho))
    # burst lengths (runs of consecutive losses) are geometric with mean 1 / p_bg
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    se = math.sqrt(1 - p_bg) / p_bg / math.sqrt(len(bursts))
    assert abs(bursts.mean() - 1 / p_bg) <= 3 * se, (bursts.mean(), 1 / p_bg, se)
    # much burstier than Bernoulli at the same rate (mean run 1 / (1 - p))
    assert bursts.mean() > 1.5 / (1 - p)


def test_gilbert_elliott_state_is_per_link():
    ge = GilbertElliott(0.0, 0.0 + 1e-12)  # stays in its initial state forever (almost surely)
    link_a, link_b = LinkState(bad=True), LinkState(bad=False)
    rng = np.random.default_rng(0)
    assert not any(ge.delivered(rng, 0, 32, link_a) for _ in range(50))
    assert all(ge.delivered(rng, 0, 32, link_b) for _ in range(50))
    with pytest.raises(ValueError):
        ge.delivered(rng, 0, 32)


@pytest.mark.parametrize("d,size", [(150.0, 32), (500.0, 32), (1000.0, 64), (800.0, 400)])
def test_dune_delivery_probability(d, size):
    model = DuneRange()
    p_del = math.exp(-(d**2) / (2 * 750**2)) * math.exp(-(size**2) / (2 * 800**2))
    assert model.p_delivery(d, size) == pytest.approx(p_del, rel=1e-14)
    lost, _ = _loss_rate(model, distance=d, size=size)
    _within_3_sigma(lost.mean(), 1 - p_del, N_MSG)


def test_dune_reference_values_and_range_cutoff():
    m = DuneRange()
    assert m.p_delivery(150, 0) == pytest.approx(0.98, abs=0.005)
    assert m.p_delivery(500, 0) == pytest.approx(0.80, abs=0.005)
    assert m.p_delivery(1000, 0) == pytest.approx(0.41, abs=0.005)
    assert m.p_delivery(3000.1, 1) == 0.0
    lost, _ = _loss_rate(m, distance=3500.0, n=100)
    assert lost.all()


def test_dropout_schedule_drops_and_records_times():
    cfg = ChannelConfig(fixed_delay=0.1, dropout_schedule={(1, 0): [(10.0, 20.0), (30.0, 31.0)]})
    ch = AcousticChannel(cfg, np.random.default_rng(0))
    times = np.arange(0.0, 40.0, 0.5)
    for t in times:
        ch.send(1, 0, t, PAYLOAD, 32, 150.0)
        ch.send(0, 1, t, PAYLOAD, 32, 150.0)  # other direction unaffected
    dropped = ((times >= 10) & (times < 20)) | ((times >= 30) & (times < 31))
    np.testing.assert_array_equal(ch.dropped_times(1, 0), times[dropped])
    assert len(ch.dropped_times(0, 1)) == 0
    got = ch.receive(0, 100.0)
    np.testing.assert_array_equal([m.send_time for m in got], times[~dropped])


def test_invalid_configs_rejected():
    with pytest.raises(ValueError):
        Bernoulli(1.5)
    with pytest.raises(ValueError):
        ChannelConfig(bit_rate=0.0)
    with pytest.raises(ValueError):
        ChannelConfig(dropout_schedule={(0, 1): [(5.0, 1.0)]})
    ch = AcousticChannel(ChannelConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError):
        ch.send(0, 1, 0.0, PAYLOAD, 0, 10.0)
    with pytest.raises(ValueError):
        ch.send(0, 1, 0.0, PAYLOAD, 32, -1.0)


# ------------------------------------------------------------------------------ reordering


def test_reordering_and_duplicates_when_enabled():
    cfg = ChannelConfig(jitter_std=2.0, duplicate_prob=0.2)
    ch = AcousticChannel(cfg, np.random.default_rng(3))
    for i in range(500):
        ch.send(0, 1, 0.5 * i, PAYLOAD, 32, 150.0)
    got = ch.receive(1, 1e6)
    send_times = [m.send_time for m in got]
    assert send_times != sorted(send_times)  # overtaking happened
    assert sum(m.duplicate for m in got) == ch.stats().total.duplicated > 50
    assert len(got) == 500 + ch.stats().total.duplicated
    assert all(m.arrival_time >= m.send_time + 0.1 for m in got)  # jitter only adds delay


def test_in_order_without_jitter():
    ch = AcousticChannel(ChannelConfig(), np.random.default_rng(0))
    for i in range(100):
        ch.send(0, 1, 0.5 * i, PAYLOAD, 32, 150.0)
    got = ch.receive(1, 1e6)
    assert [m.seq for m in got] == list(range(100)) and not any(m.duplicate for m in got)


def test_seeded_reproducibility():
    cfg = ChannelConfig(jitter_std=0.3, duplicate_prob=0.1, loss=GilbertElliott(0.1, 0.4))

    def run(seed):
        ch = AcousticChannel(cfg, np.random.default_rng(seed))
        for i in range(400):
            ch.send(i % 2, 1 - i % 2, 0.25 * i, PAYLOAD, 32, 300.0)
        got = [m for r in (0, 1) for m in ch.receive(r, 1e6)]
        return [(m.sender, m.send_time, m.arrival_time, m.duplicate) for m in got]

    assert run(7) == run(7)
    assert run(7) != run(8)


# ------------------------------------------------------------------------------ payload


def test_encode_decode_roundtrip_and_sizes():
    x = np.array([12.3456789, -7.1, 0.3, 1.01, -0.02, 0.004])
    payload, size = encode_state(123.456789012345, x)
    assert size == 32 <= EVOLOGICS_IM_MAX_BYTES
    d = decode_state(payload)
    assert d.stamp == 123.457 and d.plan is None and d.plan_dt is None  # stamp in whole ms
    np.testing.assert_allclose(d.state, x, rtol=1e-6)
    plan_in = np.array([[5.0, 0.1]] * 8)
    payload, size = encode_state(1.0, x, plan_in, 0.25)
    assert size == 64 == EVOLOGICS_IM_MAX_BYTES
    d = decode_state(payload)
    np.testing.assert_allclose(d.plan, plan_in, rtol=1e-3)
    assert d.plan_dt == 0.25  # the plan's period travels with it
    with pytest.raises(ValueError, match="plan_dt"):
        encode_state(1.0, x, plan_in)


# ------------------------------------------------------------------------------ neighbour model


def _simulate(x, taus, h, n_per, tail=0.0):
    """The 'true' vehicle: n_per RK4 steps of h per control, then an optional partial step."""
    for tau in taus:
        for _ in range(n_per):
            x = rk4_step(x, tau, h, LAUV)
    if tail > 0:
        x = rk4_step(x, taus[-1], tail, LAUV)
    return x


X_TRUE = np.array([10.0, -5.0, 0.4, 1.0, 0.05, 0.1])


def test_prediction_through_delay_matches_true_vehicle_trim():
    dt = 0.05
    nm = NeighbourModel(LAUV, dt)
    t_s = 7.3
    assert nm.reset(t_s, X_TRUE)
    trim = np.array([LAUV.trim_thrust(X_TRUE[3]), 0.0])
    # seed's delay 0.1 s (150 m), and 2.66 s (32 bytes at 100 bit/s); aligned to the grid
    for n in (2, 53):  # 0.1 s and 2.65 s
        np.testing.assert_array_equal(nm.predict(t_s + n * dt), _simulate(X_TRUE, [trim], dt, n))
    # off-grid query: whole steps plus one partial step
    pred = nm.predict(t_s + 2.66)
    expected = _simulate(X_TRUE, [trim], dt, 53, tail=0.01)
    np.testing.assert_allclose(pred, expected, rtol=1e-12, atol=1e-12)


def test_prediction_with_plan_matches_true_vehicle_exactly():
    T, dt = 0.5, 0.1
    plan = np.array([[6.0, 0.5], [7.0, -0.3], [5.5, 1.0], [6.5, 0.0]])
    nm = NeighbourModel(LAUV, dt)
    nm.reset(3.0, X_TRUE, plan=plan, plan_dt=T)
    np.testing.assert_array_equal(nm.predict(3.0), X_TRUE)
    np.testing.assert_array_equal(nm.predict(3.0 + 1.5), _simulate(X_TRUE, plan[:3], dt, 5))
    # beyond the plan: hold the last entry
    held = np.vstack([plan, plan[-1:], plan[-1:]])
    np.testing.assert_array_equal(nm.predict(3.0 + 3.0), _simulate(X_TRUE, held, dt, 5))
    np.testing.assert_array_equal(nm.control_at(100.0), plan[-1])
    # the cache does not change results: a fresh model, queried once, agrees bit for bit
    fresh = NeighbourModel(LAUV, dt)
    fresh.reset(3.0, X_TRUE, plan=plan, plan_dt=T)
    np.testing.assert_array_equal(fresh.predict(6.0), nm.predict(6.0))
    # going back to an earlier time restarts from the stamp and is still exact
    np.testing.assert_array_equal(nm.predict(4.0), _simulate(X_TRUE, plan[:2], dt, 5))


def test_plan_period_not_a_multiple_of_dt_sim():
    T, dt = 0.5, 0.15  # 4 substeps of 0.125 per period
    plan = np.array([[6.0, 0.5], [7.0, -0.3]])
    nm = NeighbourModel(LAUV, dt)
    nm.reset(0.0, X_TRUE, plan=plan, plan_dt=T)
    np.testing.assert_array_equal(nm.predict(1.0), _simulate(X_TRUE, plan, 0.125, 4))


def test_neighbour_model_through_the_channel():
    """End to end: state sent at t_s over 150 m arrives 0.1 s later; prediction covers the delay."""
    dt = 0.05
    ch = AcousticChannel(ChannelConfig(), np.random.default_rng(0))
    payload, size = encode_state(2.0, X_TRUE)
    ch.send(1, 0, 2.0, payload, size, 150.0)
    assert ch.receive(0, 2.09) == []
    (msg,) = ch.receive(0, 2.1)
    nm = NeighbourModel(LAUV, dt)
    assert nm.reset_from_message(msg)
    assert nm.age(msg.arrival_time) == pytest.approx(0.1)
    x_dec = decode_state(msg.payload).state
    trim = np.array([LAUV.trim_thrust(x_dec[3]), 0.0])
    np.testing.assert_array_equal(nm.predict(msg.arrival_time), _simulate(x_dec, [trim], dt, 2))
    np.testing.assert_allclose(nm.predict(2.1), _simulate(X_TRUE, [trim], dt, 2), atol=1e-5)


def test_stale_messages_ignored_and_duplicates_harmless():
    nm = NeighbourModel(LAUV, 0.1)
    assert nm.reset(5.0, X_TRUE)
    older = X_TRUE + 1.0
    assert not nm.reset(4.0, older)  # overtaken message
    np.testing.assert_array_equal(nm.predict(5.0), X_TRUE)
    assert nm.reset(5.0, X_TRUE)  # duplicate, same content
    assert nm.stamp == 5.0 and nm.n_resets == 2


def test_stale_model_keeps_predicting_without_nan():
    nm = NeighbourModel(LAUV, 0.1)
    assert nm.age(0.0) == math.inf
    with pytest.raises(RuntimeError):
        nm.predict(0.0)
    nm.reset(0.0, X_TRUE, plan=[[8.0, 1.0]], plan_dt=0.5)  # keeps turning after its plan ends
    xs = [nm.predict(t) for t in np.arange(0.0, 200.0, 10.0)]
    assert np.all(np.isfinite(xs))
    assert nm.age(200.0) == 200.0
    nm2 = NeighbourModel(LAUV, 0.1)
    nm2.reset(0.0, X_TRUE)  # trim: settles on a straight line
    x = nm2.predict(300.0)
    # open loop the sway-yaw mode is unstable (Munk moment, reference file): the yaw rate need
    # not settle, but the state stays bounded and finite
    assert np.all(np.isfinite(x)) and 0.5 < x[3] < 1.5 and abs(x[5]) < LAUV.r_max
    with pytest.raises(ValueError):
        nm2.predict(-1.0)


def test_channel_stats_typed_and_json_keys():
    """stats() is a ChannelStats of LinkStats; to_json() keys links as "sender->receiver"."""
    from reachmpc.sim.channel import ChannelStats, LinkStats

    ch = AcousticChannel(ChannelConfig(loss=Bernoulli(0.5)), np.random.default_rng(1))
    for i in range(40):
        ch.send(0, 1, float(i), PAYLOAD, 32, 10.0)
        ch.send(1, 0, float(i), PAYLOAD, 32, 10.0)
        ch.send(2, 0, float(i), PAYLOAD, 32, 10.0)
    ch.receive(0, 20.0)
    st = ch.stats()
    assert isinstance(st, ChannelStats) and isinstance(st.total, LinkStats)
    assert list(st.links) == [(0, 1), (1, 0), (2, 0)]
    ls = st.links[(1, 0)]
    assert (ls.sender, ls.receiver) == (1, 0) and ls.sent == 40
    assert ls.sent - ls.lost + ls.duplicated == ls.delivered + ls.in_flight
    assert st.total.sent == 120 and st.total.lost == sum(v.lost for v in st.links.values())
    js = st.to_json()
    assert set(js) == {"total", "links"}
    assert list(js["links"]) == ["0->1", "1->0", "2->0"]
    keys = ["sent", "lost", "delivered", "duplicated", "in_flight", "queued", "dropped", "waiting", "loss_rate"]
    assert list(js["total"]) == keys and all(list(v) == keys for v in js["links"].values())
    assert js["links"]["1->0"]["loss_rate"] == ls.loss_rate == ls.lost / 40
    import json

    json.dumps(js)  # plain JSON, no tuple keys


# ------------------------------------------------------------------------------ half-duplex modem, TDMA

AIR40 = 40 * 8 / 100.0  # 3.2 s: a 40-byte frame at DUNE's 100 bit/s


def _eight_frames(**kw):
    """Issue 14's case: eight 40-byte frames 0.5 s apart at 100 bit/s, 150 m (0.1 s)."""
    ch = AcousticChannel(ChannelConfig(bit_rate=100.0, **kw), np.random.default_rng(0))
    for k in range(8):
        ch.send(0, 1, 0.5 * k, PAYLOAD, 40, 150.0)
    return ch, ch.receive(1, 1e6)


def test_overlapping_airtime_is_queued_not_delivered_on_time():
    ch, got = _eight_frames()
    # one modem: frame k goes on the air when frame k-1 ends, at 3.2 k s (hand-computed)
    assert [m.seq for m in got] == list(range(8))
    np.testing.assert_allclose([m.arrival_time for m in got], [AIR40 * k + AIR40 + 0.1 for k in range(8)],
                               rtol=0, atol=1e-12)
    on_time = [m for m in got if m.arrival_time <= m.send_time + AIR40 + 0.1 + 1e-9]
    assert len(on_time) == 1  # only the first; the old channel delivered all eight on time
    st = ch.stats().links[(0, 1)]
    assert (st.sent, st.queued, st.dropped, st.delivered, st.waiting) == (8, 7, 0, 8, 0)


@pytest.mark.parametrize("policy,kept,dropped", [("oldest", [0, 5, 6, 7], [1, 2, 3, 4]),
                                                  ("newest", [0, 1, 2, 7], [3, 4, 5, 6])])
def test_bounded_queue_drops_oldest_or_newest(policy, kept, dropped):
    # two frames may wait: at 1.5 s three wait, one is dropped per later hand-over until the
    # modem frees at 3.2 s (hand-computed in docs/design.md section 5)
    ch, got = _eight_frames(queue_limit=2, queue_drop=policy)
    assert [m.seq for m in got] == kept
    np.testing.assert_allclose(ch.queue_dropped_times(0, 1), [0.5 * k for k in dropped])
    st = ch.stats()
    tot = st.total
    assert (tot.dropped, tot.queued, tot.delivered) == (4, 3, 4)
    assert tot.sent - tot.lost - tot.dropped + tot.duplicated == tot.delivered + tot.in_flight + tot.waiting
    np.testing.assert_allclose([m.arrival_time for m in got], [AIR40 * k + AIR40 + 0.1 for k in range(4)],
                               rtol=0, atol=1e-12)


def test_queue_limit_zero_drops_what_cannot_go_at_once():
    for policy in ("oldest", "newest"):
        ch, got = _eight_frames(queue_limit=0, queue_drop=policy)
        # on the air at 0 and at 3.5 (the first hand-over after 3.2 s)
        assert [m.seq for m in got] == [0, 7]
        assert ch.stats().total.dropped == 6


@settings(max_examples=30, deadline=None)
@given(gaps=st.lists(st.floats(0.0, 5.0), min_size=1, max_size=30),
       sizes=st.lists(st.integers(1, 64), min_size=30, max_size=30),
       rate=st.sampled_from([80.0, 100.0, 5300.0]))
def test_modem_is_a_fifo_single_server(gaps, sizes, rate):
    """Unbounded queue: start_k = max(handover_k, start_{k-1} + airtime_{k-1}) (Lindley's
    recursion), so no two frames of one sender overlap on the air and none is lost."""
    ch = AcousticChannel(ChannelConfig(bit_rate=rate), np.random.default_rng(0))
    times = np.cumsum(gaps)
    for t, s in zip(times, sizes):
        ch.send(0, 1, float(t), PAYLOAD, s, 0.0)
        ch.send(2, 1, float(t), PAYLOAD, 8, 0.0)  # another modem, independent
    got = [m for m in ch.receive(1, 1e9) if m.sender == 0]
    start, prev_end = [], -math.inf
    for t, s in zip(times, sizes):
        start.append(max(t, prev_end))
        prev_end = start[-1] + 8 * s / rate
    air = 8 * np.array(sizes[:len(times)]) / rate
    np.testing.assert_allclose([m.arrival_time for m in got], np.array(start) + air, rtol=1e-12, atol=1e-9)
    assert [m.seq for m in got] == list(range(len(times)))


def test_tdma_frames_leave_only_in_their_slot():
    # 3 slots of 1 s: node i owns [3k + i, 3k + i + 1); 8-byte frames take 0.64 s at 100 bit/s
    cfg = ChannelConfig(bit_rate=100.0, tdma_slot=1.0, tdma_slots=3)
    ch = AcousticChannel(cfg, np.random.default_rng(0))
    assert ch.send(0, 1, 0.2, PAYLOAD, 8, 0.0).arrival_time == pytest.approx(0.84)  # in its slot: at once
    assert ch.send(1, 0, 0.2, PAYLOAD, 8, 0.0) is None  # waits for 1.0
    ch.send(2, 0, 2.5, PAYLOAD, 8, 0.0)  # 2.5 + 0.64 > 3: does not fit, waits for 5.0
    ch.send(0, 2, 0.5, PAYLOAD, 8, 0.0)  # modem busy until 0.84, then 0.84 + 0.64 > 1: at 3.0
    arr = {(m.sender, m.receiver): m.arrival_time for r in range(3) for m in ch.receive(r, 100.0)}
    assert arr == pytest.approx({(0, 1): 0.84, (1, 0): 1.64, (2, 0): 5.64, (0, 2): 3.64})
    assert ch.stats().total.queued == 3
    rng = np.random.default_rng(5)
    ch = AcousticChannel(cfg, np.random.default_rng(0))
    for t in np.sort(rng.uniform(0, 200, 300)):
        s = int(rng.integers(3))
        ch.send(s, (s + 1) % 3, float(t), PAYLOAD, int(rng.integers(1, 13)), 0.0)
    got = [m for r in range(3) for m in ch.receive(r, 1e6)]
    assert len(got) == 300
    for m in got:
        air = 8 * m.size_bytes / 100.0
        t_tx = m.arrival_time - air
        slot_start = 3.0 * math.floor((t_tx - m.sender) / 3.0 + 1e-9) + m.sender
        assert t_tx >= m.send_time - 1e-9 and t_tx + air <= slot_start + 1.0 + 1e-9, (m, slot_start)


def test_tdma_slot_shorter_than_airtime_is_a_config_error():
    from reachmpc.mission.config import ConfigError

    ch = AcousticChannel(ChannelConfig(bit_rate=100.0, tdma_slot=1.0, tdma_slots=2), np.random.default_rng(0))
    with pytest.raises(ConfigError, match="tdma_slot"):
        ch.send(0, 1, 0.0, PAYLOAD, 40, 10.0)
    for bad in ({"queue_limit": -1}, {"queue_drop": "random"}, {"tdma_slot": 0.0}, {"tdma_slots": 0}):
        with pytest.raises(ValueError):
            ChannelConfig(**bad)


def test_scenario_channel_section_parses_modem_and_tdma():
    from reachmpc.mission.config import ConfigError
    from reachmpc.mission.scenario import default_scenario_dict, load_scenario
    from reachmpc.sim.simulate import channel_config

    base = default_scenario_dict()

    def with_channel(**kw):
        d = {**base, "channel": {**base.get("channel", {}), "mode": "acoustic", "bit_rate": 100.0, **kw}}
        return load_scenario(d)

    cfg = channel_config(with_channel(queue_limit=3, queue_drop="newest", tdma_slot=4.0))
    assert (cfg.queue_limit, cfg.queue_drop, cfg.tdma_slot, cfg.tdma_slots) == (3, "newest", 4.0, 2)
    cfg = channel_config(with_channel())
    assert (cfg.queue_limit, cfg.tdma_slot) == (None, None)
    for kw, field_name in (({"queue_drop": "x"}, "channel.queue_drop"), ({"tdma_slots": 2}, "channel.tdma_slots"),
                           ({"queue_limit": -2}, "channel.queue_limit"),
                           ({"tdma_slot": 1.0, "tdma_slots": 1}, "channel.tdma_slots")):
        with pytest.raises(ConfigError, match=field_name) as exc:
            with_channel(**kw)
        assert "\n" not in str(exc.value)


def test_simulated_tdma_pair_waits_for_its_slot_and_low_rate_queue_drops():
    """Closed loop, acoustic channel at 5300 bit/s (WHOI PSK, reference file): the pair decides at
    every kT = 0.5 s; with TDMA slots of 0.25 s vehicle 0 sends at once and vehicle 1 waits a
    quarter period, so exactly its frames are queued (none dropped). At DUNE's
    100 bit/s (a 64-byte frame is 5.12 s) a one-frame queue must drop most frames."""
    from reachmpc.control.registry import make_controllers
    from reachmpc.mission.scenario import load_scenario
    from reachmpc.sim import plotting
    from reachmpc.sim.simulate import simulate

    ch = {"mode": "acoustic", "bit_rate": 5300.0, "tdma_slot": 0.25}
    sc = load_scenario({"duration": 5.0, "channel": ch})
    res = simulate(sc, make_controllers("lqmpc", sc), seed=0)
    st = res.channel_stats.links
    sent = {i: sum(1 for _, s in res.message_times if s == i) for i in (0, 1)}
    assert st[(0, 1)].sent == sent[0] > 0 and st[(1, 0)].sent == sent[1] > 0
    assert st[(0, 1)].queued == 0 and st[(1, 0)].queued == st[(1, 0)].sent - st[(1, 0)].waiting
    assert res.channel_stats.total.dropped == 0
    sc = load_scenario({"duration": 20.0, "channel": {"mode": "acoustic", "bit_rate": 100.0, "queue_limit": 1}})
    res = simulate(sc, make_controllers("lqmpc", sc), seed=0)
    tot = res.channel_stats.total
    assert tot.sent == len(res.message_bytes) == 80 and tot.dropped > 0.8 * tot.sent
    assert tot.sent - tot.lost - tot.dropped + tot.duplicated == tot.delivered + tot.in_flight + tot.waiting
    assert sum(len(v) for v in res.queue_dropped_times.values()) == tot.dropped
    fig = plotting.plot_time_series(res)
    assert f"dropped by a full modem queue ({tot.dropped}; row: sender)" in plotting.legend_labels(fig.axes[4])


def test_quiet_until_bounds_every_receive():
    """Before ``quiet_until()`` no receive, for any receiver, returns a message (the simulator's
    fix channel skips its per-step polls on it); a frame waiting for a busy modem makes it -inf;
    at the bound itself the earliest message arrives."""
    rng = np.random.default_rng(5)
    ch = AcousticChannel(ChannelConfig(bit_rate=400.0, jitter_std=0.05, loss=Bernoulli(0.2)), rng)
    assert ch.quiet_until() == np.inf
    t = 0.0
    for _ in range(300):
        t += float(rng.uniform(0.0, 0.3))
        for _ in range(int(rng.integers(0, 3))):
            ch.send(int(rng.integers(0, 3)), int(rng.integers(0, 3)), t, [1.0], int(rng.integers(8, 60)),
                    float(rng.uniform(0.0, 900.0)))
        q = ch.quiet_until()
        if ch.waiting():
            assert q == -np.inf
            continue
        assert q == min((ch.next_arrival(r) for r in range(3)), default=np.inf)
        if q > t:  # strictly before the bound: nothing for anyone
            before = t + 0.5 * (min(q, t + 1.0) - t)
            assert all(ch.receive(r, before) == [] for r in range(3))
            assert ch.quiet_until() == q  # and nothing changed
        if np.isfinite(q) and rng.random() < 0.3:  # at the bound the earliest message arrives
            got = [m for r in range(3) for m in ch.receive(r, q)]
            assert got and min(m.arrival_time for m in got) == q


def test_first_prediction_after_a_reset_compiled_equals_the_segment_path():
    """NeighbourModel.predict's first query after a reset (one compiled call) returns the bits of
    the general path (segment list, node cache, partial step), with and without a plan, plan
    periods that are and are not multiples of dt_sim, queries on a node, between nodes, within
    the tolerance of a node, at the stamp and past the plan's end; later queries from its node
    cache agree too."""
    rng = np.random.default_rng(12)
    for trial in range(60):
        state = rng.normal(size=6) * [20, 20, 2, 0.3, 0.2, 0.2] + [0, 0, 0, 1.0, 0, 0]
        stamp = round(float(rng.uniform(0, 50)), 2)
        P = int(rng.integers(0, 5))
        plan = rng.uniform([-1.0, -5.0], [14.0, 5.0], size=(P, 2)) if P else None  # some outside the box
        plan_dt = float(rng.choice([0.5, 0.37])) if P else None
        dt_sim = float(rng.choice([0.05, 0.1]))
        cur = tuple(rng.normal(size=2) * 0.1)
        for dt_q in (0.0, 0.5, 0.5 + 3e-10, 0.73, 2.2, 4.05):
            t = stamp + dt_q
            a, b = NeighbourModel(LAUV, dt_sim, cur), NeighbourModel(LAUV, dt_sim, cur)
            a.reset(stamp, state, plan, plan_dt)
            b.reset(stamp, state, plan, plan_dt)
            b._segs()  # built: b takes the segment path
            np.testing.assert_array_equal(a.predict(t), b.predict(t))
            assert a._cache[:2] == b._cache[:2]
            np.testing.assert_array_equal(a._cache[2], b._cache[2])
            np.testing.assert_array_equal(a.predict(t + 0.61), b.predict(t + 0.61))
