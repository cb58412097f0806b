"""Upwind one-sided spatial derivatives: first order, ENO2, minmod-limited second order, ENO3, WENO5.

All follow Osher & Fedkiw, *Level Set Methods and Dynamic Implicit Surfaces* (2003), ch. 3
(sec. 3.3 ENO, sec. 3.4 HJ-WENO), written on the undivided first differences
``D_{k+1/2} = v_{k+1} - v_k`` of a ghost-padded axis; see also Shu & Osher (1988, 1989) and
Mitchell's ToolboxLS (``upwindFirstENO2/ENO3/WENO5``). For every axis one call returns both the
left (``D^-``) and right (``D^+``) derivative at every node; WENO5 shares the smoothness
indicators between the two, since ``D^-`` at node ``k`` and ``D^+`` at node ``k-1`` read the same
five differences in mirrored order.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax import lax

from .boundary import BoundaryCondition
from .options import Scheme, parse_option  # noqa: F401  (Scheme: defined with the option parsers)


def _minabs(a, b):
    return jnp.where(jnp.abs(a) <= jnp.abs(b), a, b)


def _minmod(a, b):
    """``minmod(a, b)``: the smaller magnitude when ``a`` and ``b`` agree in sign, else 0 (a
    Lipschitz-continuous function of ``(a, b)``, unlike ENO's choice :func:`_minabs`)."""
    return 0.5 * (jnp.sign(a) + jnp.sign(b)) * jnp.minimum(jnp.abs(a), jnp.abs(b))


def differences(ext, base: int, size: int, stride: int, n: int, idx, bc, width: int, wrapped: bool = False,
                ghost=None):
    """Undivided differences ``D[j] = v[node + j + 1] - v[node + j]``, ``j = -width..width-1``,
    along one axis, for the ``size`` entries of a row-major flattened table stored at
    ``ext[base : base + size]``.

    ``ext`` is the table with ``base >= width * stride`` extra entries at both ends (one padded
    buffer for all axes; their content only matters when ``wrapped``), ``stride`` the axis' stride,
    ``n`` its node count and ``idx`` the axis index of every entry. Every neighbour is a static
    slice of ``ext`` (a contiguous offset: the same work per point in any dimension, no padded
    copy per axis). Beyond an axis end the ghost cells of :func:`~reachmpc.hjb.boundary.pad_axis`
    enter only through their differences, which are put in by selects among the ``D[j]``
    themselves: ``LINEAR`` repeats the end difference, ``CONSTANT`` gives 0, ``AWAY_FROM_ZERO``
    the end difference's magnitude with the sign that moves away from zero, ``QUADRATIC`` the far
    field's difference ``g + (2 j + 1) s`` (``ghost = (g, s)`` from :meth:`Grid.far_field_slopes`:
    ``V - q`` constant beyond the end), ``PERIODIC`` wraps the neighbour values. ``wrapped``: the
    extra entries already hold the right neighbours (the periodic wrap or another block's rows),
    no select.
    """
    def sh(o):  # v[i + o]
        return lax.slice_in_dim(ext, base + o, base + o + size)

    vals = {m: sh(m * stride) for m in range(-width, width + 1)}
    if bc is BoundaryCondition.PERIODIC and not wrapped:
        for m in range(-width, width + 1):
            for b in (range(n - m, n) if m > 0 else range(0, -m)):
                if 0 <= b < n:
                    vals[m] = jnp.where(idx == b, sh(((b + m) % n - b) * stride), vals[m])
    D = {j: vals[j + 1] - vals[j] for j in range(-width, width)}
    if wrapped or bc is BoundaryCondition.PERIODIC:
        return D
    # Interior differences at node i are those with 0 <= i + j <= n - 2.
    hi_end = {b: D[n - 2 - b] for b in range(max(n - 1 - width, 0), n) if -width <= n - 2 - b < width}
    lo_end = {b: D[-b] for b in range(0, width + 1) if -width <= -b < width}
    if bc is BoundaryCondition.AWAY_FROM_ZERO:
        hi_end = {b: jnp.sign(sh((n - 1 - b) * stride)) * jnp.abs(d) for b, d in hi_end.items()}
        lo_end = {b: -jnp.sign(sh(-b * stride)) * jnp.abs(d) for b, d in lo_end.items()}
    out = {}
    if bc is BoundaryCondition.QUADRATIC:
        if ghost is None:
            raise ValueError("boundary: 'quadratic' needs the far field's slopes (ghost=(g, s))")
        g0, s0 = ghost
    for j, d in D.items():
        if bc is BoundaryCondition.QUADRATIC:
            # both ends: the far field's own difference between the points j + 1 and j steps away
            far = g0 + (2 * j + 1) * s0
            out[j] = jnp.where((idx > n - 2 - j) | (idx < -j), far, d)
            continue
        for b in range(n - 1 - j, n):  # i + j > n - 2
            if 0 <= b < n:
                g = 0.0 if bc is BoundaryCondition.CONSTANT else hi_end[b]
                d = jnp.where(idx == b, g, d)
        for b in range(0, -j):  # i + j < 0
            if b < n:
                g = 0.0 if bc is BoundaryCondition.CONSTANT else lo_end[b]
                d = jnp.where(idx == b, g, d)
        out[j] = d
    return out


def derivatives_from_differences(D, dx: float, scheme: Scheme, floor: float = 1e-18):
    """Left and right derivatives at every entry from its differences ``D[j] = v_{i+j+1} - v_{i+j}``
    (``j = -w..w-1``), elementwise (Osher & Fedkiw sec. 3.3-3.4)."""
    if scheme is Scheme.UPWIND1:
        return D[-1] / dx, D[0] / dx
    if scheme is Scheme.ENO2:
        # D^-_i = D_{i-1/2} + minabs(dd_{i-1}, dd_i) / 2,  D^+_i = D_{i+1/2} - minabs(dd_i, dd_{i+1}) / 2
        # with dd_j = D_{j+1/2} - D_{j-1/2} (undivided second difference at node j).
        c_lo, c_mid, c_hi = D[-1] - D[-2], D[0] - D[-1], D[1] - D[0]
        return (D[-1] + 0.5 * _minabs(c_lo, c_mid)) / dx, (D[0] - 0.5 * _minabs(c_mid, c_hi)) / dx
    if scheme is Scheme.MINMOD2:
        # ENO2's formula with minmod for ENO's smaller-magnitude choice (Osher & Fedkiw sec. 3.3 and
        # the minmod limiter of MUSCL/TVD schemes, LeVeque 2002 sec. 6.9): the same value where both
        # second differences agree in sign (exact on quadratics), first order where they do not.
        # ENO2's choice jumps between the two stencils when they are close in magnitude and of
        # opposite sign; minmod is continuous there, which lets a discounted stationary solve
        # settle where ENO2 keeps a limit cycle (the full6 table, docs/design.md 8.7).
        c_lo, c_mid, c_hi = D[-1] - D[-2], D[0] - D[-1], D[1] - D[0]
        return (D[-1] + 0.5 * _minmod(c_lo, c_mid)) / dx, (D[0] - 0.5 * _minmod(c_mid, c_hi)) / dx
    left = _five(D[-3], D[-2], D[-1], D[0], D[1], scheme, floor, left=True)
    right = _five(D[-2], D[-1], D[0], D[1], D[2], scheme, floor, left=False)
    return left / dx, right / dx


def _five(a, b, c, dd_, e, scheme, floor, left):
    """ENO3 / WENO5 from five consecutive differences ``a..e``: the left derivative at the node
    between ``c`` and ``dd_`` when ``left``, else the right derivative at the node between ``b``
    and ``c`` (Osher & Fedkiw eqs. 3.25-3.39; right orientation reads ``v1..v5 = e..a``)."""
    if left:
        l1 = a / 3 - 7 * b / 6 + 11 * c / 6
        l2 = -b / 6 + 5 * c / 6 + dd_ / 3
        l3 = c / 3 + 5 * dd_ / 6 - e / 6
    else:
        r1 = e / 3 - 7 * dd_ / 6 + 11 * c / 6
        r2 = -dd_ / 6 + 5 * c / 6 + b / 3
        r3 = c / 3 + 5 * b / 6 - a / 6
    if scheme is Scheme.ENO3:
        s2_l, s2_r = jnp.abs(c - b), jnp.abs(dd_ - c)
        s3_ll = jnp.abs(a - 2 * b + c)
        s3_mid = jnp.abs(b - 2 * c + dd_)
        s3_rr = jnp.abs(c - 2 * dd_ + e)
        if left:  # first extension left (toward a) if |c-b| <= |d-c|
            return jnp.where(s2_l <= s2_r, jnp.where(s3_ll <= s3_mid, l1, l2), jnp.where(s3_mid <= s3_rr, l2, l3))
        return jnp.where(s2_r <= s2_l, jnp.where(s3_rr <= s3_mid, r1, r2), jnp.where(s3_mid <= s3_ll, r2, r3))
    s1 = 13.0 / 12.0 * (a - 2 * b + c) ** 2 + 0.25 * (a - 4 * b + 3 * c) ** 2
    s2 = 13.0 / 12.0 * (b - 2 * c + dd_) ** 2 + 0.25 * (b - dd_) ** 2
    s3 = 13.0 / 12.0 * (c - 2 * dd_ + e) ** 2 + 0.25 * (3 * c - 4 * dd_ + e) ** 2
    eps = 1e-6 * jnp.maximum(
        jnp.maximum(jnp.maximum(a * a, b * b), jnp.maximum(c * c, dd_ * dd_)), e * e
    ) + floor
    i1 = 1.0 / (s1 + eps) ** 2
    i2 = 1.0 / (s2 + eps) ** 2
    i3 = 1.0 / (s3 + eps) ** 2
    if left:
        return (0.1 * i1 * l1 + 0.6 * i2 * l2 + 0.3 * i3 * l3) / (0.1 * i1 + 0.6 * i2 + 0.3 * i3)
    return (0.3 * i1 * r3 + 0.6 * i2 * r2 + 0.1 * i3 * r1) / (0.3 * i1 + 0.6 * i2 + 0.1 * i3)


def one_sided_derivatives(values, axis: int, dx: float, bc, scheme: Scheme):
    """Left and right derivatives of ``values`` along ``axis`` (same shape as ``values``)."""
    shape = values.shape
    stride = math.prod(shape[axis + 1:])
    flat = values.reshape(-1)
    idx = (lax.iota(jnp.int32, flat.size) // stride) % shape[axis]
    floor = 1e-99 if values.dtype == jnp.float64 else 1e-18
    if bc is BoundaryCondition.QUADRATIC:
        raise ValueError("boundary: 'quadratic' ghost cells need the grid's far field; use hjb.solve")
    cut = max(scheme.half_width, shape[axis]) * stride  # room for the periodic wrap's shifts
    ext = jnp.pad(flat, (cut, cut))
    D = differences(ext, cut, flat.size, stride, shape[axis], idx, bc, scheme.half_width)
    lo, hi = derivatives_from_differences(D, dx, scheme, floor)
    return lo.reshape(shape), hi.reshape(shape)
