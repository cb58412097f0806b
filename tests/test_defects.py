"""Regression tests for defects found by fuzzing (issue 16), one per item."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from reachmpc.control.lowlevel import cruise_lqr_gain
from reachmpc.mission.config import ConfigError
from reachmpc.mission.scenario import load_scenario
from reachmpc.sim.simulate import channel_config
from reachmpc.vehicle.discretize import linearize, zoh
from reachmpc.vehicle.model import LAUV, REMUS100


def _cruise(p, dt):
    x0 = np.array([0.0, 0.0, 0.0, p.u_cruise, 0.0, 0.0])
    return zoh(*linearize(x0, np.array([p.trim_thrust(p.u_cruise), 0.0]), p), dt)


@pytest.mark.parametrize("dt", [0.05, 0.5])
def test_cruise_gain_for_a_vehicle_without_linear_damping(dt):
    """REMUS 100 has no linear damping: its cruise linearisation conserves sway momentum
    (an uncontrollable mode at 1) and the plain DARE has no stabilising solution at T = 0.5."""
    D = _cruise(REMUS100, dt)
    K = cruise_lqr_gain(REMUS100, dt, (0.02, 0.2))
    rho = np.sort(np.abs(np.linalg.eigvals(D.Phi - D.Psi @ K)))
    assert np.all(np.isfinite(K))
    assert rho[-1] == pytest.approx(1.0, abs=1e-9)  # the conserved mode, untouched
    assert rho[-2] < 1.0  # every other mode stabilised
    # the conserved combination: left null vector of Phi - I and Psi
    w = np.array([0, 0, REMUS100.m11 * REMUS100.u_cruise, 0, REMUS100.m22, 0.0])
    np.testing.assert_allclose(w @ D.Psi, 0.0, atol=1e-12)
    np.testing.assert_allclose(w @ D.Phi, w, atol=1e-9)


def test_cruise_gain_of_a_damped_vehicle_is_the_plain_lqr():
    D = _cruise(LAUV, 0.5)
    Q, R = np.diag([1.0, 1.0, 10.0, 5.0, 1.0, 1.0]), np.diag([0.02, 0.2])
    P = solve_discrete_are(D.Phi, D.Psi, Q, R)
    K = np.linalg.solve(R + D.Psi.T @ P @ D.Psi, D.Psi.T @ P @ D.Phi)
    np.testing.assert_array_equal(cruise_lqr_gain(LAUV, 0.5, (0.02, 0.2)), K)


def test_mission_shorter_than_one_sampling_period_is_refused():
    with pytest.raises(ConfigError, match=r"duration.*sampling period"):
        load_scenario({"duration": 0.2, "mpc": {"T": 0.5}})
    assert load_scenario({"duration": 0.5, "mpc": {"T": 0.5}}).duration == 0.5


def test_channel_jitter_and_duplicates_from_the_scenario():
    sc = load_scenario({"channel": {"mode": "delay", "delay": 0.1, "jitter_std": 0.05, "duplicate_prob": 0.2}})
    cfg = channel_config(sc)
    assert cfg.jitter_std == 0.05 and cfg.duplicate_prob == 0.2
    for bad in ({"jitter_std": -1.0}, {"duplicate_prob": 1.5}):
        with pytest.raises(ConfigError, match=list(bad)[0]):
            load_scenario({"channel": bad})


# ------------------------------------------------------------------------ shared small table
import json  # noqa: E402
import shutil  # noqa: E402
import tomllib  # noqa: E402

from reachmpc.cli import main  # noqa: E402
from reachmpc.mission.scenario import scenario_path  # noqa: E402
from reachmpc.reachset.job_config import load_config  # noqa: E402
from reachmpc.reachset.precompute import Interrupted, estimate_cost, make_setup, run_precompute  # noqa: E402
from reachmpc.reachset.tables import TableError, load_table, sha256_array, sha256_file, table_digest  # noqa: E402

from small_table import ROOT, SMALL, build_small_table  # noqa: E402

CONFIG = str(ROOT / "precompute/default.toml")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return build_small_table(tmp_path_factory.mktemp("defects") / "small")


def _quiet(*a):
    pass


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("reachmpc: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


# ------------------------------------------------------------------------ item 3: precompute paths
def test_precompute_creates_missing_parents(tmp_path):
    out = tmp_path / "a" / "new" / "parent" / "NAME"
    with pytest.raises(Interrupted):
        run_precompute(load_config(CONFIG, SMALL), out, max_chunks=1, progress=False, log=_quiet)
    assert (out.parent / "NAME.checkpoint.npz").is_file()  # the first checkpoint was written


def test_precompute_out_naming_a_file_is_refused_and_left_untouched(tmp_path, capsys):
    f = tmp_path / "FILE"
    f.write_bytes(b"precious data")
    rc = main(["precompute", CONFIG, "--out", str(f), "--quiet"])
    assert rc == 2 and "existing file" in _one_line_error(capsys)
    assert f.read_bytes() == b"precious data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]


@pytest.mark.parametrize("n", ["0", "-1"])
def test_precompute_max_chunks_below_one_is_refused(tmp_path, capsys, n):
    rc = main(["precompute", CONFIG, "--out", str(tmp_path / "t"), "--max-chunks", n, "--quiet"])
    assert rc == 2 and "--max-chunks" in _one_line_error(capsys)
    assert not (tmp_path / "t").exists()


def test_stale_temporaries_are_removed_by_the_next_run(tmp_path):
    out = tmp_path / "NAME"
    stale_dir = tmp_path / ".NAME.k2j3.tmp"
    stale_dir.mkdir()
    (stale_dir / "value.h5").write_bytes(b"\0" * 1000)
    (tmp_path / ".NAME.checkpoint.npz.x9y8.tmp").write_bytes(b"half a checkpoint")
    (tmp_path / ".NAME.abcd.old").mkdir()
    (tmp_path / ".OTHER.zz.tmp").mkdir()  # another table's: not ours to remove
    build_small_table(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".OTHER.zz.tmp", "NAME"]


# ------------------------------------------------------------------------ item 4: cost estimate
def test_precompute_estimates_its_cost_and_refuses_a_runaway_job(tmp_path, capsys):
    est = estimate_cost(make_setup(load_config(CONFIG, SMALL)))
    # the solver's own CFL step for this grid: solve one chunk and compare
    from reachmpc import hjb

    s = make_setup(load_config(CONFIG, SMALL))
    sol = hjb.solve(s.grid, s.dynamics, np.zeros(s.grid.shape, np.float32), [0.0, -2.0], settings=s.settings,
                    discount=s.discount)
    assert est["steps_per_chunk"] == sol.steps
    cfg = load_config(CONFIG, {**SMALL, "solver.omega_max": 1e6})
    with pytest.raises(ConfigError, match=r"solver: CFL step .* --force"):
        run_precompute(cfg, tmp_path / "t", progress=False, log=_quiet)
    assert not (tmp_path / "t").exists()
    rc = main(["precompute", CONFIG, "--out", str(tmp_path / "t"), "--set", "solver.omega_max=1e6", "--quiet"])
    assert rc == 2 and "--force" in _one_line_error(capsys)
    # the estimate is shown in the log line and the progress bar
    lines = []
    run_precompute(load_config(CONFIG, SMALL), tmp_path / "ok", progress=True, log=lines.append)
    assert f"<= {est['max_steps']:,} steps" in lines[0]
    assert f"HJB solve (<= {est['max_steps']:,} steps" in capsys.readouterr().err


# ------------------------------------------------------------------------ item 5: strict JSON
def _strict_loads(text):
    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def test_metrics_json_is_strict_json(tmp_path):
    sc = tmp_path / "short.toml"
    sc.write_text('name = "short"\nduration = 5.0\n')  # no obstacle: min distance is infinite
    assert main(["simulate", str(sc), "--controller", "los", "--out", str(tmp_path / "r"), "--quiet"]) == 0
    data = _strict_loads((tmp_path / "r" / "metrics.json").read_text())
    assert data["min_obstacle_distance"] is None and data["collisions"] == 0
    with pytest.raises(ValueError, match="Infinity"):
        _strict_loads('{"a": Infinity}')  # the parser used above does refuse the token


# ------------------------------------------------------------------------ item 6: manifests
def _tamper(src, dst, edit, arrays=None):
    """Copy table ``src`` to ``dst``, apply ``edit(manifest)`` and keep every checksum and the
    table digest consistent (a wrong but self-consistent table, as a buggy writer would make)."""
    import h5py

    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    for key, fn in (arrays or {}).items():
        info = m["arrays"][key]
        with h5py.File(dst / info["file"], "r+") as h:
            a = fn(h[info["dataset"]][()])
            h[info["dataset"]][...] = a
        info["sha256"] = sha256_array(np.ascontiguousarray(a))
        m["files"][info["file"]] = {"sha256": sha256_file(dst / info["file"]),
                                    "bytes": (dst / info["file"]).stat().st_size}
    edit(m)
    m["table_digest"] = table_digest(m)
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def _nan_first(a):
    a = np.array(a)
    a.flat[0] = np.nan
    return a


@pytest.mark.parametrize("edit, arrays, field", [
    (lambda m: m["reach"].pop("Delta"), None, "reach.Delta missing"),
    (lambda m: m["spec"].pop("Delta"), None, "spec.Delta: missing"),
    (lambda m: m["problem"].update(kind="full6"), None, "problem.kind"),
    (lambda m: m["spec"].update(problem_name="full6"), None, "spec.problem_name"),
    (lambda m: m["spec"].update(discount=float("nan")), None, "spec.discount"),
    (lambda m: None, {"reach/endpoints": _nan_first}, "reach/endpoints' holds 1 NaN/inf"),
    (lambda m: None, {"value/V": _nan_first}, "value/V' holds 1 NaN/inf"),
])
def test_bad_manifests_are_one_line_table_errors(small, tmp_path, capsys, edit, arrays, field):
    def edit_and_poison(m):
        edit(m)
        m["command"] = "rm -rf / # echoed?"

    t = _tamper(small, tmp_path / "t", edit_and_poison, arrays)
    with pytest.raises(TableError) as e:
        load_table(t)
    msg = str(e.value)
    assert field in msg and "\n" not in msg
    assert f"reachmpc precompute default --out {t}" in msg and "rm -rf" not in msg
    rc = main(["simulate", "side_by_side", "--controller", "reachset", "--table", str(t),
               "--out", str(tmp_path / "r"), "--quiet"])
    assert rc == 2 and field in _one_line_error(capsys)


def test_an_edited_manifest_breaks_the_table_digest(small, tmp_path):
    shutil.copytree(small, tmp_path / "t")
    m = json.loads((tmp_path / "t/manifest.json").read_text())
    m["spec"]["discount"] += 0.05  # consistent with every file checksum, but not with the digest (the
    # default table is undiscounted, design 7.3: doubling 0 would edit nothing)
    (tmp_path / "t/manifest.json").write_text(json.dumps(m))
    with pytest.raises(TableError, match="table_digest does not match"):
        load_table(tmp_path / "t")


# ------------------------------------------------------------------------ item 7: CLI options
def test_cli_option_errors_are_one_line_exit_2(tmp_path, capsys, monkeypatch):
    assert main(["simulate", "side_by_side", "--seed", "-1", "--out", str(tmp_path / "r")]) == 2
    assert "--seed" in _one_line_error(capsys)
    f = tmp_path / "file"
    f.write_text("keep")
    assert main(["simulate", "side_by_side", "--out", str(f)]) == 2
    assert "existing file" in _one_line_error(capsys) and f.read_text() == "keep"
    assert main(["run", "--out", str(f), "--controllers", "los"]) == 2
    assert "existing file" in _one_line_error(capsys) and f.read_text() == "keep"
    import reachmpc.sim.simulate as sim

    def boom(*a, **k):
        raise sim.ControllerError("state became non-finite at t=0.05 s\nsecond line")

    monkeypatch.setattr(sim, "simulate", boom)
    assert main(["simulate", "side_by_side", "--controller", "los", "--out", str(tmp_path / "r2")]) == 2
    assert _one_line_error(capsys).endswith("state became non-finite at t=0.05 s")


# ------------------------------------------------------------------------ item 1: the product
VEHICLES = ["LAUV", "REMUS100"]
CONTROLLER_NAMES = ["lqmpc", "reachset", "los"]
SCENARIOS = ["side_by_side", "triangle_obstacle", "dropouts"]


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("controller", CONTROLLER_NAMES)
@pytest.mark.parametrize("vehicle", VEHICLES)
def test_every_vehicle_controller_scenario_runs_or_is_refused(small, vehicle, controller, scenario):
    from reachmpc.control.registry import CONTROLLERS, make_controllers
    from reachmpc.sim.simulate import simulate

    assert set(CONTROLLER_NAMES) == set(CONTROLLERS)  # the product covers every registered controller
    d = tomllib.loads(scenario_path(scenario).read_text())
    d["duration"] = 10.0
    d["vehicle"]["name"] = vehicle
    sc = load_scenario(d)
    opts = {}
    if controller == "reachset":
        spec = load_table(small).spec
        if vehicle != spec.vehicle:
            with pytest.raises(ConfigError) as e:
                spec.check_scenario(sc, small)
            msg = str(e.value)
            assert msg.startswith("vehicle.name:") and "reachmpc precompute" in msg and "\n" not in msg
            return
        spec.check_scenario(sc, small)
        opts = {"table": str(small)}
    res = simulate(sc, make_controllers(controller, sc, **opts))
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.tau))
    safe = [f for step in res.fallbacks for f in step if f and f.startswith("safe:")]
    assert not safe, safe[:3]  # no step error, no invalid command: the controller really ran
    err = np.linalg.norm(res.x[-1, :, :2] - res.x_ref[-1, :, :2], axis=-1)
    assert np.all(err < 10.0), err  # and tracked its slot


def test_reusing_a_table_does_not_import_jax(small):
    """Checking a config and reusing its table (what ``reachmpc run`` / ``simulate`` and every
    benchmark do before a mission) needs no JAX: a fresh process that does it, then runs the
    reach-set MPC for a few steps on that table, never imports it (3.7 s of its start otherwise)."""
    import subprocess
    import sys

    code = (
        "import json, sys\n"
        "from reachmpc.reachset.precompute import ensure_table, load_config\n"
        "from reachmpc.mission.scenario import load_scenario, scenario_path\n"
        "from reachmpc.control.registry import make_controllers\n"
        "from reachmpc.sim.simulate import simulate\n"
        f"cfg = load_config({CONFIG!r}, json.loads({json.dumps(json.dumps(SMALL))}))\n"
        f"folder, reused = ensure_table(cfg, {str(small)!r}, progress=False, log=lambda *a: None)\n"
        "assert reused, 'the small table was not reused'\n"
        "sc = load_scenario(scenario_path('side_by_side')).with_(duration=2.0)\n"
        "simulate(sc, make_controllers('reachset', sc, table=str(folder)))\n"
        "print('jax' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=str(ROOT))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "False", "JAX was imported"
