"""Fault injection on top of the acoustic channel (issue 13, item 6): corrupted and truncated payloads.

:class:`reachmpc.sim.channel.AcousticChannel` already models loss (Bernoulli, Gilbert-Elliott
bursts, DUNE's range law, dropout schedules), delay (propagation + transmission, or fixed),
reordering (``jitter_std``) and duplicates (``duplicate_prob``). What it never does is hand over a
*wrong* message. :class:`FaultyChannel` wraps a channel and, on delivery, damages some messages the
way a modem without (or with a failed) CRC would: it flips random bits of the message's wire image
(:func:`reachmpc.control.messages.encode_state`'s layout: uint32 ms stamp, uint16 ms plan period,
version and spare bytes, float32 state, float16 plan) or cuts it short, and decodes the damaged
bytes back into the float payload the receiver sees. A flipped exponent bit gives huge values,
NaN or inf; a flipped low mantissa bit a plausible but wrong number; a truncation a payload of
the wrong length. Receivers must drop what they cannot trust (the Controller message boundary,
:mod:`reachmpc.control.validation`).

Counters: every message the inner channel delivers is delivered by the wrapper too (damaged or
not), so the inner channel's conservation law ``sent - lost + duplicated == delivered + in_flight``
(:class:`reachmpc.sim.channel.LinkStats`) holds unchanged; :attr:`FaultyChannel.corrupted` and
:attr:`FaultyChannel.truncated` count the damaged ones.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from reachmpc.control.messages import Message
from reachmpc.sim.losses import _check_prob

_HEAD_BYTES = 8  # uint32 stamp ms, uint16 plan period ms, version, spare
_NX = 6


@dataclass(frozen=True)
class PayloadFaults:
    """What :class:`FaultyChannel` does to delivered messages.

    Parameters
    ----------
    corrupt_prob : float
        Probability that a delivered message has bits flipped.
    bit_flips : int
        Bits flipped in a corrupted message (distinct positions, uniform over its wire image).
    truncate_prob : float
        Probability that a delivered message is cut after a uniformly drawn byte (at least one
        byte lost).
    """

    corrupt_prob: float = 0.0
    bit_flips: int = 1
    truncate_prob: float = 0.0

    def __post_init__(self):
        _check_prob("corrupt_prob", self.corrupt_prob)
        _check_prob("truncate_prob", self.truncate_prob)
        if isinstance(self.bit_flips, bool) or not isinstance(self.bit_flips, int) or self.bit_flips < 1:
            raise ValueError(f"bit_flips must be an integer >= 1, got {self.bit_flips!r}")

    def wrap(self, channel, rng: np.random.Generator) -> "FaultyChannel":
        """``channel`` with these faults, drawing from ``rng`` only (the channel's own random
        stream, and hence its losses and delays, are those of the unwrapped run)."""
        return FaultyChannel(channel, self, rng)


def to_wire(payload) -> bytes:
    """The wire image of an encoded state payload (inverse of :func:`from_wire`)."""
    p = np.asarray(payload, dtype=float)
    stamp_ms = int(round(p[0] * 1e3)) & 0xFFFFFFFF
    plan_ms = int(round(p[1] * 1e3)) & 0xFFFF
    head = np.array([stamp_ms], "<u4").tobytes() + np.array([plan_ms], "<u2").tobytes() + bytes([1, 0])
    return head + p[2:2 + _NX].astype("<f4").tobytes() + p[2 + _NX:].astype("<f2").tobytes()


def from_wire(data: bytes) -> np.ndarray:
    """Decode a (possibly damaged or short) wire image into the float payload a receiver sees:
    whatever whole fields the bytes still hold (a short image gives a short payload)."""
    out = []
    if len(data) >= 4:
        out.append(float(np.frombuffer(data[:4], "<u4")[0]) / 1000.0)
    if len(data) >= 6:
        out.append(float(np.frombuffer(data[4:6], "<u2")[0]) / 1000.0)
    body = data[_HEAD_BYTES:] if len(data) >= _HEAD_BYTES else b""
    n4 = min(_NX, len(body) // 4)
    with np.errstate(all="ignore"):
        out += np.frombuffer(body[:4 * n4], "<f4").astype(float).tolist()
        rest = body[4 * _NX:] if n4 == _NX else b""
        out += np.frombuffer(rest[:len(rest) // 2 * 2], "<f2").astype(float).tolist()
    return np.asarray(out, dtype=float)


class FaultyChannel:
    """An :class:`~reachmpc.sim.channel.AcousticChannel` whose deliveries may be damaged.

    Same interface as the channel (``send``, ``receive``, ``pending``, ``next_arrival``,
    ``dropped_times``, ``stats``, ``link``); only :meth:`receive` differs.
    """

    def __init__(self, channel, faults: PayloadFaults, rng: np.random.Generator):
        self.inner, self.faults, self.rng = channel, faults, rng
        self.corrupted = 0
        self.truncated = 0
        self.non_finite_sent = 0  # messages handed to send() with a NaN / inf payload (should be 0)

    def __getattr__(self, name):  # pending, next_arrival, dropped_times, stats, link, config
        if name == "inner":  # not set yet (e.g. while unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def send(self, sender, receiver, t, payload, size_bytes, distance):
        """The inner channel's :meth:`send`; counts payloads that are not all finite."""
        if not np.all(np.isfinite(np.asarray(payload, dtype=float))):
            self.non_finite_sent += 1
        return self.inner.send(sender, receiver, t, payload, size_bytes, distance)

    def receive(self, receiver: int, t: float) -> list[Message]:
        """The inner channel's deliveries, some damaged (see the module docstring)."""
        out = self.inner.receive(receiver, t)
        f = self.faults
        if not (f.corrupt_prob or f.truncate_prob):
            return out
        return [self._damage(m) for m in out]

    def _damage(self, msg: Message) -> Message:
        f, rng = self.faults, self.rng
        corrupt = rng.random() < f.corrupt_prob
        truncate = rng.random() < f.truncate_prob
        if not (corrupt or truncate):
            return msg
        wire = bytearray(to_wire(msg.payload))
        if corrupt:
            bits = rng.choice(8 * len(wire), size=min(f.bit_flips, 8 * len(wire)), replace=False)
            for b in bits:
                wire[b // 8] ^= 1 << (b % 8)
            self.corrupted += 1
        if truncate:
            wire = wire[: int(rng.integers(0, len(wire)))]
            self.truncated += 1
        payload = from_wire(bytes(wire))
        payload.setflags(write=False)
        return replace(msg, payload=payload)

    def fault_counts(self) -> dict:
        """``{"corrupted", "truncated", "non_finite_sent"}`` counts so far."""
        return {"corrupted": self.corrupted, "truncated": self.truncated, "non_finite_sent": self.non_finite_sent}
