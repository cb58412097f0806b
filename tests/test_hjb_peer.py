"""Cross-check against hj_reachability's Air3d (skipped when the peer is not installed)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from reachmpc.hjb.systems import air3d

hj = pytest.importorskip("hj_reachability")


def test_air3d_matches_hj_reachability():
    shape = (25, 20, 24)
    sol = air3d.solve(shape)
    ours = np.asarray(sol.final)
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.array(air3d.LO), np.array(air3d.HI)), shape, periodic_dims=2)
    v0 = jnp.linalg.norm(grid.states[..., :2], axis=-1) - air3d.RADIUS
    settings = hj.SolverSettings.with_accuracy("very_high", hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    peer = np.asarray(hj.step(settings, hj.systems.Air3d(), grid, 0.0, v0, -air3d.HORIZON, progress_bar=False))
    # the peer's CFL step (hj_reachability does not return it): per-node bounds
    # |f0_i| + |G_i| max|a| + |D_i| max|b|, dt = CFL / max_x sum_i alpha_i / dx_i, as ours
    X = np.asarray(grid.states)
    a = [np.abs(-air3d.V_A + air3d.V_B * np.cos(X[..., 2])) + np.abs(X[..., 1]) * air3d.TURN,
         np.abs(air3d.V_B * np.sin(X[..., 2])) + np.abs(X[..., 0]) * air3d.TURN, 2 * air3d.TURN]
    dt = 0.75 / np.max(sum(ai / dx for ai, dx in zip(a, np.asarray(grid.spacings))))
    assert sol.steps == int(math.ceil(air3d.HORIZON / dt))  # identical CFL bounds
    d = np.abs(ours - peer)
    assert d.mean() < 1e-3 and d.max() < 0.05
    assert abs(np.mean(ours <= 0) - np.mean(peer <= 0)) < 0.005
