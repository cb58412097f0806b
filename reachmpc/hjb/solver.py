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

from .dynamics import Dynamics
from .grid import Grid
from .hamiltonian import Dissipation, lax_friedrichs_rate
from .schemes import Scheme, one_sided_derivatives
from .time_integration import tvd_rk_step

_TUBES = ("none", "min_hamiltonian", "min_target")


@dataclass(frozen=True)
class SolverSettings:
    """Numerical settings (frozen, hashable).

    scheme : ``"upwind1" | "eno2" | "eno3" | "weno5"`` (or :class:`Scheme`).
    hamiltonian : ``"local_lf" | "global_lf"`` (or :class:`Dissipation`).
    rk_order : TVD Runge-Kutta order, 1, 2 or 3.
    cfl : CFL number in (0, 1].
    dtype : ``"float32"`` (default) or ``"float64"`` (enables JAX x64 for this solve only).
    max_steps : safety cap on the total number of time steps.
    """

    scheme: Scheme | str = Scheme.WENO5
    hamiltonian: Dissipation | str = Dissipation.LOCAL_LF
    rk_order: int = 3
    cfl: float = 0.75
    dtype: str = "float32"
    max_steps: int = 10_000_000

    def __post_init__(self):
        object.__setattr__(self, "scheme", Scheme.parse(self.scheme))
        object.__setattr__(self, "hamiltonian", Dissipation.parse(self.hamiltonian))
        if self.rk_order not in (1, 2, 3) or isinstance(self.rk_order, bool):
            raise ValueError(f"rk_order: must be 1, 2 or 3 (TVD Runge-Kutta), got {self.rk_order!r}")
        if not (isinstance(self.cfl, (int, float)) and math.isfinite(self.cfl) and 0 < self.cfl <= 1):
            raise ValueError(f"cfl: must be a number in (0, 1], got {self.cfl!r}")
        dt = str(np.dtype(self.dtype)) if self.dtype in ("float32", "float64", np.float32, np.float64) else None
        if dt is None:
            raise ValueError(f"dtype: must be 'float32' or 'float64', got {self.dtype!r}")
        object.__setattr__(self, "dtype", dt)
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"max_steps: must be a positive integer, got {self.max_steps!r}")

    @classmethod
    def with_accuracy(cls, accuracy: str, **kw) -> "SolverSettings":
        """``"low"`` (upwind1 + RK1), ``"medium"`` (ENO2 + RK2), ``"high"`` (ENO3 + RK3),
        ``"very_high"`` (WENO5 + RK3)."""
        table = {"low": ("upwind1", 1), "medium": ("eno2", 2), "high": ("eno3", 3), "very_high": ("weno5", 3)}
        if accuracy not in table:
            raise ValueError(f"accuracy: use one of {sorted(table)}, got {accuracy!r}")
        s, k = table[accuracy]
        return cls(scheme=s, rk_order=k, **kw)


@dataclass(frozen=True)
class Solution:
    """Result of :func:`solve`.

    times : the requested times (NumPy); values : V at those times, shape ``(len(times),) +
    grid.shape`` (only the requested times are stored); steps : time steps taken; converged :
    whether ``converge_tol`` stopped the run (then later entries repeat the stationary V);
    stop_time : the time reached; dt : the CFL step bound used.
    """

    times: np.ndarray
    values: jax.Array
    steps: int
    converged: bool
    stop_time: float
    dt: float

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

    x64 = settings.dtype == "float64"
    with jax.enable_x64(x64):
        dt_ = jnp.float64 if x64 else jnp.float32
        args = (
            jnp.asarray(values, dt_),
            jnp.asarray(t, dt_),
            None if target is None else jnp.asarray(target, dt_),
            None if constraint is None else jnp.asarray(constraint, dt_),
            None if fixed_mask is None else jnp.asarray(fixed_mask, bool),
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
        return Solution(t, out, int(steps), bool(conv), float(stop), float(dt))


def compiled_count() -> int:
    """Number of compiled solver programs in this process (to check that data changes don't
    recompile)."""
    return _solve_jit._cache_size()


def make_rate(grid: Grid, dynamics: Dynamics, settings: SolverSettings, coef, alphas, forward=False):
    """The spatial operator ``W -> LF rate`` (exposed for tests and custom integrators)."""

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
    """Dynamics coefficients and LF dissipation on the grid, and the CFL rate bound."""
    states = grid.states(jnp, dtype)
    coef = dynamics.coefficients(states)
    alphas = tuple(jnp.broadcast_to(jnp.asarray(a, dtype), grid.shape) for a in dynamics.dissipation(coef))
    inv = [1.0 / d for d in grid.spacings]
    if settings.hamiltonian is Dissipation.GLOBAL_LF:
        alphas = tuple(jnp.max(a) for a in alphas)
        bound = sum(a * k for a, k in zip(alphas, inv))
    else:
        bound = jnp.max(sum(a * k for a, k in zip(alphas, inv)))
    return coef, alphas, bound


@partial(
    jax.jit,
    static_argnames=("grid", "dynamics", "settings", "forward", "tube", "discount", "check_convergence"),
)
def _solve_jit(
    v0, times, target, constraint, fixed_mask, cscale, tol, *,
    grid, dynamics, settings, forward, tube, discount, check_convergence,
):
    dtype = v0.dtype
    coef, alphas, bound = tabulate(grid, dynamics, settings, dtype)
    bound = bound + discount
    dt_max = jnp.where(bound > 0, settings.cfl / jnp.maximum(bound, 1e-300 if dtype == jnp.float64 else 1e-30), jnp.inf)
    spatial = make_rate(grid, dynamics, settings, coef, alphas, forward)

    def rate(w):
        r = spatial(w)
        if discount:
            r = r - discount * w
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
        return w

    def interval(carry, pair):
        w, steps, conv0, reached0 = carry
        conv = conv0
        length = jnp.abs(pair[1] - pair[0])
        n = jnp.maximum(jnp.ceil(length / dt_max), 1).astype(jnp.int32)
        n = jnp.where(jnp.isfinite(dt_max), n, 1)
        dt = length / n

        def cond(c):
            k, _, s, cv = c
            return (k < n) & ~cv & (s < settings.max_steps)

        def body(c):
            k, w, s, _ = c
            wn = tvd_rk_step(w, dt, rate, project, settings.rk_order)
            cv = jnp.max(jnp.abs(wn - w)) <= tol * dt if check_convergence else jnp.bool_(False)
            return k + 1, wn, s + 1, cv

        k, w, steps, conv = jax.lax.while_loop(cond, body, (jnp.int32(0), w, steps, conv))
        this = jnp.where(k == n, pair[1], pair[0] + jnp.sign(pair[1] - pair[0]) * k * dt)
        reached = jnp.where(conv0, reached0, this)
        return (w, steps, conv, reached), w

    pairs = jnp.stack([times[:-1], times[1:]], axis=-1)
    init = (v0, jnp.int32(0), jnp.bool_(False), times[0])
    (w, steps, conv, reached), hist = jax.lax.scan(interval, init, pairs)
    out = jnp.concatenate([v0[None], hist], axis=0)
    return out, steps, conv, reached, dt_max
