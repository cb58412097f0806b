"""Geometry of the obstacle local value update (seed sec. 2.4; docs/local_update.md).

Obstacle checks (:func:`check_obstacle`), the signed distance of points to a grown obstacle
(:func:`signed_distance`, the state constraint's penetration depth), and the formation slot's pose
along the mission (:func:`scenario_slot_pose`, :func:`sample_poses`), the obstacle's footprint
swept through the slot frame (:func:`swept_footprint`) and the update window of the table grid
(:func:`update_window`, :func:`subgrid`, :func:`layer_mask`). The world <-> slot transforms
are :mod:`reachmpc.vehicle.frames`.
"""

from __future__ import annotations

from typing import Callable

import math

import numpy as np
import shapely
import shapely.affinity

from reachmpc import hjb

__all__ = ["check_obstacle", "layer_mask", "sample_poses", "scenario_slot_pose", "signed_distance", "subgrid",
           "swept_footprint", "update_window"]


def check_obstacle(obstacle) -> shapely.Geometry:
    if not isinstance(obstacle, (shapely.Polygon, shapely.MultiPolygon)):
        raise ValueError(f"obstacle: expected a shapely Polygon or MultiPolygon (grown by the safety radius), "
                         f"got {type(obstacle).__name__}")
    if obstacle.is_empty or not obstacle.area > 0:
        raise ValueError("obstacle: empty polygon (no area); pass the obstacle grown by its safety radius, "
                         "e.g. Obstacle.grown")
    if not obstacle.is_valid:
        raise ValueError(f"obstacle: invalid polygon ({shapely.is_valid_reason(obstacle)}); "
                         "fix it with shapely.make_valid")
    xy = np.asarray(shapely.get_coordinates(obstacle))
    if not np.all(np.isfinite(xy)):
        raise ValueError("obstacle: has non-finite vertices")
    return obstacle


def _segments(poly) -> tuple[np.ndarray, np.ndarray]:
    """Start and end points ``(E, 2)`` of every edge of every ring of ``poly``."""
    A, B = [], []
    for ring in shapely.get_rings(poly):
        c = np.asarray(ring.coords, dtype=np.float64)[:, :2]
        A.append(c[:-1])
        B.append(c[1:])
    return np.concatenate(A), np.concatenate(B)


def signed_distance(poly, xy, far: float = 1.0, block: int = 1 << 15) -> np.ndarray:
    """Signed distance of the points ``xy`` (``(..., 2)``) to ``poly``: ``< 0`` inside.

    Exact within ``far`` metres of the polygon's bounding box; farther out it returns the distance
    to the bounding box, a lower bound (< true distance) that is still positive (the constraint
    only needs the sign and the depth inside).
    """
    xy = np.asarray(xy, dtype=np.float64)
    pts = xy.reshape(-1, 2)
    x0, y0, x1, y1 = poly.bounds
    bx = np.maximum(np.maximum(x0 - pts[:, 0], pts[:, 0] - x1), 0.0)
    by = np.maximum(np.maximum(y0 - pts[:, 1], pts[:, 1] - y1), 0.0)
    out = np.hypot(bx, by)
    near = np.flatnonzero(out <= far)
    if near.size:
        A, B = _segments(poly)
        AB = B - A
        L2 = np.maximum(np.sum(AB * AB, -1), 1e-300)
        for s in range(0, near.size, block):
            idx = near[s:s + block]
            P = pts[idx]
            AP = P[:, None, :] - A[None]
            u = np.clip(np.sum(AP * AB[None], -1) / L2[None], 0.0, 1.0)
            D = AP - u[..., None] * AB[None]
            d = np.sqrt(np.min(np.sum(D * D, -1), axis=1))
            inside = shapely.contains_xy(poly, P[:, 0], P[:, 1])
            out[idx] = np.where(inside, -d, d)
    return out.reshape(xy.shape[:-1])


def scenario_slot_pose(scenario, vehicle: int = 0) -> Callable:
    """``tau -> (p_s, psi_s)`` of vehicle ``vehicle``'s formation slot (vectorised over ``tau``)."""
    if not 0 <= vehicle < scenario.n:
        raise ValueError(f"vehicle: must be in 0..{scenario.n - 1}, got {vehicle}")

    def pose(t):
        xs, _ = scenario.reference_states(np.asarray(t, dtype=float))
        x = xs[..., vehicle, :]
        return x[..., :2], x[..., 2]

    return pose


def sample_poses(slot_pose, taus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slot positions ``(S, 2)`` and headings ``(S,)`` at ``taus``; tries one vectorised call."""
    S = taus.size
    try:
        p, psi = slot_pose(taus)
        p, psi = np.asarray(p, np.float64), np.asarray(psi, np.float64)
        if p.shape != (S, 2) or psi.shape != (S,):
            raise TypeError
    except Exception:  # a scalar-only callable
        out = [slot_pose(float(t)) for t in taus]
        p = np.array([np.asarray(o[0], np.float64).reshape(2) for o in out])
        psi = np.array([float(np.asarray(o[1]).reshape(())) for o in out])
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(psi))):
        raise ValueError("slot_pose: returned non-finite positions or headings")
    return p, psi


def swept_footprint(obstacle, p: np.ndarray, psi: np.ndarray):
    """The world obstacle mapped into the slot frames ``(p (S, 2), psi (S,))`` and swept: the union
    of the convex hulls of consecutive mapped copies (a shapely geometry)."""
    polys = []
    for pk, sk in zip(p, psi):
        c, s = math.cos(sk), math.sin(sk)
        polys.append(shapely.affinity.affine_transform(obstacle, [c, s, -s, c, -(c * pk[0] + s * pk[1]),
                                                                  s * pk[0] - c * pk[1]]))
    hulls = [shapely.convex_hull(shapely.union(a, b)) for a, b in zip(polys[:-1], polys[1:])] or polys
    return shapely.union_all(hulls)


# ----------------------------------------------------------------------------- update window
def update_window(grid: hjb.Grid, sub_shape, sub_fraction) -> tuple:
    """Centred index window (slices) of ``grid``: all of a periodic axis, ``m`` nodes about the
    node nearest 0 (shifted to stay inside the grid) on the others."""
    nd = grid.ndim
    if sub_shape is not None:
        sub_shape = list(sub_shape)
        if len(sub_shape) != nd:
            raise ValueError(f"sub_shape: give {nd} entries (None = whole axis), got {len(sub_shape)}")
    out = []
    for a, (n, per, c) in enumerate(zip(grid.shape, grid.periodic, grid.coordinate_vectors)):
        if per:
            if sub_shape is not None and sub_shape[a] not in (None, n):
                raise ValueError(f"sub_shape: axis {a} is periodic; it is kept whole ({n} nodes), got {sub_shape[a]}")
            out.append(slice(0, n))
            continue
        if sub_shape is not None:
            m = n if sub_shape[a] is None else int(sub_shape[a])
        else:
            m = int(round(sub_fraction * n)) if a < 2 else n  # velocity axes (full6): whole
            m += (m % 2 == 0) and m < n  # odd: symmetric about the centre node
        if not 3 <= m <= n:
            raise ValueError(f"sub_shape: axis {a} needs 3..{n} nodes, got {m}")
        centre = int(np.argmin(np.abs(c)))
        i0 = min(max(centre - m // 2, 0), n - m)
        out.append(slice(i0, i0 + m))
    return tuple(out)


def subgrid(grid: hjb.Grid, window) -> hjb.Grid:
    cv = grid.coordinate_vectors
    lo, hi, shape = [], [], []
    for c, w, per, a_lo, a_hi in zip(cv, window, grid.periodic, grid.lo, grid.hi):
        if per:
            lo.append(a_lo), hi.append(a_hi), shape.append(len(c))
        else:
            lo.append(c[w.start]), hi.append(c[w.stop - 1]), shape.append(w.stop - w.start)
    return hjb.Grid.from_bounds(lo, hi, shape, periodic=[i for i, p in enumerate(grid.periodic) if p],
                                boundary=list(grid.boundary))


def layer_mask(shape, periodic, layer: int) -> np.ndarray:
    m = np.zeros(shape, bool)
    for a, (n, per) in enumerate(zip(shape, periodic)):
        if per or layer == 0:
            continue
        idx = [slice(None)] * len(shape)
        idx[a] = slice(0, layer)
        m[tuple(idx)] = True
        idx[a] = slice(n - layer, n)
        m[tuple(idx)] = True
    return m
