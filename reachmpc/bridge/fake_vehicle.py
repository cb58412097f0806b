"""A simulated DUNE vehicle that speaks IMC over UDP, for testing the bridge without a vehicle.

It integrates the NAUV model (2.1) (:func:`reachmpc.vehicle.model.rk4_step`, the one definition of
the dynamics) on the shared :class:`~reachmpc.bridge.clock.MissionClock`, publishes
``EstimatedState`` (its position as NED offsets ``x, y`` from its own WGS-84 reference ``ref``, as
DUNE's navigation does), and runs an outer-loop autopilot on the setpoints it is sent while an
external ``ControlLoops`` ENABLE holds:

* speed: ``tau_u = trim(u_d) + m11 k_u (u_d - u)`` (``trim`` the cruise thrust of (2.1));
* heading: ``r_d = clip(k_psi wrap(psi_d - psi), +-r_max)``, ``tau_r = -N_r r_d - N_rr |r_d| r_d
  + m33 k_r (r_d - r)``; both clipped to the actuator box.

Released (no external control, or after DISABLE) it holds its last speed setpoint and heading.
``UamTxFrame`` are handed to an :class:`Water` object that delivers them as ``UamRxFrame`` from the
addressed vehicle to its bridge after ``delay`` mission seconds. This is test equipment in the
package so that ``reachmpc bridge`` users can try the loop without a vehicle.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections import deque

import numpy as np

from reachmpc.bridge.imc import BROADCAST, require_imcpy
from reachmpc.vehicle.frames import wrap_angle
from reachmpc.vehicle.model import rk4_step


class Water:
    """The acoustic medium between fake vehicles: a fixed delay, optionally every ``drop_every``-th
    frame lost."""

    def __init__(self, delay: float = 0.5, drop_every: int = 0):
        self.delay, self.drop_every = float(delay), int(drop_every)
        self.vehicles: dict = {}
        self.count = 0
        self.lock = threading.Lock()

    def transmit(self, src: str, dst: str, data: bytes, t: float) -> None:
        with self.lock:
            self.count += 1
            if self.drop_every and self.count % self.drop_every == 0:
                return
            target = self.vehicles.get(dst)
        if target is not None:
            target.rx.append((t + self.delay, src, bytes(data)))


class FakeVehicle(threading.Thread):
    """One vehicle (see the module docstring). ``bridge``: (host, port) its bridge listens on."""

    def __init__(self, name: str, imc_id: int, params, x0, clock, bridge, ref=(0.0, 0.0),
                 dt: float = 0.05, state_period: float = 0.1, water: Water | None = None,
                 gains=(1.0, 1.0, 3.0), current=(0.0, 0.0)):
        super().__init__(daemon=True, name=f"fake-vehicle-{name}")
        self.imc = require_imcpy()
        self.name_, self.imc_id, self.p = name, imc_id, params
        self.x = np.asarray(x0, float).copy()
        self.clock, self.bridge, self.ref = clock, tuple(bridge), ref
        self.dt, self.state_period, self.water = dt, state_period, water
        self.k_u, self.k_psi, self.k_r = gains
        self.current = current
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.rx: deque = deque()
        self.external = False
        self.u_d, self.psi_d = float(self.x[3]), float(self.x[2])
        self.muted = False  # stop publishing state (to trip the bridge's watchdog)
        self.stop_flag = threading.Event()
        self.t = 0.0
        self.log: list = []  # (t, x) after each step
        self.received: dict = {}  # message name -> count
        self.loops_events: list = []  # (t, enabled)
        if water is not None:
            water.vehicles[name] = self

    # ---------------------------------------------------------------- physics and autopilot
    def command(self) -> np.ndarray:
        p, x = self.p, self.x
        u, psi, r = x[3], x[2], x[5]
        tau_u = p.trim_thrust(self.u_d) + p.m11 * self.k_u * (self.u_d - u)
        r_d = float(np.clip(self.k_psi * wrap_angle(self.psi_d - psi), -p.r_max, p.r_max))
        tau_r = -p.N_r * r_d - p.N_rr * abs(r_d) * r_d + p.m33 * self.k_r * (r_d - r)
        return np.clip([tau_u, tau_r], p.tau_lb, p.tau_ub)

    # ---------------------------------------------------------------- IMC
    def _send(self, msg) -> None:
        msg.src, msg.dst = self.imc_id, BROADCAST
        msg.set_timestamp_now()
        self.sock.sendto(self.imc.Packet.serialize(msg), self.bridge)

    def estimated_state(self):
        """The ``EstimatedState`` of the current state: position as offsets from ``ref``."""
        imc = self.imc
        es = imc.EstimatedState()
        lat0, lon0 = self.ref
        es.lat, es.lon, es.height = lat0, lon0, 0.0
        es.x, es.y, es.z = float(self.x[0]), float(self.x[1]), 0.0
        es.psi, es.u, es.v, es.r = float(self.x[2]), float(self.x[3]), float(self.x[4]), float(self.x[5])
        return es

    def _handle(self, data: bytes) -> None:
        msg = self.imc.Packet.deserialize(data)
        name = msg.msg_name
        self.received[name] = self.received.get(name, 0) + 1
        if name == "ControlLoops":
            self.external = int(msg.enable) == int(self.imc.ControlLoops.EnableEnum.ENABLE)
            self.loops_events.append((self.t, self.external))
            if not self.external:
                self.psi_d = float(self.x[2])
        elif name == "DesiredSpeed" and self.external:
            self.u_d = float(msg.value)
        elif name == "DesiredHeading" and self.external:
            self.psi_d = float(msg.value)
        elif name == "UamTxFrame" and self.water is not None:
            self.water.transmit(self.name_, msg.sys_dst, msg.data, self.t)

    def _deliver(self) -> None:
        while self.rx and self.rx[0][0] <= self.t:
            _, src, data = self.rx.popleft()
            fr = self.imc.UamRxFrame()
            fr.sys_src, fr.sys_dst, fr.flags, fr.data = src, self.name_, 0, data
            self._send(fr)

    def _drain(self) -> None:
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return
            self._handle(data)

    def run(self) -> None:
        next_state = 0.0
        try:
            while not self.stop_flag.is_set():
                self._drain()
                t_now = self.clock.time()
                while self.t + self.dt <= t_now:
                    self.x = rk4_step(self.x, self.command(), self.dt, self.p, self.current)
                    self.t += self.dt
                    self.log.append((self.t, self.x.copy()))
                self._deliver()
                if self.t >= next_state and not self.muted:
                    self._send(self.estimated_state())
                    next_state = self.t + self.state_period - 1e-9
                wait = max(0.0, self.clock.wall_of(self.t + self.dt) - time.time())
                select.select([self.sock], [], [], min(wait, 0.02))
            self._drain()  # what was sent before the stop (e.g. the bridge's last DISABLE)
        finally:
            self.sock.close()

    def stop(self) -> None:
        self.stop_flag.set()
        self.join(timeout=5.0)


def displaced_reference(origin, north: float, east: float):
    """``(lat, lon)`` rad of the point ``north, east`` metres from ``origin`` (WGS-84)."""
    from imcpy.coordinates import WGS84

    lat, lon = WGS84.displace(float(origin[0]), float(origin[1]), float(north), float(east))
    return (lat, lon)


__all__ = ["FakeVehicle", "Water", "displaced_reference"]
