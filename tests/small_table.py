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
