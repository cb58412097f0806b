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
