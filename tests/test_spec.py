"""The typed table contract (reachmpc.reachset.spec.TableSpec): round trips and self-sufficiency."""

import json
import shutil

import numpy as np

from reachmpc.mission.scenario import scenario_path
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.precompute import make_setup, run_precompute
from reachmpc.reachset.spec import TableSpec
from reachmpc.reachset.tables import load_table

SMALL = {
    "grid.e_along": [-8.0, 8.0, 17], "grid.e_cross": [-8.0, 8.0, 17], "grid.e_psi": 12,
    "solver.chunk_time": 2.0, "solver.max_time": 6.0,
    "reach.u0": [0.6, 1.4, 3], "reach.v0": [-0.1, 0.1, 3], "reach.r0": [-0.2, 0.2, 3],
    "reach.levelset_cells": [], "reach.fine_tau_u": [0.0], "reach.fine_tau_r": [0.0],
}


def test_spec_rebuilds_the_setup_and_round_trips_json():
    for path, over in (("precompute/default.toml", SMALL), ("precompute/yaw4.toml", {}), ("precompute/full6.toml", {})):
        st = make_setup(load_config(path, over))
        spec = st.spec
        again = TableSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
        assert again == spec
        assert spec.problem() == st.problem and spec.grid() == st.grid and spec.settings() == st.settings
        assert spec.discount == st.discount and spec.problem_name == st.problem.name
        assert spec.state_columns == st.problem.state_columns


def test_save_load_keeps_the_spec(tmp_path):
    cfg = load_config("precompute/default.toml", SMALL)
    run_precompute(cfg, tmp_path / "t", progress=False, log=lambda *a: None)
    t = load_table(tmp_path / "t")
    assert t.spec == make_setup(cfg).spec
    assert t.manifest["spec"]["problem_name"] == "kinematic3"
    assert [np.array_equal(a.coords, c) for a, c in zip(t.axes, t.spec.grid().coordinate_vectors)] == [True] * 3


def test_relative_scenario_table_works_online_from_another_directory(tmp_path, monkeypatch):
    job = tmp_path / "job"
    job.mkdir()
    shutil.copy(scenario_path("triangle_obstacle"), job / "my_scenario.toml")
    lines = ['name = "rel"', 'scenario = "my_scenario.toml"', 'problem = "kinematic3"', "[grid]",
             "e_along = [-14.0, 14.0, 15]", "e_cross = [-14.0, 14.0, 15]", "e_psi = 8", "[solver]",
             "chunk_time = 2.0", "max_time = 4.0", "[reach]", "u0 = [0.6, 1.4, 3]", "v0 = [-0.1, 0.1, 3]",
             "r0 = [-0.2, 0.2, 3]", "levelset_cells = []", "fine_tau_u = [0.0]", "fine_tau_r = [0.0]"]
    (job / "rel.toml").write_text("\n".join(lines) + "\n")
    monkeypatch.chdir(job)
    run_precompute(load_config("rel.toml"), tmp_path / "table", progress=False, log=lambda *a: None)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    (job / "my_scenario.toml").unlink()  # the online side must not need the scenario file
    tb = OnlineTable.from_tables(tmp_path / "table")
    up = tb.local_updater()
    assert up.grid == tb.spec.grid() and up.discount == tb.spec.discount
    assert up.problem == tb.spec.problem() and tb.spec.scenario == "triangle_obstacle"


def test_finite_horizon_table_refuses_a_scenario_with_another_time_to_go():
    """A finite-horizon table (docs/design.md 7.3) holds the cost-to-go over ``N_p T - Delta``; the
    embedded side_by_side mission (N_p = 20, T = 0.5 s) needs 9.5 s: accepted at 9.5 s, refused in
    one line naming ``solver.horizon`` and the rebuild command for any other horizon (stationary
    tables, horizon None, are not affected)."""
    import pytest

    from reachmpc.mission.config import ConfigError
    from reachmpc.mission.scenario import load_scenario

    sc = load_scenario(scenario_path("side_by_side"))
    assert sc.mpc.horizon * sc.mpc.T - sc.mpc.T == 9.5
    d = make_setup(load_config("precompute/default.toml", SMALL)).spec.to_dict()
    TableSpec.from_dict(d).check_scenario(sc, "tables/x")  # stationary: no horizon to compare
    TableSpec.from_dict({**d, "discount": 0.0, "horizon": 9.5}).check_scenario(sc, "tables/x")
    for h in (10.0, 5.0):
        with pytest.raises(ConfigError) as exc:
            TableSpec.from_dict({**d, "discount": 0.0, "horizon": h}).check_scenario(sc, "tables/x")
        msg = str(exc.value)
        assert msg.startswith(f"solver.horizon: the table tables/x holds the value over a {h:g} s time-to-go")
        assert "--set solver.horizon=9.5 --out tables/x" in msg and "\n" not in msg


def test_values_close_is_numpy_allclose_for_numbers_lists_and_arrays():
    """The one settings comparison of table checks (its plain-Python path for scalars and lists)
    against NumPy's allclose on random values near each other, at both tolerance pairs in use;
    strings and None compare by equality, different shapes are not close."""
    from reachmpc.reachset.spec import values_close

    rng = np.random.default_rng(3)
    for rtol, atol in ((1e-5, 1e-8), (1e-9, 1e-12)):
        for _ in range(400):
            b = float(rng.choice([0.0, 1.0, -3.5, 1e3, 1e-6]) * rng.uniform(0.5, 2.0))
            a = b + float(rng.choice([0.0, 1.0, -1.0])) * (atol + rtol * abs(b)) * float(rng.uniform(0.0, 2.0))
            want = bool(np.allclose(a, b, rtol=rtol, atol=atol))
            assert values_close(a, b, rtol, atol) == want
            assert values_close([a, b], [b, b], rtol, atol) == want
            assert values_close(np.array([a, b]), np.array([b, b]), rtol, atol) == want
    assert values_close("LAUV", "LAUV") and not values_close("LAUV", "REMUS100")
    assert values_close(None, None) and not values_close(None, 1.0)
    assert not values_close([1.0, 2.0], [1.0, 2.0, 3.0]) and not values_close(np.ones(2), np.ones((2, 1)))
