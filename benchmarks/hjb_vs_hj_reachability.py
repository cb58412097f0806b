"""Air3d backward reachable tube: reachmpc.hjb against hj_reachability, side by side.

Mitchell's ToolboxLS ``air3D.m`` (shipped as ``hj_reachability.systems.Air3d``): relative state
``(x, y, psi)`` of a pursuer in the evader's frame, speeds 5, turn rates 1, capture radius 5,
horizon 2.8 s, domain [-6, 20] x [-10, 10] x [0, 2 pi) with periodic heading. As in
hj_reachability the *evader* turn rate ``a`` is the control (maximising, it avoids capture) and the
pursuer turn rate ``b`` the disturbance (minimising):

    xdot = -v_a + v_b cos psi + a y,   ydot = v_b sin psi - a x,   psidot = b - a.

Both solvers use WENO5 + TVD-RK3, CFL 0.75, "extrapolate away from zero" ghost cells on x, y and
the tube mode ``W_tau = min(rate, 0)``. Installs nothing: if hj_reachability is not importable the
peer is reported missing and only reachmpc runs.

Usage: python benchmarks/hjb_vs_hj_reachability.py [--quick] [--grid 51,40,50] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from reachmpc.hjb.systems import air3d  # noqa: E402
from reachmpc.hjb.systems.air3d import HI, HORIZON, LO, RADIUS, TURN, V_A, V_B  # noqa: E402

CFL = 0.75


def run_reachmpc(shape, hamiltonian, repeats):
    t0 = time.perf_counter()
    sol = air3d.solve(shape, hamiltonian, CFL)
    sol.final.block_until_ready()
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = air3d.solve(shape, hamiltonian, CFL)
        sol.final.block_until_ready()
        warm.append(time.perf_counter() - t0)
    w = min(warm) if warm else first
    return np.asarray(sol.final), dict(warm_s=w, compile_s=max(first - w, 0.0), steps=sol.steps)


def run_peer(shape, repeats):
    import hj_reachability as hj

    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.array(LO), np.array(HI)), tuple(shape), periodic_dims=2
    )
    v0 = jnp.linalg.norm(grid.states[..., :2], axis=-1) - RADIUS
    dyn = hj.systems.Air3d()
    settings = hj.SolverSettings.with_accuracy(
        "very_high", hamiltonian_postprocessor=hj.solver.backwards_reachable_tube
    )
    t0 = time.perf_counter()
    v = hj.step(settings, dyn, grid, 0.0, v0, -HORIZON, progress_bar=False).block_until_ready()
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        v = hj.step(settings, dyn, grid, 0.0, v0, -HORIZON, progress_bar=False).block_until_ready()
        warm.append(time.perf_counter() - t0)
    w = min(warm) if warm else first
    # Its CFL step (hj_reachability's solver does not return it): per-node bounds
    # |f0_i| + |G_i| max|a| + |D_i| max|b|, dt = CFL / max_x sum_i alpha_i / dx_i.
    X = np.asarray(grid.states)
    a = [np.abs(-V_A + V_B * np.cos(X[..., 2])) + np.abs(X[..., 1]) * TURN,
         np.abs(V_B * np.sin(X[..., 2])) + np.abs(X[..., 0]) * TURN, 2 * TURN]
    dt = CFL / np.max(sum(ai / dx for ai, dx in zip(a, np.asarray(grid.spacings))))
    return np.asarray(v), dict(warm_s=w, compile_s=max(first - w, 0.0), steps=int(math.ceil(HORIZON / dt)),
                               version=getattr(hj, "__version__", "?"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small 31x24x30 grid (seconds), for CI")
    ap.add_argument("--grid", default=None, help="nodes per axis, e.g. 51,40,50 (default; quick: 31,24,30)")
    ap.add_argument("--repeats", type=int, default=None, help="warm repetitions (min is reported)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    args = ap.parse_args(argv)
    shape = tuple(int(s) for s in (args.grid or ("31,24,30" if args.quick else "51,40,50")).split(","))
    if len(shape) != 3 or min(shape) < 5:
        ap.error("--grid: give three node counts >= 5, e.g. 51,40,50")
    repeats = args.repeats or (2 if args.quick else 1)
    npts = int(np.prod(shape))
    res = {"grid": list(shape), "horizon": HORIZON, "scheme": "weno5+rk3", "cfl": CFL,
           "machine": f"{platform.machine()} {os.cpu_count()} CPU cores, jax {jax.__version__} "
                      f"({jax.default_backend()})"}
    ours = {}
    for ham in ("global_lf", "local_lf"):
        v, info = run_reachmpc(shape, ham, repeats)
        info["updates_per_s"] = npts * info["steps"] / info["warm_s"]
        info["volume_fraction"] = float(np.mean(v <= 0))
        ours[ham] = (v, info)
        res[f"reachmpc_{ham}"] = info
    try:
        import hj_reachability  # noqa: F401
        have_peer = True
    except ImportError:
        have_peer = False
        res["peer"] = "hj_reachability not importable (pip install hj-reachability); ran reachmpc only"
    if have_peer:
        vp, pinfo = run_peer(shape, repeats)
        pinfo["updates_per_s"] = npts * pinfo["steps"] / pinfo["warm_s"]
        pinfo["volume_fraction"] = float(np.mean(vp <= 0))
        res["hj_reachability"] = pinfo
        for ham, (v, info) in ours.items():
            d = np.abs(v - vp)
            res[f"reachmpc_{ham}"].update(
                max_abs_diff=float(d.max()), mean_abs_diff=float(d.mean()),
                ratio=info["warm_s"] / pinfo["warm_s"])

    print(f"Air3d BRT, grid {shape[0]}x{shape[1]}x{shape[2]}, WENO5+RK3, CFL {CFL}, T={HORIZON}; {res['machine']}")
    print(f"{'solver':24s} {'warm s':>8s} {'compile s':>9s} {'steps':>6s} {'Mupd/s':>7s} {'V<=0':>6s} "
          f"{'max|dV|':>8s} {'mean|dV|':>8s} {'ratio':>6s}")
    rows = [(f"reachmpc {h}", res[f"reachmpc_{h}"]) for h in ours]
    if have_peer:
        rows.append((f"hj_reachability {res['hj_reachability']['version']}", res["hj_reachability"]))
    for name, r in rows:
        f = lambda k, fmt: format(r[k], fmt) if k in r else "-"
        print(f"{name:24s} {r['warm_s']:8.3f} {r['compile_s']:9.2f} {r['steps']:6d} "
              f"{r['updates_per_s'] / 1e6:7.2f} {r['volume_fraction']:6.3f} {f('max_abs_diff', '8.2e'):>8s} "
              f"{f('mean_abs_diff', '8.2e'):>8s} {f('ratio', '6.2f'):>6s}")
    if not have_peer:
        print(res["peer"])
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return res


if __name__ == "__main__":
    main()
