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

#: Speed of sound in sea water, m/s (reference file; DUNE simulated modem).
SOUND_SPEED = 1500.0
#: DUNE simulated acoustic modem bit rate, bit/s (LSTS/dune ``etc/auv/simulator.ini``).
DUNE_BIT_RATE = 100.0
#: DUNE simulated modem maximum range, m.
DUNE_MAX_RANGE = 3000.0


# --------------------------------------------------------------------------------------------
# Loss models
# --------------------------------------------------------------------------------------------


@dataclass
class LinkState:
    """Mutable per-link bookkeeping kept by :class:`AcousticChannel` for one (sender, receiver)."""

    sent: int = 0
    lost: int = 0
    delivered: int = 0
    duplicated: int = 0
    next_seq: int = 0
    #: Gilbert-Elliott channel state (None until the first message: drawn from stationarity).
    bad: bool | None = None
    #: Send times of lost messages (random losses and scheduled dropouts), for plots.
    lost_times: list = field(default_factory=list)


@dataclass(frozen=True)
class NoLoss:
    """Every message is delivered."""

    def delivered(self, rng, distance: float, size_bytes: int, link: LinkState | None = None):
        """Always True."""
        return True

    def loss_rate(self, distance: float = 0.0, size_bytes: int = 0) -> float:
        """Expected loss probability (0)."""
        return 0.0


@dataclass(frozen=True)
class Bernoulli:
    """Independent losses with probability ``p_loss`` per message."""

    p_loss: float

    def __post_init__(self):
        _check_prob("p_loss", self.p_loss)

    def delivered(self, rng, distance: float, size_bytes: int, link: LinkState | None = None):
        """Draw one Bernoulli trial: True with probability ``1 - p_loss``."""
        return bool(rng.random() >= self.p_loss)

    def loss_rate(self, distance: float = 0.0, size_bytes: int = 0) -> float:
        """Expected loss probability ``p_loss``."""
        return self.p_loss


@dataclass(frozen=True)
class GilbertElliott:
    """Bursty losses: a two-state (good/bad) Markov chain per link, stepped once per message.

    Gilbert (1960), Elliott (1963). In state good a message is lost with ``loss_good``, in bad
    with ``loss_bad``. The chain moves good -> bad with ``p_good_to_bad`` and bad -> good with
    ``p_bad_to_good`` before each message; the first message of a link draws its state from the
    stationary distribution ``P(bad) = p_gb / (p_gb + p_bg)``. With the defaults
    (``loss_good=0, loss_bad=1``) bursts of losses are geometric with mean ``1 / p_bad_to_good``.
    """

    p_good_to_bad: float
    p_bad_to_good: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self):
        for name in ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"):
            _check_prob(name, getattr(self, name))
        if self.p_good_to_bad + self.p_bad_to_good <= 0:
            raise ValueError("GilbertElliott needs p_good_to_bad + p_bad_to_good > 0")

    @property
    def p_bad(self) -> float:
        """Stationary probability of the bad state."""
        return self.p_good_to_bad / (self.p_good_to_bad + self.p_bad_to_good)

    def loss_rate(self, distance: float = 0.0, size_bytes: int = 0) -> float:
        """Stationary loss rate ``(1 - pi_b) loss_good + pi_b loss_bad``."""
        pb = self.p_bad
        return (1.0 - pb) * self.loss_good + pb * self.loss_bad

    def delivered(self, rng, distance: float, size_bytes: int, link: LinkState | None = None):
        """Step the link's chain (state kept in ``link.bad``) and draw the loss."""
        if link is None:
            raise ValueError("GilbertElliott needs the per-link state (pass link=LinkState())")
        if link.bad is None:
            link.bad = bool(rng.random() < self.p_bad)
        elif link.bad:
            link.bad = not (rng.random() < self.p_bad_to_good)
        else:
            link.bad = bool(rng.random() < self.p_good_to_bad)
        p_loss = self.loss_bad if link.bad else self.loss_good
        return bool(rng.random() >= p_loss)


@dataclass(frozen=True)
class DuneRange:
    """DUNE's simulated modem: delivery probability falls with distance and message size.

    ``p = exp(-d^2 / (2 sigma_d^2)) * exp(-s^2 / (2 sigma_s^2))`` for ``d <= max_range``, else 0
    (LSTS/dune ``Simulators/AcousticModem``; 0.98 at 150 m, 0.80 at 500 m, 0.41 at 1 km for
    small messages; reference file, section "Acoustic channel").
    """

    sigma_d: float = 750.0
    sigma_s: float = 800.0
    max_range: float = DUNE_MAX_RANGE

    def __post_init__(self):
        for name in ("sigma_d", "sigma_s", "max_range"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DuneRange.{name} must be > 0, got {getattr(self, name)!r}")

    def p_delivery(self, distance: float, size_bytes: int) -> float:
        """Delivery probability for a message of ``size_bytes`` over ``distance`` metres."""
        if distance > self.max_range:
            return 0.0
        return math.exp(-(distance**2) / (2.0 * self.sigma_d**2)) * math.exp(
            -(size_bytes**2) / (2.0 * self.sigma_s**2)
        )

    def loss_rate(self, distance: float = 0.0, size_bytes: int = 0) -> float:
        """Expected loss probability ``1 - p_delivery``."""
        return 1.0 - self.p_delivery(distance, size_bytes)

    def delivered(self, rng, distance: float, size_bytes: int, link: LinkState | None = None):
        """True with probability :meth:`p_delivery`."""
        return bool(rng.random() < self.p_delivery(distance, size_bytes))


def _check_prob(name, p):
    if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")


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
        if not self.sound_speed > 0:
            raise ValueError(f"sound_speed must be > 0, got {self.sound_speed!r}")
        if self.bit_rate is not None and not self.bit_rate > 0:
            raise ValueError(f"bit_rate must be > 0 or None, got {self.bit_rate!r}")
        if self.fixed_delay is not None and not self.fixed_delay >= 0:
            raise ValueError(f"fixed_delay must be >= 0 or None, got {self.fixed_delay!r}")
        if not self.jitter_std >= 0:
            raise ValueError(f"jitter_std must be >= 0, got {self.jitter_std!r}")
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
            s, r = (int(v) for v in link)
            ws = tuple(sorted((float(a), float(b)) for a, b in windows))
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

    def stats(self) -> dict:
        """Counters: ``{"total": {...}, "links": {(s, r): {...}}}``.

        Each entry has ``sent, lost, delivered, duplicated, in_flight, loss_rate``; ``delivered``
        counts copies handed out by :meth:`receive` (duplicates included), so
        ``sent - lost + duplicated == delivered + in_flight``.
        """
        in_flight: dict[tuple[int, int], int] = {}
        for q in self._queues.values():
            for _, _, m in q:
                key = (m.sender, m.receiver)
                in_flight[key] = in_flight.get(key, 0) + 1
        keys = ("sent", "lost", "delivered", "duplicated")
        links = {}
        for key, ls in sorted(self._links.items()):
            d = {k: getattr(ls, k) for k in keys}
            d["in_flight"] = in_flight.get(key, 0)
            d["loss_rate"] = ls.lost / ls.sent if ls.sent else 0.0
            links[key] = d
        total = {k: sum(d[k] for d in links.values()) for k in keys + ("in_flight",)}
        total["loss_rate"] = total["lost"] / total["sent"] if total["sent"] else 0.0
        return {"total": total, "links": links}

    def _jitter(self) -> float:
        if self.config.jitter_std <= 0:
            return 0.0
        return max(0.0, float(self.rng.normal(0.0, self.config.jitter_std)))

    def _push(self, msg: Message):
        self._counter += 1
        queue = self._queues.setdefault(msg.receiver, [])
        heapq.heappush(queue, (msg.arrival_time, self._counter, msg))
