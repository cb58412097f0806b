"""A lawnmower survey: straight legs joined by half-circle turns, alternately left and right.

The reference that stresses a linearised controller (docs/design.md sec. 10.2): the path's turn rate
jumps between 0 and ``U / turn_radius`` at every leg end, and a formation slot offset across the
track runs on a circle of radius ``turn_radius -+ offset`` at ``U (1 -+ offset / turn_radius)``, so
the slot speed and turn rate of (2.1)'s reference change by tens of percent within one sampling
period. Same interface as :class:`reachmpc.mission.reference.SineReference` (``path(t)`` returns
``p, pdot, pddot``); :func:`reachmpc.mission.reference.slot_states` builds the slots from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from reachmpc.vehicle.frames import rot


@dataclass(frozen=True)
class LawnmowerReference:
    """Boustrophedon survey at constant path speed ``speed`` (m/s).

    One cycle (arc length ``2 leg + 2 pi turn_radius``): leg along ``+x`` (path frame), left
    half-turn of radius ``turn_radius`` (centre ``(leg, rho)``), leg back along ``-x`` at ``y = 2 rho``,
    right half-turn (centre ``(0, 3 rho)``); the next cycle is shifted by ``4 rho`` across. The lanes
    are ``2 turn_radius`` apart. ``t = 0`` is the middle of the first leg (so the mission starts
    on a straight line, away from a turn-rate jump). ``heading`` and ``origin`` place the pattern.
    """

    speed: float = 1.0
    leg: float = 40.0
    turn_radius: float = 5.0
    heading: float = 0.0
    origin: tuple = (0.0, 0.0)

    def __post_init__(self):
        if not (self.leg > 0 and self.turn_radius > 0 and self.speed > 0):
            raise ValueError("lawnmower: speed, leg and turn_radius must be > 0")

    @property
    def turn_rate(self) -> float:
        """Turn rate of the path in the half-turns, ``U / turn_radius`` (rad/s)."""
        return self.speed / self.turn_radius

    def path(self, t):
        """``p, pdot, pddot`` (each ``t.shape + (2,)``) in NED metres."""
        t = np.asarray(t, dtype=float)
        U, L, rho = self.speed, self.leg, self.turn_radius
        P = 2 * L + 2 * math.pi * rho
        s = U * t + 0.5 * L
        n = np.floor(s / P)
        r = s - n * P
        x, y, th, kap = (np.zeros_like(r) for _ in range(4))
        seg1 = r < L
        seg2 = (r >= L) & (r < L + math.pi * rho)
        seg3 = (r >= L + math.pi * rho) & (r < 2 * L + math.pi * rho)
        seg4 = r >= 2 * L + math.pi * rho
        x = np.where(seg1, r, x)
        a = (r - L) / rho
        x = np.where(seg2, L + rho * np.sin(a), x)
        y = np.where(seg2, rho - rho * np.cos(a), y)
        th = np.where(seg2, a, th)
        kap = np.where(seg2, 1.0 / rho, kap)
        b = r - (L + math.pi * rho)
        x = np.where(seg3, L - b, x)
        y = np.where(seg3, 2 * rho, y)
        th = np.where(seg3, math.pi, th)
        a4 = (r - 2 * L - math.pi * rho) / rho
        x = np.where(seg4, -rho * np.sin(a4), x)
        y = np.where(seg4, 3 * rho - rho * np.cos(a4), y)
        th = np.where(seg4, math.pi - a4, th)
        kap = np.where(seg4, -1.0 / rho, kap)
        y = y + 4 * rho * n
        local = np.stack([x, y], -1)
        dlocal = U * np.stack([np.cos(th), np.sin(th)], -1)
        ddlocal = U * U * kap[..., None] * np.stack([-np.sin(th), np.cos(th)], -1)
        R = rot(np.asarray(self.heading, dtype=float))
        o = np.asarray(self.origin, dtype=float)
        return o + local @ R.T, dlocal @ R.T, ddlocal @ R.T
