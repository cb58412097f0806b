"""Hot-path kernels of the online reach-set step (numba, no JAX dispatch).

* :func:`interp_table`: multilinear interpolation of a value table at many points, periodic axes
  wrapped, other axes clamped to the grid box; returns the values and, per point, the squared
  distance by which it lay outside the box (so the caller can add a penalty and report it).
* :func:`cell_weights` / :func:`blend_cells`: multilinear blend over the initial-velocity grid ``(u0, v0, r0)`` of the
  reach-set endpoints (and costs) of the same candidate controls.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def _interp(Vflat, shape, lo, dx, periodic, pts, out, excess):
    P, d = pts.shape
    strides = np.empty(d, np.int64)
    s = 1
    for a in range(d - 1, -1, -1):
        strides[a] = s
        s *= shape[a]
    i0 = np.empty(d, np.int64)
    i1 = np.empty(d, np.int64)
    w = np.empty(d)
    for p in range(P):
        ex = 0.0
        for a in range(d):
            n = shape[a]
            x = (pts[p, a] - lo[a]) / dx[a]
            if periodic[a]:
                x = x - n * np.floor(x / n)
                k = int(np.floor(x))
                if k >= n:
                    k = n - 1
                w[a] = x - k
                i0[a] = k
                i1[a] = 0 if k + 1 >= n else k + 1
            else:
                if x < 0.0:
                    ex += (x * dx[a]) ** 2
                    x = 0.0
                elif x > n - 1:
                    ex += ((x - (n - 1)) * dx[a]) ** 2
                    x = n - 1.0
                k = int(np.floor(x))
                if k > n - 2:
                    k = n - 2
                w[a] = x - k
                i0[a] = k
                i1[a] = k + 1
        acc = 0.0
        for c in range(1 << d):
            wt = 1.0
            idx = 0
            for a in range(d):
                if (c >> a) & 1:
                    wt *= w[a]
                    idx += i1[a] * strides[a]
                else:
                    wt *= 1.0 - w[a]
                    idx += i0[a] * strides[a]
            acc += wt * Vflat[idx]
        out[p] = acc
        excess[p] = ex
    return out


def interp_table(V, lo, dx, periodic, pts):
    """Multilinear interpolation of ``V`` at ``pts`` (P, d): ``(values, squared_excess)``.

    Periodic axes wrap; other axes clamp to the grid box and the squared Euclidean distance from the
    box (in axis units) is returned for each point. Never NaN for finite inputs.
    """
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    out = np.empty(pts.shape[0])
    excess = np.empty(pts.shape[0])
    _interp(V.ravel(), np.asarray(V.shape, np.int64), lo, dx, periodic, pts, out, excess)
    return out, excess


def cell_weights(axes, q):
    """Multilinear weights of query ``q`` on the tensor grid ``axes``: ``(indices, weights, clamped)``.

    Returns the ``2^k`` corner index tuples and weights, and whether ``q`` had to be clamped.
    """
    idx0, ws, clamped = [], [], False
    for ax, x in zip(axes, q):
        n = len(ax)
        if n == 1:
            idx0.append(0)
            ws.append(0.0)
            clamped |= bool(x != ax[0])
            continue
        if x < ax[0] or x > ax[-1]:
            clamped = True
        xc = min(max(x, ax[0]), ax[-1])
        k = int(np.searchsorted(ax, xc, side="right") - 1)
        k = min(max(k, 0), n - 2)
        idx0.append(k)
        ws.append((xc - ax[k]) / (ax[k + 1] - ax[k]))
    corners, weights = [], []
    k = len(axes)
    for c in range(1 << k):
        ix, wt = [], 1.0
        for a in range(k):
            bit = (c >> a) & 1
            if len(axes[a]) == 1:
                if bit:
                    wt = 0.0
                ix.append(0)
                continue
            ix.append(idx0[a] + bit)
            wt *= ws[a] if bit else 1.0 - ws[a]
        if wt > 0.0:
            corners.append(tuple(ix))
            weights.append(wt)
    return corners, np.asarray(weights), clamped


def blend_cells(arr, corners, weights):
    """``sum_c w_c arr[c]`` over corner index tuples (leading axes of ``arr`` are the cells)."""
    out = weights[0] * arr[corners[0]]
    for c, w in zip(corners[1:], weights[1:]):
        out = out + w * arr[c]
    return out
