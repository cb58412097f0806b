"""The solve split over two (forced host) devices equals the one-device solve (issue 15 item 3).

The XLA flag that creates host devices must be set before jax is imported, so the comparison runs
in a fresh subprocess; there both solves run on the same inputs and the script prints the largest
difference relative to max |V|.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from reachmpc import hjb

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, sys
import numpy as np, jax, jax.numpy as jnp
from reachmpc import hjb
assert len(jax.devices()) == 2, jax.devices()
out = {}
# A 3-axis problem with a periodic last axis, a disturbance, a running cost and an obstacle;
# 21 rows on axis 0 do not split evenly (the last block carries a padding row).
grid = hjb.Grid.from_bounds([-2.0, -2.0, -np.pi], [2.0, 2.0, np.pi], [21, 17, 12], periodic=[2])
def f0(x):
    return jnp.stack([jnp.cos(x[..., 2]) - 1.0, jnp.sin(x[..., 2]), jnp.zeros_like(x[..., 0])], -1)
dyn = hjb.ControlAffineDynamics(f0, [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]], [-0.5, -1.0], [0.5, 1.0], R=[0.5, 0.2],
                                d_G=[[0.0], [1.0], [0.0]], d_lb=[-0.1], d_ub=[0.1],
                                running_cost=lambda x: x[..., 0] ** 2 + x[..., 1] ** 2 + 1.0 - jnp.cos(x[..., 2]))
X = grid.states()
obstacle = 0.4 - np.linalg.norm(X[..., :2] - np.array([1.0, 0.5]), axis=-1)
for ham in ("local_lf", "local_local_lf"):
    res = {}
    for d in (1, 2):
        s = hjb.SolverSettings(scheme="eno2", rk_order=2, hamiltonian=ham, devices=d)
        sol = hjb.solve(grid, dyn, np.zeros(grid.shape), [0.0, -0.5, -1.5], settings=s, discount=0.2,
                        constraint=obstacle, constraint_scale=10.0, converge_tol=1e-3)
        res[d] = (np.asarray(sol.values), sol.steps, sol.dt)
    (v1, n1, dt1), (v2, n2, dt2) = res[1], res[2]
    out[ham] = {"rel": float(np.max(np.abs(v1 - v2)) / np.max(np.abs(v1))), "steps": [n1, n2], "dt": [dt1, dt2],
                "vmax": float(np.max(np.abs(v1)))}
# The same problem with QUADRATIC ghost cells (they need the block's own node coordinates).
gq = hjb.Grid.from_bounds(grid.lo, grid.hi, grid.shape, periodic=[2], boundary="quadratic",
                          far_field=(np.diag([1.5, 1.0, 0.5]), [0.0, 0.0, 0.0]))
res = {}
for d in (1, 2):
    s = hjb.SolverSettings(scheme="minmod2", rk_order=2, devices=d)
    sol = hjb.solve(gq, dyn, np.zeros(gq.shape), [0.0, -1.5], settings=s, discount=0.2)
    res[d] = np.asarray(sol.final)
out["quadratic"] = {"rel": float(np.max(np.abs(res[1] - res[2])) / np.max(np.abs(res[1]))), "vmax": float(np.max(res[1]))}
# A 4-axis value problem with an even split, WENO5 + RK3 (halo of 3 rows), backward reach tube.
g4 = hjb.Grid.from_bounds([-1.0] * 4, [1.0] * 4, [12, 9, 9, 9])
d4 = hjb.ControlAffineDynamics(lambda x: jnp.stack([x[..., 1], -x[..., 0], x[..., 3], -x[..., 2]], -1),
                               np.eye(4)[:, [1, 3]], [-1.0, -1.0], [1.0, 1.0])
X4 = g4.states()
v0 = np.linalg.norm(X4, axis=-1) - 0.3
res = []
for d in (1, 2):
    s = hjb.SolverSettings(scheme="weno5", rk_order=3, devices=d)
    res.append(np.asarray(hjb.solve(g4, d4, v0, [0.0, -0.4], settings=s, tube="min_hamiltonian").final))
out["weno5_tube"] = {"rel": float(np.max(np.abs(res[0] - res[1])) / np.max(np.abs(res[0])))}
print(json.dumps(out))
"""


def run_two_devices(script: str):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # CI time (docs/design.md 10.15); benchmarks/precompute_scaling.py --quick checks a 2-device solve in CI
def test_two_device_solve_equals_one_device():
    out = run_two_devices(SCRIPT)
    for ham in ("local_lf", "local_local_lf"):
        r = out[ham]
        assert r["vmax"] > 0.5  # a non-trivial value was computed
        # The global CFL step (to float32 rounding of the bound) and the global residual stop.
        assert r["steps"][0] == r["steps"][1] and abs(r["dt"][0] - r["dt"][1]) <= 1e-6 * r["dt"][0]
        assert r["rel"] <= 1e-5, r
    assert out["weno5_tube"]["rel"] <= 1e-5, out
    assert out["quadratic"]["vmax"] > 0.5 and out["quadratic"]["rel"] <= 1e-5, out


def test_devices_setting_errors():
    with pytest.raises(ValueError, match="devices"):
        hjb.SolverSettings(devices=0)
    grid = hjb.Grid.from_bounds([-1, -1], [1, 1], [11, 11])
    dyn = hjb.ControlAffineDynamics(lambda x: 0 * x, [[1.0], [0.0]], [-1], [1])
    import numpy as np

    with pytest.raises(ValueError, match="devices: 64 requested"):
        hjb.solve(grid, dyn, np.zeros(grid.shape), [0, -0.1], settings=hjb.SolverSettings(devices=64))


def test_periodic_leading_axis_is_refused():
    script = r"""
import numpy as np, jax.numpy as jnp
from reachmpc import hjb
grid = hjb.Grid.from_bounds([0, -1], [6.28, 1], [12, 11], periodic=[0])
dyn = hjb.ControlAffineDynamics(lambda x: 0 * x, [[1.0], [0.0]], [-1], [1])
try:
    hjb.solve(grid, dyn, np.zeros(grid.shape), [0, -0.1], settings=hjb.SolverSettings(devices=2))
except ValueError as e:
    print('{"error": "%s"}' % str(e).split(";")[0])
"""
    out = run_two_devices(script)
    assert out["error"].startswith("devices: the solve is split along grid axis 0, which is periodic")


CHECKPOINT_SCRIPT = r"""
import json, sys
from pathlib import Path
import numpy as np
sys.path.insert(0, "tests")
from test_precompute import SMALL
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.precompute import Interrupted, checkpoint_path, run_precompute, shard_checkpoint_path
from reachmpc.reachset.tables import load_table
tmp, n_rows = Path(sys.argv[1]), int(sys.argv[2])
def run(out, devices, **kw):
    # n_rows on axis 0: 18 split evenly, 17 into blocks of 9 and 8 (the solver pads the last one)
    over = dict(SMALL, **{"job.devices": devices, "grid.e_along": [-8.0, 8.0, n_rows]})
    return run_precompute(load_config("precompute/default.toml", over), out, progress=False, log=lambda *a: None, **kw)
run(tmp / "one", 1)
try:
    run(tmp / "two", 2, max_chunks=2)
    cut = False
except Interrupted:
    cut = True
ck = shard_checkpoint_path(tmp / "two")
meta = json.loads((ck / "meta.json").read_text())
files = sorted(p.name for p in ck.iterdir())
npz = checkpoint_path(tmp / "two").exists()
run(tmp / "two", 2, resume=True)
a, b = load_table(tmp / "one").V, load_table(tmp / "two").V
print(json.dumps({"cut": cut, "files": files, "index": [s["index"] for s in meta["shards"]], "chunks": meta["chunks"],
                  "npz": npz, "left": shard_checkpoint_path(tmp / "two").exists(), "shape": list(a.shape),
                  "rel": float(np.max(np.abs(a - b)) / np.max(np.abs(a)))}))
"""


# 17 rows: axis 0 does not split evenly over the 2 devices (the padding rows path); 18, the even split,
# runs the same code without the padding and is kept for -m slow (13 s in a fresh process)
@pytest.mark.parametrize("n_rows", [pytest.param(18, marks=pytest.mark.slow), 17])
def test_sharded_checkpoint_is_written_per_shard_and_resumes_to_the_one_device_table(tmp_path, n_rows):
    """Issue 15 item 3: a solve on 2 devices checkpoints each device's block of V in its own file
    (no npz of the whole V), resumes from them, and ends at the one-device table; also when axis 0
    does not split evenly (the last block's padding rows are not stored)."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-c", CHECKPOINT_SCRIPT, str(tmp_path), str(n_rows)], capture_output=True, text=True,
                         env=env, timeout=600, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["cut"] and out["chunks"] == 2 and not out["npz"], out
    assert out["files"] == ["meta.json", "shard_0.npy", "shard_1.npy"], out
    rows = sorted(tuple(ix[0]) for ix in out["index"])  # two disjoint blocks of axis-0 rows covering it
    assert rows[0][0] == 0 and rows[0][1] == rows[1][0] and rows[1][1] == out["shape"][0] == n_rows, out
    assert not out["left"] and out["rel"] <= 1e-5, out
