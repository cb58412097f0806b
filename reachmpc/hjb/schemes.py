"""Upwind one-sided spatial derivatives: first order, ENO2, ENO3, WENO5.

All follow Osher & Fedkiw, *Level Set Methods and Dynamic Implicit Surfaces* (2003), ch. 3
(sec. 3.3 ENO, sec. 3.4 HJ-WENO), written on the undivided first differences
``D_{k+1/2} = v_{k+1} - v_k`` of a ghost-padded axis; see also Shu & Osher (1988, 1989) and
Mitchell's ToolboxLS (``upwindFirstENO2/ENO3/WENO5``). For every axis one call returns both the
left (``D^-``) and right (``D^+``) derivative at every node; WENO5 shares the smoothness
indicators between the two, since ``D^-`` at node ``k`` and ``D^+`` at node ``k-1`` read the same
five differences in mirrored order.
"""

from __future__ import annotations

import enum

import jax.numpy as jnp
from jax import lax

from .boundary import pad_axis
from .options import parse_option


class Scheme(enum.Enum):
    """Spatial upwind scheme (value = its name in :class:`~reachmpc.hjb.SolverSettings`)."""

    UPWIND1 = "upwind1"
    ENO2 = "eno2"
    ENO3 = "eno3"
    WENO5 = "weno5"

    @property
    def half_width(self) -> int:
        """Ghost cells needed on each side of an axis."""
        return {"upwind1": 1, "eno2": 2, "eno3": 3, "weno5": 3}[self.value]

    @property
    def order(self) -> int:
        """Formal order on smooth data."""
        return {"upwind1": 1, "eno2": 2, "eno3": 3, "weno5": 5}[self.value]

    @classmethod
    def parse(cls, value) -> "Scheme":
        return parse_option(cls, value, "scheme", "scheme",
                            aliases={"first_order": "upwind1", "upwind": "upwind1", "weno": "weno5"})


def _minabs(a, b):
    return jnp.where(jnp.abs(a) <= jnp.abs(b), a, b)


def one_sided_derivatives(values, axis: int, dx: float, bc, scheme: Scheme):
    """Left and right derivatives of ``values`` along ``axis`` (same shape as ``values``)."""
    w = scheme.half_width
    n = values.shape[axis]
    vp = pad_axis(values, axis, w, bc)
    m = n + 2 * w
    d = lax.slice_in_dim(vp, 1, m, axis=axis) - lax.slice_in_dim(vp, 0, m - 1, axis=axis)
    # d[k] is the difference between real nodes k-w and k-w+1.

    def window(start, length):
        return lax.slice_in_dim(d, start, start + length, axis=axis)

    if scheme is Scheme.UPWIND1:
        return window(0, n) / dx, window(1, n) / dx

    if scheme is Scheme.ENO2:
        # D^-_i = D_{i-1/2} + minabs(dd_{i-1}, dd_i) / 2,  D^+_i = D_{i+1/2} - minabs(dd_i, dd_{i+1}) / 2
        # with dd_j = D_{j+1/2} - D_{j-1/2} (undivided second difference at node j).
        dd = window(1, n + 2) - window(0, n + 2)  # dd at nodes -1 .. n
        c_lo = lax.slice_in_dim(dd, 0, n, axis=axis)
        c_mid = lax.slice_in_dim(dd, 1, n + 1, axis=axis)
        c_hi = lax.slice_in_dim(dd, 2, n + 2, axis=axis)
        left = window(1, n) + 0.5 * _minabs(c_lo, c_mid)
        right = window(2, n) - 0.5 * _minabs(c_mid, c_hi)
        return left / dx, right / dx

    # Five-difference windows: a..e = d[k..k+4], k = 0..n (n+1 windows).
    a, b, c, dd_, e = (window(j, n + 1) for j in range(5))

    def head(x):  # windows 0..n-1 -> D^- at nodes 0..n-1
        return lax.slice_in_dim(x, 0, n, axis=axis)

    def tail(x):  # windows 1..n -> D^+ at nodes 0..n-1
        return lax.slice_in_dim(x, 1, n + 1, axis=axis)

    # Candidate third-order stencils (Osher & Fedkiw eqs. 3.25-3.27), left orientation v1..v5 = a..e,
    # right orientation v1..v5 = e..a (applied to windows shifted by one node).
    l1 = a / 3 - 7 * b / 6 + 11 * c / 6
    l2 = -b / 6 + 5 * c / 6 + dd_ / 3
    l3 = c / 3 + 5 * dd_ / 6 - e / 6
    r1 = e / 3 - 7 * dd_ / 6 + 11 * c / 6
    r2 = -dd_ / 6 + 5 * c / 6 + b / 3
    r3 = c / 3 + 5 * b / 6 - a / 6

    if scheme is Scheme.ENO3:
        # Divided-difference selection (Osher & Fedkiw sec. 3.3), in undivided form on a..e.
        s2_l, s2_r = jnp.abs(c - b), jnp.abs(dd_ - c)
        s3_ll = jnp.abs(a - 2 * b + c)
        s3_mid = jnp.abs(b - 2 * c + dd_)
        s3_rr = jnp.abs(c - 2 * dd_ + e)
        # D^- at node k (window k): first extension left (toward a) if |c-b| <= |d-c|.
        left = jnp.where(
            s2_l <= s2_r,
            jnp.where(s3_ll <= s3_mid, l1, l2),
            jnp.where(s3_mid <= s3_rr, l2, l3),
        )
        # D^+ mirrored: v = (e, d, c, b, a): first extension toward e if |c-d| <= |b-c|.
        right = jnp.where(
            s2_r <= s2_l,
            jnp.where(s3_rr <= s3_mid, r1, r2),
            jnp.where(s3_mid <= s3_ll, r2, r3),
        )
        return head(left) / dx, tail(right) / dx

    # WENO5 (Osher & Fedkiw eqs. 3.28-3.39): smoothness indicators shared by both orientations.
    s1 = 13.0 / 12.0 * (a - 2 * b + c) ** 2 + 0.25 * (a - 4 * b + 3 * c) ** 2
    s2 = 13.0 / 12.0 * (b - 2 * c + dd_) ** 2 + 0.25 * (b - dd_) ** 2
    s3 = 13.0 / 12.0 * (c - 2 * dd_ + e) ** 2 + 0.25 * (3 * c - 4 * dd_ + e) ** 2
    floor = 1e-99 if values.dtype == jnp.float64 else 1e-18
    eps = 1e-6 * jnp.maximum(
        jnp.maximum(jnp.maximum(a * a, b * b), jnp.maximum(c * c, dd_ * dd_)), e * e
    ) + floor
    i1 = 1.0 / (s1 + eps) ** 2
    i2 = 1.0 / (s2 + eps) ** 2
    i3 = 1.0 / (s3 + eps) ** 2
    left = (0.1 * i1 * l1 + 0.6 * i2 * l2 + 0.3 * i3 * l3) / (0.1 * i1 + 0.6 * i2 + 0.3 * i3)
    right = (0.3 * i1 * r3 + 0.6 * i2 * r2 + 0.1 * i3 * r1) / (0.3 * i1 + 0.6 * i2 + 0.1 * i3)
    return head(left) / dx, tail(right) / dx
