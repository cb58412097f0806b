"""Precompute cost against grid size and dimension (issue 5): time, peak memory, point updates/s.

Cases: the two NAUV value problems of reachmpc.reachset.problems (kinematic3: 3 axes, full6: 6 axes, at
several grid sizes) and, for 3 to 6 axes, a chain-of-integrators value problem with the same
scheme (ENO2 + TVD-RK2, local LF), which isolates the dimension. Each case runs in its own
subprocess (so ru_maxrss is that case's peak) for a fixed amount of solver time, after one
warm-up call that compiles.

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
t0 = time.perf_counter()
sol = hjb.solve(grid, dyn, np.asarray(sol.final), [0.0, -case["time"]], settings=settings, discount=discount)
np.asarray(sol.final)
wall = time.perf_counter() - t0
print(json.dumps({"points": grid.size, "steps": sol.steps, "dt": sol.dt, "wall_s": wall,
                  "compile_and_first_s": t_first, "s_per_step": wall / sol.steps,
                  "updates_per_s": grid.size * sol.steps / wall,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def cases(quick: bool):
    out = []
    for n in ([21, 41] if quick else [21, 41, 81, 121]):
        out.append({"label": f"nauv kinematic3 {n}x{n}x{max(12, n // 2)}", "kind": "nauv", "dims": 3,
                    "config": "precompute/default.toml", "shape": [n, n, max(12, n // 2)], "time": 1.0})
    for s in ([[7, 7, 6, 3, 3, 3]] if quick else [[7, 7, 6, 3, 3, 3], [11, 11, 8, 5, 5, 5], [15, 15, 12, 7, 5, 7]]):
        out.append({"label": "nauv full6 " + "x".join(map(str, s)), "kind": "nauv", "dims": 6,
                    "config": "precompute/full6.toml", "shape": s, "time": 0.1 if quick else 0.3})
    per_axis = {3: [41, 81], 4: [15, 25], 5: [9, 13], 6: [7, 9]}
    for d, sizes in per_axis.items():
        for n in sizes[:1] if quick else sizes:
            out.append({"label": f"chain {d}-D {n}^{d}", "kind": "chain", "dims": d, "shape": [n] * d,
                        "time": 0.2 if quick else 1.0})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small grids, short solves (seconds)")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'case':<34}{'dims':>5}{'points':>11}{'steps':>7}{'s/step':>10}{'Mupd/s':>9}{'peak MB':>9}")
    for c in cases(args.quick):
        res = subprocess.run([sys.executable, "-c", CHILD, json.dumps(c)], capture_output=True, text=True)
        if res.returncode != 0:
            print(f"{c['label']}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
            return 1
        r = {**c, **json.loads(res.stdout.strip().splitlines()[-1])}
        rows.append(r)
        print(f"{c['label']:<34}{c['dims']:>5}{r['points']:>11,}{r['steps']:>7}{r['s_per_step']:>10.4f}"
              f"{r['updates_per_s'] / 1e6:>9.2f}{r['peak_rss_mb']:>9.0f}", flush=True)
    if args.json:
        from reachmpc.cli import write_json_atomic

        write_json_atomic(args.json, {"quick": args.quick, "cases": rows})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
