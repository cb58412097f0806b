"""The vehicle model (2.1): physics, one definition in NumPy and JAX, Jacobians."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reachmpc.vehicle.model import LAUV, REMUS100, control_affine, dynamics, get_params, jacobians, kinetic_energy, rk4_step

jax.config.update("jax_enable_x64", True)

PARAMS = [LAUV, REMUS100]


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_turn_slips_outward(p):
    # u > 0 and r > 0 (turning right in NED): the hull slips outward, vdot < 0.
    x = np.array([0.0, 0.0, 0.3, 1.0, 0.0, 0.2])
    assert dynamics(x, np.zeros(2), p)[4] < 0


state = st.tuples(
    st.floats(-2, 2), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)
).map(lambda v: np.array([0.0, 0.0, 0.0, *v]))


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
@settings(max_examples=40, deadline=None)
@given(x0=state)
def test_energy_never_increases_without_input(p, x0):
    x = x0.copy()
    e_prev = kinetic_energy(x, p)
    for _ in range(200):
        x = rk4_step(x, np.zeros(2), 0.02, p)
        e = kinetic_energy(x, p)
        assert e <= e_prev * (1 + 1e-12) + 1e-15
        e_prev = e


def test_energy_conserved_without_drag():
    p = LAUV.replace(X_u=0.0, Y_v=0.0, N_r=0.0, X_uu=0.0, Y_vv=0.0, N_rr=0.0)
    x = np.array([0.0, 0.0, 0.0, 1.0, 0.2, 0.3])
    e0 = kinetic_energy(x, p)
    for _ in range(500):
        x = rk4_step(x, np.zeros(2), 0.01, p)
    assert abs(kinetic_energy(x, p) - e0) < 1e-8 * e0


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_numpy_and_jax_agree(p):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 6))
    tau = rng.normal(size=(50, 2))
    f_np = dynamics(x, tau, p)
    f_jax = np.asarray(dynamics(jnp.asarray(x), jnp.asarray(tau), p, xp=jnp))
    assert np.max(np.abs(f_np - f_jax)) < 1e-12


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_jacobians_match_autodiff_and_finite_differences(p):
    rng = np.random.default_rng(1)
    for _ in range(10):
        x = rng.normal(size=6)
        tau = rng.normal(size=2)
        A, B = jacobians(x, tau, p)
        Aj = np.asarray(jax.jacfwd(lambda z: dynamics(z, jnp.asarray(tau), p, xp=jnp))(jnp.asarray(x)))
        Bj = np.asarray(jax.jacfwd(lambda w: dynamics(jnp.asarray(x), w, p, xp=jnp))(jnp.asarray(tau)))
        assert np.max(np.abs(A - Aj)) < 1e-12
        assert np.max(np.abs(B - Bj)) < 1e-12
        h = 1e-6
        Afd = np.stack([(dynamics(x + h * e, tau, p) - dynamics(x - h * e, tau, p)) / (2 * h) for e in np.eye(6)], -1)
        assert np.max(np.abs(A - Afd)) < 1e-6


def test_control_affine_split_reconstructs_dynamics():
    f0, G = control_affine(LAUV)
    rng = np.random.default_rng(2)
    x = rng.normal(size=(20, 6))
    tau = rng.normal(size=(20, 2))
    assert np.allclose(f0(x) + tau @ G.T, dynamics(x, tau, LAUV), atol=1e-13)


def test_batched_jacobians_equal_single():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 3, 6))
    A, B = jacobians(x, np.zeros(2), LAUV)
    assert A.shape == (4, 3, 6, 6) and B.shape == (4, 3, 6, 2)
    A1, _ = jacobians(x[2, 1], np.zeros(2), LAUV)
    assert np.array_equal(A[2, 1], A1)


def test_cruise_linearisation_is_unstable_in_sway_yaw():
    # shared/reference/vehicle_and_channel.md: the Munk moment makes straight cruise unstable.
    p = REMUS100
    x = np.array([0, 0, 0, 1.5, 0, 0.0])
    A, _ = jacobians(x, np.array([p.trim_thrust(1.5), 0.0]), p)
    assert np.max(np.linalg.eigvals(A).real) > 0.5


def test_parameter_validation_names_the_field():
    with pytest.raises(ValueError, match="'m' must be > 0"):
        LAUV.replace(m=-1.0)
    with pytest.raises(ValueError, match="X_uu"):
        LAUV.replace(X_uu=2.0)
    with pytest.raises(ValueError, match="finite"):
        LAUV.replace(I_zz=float("nan"))
    with pytest.raises(ValueError, match="unknown vehicle 'NAUV2'"):
        get_params("NAUV2")


def test_trim_thrust_holds_cruise():
    x = np.array([0, 0, 0, 1.2, 0, 0])
    tau = np.array([LAUV.trim_thrust(1.2), 0.0])
    assert abs(dynamics(x, tau, LAUV)[3]) < 1e-14


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_steady_sway_holds_the_sway_row_and_is_where_a_held_turn_settles(p):
    """VehicleParams.steady_sway zeroes the sway row of (2.1) for any surge and yaw rate (both signs,
    arrays), vanishes on a straight line, and is the sway a vehicle held at (u, r) settles to: the
    sway row alone, integrated from v = 0 with u and r frozen, converges to it."""
    u = np.array([0.3, 1.0, 1.6, 1.0, 0.9])
    r = np.array([0.05, -0.2, 0.3, 0.0, -0.0197])
    v = p.steady_sway(u, r)
    x = np.stack([0 * u, 0 * u, 0 * u, u, v, r], -1)
    assert np.max(np.abs(dynamics(x, np.zeros((5, 2)), p)[:, 4])) < 1e-12
    assert v[3] == 0.0 and np.all(np.sign(v[r != 0]) == -np.sign(r[r != 0]))  # slips outward
    z = x.copy()
    z[:, 4] = 0.0
    for _ in range(4000):  # 200 s of explicit Euler at 0.05 s on the sway row only
        z[:, 4] += 0.05 * dynamics(z, np.zeros((5, 2)), p)[:, 4]
    assert np.allclose(z[:, 4], v, atol=1e-9)
