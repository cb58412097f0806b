"""Optimal control from a value table: one-step argmin of the Hamiltonian at ``grad V``.

At a state ``x`` the feedback of the HJB (seed eq. 2.8) is ``u*(x) = argmin_u [grad V . f(x, u)
+ l(x, u)]`` (Bardi & Capuzzo-Dolcetta 1997, ch. III; Mitchell, ToolboxLS manual). ``grad V`` is
the central-difference gradient table interpolated multilinearly at ``x``.
"""

from __future__ import annotations

import numpy as np

from .dynamics import Dynamics
from .grid import Grid, _namespace
from .interpolation import interpolate


def optimal_control(grid: Grid, dynamics: Dynamics, values, states, *, grad=None,
                    outside="clamp", forward: bool = False):
    """Optimal control at ``states`` (shape ``batch + (ndim,)``) from the value table ``values``.

    Returns ``(u, outside_mask)``, ``u`` of shape ``batch + (control_dim,)``. NumPy in, NumPy out
    (no JAX dispatch); JAX arrays work inside ``jit``. Pass a precomputed ``grad =
    grid.gradient(values)`` to avoid recomputing it per call. ``forward=True`` for a value from a
    forward solve (the dynamics are then time-reversed).
    """
    xp = _namespace(values, states)
    states = xp.asarray(states)
    g = grid.gradient(xp.asarray(values), xp=xp) if grad is None else xp.asarray(grad)
    p, out = interpolate(grid, g, states, outside=outside)
    comps = tuple((-1 if forward else 1) * p[..., i] for i in range(grid.ndim))
    coef = dynamics.coefficients(states, xp=xp, drift=False)
    return dynamics.optimal_control(coef, comps, xp=xp), out


class ControlLaw:
    """NumPy feedback law ``x -> u*(x)`` from a value table (gradient precomputed once).

    ``law(states)`` returns ``(u, outside_mask)``; ``law.value(states)`` returns ``(V, outside)``.
    """

    def __init__(self, grid: Grid, dynamics: Dynamics, values, *, outside="clamp", forward=False):
        self.grid, self.dynamics, self.outside, self.forward = grid, dynamics, outside, forward
        self.values = np.asarray(values)
        grid.check_table(self.values, "values")
        self.grad = grid.gradient(self.values, xp=np)

    def __call__(self, states):
        return optimal_control(self.grid, self.dynamics, self.values, np.asarray(states, dtype=np.float64),
                               grad=self.grad, outside=self.outside, forward=self.forward)

    def value(self, states):
        return interpolate(self.grid, self.values, np.asarray(states, dtype=np.float64), outside=self.outside)
