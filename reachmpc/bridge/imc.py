"""IMC bridge: one vehicle's :class:`~reachmpc.control.interface.Controller` on a DUNE vehicle.

Per tick of :class:`reachmpc.bridge.clock.MissionClock` (``t = k T``), the bridge

1. has read every datagram that arrived (UDP, ``imcpy.Packet.deserialize``): the vehicle's
   ``EstimatedState`` (converted to the formation's NED origin, :func:`state_from_estimate`),
   neighbour messages in ``UamRxFrame.data`` (:mod:`reachmpc.bridge.wire`), ``Abort``;
2. watchdog: if the newest state is older than ``stale_after`` wall seconds, it releases the
   vehicle (``ControlLoops`` DISABLE) and skips the step, re-engaging when fresh state returns;
3. calls ``controller.step(t, state, inbox)`` and sends the outer-loop setpoints of the plan's
   state at ``t + T`` (:attr:`Decision.planned_state`): ``DesiredSpeed`` (its surge speed, m/s)
   and ``DesiredHeading`` (its heading, rad), after a ``ControlLoops`` ENABLE of
   ``CL_SPEED | CL_YAW`` when engaging (the sequence of DUNE's ``programs/scripts/heading.sh``;
   reasons in ``docs/bridge.md``), plus ``DesiredZ`` when a depth is configured;
4. sends the controller's message to each formation neighbour as a ``UamTxFrame``.

``Abort`` (addressed to the vehicle, the bridge or broadcast) stops the bridge for good after a
``ControlLoops`` DISABLE. Every IMC message sent or received is appended to an LSF log (a sequence
of serialized messages, shared/reference/imc_bridge.md), readable by ``imcpy.lsf.LSFReader``.
"""

from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass, field

import numpy as np

from reachmpc.bridge import wire
from reachmpc.bridge.clock import MissionClock
from reachmpc.control.messages import Message
from reachmpc.vehicle.frames import wrap_angle

try:
    import imcpy
    from imcpy.coordinates import WGS84, toWGS84
except ImportError:  # the optional extra: reachmpc[imc]
    imcpy = None

BROADCAST = 0xFFFF


def require_imcpy():
    """``imcpy`` or a one-line error saying how to get it."""
    if imcpy is None:
        raise ImportError("the IMC bridge needs imcpy: pip install 'reachmpc[imc]' (or pip install imcpy)")
    return imcpy


def state_from_estimate(es, origin) -> np.ndarray:
    """``[x, y, psi, u, v, r]`` of (2.1) in the formation's NED frame from an ``EstimatedState``.

    The vehicle's position is its WGS-84 reference ``(lat, lon, height)`` displaced by its NED
    offsets ``(x, y, z)`` (``imcpy.coordinates.toWGS84``); ``x, y`` here are that point's north and
    east displacement from ``origin = (lat0, lon0)`` (rad; ``WGS84.displacement``). Heading ``psi``
    and the body velocities ``u, v`` (m/s) and yaw rate ``r`` (rad/s) are taken as they are.
    """
    lat, lon, hae = toWGS84(es)
    n, e, _ = WGS84.displacement(float(origin[0]), float(origin[1]), hae, lat, lon, hae)
    return np.array([n, e, wrap_angle(es.psi), es.u, es.v, es.r], dtype=float)


@dataclass
class BridgeConfig:
    """Where the vehicle is and who the neighbours are.

    ``vehicle``: (host, port) the vehicle's IMC UDP endpoint; ``listen``: (host, port) the bridge
    binds (port 0: any free one); ``origin``: (lat, lon) rad of the formation's NED origin;
    ``imc_id`` / ``vehicle_id``: IMC addresses of the bridge and the vehicle (``vehicle_id``
    None: accept state from any source); ``names``: formation index -> IMC system name, for the
    neighbours' ``UamTxFrame.sys_dst`` and ``UamRxFrame.sys_src``; ``stale_after``: watchdog, wall
    s; ``depth``: ``DesiredZ`` depth in m (None: leave depth to the vehicle); ``log``: LSF path.
    """

    vehicle: tuple
    origin: tuple
    listen: tuple = ("127.0.0.1", 0)
    imc_id: int = 0x4100
    vehicle_id: int | None = None
    names: dict = field(default_factory=dict)
    stale_after: float = 2.0
    depth: float | None = None
    log: str | None = None


@dataclass
class BridgeReport:
    """What a run did: ticks run and skipped (deadline policy), steps the watchdog blocked,
    messages, why it stopped, and per step ``t``, the state used, the planned state and setpoints."""

    ticks: int = 0
    skipped: int = 0
    stale: int = 0
    states_received: int = 0
    frames_sent: int = 0
    frames_received: int = 0
    frames_rejected: int = 0
    aborted: bool = False
    stop_reason: str = ""
    t: list = field(default_factory=list)
    state: list = field(default_factory=list)
    planned: list = field(default_factory=list)
    late: list = field(default_factory=list)


def warm_up(controller, setup) -> float:
    """Compile and set up ``controller`` before the mission clock starts, then ``reset`` it.

    The first steps of a controller compile its numba kernels and build its QP (seconds on a cold
    cache); on wall time that would miss the first deadlines. Two steps are run on the reference:
    at ``t = 0`` and at ``t = T`` with a message from every neighbour stamped 0, so the neighbour
    prediction through the delay is compiled too. Returns the wall time it took, s."""
    from reachmpc.control.messages import encode_state

    t0 = time.perf_counter()
    T = setup.scenario.mpc.T
    controller.reset(setup)
    x_ref, _ = setup.scenario.reference_states(np.array([0.0, T]))
    i = setup.index
    controller.decide(0.0, x_ref[0, i].copy(), [], ())
    inbox = []
    if setup.communicate:
        for j in setup.neighbours:
            trim = [[setup.params.trim_thrust(float(x_ref[0, j, 3])), 0.0]]  # straight cruise
            payload, size = encode_state(0.0, x_ref[0, j], trim, T)
            inbox.append(Message(j, i, 0.0, payload, size, 0.0))
    controller.decide(T, x_ref[1, i].copy(), inbox, ())
    controller.reset(setup)
    return time.perf_counter() - t0


class ImcBridge:
    """Runs ``controller`` (already ``reset`` with ``setup``, best after :func:`warm_up`) on the
    vehicle of ``config``."""

    def __init__(self, controller, setup, config: BridgeConfig, clock: MissionClock):
        require_imcpy()
        self.ctrl, self.setup, self.cfg, self.clock = controller, setup, config, clock
        self.index = setup.index
        self.neighbours = list(setup.neighbours)
        missing = [j for j in self.neighbours if j not in config.names] if setup.communicate else []
        if missing:
            raise ValueError(f"no IMC system name for neighbour(s) {missing}: give names={{index: 'name'}}")
        self.by_name = {name: j for j, name in config.names.items()}
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(tuple(config.listen))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self._log = open(config.log, "wb") if config.log else None
        self.state, self.state_wall = None, None
        self.inbox: list = []
        self.engaged, self.aborted = False, False
        self.seq = 0
        self.report = BridgeReport()

    # -------------------------------------------------------------------- IMC in and out
    def send(self, msg) -> None:
        msg.src, msg.dst = self.cfg.imc_id, self.cfg.vehicle_id if self.cfg.vehicle_id is not None else BROADCAST
        msg.set_timestamp_now()
        data = imcpy.Packet.serialize(msg)
        self.sock.sendto(data, tuple(self.cfg.vehicle))
        if self._log:
            self._log.write(data)

    def _loops(self, enable: bool) -> None:
        cl = imcpy.ControlLoops()
        cl.enable = imcpy.ControlLoops.EnableEnum.ENABLE if enable else imcpy.ControlLoops.EnableEnum.DISABLE
        cl.mask = int(imcpy.CLoopsMask.SPEED) | int(imcpy.CLoopsMask.YAW)
        cl.scope_ref = self.cfg.imc_id
        self.send(cl)
        self.engaged = enable

    def _receive(self, timeout: float) -> None:
        """Handle every datagram arriving within ``timeout`` wall seconds (at least one poll)."""
        end = time.monotonic() + max(0.0, timeout)
        while True:
            wait = max(0.0, end - time.monotonic())
            ready, _, _ = select.select([self.sock], [], [], wait)
            if not ready:
                return
            while True:
                try:
                    data, _ = self.sock.recvfrom(65535)
                except BlockingIOError:
                    break
                self._handle(data)
            if self.aborted or time.monotonic() >= end:
                return

    def _handle(self, data: bytes) -> None:
        try:
            msg = imcpy.Packet.deserialize(data)
        except Exception:  # not IMC (or corrupted): ignore, count
            self.report.frames_rejected += 1
            return
        if msg is None:
            self.report.frames_rejected += 1
            return
        if self._log:
            self._log.write(data)
        name = msg.msg_name
        if name == "EstimatedState" and (self.cfg.vehicle_id is None or msg.src == self.cfg.vehicle_id):
            self.state = state_from_estimate(msg, self.cfg.origin)
            self.state_wall = time.time()
            self.report.states_received += 1
        elif name == "UamRxFrame":
            self._frame(msg)
        elif name == "Abort" and msg.dst in (BROADCAST, self.cfg.imc_id, self.cfg.vehicle_id):
            self.aborted = True

    def _frame(self, msg) -> None:
        sender = self.by_name.get(msg.sys_src)
        if sender is None or sender not in self.neighbours:
            self.report.frames_rejected += 1
            return
        try:
            payload = wire.from_bytes(msg.data)
        except ValueError:
            self.report.frames_rejected += 1
            return
        self.report.frames_received += 1
        self.inbox.append(Message(sender, self.index, float(payload[0]), payload, len(msg.data),
                                  max(float(payload[0]), self.clock.time())))

    # -------------------------------------------------------------------- the loop
    def run(self, until: float | None = None, max_ticks: int | None = None) -> BridgeReport:
        """Tick until mission time ``until``, ``max_ticks`` ticks, or an ``Abort``."""
        rep = self.report
        try:
            while not self.aborted:
                tick = self.clock.next_tick()
                if until is not None and tick.t > until + 1e-9:
                    rep.stop_reason = "end of mission"
                    break
                if max_ticks is not None and rep.ticks >= max_ticks:
                    rep.stop_reason = "tick limit"
                    break
                rep.skipped += tick.skipped
                self._receive(self.clock.wall_of(tick.t) - time.time())
                if self.aborted:
                    break
                self._tick(tick)
            if self.aborted:
                rep.aborted, rep.stop_reason = True, "Abort received"
        finally:
            if self.engaged:
                self._loops(False)
            self.close()
        return rep

    def _tick(self, tick) -> None:
        rep = self.report
        rep.ticks += 1
        if self.state is None or time.time() - self.state_wall > self.cfg.stale_after:
            rep.stale += 1
            if self.engaged:
                self._loops(False)  # watchdog: hand the vehicle back
            return
        inbox, self.inbox = self.inbox, []
        d = self.ctrl.step(tick.t, self.state.copy(), inbox, ())
        if d.planned_state is None:
            raise ValueError(f"controller '{self.ctrl.name}' gives no Decision.planned_state; "
                             "the IMC bridge needs a planning controller (lqmpc or reachset)")
        if not self.engaged:
            self._loops(True)
        sp = imcpy.DesiredSpeed()
        sp.value, sp.speed_units = float(d.planned_state[3]), imcpy.SpeedUnits.METERS_PS
        hd = imcpy.DesiredHeading()
        hd.value = float(wrap_angle(d.planned_state[2]))
        self.send(sp)
        self.send(hd)
        if self.cfg.depth is not None:
            z = imcpy.DesiredZ()
            z.value, z.z_units = float(self.cfg.depth), imcpy.ZUnits.DEPTH
            self.send(z)
        if d.message is not None and self.setup.communicate:
            data = wire.to_bytes(d.message)
            for j in self.neighbours:
                fr = imcpy.UamTxFrame()
                fr.seq, fr.sys_dst, fr.flags, fr.data = self.seq % 65536, self.cfg.names[j], 0, data
                self.seq += 1
                self.send(fr)
                rep.frames_sent += 1
        rep.t.append(tick.t)
        rep.late.append(tick.late)
        rep.state.append(self.state.copy())
        rep.planned.append(np.asarray(d.planned_state, float).copy())

    def close(self) -> None:
        if self._log:
            self._log.close()
            self._log = None
        self.sock.close()
