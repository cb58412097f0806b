"""Loss models of the acoustic channel (:mod:`reachmpc.sim.channel`) and its per-link state.

Numbers (shared/reference/vehicle_and_channel.md, section "Acoustic channel"): DUNE simulated
modem (LSTS/dune ``Simulators/AcousticModem``), max range 3000 m, delivery probability
``p = exp(-d^2 / (2 750^2)) exp(-s^2 / (2 800^2))`` (d in m, s in bytes).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

#: DUNE simulated modem maximum range, m.
DUNE_MAX_RANGE = 3000.0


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
            _check_number(f"DuneRange.{name}", getattr(self, name), positive=True)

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


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and type(v).__name__ != "bool_"


def _check_prob(name, p):
    if not (_is_real(p) and 0.0 <= p <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")


def _check_number(name, v, *, positive=False, none=False):
    """One-line ValueError unless ``v`` is a finite real number ``> 0`` (``positive``) or ``>= 0``
    (None also allowed with ``none``)."""
    if none and v is None:
        return
    ok = _is_real(v) and math.isfinite(v) and (v > 0 if positive else v >= 0)
    if not ok:
        rule = "a finite number " + ("> 0" if positive else ">= 0") + (" or None" if none else "")
        raise ValueError(f"{name} must be {rule}, got {v!r}")
