"""Issue 14 items 4 and 6 (CLI): shipped precompute configs by name, ``simulate`` building or
reusing the default table through ``run``'s code path, named progress bars with stable totals,
local-update log lines that do not break the bars."""

import fnmatch
import json
import logging
import re
import shutil
import sys
import tomllib

import numpy as np
import pytest
import shapely
from small_table import ROOT, SMALL, build_small_table

import reachmpc.reachset.job_config as jc
import reachmpc.reachset.precompute as pc
from reachmpc.cli import configure_logging, main
from reachmpc.mission.config import ConfigError, as_dict
from reachmpc.mission.scenario import scenario_path
from reachmpc.reachset.tables import rebuild_command, sha256_file, shipped_config_names

PKG_CONFIGS = ROOT / "reachmpc" / "precompute_configs"


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("reachmpc: error: "), err
    return err[0]


# ------------------------------------------------------------------ configs as package data
def test_shipped_configs_resolve_by_name_and_ship_in_the_package():
    shipped = jc.shipped_configs()
    assert set(shipped) == {p.stem for p in PKG_CONFIGS.glob("*.toml")} and "default" in shipped
    assert all(p.resolve().parent == PKG_CONFIGS.resolve() for p in shipped.values())
    # the clone's precompute/ is that same folder (one copy), so the documented paths keep working
    assert (ROOT / "precompute").resolve() == PKG_CONFIGS.resolve()
    for name in ("default", "full6", "formation_n2"):  # a name and its path give the same job
        by_name, by_path = jc.load_config(name), jc.load_config(ROOT / "precompute" / f"{name}.toml")
        assert as_dict(by_name) == as_dict(by_path) and pc.make_setup(by_name).digest == pc.make_setup(by_path).digest
    # every file of the folder (scenarios too) is package data of the wheel
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["reachmpc"]
    pkg_root = ROOT / "reachmpc"
    for f in PKG_CONFIGS.rglob("*"):
        if f.is_file():
            rel = f.relative_to(pkg_root).as_posix()
            assert any(fnmatch.fnmatch(rel, g) for g in globs), f"{rel} is not package data"
    with pytest.raises(ConfigError, match=r"config 'nosuch'.*'default'"):
        jc.load_config("nosuch")


def test_rebuild_commands_name_configs_that_exist():
    """Every generated rebuild command names a shipped config whose name is the table's."""
    names = shipped_config_names()
    assert names["nauv3_h"] == "default" and names["nauv3"] == "default_stationary" and names["nauv6"] == "full6"
    for cfg_name, stem in names.items():
        cmd = rebuild_command("tables/x", {"config": {"name": cfg_name}})
        assert cmd == f"reachmpc precompute {stem} --out tables/x"
        assert jc.load_config(stem).name == cfg_name  # the command's config is that table's config
    assert rebuild_command("t", {"config": {"name": "mine"}}) == "reachmpc precompute CONFIG.toml --out t"


def test_precompute_by_name_on_the_command_line(tmp_path, capsys):
    over = [a for k, v in SMALL.items() for a in ("--set", f"{k}={json.dumps(v)}")]
    assert main(["precompute", "default", "--out", str(tmp_path / "t"), "--quiet", *over]) == 0
    m = json.loads((tmp_path / "t/manifest.json").read_text())
    assert m["config"]["name"] == "nauv3_h" and m["command"].startswith("reachmpc precompute default --out ")
    capsys.readouterr()
    assert main(["precompute", "nosuch", "--out", str(tmp_path / "u"), "--quiet"]) == 2
    assert "one of ['default'," in _one_line_error(capsys) and not (tmp_path / "u").exists()


# ------------------------------------------------------------ simulate builds like run does
@pytest.fixture
def small_default(monkeypatch):
    """The CLI's default table job, made small (the real one takes ~15-30 s)."""
    real = jc.load_config
    builds = []
    run = pc.run_precompute

    def counting(cfg, out, **kw):
        builds.append(out)
        return run(cfg, out, **kw)

    monkeypatch.setattr(jc, "load_config", lambda path=None, overrides=None: real(
        ROOT / "precompute/default.toml", SMALL) if path is None else real(path, overrides))
    monkeypatch.setattr(pc, "run_precompute", counting)
    return builds


def _short_scenario(tmp_path):
    """The embedded side_by_side mission cut to 3 s (6 MPC steps); the default table fits it."""
    body = scenario_path("side_by_side").read_text()
    assert "duration = 200.0" in body
    p = tmp_path / "short.toml"
    p.write_text(body.replace("duration = 200.0", "duration = 3.0"))
    return p


def test_simulate_builds_and_reuses_the_default_table_like_run(small_default, tmp_path, capsys):
    sc, table = _short_scenario(tmp_path), tmp_path / "tables" / "default"
    sim = ["simulate", str(sc), "--controller", "reachset", "--table", str(table), "--quiet"]
    assert main(sim + ["--out", str(tmp_path / "r1")]) == 0  # a fresh clone: no table yet
    assert small_default == [table] and "built value and reach-set table" in capsys.readouterr().out
    before = {p.name: sha256_file(p) for p in table.iterdir()}
    assert main(sim + ["--out", str(tmp_path / "r2")]) == 0
    assert len(small_default) == 1 and "using value and reach-set table" in capsys.readouterr().out
    run = ["run", str(sc), "--controllers", "reachset", "--table", str(table), "--quiet", "--out", str(tmp_path / "r3")]
    assert main(run) == 0 and len(small_default) == 1  # run reuses what simulate built: one code path
    assert "reusing value and reach-set table" in capsys.readouterr().out
    assert {p.name: sha256_file(p) for p in table.iterdir()} == before
    # a folder that is not a table: refused in one line, left as it is
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    assert main(["simulate", str(sc), "--controller", "reachset", "--table", str(junk), "--quiet",
                 "--out", str(tmp_path / "r4")]) == 2
    assert "--rebuild" in _one_line_error(capsys) and (junk / "notes.txt").read_text() == "mine"
    assert len(small_default) == 1


def test_simulate_uses_a_users_own_valid_table_as_it_is(tmp_path, capsys):
    mine = build_small_table(tmp_path / "mine", **{"solver.max_time": 20.0})  # not the default config
    before = {p.name: sha256_file(p) for p in mine.iterdir()}
    assert main(["simulate", str(_short_scenario(tmp_path)), "--controller", "reachset", "--table", str(mine),
                 "--quiet", "--out", str(tmp_path / "r")]) == 0
    assert "using value and reach-set table" in capsys.readouterr().out
    assert {p.name: sha256_file(p) for p in mine.iterdir()} == before


# ------------------------------------------------------------------ progress bars and logs
def _bar_counts(err, name):
    """``(n, N)`` of every draw of the bar called ``name`` (tqdm redraws with carriage returns)."""
    parts = [s for s in re.split(r"[\r\n]", err) if s.startswith(name)]
    return [(int(m.group(1)), int(m.group(2))) for s in parts for m in [re.search(r"\| *(\d+)/(\d+) ", s)] if m]


def _bar_totals(err, name):
    return [N for _, N in _bar_counts(err, name)]


def test_run_names_its_progress_bars_and_their_totals_stay(tmp_path, capsys):
    sc = _short_scenario(tmp_path)  # 3 s at T = 0.5 s: 6 MPC steps
    assert main(["run", str(sc), "--controllers", "lqmpc", "los", "--out", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    for k, name in enumerate(("lqmpc", "los"), 1):
        totals = _bar_totals(err, f"[{k}/2] simulate side_by_side / {name}")
        assert totals and set(totals) == {6}, (name, totals)


def test_the_hjb_bar_keeps_its_total_until_it_finishes(tmp_path, capsys):
    few_cells = {"reach.u0": [0.8, 1.2, 3], "reach.v0": [-0.1, 0.1, 3], "reach.r0": [-0.1, 0.1, 3]}
    pc.run_precompute(jc.load_config(ROOT / "precompute/default_stationary.toml", {**SMALL, **few_cells}), tmp_path / "t",
                      progress=True, log=lambda *a: None)
    counts = _bar_counts(capsys.readouterr().err, "value function: HJB solve")
    max_total = int(np.ceil(SMALL["solver.max_time"] / SMALL["solver.chunk_time"]))
    chunks = json.loads((tmp_path / "t/manifest.json").read_text())["summary"]["chunks"]
    assert chunks < max_total  # converged early: the case where the total used to jump
    first = next(i for i, (_, N) in enumerate(counts) if N != max_total)
    assert first > 0 and all(N == max_total for _, N in counts[:first])  # fixed while it runs
    assert all(c == (chunks, chunks) for c in counts[first:]), counts  # then drawn full, once done


def test_local_update_logs_start_and_end_between_the_bars(capsys):
    """``reachmpc.local_update`` INFO lines: one when the update starts, one when it ends, printed
    through tqdm (above a live bar) by the CLI's logging set-up; --quiet hides them."""
    from tqdm import tqdm

    from reachmpc import hjb
    from reachmpc.mission.scenario import load_scenario
    from reachmpc.reachset.local_update import LocalUpdater
    from reachmpc.reachset.problems import make_problem

    sc = load_scenario(scenario_path("triangle_obstacle"))
    problem = make_problem("kinematic3", sc, 0.0)
    grid = hjb.Grid.from_bounds([-15, -15, -np.pi], [15, 15, np.pi], [21, 21, 12], periodic=[2])
    up = LocalUpdater(problem, grid, np.zeros(grid.shape), discount=0.1, sub_shape=(13, 13, None),
                      dynamics=problem.hjb_dynamics(), on_overflow="report")

    def pose(tau):
        tau = np.asarray(tau, float)
        return np.stack([tau, np.zeros_like(tau)], -1), np.zeros_like(tau)

    far = shapely.box(500, 500, 504, 504)  # never near the slot: the update ends at once
    configure_logging(quiet=False)
    try:
        with tqdm(total=3, desc="simulate", file=sys.stderr) as bar:
            bar.update(1)
            lv = up.update(far, pose, 2.5, np.zeros(3))
        err = capsys.readouterr().err
        lines = [ln for ln in re.split(r"[\r\n]", err) if ln.startswith("reachmpc.local_update: ")]
        assert len(lines) == 2 and "t = 2.50 s: started" in lines[0], lines
        assert "t = 2.50 s: done in" in lines[1] and f"grid {lv.stats['grid']}" in lines[1]
        configure_logging(quiet=True)
        up.update(far, pose, 3.0, np.zeros(3))
        assert "reachmpc.local_update" not in capsys.readouterr().err
    finally:
        logging.getLogger("reachmpc").setLevel(logging.NOTSET)


def _columns(line):
    """``{end column: text}`` of the space-separated cells of a fixed-width line."""
    return {m.end(): m.group(0) for m in re.finditer(r"\S+(?: \S+)*", line)}


def test_every_printed_number_has_its_unit(tmp_path, capsys):
    """In the tables run prints, each numeric column has a unit: in its header (``min obst [m]``)
    or right under it in the units row, right-aligned with it."""
    assert main(["run", str(_short_scenario(tmp_path)), "--controllers", "lqmpc", "los", "--quiet",
                 "--out", str(tmp_path / "r")]) == 0
    lines = capsys.readouterr().out.splitlines()
    heads = [i for i, ln in enumerate(lines) if ln.startswith("controller")]
    assert len(heads) == 2
    for i in heads:
        head, units = _columns(lines[i]), _columns(lines[i + 1])
        assert all(u.startswith("[") and u.endswith("]") for u in units.values()), lines[i + 1]
        for end, text in head.items():
            if text != "controller":
                assert "[" in text or end in units, f"column '{text}' has no unit"
        assert set(units) <= set(head)  # every unit sits under a column


@pytest.mark.slow
def test_precompute_default_from_a_built_wheel(tmp_path):
    """A non-editable install: build the wheel (pip, build isolation), unpack it away from the
    clone and run ``reachmpc precompute default`` from it (the configs come from the wheel)."""
    import os
    import subprocess
    import zipfile

    src = tmp_path / "src"
    shutil.copytree(ROOT / "reachmpc", src / "reachmpc", ignore=shutil.ignore_patterns("__pycache__", "*.nb[ic]"))
    for f in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / f, src / f)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "w"), str(src)],
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        pytest.skip(f"pip could not build the wheel here (no index for the build requirements?): "
                    f"{r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
    (wheel,) = (tmp_path / "w").glob("reachmpc-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        z.extractall(tmp_path / "site")
    assert {f"reachmpc/precompute_configs/{p.name}" for p in PKG_CONFIGS.glob("*.toml")} <= names
    away = tmp_path / "away"
    away.mkdir()
    sets = [a for k, v in SMALL.items() for a in ("--set", f"{k}={json.dumps(v)}")]
    code = ("import sys, reachmpc; from reachmpc.cli import main; print(reachmpc.__file__); "
            f"sys.exit(main(['precompute', 'default', '--out', 'tab', '--quiet', *{sets!r}]))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], cwd=away, env={**env, "PYTHONPATH": str(tmp_path / "site")},
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0].startswith(str(tmp_path / "site"))  # the wheel's copy, not the clone
    shipped = tomllib.loads((PKG_CONFIGS / "default.toml").read_text())["name"]  # the wheel's default job
    assert json.loads((away / "tab/manifest.json").read_text())["config"]["name"] == shipped
