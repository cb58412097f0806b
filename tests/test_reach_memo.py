"""Reach sets computed once per process for a table family (reachmpc.reachset.precompute.reach_tables):
a table that differs only in its value gets the same reach arrays as a fresh computation, and a
different [reach] section is computed anew."""

import numpy as np
import pytest

from reachmpc.reachset import precompute
from reachmpc.reachset.reach_sets import compute_reach_sets

from small_table import ROOT, SMALL


def _setup(**over):
    from reachmpc.reachset.job_config import load_config

    return precompute.make_setup(load_config(ROOT / "precompute/default.toml", {**SMALL, **over}))


def _fresh(setup):
    r, sc = setup.cfg.reach, setup.scenario
    axes = tuple(np.linspace(*getattr(r, n)) for n in ("u0", "v0", "r0"))
    sub = r.substeps or max(1, int(round(sc.mpc.T / r.segments / sc.dt)))
    return compute_reach_sets(sc.params, axes, setup.problem.tau_trim, sc.cost.R, sc.mpc.T, sub, r.segments,
                              r.levels, fine_u=r.fine_tau_u, fine_r=r.fine_tau_r)


def test_a_value_only_change_reuses_the_reach_sets_and_they_equal_a_fresh_computation(monkeypatch):
    monkeypatch.setattr(precompute, "_REACH_MEMO", {})
    a, _ = precompute.reach_tables(_setup(), progress=False)
    b, _ = precompute.reach_tables(_setup(**{"solver.horizon": 4.0}), progress=False)  # another value, same reach
    assert b is a and len(precompute._REACH_MEMO) == 1
    fresh = _fresh(_setup())
    for k, v in fresh.as_arrays().items():
        np.testing.assert_array_equal(getattr(b, k), v, err_msg=k)
    with pytest.raises(ValueError):  # the shared entry cannot be edited by one of its users
        b.endpoints[0, 0, 0, 0, 0] = 1.0


def test_another_reach_section_is_computed_anew(monkeypatch):
    monkeypatch.setattr(precompute, "_REACH_MEMO", {})
    a, _ = precompute.reach_tables(_setup(), progress=False)
    c, info = precompute.reach_tables(_setup(**{"reach.levels": 3}), progress=False)
    assert c is not a and len(precompute._REACH_MEMO) == 2
    assert c.controls.shape != a.controls.shape
    np.testing.assert_array_equal(c.endpoints, _fresh(_setup(**{"reach.levels": 3})).endpoints)
