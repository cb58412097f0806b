"""Multilinear interpolation of a value table at arbitrary points, NumPy or JAX.

Never returns NaN for finite tables: a query outside the grid (or with a non-finite coordinate)
is evaluated at a well-defined place and *reported* in the returned mask, so the caller decides
what "outside" means (Mitchell, ToolboxLS manual, ``eval_u``, returns NaN there instead).
"""

from __future__ import annotations

import enum
import itertools

import numpy as np

from .grid import Grid, _namespace
from .options import parse_option


class Outside(enum.Enum):
    """Policy for points beyond a non-periodic axis.

    ``CLAMP``: project the point onto the grid box (the value is the boundary value).
    ``EXTRAPOLATE``: extend the edge cell's multilinear interpolant linearly, up to one domain
    length beyond each end (clamped farther out; non-finite coordinates are clamped).
    Periodic axes always wrap and never count as outside.
    """

    CLAMP = "clamp"
    EXTRAPOLATE = "extrapolate"

    @classmethod
    def parse(cls, value) -> "Outside":
        return parse_option(cls, value, "outside", "policy")


def interpolate(grid: Grid, values, points, *, outside: str | Outside = "clamp"):
    """Multilinear interpolation of ``values`` (shape ``grid.shape + extra``) at ``points``
    (shape ``batch + (grid.ndim,)``).

    Returns ``(interpolated, outside_mask)`` with shapes ``batch + extra`` and ``batch``. Works on
    NumPy arrays without touching JAX (for the online controller) and on JAX arrays inside ``jit``.
    ``outside_mask`` is True where any non-periodic coordinate lies beyond the grid or any
    coordinate is not finite.
    """
    policy = Outside.parse(outside)
    xp = _namespace(values, points)
    values = xp.asarray(values)
    points = xp.asarray(points)
    nd = grid.ndim
    if tuple(values.shape[:nd]) != grid.shape:
        raise ValueError(f"values: leading shape {tuple(values.shape[:nd])} does not match grid shape {grid.shape}")
    if points.ndim == 0 or points.shape[-1] != nd:
        raise ValueError(f"points: last axis must hold the {nd} coordinates, got shape {tuple(points.shape)}")
    dtype = values.dtype if xp.issubdtype(values.dtype, xp.floating) else xp.float64
    points = points.astype(dtype)
    outside_mask = xp.zeros(points.shape[:-1], dtype=bool)
    lower, weights = [], []
    for ax in range(nd):
        n, lo, dx = grid.shape[ax], grid.lo[ax], grid.spacings[ax]
        x = points[..., ax]
        finite = xp.isfinite(x)
        outside_mask = outside_mask | ~finite
        x = xp.where(finite, x, lo)
        if grid.periodic[ax]:
            s = xp.mod(xp.mod(x - lo, grid.hi[ax] - lo) / dx, n)
            i0 = xp.clip(xp.floor(s), 0, n - 1)
            w = s - i0
            i0 = i0.astype(xp.int32)
            i1 = xp.where(i0 + 1 >= n, 0, i0 + 1)
        else:
            s = (x - lo) / dx
            # +inf / -inf map to the corresponding end, NaN to the low end.
            x_raw = points[..., ax]
            s = xp.where(x_raw == np.inf, n - 1, xp.where(x_raw == -np.inf, 0, s))
            s = xp.where(xp.isfinite(s), s, xp.where(x_raw > 0, 2 * (n - 1), -(n - 1)))  # (x-lo)/dx overflow
            beyond = (s < 0) | (s > n - 1)
            outside_mask = outside_mask | beyond
            sc = xp.clip(s, 0, n - 1)
            i0 = xp.clip(xp.floor(sc), 0, n - 2)
            # Extrapolation reaches at most one domain length beyond each end (then it is clamped
            # there), so huge coordinates cannot produce inf - inf.
            w = (xp.clip(s, -(n - 1), 2 * (n - 1)) if policy is Outside.EXTRAPOLATE else sc) - i0
            i0 = i0.astype(xp.int32)
            i1 = i0 + 1
        lower.append((i0, i1))
        weights.append(w)
    extra = values.ndim - nd
    result = 0
    for corner in itertools.product((0, 1), repeat=nd):
        idx = tuple(lower[ax][c] for ax, c in enumerate(corner))
        wt = 1
        for ax, c in enumerate(corner):
            wt = wt * (weights[ax] if c else 1 - weights[ax])
        v = values[idx]
        result = result + (wt.reshape(wt.shape + (1,) * extra) if extra else wt) * v
    return result, outside_mask
