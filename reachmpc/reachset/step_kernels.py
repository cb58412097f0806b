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


#: Cells per axis of an obstacle's classification raster (:func:`pack_obstacles`): 64 x 64 cells
#: over its bounding box.
RASTER_CELLS = 64

#: Packed obstacles kept per process, keyed by the polygons' WKB: every vehicle that sees the same
#: obstacle reuses one packing (the raster is built once).
_PACKED: dict = {}
_PACKED_MAX = 32


#: No obstacle: the packed form of an empty obstacle list (see :func:`pack_obstacles`).
def no_obstacles():
    return (np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)),
            np.zeros((0, 6)), np.zeros(1, np.int64), np.zeros(0, np.int32), np.zeros((0, 3)),
            np.zeros(1, np.int64), np.zeros((0, 4)))


def _raster(poly, edges: np.ndarray, bounds, n: int = RASTER_CELLS) -> tuple:
    """Classification raster of ``poly`` (edges ``(m, 4)``: ``x0, y0, x1, y1`` of every ring's
    segments) over ``bounds``: ``grid = (x0, y0, n / w, n / h, n, n)`` and ``n * n`` cell codes,
    row-major in y: -1 outside, -2 inside (no edge comes within ``eps`` of the cell: its centre
    decides for all of it), -3 the even-odd test over every edge (a cell so crowded with edges
    that none of four reference points is clear of them), else ``b >= 0``, a boundary cell with
    reference point ``ref[b] = (x, y, inside)`` and the edges that may cross it,
    ``edges[eptr[b]:eptr[b + 1]]`` (the returned edge list).
    A point in cell ``b`` is inside iff ``ref[b]``'s status flips an odd number of times along
    the segment from ``ref[b]`` to it (every edge that crosses that segment meets the cell, so
    it is in the cell's list): one or two edges to test instead of all of them. The edges are cut
    into pieces of at most half a cell, and each piece's box grown by ``eps`` (1e-9 of the box's
    size) marks its cells, so a cell counted free of edges is free of them beyond the rounding of
    a point's cell index. Reference points sit at a fixed irregular offset in the cell, the next
    of four offsets where one lies within ``100 eps`` of the cell's edges."""
    import shapely

    x0, y0, x1, y1 = bounds
    w, h = x1 - x0, y1 - y0
    empty = (np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros(1, np.int64), np.zeros((0, 4)))
    if not (w > 0 and h > 0) or len(edges) == 0:
        return (np.array([x0, y0, 0.0, 0.0, 0.0, 0.0]),) + empty
    hx, hy = w / n, h / n
    eps = max(1e-9 * max(w, h), 1e-12)
    ax, ay, bx, by = edges.T
    k = np.ceil(2.0 * np.maximum(np.abs(bx - ax) / hx, np.abs(by - ay) / hy)).astype(np.int64) + 1
    e = np.repeat(np.arange(len(edges)), k)  # the pieces, k[e] of edge e, vectorised over all edges
    j = np.arange(e.size) - np.repeat(np.cumsum(k) - k, k)
    ta, tb = j / k[e], (j + 1) / k[e]
    pax, pbx = ax[e] + (bx - ax)[e] * ta, ax[e] + (bx - ax)[e] * tb
    pay, pby = ay[e] + (by - ay)[e] * ta, ay[e] + (by - ay)[e] * tb
    lox = np.floor((np.minimum(pax, pbx) - eps - x0) / hx).astype(np.int64)
    hix = np.floor((np.maximum(pax, pbx) + eps - x0) / hx).astype(np.int64)
    loy = np.floor((np.minimum(pay, pby) - eps - y0) / hy).astype(np.int64)
    hiy = np.floor((np.maximum(pay, pby) + eps - y0) / hy).astype(np.int64)
    pairs = []
    for dxi in range(3):  # a piece of half a cell (plus eps) spans at most two cells an axis
        for dyi in range(3):
            ix, iy = lox + dxi, loy + dyi
            ok = (ix <= hix) & (iy <= hiy) & (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
            pairs.append(np.stack([iy[ok] * n + ix[ok], e[ok]], 1))
    pairs = np.unique(np.concatenate(pairs), axis=0)  # sorted by cell, then edge
    bcell = np.unique(pairs[:, 0])
    cx = x0 + hx * (np.arange(n * n) % n + 0.5)
    cy = y0 + hy * (np.arange(n * n) // n + 0.5)
    code = np.where(shapely.contains_xy(poly, cx, cy), -2, -1).astype(np.int32)
    code[bcell] = np.arange(len(bcell))
    eptr = np.searchsorted(pairs[:, 0], np.append(bcell, n * n)).astype(np.int64)
    # reference points: the first offset that lies 100 eps clear of the cell's edges (vectorised
    # over the cells: the distance of each (cell, edge) pair, least per cell)
    ix, iy = bcell % n, bcell // n
    rx, ry = x0 + hx * (ix + 0.5), y0 + hy * (iy + 0.5)
    todo = np.ones(len(bcell), bool)
    ecell = np.repeat(np.arange(len(bcell)), np.diff(eptr))
    es = edges[pairs[:, 1]]
    for fx, fy in ((0.5371, 0.4629), (0.2713, 0.7187), (0.7919, 0.2281), (0.3299, 0.3101)):
        qx, qy = x0 + hx * (ix + fx), y0 + hy * (iy + fy)
        d = np.full(len(bcell), np.inf)
        np.minimum.at(d, ecell, _segment_distances(qx[ecell], qy[ecell], es))
        ok = todo & (d > 100.0 * eps)
        rx[ok], ry[ok] = qx[ok], qy[ok]
        todo &= ~ok
        if not todo.any():
            break
    code[bcell[todo]] = -3  # a cell crowded with edges (no offset clear of them): the even-odd test
    ref = np.column_stack([rx, ry, shapely.contains_xy(poly, rx, ry).astype(float)])
    return (np.array([x0, y0, n / w, n / h, float(n), float(n)]), code, ref, eptr, np.ascontiguousarray(es))


def _segment_distances(x, y, es) -> np.ndarray:
    """Distance from each point ``(x[i], y[i])`` to the segment ``es[i]`` (``x0, y0, x1, y1``)."""
    ax, ay, bx, by = es.T
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = np.clip(((x - ax) * dx + (y - ay) * dy) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    return np.hypot(ax + t * dx - x, ay + t * dy - y)


def pack_obstacles(polygons, raster: bool = True) -> tuple:
    """Shapely polygons as the tuple :func:`reachmpc.reachset.kernels.reject_inside` reads:
    ``xy (V, 2), ring_ptr (R + 1,), ring_poly (R,), bbox (P, 4)``: every ring (exterior and holes,
    closed) of polygon ``p`` is ``xy[ring_ptr[r]:ring_ptr[r + 1]]`` with ``ring_poly[r] = p``;
    ``bbox`` rows are ``(minx, miny, maxx, maxy)``; then each polygon's classification raster
    (:func:`_raster`): ``grid (P, 6)``, ``cell_ptr (P + 1,)`` and ``cells (C,)`` int32 (polygon ``p``'s
    codes ``cells[cell_ptr[p]:cell_ptr[p + 1]]``, its boundary cells' indices global), the
    boundary cells' ``ref (B, 3)``, ``edge_ptr (B + 1,)`` and ``edges (E, 4)``. Issue 10: with a
    grown box in view the even-odd test over every edge was most of a pass's extra time; a
    vehicle skimming the grown boundary has most of its candidates in boundary cells, where the
    crossing test reads one or two edges. A MultiPolygon's parts count as one obstacle. Kept
    per process (the same obstacles: the same arrays). ``raster=False``: no rasters (every grid
    empty, so a point in a box takes the even-odd test), for a caller that only measures
    distances (:func:`reachmpc.reachset.kernels.neg_polygon_distance`); the same types."""
    polygons = list(polygons)
    key = (raster,) + tuple(poly.wkb for poly in polygons)
    if key in _PACKED:
        return _PACKED[key]
    xy, ptr, owner, boxes, grids, cptr, cells, refs, eptr, edges = [], [0], [], [], [], [0], [], [], [0], []
    nb = 0
    for p, poly in enumerate(polygons):
        parts = getattr(poly, "geoms", [poly])
        pe = []
        for part in parts:
            for ring in [part.exterior, *part.interiors]:
                c = np.asarray(ring.coords, float)[:, :2]
                xy.append(c)
                ptr.append(ptr[-1] + len(c))
                owner.append(p)
                pe.append(np.column_stack([c[:-1], c[1:]]))
        boxes.append(poly.bounds)
        g, code, ref, ep, es = _raster(poly, np.concatenate(pe) if pe and raster else np.zeros((0, 4)), poly.bounds)
        grids.append(g)
        cells.append(np.where(code >= 0, code + nb, code))
        cptr.append(cptr[-1] + code.size)
        refs.append(ref)
        eptr.extend((ep[1:] + eptr[-1]).tolist())
        edges.append(es)
        nb += len(ref)
    if not xy:
        return no_obstacles()
    out = (np.ascontiguousarray(np.concatenate(xy)), np.asarray(ptr, np.int64), np.asarray(owner, np.int64),
           np.asarray(boxes, float).reshape(-1, 4), np.asarray(grids, float).reshape(-1, 6),
           np.asarray(cptr, np.int64), np.concatenate(cells).astype(np.int32),
           np.concatenate(refs).reshape(-1, 3), np.asarray(eptr, np.int64), np.concatenate(edges).reshape(-1, 4))
    if len(_PACKED) >= _PACKED_MAX:
        _PACKED.pop(next(iter(_PACKED)))
    _PACKED[key] = out
    return out
