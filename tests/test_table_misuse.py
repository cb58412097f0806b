"""Tables that cannot be mixed or misused (issue 13, item 3; issue 14, item 4's first part)."""

import json
import shutil

import pytest

from reachmpc.cli import main
from reachmpc.mission.config import ConfigError
from reachmpc.mission.scenario import load_scenario
from reachmpc.reachset.tables import TableError, load_table, sha256_file

from small_table import build_small_table


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return build_small_table(tmp_path_factory.mktemp("misuse") / "small")


@pytest.mark.parametrize("change, field", [
    ({"vehicle": {"name": "LAUV", "overrides": {"m": 20.0}}}, "vehicle.m"),
    ({"vehicle": {"name": "LAUV", "overrides": {"X_uu": -3.0}}}, "vehicle.X_uu"),
    ({"vehicle": {"name": "REMUS100"}}, "vehicle.name"),
    ({"mpc": {"T": 0.25}}, "mpc.T"),
    ({"mpc": {"horizon": 40}}, "mpc.horizon"),
    ({"cost": {"Q": [2.0, 1.0, 2.0]}}, "cost.Q"),
    ({"cost": {"R": [0.02, 0.4]}}, "cost.R"),
    ({"reference": {"kind": "sine", "wavelength": 100.0}}, "reference"),  # turns faster than omega_max
])
def test_a_table_refuses_a_scenario_it_was_not_built_for(small, change, field):
    spec = load_table(small).spec
    spec.check_scenario(load_scenario(None), small)  # the scenario it was built for passes
    with pytest.raises(ConfigError) as e:
        spec.check_scenario(load_scenario(change), small)
    msg = str(e.value)
    assert msg.startswith(f"{field}:") and "reachmpc precompute" in msg and "\n" not in msg, msg


def test_files_swapped_in_from_another_table_are_refused(small, tmp_path):
    other = build_small_table(tmp_path / "other", **{"solver.horizon": 6.0})  # another time-to-go (design 7.3)
    mixed = tmp_path / "mixed"
    shutil.copytree(small, mixed)
    shutil.copy(other / "value.h5", mixed / "value.h5")
    with pytest.raises(TableError, match="value.h5: .*(sha256|bytes)"):
        load_table(mixed)


def _snapshot(folder):
    return {p.name: sha256_file(p) for p in sorted(folder.iterdir())}


def test_run_never_overwrites_a_table_it_did_not_build(small, tmp_path, capsys):
    mine = tmp_path / "custom"
    shutil.copytree(small, mine)  # built by `reachmpc precompute`, not by run
    before = _snapshot(mine)
    rc = main(["run", "--table", str(mine), "--controllers", "reachset", "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--rebuild" in err and "\n" not in err, err
    assert _snapshot(mine) == before  # byte-identical
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    assert main(["run", "--table", str(junk), "--controllers", "reachset", "--out", str(tmp_path / "r"),
                 "--quiet"]) == 2
    assert (junk / "notes.txt").read_text() == "mine"


def test_run_reverifies_a_table_before_reuse(tmp_path, capsys, monkeypatch):
    """A table run built is reused only while it verifies; an edited manifest is rebuilt."""
    import reachmpc.reachset.precompute as pc

    built = []
    real = pc.run_precompute

    def counting(cfg, out, **kw):
        built.append(out)
        return real(cfg, out, **kw)

    from small_table import ROOT, SMALL
    from reachmpc.reachset.job_config import load_config

    monkeypatch.setattr(pc, "run_precompute", counting)
    cfg = load_config(ROOT / "precompute/default.toml", SMALL)
    out = tmp_path / "t"
    assert pc.ensure_table(cfg, out, progress=False, log=lambda *a: None) == (out, False)
    assert pc.ensure_table(cfg, out, progress=False, log=lambda *a: None) == (out, True)
    m = json.loads((out / "manifest.json").read_text())
    m["spec"]["discount"] += 0.05  # (the default table is undiscounted, design 7.3: doubling 0 edits nothing)
    (out / "manifest.json").write_text(json.dumps(m))
    logs = []
    assert pc.ensure_table(cfg, out, progress=False, log=logs.append) == (out, False)
    assert "table_digest" in logs[0] and len(built) == 2
    load_table(out)


def test_two_jobs_that_need_one_table_at_once_build_it_once(monkeypatch, tmp_path):
    """Two callers of ensure_table on one folder at once (the main job beside a benchmark, CI's
    two lanes): the second waits for the first's build (it says so) and reuses that table, instead
    of both building into the same folder. Threads: each opens the lock file itself, so the flock
    excludes them like two processes."""
    import threading

    import reachmpc.reachset.precompute as pc
    from small_table import ROOT, SMALL
    from reachmpc.reachset.job_config import load_config

    real, inside, most, built = pc.run_precompute, [0], [0], []
    first_in = threading.Event()

    def counting(cfg, out, **kw):
        inside[0] += 1
        most[0] = max(most[0], inside[0])
        first_in.set()
        try:
            built.append(out)
            return real(cfg, out, **kw)
        finally:
            inside[0] -= 1

    monkeypatch.setattr(pc, "run_precompute", counting)
    cfg = load_config(ROOT / "precompute/default.toml", SMALL)
    out, results, logs = tmp_path / "t", {}, []

    def job(name, log):
        results[name] = pc.ensure_table(cfg, out, progress=False, log=log)

    a = threading.Thread(target=job, args=("a", lambda *m: None))
    a.start()
    assert first_in.wait(60), "the first job never started its build"
    b = threading.Thread(target=job, args=("b", logs.append))
    b.start()
    a.join(120)
    b.join(120)
    assert results == {"a": (out, False), "b": (out, True)} and built == [out] and most[0] == 1, (results, built)
    assert any("another process is building" in m for m in logs), logs
    load_table(out)
