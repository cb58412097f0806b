"""Solver behaviour: data changes never recompile, constraints, held values, tubes, discount,
dtypes, control extraction, dissipation bounds and bad-input errors."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachmpc import hjb
from reachmpc.vehicle.model import LAUV, control_affine


def box_holonomic():
    return hjb.ControlAffineDynamics(lambda x: jnp.zeros_like(x), np.eye(2), [-1, -1], [1, 1])


def small_grid(n=31):
    return hjb.Grid.from_bounds([-1, -1], [1, 1], [n, n])


def disc(grid, center, radius):
    X = grid.states()
    return np.linalg.norm(X - np.asarray(center), axis=-1) - radius


def test_changing_obstacle_does_not_recompile():
    grid, dyn = small_grid(), box_holonomic()
    v0 = disc(grid, (0.6, 0.0), 0.15)
    obstacle_a = -disc(grid, (0.0, 0.0), 0.2)  # allowed region: outside the disc (c < 0 there)
    obstacle_b = -disc(grid, (0.0, 0.4), 0.3)
    kw = dict(settings=hjb.SolverSettings(scheme="eno2", rk_order=2), tube="min_target")
    sol_a = hjb.solve(grid, dyn, v0, [0.0, -1.0], constraint=obstacle_a, **kw)
    compiled = hjb.compiled_count()
    sol_b = hjb.solve(grid, dyn, v0, [0.0, -1.0], constraint=obstacle_b, **kw)
    v0_moved = disc(grid, (-0.6, 0.2), 0.1)  # new target too
    sol_c = hjb.solve(grid, dyn, v0_moved, [0.0, -1.0], constraint=obstacle_b, target=v0_moved, **kw)
    assert hjb.compiled_count() == compiled
    assert np.max(np.abs(np.asarray(sol_a.final) - np.asarray(sol_b.final))) > 0.1
    for sol, obs in ((sol_a, obstacle_a), (sol_b, obstacle_b), (sol_c, obstacle_b)):
        v = np.asarray(sol.final)
        assert np.all(v >= obs - 1e-6)  # never below the constraint
        inside = obs > 0
        np.testing.assert_allclose(v[inside], np.maximum(v, obs)[inside])


def test_obstacle_blocks_reach():
    # Target on the right, a wall x in [-0.1, 0.1], |y| < 0.8 between: states behind the wall
    # need a detour, so their reach time grows compared with no obstacle.
    grid, dyn = small_grid(41), box_holonomic()
    X = grid.states()
    v0 = disc(grid, (0.7, 0.0), 0.1)
    wall = np.minimum(0.1 - np.abs(X[..., 0]), 0.8 - np.abs(X[..., 1]))  # > 0 inside the wall
    s = hjb.SolverSettings(scheme="eno2", rk_order=2)
    free = np.asarray(hjb.solve(grid, dyn, v0, [0.0, -1.3], settings=s, tube="min_target").final)
    blocked = np.asarray(hjb.solve(grid, dyn, v0, [0.0, -1.3], settings=s, tube="min_target", constraint=wall).final)
    j = np.argmin(np.abs(grid.coordinate_vectors[0] + 0.5))
    k = np.argmin(np.abs(grid.coordinate_vectors[1]))
    assert free[j, k] <= 0 < blocked[j, k]


def test_fixed_mask_holds_values():
    grid, dyn = small_grid(), box_holonomic()
    v0 = disc(grid, (0.0, 0.0), 0.3)
    mask = np.zeros(grid.shape, bool)
    mask[:5] = True
    mask[:, -4:] = True
    sol = hjb.solve(grid, dyn, v0, [0.0, -0.5], fixed_mask=mask, settings=hjb.SolverSettings(scheme="upwind1", rk_order=1))
    v = np.asarray(sol.final)
    np.testing.assert_array_equal(v[mask], v0.astype(np.float32)[mask])
    assert np.max(np.abs(v - v0)[~mask]) > 0.2


def test_tube_modes_monotone():
    grid, dyn = small_grid(), box_holonomic()
    v0 = disc(grid, (0.0, 0.0), 0.3)
    times = [0.0, -0.2, -0.4, -0.6]
    for tube in ("min_hamiltonian", "min_target"):
        vals = np.asarray(hjb.solve(grid, dyn, v0, times, tube=tube).values)
        assert vals.shape == (4,) + grid.shape
        assert np.all(np.diff(vals, axis=0) <= 1e-6)
        assert np.all(vals <= v0 + 1e-6)
    # Box control |u_i| <= 1: reach time to the origin region is the infinity norm distance.
    v = np.asarray(hjb.solve(grid, dyn, v0, [0.0, -0.3], tube="min_hamiltonian").final)
    X = grid.states()
    assert np.all(v[np.max(np.abs(X), -1) < 0.45] <= 0.0)
    assert np.all(v[np.linalg.norm(X, axis=-1) > 0.9] > 0.0)


def test_discounted_stationary_value():
    # No motion, running cost q(x): lam V = q, reached by running to convergence.
    q = lambda x: 1.0 + x[..., 0] ** 2
    dyn = hjb.ControlAffineDynamics(lambda x: jnp.zeros_like(x), np.zeros((2, 1)), [0.0], [0.0], running_cost=q)
    grid = small_grid(11)
    sol = hjb.solve(grid, dyn, np.zeros(grid.shape), [0.0, -100.0], discount=2.0, converge_tol=1e-7,
                    settings=hjb.SolverSettings(dtype="float64"))
    assert sol.converged and -100.0 < sol.stop_time < -5.0
    np.testing.assert_allclose(np.asarray(sol.final), q(grid.states()) / 2.0, rtol=1e-6)


def test_dtypes():
    grid, dyn = small_grid(11), box_holonomic()
    v0 = disc(grid, (0, 0), 0.3)
    assert hjb.solve(grid, dyn, v0, [0.0, -0.1]).final.dtype == jnp.float32
    assert hjb.solve(grid, dyn, v0, [0.0, -0.1], settings=hjb.SolverSettings(dtype="float64")).final.dtype == jnp.float64


def test_local_lf_step_not_smaller_than_global():
    grid = hjb.Grid.from_bounds([-1, -1], [1, 1], [21, 21])
    dyn = hjb.ControlAffineDynamics(lambda x: jnp.stack([x[..., 1], -x[..., 0]], -1), np.eye(2) * 0.5, [-1, -1], [1, 1])
    v0 = disc(grid, (0, 0), 0.3)
    loc = hjb.solve(grid, dyn, v0, [0, -0.5], settings=hjb.SolverSettings(hamiltonian="local_lf"))
    glo = hjb.solve(grid, dyn, v0, [0, -0.5], settings=hjb.SolverSettings(hamiltonian="global_lf"))
    assert loc.dt >= glo.dt and loc.steps <= glo.steps


def test_dissipation_is_tight_box_bound():
    rng = np.random.default_rng(0)
    G = rng.normal(size=(3, 2))
    dG = rng.normal(size=(3, 1))
    f0v = rng.normal(size=3)
    dyn = hjb.ControlAffineDynamics(lambda x: jnp.broadcast_to(jnp.asarray(f0v, x.dtype), x.shape), G,
                                    [-1.0, 0.0], [2.0, 0.5], d_G=dG, d_lb=[-0.3], d_ub=[0.7])
    coef = dyn.coefficients(jnp.zeros((1, 3)))
    alpha = np.array([np.asarray(a).reshape(-1)[0] for a in dyn.dissipation(coef)])
    verts = [np.array(v) for v in itertools.product([-1.0, 2.0], [0.0, 0.5], [-0.3, 0.7])]
    brute = np.max([np.abs(f0v + G @ v[:2] + dG @ v[2:]) for v in verts], axis=0)
    np.testing.assert_allclose(alpha, brute, rtol=1e-6)
    loose = np.abs(f0v) + np.abs(G) @ [2.0, 0.5] + np.abs(dG) @ [0.7]
    assert np.all(alpha <= loose + 1e-9)


def test_lauv_hamiltonian_and_control_match_brute_force():
    f0, G = control_affine(LAUV, xp=jnp)
    R = [1e-3, 5e-3]
    dyn = hjb.ControlAffineDynamics(f0, G, LAUV.tau_lb, LAUV.tau_ub, R=R, running_cost=lambda x: jnp.sum(x * x, -1))
    rng = np.random.default_rng(1)
    x = rng.normal(size=(5, 6))
    p = rng.normal(size=(5, 6)) * 10
    coef = dyn.coefficients(jnp.asarray(x))
    H = np.asarray(dyn.hamiltonian(coef, tuple(jnp.asarray(p[:, i]) for i in range(6))))
    u1 = np.linspace(LAUV.tau_lb[0], LAUV.tau_ub[0], 401)
    u2 = np.linspace(LAUV.tau_lb[1], LAUV.tau_ub[1], 401)
    U = np.stack(np.meshgrid(u1, u2, indexing="ij"), -1).reshape(-1, 2)
    Gn = np.asarray(G)
    for k in range(5):
        f = np.asarray(f0(jnp.asarray(x[k])))
        vals = p[k] @ f + (U @ Gn.T) @ p[k] + U**2 @ np.asarray(R) + np.sum(x[k] ** 2)
        assert H[k] <= vals.min() + 1e-6 * max(1, abs(vals.min()))
        assert H[k] >= vals.min() - 1e-3 * max(1, abs(vals.min()))
    u = dyn.optimal_control(dyn.coefficients(x, xp=np, drift=False), tuple(p[:, i] for i in range(6)), xp=np)
    s = p @ Gn
    np.testing.assert_allclose(u, np.clip(-s / (2 * np.asarray(R)), LAUV.tau_lb, LAUV.tau_ub))


def test_control_law_numpy_matches_jax():
    grid, dyn = small_grid(), box_holonomic()
    v = disc(grid, (0.2, -0.1), 0.2)
    pts = np.array([[0.8, 0.0], [-0.5, 0.5], [0.2, -0.9], [3.0, 3.0]])
    law = hjb.ControlLaw(grid, dyn, v)
    u_np, out_np = law(pts)
    u_jx, out_jx = jax.jit(lambda vv, pp: hjb.optimal_control(grid, dyn, vv, pp))(jnp.asarray(v), jnp.asarray(pts))
    assert isinstance(u_np, np.ndarray)
    np.testing.assert_allclose(u_np, np.asarray(u_jx), atol=1e-6)
    np.testing.assert_array_equal(out_np, [False, False, False, True])
    # Bang-bang towards the target centre.
    np.testing.assert_allclose(u_np[0], [-1, -1])
    np.testing.assert_allclose(u_np[1], [1, -1])


def test_running_cost_needs_min_mode_and_other_bad_dynamics():
    with pytest.raises(ValueError, match="control_mode"):
        hjb.ControlAffineDynamics(lambda x: x, np.eye(2), [-1, -1], [1, 1], R=[1, 1], control_mode="max")
    with pytest.raises(ValueError, match="u_lb/u_ub"):
        hjb.ControlAffineDynamics(lambda x: x, np.eye(2), [1, -1], [0, 1])
    with pytest.raises(ValueError, match="u_lb"):
        hjb.ControlAffineDynamics(lambda x: x, np.eye(2), [-1], [1])
    with pytest.raises(ValueError, match="R"):
        hjb.ControlAffineDynamics(lambda x: x, np.eye(2), [-1, -1], [1, 1], R=[-1, 0])
    with pytest.raises(ValueError, match="d_lb/d_ub"):
        hjb.ControlAffineDynamics(lambda x: x, np.eye(2), [-1, -1], [1, 1], d_G=np.eye(2))
    with pytest.raises(ValueError, match="G"):
        hjb.ControlAffineDynamics(lambda x: x, np.ones(3), [-1], [1])


def test_bad_solve_inputs():
    grid, dyn = small_grid(11), box_holonomic()
    v0 = disc(grid, (0, 0), 0.3)
    with pytest.raises(ValueError, match="values: shape"):
        hjb.solve(grid, dyn, v0[:-1], [0, -1])
    bad = v0.copy()
    bad[2, 3] = np.nan
    with pytest.raises(ValueError, match="values: contains NaN"):
        hjb.solve(grid, dyn, bad, [0, -1])
    with pytest.raises(ValueError, match="constraint: shape"):
        hjb.solve(grid, dyn, v0, [0, -1], constraint=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="times"):
        hjb.solve(grid, dyn, v0, [0, -1, 0.5])
    with pytest.raises(ValueError, match="times"):
        hjb.solve(grid, dyn, v0, [0])
    with pytest.raises(ValueError, match="fixed_mask"):
        hjb.solve(grid, dyn, v0, [0, -1], fixed_mask=np.zeros(grid.shape))
    with pytest.raises(ValueError, match="tube"):
        hjb.solve(grid, dyn, v0, [0, -1], tube="brt")
    with pytest.raises(ValueError, match="state_dim"):
        hjb.solve(hjb.Grid.from_bounds([0], [1], [11]), dyn, np.zeros(11), [0, -1])
    with pytest.raises(ValueError, match="scheme: unknown scheme 'weno7'"):
        hjb.SolverSettings(scheme="weno7")
    with pytest.raises(ValueError, match="hamiltonian"):
        hjb.SolverSettings(hamiltonian="roe")
    with pytest.raises(ValueError, match="rk_order"):
        hjb.SolverSettings(rk_order=4)
    with pytest.raises(ValueError, match="cfl"):
        hjb.SolverSettings(cfl=1.5)
    with pytest.raises(ValueError, match="dtype"):
        hjb.SolverSettings(dtype="float16")
    with pytest.raises(ValueError, match="discount"):
        hjb.solve(grid, dyn, v0, [0, -1], discount=-1.0)


def test_lauv_six_dimensional_value_function_smoke():
    # The NAUV model plugs in unchanged; cost-to-go of q(x) >= 0 and tau'R tau >= 0 stays >= 0.
    f0, G = control_affine(LAUV, xp=jnp)
    dyn = hjb.ControlAffineDynamics(f0, G, LAUV.tau_lb, LAUV.tau_ub, R=[1e-2, 1e-1],
                                    running_cost=lambda x: jnp.sum(x[..., :2] ** 2, -1))
    grid = hjb.Grid.from_bounds([-5, -5, 0, 0, -0.5, -0.5], [5, 5, 2 * np.pi, 2, 0.5, 0.5],
                                [5, 5, 6, 4, 3, 3], periodic=[2])
    sol = hjb.solve(grid, dyn, np.zeros(grid.shape), [0.0, -0.2], settings=hjb.SolverSettings(scheme="eno2", rk_order=2))
    v = np.asarray(sol.final)
    assert np.all(np.isfinite(v)) and v.min() > -1e-3 and v.max() > 0.1
    u, outside = hjb.ControlLaw(grid, dyn, v)(np.array([[1.0, 2.0, 0.3, 1.0, 0.0, 0.0]]))
    assert not outside.any()
    assert np.all(u >= LAUV.tau_lb - 1e-12) and np.all(u <= LAUV.tau_ub + 1e-12)
