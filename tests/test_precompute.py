"""The batch job: reduced configs, resume determinism, CLI, and V against brute-force rollouts."""

import json
import math

import numpy as np
import pytest

from reachmpc import cli, hjb
from reachmpc.mission.config import ConfigError
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.precompute import Interrupted, checkpoint_path, make_setup, run_precompute
from reachmpc.reachset.tables import load_table

SMALL = {  # a reduced default: seconds, not minutes
    "grid.e_along": [-8.0, 8.0, 17], "grid.e_cross": [-8.0, 8.0, 17], "grid.e_psi": 12,
    "solver.chunk_time": 2.0, "solver.max_time": 12.0,
    "reach.u0": [0.6, 1.4, 3], "reach.v0": [-0.1, 0.1, 3], "reach.r0": [-0.2, 0.2, 3],
    "reach.levelset_cells": [[1.0, 0.0, 0.0]], "reach.levelset_shape": [15, 15, 15],
    "job.checkpoint_chunks": 1,
}


def _run(out, **kw):
    return run_precompute(load_config("precompute/default.toml", SMALL), out, progress=False,
                          log=lambda *a: None, **kw)


def test_resume_after_interrupt_is_bit_identical(tmp_path):
    _run(tmp_path / "full")
    with pytest.raises(Interrupted):
        _run(tmp_path / "cut", max_chunks=2)
    assert checkpoint_path(tmp_path / "cut").is_file() and not (tmp_path / "cut").exists()
    _run(tmp_path / "cut", resume=True)
    a, b = (json.loads((tmp_path / n / "manifest.json").read_text()) for n in ("full", "cut"))
    # the default job marches its finite horizon (design 7.3) in chunks of chunk_time, the last one cut
    assert a["summary"]["chunks"] == b["summary"]["chunks"] == math.ceil(9.5 / SMALL["solver.chunk_time"])
    # the value-solve wall time of the resumed table counts the interrupted run's chunks too
    wa, wb = a["summary"]["wall_s"], b["summary"]["wall_s"]
    assert wa["value_all_runs"] == wa["value_this_run"] and wb["value_all_runs"] > wb["value_this_run"] > 0
    for key in a["arrays"]:
        assert a["arrays"][key]["sha256"] == b["arrays"][key]["sha256"], key
    for name in a["files"]:
        assert a["files"][name]["sha256"] == b["files"][name]["sha256"], name
    assert not checkpoint_path(tmp_path / "cut").exists()
    t = load_table(tmp_path / "cut")
    assert t.V.shape == (17, 17, 12) and t.u_opt.shape == (17, 17, 12, 2) and t.grad.shape == (17, 17, 12, 3)
    K = t.reach.controls.shape[0]  # the 9 x 9 box of constant inputs + the fine corrections near trim
    assert K > 81 and t.reach.endpoints.shape == (3, 3, 3, K, 6) and t.reach.controls.shape == (K, 1, 2)
    assert t.V.flags.c_contiguous and t.V.min() >= 0
    m = t.manifest
    for k in ("schema_version", "config", "model_params", "axes", "scheme", "reachmpc_version", "files"):
        assert k in m
    assert m["scheme"]["residual"] > 0 and m["axes"]["e_psi"]["periodic"]
    ls = m["reach"]["levelset_comparison"][0]
    assert ls["endpoints_in_levelset"] == 1.0  # the kinematic level set over-approximates


def test_resume_refuses_a_different_config(tmp_path):
    with pytest.raises(Interrupted):
        _run(tmp_path / "t", max_chunks=1)
    cfg = load_config("precompute/default.toml", {**SMALL, "solver.cfl": 0.5})
    with pytest.raises(ConfigError, match="different config"):
        run_precompute(cfg, tmp_path / "t", resume=True, progress=False, log=lambda *a: None)


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match=r"^grid\.e_psi: needs at least 4"):
        load_config("precompute/default.toml", {"grid.e_psi": 2})
    with pytest.raises(ConfigError, match="solver.bogus: unknown key"):
        load_config("precompute/default.toml", {"solver.bogus": 1})
    with pytest.raises(ConfigError, match="grid.u: required"):
        load_config(None, {"problem": "full6"})
    for name in ("default", "fine", "full6"):
        load_config(f"precompute/{name}.toml")


def test_cli_help_and_errors(capsys):
    with pytest.raises(SystemExit):
        cli.main(["precompute", "--help"])
    text = capsys.readouterr().out
    for opt in ("--out", "--resume", "--set", "--max-chunks", "--quiet"):
        assert opt in text
    assert cli.main(["precompute", "nope.toml", "--out", "/tmp/x"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_full6_uses_the_model_definition():
    from reachmpc.vehicle.model import LAUV, dynamics

    st = make_setup(load_config("precompute/full6.toml"))
    pr = st.problem
    rng = np.random.default_rng(0)
    e = rng.uniform([-5, -5, -3, 0.5, -0.2, -0.4], [5, 5, 3, 1.5, 0.2, 0.4], (50, 6))
    w = rng.uniform(pr.u_lb, pr.u_ub, (50, 2))
    got = pr.rhs(e, w)
    x = e.copy()
    x[:, :2] = 0.0
    ref = dynamics(x, w + np.array(pr.tau_trim), LAUV)
    ref[:, 0] -= pr.U_s  # omega_s = 0: the model's kinematics minus [U_s, 0]
    np.testing.assert_allclose(got, ref, atol=1e-12)


# ---------------------------------------------------------------- V against brute force
def test_value_matches_brute_force_rollouts(tmp_path):
    """V(e) <= cost of simulated feasible controls (+ tol) and within tol of the best sampled one.

    Problem: kinematic3 with omega_max = 0 (no disturbance, so V is a plain optimal cost),
    0.5 m / 15 deg grid. Samples per state: the table's own feedback and 24 perturbed copies
    (random piecewise-constant offsets, clipped to the control box). Rollouts: Heun, 0.05 s, 40 s
    plus the discounted tail exp(-lam 40) V(e(40)). Stated tolerance: 8 % + 0.5 (the monotone
    scheme's numerical diffusion biases V upward; measured up to 5 % on the default grid).
    """
    over = {**SMALL, "grid.e_along": [-10.0, 10.0, 41], "grid.e_cross": [-10.0, 10.0, 41], "grid.e_psi": 24,
            "solver.omega_max": 0.0, "solver.max_time": 80.0, "job.checkpoint_chunks": 1000,
            "reach.levelset_cells": []}
    run_precompute(load_config("precompute/default.toml", over), tmp_path / "v", progress=False, log=lambda *a: None)
    t = load_table(tmp_path / "v")
    st = make_setup(load_config("precompute/default.toml", over))
    pr, lam, grid = st.problem, st.discount, st.grid
    E = np.array([[3.0, 0.0, 0.0], [0.0, 3.0, 0.0], [-3.0, 2.0, 0.5], [2.0, -2.0, -1.0], [0.0, -2.0, 2.0]])
    M, dt, H = 25, 0.05, 40.0
    rng = np.random.default_rng(1)
    steps = int(H / dt)
    seg = int(2.0 / dt)
    noise = rng.normal(0, 1, (len(E), M, steps // seg + 1, 2)) * (np.array(pr.u_ub) - np.array(pr.u_lb)) * 0.15
    noise[:, 0] = 0.0  # sample 0: the pure feedback
    e = np.repeat(E[:, None], M, 1).reshape(-1, 3)
    J = np.zeros(len(e))

    def ctrl(e, k):
        w, _ = hjb.optimal_control(grid, st.dynamics, t.V.astype(np.float64), e, grad=t.grad.astype(np.float64))
        return np.clip(w + noise[:, :, k // seg].reshape(-1, 2), pr.u_lb, pr.u_ub)

    for k in range(steps):
        w = ctrl(e, k)
        k1 = pr.rhs(e, w)
        e2 = e + dt * k1
        J += np.exp(-lam * k * dt) * 0.5 * dt * (pr.running_cost(e, w) + np.exp(-lam * dt) * pr.running_cost(e2, w))
        e = e + 0.5 * dt * (k1 + pr.rhs(e2, w))
    tail, _ = t.value(e)
    J = (J + np.exp(-lam * H) * tail).reshape(len(E), M)
    V, out = t.value(E)
    assert not out.any()
    tol = 0.08 * J.min(1) + 0.5
    assert np.all(V <= J.min(1) + tol), (V, J.min(1))
    assert np.all(np.abs(V - J.min(1)) <= tol), (V, J.min(1))
    assert np.all(J[:, 1:].min(1) >= J[:, 0] - tol)  # perturbing the table's feedback does not pay
    # and the check can fail: V of a far state is not within tol of a near state's cost
    assert not np.all(np.abs(V[::-1] - J.min(1)) <= tol)


def test_default_job_is_the_finite_horizon_value_over_the_lq_mpc_time_to_go():
    # `reachmpc run` and the benchmarks use load_config(None): the shipped precompute/default.toml
    # (package data, no clone needed after `pip install .`), the finite-horizon value of docs/design.md
    # 7.3 over its scenario's N_p T - Delta, undiscounted; the stationary job is default_stationary.toml.
    from reachmpc.mission.config import as_dict
    from reachmpc.mission.scenario import load_scenario, scenario_path

    a, b = (as_dict(load_config(p)) for p in (None, "precompute/default.toml"))
    a.pop("base_dir"), b.pop("base_dir")
    assert a == b
    cfg = load_config(None)
    sc = load_scenario(scenario_path(cfg.scenario))
    assert cfg.solver.horizon == pytest.approx(sc.mpc.horizon * sc.mpc.T - sc.mpc.T)
    assert make_setup(cfg).discount == 0.0
    st = load_config("precompute/default_stationary.toml")
    assert st.solver.horizon is None and make_setup(st).discount == pytest.approx(1.0 / (sc.mpc.horizon * sc.mpc.T))
