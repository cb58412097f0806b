"""Obstacle polygons as linear half-plane constraints for the LQ MPC (seed sec. 2.3: "state
constraints preclude collisions with obstacles", given "by linear inequalities").

A polygon grown by ``safety_radius + margin`` is replaced by its convex hull, stored as outward
edge normals ``n_e`` and offsets ``b_e`` (the hull is ``{p : n_e . p <= b_e for all e}``). For a
predicted position ``p`` the constraint is one separating half-plane ``n . p >= b`` taken from a
hull edge. Using the edge of *largest* signed distance (the nearest face) would, for a vehicle
heading straight at a flat face, give a wall across its path and stop it there, a local
minimum the linear MPC never leaves. So the vehicle first picks a *passing side*
``sigma`` (+1 starboard, -1 port of the path direction) and only edges whose normal points to that
side (``sigma n . nu > cos(45 deg)``, ``nu`` the starboard normal of the path) are candidates; of
those the one of largest signed distance is used. In front of the obstacle that is a corner
facet slanted towards the chosen side, alongside it the side face, behind it a slanted rear
facet: the half-planes slide the vehicle around the obstacle and let it back in behind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry.polygon import orient

#: An edge is a candidate for passing side ``sigma`` when ``sigma n . nu`` exceeds this: its
#: normal is within 45 deg of the side direction, so a vehicle held by a front facet slides
#: along a 45 deg slope, not an almost flat wall on which the lateral tracking cost can hold it.
SIDE_COS = math.cos(math.radians(45.0))


@dataclass(frozen=True)
class HalfPlaneObstacle:
    """Convex hull of a grown obstacle polygon as ``n_e . p <= b_e`` (outward normals)."""

    normals: np.ndarray  # (E, 2)
    offsets: np.ndarray  # (E,)
    vertices: np.ndarray  # (E, 2)
    centroid: np.ndarray  # (2,)
    appear_time: float

    @classmethod
    def from_polygon(cls, polygon: shapely.Polygon, grow: float, appear_time: float = 0.0,
                     quad_segs: int = 8) -> "HalfPlaneObstacle":
        """Grow ``polygon`` by ``grow`` metres, take the convex hull, store its edges."""
        if not isinstance(polygon, shapely.Polygon) or polygon.is_empty or polygon.area <= 0:
            raise ValueError("obstacle must be a non-empty shapely Polygon with area > 0")
        if not grow >= 0:
            raise ValueError(f"grow must be >= 0 m, got {grow!r}")
        grown = polygon.buffer(grow, quad_segs=quad_segs) if grow > 0 else polygon
        hull = orient(grown.convex_hull, sign=1.0)
        v = np.asarray(hull.exterior.coords)[:-1]
        d = np.roll(v, -1, axis=0) - v
        keep = np.hypot(d[:, 0], d[:, 1]) > 1e-9
        v, d = v[keep], d[keep]
        n = np.stack([d[:, 1], -d[:, 0]], -1) / np.hypot(d[:, 0], d[:, 1])[:, None]
        c = np.asarray(hull.centroid.coords[0])
        flip = np.einsum("ij,ij->i", n, c - v) > 0  # make every normal point outwards
        n[flip] *= -1.0
        return cls(n, np.einsum("ij,ij->i", n, v), v, c, float(appear_time))

    def cross_track(self, point, nu) -> float:
        """Signed offset of ``point`` from the centroid along the starboard normal ``nu``."""
        return float(np.dot(np.asarray(point) - self.centroid, nu))

    def half_width(self, nu) -> float:
        """Largest extent of the hull from its centroid along ``nu`` (either side)."""
        return float(np.max(np.abs((self.vertices - self.centroid) @ np.asarray(nu))))

    def halfplanes(self, points, nus, sigma: int):
        """One separating half-plane ``n_k . p >= b_k`` per predicted point.

        ``points`` (K, 2) predicted positions, ``nus`` (K, 2) starboard path normals, ``sigma``
        the passing side. Returns ``n`` (K, 2) and ``b`` (K,) with ``b = n . q`` for a point
        ``q`` on the hull's supporting line (``n . p - b`` is the signed clearance of ``p``).
        """
        points, nus = np.asarray(points, float), np.asarray(nus, float)
        dist = points @ self.normals.T - self.offsets  # (K, E) signed distance to each edge line
        allowed = sigma * (nus @ self.normals.T) > SIDE_COS
        dist = np.where(allowed, dist, -np.inf)
        e = np.argmax(dist, axis=1)
        return self.normals[e], self.offsets[e]


def starboard_normal(psi):
    """Unit normal to starboard of heading ``psi`` (NED: x north, y east): ``(-sin, cos)``."""
    psi = np.asarray(psi, float)
    return np.stack([-np.sin(psi), np.cos(psi)], -1)
