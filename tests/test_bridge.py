"""IMC bridge (issue 14 item 1): wire format, clock policy, WGS-84 conversion, and the closed loop on
loopback UDP against a fake vehicle that integrates (2.1) and speaks IMC (imcpy serialize /
deserialize on plain sockets, 127.0.0.1 only)."""

import socket
import threading
import time

import numpy as np
import pytest

from reachmpc.bridge import wire
from reachmpc.bridge.clock import MissionClock
from reachmpc.control.interface import Setup
from reachmpc.control.messages import EVOLOGICS_IM_MAX_BYTES, encode_state
from reachmpc.lqmpc.controller import LQMPC
from reachmpc.mission.scenario import ChannelSection, load_scenario
from reachmpc.vehicle.frames import to_slot

try:
    import imcpy
except ImportError:
    imcpy = None
needs_imcpy = pytest.mark.skipif(imcpy is None, reason="imcpy is not installed: pip install 'reachmpc[imc]'")

ORIGIN = (0.7180, -0.1530)  # rad, about 41.1 N 8.77 W
RATE = 5.0  # mission seconds per wall second


def test_wire_round_trip_is_exact_and_fits_an_instant_message():
    x = np.array([12.3, -4.5, 0.7, 1.05, -0.02, 0.013])
    plan = np.array([[8.0, -1.2]] * 8)
    for args in ((3.25, x), (1234.5, x, plan, 0.5)):
        payload, size = encode_state(*args)
        data = wire.to_bytes(payload)
        assert len(data) == size <= EVOLOGICS_IM_MAX_BYTES
        np.testing.assert_array_equal(wire.from_bytes(data), payload)
    with pytest.raises(ValueError, match="not a reachmpc state message"):
        wire.from_bytes(b"\x00" * 33)


def test_clock_skips_late_ticks_and_never_bursts():
    now = [100.0]
    clk = MissionClock(0.5, epoch=100.0, rate=1.0, max_late=0.2, now=lambda: now[0], sleep=None)
    assert clk.next_tick().k == 0
    now[0] = 100.51  # 0.01 s late: still startable
    tk = clk.next_tick()
    assert (tk.k, tk.skipped) == (1, 0) and tk.late == pytest.approx(0.01)
    now[0] = 102.05  # the step overran: ticks 2, 3 are skipped, t = 2.0 (0.05 s ago) still runs
    tk = clk.next_tick()
    assert (tk.k, tk.t, tk.skipped) == (4, 2.0, 2)
    now[0] = 103.7  # 0.2 s past t = 3.5 exceeds max_late T = 0.1 s: skip 5, 6, 7, wait for t = 4.0
    tk = clk.next_tick()
    assert (tk.k, tk.skipped) == (8, 3) and clk.skipped == 5


@needs_imcpy
def test_estimated_state_to_formation_ned():
    from reachmpc.bridge.fake_vehicle import displaced_reference
    from reachmpc.bridge.imc import state_from_estimate

    es = imcpy.EstimatedState()
    es.lat, es.lon = displaced_reference(ORIGIN, 850.0, -420.0)  # the vehicle's own reference
    es.height, es.x, es.y, es.z = 0.0, 30.0, 12.0, 0.0
    es.psi, es.u, es.v, es.r = 3.5, 1.1, -0.05, 0.01
    x = state_from_estimate(es, ORIGIN)
    np.testing.assert_allclose(x[:2], [880.0, -408.0], atol=0.05)  # WGS-84 curvature over 1 km: mm
    np.testing.assert_allclose(x[2:], [3.5 - 2 * np.pi, 1.1, -0.05, 0.01], atol=1e-12)


def _mission(duration, **changes):
    return load_scenario(None).with_(duration=duration, **changes)


def _rig(sc, tmp_path, names=None, epoch_delay=0.3, stale_after=1.0):
    from reachmpc.bridge.fake_vehicle import FakeVehicle, Water, displaced_reference
    from reachmpc.bridge.imc import BridgeConfig, ImcBridge, warm_up

    ctrls = []
    for i in range(sc.n):
        c = LQMPC()
        warm_up(c, Setup.for_vehicle(sc, i))
        ctrls.append(c)
    epoch = time.time() + epoch_delay
    water = Water(delay=0.5)
    x0 = sc.initial_states()
    bridges, vehicles = [], []
    for i in range(sc.n):
        setup = Setup.for_vehicle(sc, i)
        c = ctrls[i]
        cfg = BridgeConfig(vehicle=("127.0.0.1", 9), origin=ORIGIN, imc_id=0x4100 + i, vehicle_id=0x2000 + i,
                           names=names or {}, log=str(tmp_path / f"bridge{i}.lsf"), stale_after=stale_after)
        b = ImcBridge(c, setup, cfg, MissionClock(sc.mpc.T, epoch=epoch, rate=RATE))
        north, east = 100.0 * (i + 1), -50.0  # each vehicle navigates from its own reference
        xl = x0[i].copy()
        xl[:2] -= (north, east)
        v = FakeVehicle(f"auv{i}", 0x2000 + i, sc.params, xl, MissionClock(sc.mpc.T, epoch=epoch, rate=RATE),
                        b.address, ref=displaced_reference(ORIGIN, north, east), water=water)
        cfg.vehicle = v.address
        bridges.append(b)
        vehicles.append(v)
    return bridges, vehicles


def _run(bridges, vehicles, until):
    reps = [None] * len(bridges)
    threads = [threading.Thread(target=lambda i=i: reps.__setitem__(i, bridges[i].run(until=until)))
               for i in range(len(bridges))]
    for v in vehicles:
        v.start()
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=until / RATE + 30)
    for v in vehicles:
        v.stop()
    assert all(r is not None for r in reps), "a bridge did not finish in time"
    return reps


@needs_imcpy
def test_closed_loop_on_loopback_udp_reaches_the_slots(tmp_path):
    """Two LQ MPC bridges, two fake LAUVs: vehicle 0 starts 4 m off its slot; from 20 s of mission
    on both stay within 1.5 m of their slots (measured: 0.7 m; the simulator's own closed loop, with
    the model-based lower layer instead of an autopilot, stays within 0.015 m). 30 s of mission at 5x: about 6 s wall."""
    from imcpy.lsf import LSFReader

    duration = 30.0
    sc = _mission(duration, initial_error=(0.0, 4.0, 0.0))
    bridges, vehicles = _rig(sc, tmp_path, names={0: "auv0", 1: "auv1"})
    t0 = time.time()
    reps = _run(bridges, vehicles, duration)
    assert time.time() - t0 < duration / RATE + 20
    M = int(duration / sc.mpc.T) + 1
    for i, (rep, veh) in enumerate(zip(reps, vehicles)):
        assert rep.stop_reason == "end of mission" and not rep.aborted
        assert rep.ticks + rep.skipped == M and len(rep.t) >= M - 8  # a loaded box may skip ticks (policy: test above)
        assert rep.stale == 0 and rep.frames_rejected == 0
        assert rep.frames_received >= len(rep.t) - 4  # the neighbour's frames, 0.5 s acoustic delay
        # the true trajectory of the fake vehicle, in the formation frame, against the slot
        tv = np.array([t for t, _ in veh.log])
        xv = np.array([x for _, x in veh.log])
        xv[:, :2] += (100.0 * (i + 1), -50.0)
        xr, _ = sc.reference_states(tv)
        e = to_slot(xv, xr[:, i])
        err = np.hypot(e[:, 0], e[:, 1])
        assert err[tv >= 20.0].max() < 1.5, f"vehicle {i}: {err[tv >= 20.0].max():.2f} m off its slot"
        if i == 0:
            assert err[0] > 3.9
        # the state the bridge used is one the vehicle published (through IMC and WGS-84), to 1 cm,
        # no older than the watchdog lets it be (on a loaded box the fake vehicle's thread catches up
        # in bursts: its newest state may be more than a period old at the bridge's tick); and the
        # tick runs when the bridge's thread gets the CPU, so that newest state may also be one the
        # vehicle published just after the tick's nominal time (seen once in CI: 0.06 m ahead of
        # every state logged up to it): up to two of the vehicle's state periods later
        age = bridges[i].cfg.stale_after * RATE  # mission seconds
        late = 2.0 * veh.state_period
        for t, xb in zip(rep.t[1:], rep.state[1:]):
            win = (tv > t - age) & (tv <= t + late + 1e-9)
            assert np.min(np.linalg.norm(xv[win, :2] - xb[:2], axis=1)) < 0.01
        # the LSF log read back: every state received, every setpoint sent, the same values
        path = str(tmp_path / f"bridge{i}.lsf")
        names = [m.msg_name for m in LSFReader.read(path, save_index=False)]
        assert names.count("EstimatedState") == rep.states_received
        assert names.count("UamRxFrame") == rep.frames_received
        assert names.count("UamTxFrame") == rep.frames_sent == veh.received["UamTxFrame"]
        heads = [m.value for m in LSFReader.read(path, types=[imcpy.DesiredHeading], save_index=False)]
        np.testing.assert_allclose(heads, [p[2] for p in rep.planned], atol=1e-6)
        assert names[names.index("DesiredSpeed") - 1] == "ControlLoops"  # loops enabled first
        assert veh.loops_events[0][1] and not veh.loops_events[-1][1]  # enabled, released at the end


@needs_imcpy
def test_watchdog_releases_on_stale_state_and_abort_stops(tmp_path):
    sc = _mission(60.0).with_(channel=ChannelSection(mode="none"))
    bridges, vehicles = _rig(sc, tmp_path, stale_after=0.3)  # 0.3 wall s = 1.5 mission s
    bridges[0].close()
    b, v = bridges[1], vehicles[1]
    rep = [None]
    th = threading.Thread(target=lambda: rep.__setitem__(0, b.run(until=60.0)))
    v.start()
    th.start()
    clk = v.clock
    clk.sleep_until(4.0)
    v.muted = True  # state stops: the bridge must release the vehicle
    clk.sleep_until(8.0)
    v.muted = False
    clk.sleep_until(12.0)
    ab = imcpy.Abort()
    ab.src, ab.dst = 0x0001, 0xFFFF
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(imcpy.Packet.serialize(ab), b.address)
    th.join(timeout=10)
    v.stop()
    r = rep[0]
    assert r is not None and r.aborted and r.stop_reason == "Abort received"
    assert r.t[-1] < 13.0 and 3 <= r.stale <= 10  # about 4 - 1.5 = 2.5 s of stale ticks at T = 0.5 s
    ev = [(round(t, 1), on) for t, on in v.loops_events]
    assert [on for _, on in ev] == [True, False, True, False], ev
    # released 1.5 s (the watchdog) after the state stopped at 4 s, engaged again at a tick after it
    # returned at 8 s (a loaded box may skip a tick or two: the clock's policy), aborted at 12 s
    assert 5.0 <= ev[1][0] <= 7.0 and 8.0 <= ev[2][0] <= 10.0 and 12.0 <= ev[3][0] <= 13.0


def test_cli_bridge_errors_are_one_line(capsys):
    from reachmpc import cli

    assert cli.main(["bridge", "imc", "side_by_side", "--index", "5", "--vehicle", "127.0.0.1:6002",
                     "--origin", "41.1,-8.7"]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    assert cli.main(["bridge", "imc", "side_by_side", "--index", "0", "--vehicle", "nowhere",
                     "--origin", "41.1,-8.7"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
