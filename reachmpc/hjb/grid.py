"""Uniform Cartesian grids of any dimension, with periodic axes.

Node layout (Osher & Fedkiw 2003, ch. 1; Mitchell, ToolboxLS manual, ``createGrid``):

* a non-periodic axis with bounds ``[lo, hi]`` and ``n`` nodes has nodes ``lo + k dx``,
  ``dx = (hi - lo) / (n - 1)``, both ends included;
* a periodic axis (e.g. a heading in ``[0, 2 pi)``) has ``dx = (hi - lo) / n`` and excludes ``hi``,
  which is the same point as ``lo``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .boundary import BoundaryCondition


@dataclass(frozen=True)
class Grid:
    """A uniform grid: per-axis ``lo``, ``hi``, node count ``shape`` and boundary condition.

    Build it with :meth:`from_bounds`; the dataclass is frozen and hashable, so it can key JAX's
    compilation cache.

    ``far_field``: ``(P, c)`` as nested tuples, the quadratic ``q(x) = (x - c)' P (x - c)`` whose
    shape the ``QUADRATIC`` ghost cells continue (periodic coordinates of ``x - c`` wrapped into
    ``[-period/2, period/2)``); required when an axis is ``QUADRATIC``, else ``None``.
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    shape: tuple[int, ...]
    boundary: tuple[BoundaryCondition, ...]
    far_field: tuple | None = None

    def __post_init__(self):
        nd = len(self.shape)
        if nd == 0:
            raise ValueError("shape: a grid needs at least one axis, e.g. shape=(41,)")
        for name in ("lo", "hi", "boundary"):
            if len(getattr(self, name)) != nd:
                raise ValueError(
                    f"{name}: has {len(getattr(self, name))} entries but shape has {nd}; give one per axis"
                )
        for i, (a, b, n, bc) in enumerate(zip(self.lo, self.hi, self.shape, self.boundary)):
            if not (math.isfinite(a) and math.isfinite(b)) or not b > a:
                raise ValueError(f"lo/hi: axis {i} needs finite bounds with hi > lo, got [{a}, {b}]")
            if not isinstance(bc, BoundaryCondition):
                raise ValueError(f"boundary: axis {i} entry {bc!r} is not a BoundaryCondition")
            if not isinstance(n, (int, np.integer)) or n < (2 if bc is BoundaryCondition.PERIODIC else 3):
                raise ValueError(f"shape: axis {i} needs an integer node count >= 3 (>= 2 periodic), got {n!r}")
        quad = any(bc is BoundaryCondition.QUADRATIC for bc in self.boundary)
        if quad and self.far_field is None:
            raise ValueError("far_field: a 'quadratic' boundary needs far_field=(P, c), the quadratic "
                             "(x - c)' P (x - c) the ghost cells follow")
        if self.far_field is not None:
            try:
                P = np.asarray(self.far_field[0], dtype=np.float64)
                c = np.asarray(self.far_field[1], dtype=np.float64)
            except (TypeError, ValueError, IndexError):
                raise ValueError("far_field: expected (P, c), an (n, n) matrix and an n-vector") from None
            if P.shape != (nd, nd) or c.shape != (nd,) or not (np.all(np.isfinite(P)) and np.all(np.isfinite(c))):
                raise ValueError(f"far_field: expected a finite ({nd}, {nd}) matrix P and a {nd}-vector c, "
                                 f"got shapes {P.shape} and {c.shape}")

    @classmethod
    def from_bounds(
        cls,
        lo: Sequence[float],
        hi: Sequence[float],
        shape: Sequence[int],
        periodic: Sequence[int] = (),
        boundary: str | BoundaryCondition | Sequence = BoundaryCondition.LINEAR,
        far_field=None,
    ) -> "Grid":
        """Grid on the box ``[lo, hi]`` with ``shape`` nodes.

        ``periodic`` lists the periodic axes (their upper bound is excluded). ``boundary`` is the
        condition for the other axes: one value for all, or one per axis (``"linear"``,
        ``"away_from_zero"``, ``"constant"``, ``"quadratic"``, ``"periodic"``). ``far_field``:
        ``(P, c)``, the quadratic the ``"quadratic"`` ghost cells follow (see the class docstring).
        """
        lo = tuple(float(v) for v in np.ravel(lo))
        hi = tuple(float(v) for v in np.ravel(hi))
        shape = tuple(int(v) for v in np.ravel(shape))
        nd = len(shape)
        periodic = tuple(int(p) for p in np.ravel(periodic))
        for p in periodic:
            if not 0 <= p < nd:
                raise ValueError(f"periodic: axis {p} does not exist in a {nd}-dimensional grid")
        if isinstance(boundary, (str, BoundaryCondition)):
            boundary = [boundary] * nd
        boundary = [BoundaryCondition.parse(b, "boundary") for b in boundary]
        if len(boundary) != nd:
            raise ValueError(f"boundary: give one condition or {nd} (one per axis), got {len(boundary)}")
        for p in periodic:
            boundary[p] = BoundaryCondition.PERIODIC
        if far_field is not None:
            try:
                P = np.asarray(far_field[0], dtype=np.float64)
                c = np.asarray(far_field[1], dtype=np.float64).reshape(-1)
            except (TypeError, ValueError, IndexError):
                raise ValueError("far_field: expected (P, c), an (n, n) matrix and an n-vector") from None
            far_field = (tuple(tuple(float(x) for x in row) for row in np.atleast_2d(P)), tuple(float(x) for x in c))
        return cls(lo, hi, shape, tuple(boundary), far_field)

    def far_field_slopes(self, states, xp=np):
        """``(g, s)`` per axis for the ``QUADRATIC`` ghost cells at nodes ``states`` (shape
        ``batch + (ndim,)``): along axis ``a`` with spacing ``h`` the far field's difference between
        the points ``j + 1`` and ``j`` steps from a node ``x`` is ``g_a(x) + (2 j + 1) s_a``, with
        ``g_a = h ((P + P') (x - c))_a`` and ``s_a = h^2 P_aa``. ``None`` for the other axes."""
        P = np.asarray(self.far_field[0])
        c = np.asarray(self.far_field[1])
        z = []
        for a in range(self.ndim):
            d = states[..., a] - c[a]
            if self.periodic[a]:
                per = self.hi[a] - self.lo[a]
                d = (d + 0.5 * per) % per - 0.5 * per
            z.append(d)
        out = []
        for a, (h, bc) in enumerate(zip(self.spacings, self.boundary)):
            if bc is not BoundaryCondition.QUADRATIC:
                out.append(None)
                continue
            g = sum(h * float(P[a, b] + P[b, a]) * z[b] for b in range(self.ndim) if P[a, b] + P[b, a] != 0.0)
            g = g if not isinstance(g, int) else xp.zeros_like(states[..., 0])
            out.append((g, h * h * float(P[a, a])))
        return out

    # ------------------------------------------------------------------ geometry
    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def periodic(self) -> tuple[bool, ...]:
        return tuple(bc is BoundaryCondition.PERIODIC for bc in self.boundary)

    @property
    def spacings(self) -> tuple[float, ...]:
        return tuple(
            (b - a) / (n if per else n - 1)
            for a, b, n, per in zip(self.lo, self.hi, self.shape, self.periodic)
        )

    @property
    def coordinate_vectors(self) -> tuple[np.ndarray, ...]:
        """Node coordinates of each axis (NumPy, float64)."""
        return tuple(a + d * np.arange(n) for a, d, n in zip(self.lo, self.spacings, self.shape))

    def states(self, xp=np, dtype=None):
        """All nodes as an array of shape ``shape + (ndim,)`` (state on the last axis)."""
        if xp is np:
            vecs = self.coordinate_vectors
            out = np.stack(np.meshgrid(*vecs, indexing="ij"), axis=-1)
            return out if dtype is None else out.astype(dtype)
        dtype = dtype or xp.float32
        vecs = [
            a + d * xp.arange(n, dtype=dtype) for a, d, n in zip(self.lo, self.spacings, self.shape)
        ]
        return xp.stack(xp.meshgrid(*vecs, indexing="ij"), axis=-1)

    def check_table(self, values, name: str = "values", allow_bool: bool = False) -> np.ndarray | object:
        """Validate a value table on this grid (shape, finiteness); returns it unchanged."""
        shape = tuple(np.shape(values))
        if shape != self.shape:
            raise ValueError(f"{name}: shape {shape} does not match the grid shape {self.shape}")
        if allow_bool:
            return values
        if not bool(np.all(np.isfinite(np.asarray(values)))):
            raise ValueError(f"{name}: contains NaN or inf; use large finite numbers instead")
        return values

    def gradient(self, values, xp=None):
        """Central-difference gradient table, shape ``shape + (ndim,)`` (one-sided at non-periodic
        ends). Used to extract controls; the solver itself uses upwind schemes."""
        xp = _namespace(values) if xp is None else xp
        out = []
        for ax, (dx, per) in enumerate(zip(self.spacings, self.periodic)):
            if per:
                g = (xp.roll(values, -1, axis=ax) - xp.roll(values, 1, axis=ax)) / (2 * dx)
            else:
                n = self.shape[ax]
                sl = lambda a, b: tuple(slice(a, b) if k == ax else slice(None) for k in range(self.ndim))
                mid = (values[sl(2, n)] - values[sl(0, n - 2)]) / (2 * dx)
                lo = (values[sl(1, 2)] - values[sl(0, 1)]) / dx
                hi = (values[sl(n - 1, n)] - values[sl(n - 2, n - 1)]) / dx
                g = xp.concatenate([lo, mid, hi], axis=ax)
            out.append(g)
        return xp.stack(out, axis=-1)


def _namespace(*arrays):
    """``numpy`` if every argument is a NumPy array / scalar, else ``jax.numpy``."""
    for a in arrays:
        if not isinstance(a, (np.ndarray, np.generic, float, int, list, tuple)):
            import jax.numpy as jnp

            return jnp
    return np
