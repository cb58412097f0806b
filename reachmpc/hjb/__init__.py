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

import importlib as _importlib

#: public name -> the submodule defining it; imported on first use (PEP 562), so that
#: ``reachmpc.hjb.settings`` (a config check, a table's digest) is read without importing JAX
_WHERE = {
    "BoundaryCondition": "boundary", "pad_axis": "boundary",
    "ControlLaw": "control", "optimal_control": "control",
    "ControlAffineDynamics": "dynamics", "Dynamics": "dynamics",
    "Grid": "grid",
    "Dissipation": "hamiltonian", "lax_friedrichs_rate": "hamiltonian",
    "Outside": "interpolation", "interpolate": "interpolation",
    "Scheme": "options", "one_sided_derivatives": "schemes",
    "SolverSettings": "settings",
    "Solution": "solver", "compiled_count": "solver", "make_rate": "solver", "solve": "solver",
    "tabulate": "solver",
    "tvd_rk_step": "time_integration",
}

__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        value = getattr(_importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
