"""The controller registry (reachmpc.control.registry): one picklable factory per controller."""

import pickle

import pytest

from reachmpc.control.interface import Controller
from reachmpc.control.registry import (CONTROLLERS, ControllerFactory, ReachSetFactory, UnknownController,
                                       factory, make_controllers)
from reachmpc.mission.scenario import load_scenario, scenario_path
from small_table import SMALL  # the shared small test table (tests/small_table.py)


@pytest.fixture(scope="module")
def triangle():
    return load_scenario(scenario_path("triangle_obstacle"))


def test_registry_lists_every_controller():
    assert set(CONTROLLERS) == {"lqmpc", "reachset", "los"}
    assert all(issubclass(f, ControllerFactory) and f.name == name for name, f in CONTROLLERS.items())


@pytest.mark.parametrize("name,options", [("lqmpc", {}), ("lqmpc", {"plan_steps": 4}),
                                          ("los", {"lookahead": 6.0})])
def test_factories_pickle_and_build_one_controller_per_vehicle(triangle, name, options):
    make = factory(name, **options)
    back = pickle.loads(pickle.dumps(make))
    assert back == make and back.kwargs == options
    ctrls = back(triangle)
    assert len(ctrls) == triangle.n == 3
    assert all(isinstance(c, Controller) and c.name == name for c in ctrls)
    assert len({id(c) for c in ctrls}) == 3  # fresh instances
    if name == "lqmpc" and options:
        assert all(c.plan_steps == 4 for c in ctrls)
    assert [type(c) for c in make_controllers(name, triangle, **options)] == [type(c) for c in ctrls]


def test_reachset_factory_pickles_without_loading_a_table(tmp_path):
    make = factory("reachset", table=str(tmp_path / "missing"), local_updates=False)
    assert isinstance(make, ReachSetFactory) and make.table == str(tmp_path / "missing")
    back = pickle.loads(pickle.dumps(make))
    assert back == make and back.kwargs == {"local_updates": False}


def test_unknown_controller():
    with pytest.raises(UnknownController, match="choose one of"):
        factory("pid")


def test_reachset_factory_builds_per_vehicle_on_one_cached_table(tmp_path, triangle):
    from reachmpc.control.registry import online_table
    from reachmpc.reachset.precompute import load_config, run_precompute

    out = tmp_path / "small"
    run_precompute(load_config("precompute/default.toml", SMALL), out, progress=False, log=lambda *a: None)
    make = pickle.loads(pickle.dumps(factory("reachset", table=str(out), local_updates=False)))
    ctrls = make(triangle)
    assert len(ctrls) == triangle.n and all(c.name == "reachset" for c in ctrls)
    assert all(c.table is online_table(str(out)) for c in ctrls)  # loaded once per process
    assert all(c.local_updates is False for c in ctrls)
    assert all(c.table is ctrls[0].table for c in make_controllers("reachset", triangle, table=str(out)))
