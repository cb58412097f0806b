"""The compiled twin of (2.1) (reachmpc.vehicle.model: dynamics_into, rk4_into, jacobians_into)
against the NumPy definition it copies: bit for bit on random states, both parameter sets."""

import numpy as np
import pytest

from reachmpc.vehicle.model import (LAUV, REMUS100, dynamics, dynamics_into, jacobians, jacobians_into,
                                    packed_params, rk4_into, rk4_step)


def states(rng, n):
    x = rng.normal(size=(n, 6)) * [40.0, 40.0, 4.0, 0.8, 0.4, 0.4]
    tau = np.column_stack([rng.uniform(-2.0, 14.0, n), rng.uniform(-5.0, 5.0, n)])
    return x, tau


@pytest.mark.parametrize("p", [LAUV, REMUS100])
def test_dynamics_and_rk4_bit_identical(p):
    rng = np.random.default_rng(11)
    x, tau = states(rng, 500)
    prm, cur = packed_params(p), (0.15, -0.25)
    f = np.empty((500, 6))
    for i in range(500):
        dynamics_into(x[i], tau[i], prm, *cur, f[i])
    np.testing.assert_array_equal(f, dynamics(x, tau, p, cur))
    accel = np.zeros((500, 6))
    accel[:, 3:] = rng.normal(0.0, 0.3, (500, 3))
    for dt in (0.05, 0.5):
        out = np.empty_like(x)
        rk4_into(x, tau, dt, prm, *cur, accel, out)
        np.testing.assert_array_equal(out, rk4_step(x, tau, dt, p, cur, accel))


@pytest.mark.parametrize("p", [LAUV, REMUS100])
def test_jacobians_bit_identical(p):
    rng = np.random.default_rng(12)
    x, tau = states(rng, 200)
    A_ref, B_ref = jacobians(x, tau, p)
    A, B = np.empty((6, 6)), np.empty((6, 2))
    for i in range(200):
        jacobians_into(x[i], packed_params(p), A, B)
        np.testing.assert_array_equal(A, A_ref[i])
        np.testing.assert_array_equal(B, B_ref[i])


def test_single_vehicle_wrapper_bit_identical():
    from reachmpc.vehicle.model import rk4_step_compiled

    rng = np.random.default_rng(13)
    x, tau = states(rng, 50)
    for i in range(50):
        for acc in (None, rng.normal(size=6)):
            np.testing.assert_array_equal(rk4_step_compiled(x[i], tau[i], 0.05, LAUV, (0.1, 0.0), acc),
                                          rk4_step(x[i], tau[i], 0.05, LAUV, (0.1, 0.0), acc))
