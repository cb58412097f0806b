"""Air3d: the pursuit-evasion game of Mitchell's ToolboxLS ``air3D.m`` (also
``hj_reachability.systems.Air3d``), the standard cross-check for a level-set HJB solver.

Relative state ``(x, y, psi)`` of a pursuer in the evader's frame, speeds 5, turn rates 1,
capture radius 5, horizon 2.8 s, domain ``[-6, 20] x [-10, 10] x [0, 2 pi)`` with periodic
heading. As in hj_reachability the *evader* turn rate ``a`` is the control (maximising, it avoids
capture) and the pursuer turn rate ``b`` the disturbance (minimising)::

    xdot = -v_a + v_b cos psi + a y,   ydot = v_b sin psi - a x,   psidot = b - a.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from reachmpc import hjb

LO = (-6.0, -10.0, 0.0)
HI = (20.0, 10.0, 2 * math.pi)
V_A = V_B = 5.0
TURN = 1.0
RADIUS = 5.0
HORIZON = 2.8


def dynamics() -> hjb.ControlAffineDynamics:
    """The game's control-affine dynamics (evader maximises, pursuer minimises)."""

    def f0(x):
        psi = x[..., 2]
        return jnp.stack([-V_A + V_B * jnp.cos(psi), V_B * jnp.sin(psi), jnp.zeros_like(psi)], axis=-1)

    def G(x):  # evader turn rate a
        return jnp.stack([x[..., 1], -x[..., 0], -jnp.ones_like(x[..., 0])], axis=-1)[..., None]

    return hjb.ControlAffineDynamics(
        f0, G, [-TURN], [TURN], d_G=[[0.0], [0.0], [1.0]], d_lb=[-TURN], d_ub=[TURN],
        control_mode="max", disturbance_mode="min",
    )


def grid(shape) -> hjb.Grid:
    """The Air3d domain on ``shape`` nodes, periodic heading, "away from zero" ghost cells."""
    return hjb.Grid.from_bounds(LO, HI, shape, periodic=[2], boundary="away_from_zero")


def initial_value(g: hjb.Grid) -> np.ndarray:
    """Signed distance to the capture disc of radius 5 (the target set)."""
    return np.linalg.norm(g.states()[..., :2], axis=-1) - RADIUS


def solve(shape, hamiltonian: str = "local_lf", cfl: float = 0.75) -> hjb.Solution:
    """The backward reachable tube over ``HORIZON`` with WENO5 + TVD-RK3 (ToolboxLS settings)."""
    g = grid(shape)
    settings = hjb.SolverSettings(scheme="weno5", hamiltonian=hamiltonian, rk_order=3, cfl=cfl)
    return hjb.solve(g, dynamics(), initial_value(g), [0.0, -HORIZON], settings=settings, tube="min_hamiltonian")
