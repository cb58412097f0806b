"""Acoustic channel between AUVs (seed sec. 2.3: delayed, lossy state exchange).

:class:`AcousticChannel` is a discrete-event channel. A message sent at ``t`` over distance ``d``
with ``s`` bytes arrives at ``t + d / c + 8 s / bit_rate`` (plus optional jitter), may be lost
(:class:`Bernoulli`, bursty :class:`GilbertElliott`, DUNE's :class:`DuneRange`, or an explicit
dropout schedule), duplicated or reordered, and is handed to the receiver only once its arrival
time has passed. What travels is a :class:`reachmpc.control.messages.Message`; the wire format
of its payload and the receivers' neighbour models belong to the controllers
(:mod:`reachmpc.control.messages`, :mod:`reachmpc.control.neighbours`).

Numbers (shared/reference/vehicle_and_channel.md, section "Acoustic channel"):

* speed of sound 1500 m/s, i.e. 0.1 s per 150 m -- the seed's "0.1 sec delay" case;
* DUNE simulated modem (LSTS/dune ``Simulators/AcousticModem``, ``etc/auv/simulator.ini``):
  100 bit/s, max range 3000 m, delivery probability
  ``p = exp(-d^2 / (2 750^2)) exp(-s^2 / (2 800^2))`` (d in m, s in bytes).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from reachmpc.control.messages import Message
from reachmpc.sim.losses import (  # noqa: F401 (the loss models are importable from here too)
    DUNE_MAX_RANGE, Bernoulli, DuneRange, GilbertElliott, LinkState, NoLoss, _check_number, _check_prob)

#: Speed of sound in sea water, m/s (reference file; DUNE simulated modem).
SOUND_SPEED = 1500.0
#: DUNE simulated acoustic modem bit rate, bit/s (LSTS/dune ``etc/auv/simulator.ini``).
DUNE_BIT_RATE = 100.0


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------

_COUNTS = ("sent", "lost", "delivered", "duplicated", "in_flight", "loss_rate")


@dataclass(frozen=True)
class LinkStats:
    """Counters of one directed link (``sender, receiver``; both None for the channel total).

    ``delivered`` counts copies handed out by :meth:`AcousticChannel.receive` (duplicates
    included), so ``sent - lost + duplicated == delivered + in_flight``; ``loss_rate`` is
    ``lost / sent`` (0 before the first message).
    """

    sender: int | None
    receiver: int | None
    sent: int = 0
    lost: int = 0
    delivered: int = 0
    duplicated: int = 0
    in_flight: int = 0
    loss_rate: float = 0.0

    def counts(self) -> dict:
        """``{sent, lost, delivered, duplicated, in_flight, loss_rate}``."""
        return {k: getattr(self, k) for k in _COUNTS}


@dataclass(frozen=True)
class ChannelStats:
    """What :meth:`AcousticChannel.stats` returns: the ``total`` over all links and each link's
    :class:`LinkStats` by ``(sender, receiver)`` (sorted)."""

    total: LinkStats
    links: dict

    def to_json(self) -> dict:
        """``{"total": {...}, "links": {"s->r": {...}}}`` with the counters of :meth:`LinkStats.counts`."""
        return {"total": self.total.counts(),
                "links": {f"{s}->{r}": ls.counts() for (s, r), ls in self.links.items()}}


# --------------------------------------------------------------------------------------------
# Channel
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ChannelConfig:
    """Parameters of :class:`AcousticChannel`.

    Parameters
    ----------
    sound_speed : float
        Propagation speed, m/s (1500: 0.1 s per 150 m, the seed's delay case).
    bit_rate : float or None
        Modem bit rate, bit/s; adds ``8 size_bytes / bit_rate`` of transmission time. None means
        infinite (no transmission time). DUNE's simulated modem uses 100 bit/s.
    fixed_delay : float or None
        If set, every message takes exactly this long (plus jitter), overriding the propagation
        model (the seed's "communication with a 0.1 sec [delay]" scenario).
    jitter_std : float
        Standard deviation of a Gaussian extra delay, clipped at 0, s; with > 0 messages can
        overtake each other (reordering).
    duplicate_prob : float
        Probability that a delivered message arrives a second time (independent jitter).
    loss : NoLoss | Bernoulli | GilbertElliott | DuneRange
        Random loss model.
    enabled : bool
        False: no communication at all (the seed's "no communication" scenario).
    dropout_schedule : dict, optional
        ``{(sender, receiver): [(t_start, t_end), ...]}``; messages *sent* in ``[t_start, t_end)``
        on that link are dropped (the seed's Fig. 2.3 dropout scenario). Stored as a tuple of
        ``((sender, receiver), ((t0, t1), ...))`` items to keep the config immutable.
    """

    sound_speed: float = SOUND_SPEED
    bit_rate: float | None = None
    fixed_delay: float | None = None
    jitter_std: float = 0.0
    duplicate_prob: float = 0.0
    loss: NoLoss | Bernoulli | GilbertElliott | DuneRange = field(default_factory=NoLoss)
    enabled: bool = True
    dropout_schedule: object = ()

    def __post_init__(self):
        _check_number("sound_speed", self.sound_speed, positive=True)
        _check_number("bit_rate", self.bit_rate, positive=True, none=True)
        _check_number("fixed_delay", self.fixed_delay, none=True)
        _check_number("jitter_std", self.jitter_std)
        _check_prob("duplicate_prob", self.duplicate_prob)
        if not hasattr(self.loss, "delivered"):
            raise TypeError(f"loss must be a loss model with .delivered(), got {self.loss!r}")
        items = (
            self.dropout_schedule.items()
            if isinstance(self.dropout_schedule, dict)
            else self.dropout_schedule
        )
        norm = []
        for link, windows in items:
            try:
                s, r = (int(v) for v in link)
                ws = tuple(sorted((float(a), float(b)) for a, b in windows))
            except (TypeError, ValueError):
                raise ValueError(f"dropout_schedule: expected {{(sender, receiver): [(t_start, t_end), ...]}}, "
                                 f"got {link!r}: {windows!r}") from None
            if any(not a <= b for a, b in ws):
                raise ValueError(f"dropout window with t_start > t_end on link {(s, r)}: {ws}")
            norm.append(((s, r), ws))
        object.__setattr__(self, "dropout_schedule", tuple(sorted(norm)))

    def nominal_delay(self, distance: float, size_bytes: int) -> float:
        """Delay without jitter: ``fixed_delay``, or ``distance / c + 8 size / bit_rate``."""
        if self.fixed_delay is not None:
            return float(self.fixed_delay)
        tx = 0.0 if self.bit_rate is None else 8.0 * size_bytes / self.bit_rate
        return distance / self.sound_speed + tx

    def in_dropout(self, sender: int, receiver: int, t: float) -> bool:
        """Whether the schedule drops a message sent at ``t`` on link ``(sender, receiver)``."""
        for link, windows in self.dropout_schedule:
            if link == (sender, receiver):
                return any(a <= t < b for a, b in windows)
        return False


class AcousticChannel:
    """Discrete-event acoustic channel shared by all vehicles.

    Parameters
    ----------
    config : ChannelConfig
    rng : numpy.random.Generator
        The only source of randomness (losses, jitter, duplicates): seeded runs reproduce.

    Notes
    -----
    Messages wait in one heap per receiver ordered by ``(arrival_time, tie-break counter)``;
    :meth:`receive` pops those whose arrival time has passed, in arrival order, so a message is
    never seen before it arrives. With jitter, a later message can arrive first (reordering);
    receivers must compare ``send_time`` (as :meth:`NeighbourModel.reset` does).
    """

    def __init__(self, config: ChannelConfig | None = None, rng: np.random.Generator | None = None):
        self.config = ChannelConfig() if config is None else config
        self.rng = np.random.default_rng() if rng is None else rng
        self._links: dict[tuple[int, int], LinkState] = {}
        self._queues: dict[int, list] = {}
        self._counter = 0

    def link(self, sender: int, receiver: int) -> LinkState:
        """Bookkeeping of one directed link (created on first use)."""
        key = (int(sender), int(receiver))
        if key not in self._links:
            self._links[key] = LinkState()
        return self._links[key]

    def send(
        self, sender: int, receiver: int, t: float, payload, size_bytes: int, distance: float
    ) -> Message | None:
        """Transmit one message at time ``t`` over ``distance`` metres.

        Returns
        -------
        Message or None
            The queued message (its ``arrival_time`` is final), or None when it was lost or the
            channel is disabled.
        """
        cfg = self.config
        if not cfg.enabled:
            return None
        if not (math.isfinite(t) and math.isfinite(distance) and distance >= 0):
            raise ValueError(f"send needs finite t and distance >= 0, got t={t}, d={distance}")
        if int(size_bytes) != size_bytes or size_bytes <= 0:
            raise ValueError(f"size_bytes must be a positive integer, got {size_bytes!r}")
        size_bytes = int(size_bytes)
        link = self.link(sender, receiver)
        link.sent += 1
        seq = link.next_seq
        link.next_seq += 1
        # Draw the random loss even inside a dropout window, so the random stream (and hence
        # every other link) does not depend on the schedule.
        ok = cfg.loss.delivered(self.rng, distance, size_bytes, link)
        if not ok or cfg.in_dropout(sender, receiver, t):
            link.lost += 1
            link.lost_times.append(float(t))
            return None
        payload = np.array(payload, dtype=float)
        payload.setflags(write=False)
        nominal = cfg.nominal_delay(distance, size_bytes)
        msg = Message(
            sender, receiver, float(t), payload, size_bytes, t + nominal + self._jitter(), seq
        )
        self._push(msg)
        if cfg.duplicate_prob > 0 and self.rng.random() < cfg.duplicate_prob:
            link.duplicated += 1
            dup = Message(
                sender, receiver, float(t), payload, size_bytes, t + nominal + self._jitter(),
                seq, duplicate=True,
            )
            self._push(dup)
        return msg

    def receive(self, receiver: int, t: float) -> list[Message]:
        """Pop every message for ``receiver`` with ``arrival_time <= t``, in arrival order."""
        q = self._queues.get(int(receiver))
        out = []
        while q and q[0][0] <= t:
            msg = heapq.heappop(q)[2]
            self.link(msg.sender, msg.receiver).delivered += 1
            out.append(msg)
        return out

    def pending(self, receiver: int | None = None) -> int:
        """Number of messages in flight (to ``receiver``, or to anyone)."""
        if receiver is not None:
            return len(self._queues.get(int(receiver), ()))
        return sum(len(q) for q in self._queues.values())

    def next_arrival(self, receiver: int) -> float:
        """Arrival time of the next message for ``receiver`` (inf if none in flight)."""
        q = self._queues.get(int(receiver))
        return q[0][0] if q else math.inf

    def dropped_times(self, sender: int, receiver: int) -> np.ndarray:
        """Send times of the messages lost on a link (for the 'o' marks of seed Fig. 2.3)."""
        return np.asarray(self.link(sender, receiver).lost_times, dtype=float)

    def stats(self) -> ChannelStats:
        """Counters of every link used so far and their total (:class:`ChannelStats`)."""
        in_flight: dict[tuple[int, int], int] = {}
        for q in self._queues.values():
            for _, _, m in q:
                key = (m.sender, m.receiver)
                in_flight[key] = in_flight.get(key, 0) + 1
        links = {}
        for key, ls in sorted(self._links.items()):
            links[key] = LinkStats(key[0], key[1], ls.sent, ls.lost, ls.delivered, ls.duplicated,
                                   in_flight.get(key, 0), ls.lost / ls.sent if ls.sent else 0.0)
        tot = {k: sum(getattr(d, k) for d in links.values()) for k in _COUNTS[:-1]}
        rate = tot["lost"] / tot["sent"] if tot["sent"] else 0.0
        return ChannelStats(LinkStats(None, None, **tot, loss_rate=rate), links)

    def _jitter(self) -> float:
        if self.config.jitter_std <= 0:
            return 0.0
        return max(0.0, float(self.rng.normal(0.0, self.config.jitter_std)))

    def _push(self, msg: Message):
        self._counter += 1
        queue = self._queues.setdefault(msg.receiver, [])
        heapq.heappush(queue, (msg.arrival_time, self._counter, msg))
