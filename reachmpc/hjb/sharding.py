"""The solve split over several JAX devices (``SolverSettings(devices=N)``).

V is split along grid axis 0 (a non-periodic position axis in every NAUV problem) into ``N``
blocks of ``ceil(n_0 / N)`` rows on a one-axis :class:`jax.sharding.Mesh` of the first ``N``
devices, and the whole time loop runs inside :func:`jax.shard_map`:

* before every stage each block receives the ``w`` rows next to it from both neighbours
  (:func:`jax.lax.ppermute`, ``w`` = the scheme's half width); at the grid's ends the same ghost
  formulas as on one device replace them (:func:`reachmpc.hjb.schemes.neighbours` with the
  global axis index), so the stencil sees exactly the one-device values;
* the CFL bound and the convergence residual are global maxima (:func:`jax.lax.pmax`), so every
  block takes the same number of steps of the same length;
* when ``n_0`` is not a multiple of ``N`` the last block carries padding rows, held at zero and
  left out of every maximum.

The result is the one-device table up to the rounding of the same operations
(``tests/test_hjb_sharded.py``: 2 forced host devices against 1). Checkpoints are written by the
caller: on several devices block by block from the sharded V (reachset.precompute, docs/design.md 8.6).
"""

from __future__ import annotations

from functools import lru_cache

import jax
import numpy as np
from jax import lax
from jax.sharding import PartitionSpec as P

_AXIS = "rows"


def check_sharding(grid, settings) -> None:
    """One ``ValueError`` naming the field when ``settings.devices`` cannot split ``grid``."""
    n = settings.devices
    have = len(jax.devices())
    if n > have:
        raise ValueError(
            f"devices: {n} requested but JAX sees {have} ({jax.devices()[0].platform}); use devices <= {have}, "
            "or on a CPU set XLA_FLAGS=--xla_force_host_platform_device_count=N before importing jax")
    if grid.periodic[0]:
        raise ValueError("devices: the solve is split along grid axis 0, which is periodic here; "
                         "order the axes so that axis 0 is a non-periodic one, or use devices = 1")
    rows = -(-grid.shape[0] // n)
    w = settings.scheme.half_width
    if rows < w or rows * (n - 1) >= grid.shape[0]:
        raise ValueError(f"devices: {n} blocks of axis 0 ({grid.shape[0]} nodes) leave blocks under {w} rows "
                         f"or an empty block; use fewer devices (at most {grid.shape[0] // max(w, 1)})")


@lru_cache(maxsize=None)
def mesh(devices: int):
    """The one-axis mesh of the first ``devices`` JAX devices."""
    return jax.sharding.Mesh(np.array(jax.devices()[:devices]), (_AXIS,))


def sharded_program(program, block_cls, rows, v0, times, target, constraint, fixed_mask, cscale, tol,
                    *, grid, settings, **static):
    """Run ``program`` (``reachmpc.hjb.solver._program``) on ``settings.devices`` blocks of
    ``rows`` rows; the flat inputs are the padded global tables, split along their only axis."""
    n = settings.devices
    halo = settings.scheme.half_width
    row_size = int(np.prod(grid.shape[1:]))
    cut = halo * row_size
    fwd = [(i, i + 1) for i in range(n - 1)]
    bwd = [(i + 1, i) for i in range(n - 1)]

    def exchange(w):
        from_prev = lax.ppermute(w[-cut:], _AXIS, fwd)  # the previous block's last rows
        from_next = lax.ppermute(w[:cut], _AXIS, bwd)  # the next block's first rows
        return jax.numpy.concatenate([from_prev, w, from_next])

    def reduce_max(x):
        return lax.pmax(x, _AXIS)

    extras = {k: a for k, a in (("target", target), ("constraint", constraint), ("fixed_mask", fixed_mask))
              if a is not None}

    def local(v0, times, extras, cscale, tol):
        block = block_cls(grid, rows, lax.axis_index(_AXIS) * rows, halo, exchange, reduce_max)
        return program(v0, times, extras.get("target"), extras.get("constraint"), extras.get("fixed_mask"),
                       cscale, tol, block, grid=grid, settings=settings, **static)

    f = jax.shard_map(
        local, mesh=mesh(n),
        in_specs=(P(_AXIS), P(), {k: P(_AXIS) for k in extras}, P(), P()),
        out_specs=(P(None, _AXIS), P(), P(), P(), P()),
        check_vma=False,
    )
    return f(v0, times, extras, cscale, tol)
