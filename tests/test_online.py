"""Online kernels against the solver's interpolation (an independent implementation)."""

import numpy as np

from reachmpc.hjb import Grid, interpolate
from reachmpc.reachset.kernels import blend_cells, cell_weights, interp_table


def test_numba_interpolation_matches_solver_interpolation():
    g = Grid.from_bounds([-10, -8, -np.pi], [10, 8, np.pi], [21, 17, 24], periodic=[2])
    rng = np.random.default_rng(0)
    V = rng.normal(size=g.shape)
    pts = rng.uniform([-12, -9, -7], [12, 9, 7], size=(500, 3))
    ref, outside = interpolate(g, V, pts, outside="clamp")
    val, excess = interp_table(V, np.array(g.lo), np.array(g.spacings), np.array(g.periodic), pts)
    assert np.max(np.abs(val - np.asarray(ref))) < 1e-12
    assert np.array_equal(excess > 0, np.asarray(outside))
    assert np.all(np.isfinite(val))


def test_interpolation_exact_on_multilinear_function():
    g = Grid.from_bounds([0, 0], [1, 2], [5, 9])
    X = g.states()
    V = 1 + 2 * X[..., 0] - X[..., 1] + 0.5 * X[..., 0] * X[..., 1]
    pts = np.random.default_rng(1).uniform([0, 0], [1, 2], size=(100, 2))
    val, ex = interp_table(V, np.array(g.lo), np.array(g.spacings), np.array(g.periodic), pts)
    f = 1 + 2 * pts[:, 0] - pts[:, 1] + 0.5 * pts[:, 0] * pts[:, 1]
    assert np.allclose(val, f, atol=1e-12) and np.all(ex == 0)


def test_cell_blend_reproduces_affine_data():
    axes = (np.linspace(0.4, 1.6, 7), np.linspace(-0.3, 0.3, 5), np.linspace(-0.4, 0.4, 5))
    U, Vv, R = np.meshgrid(*axes, indexing="ij")
    arr = (3 * U - 2 * Vv + R)[..., None] * np.ones(4)
    corners, w, clamped = cell_weights(axes, (1.03, 0.05, -0.12))
    assert not clamped and abs(w.sum() - 1) < 1e-12
    assert np.allclose(blend_cells(arr, corners, w), 3 * 1.03 - 0.1 - 0.12)
    _, _, clamped = cell_weights(axes, (2.0, 0.0, 0.0))
    assert clamped
