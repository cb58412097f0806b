"""Acoustic channel between AUVs (seed sec. 2.3: delayed, lossy state exchange).

:class:`AcousticChannel` is a discrete-event channel. A message handed to the modem at ``t`` over
distance ``d`` with ``s`` bytes starts on the air at ``t_tx >= t`` and arrives at
``t_tx + d / c + 8 s / bit_rate`` (plus optional jitter); it may be lost (:class:`Bernoulli`,
bursty :class:`GilbertElliott`, DUNE's :class:`DuneRange`, or an explicit dropout schedule),
duplicated or reordered, and is handed to the receiver only once its arrival time has passed.

Each sender has one half-duplex modem (issue 14 item 7): it transmits one frame at a time, busy
for the frame's airtime ``8 s / bit_rate``; a frame handed over while the modem is busy (or
outside the sender's TDMA slot, :attr:`ChannelConfig.tdma_slot`) waits in a FIFO queue, which
may be bounded (:attr:`ChannelConfig.queue_limit`, dropping the oldest or the newest waiting
frame). Every :meth:`AcousticChannel.send` is one addressed (unicast) frame, as DUNE's
``UamTxFrame`` with a destination: a vehicle telling two neighbours sends two frames. With an
infinite bit rate (the embedded scenarios: ``ideal`` and ``delay`` modes) the airtime is 0 and
nothing ever waits. What travels is a :class:`reachmpc.control.messages.Message`; the wire format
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

_COUNTS = ("sent", "lost", "delivered", "duplicated", "in_flight", "queued", "dropped", "waiting",
           "loss_rate")


@dataclass(frozen=True)
class LinkStats:
    """Counters of one directed link (``sender, receiver``; both None for the channel total).

    ``delivered`` counts copies handed out by :meth:`AcousticChannel.receive` (duplicates
    included); ``queued`` the frames that had to wait for the modem (busy or outside its TDMA
    slot) before going on the air, ``dropped`` those a full transmit queue discarded and
    ``waiting`` those still in the queue. So
    ``sent - lost - dropped + duplicated == delivered + in_flight + waiting``; ``loss_rate`` is
    ``lost / sent`` (channel losses only, 0 before the first message).
    """

    sender: int | None
    receiver: int | None
    sent: int = 0
    lost: int = 0
    delivered: int = 0
    duplicated: int = 0
    in_flight: int = 0
    queued: int = 0
    dropped: int = 0
    waiting: int = 0
    loss_rate: float = 0.0

    def counts(self) -> dict:
        """``{sent, lost, delivered, duplicated, in_flight, queued, dropped, waiting, loss_rate}``."""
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
    queue_limit : int or None
        Frames that may wait per modem besides the one on the air; None: unbounded. A frame
        handed over to a full queue makes it drop one frame, per ``queue_drop``.
    queue_drop : str
        ``"oldest"``: the longest-waiting frame is discarded and the new one queued (fresh state
        is worth more than stale state); ``"newest"``: the new frame is discarded (a FIFO that
        refuses when full). With ``queue_limit = 0`` both discard a frame that cannot go at once.
    tdma_slot : float or None
        TDMA slot length, s (None: no TDMA, a free modem transmits at once). Node ``i`` owns slot
        ``i mod tdma_slots`` of every frame of ``tdma_slots`` slots (the navigation station, id
        -1, the last one) and starts a frame only if it ends inside its slot.
    tdma_slots : int
        Slots per TDMA frame (with ``tdma_slot``).
    """

    sound_speed: float = SOUND_SPEED
    bit_rate: float | None = None
    fixed_delay: float | None = None
    jitter_std: float = 0.0
    duplicate_prob: float = 0.0
    loss: NoLoss | Bernoulli | GilbertElliott | DuneRange = field(default_factory=NoLoss)
    enabled: bool = True
    dropout_schedule: object = ()
    queue_limit: int | None = None
    queue_drop: str = "oldest"
    tdma_slot: float | None = None
    tdma_slots: int = 1

    def __post_init__(self):
        _check_number("sound_speed", self.sound_speed, positive=True)
        _check_number("bit_rate", self.bit_rate, positive=True, none=True)
        _check_number("fixed_delay", self.fixed_delay, none=True)
        _check_number("jitter_std", self.jitter_std)
        _check_prob("duplicate_prob", self.duplicate_prob)
        if self.queue_limit is not None and not (int(self.queue_limit) == self.queue_limit >= 0):
            raise ValueError(f"queue_limit must be an integer >= 0 or None, got {self.queue_limit!r}")
        if self.queue_drop not in ("oldest", "newest"):
            raise ValueError(f"queue_drop must be 'oldest' or 'newest', got {self.queue_drop!r}")
        if self.tdma_slot is not None and not (math.isfinite(self.tdma_slot) and self.tdma_slot > 0):
            raise ValueError(f"tdma_slot must be > 0 s or None, got {self.tdma_slot!r}")
        if not (int(self.tdma_slots) == self.tdma_slots >= 1):
            raise ValueError(f"tdma_slots must be an integer >= 1, got {self.tdma_slots!r}")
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

    def airtime(self, size_bytes: int) -> float:
        """How long the modem is busy with one frame: ``8 size / bit_rate`` s (0 if infinite)."""
        return 0.0 if self.bit_rate is None else 8.0 * size_bytes / self.bit_rate

    def tx_start(self, node: int, t: float, airtime: float) -> float:
        """Earliest time ``>= t`` at which ``node`` may start a frame of ``airtime`` s: ``t``
        without TDMA, else inside its slot with the whole frame fitting before the slot ends."""
        L = self.tdma_slot
        if L is None:
            return t
        if airtime > L * (1 + 1e-12):
            from reachmpc.mission.config import ConfigError

            raise ConfigError(f"channel.tdma_slot: a frame of {airtime:g} s of airtime does not fit the "
                              f"{L:g} s slot; lengthen the slot or raise channel.bit_rate")
        frame = L * self.tdma_slots
        first = (int(node) % self.tdma_slots) * L
        eps = 1e-9 * max(1.0, abs(t))
        ws = first + math.floor((t - first) / frame + 1e-12) * frame  # this frame's slot, <= t
        s = max(t, ws)
        # the rest of this slot is too short: the next frame's slot (starts after t; fits)
        return s if s + airtime <= ws + L + eps else ws + frame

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


@dataclass
class _Frame:
    """A frame waiting for its sender's modem."""

    sender: int
    receiver: int
    t: float  # handed over (Message.send_time)
    payload: np.ndarray
    size_bytes: int
    distance: float
    seq: int


class AcousticChannel:
    """Discrete-event acoustic channel shared by all vehicles.

    Parameters
    ----------
    config : ChannelConfig
    rng : numpy.random.Generator
        The only source of randomness (losses, jitter, duplicates): seeded runs reproduce.

    Notes
    -----
    Each sender's modem is half duplex: frames handed over by :meth:`send` wait in a FIFO until
    the modem is free (and, with TDMA, in the sender's slot); a frame goes on the air at
    ``t_tx``, keeps the modem busy until ``t_tx + airtime`` and is then lost or not (the loss
    and jitter draws are made when it goes on the air, in ``t_tx`` order; a frame that never
    waits draws at its :meth:`send`, so without airtime the random stream is that of a channel
    without modems). Frames on the air wait in one heap per receiver ordered by
    ``(arrival_time, tie-break counter)``; :meth:`receive` pops those whose arrival time has
    passed, in arrival order, so a message is never seen before it arrives. With jitter, a later
    message can arrive first (reordering); receivers must compare ``send_time`` (as
    :meth:`NeighbourModel.reset` does). The channel is driven by the times of :meth:`send` and
    :meth:`receive` calls, which must not go backwards.
    """

    def __init__(self, config: ChannelConfig | None = None, rng: np.random.Generator | None = None):
        self.config = ChannelConfig() if config is None else config
        self.rng = np.random.default_rng() if rng is None else rng
        self._links: dict[tuple[int, int], LinkState] = {}
        self._queues: dict[int, list] = {}
        self._counter = 0
        self._tx: dict[int, list[_Frame]] = {}  # sender -> frames waiting for its modem
        self._busy: dict[int, float] = {}  # sender -> time its modem is free again
        self._extra: dict[tuple[int, int], dict] = {}  # link -> {queued, dropped, drop_times}

    def link(self, sender: int, receiver: int) -> LinkState:
        """Bookkeeping of one directed link (created on first use)."""
        key = (int(sender), int(receiver))
        if key not in self._links:
            self._links[key] = LinkState()
            self._extra[key] = {"queued": 0, "dropped": 0, "drop_times": []}
        return self._links[key]

    def send(
        self, sender: int, receiver: int, t: float, payload, size_bytes: int, distance: float
    ) -> Message | None:
        """Hand one frame to ``sender``'s modem at time ``t``, for ``receiver`` ``distance`` m away.

        Returns
        -------
        Message or None
            The message on the way (its ``arrival_time`` is final) when the modem took the frame
            at once and it was not lost; None when it was lost, dropped by a full queue, waits
            for the modem (see :meth:`waiting`), or the channel is disabled.
        """
        cfg = self.config
        if not cfg.enabled:
            return None
        if not (math.isfinite(t) and math.isfinite(distance) and distance >= 0):
            raise ValueError(f"send needs finite t and distance >= 0, got t={t}, d={distance}")
        if int(size_bytes) != size_bytes or size_bytes <= 0:
            raise ValueError(f"size_bytes must be a positive integer, got {size_bytes!r}")
        sender, receiver, size_bytes, t = int(sender), int(receiver), int(size_bytes), float(t)
        self._advance(t)
        link = self.link(sender, receiver)
        link.sent += 1
        seq = link.next_seq
        link.next_seq += 1
        payload = np.array(payload, dtype=float)
        payload.setflags(write=False)
        frame = _Frame(sender, receiver, t, payload, size_bytes, float(distance), seq)
        queue = self._tx.setdefault(sender, [])
        queue.append(frame)
        if len(queue) == 1 and self._start_time(sender) <= t:
            return self._transmit(queue.pop(0), t)
        if cfg.queue_limit is not None and len(queue) > cfg.queue_limit:
            self._drop(queue.pop(0 if cfg.queue_drop == "oldest" else -1))
        return None

    def waiting(self, sender: int | None = None) -> int:
        """Frames waiting for a modem (``sender``'s, or anyone's)."""
        if sender is not None:
            return len(self._tx.get(int(sender), ()))
        return sum(len(q) for q in self._tx.values())

    def busy_until(self, sender: int) -> float:
        """End of ``sender``'s current (or last) transmission, s (-inf before its first)."""
        return self._busy.get(int(sender), -math.inf)

    def queue_dropped_times(self, sender: int, receiver: int) -> np.ndarray:
        """Hand-over times of the frames a full transmit queue dropped on a link."""
        self.link(sender, receiver)
        return np.asarray(self._extra[(int(sender), int(receiver))]["drop_times"], dtype=float)

    def receive(self, receiver: int, t: float) -> list[Message]:
        """Pop every message for ``receiver`` with ``arrival_time <= t``, in arrival order
        (first putting on the air every waiting frame whose modem is free by ``t``)."""
        self._advance(float(t))
        q = self._queues.get(int(receiver))
        out = []
        while q and q[0][0] <= t:
            msg = heapq.heappop(q)[2]
            self.link(msg.sender, msg.receiver).delivered += 1
            out.append(msg)
        return out

    def pending(self, receiver: int | None = None) -> int:
        """Number of messages on the way (transmission started, not yet received), to
        ``receiver`` or to anyone; frames still waiting for a modem are :meth:`waiting`."""
        if receiver is not None:
            return len(self._queues.get(int(receiver), ()))
        return sum(len(q) for q in self._queues.values())

    def quiet_until(self) -> float:
        """A time before which no :meth:`receive`, for any receiver, returns a message or changes
        the channel: the earliest arrival on the way, or -inf while a frame waits for a modem
        (its start draws losses in start order). A caller polling every simulation step may skip
        the receives while ``t`` is before it: the result is the same."""
        if any(self._tx.values()):
            return -math.inf
        return min((q[0][0] for q in self._queues.values() if q), default=math.inf)

    def next_arrival(self, receiver: int) -> float:
        """Arrival time of the next message on the way to ``receiver`` (inf if none)."""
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
        waiting: dict[tuple[int, int], int] = {}
        for q in self._tx.values():
            for f in q:
                key = (f.sender, f.receiver)
                waiting[key] = waiting.get(key, 0) + 1
        links = {}
        for key, ls in sorted(self._links.items()):
            ex = self._extra[key]
            links[key] = LinkStats(key[0], key[1], ls.sent, ls.lost, ls.delivered, ls.duplicated,
                                   in_flight.get(key, 0), ex["queued"], ex["dropped"], waiting.get(key, 0),
                                   ls.lost / ls.sent if ls.sent else 0.0)
        tot = {k: sum(getattr(d, k) for d in links.values()) for k in _COUNTS[:-1]}
        rate = tot["lost"] / tot["sent"] if tot["sent"] else 0.0
        return ChannelStats(LinkStats(None, None, **tot, loss_rate=rate), links)

    # -- the modems ------------------------------------------------------------------------
    def _start_time(self, sender: int) -> float:
        """When the head of ``sender``'s queue can go on the air."""
        f = self._tx[sender][0]
        t0 = max(f.t, self._busy.get(sender, -math.inf))
        return self.config.tx_start(sender, t0, self.config.airtime(f.size_bytes))

    def _advance(self, t: float) -> None:
        """Put on the air, in start-time order, every waiting frame that starts by ``t``."""
        while True:
            starts = [(self._start_time(s), s) for s, q in self._tx.items() if q]
            if not starts:
                return
            t_tx, s = min(starts)
            if t_tx > t:
                return
            self._transmit(self._tx[s].pop(0), t_tx)

    def _drop(self, f: _Frame) -> None:
        ex = self._extra[(f.sender, f.receiver)]
        ex["dropped"] += 1
        ex["drop_times"].append(f.t)

    def _transmit(self, f: _Frame, t_tx: float) -> Message | None:
        """Frame ``f`` goes on the air at ``t_tx``: the modem is busy for its airtime; then the
        loss draw (the dropout schedule applies to the hand-over time) and, if delivered, the
        message with its final arrival time."""
        cfg = self.config
        self._busy[f.sender] = t_tx + cfg.airtime(f.size_bytes)
        link = self.link(f.sender, f.receiver)
        if t_tx > f.t:
            self._extra[(f.sender, f.receiver)]["queued"] += 1
        # Draw the random loss even inside a dropout window, so the random stream (and hence
        # every other link) does not depend on the schedule.
        ok = cfg.loss.delivered(self.rng, f.distance, f.size_bytes, link)
        if not ok or cfg.in_dropout(f.sender, f.receiver, f.t):
            link.lost += 1
            link.lost_times.append(f.t)
            return None
        nominal = cfg.nominal_delay(f.distance, f.size_bytes)
        msg = Message(f.sender, f.receiver, f.t, f.payload, f.size_bytes, t_tx + nominal + self._jitter(), f.seq)
        self._push(msg)
        if cfg.duplicate_prob > 0 and self.rng.random() < cfg.duplicate_prob:
            link.duplicated += 1
            dup = Message(f.sender, f.receiver, f.t, f.payload, f.size_bytes,
                          t_tx + nominal + self._jitter(), f.seq, duplicate=True)
            self._push(dup)
        return msg

    def _jitter(self) -> float:
        if self.config.jitter_std <= 0:
            return 0.0
        return max(0.0, float(self.rng.normal(0.0, self.config.jitter_std)))

    def _push(self, msg: Message):
        self._counter += 1
        queue = self._queues.setdefault(msg.receiver, [])
        heapq.heappush(queue, (msg.arrival_time, self._counter, msg))
