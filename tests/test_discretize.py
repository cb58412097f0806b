"""Exact ZOH discretisation Phi(T), Psi(T) of eq. (2.4) against the nonlinear simulation."""

import numpy as np
from scipy.integrate import solve_ivp

from reachmpc.vehicle.discretize import discretize, linearize, zoh
from reachmpc.vehicle.model import LAUV, dynamics, rk4_step

T = 0.5


def simulate(x0, tau, T, n=400):
    x = np.asarray(x0, float)
    for _ in range(n):
        x = rk4_step(x, tau, T / n, LAUV)
    return x


def test_zoh_is_exact_for_a_linear_system():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6)) * 0.5
    B = rng.normal(size=(6, 2))
    c = rng.normal(size=6)
    x0, tau = rng.normal(size=6), rng.normal(size=2)
    dm = zoh(A, B, c, T)
    sol = solve_ivp(lambda t, x: A @ x + B @ tau + c, (0, T), x0, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(dm(x0, tau) - sol.y[:, -1])) < 1e-9


def test_small_perturbations_predicted_to_second_order():
    # About straight cruise (velocities at equilibrium) the nominal motion is the linearisation
    # point's own trajectory, so the prediction error of a perturbation eps*d is O(eps^2).
    u0 = 1.0
    x0 = np.array([3.0, -2.0, 0.4, u0, 0.0, 0.0])
    tau0 = np.array([LAUV.trim_thrust(u0), 0.0])
    dm = discretize(x0, tau0, T, LAUV)
    rng = np.random.default_rng(1)
    d = rng.normal(size=6)
    dtau = rng.normal(size=2)
    errs = []
    for eps in (1e-2, 5e-3, 2.5e-3):
        xp = x0 + eps * d
        taup = tau0 + eps * dtau
        errs.append(np.max(np.abs(dm(xp, taup) - simulate(xp, taup, T))))
    r1, r2 = errs[0] / errs[1], errs[1] / errs[2]
    assert 3.5 < r1 < 4.5 and 3.5 < r2 < 4.5, errs


def test_affine_term_away_from_equilibrium():
    # Not an equilibrium: without the affine term the model would be wrong at first order in T;
    # with it the one-step error shrinks like T^3.
    x0 = np.array([0.0, 0.0, 0.2, 1.1, 0.15, 0.1])
    tau0 = np.array([3.0, 1.0])
    errs = []
    for h in (0.05, 0.025, 0.0125):
        dm = discretize(x0, tau0, h, LAUV)
        errs.append(np.max(np.abs(dm(x0, tau0) - simulate(x0, tau0, h))))
    assert errs[0] / errs[1] > 6 and errs[1] / errs[2] > 6, errs
    A, B, c = linearize(x0, tau0, LAUV)
    assert np.allclose(A @ x0 + B @ tau0 + c, dynamics(x0, tau0, LAUV))


def test_batched_discretisation_matches_single():
    xs = np.array([[0, 0, 0.1, 1.0, 0, 0], [1, 2, -0.3, 0.8, 0.1, 0.05]])
    taus = np.array([[4.8, 0.0], [3.0, 0.5]])
    dmb = discretize(xs, taus, T, LAUV)
    for k in range(2):
        d1 = discretize(xs[k], taus[k], T, LAUV)
        assert np.allclose(dmb.Phi[k], d1.Phi) and np.allclose(dmb.Psi[k], d1.Psi)
        assert np.allclose(dmb.gamma[k], d1.gamma)


def test_compiled_discretisation_matches_numpy():
    """discretize_into (compiled, structured 6 x 9 Taylor) agrees with linearize + zoh to 1e-12
    on the operating range."""
    from reachmpc.vehicle.discretize import discretize_into
    from reachmpc.vehicle.model import REMUS100, packed_params

    rng = np.random.default_rng(5)
    for p in (LAUV, REMUS100):
        prm = packed_params(p)
        for _ in range(100):
            x = rng.normal(size=6) * [40.0, 40.0, 3.0, 0.5, 0.3, 0.3] + [0, 0, 0, 1.0, 0, 0]
            tau = rng.uniform([0.0, -4.4], [12.0, 4.4])
            for h in (0.05, 0.5):
                ref = discretize(x, tau, h, p, (0.1, -0.2))
                Phi, Psi, g = np.empty((6, 6)), np.empty((6, 2)), np.empty(6)
                discretize_into(x, tau, h, prm, 0.1, -0.2, Phi, Psi, g)
                np.testing.assert_allclose(Phi, ref.Phi, rtol=0, atol=1e-12)
                np.testing.assert_allclose(Psi, ref.Psi, rtol=0, atol=1e-12)
                np.testing.assert_allclose(g, ref.gamma, rtol=1e-12, atol=1e-12)
