"""Boundary handling by ghost cells (Osher & Fedkiw 2003, sec. 3.x; Mitchell, ToolboxLS manual,
``addGhost*``).

A finite-difference stencil of half-width ``w`` needs ``w`` values beyond each end of an axis. They
are produced by padding the value table with *ghost cells* along that axis only, just before the
derivative is taken; the stored value table never carries ghosts.
"""

from __future__ import annotations

import enum

from .options import parse_option


class BoundaryCondition(enum.Enum):
    """How ghost cells beyond an axis end are filled.

    ``PERIODIC``
        Wrap around (heading angles). The grid then excludes the upper bound: nodes
        ``lo + k (hi - lo) / n``, ``k = 0..n-1``.
    ``LINEAR``
        Linear extrapolation with the one-sided slope at the end:
        ``v[-k] = v[0] - k (v[1] - v[0])``. Exact for affine data, keeps signed distances signed.
    ``AWAY_FROM_ZERO``
        Linear extrapolation with the slope's magnitude pushed away from zero:
        ``v[-k] = v[0] + k sign(v[0]) |v[1] - v[0]|``. Never creates a spurious zero level set
        outside the domain (useful for reachable sets whose boundary must not leak in from outside).
    ``CONSTANT``
        Copy the end value (zero normal derivative).
    ``QUADRATIC``
        Continue ``V`` beyond the end with the shape of a known quadratic far field
        ``q(x) = (x - c)' P (x - c)`` (the grid's ``far_field``): ``v[-k] = v[0] + q(x_{-k}) - q(x_0)``,
        i.e. ``V - q`` is held constant across the end. Exact wherever ``V = q`` (a linear-quadratic
        problem's Riccati value), and, unlike ``LINEAR``, a monotone boundary for the Lax-Friedrichs
        scheme: no ghost value depends on an interior neighbour (docs/design.md 8.7). Applied by the
        solver (:func:`reachmpc.hjb.schemes.differences`), which knows the node coordinates.
    """

    PERIODIC = "periodic"
    LINEAR = "linear"
    AWAY_FROM_ZERO = "away_from_zero"
    CONSTANT = "constant"
    QUADRATIC = "quadratic"

    @classmethod
    def parse(cls, value, field: str = "boundary") -> "BoundaryCondition":
        return parse_option(cls, value, field, "boundary condition")


def pad_axis(v, axis: int, width: int, bc: BoundaryCondition):
    """Return ``v`` with ``width`` ghost cells added at both ends of ``axis`` (JAX arrays)."""
    import jax.numpy as jnp  # here, not at the top: a Grid (a table's axes) is made without JAX
    from jax import lax

    n = v.shape[axis]
    if width == 0:
        return v
    if bc is BoundaryCondition.QUADRATIC:
        raise ValueError("boundary: 'quadratic' ghost cells need the node coordinates and the grid's far field; "
                         "they are applied inside hjb.solve, not by pad_axis")
    if bc is BoundaryCondition.PERIODIC:
        lo = lax.slice_in_dim(v, n - width, n, axis=axis)
        hi = lax.slice_in_dim(v, 0, width, axis=axis)
        return jnp.concatenate([lo, v, hi], axis=axis)
    first = lax.slice_in_dim(v, 0, 1, axis=axis)
    last = lax.slice_in_dim(v, n - 1, n, axis=axis)
    if bc is BoundaryCondition.CONSTANT:
        lo = jnp.repeat(first, width, axis=axis)
        hi = jnp.repeat(last, width, axis=axis)
        return jnp.concatenate([lo, v, hi], axis=axis)
    second = lax.slice_in_dim(v, 1, 2, axis=axis)
    penult = lax.slice_in_dim(v, n - 2, n - 1, axis=axis)
    slope_lo = first - second  # step outward at the low end
    slope_hi = last - penult  # step outward at the high end
    if bc is BoundaryCondition.AWAY_FROM_ZERO:
        slope_lo = jnp.sign(first) * jnp.abs(slope_lo)
        slope_hi = jnp.sign(last) * jnp.abs(slope_hi)
    shape = [1] * v.ndim
    shape[axis] = width
    k = jnp.arange(1, width + 1, dtype=v.dtype).reshape(shape)
    lo = first + jnp.flip(k, axis=axis) * slope_lo  # farthest ghost first
    hi = last + k * slope_hi
    return jnp.concatenate([lo, v, hi], axis=axis)
