"""The HJB / level-set solver: seed eq. (2.8) on a grid.

Conventions (precisely)
-----------------------
**Backward (value function, backward reachable sets).** ``times`` decreasing, ``values`` given at
``times[0]`` (the terminal cost / target level set). The solver integrates

    V_t + H(x, grad V) = 0,   H(x, p) = min_u max_d [ p . f(x, u, d) + l(x, u) ],

backward from ``times[0]``, i.e. seed eq. (2.8) with the extended state ``(x, cost)`` eliminated:
``V(t, x)`` is the optimal cost-to-go of problem (2.2) plus the terminal cost (Bardi &
Capuzzo-Dolcetta 1997; Evans, *PDE*, ch. 10). Internally it steps the time-to-go
``tau = times[0] - t``: ``W_tau = H(x, grad W)``. With ``control_mode="max"`` the control
maximises (e.g. the evader of Air3d), the disturbance plays the opposite role by default.

**Forward (reach set from an initial set).** ``times`` increasing, ``values`` an initial level set
``phi_0`` (``{phi_0 <= 0}`` = the initial set). The solver integrates
``phi_t + max_u min_d [grad phi . f - l] = 0`` forward, which is the backward problem for the
time-reversed dynamics: ``phi_t = H(x, -grad phi)`` with the same ``H``. ``{phi(t) <= 0}`` is the
set reachable at time ``t`` (with ``l != 0``: ``phi`` is the optimal cost-to-come).

**Tube modes** (``tube=``): ``"none"`` (the reach *set* at each time); ``"min_hamiltonian"``
(``W_tau = min(rate, 0)``: the level set can only grow, the backward/forward reachable *tube*,
Mitchell 2007 "Comparing forward and backward reachability"); ``"min_target"`` (after every
RK stage ``V <- min(V, target)``, ``target`` defaulting to the initial values: the reach-avoid
form of Fisac et al. 2015, and for cost functions "stop paying once inside the target").

**State constraints / obstacles** (``constraint=c`` with ``c < 0`` in the allowed region): after
every RK stage ``V <- max(V, constraint_scale * c)``. With ``constraint_scale = 1`` this is the
standard level-set state constraint for reachability (Mitchell, ToolboxLS manual, sec. 2.6);
for value functions with running cost choose ``constraint_scale`` large: an exact penalty of slope
``constraint_scale`` per metre of violation, which keeps V finite and Lipschitz (no ``inf``, no
NaN). The constraint, target, held-value mask and the initial values are traced arguments:
changing them never recompiles.

**Held values** (``fixed_mask``): where True, V stays at its initial value (Dirichlet data, e.g.
a local re-solve on a sub-box with the boundary taken from an old V).

**Discount** (``discount=lam > 0``): ``W_tau = H - lam W``: run with ``converge_tol`` to reach the
stationary, infinite-horizon value ``lam V = H(x, grad V)``.

**Ghost cells** beyond the non-periodic ends come from ``grid.boundary`` (:mod:`.boundary`);
``QUADRATIC`` continues V with the grid's ``far_field`` quadratic (``V - q`` constant across the
end: monotone at the end node and exact where ``V = q``; docs/design.md 8.7).

The time step is the CFL step ``dt = cfl / max_x (sum_i alpha_i(x) / dx_i + lam)``; it is computed
once per solve (the dissipation bounds depend on ``x`` only) and each requested interval is cut
into equal steps no longer than it, so every requested time is hit exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .dynamics import Dynamics
from .grid import Grid
from .hamiltonian import Dissipation, lax_friedrichs_rate
from .schemes import Scheme, derivatives_from_differences, differences, one_sided_derivatives
from .settings import SolverSettings

_TUBES = ("none", "min_hamiltonian", "min_target")


@dataclass(frozen=True)
class Solution:
    """Result of :func:`solve`.

    times : the requested times (NumPy); values : V at those times, shape ``(len(times),) +
    grid.shape`` (only the requested times are stored); steps : time steps taken; converged :
    whether ``converge_tol`` stopped the run (then later entries repeat the stationary V);
    stop_time : the time reached; dt : the CFL step bound used. blocks : on several devices, V at
    the last time in the solver's own layout: axis 0 padded to ``devices`` equal blocks of rows
    (zero rows after ``grid.shape[0]``), sharded one block per device (``final`` is the unpadded
    array, which JAX must replicate when the blocks are unequal); ``solve`` accepts it back as
    ``values``, so a chunked solve never leaves the devices (``reachset.precompute``). None on one device.
    """

    times: np.ndarray
    values: jax.Array
    steps: int
    converged: bool
    stop_time: float
    dt: float
    blocks: Optional[jax.Array] = None

    @property
    def final(self) -> jax.Array:
        return self.values[-1]


def _check_times(times):
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if t.size < 2:
        raise ValueError("times: give at least two times, e.g. [0.0, -2.8] (backward) or [0.0, 1.0] (forward)")
    if not np.all(np.isfinite(t)):
        raise ValueError("times: contains NaN or inf")
    d = np.diff(t)
    if np.all(d < 0):
        return t, False
    if np.all(d > 0):
        return t, True
    raise ValueError("times: must be strictly decreasing (backward solve) or strictly increasing (forward)")


def solve(
    grid: Grid,
    dynamics: Dynamics,
    values,
    times,
    *,
    settings: SolverSettings = SolverSettings(),
    tube: str = "none",
    target=None,
    constraint=None,
    constraint_scale: float = 1.0,
    fixed_mask=None,
    discount: float = 0.0,
    converge_tol: Optional[float] = None,
) -> Solution:
    """Solve the HJB / level-set equation on ``grid`` (conventions in the module docstring).

    ``values`` is V at ``times[0]``; decreasing ``times`` solve backward, increasing forward.
    Returns a :class:`Solution` holding V at the requested ``times`` only.
    ``converge_tol``: stop once ``max |V^{n+1} - V^n| <= converge_tol * dt`` (the largest
    ``|dV/dt|`` is below the tolerance: a stationary value).
    """
    if not isinstance(grid, Grid):
        raise ValueError("grid: expected a reachmpc.hjb.Grid (use Grid.from_bounds)")
    if not isinstance(dynamics, Dynamics):
        raise ValueError("dynamics: expected a reachmpc.hjb.Dynamics (e.g. ControlAffineDynamics)")
    if dynamics.state_dim != grid.ndim:
        raise ValueError(f"dynamics: state_dim {dynamics.state_dim} does not match the grid's {grid.ndim} axes")
    if not isinstance(settings, SolverSettings):
        raise ValueError("settings: expected a SolverSettings")
    if tube not in _TUBES:
        raise ValueError(f"tube: must be one of {_TUBES}, got {tube!r}")
    t, forward = _check_times(times)
    blocks_in = (settings.devices > 1 and isinstance(values, jax.Array)
                 and tuple(values.shape) == (_rows(grid, settings.devices)[0] * settings.devices,) + tuple(grid.shape[1:]))
    if not blocks_in:  # Solution.blocks of an earlier chunk is accepted as it is
        grid.check_table(values, "values")
    for name, arr in (("target", target), ("constraint", constraint)):
        if arr is not None:
            grid.check_table(arr, name)
    if fixed_mask is not None:
        grid.check_table(fixed_mask, "fixed_mask", allow_bool=True)
        if np.asarray(fixed_mask).dtype != bool:
            raise ValueError("fixed_mask: must be a boolean array (True = hold the initial value)")
    for name, v in (("constraint_scale", constraint_scale), ("discount", discount)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
    if converge_tol is not None and not (math.isfinite(converge_tol) and converge_tol > 0):
        raise ValueError(f"converge_tol: must be a positive finite number or None, got {converge_tol!r}")
    if tube == "min_target" and target is None:
        target = values

    if settings.devices > 1:
        from .sharding import check_sharding

        check_sharding(grid, settings)
    x64 = settings.dtype == "float64"
    with jax.enable_x64(x64):
        dt_ = jnp.float64 if x64 else jnp.float32
        rows, pad = _rows(grid, settings.devices)

        def flat(a, dtype, fill=0):
            if pad and getattr(a, "shape", (None,))[0] == rows * settings.devices:
                return jnp.asarray(a, dtype).reshape(-1)  # already in the padded layout (Solution.blocks)
            a = jnp.asarray(a, dtype).reshape(grid.shape[0], -1)
            if pad:
                a = jnp.concatenate([a, jnp.full((pad, a.shape[1]), fill, dtype)], axis=0)
            return a.reshape(-1)

        args = (
            flat(values, dt_),
            jnp.asarray(t, dt_),
            None if target is None else flat(target, dt_),
            None if constraint is None else flat(constraint, dt_),
            None if fixed_mask is None else flat(fixed_mask, bool, True),
            jnp.asarray(constraint_scale, dt_),
            jnp.asarray(converge_tol if converge_tol is not None else 0.0, dt_),
        )
        out, steps, conv, stop, dt = _solve_jit(
            *args,
            grid=grid,
            dynamics=dynamics,
            settings=settings,
            forward=forward,
            tube=tube,
            discount=float(discount),
            check_convergence=converge_tol is not None,
        )
        out = out.reshape((len(t), rows * settings.devices) + grid.shape[1:])
        blocks = out[-1] if settings.devices > 1 else None
        if pad:
            out = out[:, : grid.shape[0]]
        return Solution(t, out, int(steps), bool(conv), float(stop), float(dt), blocks)


def _rows(grid: Grid, devices: int):
    """Rows of axis 0 per device and the padding rows added at the end (0 on one device)."""
    rows = -(-grid.shape[0] // devices)
    return rows, rows * devices - grid.shape[0]


def compiled_count() -> int:
    """Number of compiled solver programs in this process (to check that data changes don't
    recompile)."""
    return _solve_jit._cache_size()


def make_rate(grid: Grid, dynamics: Dynamics, settings: SolverSettings, coef, alphas, forward=False):
    """The spatial operator ``W -> LF rate`` on full tables of ``grid.shape`` (exposed for tests and
    custom integrators; ``alphas=None`` for the local-local LF)."""

    def rate(w):
        lefts, rights = [], []
        for ax in range(grid.ndim):
            lo, hi = one_sided_derivatives(
                w, ax, grid.spacings[ax], grid.boundary[ax], settings.scheme
            )
            lefts.append(lo)
            rights.append(hi)
        return lax_friedrichs_rate(dynamics, coef, alphas, lefts, rights, reverse=forward)

    return rate


def tabulate(grid: Grid, dynamics: Dynamics, settings: SolverSettings, dtype):
    """Dynamics coefficients and LF dissipation on the grid, and the CFL rate bound
    (``alphas`` is None for the local-local LF: computed per stage; the bound is the local LF one)."""
    states = grid.states(jnp, dtype)
    coef = dynamics.coefficients(states)
    alphas = tuple(jnp.broadcast_to(jnp.asarray(a, dtype), grid.shape) for a in dynamics.dissipation(coef))
    inv = [1.0 / d for d in grid.spacings]
    if settings.hamiltonian is Dissipation.GLOBAL_LF:
        alphas = tuple(jnp.max(a) for a in alphas)
        bound = sum(a * k for a, k in zip(alphas, inv))
    else:
        bound = jnp.max(sum(a * k for a, k in zip(alphas, inv)))
        if settings.hamiltonian is Dissipation.LOCAL_LOCAL_LF:
            alphas = None
    return coef, alphas, bound


class _Block:
    """The part of the grid one program works on: rows ``offset .. offset + rows`` of axis 0 (all
    of it on one device), flattened row-major, with ``halo`` rows of the neighbouring blocks
    around it while derivatives are taken (:mod:`.sharding`)."""

    def __init__(self, grid: Grid, rows: int, offset, halo: int, exchange, reduce_max):
        self.grid, self.rows, self.offset, self.halo = grid, rows, offset, halo
        self.exchange, self.reduce_max = exchange, reduce_max
        self.row_size = math.prod(grid.shape[1:])
        self.size = rows * self.row_size
        self.padded = rows != grid.shape[0]

    def states(self, dtype):
        g = self.grid
        vecs = [g.lo[0] + g.spacings[0] * (self.offset + jnp.arange(self.rows, dtype=jnp.int32)).astype(dtype)]
        vecs += [a + d * jnp.arange(n, dtype=dtype) for a, d, n in zip(g.lo[1:], g.spacings[1:], g.shape[1:])]
        return jnp.stack(jnp.meshgrid(*vecs, indexing="ij"), axis=-1)

    def valid(self):
        """True on the rows of the grid (False on the padding rows of the last block)."""
        return (self.offset + lax.iota(jnp.int32, self.size) // self.row_size) < self.grid.shape[0]

    def indices(self):
        """Axis index of every entry of the block, per axis (global on axis 0)."""
        g = self.grid
        k = lax.iota(jnp.int32, self.size)
        out = [self.offset + k // self.row_size]
        for ax in range(1, g.ndim):
            out.append((k // math.prod(g.shape[ax + 1:])) % g.shape[ax])
        return out


def _flat_leaves(tree, shape):
    def f(a):
        if hasattr(a, "ndim") and getattr(a, "ndim", 0) > 0:
            return jnp.broadcast_to(a, shape).reshape(-1)
        return a

    return jax.tree_util.tree_map(f, tree)


def _program(v0, times, target, constraint, fixed_mask, cscale, tol, block: _Block, *,
             grid, dynamics, settings, forward, tube, discount, check_convergence):
    """The whole solve on one block (flat arrays of ``block.size``)."""
    dtype = v0.dtype
    shape = (block.rows,) + grid.shape[1:]
    states = block.states(dtype)
    coef = dynamics.coefficients(states)
    # QUADRATIC ghost cells: the far field's slope tables, once (docs/design.md 8.7)
    ghosts = (tuple(None if gs is None else (gs[0].reshape(-1), gs[1]) for gs in grid.far_field_slopes(states, jnp))
              if grid.far_field is not None else (None,) * grid.ndim)
    box = [jnp.broadcast_to(jnp.asarray(a, dtype), shape).reshape(-1) for a in dynamics.dissipation(coef)]
    coef = _flat_leaves(coef, shape)
    valid = block.valid() if block.padded else None
    inv = [1.0 / d for d in grid.spacings]
    lf = settings.hamiltonian
    if lf is Dissipation.GLOBAL_LF:
        alphas = tuple(block.reduce_max(jnp.max(a if valid is None else jnp.where(valid, a, 0))) for a in box)
        bound = sum(a * k for a, k in zip(alphas, inv))
    else:
        total = sum(a * k for a, k in zip(box, inv))
        bound = block.reduce_max(jnp.max(total if valid is None else jnp.where(valid, total, 0)))
        alphas = None if lf is Dissipation.LOCAL_LOCAL_LF else tuple(box)
    # The coefficient tables are computed once, outside the time loop: without the barrier XLA
    # fuses their (cheap) formulas into every stage and recomputes them (2x in 6-D, measured).
    coef, alphas, ghosts = jax.lax.optimization_barrier((coef, alphas, ghosts))
    bound = bound + discount
    dt_max = jnp.where(bound > 0, settings.cfl / jnp.maximum(bound, 1e-300 if dtype == jnp.float64 else 1e-30), jnp.inf)
    w_half = settings.scheme.half_width
    floor = 1e-99 if dtype == jnp.float64 else 1e-18
    # Axis indices as tables, computed once (integer division inside every stage costs more).
    idx = jax.lax.optimization_barrier(tuple(i.astype(jnp.int16 if max(grid.shape) < 2**15 else jnp.int32)
                                             for i in block.indices()))
    strides = [math.prod(grid.shape[ax + 1:]) for ax in range(grid.ndim)]
    base = block.halo * block.row_size
    wrapped0 = grid.periodic[0]  # axis 0's extra rows hold its neighbours (else ghosts by selects)

    def spatial(ext):
        # One buffer: the block with `halo` rows before and after it (the neighbouring blocks'
        # rows, the periodic wrap, or zeros where the ghost selects take over).
        lefts, rights = [], []
        for ax in range(grid.ndim):
            D = differences(ext, base, block.size, strides[ax], grid.shape[ax], idx[ax], grid.boundary[ax],
                            w_half, wrapped=wrapped0 and ax == 0, ghost=ghosts[ax])
            lo, hi = derivatives_from_differences(D, grid.spacings[ax], settings.scheme, floor)
            lefts.append(lo)
            rights.append(hi)
        return lax_friedrichs_rate(dynamics, coef, alphas, lefts, rights, reverse=forward)

    def center(ext):
        return lax.slice_in_dim(ext, base, base + block.size)

    def rate(ext):
        r = spatial(ext)
        if discount:
            r = r - discount * center(ext)
        if tube == "min_hamiltonian":
            r = jnp.minimum(r, 0)
        return r

    def project(w):
        if target is not None:
            w = jnp.minimum(w, target)
        if constraint is not None:
            w = jnp.maximum(w, cscale * constraint)
        if fixed_mask is not None:
            w = jnp.where(fixed_mask, v0, w)
        if valid is not None:  # padding rows stay at their (zero) start values
            w = jnp.where(valid, w, v0)
        return w

    # TVD-RK as convex combinations a_j w^n + b_j (u + dt rate(u)), u the previous stage (Shu &
    # Osher 1988), one stage per iteration of the loop: the loop boundary makes every stage one
    # pass over the buffer that writes its result once (fused into one loop, XLA computed the
    # first stage twice inside the second).
    order = settings.rk_order
    coef_a, coef_b = {1: ((0.0,), (1.0,)), 2: ((0.0, 0.5), (1.0, 0.5)),
                      3: ((0.0, 0.75, 1.0 / 3.0), (1.0, 0.25, 2.0 / 3.0))}[order]
    coef_a, coef_b = jnp.asarray(coef_a, dtype), jnp.asarray(coef_b, dtype)

    def interval(carry, pair):
        w, steps, conv0, reached0 = carry
        length = jnp.abs(pair[1] - pair[0])
        n = jnp.maximum(jnp.ceil(length / dt_max), 1).astype(jnp.int32)
        n = jnp.where(jnp.isfinite(dt_max), n, 1)
        dt = length / n

        def cond(c):
            k, _, _, s, cv = c
            return (k < n * order) & ~cv & (s < settings.max_steps)

        def body(c):
            k, w0, u, s, _ = c
            j = k % order
            x = block.exchange(u)
            un = project(coef_a[j] * w0 + coef_b[j] * (center(x) + dt * rate(x)))
            last = j == order - 1
            if check_convergence:
                cv = last & (block.reduce_max(jnp.max(jnp.abs(un - w0))) <= tol * dt)
            else:
                cv = jnp.bool_(False)
            w0 = jnp.where(last, un, w0) if order > 1 else un
            return k + 1, w0, un, s + last.astype(jnp.int32), cv

        k, w, _, steps, conv = jax.lax.while_loop(cond, body, (jnp.int32(0), w, w, steps, conv0))
        k = k // order
        this = jnp.where(k == n, pair[1], pair[0] + jnp.sign(pair[1] - pair[0]) * k * dt)
        reached = jnp.where(conv0, reached0, this)
        return (w, steps, conv, reached), w

    pairs = jnp.stack([times[:-1], times[1:]], axis=-1)
    init = (v0, jnp.int32(0), jnp.bool_(False), times[0])
    (w, steps, conv, reached), hist = jax.lax.scan(interval, init, pairs)
    out = jnp.concatenate([v0[None], hist], axis=0)
    return out, steps, conv, reached, dt_max


@partial(
    jax.jit,
    static_argnames=("grid", "dynamics", "settings", "forward", "tube", "discount", "check_convergence"),
)
def _solve_jit(
    v0, times, target, constraint, fixed_mask, cscale, tol, *,
    grid, dynamics, settings, forward, tube, discount, check_convergence,
):
    static = dict(grid=grid, dynamics=dynamics, settings=settings, forward=forward, tube=tube,
                  discount=discount, check_convergence=check_convergence)
    if settings.devices == 1:
        halo, n0, row = settings.scheme.half_width, grid.shape[0], math.prod(grid.shape[1:])
        if grid.periodic[0]:
            rows = jnp.arange(-halo, n0 + halo) % n0

            def exchange(w):
                return jnp.take(w.reshape(n0, row), rows, axis=0).reshape(-1)
        else:
            def exchange(w):  # axis 0's ghosts come from the selects, exactly as on several devices
                return jnp.pad(w, (halo * row, halo * row))

        block = _Block(grid, n0, 0, halo, exchange, lambda x: x)
        return _program(v0, times, target, constraint, fixed_mask, cscale, tol, block, **static)
    from .sharding import sharded_program

    rows, _ = _rows(grid, settings.devices)
    return sharded_program(_program, _Block, rows, v0, times, target, constraint, fixed_mask, cscale, tol,
                           **static)
