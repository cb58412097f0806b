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


@numba.njit(cache=True)
def cell3(ax0, ax1, ax2, q0, q1, q2, idx, w):
    """Corners (flat indices on the ``(n0, n1, n2)`` velocity grid) and multilinear weights of
    ``(q0, q1, q2)``, zero-weight corners dropped, as :func:`reachmpc.reachset.kernels.cell_weights`.
    Writes ``idx`` / ``w`` (8,); returns ``(count, clamped)``."""
    n1, n2 = ax1.shape[0], ax2.shape[0]
    k = np.empty(3, np.int64)
    ws = np.empty(3)
    clamped = False
    for a in range(3):
        ax = ax0 if a == 0 else (ax1 if a == 1 else ax2)
        x = q0 if a == 0 else (q1 if a == 1 else q2)
        n = ax.shape[0]
        if n == 1:
            k[a] = 0
            ws[a] = 0.0
            clamped |= x != ax[0]
            continue
        if x < ax[0] or x > ax[n - 1]:
            clamped = True
        xc = min(max(x, ax[0]), ax[n - 1])
        j = np.searchsorted(ax, xc, side="right") - 1
        j = min(max(j, 0), n - 2)
        k[a] = j
        ws[a] = (xc - ax[j]) / (ax[j + 1] - ax[j])
    cnt = 0
    lens = (ax0.shape[0], n1, n2)
    for c in range(8):
        wt = 1.0
        i0 = i1 = i2 = 0
        for a in range(3):
            bit = (c >> a) & 1
            if lens[a] == 1:
                if bit:
                    wt = 0.0
                ix = 0
            else:
                ix = k[a] + bit
                wt *= ws[a] if bit else 1.0 - ws[a]
            if a == 0:
                i0 = ix
            elif a == 1:
                i1 = ix
            else:
                i2 = ix
        if wt > 0.0:
            idx[cnt] = (i0 * n1 + i1) * n2 + i2
            w[cnt] = wt
            cnt += 1
    return cnt, clamped


@numba.njit(cache=True)
def flow_steps(ends_flat, ax0, ax1, ax2, x, k_first, k_then, n, drift, out):
    """``n`` steps ``Delta`` of the reach-table flow map from the full state ``x`` (6,): candidate
    ``k_first`` first, then ``k_then``. ``ends_flat[cell, k, :]``: body-frame endpoints; ``drift``
    (2,): the current's displacement per step. Writes the final state to ``out`` (6,) (``x``
    itself when ``n = 0``)."""
    idx = np.empty(8, np.int64)
    w = np.empty(8)
    for m in range(6):
        out[m] = x[m]
    for step in range(n):
        kk = k_first if step == 0 else k_then
        cnt, _ = cell3(ax0, ax1, ax2, out[3], out[4], out[5], idx, w)
        b0 = b1 = b2 = b3 = b4 = b5 = 0.0
        for c in range(cnt):
            e = ends_flat[idx[c], kk]
            wc = w[c]
            b0 += wc * e[0]
            b1 += wc * e[1]
            b2 += wc * e[2]
            b3 += wc * e[3]
            b4 += wc * e[4]
            b5 += wc * e[5]
        cs, sn = np.cos(out[2]), np.sin(out[2])
        px, py, pp = out[0], out[1], out[2]
        out[0] = px + cs * b0 - sn * b1 + drift[0]
        out[1] = py + sn * b0 + cs * b1 + drift[1]
        out[2] = pp + b2
        out[3] = b3
        out[4] = b4
        out[5] = b5
    return out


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
