"""Reference trajectories and formation slots.

A reference is a planar path ``p(t)`` with analytic first and second derivatives. Vehicle ``i``
tracks its *formation slot* ``p_i(t) = p(t) + R(psi(t)) o_i``, where ``o_i = (along, cross)`` is
its offset in the path frame and ``psi(t)`` the path heading. :func:`slot_states` turns a slot into
the full reference state ``[x, y, psi, u, 0, r]`` of (2.1) and a feed-forward input ``tau_ref``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from reachmpc.vehicle.frames import angle_difference, rot
from reachmpc.vehicle.model import VehicleParams


@dataclass(frozen=True)
class SineReference:
    """The seed's sine-wave reference (section 2.3, Results), travelled at a nominal speed.

    ``p(t) = origin + R(heading) [U t, A sin(2 pi U t / wavelength)]``: the along-track speed is
    exactly ``U`` (the seed's nominal 1 m/s), the ground speed varies between ``U`` and
    ``U sqrt(1 + (2 pi A / wavelength)^2)``. Defaults A = 20 m, wavelength = 200 m give a peak
    path curvature of 0.0197 1/m (turn radius 51 m) and a peak yaw rate of 0.02 rad/s.
    """

    speed: float = 1.0
    amplitude: float = 20.0
    wavelength: float = 200.0
    heading: float = 0.0
    origin: tuple = (0.0, 0.0)

    def path(self, t):
        """Return ``p, pdot, pddot`` (each ``t.shape + (2,)``) in NED metres."""
        t = np.asarray(t, dtype=float)
        U, A, k = self.speed, self.amplitude, 2.0 * math.pi / self.wavelength
        ph = k * U * t
        local = np.stack([U * t, A * np.sin(ph)], -1)
        dlocal = np.stack([np.full_like(t, U), A * k * U * np.cos(ph)], -1)
        ddlocal = np.stack([np.zeros_like(t), -A * (k * U) ** 2 * np.sin(ph)], -1)
        R = rot(np.asarray(self.heading, dtype=float))
        o = np.asarray(self.origin, dtype=float)
        return o + local @ R.T, dlocal @ R.T, ddlocal @ R.T


@dataclass(frozen=True)
class LineReference:
    """A straight line at constant speed: ``p(t) = origin + U t (cos heading, sin heading)``."""

    speed: float = 1.0
    heading: float = 0.0
    origin: tuple = (0.0, 0.0)

    def path(self, t):
        t = np.asarray(t, dtype=float)
        d = np.array([math.cos(self.heading), math.sin(self.heading)])
        o = np.asarray(self.origin, dtype=float)
        return o + self.speed * t[..., None] * d, np.broadcast_to(self.speed * d, t.shape + (2,)), np.zeros(t.shape + (2,))


def path_heading(pdot, pddot):
    """Heading ``psi = atan2(pdot_y, pdot_x)`` and its rate ``(pdot x pddot) / |pdot|^2``."""
    psi = np.arctan2(pdot[..., 1], pdot[..., 0])
    rate = (pdot[..., 0] * pddot[..., 1] - pdot[..., 1] * pddot[..., 0]) / np.sum(pdot**2, -1)
    return psi, rate


def slot_path(reference, offset, t):
    """Slot position and velocity: ``p + R(psi) o`` and ``pdot + psi_dot S R(psi) o``."""
    p, pd, pdd = reference.path(t)
    psi, rate = path_heading(pd, pdd)
    Ro = rot(psi) @ np.asarray(offset, dtype=float)
    SRo = np.stack([-Ro[..., 1], Ro[..., 0]], -1)
    return p + Ro, pd + rate[..., None] * SRo, psi, rate


def slot_states(reference, offset, t, params: VehicleParams, eps: float = 1e-3):
    """Reference state ``[x, y, psi, u, 0, r]`` and feed-forward ``tau_ref`` of one slot at ``t``.

    ``u`` is the slot's ground speed, ``psi`` the direction of its velocity and ``r`` its rate
    (central difference with step ``eps`` s). ``tau_ref`` inverts the surge and yaw rows of (2.1)
    with ``v = 0``: ``tau_u = m11 udot - X_u u - X_uu |u| u``, ``tau_r = m33 rdot - N_r r -
    N_rr |r| r`` (the sway coupling is left to feedback); it is the point about which the
    control effort of (2.2)/(2.3) is measured.
    """
    t = np.asarray(t, dtype=float)

    def kin(tt):
        pos, vel, _, _ = slot_path(reference, offset, tt)
        return pos, np.arctan2(vel[..., 1], vel[..., 0]), np.linalg.norm(vel, axis=-1)

    pos, psi, u = kin(t)
    _, psi_p, u_p = kin(t + eps)
    _, psi_m, u_m = kin(t - eps)
    r = angle_difference(psi_p, psi_m) / (2 * eps)
    udot = (u_p - u_m) / (2 * eps)
    _, psi_pp, _ = kin(t + 2 * eps)
    _, psi_mm, _ = kin(t - 2 * eps)
    rdot = (angle_difference(psi_pp, psi) - angle_difference(psi, psi_mm)) / (4 * eps**2)
    x = np.stack([pos[..., 0], pos[..., 1], psi, u, np.zeros_like(u), r], -1)
    p = params
    tau = np.stack(
        [
            p.m11 * udot - p.X_u * u - p.X_uu * np.abs(u) * u,
            p.m33 * rdot - p.N_r * r - p.N_rr * np.abs(r) * r,
        ],
        -1,
    )
    return x, tau


@dataclass(frozen=True)
class Formation:
    """Formation graph of section 2.3: slot offsets, edges ``(i, j)`` and weights ``L^ij``.

    The formation term of (2.3) is ``|| D^ij (y_i - y_j) - d^ij ||^2_{L^ij}`` with ``D^ij``
    selecting the planar position from the output ``y = (x, y, psi)`` and
    ``d^ij(t) = R(psi_path(t)) (o_i - o_j)``: the desired relative position, rotated with the
    path so the pattern turns with the reference.
    """

    offsets: tuple  # ((along, cross), ...) metres, one per vehicle
    edges: tuple  # ((i, j), ...)
    weight: tuple = (1.0, 1.0)  # diagonal of L^ij on (x, y)

    @property
    def n(self) -> int:
        return len(self.offsets)

    def neighbours(self, i: int) -> list[int]:
        """Vehicles linked to ``i`` in the (undirected) formation graph, G(i) of (2.3)."""
        out = [j for (a, j) in self.edges if a == i] + [a for (a, j) in self.edges if j == i]
        return sorted(set(out))

    def desired_offset(self, reference, i: int, j: int, t):
        """``d^ij(t)``: desired ``p_i - p_j`` in NED at times ``t``."""
        _, pd, pdd = reference.path(t)
        psi, _ = path_heading(pd, pdd)
        return rot(psi) @ (np.asarray(self.offsets[i], float) - np.asarray(self.offsets[j], float))

    @staticmethod
    def side_by_side(spacing: float = 10.0) -> "Formation":
        """Two vehicles abreast, ``spacing`` metres apart (the seed's Table 2.1 pair)."""
        h = spacing / 2.0
        return Formation(offsets=((0.0, -h), (0.0, h)), edges=((0, 1),))

    @staticmethod
    def triangle(side: float = 10.0) -> "Formation":
        """Three vehicles in an equilateral triangle, leader ahead (the seed's Fig. 2.3 left)."""
        h = side * math.sqrt(3.0) / 2.0
        return Formation(
            offsets=((2 * h / 3, 0.0), (-h / 3, -side / 2), (-h / 3, side / 2)),
            edges=((0, 1), (0, 2), (1, 2)),
        )

    @staticmethod
    def line_abreast(n: int, spacing: float = 10.0, neighbours: int = 1) -> "Formation":
        """``n`` vehicles abreast; each linked to the next ``neighbours`` ones (fixed degree)."""
        if n < 1:
            raise ValueError("formation needs at least one vehicle (n >= 1)")
        offs = tuple((0.0, spacing * (k - (n - 1) / 2.0)) for k in range(n))
        edges = tuple((i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + neighbours)))
        return Formation(offsets=offs, edges=edges)
