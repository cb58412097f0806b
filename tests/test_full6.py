"""The full six-state value table (issue 15 item 2; docs/design.md 8.7): its shipped config and a
tiny full6 build checked against the six-state discounted Riccati solution."""

import numpy as np
import pytest

from reachmpc.mission.config import ConfigError, as_dict
from reachmpc.reachset import lqr_core as lc
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.precompute import check_cost, estimate_cost, make_setup, run_precompute

#: a tiny full6 job: 7 x 7 x 12 x 5 x 3 x 5 nodes about the straight cruise, no slot turn, a fast
#: discount (1/s) so that it converges in about 12 s of solver time (a few seconds of wall time)
TINY = {
    "grid.e_along": [-3.0, 3.0, 7], "grid.e_cross": [-3.0, 3.0, 7], "grid.e_psi": 12,
    "grid.u": [0.7, 1.3, 5], "grid.v": [-0.1, 0.1, 3], "grid.r": [-0.2, 0.2, 5],
    "solver.omega_max": 0.0, "solver.discount": 1.0, "solver.chunk_time": 1.0, "solver.max_time": 60.0,
    "reach.u0": [0.8, 1.2, 3], "reach.v0": [-0.1, 0.1, 3], "reach.r0": [-0.2, 0.2, 3], "reach.levels": 2,
    "reach.levelset_cells": [], "reach.fine_tau_u": [0.0], "reach.fine_tau_r": [0.0],
}


def test_full6_config_is_a_two_million_point_job_that_runs_without_force():
    cfg = load_config("precompute/full6.toml")
    st = make_setup(cfg)
    assert st.grid.size >= 2_000_000 and st.grid.ndim == 6
    assert st.settings.scheme.value == "minmod2" and cfg.solver.converge_tol == 1e-3
    # the CFL step on a 3-node cut of the position / heading axes (same velocity axes: the bound is
    # the yaw-rate axis', |tau_r| / m33 at the actuator bound over its spacing; seconds, not the
    # full grid's tabulation), scaled to the full grid's points for the job's cost check
    cut = make_setup(load_config("precompute/full6.toml", {"grid.e_along": [-10.0, 10.0, 3],
                                                          "grid.e_cross": [-10.0, 10.0, 3], "grid.e_psi": 4}))
    est = estimate_cost(cut)
    est["max_wall_s"] *= st.grid.size / cut.grid.size
    est["points"] = st.grid.size
    check_cost(est, force=False)  # runs without --force
    p = st.scenario.params
    assert est["dt"] <= cfg.solver.cfl * st.grid.spacings[5] / (p.tau_r_max / p.m33) + 1e-12


def test_hamiltonian_key_leaves_older_digests_alone():
    """``solver.hamiltonian`` absent (None) is ``local_lf`` and is not part of the config data,
    so tables built before the key existed keep their digest; set, it changes job and digest."""
    base = load_config("precompute/default.toml")
    assert "hamiltonian" not in as_dict(base)["solver"]
    lf = make_setup(load_config("precompute/default.toml", {"solver.hamiltonian": "local_lf"}))
    lllf = make_setup(load_config("precompute/default.toml", {"solver.hamiltonian": "local_local_lf"}))
    st = make_setup(base)
    assert st.settings == lf.settings and st.settings.hamiltonian.value == "local_lf"
    assert lllf.settings.hamiltonian.value == "local_local_lf" and lllf.digest != st.digest
    assert lllf.spec.scheme.hamiltonian == "local_local_lf"
    with pytest.raises(ConfigError, match="hamiltonian"):
        load_config("precompute/default.toml", {"solver.hamiltonian": "central"})


def test_boundary_key_leaves_older_digests_alone():
    """``solver.boundary`` absent (None) is ``linear`` ghost cells and not part of the config data;
    ``riccati`` changes the digest and makes every non-periodic end of the solver's grid
    ``QUADRATIC`` with the problem's own Riccati quadratic; a bad value is one ConfigError line."""
    from reachmpc import hjb

    base = load_config("precompute/default.toml")
    assert "boundary" not in as_dict(base)["solver"]
    st, lin = make_setup(base), make_setup(load_config("precompute/default.toml", {"solver.boundary": "linear"}))
    ric = make_setup(load_config("precompute/default.toml", {"solver.boundary": "riccati"}))
    assert st.hjb_grid == lin.hjb_grid == st.grid and st.hjb_grid.far_field is None
    assert set(st.hjb_grid.boundary) == {hjb.BoundaryCondition.LINEAR, hjb.BoundaryCondition.PERIODIC}
    # the table's grid (spec.grid()) is the same; only the solve's ghost cells differ
    assert ric.digest != st.digest and ric.grid == st.grid and ric.hjb_grid.shape == st.grid.shape
    assert ric.hjb_grid.boundary == tuple(hjb.BoundaryCondition.PERIODIC if p else hjb.BoundaryCondition.QUADRATIC
                                          for p in st.grid.periodic)
    np.testing.assert_allclose(np.array(ric.hjb_grid.far_field[0]), lc.problem_core(ric.problem, ric.discount))
    with pytest.raises(ConfigError, match="^solver.boundary: unknown ghost-cell treatment 'mirror'"):
        load_config("precompute/default.toml", {"solver.boundary": "mirror"})


# the shipped full6 setting in the default run; the other Hamiltonian and the Riccati ghost cells with
# -m slow (CI time, 15 s; both are also checked against the Riccati value on the 4-state problem,
# tests/test_hjb_validation.py)
@pytest.mark.parametrize("hamiltonian,boundary,mean_tol,max_tol", [
    ("local_lf", "linear", 0.06, 0.16),
    pytest.param("local_local_lf", "linear", 0.03, 0.1, marks=pytest.mark.slow),
    pytest.param("local_lf", "riccati", 0.025, 0.1, marks=pytest.mark.slow)])
def test_tiny_full6_value_is_the_six_state_riccati_value_near_cruise(tmp_path, hamiltonian, boundary, mean_tol, max_tol):
    """Independent check of the 6-D solve (the shipped scheme, minmod2 + RK2, float32, with both
    LF variants): near the straight cruise the value is the discounted LQR cost-to-go ``x' P6 x``
    of the linearised vehicle (:func:`reachmpc.reachset.lqr_core.cores`, scipy's CARE; velocities
    as deviations from ``(U_s, 0, 0)``). Compared at the nodes with zero heading error,
    ``|e_along|, |e_cross| <= 1 m`` and every inner velocity node (``x' P6 x`` >= 5 % of its
    largest value there). Measured (2-core box, loaded), converged in 9 chunks either way: mean
    relative error 3.9 %, max 11.7 % with ``local_lf`` (the shipped full6 setting, biased high by
    its dissipation), 1.5 % / 6.3 % with ``local_local_lf`` (ENO2: the same to 0.1 %); with the
    headings +-30 deg as well 9.2 % / 7.6 % mean (the heading nonlinearity, sin and 1 - cos, and
    the 30 deg spacing). With the ``riccati`` ghost cells (``local_lf``): 1.6 % / 6.9 % at zero heading
    error, 6.9 % / 23 % within +-30 deg (the linear ghosts' 1 m boundary error no longer reaches the
    centre of this 7-node box)."""
    cfg = load_config("precompute/full6.toml", {**TINY, "solver.hamiltonian": hamiltonian, "solver.boundary": boundary})
    s = run_precompute(cfg, tmp_path / "t", progress=False, log=lambda *a: None)
    assert s["converged"] and s["residual"] < 1e-3
    tb = OnlineTable.from_tables(tmp_path / "t")
    _, P6 = lc.cores(tb.spec)
    x0 = lc._equilibrium(tb.spec.problem())
    q = lc.grid_quadratic(P6, tb.grid.coordinate_vectors, tb.periodic, x0)
    z = np.stack(np.meshgrid(*tb.grid.coordinate_vectors, indexing="ij"), -1) - x0
    z[..., 2] = (z[..., 2] + np.pi) % (2 * np.pi) - np.pi
    V = tb.V.astype(float)
    for psi, tol_mean, tol_max in ((0.01, mean_tol, max_tol), (0.6, 0.12, 0.4)):
        m = np.all(np.abs(z) <= np.array([1.01, 1.01, psi, 0.16, 0.11, 0.11]), -1)
        m &= q >= 0.05 * q[m].max()
        rel = np.abs(V[m] - q[m]) / q[m]
        assert m.sum() > 100 and rel.mean() <= tol_mean and rel.max() <= tol_max, (psi, rel.mean(), rel.max())
    assert V.min() >= 0 and V.flat[np.argmin(q)] < 0.01 * q[np.abs(z[..., 2]) < 0.01].max()
