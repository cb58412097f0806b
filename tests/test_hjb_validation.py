"""Validation of reachmpc.hjb against exact solutions (shared/reference/hjb_validation.md)."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from reachmpc import hjb


class EuclideanBall(hjb.Dynamics):
    """xdot = u, ||u||_2 <= 1 (not a box: exercises the generic Dynamics interface)."""

    state_dim = 2

    def coefficients(self, x, xp=jnp, drift=True):
        return None

    def hamiltonian(self, coef, p):
        return -jnp.sqrt(p[0] ** 2 + p[1] ** 2)

    def dissipation(self, coef):
        return (1.0, 1.0)

    def optimal_control(self, coef, p, xp=jnp):
        n = xp.sqrt(p[0] ** 2 + p[1] ** 2) + 1e-300
        return xp.stack([-p[0] / n, -p[1] / n], axis=-1)


def holonomic_errors(scheme, rk, sizes=(41, 81, 161), forward=False):
    errs = []
    for n in sizes:
        grid = hjb.Grid.from_bounds([-1, -1], [1, 1], [n, n])
        r = np.linalg.norm(grid.states(), axis=-1)
        s = hjb.SolverSettings(scheme=scheme, rk_order=rk, cfl=0.5, dtype="float64")
        times = [0.0, 0.3] if forward else [0.0, -0.3]
        v = np.asarray(hjb.solve(grid, EuclideanBall(), r - 0.2, times, settings=s).final)
        exact = np.maximum(r - 0.3, 0) - 0.2
        band = (r >= 0.5) & (r <= 0.8)
        errs.append(np.mean(np.abs(v - exact)[band]))
    return np.array(errs)


@pytest.mark.parametrize(
    "scheme,rk,min_order", [("upwind1", 1, 0.9), ("eno2", 2, 1.8), ("eno3", 3, 2.5), ("weno5", 3, 2.7)]
)
def test_holonomic_convergence_order(scheme, rk, min_order):
    errs = holonomic_errors(scheme, rk)
    orders = np.log2(errs[:-1] / errs[1:])
    assert np.all(orders >= min_order), (errs, orders)


def test_forward_reach_set_holonomic():
    # Forward from the disc ||x|| <= r: phi(t) = max(||x|| - t, 0) - r as well.
    errs = holonomic_errors("eno2", 2, sizes=(41, 81), forward=True)
    assert errs[1] < errs[0] / 3 and errs[1] < 1e-3


def min_time(x1, x2):
    s = -x2 * np.abs(x2) / 2
    a = x2 + np.sqrt(np.maximum(4 * x1 + 2 * x2**2, 0))
    b = -x2 + np.sqrt(np.maximum(-4 * x1 + 2 * x2**2, 0))
    return np.where(x1 > s, a, np.where(x1 < s, b, np.abs(x2)))


def test_double_integrator_min_time_error_decreases():
    dyn = hjb.ControlAffineDynamics(
        lambda x: jnp.stack([x[..., 1], jnp.zeros_like(x[..., 0])], -1), [[0.0], [1.0]], [-1], [1]
    )
    errs = []
    for n in (41, 81, 161):
        grid = hjb.Grid.from_bounds([-2, -2], [2, 2], [n, n])
        X = grid.states()
        T = min_time(X[..., 0], X[..., 1])
        v = np.asarray(hjb.solve(grid, dyn, T - 0.2, [0.0, -0.5], settings=hjb.SolverSettings(dtype="float64")).final)
        box = (np.abs(X[..., 0]) <= 1) & (np.abs(X[..., 1]) <= 1)
        errs.append(np.mean(np.abs(v - (np.maximum(T - 0.5, 0) - 0.2))[box]))
    assert errs[0] > errs[1] > errs[2]
    assert np.log2(errs[0] / errs[2]) / 2 > 0.4  # Hoelder-1/2 kink: L1 order about 0.5-0.6
    assert errs[2] < 0.03


def test_lqr_value_matches_riccati():
    A = np.array([[0.0, 1.0], [-0.5, -0.2]])
    B = np.array([[0.0], [1.0]])
    Q = np.diag([1.0, 0.5])
    R = 0.8
    P = scipy.linalg.solve_continuous_are(A, B, Q, np.array([[R]]))
    dyn = hjb.ControlAffineDynamics(
        lambda x: x @ jnp.asarray(A.T), B, [-8.0], [8.0], R=[R],
        running_cost=lambda x: x[..., 0] ** 2 + 0.5 * x[..., 1] ** 2,
    )
    grid = hjb.Grid.from_bounds([-1, -1], [1, 1], [41, 41])
    X = grid.states()
    exact = np.einsum("...i,ij,...j->...", X, P, X)
    sol = hjb.solve(grid, dyn, np.zeros(grid.shape), [0.0, -40.0], settings=hjb.SolverSettings(dtype="float64"),
                    converge_tol=1e-6)
    assert sol.converged and sol.stop_time > -40.0
    v = np.asarray(sol.final)
    box = (np.abs(X[..., 0]) <= 0.5) & (np.abs(X[..., 1]) <= 0.5)
    assert np.max(np.abs(v - exact)[box]) / np.max(exact[box]) < 0.02
    # The extracted feedback is the LQR gain u = -R^-1 B'P x (bound never binds on the box).
    pts = np.array([[0.3, -0.2], [-0.4, 0.1], [0.1, 0.45]])
    u, outside = hjb.optimal_control(grid, dyn, v, pts)
    assert isinstance(u, np.ndarray) and not outside.any()
    np.testing.assert_allclose(u[:, 0], -(B.T @ P @ pts.T)[0] / R, atol=0.03)


def test_finite_horizon_lqr_riccati_ode():
    # -Pdot = A'P + PA - P B R^-1 B'P + Q, P(T) = 0, integrated by scipy; compare at 1 s to go.
    from scipy.integrate import solve_ivp

    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    R = 1.0

    def rhs(_, p):
        P = p.reshape(2, 2)
        return (A.T @ P + P @ A - P @ B @ B.T @ P / R + np.eye(2)).ravel()

    P1 = solve_ivp(rhs, (0, 1.0), np.zeros(4), rtol=1e-10, atol=1e-12).y[:, -1].reshape(2, 2)
    dyn = hjb.ControlAffineDynamics(lambda x: x @ jnp.asarray(A.T), B, [-8.0], [8.0], R=[R],
                                    running_cost=lambda x: jnp.sum(x * x, -1))
    grid = hjb.Grid.from_bounds([-1, -1], [1, 1], [41, 41])
    X = grid.states()
    sol = hjb.solve(grid, dyn, np.zeros(grid.shape), [0.0, -0.5, -1.0], settings=hjb.SolverSettings(dtype="float64"))
    assert sol.values.shape == (3, 41, 41)
    exact = np.einsum("...i,ij,...j->...", X, P1, X)
    box = (np.abs(X[..., 0]) <= 0.5) & (np.abs(X[..., 1]) <= 0.5)
    assert np.max(np.abs(np.asarray(sol.values[-1]) - exact)[box]) / np.max(exact[box]) < 0.02


@pytest.mark.parametrize("forward", [False, True])
def test_constant_velocity_convection(forward):
    a = np.array([0.7, -0.4])
    dyn = hjb.ControlAffineDynamics(lambda x: jnp.broadcast_to(jnp.asarray(a, x.dtype), x.shape),
                                    np.zeros((2, 1)), [0.0], [0.0])
    grid = hjb.Grid.from_bounds([0, 0], [2 * np.pi, 2 * np.pi], [64, 64], periodic=[0, 1])
    X = grid.states()
    v0 = np.sin(X[..., 0]) * np.cos(2 * X[..., 1])
    tau = 0.9
    times = [0.0, tau] if forward else [0.0, -tau]
    v = np.asarray(hjb.solve(grid, dyn, v0, times, settings=hjb.SolverSettings(dtype="float64")).final)
    shifted = X - a * tau if forward else X + a * tau
    exact = np.sin(shifted[..., 0]) * np.cos(2 * shifted[..., 1])
    assert np.max(np.abs(v - exact)) < 2e-4
    # The translate + interpolate path of the online stage reproduces the same values.
    interp, outside = hjb.interpolate(grid, v0, shifted.reshape(-1, 2))
    assert not outside.any()
    assert np.max(np.abs(interp.reshape(grid.shape) - v)) < 2e-2


def test_convection_nonperiodic_linear_boundary():
    # Affine data is transported exactly with linear-extrapolation ghost cells (inflow boundary).
    a = np.array([1.0, 0.5])
    dyn = hjb.ControlAffineDynamics(lambda x: jnp.broadcast_to(jnp.asarray(a, x.dtype), x.shape),
                                    np.zeros((2, 1)), [0.0], [0.0])
    grid = hjb.Grid.from_bounds([-1, -1], [1, 1], [21, 17])
    X = grid.states()
    v0 = 2 * X[..., 0] - 3 * X[..., 1] + 0.5
    v = np.asarray(hjb.solve(grid, dyn, v0, [0.0, -0.6], settings=hjb.SolverSettings(dtype="float64")).final)
    exact = 2 * (X[..., 0] + 0.6 * a[0]) - 3 * (X[..., 1] + 0.6 * a[1]) + 0.5
    np.testing.assert_allclose(v, exact, atol=1e-9)


def coupled_lqr(d, lam, ubound):
    """``d``-state LQR: d // 2 damped oscillators (position, velocity) coupled to the next one
    (an odd last state is a stable first-order lag driven by the first position), one input per
    oscillator on its velocity, ``l = x'Qx + u'Ru``, discount ``lam``. The discounted stationary
    value is ``x'Px`` with ``P`` from the algebraic Riccati equation of ``A - lam/2 I``
    (``lam V = H`` is ``(A - lam/2)'P + P(A - lam/2) - P B R^-1 B'P + Q = 0``)."""
    A = np.zeros((d, d))
    B = np.zeros((d, d // 2))
    for k in range(d // 2):
        A[2 * k, 2 * k + 1], A[2 * k + 1, 2 * k], A[2 * k + 1, 2 * k + 1] = 1.0, -0.5, -0.2
        B[2 * k + 1, k] = 1.0
    for k in range(d // 2 - 1):
        A[2 * k + 1, 2 * k + 2], A[2 * k + 3, 2 * k] = 0.3, 0.2
    if d % 2:
        A[d - 1, d - 1], A[d - 1, 0] = -0.5, 0.3
    q = np.linspace(1.0, 0.5, d)
    R = np.full(d // 2, 0.8)
    P = scipy.linalg.solve_continuous_are(A - 0.5 * lam * np.eye(d), B, np.diag(q), np.diag(R))
    m = d // 2
    dyn = hjb.ControlAffineDynamics(lambda x: x @ jnp.asarray(A.T, x.dtype), B, [-ubound] * m, [ubound] * m,
                                    R=list(R), running_cost=lambda x: (x * x * jnp.asarray(q, x.dtype)).sum(-1))
    return dyn, P, B, R


def lqr_errors(d, n, lam, ubound, hamiltonian, tol=1e-2, boundary="linear", half=0.5, dtype="float32"):
    """Mean and max of |V - x'Px| / x'Px on the inner box [-half, half]^d of [-1, 1]^d (nodes
    where x'Px is at least 5 % of its largest value there: at the origin both vanish).
    ``boundary="quadratic"``: ghost cells that follow the Riccati quadratic itself."""
    dyn, P, B, R = coupled_lqr(d, lam, ubound)
    far = (P, np.zeros(d)) if boundary == "quadratic" else None
    grid = hjb.Grid.from_bounds([-1.0] * d, [1.0] * d, [n] * d, boundary=boundary, far_field=far)
    X = grid.states()
    exact = np.einsum("...i,ij,...j->...", X, P, X)
    inner = np.all(np.abs(X) <= half, axis=-1)
    # the unconstrained LQR input never reaches the bound on the box (the exact solution holds)
    assert np.max(np.abs(X.reshape(-1, d) @ (B.T @ P).T / R)) < ubound
    s = hjb.SolverSettings(scheme="eno2", rk_order=2, hamiltonian=hamiltonian, dtype=dtype)
    sol = hjb.solve(grid, dyn, np.zeros(grid.shape), [0.0, -60.0], settings=s, discount=lam, converge_tol=tol)
    assert sol.converged
    sel = inner & (exact >= 0.05 * np.max(exact[inner]))
    rel = np.abs(np.asarray(sol.final) - exact)[sel] / exact[sel]
    return float(rel.mean()), float(rel.max())


def test_lqr_4_state_local_local_lf_small_grid():
    # Default-run check of the 4-state path on 11^4; the 21^4 goal is the slow test below.
    mean, mx = lqr_errors(4, 11, lam=0.5, ubound=8.0, hamiltonian="local_local_lf")
    assert mean < 0.01 and mx < 0.01, (mean, mx)  # measured 8e-4, 2.3e-3 (local_lf: 0.90, 2.8)


def test_lqr_4_state_quadratic_boundary_is_exact():
    # Ghost cells that continue V with the shape of x'Px (V - x'Px constant across the ends): V = x'Px
    # is then a fixed point of the discrete scheme (ENO2 is exact on quadratics, so p^- = p^+ and the
    # LF dissipation vanishes), and the solve reproduces the Riccati value on the WHOLE box, even
    # with the dissipative local LF that is off by 90 % with linear ghosts (test above).
    # (float64, stopped at |dV/dt| <= 1e-8: the error left is the stopping rule's)
    mean, mx = lqr_errors(4, 11, lam=0.5, ubound=8.0, hamiltonian="local_lf", boundary="quadratic", half=1.0,
                          tol=1e-8, dtype="float64")
    assert mx < 1e-6, (mean, mx)


def _bounded_double_integrator(boundary, n=41, lam=0.1, chunks=60):
    """``x1' = x2, x2' = u, |u| <= 1``, ``l = x1^2 + 0.1 x2^2 + 0.5 u^2`` on [-2, 2] x [-1, 1]:
    the actuator bound binds near the box, so V is not quadratic there, and at the ends the flow
    leaves the box. Returns the relative residual of each 2 s chunk (precompute's definition) and
    the last chunks' change at the node that moves most."""
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    P = scipy.linalg.solve_continuous_are(A - 0.5 * lam * np.eye(2), B, np.diag([1.0, 0.1]), np.diag([0.5]))
    grid = hjb.Grid.from_bounds([-2.0, -1.0], [2.0, 1.0], [n, n], boundary=boundary,
                                far_field=(P, [0.0, 0.0]) if boundary == "quadratic" else None)
    dyn = hjb.ControlAffineDynamics(lambda x: jnp.stack([x[..., 1], 0 * x[..., 0]], -1), B, [-1.0], [1.0], R=[0.5],
                                    running_cost=lambda x: x[..., 0] ** 2 + 0.1 * x[..., 1] ** 2)
    s = hjb.SolverSettings(scheme="minmod2", rk_order=2, hamiltonian="local_lf")
    sol = hjb.solve(grid, dyn, np.zeros(grid.shape, np.float32), np.linspace(0.0, -2.0 * chunks, chunks + 1),
                    settings=s, discount=lam)
    V = np.asarray(sol.values, np.float64)
    dV = np.diff(V, axis=0)
    res = np.abs(dV).max(axis=(1, 2)) / (2.0 * lam * np.abs(V[1:]).max(axis=(1, 2)))
    k = np.unravel_index(np.argmax(np.abs(dV[-1])), grid.shape)
    return res, dV[-10:, k[0], k[1]]


def test_quadratic_boundary_converges_where_linear_limit_cycles():
    # Linear extrapolation at an end where the flow leaves: the end node's left and right
    # derivatives coincide (no LF dissipation there) and its update is neutrally stable, damped by
    # the discount alone; with the control switching it keeps a limit cycle (measured: residual
    # 3.8e-4 .. 5.1e-4 from 16 s to 200 s in a 100-chunk run, the node next to the corner
    # (x1, x2) = (2, -1) changing sign chunk to chunk). V - x'Px held constant across the end: no
    # ghost value depends on an interior node, the end update is damped, and the same solve settles
    # to float32 round-off.
    res_lin, osc = _bounded_double_integrator("linear")
    res_q, _ = _bounded_double_integrator("quadratic")
    assert res_lin[-30:].min() > 1e-4, res_lin[-30:]  # stalled for the last 60 s
    assert np.sum(np.diff(np.sign(osc)) != 0) >= 3, osc  # oscillating, not a slow approach
    assert res_q[-10:].max() < 1e-8, res_q[-10:]


def test_quadratic_boundary_bad_input():
    with pytest.raises(ValueError, match="far_field: a 'quadratic' boundary needs"):
        hjb.Grid.from_bounds([0, 0], [1, 1], [5, 5], boundary="quadratic")
    with pytest.raises(ValueError, match="far_field: expected a finite"):
        hjb.Grid.from_bounds([0, 0], [1, 1], [5, 5], boundary="quadratic", far_field=(np.eye(3), [0, 0, 0]))
    with pytest.raises(ValueError, match="pad_axis"):
        hjb.pad_axis(jnp.zeros((4, 4)), 0, 2, hjb.BoundaryCondition.QUADRATIC)


@pytest.mark.slow
@pytest.mark.parametrize("d,n,lam,ubound,bound", [(4, 21, 0.1, 8.0, 0.01), (5, 11, 0.5, 8.0, 0.01)])
def test_lqr_4_and_5_state_riccati(d, n, lam, ubound, bound):
    # Issue 15 goal: 4-state LQR at 21^4, mean relative error <= 1 % on the inner half-box.
    mean, mx = lqr_errors(d, n, lam, ubound, "local_local_lf")
    assert mean <= bound, (mean, mx)
