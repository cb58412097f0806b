"""Compiled pieces of the online reach-set step around :func:`reachmpc.reachset.kernels.fused_costs`
(issue 10 item 2: no NumPy path in the step, no per-step allocation).

* :func:`cell3` / :func:`flow_steps`: the reach-table flow map (endpoint of one candidate from a
  full state, blended over the initial-velocity cells, rotated and translated, seed sec. 2.4), run
  for a neighbour's prediction; the same arithmetic as
  :func:`reachmpc.reachset.kernels.cell_weights` + :func:`reachmpc.reachset.kernels.blend_cells` +
  :func:`reachmpc.vehicle.frames.body_to_world`.
* :func:`pack_obstacles`: grown obstacles as flat vertex rings for
  :func:`reachmpc.reachset.kernels.reject_inside`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# cell3 and flow_steps live with the step's kernel (numba's cache does not follow calls into
# other modules: the step calls both); re-exported here, their documented home
from reachmpc.reachset.kernels import cell3, flow_steps  # noqa: F401


@numba.njit(cache=True)
def nearest_control(controls, plan):
    """Index of the candidate whose control sequence (``controls`` (K, S, 2)) is nearest to the
    first ``S`` entries of ``plan`` in the squared Euclidean norm (first of ties, as ``np.argmin``)."""
    best, kb = np.inf, 0
    for k in range(controls.shape[0]):
        d = 0.0
        for s in range(controls.shape[1]):
            for c in range(2):
                q = controls[k, s, c] - plan[s, c]
                d += q * q
        if d < best:
            best, kb = d, k
    return kb


#: No obstacle: the packed form of an empty obstacle list (see :func:`pack_obstacles`).
def no_obstacles():
    return (np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)))


def pack_obstacles(polygons) -> tuple:
    """Shapely polygons as ``(xy (V, 2), ring_ptr (R + 1,), ring_poly (R,), bbox (P, 4))``: every
    ring (exterior and holes, closed) of polygon ``p`` is ``xy[ring_ptr[r]:ring_ptr[r + 1]]`` with
    ``ring_poly[r] = p``; ``bbox`` rows are ``(minx, miny, maxx, maxy)``. A MultiPolygon's parts
    count as one obstacle."""
    xy, ptr, owner, boxes = [], [0], [], []
    for p, poly in enumerate(polygons):
        parts = getattr(poly, "geoms", [poly])
        for part in parts:
            for ring in [part.exterior, *part.interiors]:
                c = np.asarray(ring.coords, float)[:, :2]
                xy.append(c)
                ptr.append(ptr[-1] + len(c))
                owner.append(p)
        boxes.append(poly.bounds)
    if not xy:
        return no_obstacles()
    return (np.ascontiguousarray(np.concatenate(xy)), np.asarray(ptr, np.int64), np.asarray(owner, np.int64),
            np.asarray(boxes, float).reshape(-1, 4))


@numba.njit(cache=True)
def _point_segment(px, py, ax, ay, bx, by):
    """Distance from ``(px, py)`` to the segment ``A B``: GEOS's ``Distance::pointToSegment``
    formula (projection factor ``r``; the end points' distances outside ``[0, 1]``)."""
    if ax == bx and ay == by:
        return math.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay))
    len2 = (bx - ax) * (bx - ax) + (by - ay) * (by - ay)
    r = ((px - ax) * (bx - ax) + (py - ay) * (by - ay)) / len2
    if r <= 0.0:
        return math.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay))
    if r >= 1.0:
        return math.sqrt((px - bx) * (px - bx) + (py - by) * (py - by))
    s = ((ay - py) * (bx - ax) - (ax - px) * (by - ay)) / len2
    return abs(s) * math.sqrt(len2)


@numba.njit(cache=True)
def neg_polygon_distance(packed, world, out):
    """``out[k] = -shapely.distance(polygon, Point(world[k, :2]))`` for the first polygon of
    ``packed`` (:func:`pack_obstacles`): 0 inside it (even-odd over its rings, boundary included),
    else the least distance to an edge of any ring. The boxed-in rule of the reach-set step
    (the candidate that ends farthest out), without creating a shapely point per candidate
    (issue 10: 812 points and the collections they triggered were the slow steps with an
    obstacle in view)."""
    xy, ptr, owner, box = packed
    for k in range(world.shape[0]):
        x, y = world[k, 0], world[k, 1]
        inside = False
        d = np.inf
        for r in range(owner.shape[0]):
            if owner[r] != 0:
                continue
            for i in range(ptr[r], ptr[r + 1] - 1):
                x0, y0, x1, y1 = xy[i, 0], xy[i, 1], xy[i + 1, 0], xy[i + 1, 1]
                if (y0 > y) != (y1 > y):
                    if x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
                        inside = not inside
                q = _point_segment(x, y, x0, y0, x1, y1)
                if q < d:
                    d = q
        out[k] = -0.0 if inside or d == 0.0 else -d
    return out
