"""A small value / reach-set table for tests (a few seconds to build on 2 cores): the default
precompute job (``precompute/default.toml``, the side_by_side scenario, LAUV) on a coarse grid."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SMALL = {
    "grid.e_along": [-10.0, 10.0, 21], "grid.e_cross": [-10.0, 10.0, 21], "grid.e_psi": 16,
    "solver.chunk_time": 2.0, "solver.max_time": 40.0,
    "reach.u0": [0.4, 1.6, 4], "reach.v0": [-0.2, 0.2, 3], "reach.r0": [-0.4, 0.4, 5],
    "reach.levelset_cells": [], "reach.fine_tau_u": [-1.2, -0.6, 0.0, 0.6, 1.2],
    "reach.fine_tau_r": [-0.6, -0.2, 0.0, 0.2, 0.6],
}


def build_small_table(out, config="precompute/default.toml", **more):
    """Precompute the small table into ``out`` (overrides ``more`` on top of :data:`SMALL`) from
    ``config`` (default: the shipped default, the finite-horizon value of docs/design.md 7.3;
    ``precompute/default_stationary.toml``: the stationary discounted one)."""
    from reachmpc.reachset.job_config import load_config
    from reachmpc.reachset.precompute import run_precompute

    run_precompute(load_config(ROOT / config, {**SMALL, **more}), out, progress=False,
                   log=lambda *a: None)
    return Path(out)


def triangle_local_updater(on_overflow: str, rear_shift: int = 0):
    """The triangle mission's kinematic3 value on a coarse 31 x 31 x 16 grid (stationary, discount
    0.1, ENO2 + RK2) and a warmed-up :class:`LocalUpdater` on a 19 x 19 window of it, shared by the
    local-update tests (without the rear window unless ``rear_shift``: the tests of the centred and
    side windows put obstacles on the slot's path). Returns ``(scenario, problem, grid, V, updater)``."""
    import numpy as np

    from reachmpc import hjb
    from reachmpc.mission.scenario import load_scenario, scenario_path
    from reachmpc.reachset.local_update import LocalUpdater
    from reachmpc.reachset.problems import make_problem

    settings, discount = hjb.SolverSettings(scheme="eno2", rk_order=2), 0.1
    sc = load_scenario(scenario_path("triangle_obstacle"))
    problem = make_problem("kinematic3", sc, 0.0)
    grid = hjb.Grid.from_bounds([-15, -15, -np.pi], [15, 15, np.pi], [31, 31, 16], periodic=[2])
    dyn = problem.hjb_dynamics()
    sol = hjb.solve(grid, dyn, np.zeros(grid.shape), [0.0, -200.0], settings=settings, discount=discount,
                    converge_tol=0.05)
    V = np.asarray(sol.final)
    up = LocalUpdater(problem, grid, V, discount=discount, sub_shape=(19, 19, None), settings=settings,
                      dynamics=dyn, on_overflow=on_overflow, rear_shift=rear_shift)
    up.warmup(full=True)
    return sc, problem, grid, V, up
