"""Precompute cost against grid size and dimension (issues 5, 15): time, peak memory, point updates/s.

Cases: the two NAUV value problems of reachmpc.reachset.problems (kinematic3: 3 axes, full6: 6 axes, at
several grid sizes) and, for 3 to 6 axes, a chain-of-integrators value problem with the same
scheme (ENO2 + TVD-RK2, local LF), which isolates the dimension (>= 1 M points per case in the full
run). Each case runs in its own subprocess (so ru_maxrss is that case's peak) for a fixed amount
of solver time, after one warm-up call that compiles. Last, the sharded solve: one subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=2 solves the same problem on 1 and on 2 devices
(``SolverSettings(devices=...)``) and reports both wall times and their largest difference.

JSON: ``cases`` (one row per case), ``throughput_ratio_6_to_3`` (6-axis over 3-axis chain
point-updates/s, largest grid of each), ``sharded`` and ``goals``.

    python benchmarks/precompute_scaling.py --quick --json /tmp/scaling.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
import numpy as np
import jax.numpy as jnp
from reachmpc import hjb
case = json.loads(sys.argv[1])
shape = case["shape"]
settings = hjb.SolverSettings(scheme="eno2", rk_order=2)
if case["kind"] == "chain":
    n = len(shape)
    grid = hjb.Grid.from_bounds([-2.0] * n, [2.0] * n, shape)
    A = np.diag(np.ones(n - 1), 1)
    B = np.zeros((n, 1)); B[-1, 0] = 1.0
    dyn = hjb.ControlAffineDynamics(lambda x: x @ jnp.asarray(A.T, x.dtype), B, [-1.0], [1.0], R=[0.1],
                                    running_cost=lambda x: (x ** 2).sum(-1))
    discount = 0.1
else:
    from reachmpc.reachset.job_config import load_config
    from reachmpc.reachset.precompute import make_setup
    names = ["e_along", "e_cross", "e_psi", "u", "v", "r"]
    over = {}
    base = load_config(case["config"])
    for k, (name, n) in enumerate(zip(names, shape)):
        if name == "e_psi":
            over["grid.e_psi"] = n
        else:
            lo, hi, _ = getattr(base.grid, name)
            over["grid." + name] = [lo, hi, n]
    st = make_setup(load_config(case["config"], over))
    grid, dyn, discount = st.grid, st.dynamics, st.discount
V = np.zeros(grid.shape, np.float32)
t0 = time.perf_counter()
sol = hjb.solve(grid, dyn, V, [0.0, -case["time"]], settings=settings, discount=discount)
np.asarray(sol.final)
t_first = time.perf_counter() - t0
t0, c0 = time.perf_counter(), time.process_time()
sol = hjb.solve(grid, dyn, np.asarray(sol.final), [0.0, -case["time"]], settings=settings, discount=discount)
np.asarray(sol.final)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({"points": grid.size, "steps": sol.steps, "dt": sol.dt, "wall_s": wall,
                  "compile_and_first_s": t_first, "s_per_step": wall / sol.steps,
                  "updates_per_s": grid.size * sol.steps / wall, "cpu_s": cpu,
                  "updates_per_cpu_s": grid.size * sol.steps / cpu,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def cases(quick: bool):
    out = []
    # --quick (CI): one grid per kind, and of the chains only the 3-D and 6-D the ratio needs (each
    # case is a fresh process: about 6 s of import and compilation each)
    for n in ([41] if quick else [21, 41, 81, 121]):
        out.append({"label": f"nauv kinematic3 {n}x{n}x{max(12, n // 2)}", "kind": "nauv", "dims": 3,
                    "config": "precompute/default.toml", "shape": [n, n, max(12, n // 2)], "time": 1.0})
    for s in ([[7, 7, 6, 3, 3, 3]] if quick else [[7, 7, 6, 3, 3, 3], [11, 11, 8, 5, 5, 5], [15, 15, 12, 7, 5, 7]]):
        out.append({"label": "nauv full6 " + "x".join(map(str, s)), "kind": "nauv", "dims": 6,
                    "config": "precompute/full6_coarse.toml", "shape": s, "time": 0.1 if quick else 0.3})
    # full run: the largest grid of each dimension has >= 1 M points (101^3, 32^4, 16^5, 10^6)
    per_axis = {3: [41, 81, 101], 4: [15, 25, 32], 5: [9, 13, 16], 6: [7, 9, 10]}
    for d, sizes in per_axis.items():
        if quick and d not in (3, 6):
            continue
        for n in sizes[:1] if quick else sizes[1:]:
            out.append({"label": f"chain {d}-D {n}^{d}", "kind": "chain", "dims": d, "shape": [n] * d,
                        "time": 0.2 if quick else 1.0})
    return out


SHARDED = r"""
import json, os, sys, time
import numpy as np
import jax, jax.numpy as jnp
from reachmpc import hjb
case = json.loads(sys.argv[1])
n = len(case["shape"])
grid = hjb.Grid.from_bounds([-2.0] * n, [2.0] * n, case["shape"])
A = np.diag(np.ones(n - 1), 1)
B = np.zeros((n, 1)); B[-1, 0] = 1.0
dyn = hjb.ControlAffineDynamics(lambda x: x @ jnp.asarray(A.T, x.dtype), B, [-1.0], [1.0], R=[0.1],
                                running_cost=lambda x: (x ** 2).sum(-1))
out = {"devices_seen": len(jax.devices()), "points": grid.size}
vals = {}
for d in (1, 2):
    s = hjb.SolverSettings(scheme="eno2", rk_order=2, devices=d)
    V = np.zeros(grid.shape, np.float32)
    sol = hjb.solve(grid, dyn, V, [0.0, -case["time"]], settings=s, discount=0.1)  # compile + warm
    np.asarray(sol.final)
    t0 = time.perf_counter()
    sol = hjb.solve(grid, dyn, V, [0.0, -case["time"]], settings=s, discount=0.1)
    vals[d] = np.asarray(sol.final)
    out[f"wall_s_{d}"] = time.perf_counter() - t0
    out[f"steps_{d}"] = sol.steps
out["max_abs_diff_rel"] = float(np.max(np.abs(vals[1] - vals[2])) / np.max(np.abs(vals[1])))
print(json.dumps(out))
"""


def sharded_case(quick: bool) -> dict:
    """Run :data:`SHARDED` with two forced host devices (the flag must precede ``import jax``)."""
    import os

    case = {"shape": [41, 41, 41] if quick else [101, 101, 101], "time": 0.2 if quick else 1.0}
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    res = subprocess.run([sys.executable, "-c", SHARDED, json.dumps(case)], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"sharded case failed:\n{res.stderr[-2000:]}")
    return {**case, **json.loads(res.stdout.strip().splitlines()[-1])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small grids, short solves (seconds)")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'case':<34}{'dims':>5}{'points':>11}{'steps':>7}{'s/step':>10}{'Mupd/s':>9}{'Mupd/cpu-s':>11}"
          f"{'peak MB':>9}")
    for c in cases(args.quick):
        res = subprocess.run([sys.executable, "-c", CHILD, json.dumps(c)], capture_output=True, text=True)
        if res.returncode != 0:
            print(f"{c['label']}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
            return 1
        r = {**c, **json.loads(res.stdout.strip().splitlines()[-1])}
        rows.append(r)
        print(f"{c['label']:<34}{c['dims']:>5}{r['points']:>11,}{r['steps']:>7}{r['s_per_step']:>10.4f}"
              f"{r['updates_per_s'] / 1e6:>9.2f}{r['updates_per_cpu_s'] / 1e6:>11.2f}{r['peak_rss_mb']:>9.0f}", flush=True)
    chain = {r["dims"]: r for r in rows if r["kind"] == "chain"}  # last (largest) grid per dimension
    ratio = chain[6]["updates_per_s"] / chain[3]["updates_per_s"]
    # per CPU second of the process (all threads): less sensitive to other jobs on a shared box
    ratio_cpu = chain[6]["updates_per_cpu_s"] / chain[3]["updates_per_cpu_s"]
    print(f"throughput 6-axis / 3-axis (chain, per point): {ratio:.2f} wall, {ratio_cpu:.2f} per CPU second")
    sh = sharded_case(args.quick)
    print(f"sharded chain 3-D {sh['points']:,} points: 1 device {sh['wall_s_1']:.2f} s, 2 devices "
          f"{sh['wall_s_2']:.2f} s ({sh['steps_1']} steps), max |dV| / max |V| = {sh['max_abs_diff_rel']:.1e}")
    big = min(chain[3]["points"], chain[6]["points"]) >= 1_000_000
    goals = [
        {"goal": "6-axis point-updates/s within 2x of 3-axis (ENO2 + RK2, >= 1 M points each)",
         "met": bool(ratio >= 0.5 and big),
         "detail": f"ratio {ratio:.2f} (per CPU second {ratio_cpu:.2f}) at {chain[6]['points']:,} / "
                   f"{chain[3]['points']:,} points"
                   + ("" if big else " (--quick: grids under 1 M points, goal not assessed)")},
        {"goal": "2-device sharded solve equals the 1-device solve (max |dV| <= 1e-5 max |V|), wall time beside it",
         "met": bool(sh["max_abs_diff_rel"] <= 1e-5 and sh["steps_1"] == sh["steps_2"]),
         "detail": f"{sh['max_abs_diff_rel']:.1e}; {sh['wall_s_1']:.2f} s on 1, {sh['wall_s_2']:.2f} s on 2 devices"},
    ]
    for g in goals:
        print(f"[{'met' if g['met'] else 'NOT met'}] {g['goal']}: {g['detail']}")
    if args.json:
        from reachmpc.cli import write_json_atomic

        write_json_atomic(args.json, {"quick": args.quick, "cases": rows, "throughput_ratio_6_to_3": ratio,
                                      "throughput_ratio_6_to_3_cpu": ratio_cpu,
                                      "sharded": sh, "goals": goals})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
