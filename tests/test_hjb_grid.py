"""Grid, ghost cells, upwind derivative orders and interpolation (never NaN, NumPy and JAX)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from reachmpc import hjb


def test_grid_layout_periodic_and_closed():
    g = hjb.Grid.from_bounds([-6, -10, 0], [20, 10, 2 * np.pi], [51, 40, 50], periodic=[2])
    assert g.ndim == 3 and g.periodic == (False, False, True)
    np.testing.assert_allclose(g.spacings, [26 / 50, 20 / 39, 2 * np.pi / 50])
    cv = g.coordinate_vectors
    assert cv[0][-1] == pytest.approx(20) and cv[2][-1] == pytest.approx(2 * np.pi - 2 * np.pi / 50)
    assert g.states().shape == (51, 40, 50, 3)
    assert hash(g) == hash(hjb.Grid.from_bounds([-6, -10, 0], [20, 10, 2 * np.pi], [51, 40, 50], periodic=[2]))


def test_grid_bad_input():
    with pytest.raises(ValueError, match="hi > lo"):
        hjb.Grid.from_bounds([0, 1], [1, 1], [5, 5])
    with pytest.raises(ValueError, match="lo: has 1 entries"):
        hjb.Grid.from_bounds([0], [1, 1], [5, 5])
    with pytest.raises(ValueError, match="shape: axis 1"):
        hjb.Grid.from_bounds([0, 0], [1, 1], [5, 2])
    with pytest.raises(ValueError, match="periodic: axis 3"):
        hjb.Grid.from_bounds([0, 0], [1, 1], [5, 5], periodic=[3])
    with pytest.raises(ValueError, match="boundary: unknown boundary condition 'mirror'"):
        hjb.Grid.from_bounds([0, 0], [1, 1], [5, 5], boundary="mirror")


@pytest.mark.parametrize("bc", ["linear", "away_from_zero", "constant", "periodic"])
def test_ghost_cells(bc):
    v = jnp.asarray([[1.0, 3.0, 6.0, 7.0]] * 2)
    p = np.asarray(hjb.pad_axis(v, 1, 2, hjb.BoundaryCondition(bc)))[0]
    expect = {
        "linear": [-3, -1, 1, 3, 6, 7, 8, 9],
        "away_from_zero": [5, 3, 1, 3, 6, 7, 8, 9],
        "constant": [1, 1, 1, 3, 6, 7, 7, 7],
        "periodic": [6, 7, 1, 3, 6, 7, 1, 3],
    }[bc]
    np.testing.assert_allclose(p, expect)


@pytest.mark.parametrize("scheme,order", [("upwind1", 1), ("eno2", 2), ("minmod2", 2), ("eno3", 3), ("weno5", 5)])
def test_one_sided_derivative_orders(scheme, order):
    errs = []
    with jax.enable_x64(True):
        for n in (32, 64):
            x = np.arange(n) * 2 * np.pi / n
            v = jnp.asarray(np.sin(x) + 0.5 * np.cos(2 * x))
            lo, hi = hjb.one_sided_derivatives(v, 0, 2 * np.pi / n, hjb.BoundaryCondition.PERIODIC, hjb.Scheme(scheme))
            exact = np.cos(x) - np.sin(2 * x)
            errs.append(max(np.max(np.abs(np.asarray(lo) - exact)), np.max(np.abs(np.asarray(hi) - exact))))
    assert np.log2(errs[0] / errs[1]) > order - 0.35, errs


def test_eno_weno_exact_for_polynomials():
    # ENO2 is exact for quadratics, ENO3 / WENO5 (smooth limit) for cubics, at interior nodes.
    with jax.enable_x64(True):
        x = np.linspace(-1, 1, 21)
        dx = x[1] - x[0]
        for scheme, poly, dpoly in [
            ("eno2", lambda t: 3 * t**2 - t, lambda t: 6 * t - 1),
            ("minmod2", lambda t: 3 * t**2 - t, lambda t: 6 * t - 1),
            ("eno3", lambda t: t**3 - 2 * t, lambda t: 3 * t**2 - 2),
        ]:
            lo, hi = hjb.one_sided_derivatives(jnp.asarray(poly(x)), 0, dx, hjb.BoundaryCondition.LINEAR,
                                               hjb.Scheme(scheme))
            np.testing.assert_allclose(np.asarray(lo)[4:-4], dpoly(x)[4:-4], atol=1e-10)
            np.testing.assert_allclose(np.asarray(hi)[4:-4], dpoly(x)[4:-4], atol=1e-10)


def test_minmod2_is_continuous_where_eno2_switches_stencil():
    """Second differences of opposite sign and nearly equal magnitude at a node: ENO2's
    smaller-magnitude choice jumps between them (by their sum) as one crosses the other; minmod2
    (0 there) moves by the size of the perturbation only (docs/design.md 8.7)."""
    with jax.enable_x64(True):
        out = {}
        for scheme in ("eno2", "minmod2"):
            got = []
            for eps in (-1e-7, 1e-7):
                # differences around node 3: D = 1, 2, 1, 2 + eps, ... -> c_lo = 1, c_mid = -1, c_hi = 1 + eps
                v = jnp.asarray(np.cumsum([0.0, 1.0, 2.0, 1.0, 2.0 + eps, 3.0, 4.0]))
                lo, hi = hjb.one_sided_derivatives(v, 0, 1.0, hjb.BoundaryCondition.LINEAR, hjb.Scheme(scheme))
                got.append(float(hi[2]))
            out[scheme] = abs(got[1] - got[0])
        assert out["eno2"] > 0.9 and out["minmod2"] < 1e-6, out


def grid3():
    return hjb.Grid.from_bounds([-1, 0, 0], [1, 2, 2 * np.pi], [9, 7, 12], periodic=[2])


def test_interpolation_exact_for_multilinear_and_periodic_wrap():
    g = grid3()
    X = g.states()
    f = lambda x: 1 + 2 * x[..., 0] - x[..., 1] + 0.5 * x[..., 0] * x[..., 1]
    v = f(X) + np.cos(X[..., 2]) * 0  # periodic axis constant
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, 0, -10], [1, 2, 10], size=(100, 3))
    val, out = hjb.interpolate(g, v, pts)
    assert isinstance(val, np.ndarray) and not out.any()
    np.testing.assert_allclose(val, f(pts), atol=1e-12)
    # Periodic axis: a node's value comes back at +/- one period.
    w = np.cos(X[..., 2]) + X[..., 0]
    node = X[3, 2, 5]
    for shift in (-2 * np.pi, 0.0, 4 * np.pi):
        val, out = hjb.interpolate(g, w, node + [0, 0, shift])
        assert not out and val == pytest.approx(w[3, 2, 5])


def test_interpolation_outside_policies_and_jax():
    g = grid3()
    X = g.states()
    v = 2 * X[..., 0] + X[..., 1]
    pts = np.array([[3.0, 1.0, 0.0], [0.0, -1.0, 1.0], [0.5, 1.5, 2.0]])
    clamped, out = hjb.interpolate(g, v, pts)
    np.testing.assert_array_equal(out, [True, True, False])
    np.testing.assert_allclose(clamped, [2 * 1 + 1, 0 + 0, 2.5])
    extrap, out2 = hjb.interpolate(g, v, pts, outside="extrapolate")
    np.testing.assert_allclose(extrap, [7.0, -1.0, 2.5])
    np.testing.assert_array_equal(out, out2)
    jval, jout = jax.jit(lambda vv, pp: hjb.interpolate(g, vv, pp))(jnp.asarray(v), jnp.asarray(pts))
    np.testing.assert_allclose(np.asarray(jval), clamped, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(jout), out)
    with pytest.raises(ValueError, match="outside"):
        hjb.interpolate(g, v, pts, outside="nan")
    with pytest.raises(ValueError, match="points"):
        hjb.interpolate(g, v, pts[:, :2])


coord = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(coord, coord, coord), min_size=1, max_size=8), st.sampled_from(["clamp", "extrapolate"]))
def test_interpolation_never_nan(points, policy):
    g = grid3()
    v = np.sin(g.states()).sum(-1)
    pts = np.array(points, dtype=np.float64)
    with np.errstate(all="ignore"):
        val, out = hjb.interpolate(g, v, pts, outside=policy)
    assert not np.any(np.isnan(val))
    if policy == "clamp":
        assert np.all(np.isfinite(val)) and np.all(np.abs(val) <= np.abs(v).max() + 1e-12)
    bad = ~np.all(np.isfinite(pts), axis=-1)
    assert np.all(out[bad])
    inside = np.all(np.isfinite(pts), -1) & (pts[:, 0] >= -1) & (pts[:, 0] <= 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= 2)
    assert not np.any(out[inside])
