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

import numba
import numpy as np

# cell3, flow_steps and neg_polygon_distance live with the step's kernel (numba's cache does not
# follow calls into other modules: the step calls them, and neg_polygon_distance reads the
# kernel's even-odd test); re-exported here, their documented home
from reachmpc.reachset.kernels import cell3, flow_steps, neg_polygon_distance  # noqa: F401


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
