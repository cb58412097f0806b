"""A clock that runs a controller at its sampling period ``T`` on wall time.

Mission time is ``t = rate * (wall - epoch)``: every vehicle of a formation given the same
``epoch`` (a UNIX time) shares one mission clock, so their references ``p(t)`` and the time stamps
of their messages agree (seed sec. 2.3, step 2 assumes synchronised clocks). ``rate`` is 1 on a
vehicle; a simulation may run faster than real time.

Missed-deadline policy (:meth:`MissionClock.next_tick`): tick ``k`` is due at ``t_k = k T``. A tick
may start up to ``max_late * T`` after its instant; a step that overruns so that the next tick is
later than that skips it (and every further tick already too late) and waits for the first one
still startable; the skipped ticks are counted. There is never a burst of catch-up steps, the
controller is always called with a grid instant ``k T`` (what :func:`reachmpc.mission.paths.sample_index`
accepts), and meanwhile the autopilot holds the last setpoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Tick:
    """One controller tick: index ``k``, grid instant ``t = k T`` (mission s), how late it started
    (mission s) and how many ticks were skipped just before it."""

    k: int
    t: float
    late: float
    skipped: int


class MissionClock:
    """Mission time on wall time (see the module docstring); one per bridge (it keeps the last tick)."""

    def __init__(self, T: float, epoch: float | None = None, rate: float = 1.0, max_late: float = 0.25,
                 now=time.time, sleep=time.sleep):
        if not (T > 0 and rate > 0 and 0 <= max_late < 1):
            raise ValueError("clock: need T > 0 s, rate > 0 and 0 <= max_late < 1 (a fraction of T)")
        self.T, self.rate, self.max_late = float(T), float(rate), float(max_late)
        self._now, self._sleep = now, sleep
        self.epoch = float(now() if epoch is None else epoch)
        self.last_k: int | None = None
        self.skipped = 0

    def time(self) -> float:
        """Mission time now, s."""
        return self.rate * (self._now() - self.epoch)

    def wall_of(self, t: float) -> float:
        """Wall time (UNIX s) of mission time ``t``."""
        return self.epoch + t / self.rate

    def next_tick(self) -> Tick:
        """The next tick after the last one (or the first startable one), per the policy."""
        t_now = self.time()
        k = 0 if self.last_k is None else self.last_k + 1
        skipped = 0
        if t_now > k * self.T + self.max_late * self.T:
            k_now = math.floor(t_now / self.T)
            k_new = k_now if t_now - k_now * self.T <= self.max_late * self.T else k_now + 1
            skipped = max(0, k_new - k) if self.last_k is not None else 0
            k = k_new
        self.skipped += skipped
        self.last_k = k
        return Tick(k, k * self.T, max(0.0, t_now - k * self.T), skipped)

    def sleep_until(self, t: float) -> None:
        """Sleep until mission time ``t`` (returns at once if it has passed)."""
        dt = self.wall_of(t) - self._now()
        if dt > 0:
            self._sleep(dt)
