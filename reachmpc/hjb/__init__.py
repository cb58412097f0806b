"""Level-set / HJB solver in JAX for seed eq. (2.8): value functions with running cost,
backward and forward reachable sets and tubes, state constraints as data.

Quick start::

    import jax.numpy as jnp
    from reachmpc import hjb
    grid = hjb.Grid.from_bounds([-1, -1], [1, 1], [81, 81])
    dyn = hjb.ControlAffineDynamics(lambda x: jnp.zeros_like(x), jnp.eye(2), [-1, -1], [1, 1])
    sol = hjb.solve(grid, dyn, v_terminal, [0.0, -0.5], settings=hjb.SolverSettings(scheme="weno5"))

See docs/hjb_solver.md for the conventions.
"""

from .boundary import BoundaryCondition, pad_axis
from .control import ControlLaw, optimal_control
from .dynamics import ControlAffineDynamics, Dynamics
from .grid import Grid
from .hamiltonian import Dissipation, lax_friedrichs_rate
from .interpolation import Outside, interpolate
from .schemes import Scheme, one_sided_derivatives
from .solver import Solution, SolverSettings, compiled_count, make_rate, solve, tabulate
from .time_integration import tvd_rk_step

__all__ = [
    "BoundaryCondition", "ControlAffineDynamics", "ControlLaw", "Dissipation", "Dynamics", "Grid",
    "Outside", "Scheme", "Solution", "SolverSettings", "compiled_count", "interpolate",
    "lax_friedrichs_rate", "make_rate", "one_sided_derivatives", "optimal_control", "pad_axis",
    "solve", "tabulate", "tvd_rk_step",
]
