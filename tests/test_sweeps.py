"""Monte Carlo sweeps (reachmpc.sim.experiments, issue 15 item 4): one JSON line per finished run,
resume after a kill, and the Dask backend, each giving the same results as one plain sweep."""

import importlib.util
import json

import pytest

from reachmpc.control.registry import factory
from reachmpc.mission.config import ConfigError
from reachmpc.sim import experiments
from reachmpc.sim.experiments import Cell, RunLog, run_cells, run_key, run_tasks

CELLS = [Cell("ideal", (0.0, 0.1)), Cell("none", (0.1, 0.02))]
SEEDS = [0, 1]
DURATION = 4.0


def _sweep(**kw):
    res = run_cells(factory("lqmpc"), CELLS, SEEDS, duration=DURATION, progress=False, **kw)
    return {k: v.to_json() for k, v in res.items()}


@pytest.fixture(scope="module")
def reference():
    """The sweep on joblib's default backend, two processes, nothing logged."""
    return _sweep(jobs=2)


def test_log_has_one_line_per_run_and_resume_skips_them(tmp_path, reference, monkeypatch):
    path = tmp_path / "runs.jsonl"
    with RunLog(path) as log:
        assert _sweep(jobs=1, log=log) == reference
    lines = [json.loads(s) for s in path.read_text().splitlines()]
    assert len(lines) == len(CELLS) * len(SEEDS)
    keys = {(d["key"]["mission"], d["key"]["controller"], d["key"]["seed"]) for d in lines}
    assert keys == {(c.label, "lqmpc", s) for c in CELLS for s in SEEDS}
    for d in lines:  # each line holds its run's metrics, equal to the reference's per-seed values
        cell = reference[d["key"]["mission"]]
        k = cell["seeds"].index(d["key"]["seed"])
        assert {m: v["values"][k] for m, v in cell["metrics"].items()} == d["record"]["metrics"]
    # a sweep killed after two runs, in the middle of writing the third line
    text = path.read_text().splitlines(keepends=True)
    path.write_text("".join(text[:2]) + text[2][: len(text[2]) // 2])
    with pytest.raises(ConfigError, match="--resume"):
        RunLog(path)  # never overwrites a log without being asked to continue it
    calls = []
    real = experiments.run_one
    monkeypatch.setattr(experiments, "run_one", lambda *a: calls.append(a[2]) or real(*a))
    with RunLog(path, resume=True) as log:
        assert len(log.records) == 2
        assert _sweep(jobs=1, log=log) == reference  # identical final results
    assert len(calls) == len(CELLS) * len(SEEDS) - 2  # only the missing runs ran
    assert len(path.read_text().splitlines()) == len(CELLS) * len(SEEDS)  # the half line replaced
    # nothing left to run: a second resume runs nothing
    calls.clear()
    with RunLog(path, resume=True) as log:
        assert _sweep(jobs=1, log=log) == reference
    assert calls == []


def test_records_are_keyed_by_the_scenario_run(tmp_path):
    """A record of another mission length is not reused for this one."""
    sc = Cell("ideal").scenario(experiments.load_scenario(experiments.scenario_path("side_by_side")))
    a, b = run_key("m", "lqmpc", 0, sc), run_key("m", "lqmpc", 0, sc.with_(duration=5.0))
    assert a["scenario"] != b["scenario"] and a == run_key("m", "lqmpc", 0, sc)
    with RunLog(tmp_path / "r.jsonl") as log:
        log.append(a, {"v": 0.1 + 0.2})
        out = run_tasks(lambda v: {"v": v}, [(a, (1.0,)), (b, (2.0,))], jobs=1, log=log)
    assert out == [{"v": 0.1 + 0.2}, {"v": 2.0}]  # the logged float back bit for bit; b ran
    with RunLog(tmp_path / "r.jsonl", resume=True) as log:
        assert log.get(a) == {"v": 0.30000000000000004} and log.get(b) == {"v": 2.0}


def test_records_are_keyed_by_the_code_that_made_them(tmp_path, monkeypatch):
    """A record made by other source (a default changed since: its options name only what was
    given) is run again, not reused; the same source reuses it."""
    sc = Cell("ideal").scenario(experiments.load_scenario(experiments.scenario_path("side_by_side")))
    a = run_key("m", "lqmpc", 0, sc)
    import reachmpc

    assert a["code"] == reachmpc._source_fingerprint()
    with RunLog(tmp_path / "r.jsonl") as log:
        log.append(a, {"v": 1.0})
    monkeypatch.setattr(reachmpc, "_source_fingerprint", lambda: "another-source")
    b = run_key("m", "lqmpc", 0, sc)
    assert b != a and b["code"] == "another-source"
    with RunLog(tmp_path / "r.jsonl", resume=True) as log:
        assert log.get(a) == {"v": 1.0} and log.get(b) is None
        out = run_tasks(lambda v: {"v": v}, [(b, (2.0,))], jobs=1, log=log)
    assert out == [{"v": 2.0}]


def test_bad_backend_options_are_one_line_errors():
    import argparse

    ap = argparse.ArgumentParser()
    experiments.add_sweep_arguments(ap)
    with pytest.raises(ConfigError, match="--resume: needs --runs"):
        experiments.sweep_options(ap.parse_args(["--resume"]))
    with pytest.raises(ConfigError, match="--scheduler: only with --backend dask"):
        experiments.sweep_options(ap.parse_args(["--scheduler", "tcp://x:1"]))
    with pytest.raises(ConfigError, match="unknown backend"):
        with experiments.parallel_backend("ray"):
            pass


@pytest.mark.skipif(importlib.util.find_spec("distributed") is None,
                    reason="dask.distributed not installed (pip install 'reachmpc[cluster]')")
def test_dask_backend_gives_identical_results(tmp_path, reference):
    path = tmp_path / "runs.jsonl"
    with RunLog(path) as log:
        assert _sweep(jobs=2, backend="dask", log=log) == reference
    assert len(path.read_text().splitlines()) == len(CELLS) * len(SEEDS)


def test_several_controllers_in_one_sweep_equal_one_sweep_each(reference):
    """run_cells_many: both controllers' runs in one pool, longest expected first, give the same
    records as one run_cells per controller (and the LQ MPC's equal the reference sweep's)."""
    los = factory("los")
    many = experiments.run_cells_many({"los": los, "lqmpc": factory("lqmpc")}, CELLS, SEEDS, jobs=2,
                                      duration=DURATION, progress=False)
    assert list(many) == ["los", "lqmpc"]
    assert {k: v.to_json() for k, v in many["lqmpc"].items()} == reference
    alone = run_cells(los, CELLS, SEEDS, jobs=1, duration=DURATION, progress=False)
    assert {k: v.to_json() for k, v in many["los"].items()} == {k: v.to_json() for k, v in alone.items()}


def test_cost_orders_the_hand_out_not_the_results(monkeypatch):
    """With ``cost`` the runs start longest first (stable among equal costs); the results still
    come back in the order of the tasks. The expected costs rank the controllers and scenarios
    as measured (LQ MPC > reach-set > line of sight; more vehicles and seconds cost more)."""
    started = []
    tasks = [({"k": i}, (c,)) for i, c in enumerate([1.0, 5.0, 2.0, 5.0, 0.5])]
    out = run_tasks(lambda c: started.append(c) or {"c": c}, tasks, jobs=1, cost=lambda c: c)
    assert out == [{"c": c} for _, (c,) in tasks]
    assert started == [5.0, 5.0, 2.0, 1.0, 0.5]
    sc = experiments.load_scenario(experiments.scenario_path("side_by_side"))
    est = {n: experiments.expected_run_s(factory(n), sc) for n in ("lqmpc", "reachset", "los")}
    assert est["lqmpc"] > est["reachset"] > est["los"] > 0
    assert experiments.expected_run_s(factory("los"), sc.with_(duration=2 * sc.duration)) == pytest.approx(
        2 * est["los"])


def _hold_memory(mb, seconds):
    """A task that keeps ``mb`` MB alive in its worker (as the per-process table cache does)."""
    import os
    import time

    import numpy as np

    _HELD.append(np.ones(mb * 131072))  # touched: counts in the RSS
    time.sleep(seconds)
    return {"pid": os.getpid()}


_HELD: list = []


def test_loky_workers_keep_their_caches():
    """A worker whose RSS grows by more than loky's 300 MB "leak" limit after its first task (a
    reach-set table family loaded after an LQ MPC run) is not restarted: every task runs in one
    of the two first workers."""
    tasks = [({"k": i}, (0 if i < 2 else 200, 0.4)) for i in range(8)]
    pids = {r["pid"] for r in run_tasks(_hold_memory, tasks, jobs=2)}
    assert len(pids) <= 2
