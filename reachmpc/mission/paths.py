"""References as any path, for controllers used outside :func:`reachmpc.sim.simulate.simulate`.

The seed tracks a sine wave (sec. 2.3, Results); a user with their own vehicle simulator or
autopilot has waypoints, a survey pattern or a trajectory generator. Every class here has the
interface of :class:`reachmpc.mission.reference.SineReference` / ``LineReference``: ``path(t)``
returns ``p, pdot, pddot`` (each ``t.shape + (2,)``, NED metres), defined for *every* ``t`` (no
fixed end: past the last waypoint the path goes on straight), so :func:`slot_states` turns it into
the reference state ``[x, y, psi, u, 0, r]`` of (2.1) and a feed-forward ``tau_ref``.

* :class:`WaypointReference`: straight legs between waypoints joined by circular arcs of radius
  ``turn_radius`` (continuous heading; the yaw rate of an arc is ``speed / turn_radius``),
  travelled at a constant ``speed``;
* :func:`lawnmower`: a survey pattern of parallel legs as a :class:`WaypointReference`;
* :class:`CallableReference`: any ``position(t)`` (derivatives by central differences unless given).

:func:`with_path` makes a scenario that carries such a path (``Setup(with_path(sc, path), i)``
hands it to any controller). :func:`sample_index` and :func:`as_state` are the checks both MPCs
apply to ``Controller.step(t, state, ...)`` arguments, so they accept the same inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from functools import cached_property

import numpy as np

from reachmpc.mission.scenario import Scenario
from reachmpc.vehicle.model import NX

#: ``|t - k T|`` a step time may be off the sampling grid, as a fraction of ``T``.
GRID_TOLERANCE = 1e-6


def sample_index(t, T: float) -> int:
    """Index ``k`` of the sampling instant ``k T`` that ``t`` is, within ``GRID_TOLERANCE * T``.

    Raises ``ValueError`` naming ``t`` and the nearest grid instants otherwise (the controllers
    plan over ``T``-long steps that start on the grid; a wall-clock caller passes the tick's
    nominal time, as :class:`reachmpc.bridge.clock.MissionClock` does).
    """
    try:
        t = float(t)
    except (TypeError, ValueError):
        raise ValueError(f"step time t must be a number of seconds, got {t!r}") from None
    if not math.isfinite(t):
        raise ValueError(f"step time t must be finite, got {t}")
    k = round(t / T)
    if abs(t - k * T) > GRID_TOLERANCE * T:
        raise ValueError(f"step time t = {t} s is not on the sampling grid k*T (T = {T} s): "
                         f"call step at t = {math.floor(t / T) * T:g} or {math.ceil(t / T) * T:g} s")
    if k < 0:
        raise ValueError(f"step time t = {t} s is before the mission start (t >= 0 s)")
    return int(k)


def as_state(state) -> np.ndarray:
    """``state`` as a float array ``(6,)`` ``[x, y, psi, u, v, r]``, or a ``ValueError`` saying why not."""
    try:
        x = np.array(state, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"state must be 6 numbers [x, y, psi, u, v, r], got {state!r}") from None
    if x.shape != (NX,):
        raise ValueError(f"state must be 6 numbers [x, y, psi, u, v, r], got shape {x.shape}")
    if not math.isfinite(sum(x.tolist())) and not np.isfinite(x).all():  # a finite sum: all finite
        raise ValueError(f"state must be finite, got {x}")
    return x


@dataclass(frozen=True)
class WaypointReference:
    """Legs between ``waypoints`` (NED metres) joined by arcs of ``turn_radius``, at ``speed``.

    Arc length ``s = speed * t``; ``t < 0`` runs back along the first leg and past the last
    waypoint the path goes on along the last leg's direction. At an interior waypoint turning by
    ``theta`` the arc starts ``turn_radius * tan(|theta| / 2)`` before it; a leg too short for its
    two arcs is refused.
    """

    waypoints: tuple
    speed: float = 1.0
    turn_radius: float = 20.0

    def __post_init__(self):
        w = np.asarray(self.waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 2 or len(w) < 2 or not np.all(np.isfinite(w)):
            raise ValueError("waypoints: need at least two finite (north, east) points in metres")
        if not (self.speed > 0 and self.turn_radius > 0):
            raise ValueError("speed and turn_radius must be > 0 (m/s, m)")
        if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) < 1e-9):
            raise ValueError("waypoints: two consecutive waypoints coincide; remove the duplicate")
        object.__setattr__(self, "waypoints", tuple(map(tuple, w)))

    @cached_property
    def pieces(self):
        """``(s0, kind, a, b, c)`` arrays: start arc length; kind 0 line (start ``a``, direction
        ``b``), 1 arc (centre ``a``, start angle ``b[0]``, sense ``b[1]``); ``c`` the length."""
        w = np.asarray(self.waypoints)
        d = np.diff(w, axis=0)
        L = np.linalg.norm(d, axis=1)
        u = d / L[:, None]
        rho = self.turn_radius
        cut = np.zeros(len(w))  # tangent length at each waypoint
        turn = np.zeros(len(w))
        for i in range(1, len(w) - 1):
            cr = u[i - 1, 0] * u[i, 1] - u[i - 1, 1] * u[i, 0]
            turn[i] = math.atan2(cr, float(u[i - 1] @ u[i]))
            if abs(abs(turn[i]) - math.pi) < 1e-9:
                raise ValueError(f"waypoints: the path reverses at waypoint {i}; add a waypoint beside it")
            cut[i] = rho * math.tan(abs(turn[i]) / 2)
        for i in range(len(L)):
            if cut[i] + cut[i + 1] > L[i] + 1e-9:
                raise ValueError(f"waypoints: leg {i} ({L[i]:.1f} m) is too short for turns of radius {rho} m; "
                                 "lower turn_radius or move the waypoints apart")
        rows, s = [], 0.0
        for i in range(len(L)):
            start = w[i] + cut[i] * u[i]
            length = L[i] - cut[i] - cut[i + 1]
            rows.append((s, 0, start, u[i], length))
            s += length
            if i + 1 < len(L) and turn[i + 1] != 0.0:
                sense = math.copysign(1.0, turn[i + 1])
                p0 = w[i + 1] - cut[i + 1] * u[i]
                normal = sense * np.array([-u[i, 1], u[i, 0]])  # towards the centre
                centre = p0 + rho * normal
                phi0 = math.atan2(p0[1] - centre[1], p0[0] - centre[0])
                arc = rho * abs(turn[i + 1])
                rows.append((s, 1, centre, np.array([phi0, sense]), arc))
                s += arc
        s0 = np.array([r[0] for r in rows])
        kind = np.array([r[1] for r in rows])
        a = np.array([r[2] for r in rows])
        b = np.array([r[3] for r in rows])
        c = np.array([r[4] for r in rows])
        return s0, kind, a, b, c

    @property
    def length(self) -> float:
        """Arc length from the first to the last waypoint, m (the path goes on beyond it)."""
        s0, _, _, _, c = self.pieces
        return float(s0[-1] + c[-1])

    def path(self, t):
        """``p, pdot, pddot`` at times ``t`` (any shape), NED metres."""
        t = np.asarray(t, dtype=float)
        s0, kind, a, b, c = self.pieces
        s = self.speed * t
        j = np.clip(np.searchsorted(s0, s, side="right") - 1, 0, len(s0) - 1)
        ds = s - s0[j]
        k, A, B = kind[j], a[j], b[j]
        U, rho = self.speed, self.turn_radius
        # lines
        p = A + ds[..., None] * B
        pd = U * B
        pdd = np.zeros_like(p)
        arc = k == 1
        if np.any(arc):
            sense = B[..., 1]
            phi = B[..., 0] + sense * ds / rho
            cs = np.stack([np.cos(phi), np.sin(phi)], -1)
            tang = sense[..., None] * np.stack([-np.sin(phi), np.cos(phi)], -1)
            m = arc[..., None]
            p = np.where(m, A + rho * cs, p)
            pd = np.where(m, U * tang, pd)
            pdd = np.where(m, -(U * U / rho) * cs, pdd)
        return p, pd, pdd


def lawnmower(origin=(0.0, 0.0), heading: float = 0.0, leg_length: float = 200.0, spacing: float = 50.0,
              legs: int = 4, speed: float = 1.0, turn_radius: float | None = None) -> WaypointReference:
    """A survey pattern: ``legs`` parallel legs of ``leg_length`` along ``heading`` (rad from north),
    ``spacing`` apart, alternating direction, first turn to starboard; U-turns of ``turn_radius``
    (default ``spacing / 2``, at most that)."""
    if legs < 1 or not (leg_length > 0 and spacing > 0):
        raise ValueError("lawnmower: need legs >= 1, leg_length > 0 m and spacing > 0 m")
    rho = spacing / 2 if turn_radius is None else float(turn_radius)
    if rho > spacing / 2 + 1e-12:
        raise ValueError(f"lawnmower: turn_radius {rho} m exceeds spacing / 2 = {spacing / 2} m")
    along = np.array([math.cos(heading), math.sin(heading)])
    cross = np.array([-along[1], along[0]])  # starboard of the heading in NED
    o = np.asarray(origin, float)
    pts = []
    for i in range(legs):
        a, b = (0.0, leg_length) if i % 2 == 0 else (leg_length, 0.0)
        pts += [o + a * along + i * spacing * cross, o + b * along + i * spacing * cross]
    return WaypointReference(tuple(map(tuple, pts)), speed, rho)


@dataclass(frozen=True)
class CallableReference:
    """Any path ``position(t) -> (..., 2)`` NED metres; ``velocity`` / ``acceleration`` likewise,
    else central differences with step ``h`` s. ``speed`` is the nominal along-path speed (m/s),
    what a reach-set table is built for (``reference.speed``)."""

    position: object
    velocity: object = None
    acceleration: object = None
    speed: float = 1.0
    h: float = 1e-2

    def __post_init__(self):
        if not callable(self.position):
            raise ValueError("position must be a callable t -> (north, east)")

    def _eval(self, f, t):
        out = np.asarray(f(t), dtype=float)
        if out.shape != t.shape + (2,):
            out = np.array([np.asarray(f(float(tt)), dtype=float) for tt in t.ravel()]).reshape(t.shape + (2,))
        return out

    def path(self, t):
        t = np.asarray(t, dtype=float)
        h = self.h
        p = self._eval(self.position, t)
        if self.velocity is not None:
            pd = self._eval(self.velocity, t)
        else:
            pd = (self._eval(self.position, t + h) - self._eval(self.position, t - h)) / (2 * h)
        if self.acceleration is not None:
            pdd = self._eval(self.acceleration, t)
        elif self.velocity is not None:
            pdd = (self._eval(self.velocity, t + h) - self._eval(self.velocity, t - h)) / (2 * h)
        else:
            pdd = (self._eval(self.position, t + h) - 2 * p + self._eval(self.position, t - h)) / (h * h)
        return p, pd, pdd


@dataclass(frozen=True)
class PathScenario(Scenario):
    """A :class:`Scenario` whose reference is ``path`` (any object with ``path(t)``) instead of
    its ``[reference]`` section; everything else (vehicle, formation, cost, horizon) as usual."""

    path: object = None

    @cached_property
    def ref(self):
        return self.reference.build() if self.path is None else self.path


def with_path(scenario: Scenario, path, **changes) -> PathScenario:
    """``scenario`` with its reference replaced by ``path`` (and top-level ``changes``).

    ``reference.speed`` becomes the path's ``speed`` where it has one, so a reach-set table's
    speed check compares like with like.
    """
    if not hasattr(path, "path") or not callable(path.path):
        raise ValueError("path must have a method path(t) -> (p, pdot, pddot), e.g. WaypointReference")
    data = {f.name: getattr(scenario, f.name) for f in fields(Scenario)}
    speed = getattr(path, "speed", None)
    if speed is not None:
        data["reference"] = replace(scenario.reference, speed=float(speed))
    data.update(changes)
    return PathScenario(**data, path=path)
