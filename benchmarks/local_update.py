"""Obstacle local value update vs a full re-solve (docs/local_update.md).

The triangle scenario (reachmpc/data/triangle_obstacle.toml): straight line at 1 m/s, obstacle
square 70..78 x -4..4 m appearing at t = 40 s, safety radius 2 m; slot of vehicle 0. The
kinematic 3-state table is solved here with the precompute pipeline's problem, grid and settings
(reachmpc.reachset.precompute.make_setup; eno2 + RK2; the default config: the finite-horizon value
over N_p T - Delta = 9.5 s, undiscounted, docs/design.md 7.3), then the update at t0 = 40 s
is timed against the same chunked computation on the whole table grid (both compiled beforehand).
Then the mission's case: the three vehicles' updates at once, each in its own thread (as the
controllers' worker threads run them, reachmpc/reachset/controller.py), the wings on their side
windows (the obstacle passes beside their slots), against the 10 s latency budget the simulation
assumes (``update_latency``, docs/design.md sec. 9), and the same with the obstacle's formation
images (each vehicle's neighbours as ``members``, ``ReachSetController(formation_obstacles=True)``,
docs/design.md sec. 7.1.1): their union does not fit the windows, so the updates run on the full grid.

    python benchmarks/local_update.py --quick            # 41 x 41 x 24 table, 1 m cells
    python benchmarks/local_update.py                    # 81 x 81 x 48 (precompute/default.toml grid)
    python benchmarks/local_update.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc import hjb  # noqa: E402
from reachmpc.reachset.geometry import scenario_slot_pose  # noqa: E402
from reachmpc.reachset.job_config import load_config  # noqa: E402
from reachmpc.reachset.local_update import LocalUpdater  # noqa: E402
from reachmpc.reachset.precompute import make_setup  # noqa: E402

#: the controller's default latency budget (ReachSetController update_latency), s
BUDGET_S = 10.0


def concurrent_updates(up, sc, ob, t0, images=False):
    """Every vehicle's update of the scenario at once, one thread each (the controllers' worker
    threads): ``[{vehicle, grid, wall_s, fits}]``. ``images``: each with the obstacle's formation
    images, its neighbours' slots as ``members`` (``ReachSetController(formation_obstacles=True)``,
    docs/design.md 7.1.1)."""
    from concurrent.futures import ThreadPoolExecutor

    n = len(sc.form.offsets)
    mem = [tuple(scenario_slot_pose(sc, j) for j in sc.form.neighbours(i)) if images else () for i in range(n)]
    with ThreadPoolExecutor(n) as pool:
        futs = [pool.submit(up.update, ob.grown, scenario_slot_pose(sc, i), t0, np.zeros(3), mem[i])
                for i in range(n)]
        lvs = [f.result() for f in futs]
    return [{"vehicle": i, "grid": lv.stats["grid"], "wall_s": lv.stats["wall_s"], "fits": lv.report["fits"],
             "chunks": lv.stats["chunks"], "members": lv.stats.get("members", 1),
             "swept_cross_range": lv.report.get("swept_cross_range")} for i, lv in enumerate(lvs)]


def build_table(n_pos, n_psi, extent):
    cfg = load_config(None, {
        "scenario": str(ROOT / "reachmpc" / "data" / "triangle_obstacle.toml"),
        "grid.e_along": [-extent, extent, n_pos], "grid.e_cross": [-extent, extent, n_pos], "grid.e_psi": n_psi,
        "solver.scheme": "eno2", "solver.rk_order": 2,
    })
    setup = make_setup(cfg)
    t = time.perf_counter()
    # the default config's value: the finite-horizon march over its time-to-go (design 7.3), else the
    # stationary discounted one until it converges
    h = cfg.solver.horizon
    sol = hjb.solve(setup.grid, setup.dynamics, np.zeros(setup.grid.shape), [0.0, -(h or cfg.solver.max_time)],
                    settings=setup.settings, discount=setup.discount, converge_tol=None if h else 0.05)
    return setup, np.asarray(sol.final), {"table_solve_s": time.perf_counter() - t, "table_steps": sol.steps,
                                          "table_converged": sol.converged, "table_solver_time_s": -sol.stop_time}


def _chunk(v: str):
    """``--chunk``: ``"auto"`` or a number of seconds."""
    if v == "auto":
        return v
    try:
        return float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a number of seconds or 'auto', got {v!r}") from None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="41 x 41 x 24 table (1 m cells) instead of 81 x 81 x 48")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats (default 1 quick, 3 full)")
    ap.add_argument("--sub-fraction", type=float, default=0.6, help="window size per position axis")
    ap.add_argument("--chunk", default="auto", type=_chunk,
                    help="seconds per solver call, or 'auto' (the updater's default: min(2 s, dx / U_s), "
                         "docs/design.md 10.28)")
    a = ap.parse_args(argv)
    n_pos, n_psi = (41, 24) if a.quick else (81, 48)
    reps = a.repeats or (1 if a.quick else 3)

    setup, V, tinfo = build_table(n_pos, n_psi, 20.0)
    sc = setup.scenario
    ob = sc.obstacle_list[0]
    t0 = ob.appear_time
    pose = scenario_slot_pose(sc, 0)
    e0 = np.zeros(3)
    up = LocalUpdater(setup.problem, setup.grid, V, discount=setup.discount, sub_fraction=a.sub_fraction,
                      chunk=a.chunk, settings=setup.settings, dynamics=setup.dynamics, on_overflow="full")
    warm = up.warmup(full=True)
    a.chunk = up.chunk  # the chunk the updater took (auto: its own rule)
    n_comp = hjb.compiled_count()
    loc, full = [], []
    for _ in range(reps):
        lv = up.update(ob.grown, pose, t0, e0)
        loc.append(lv.stats["wall_s"])
        fv = up.full_resolve(ob.grown, pose, t0, e0)
        full.append(fv.stats["wall_s"])
    wings = []
    for i in (1, 2):  # the wings alone, one after the other: their side window against the full grid
        wl = up.update(ob.grown, scenario_slot_pose(sc, i), t0, e0)
        wf = up.full_resolve(ob.grown, scenario_slot_pose(sc, i), t0, e0)
        wings.append({"vehicle": i, "grid": wl.stats["grid"], "wall_s": wl.stats["wall_s"],
                      "full_s": wf.stats["wall_s"], "centre_reasons": wl.report.get("centre_reasons", [])})
    conc = [concurrent_updates(up, sc, ob, t0) for _ in range(reps)]
    images = [concurrent_updates(up, sc, ob, t0, images=True) for _ in range(reps)]
    recompiled = hjb.compiled_count() - n_comp

    # the leader's window (the rear one for an obstacle on its slot's path) against the full grid
    A, B = lv.values.astype(float), fv.values[(slice(None),) + lv.window].astype(float)
    Vw = V[lv.window].astype(float)
    rng = float(Vw.max() - Vw.min())
    C, _ = up._constraints(lv.grid, ob.grown, pose, t0, lv.stats["horizon_s"], lv.stats["chunks"], np.float64)
    dx = up.dx_pos
    band = np.concatenate([C > -dx, np.zeros((1,) + C.shape[1:], bool)])
    inner = np.zeros(A.shape[1:], bool)
    inner[lv.interior] = True
    d = np.abs(A - B)
    d_all = d[:, inner]
    d_out = np.concatenate([d[k][inner & ~band[k]] for k in range(len(lv.times))])
    d_t0 = d[0][inner & ~band[0]]
    v_e0 = (float(lv.value(t0, e0[None])[0]), float(fv.value(t0, e0[None])[0]))
    res = {
        # the leader's own window (centred, side or rear: they differ in shape), and the centred one
        "grid": list(setup.grid.shape), "window": list(lv.grid.shape), "leader_window": lv.stats["grid"],
        "centred_window": list(up.sub_shape), "region_nodes": lv.grid.size,
        "region_fraction": lv.grid.size / setup.grid.size, "chunk_s": a.chunk, "horizon_s": lv.stats["horizon_s"],
        "chunks": lv.stats["chunks"], "steps": lv.stats["steps"], "samples_per_chunk": lv.stats["samples_per_chunk"],
        "constraint_scale": up.constraint_scale, "fits": lv.report["fits"], "reasons": lv.report["reasons"],
        "warmup_compile_s": warm, "recompiled_during_updates": recompiled, "repeats": reps,
        "local_s": {"min": min(loc), "median": statistics.median(loc), "all": loc},
        "full_s": {"min": min(full), "median": statistics.median(full), "all": full},
        "ratio_full_over_local": statistics.median(full) / statistics.median(loc),
        "local_split_s": {"constraint": lv.stats["constraint_s"], "solve": lv.stats["solve_s"]},
        "full_split_s": {"constraint": fv.stats["constraint_s"], "solve": fv.stats["solve_s"]},
        "V_range_window": rng,
        "diff_interior_all": {"max": float(d_all.max()), "mean": float(d_all.mean())},
        "diff_interior_outside_obstacle": {"max": float(d_out.max()), "mean": float(d_out.mean())},
        "diff_t0_outside_obstacle": {"max": float(d_t0.max()), "mean": float(d_t0.mean())},
        "V_at_e0_t0": {"local": v_e0[0], "full": v_e0[1], "table": float(hjb.interpolate(setup.grid, V, e0[None])[0][0])},
        "wings": wings, "concurrent": conc, "formation_images": images, "budget_s": BUDGET_S, "loadavg_end": os.getloadavg(),
        "cpus": os.cpu_count(),
        **tinfo,
    }
    worst = max(u["wall_s"] for rnd in conc for u in rnd)
    worst_img = max(u["wall_s"] for rnd in images for u in rnd)
    res["goals"] = [
        {"goal": "every vehicle's update on a window (centred, side or rear), no full-grid fallback",
         "met": all(u["grid"] != "full" for rnd in conc for u in rnd),
         "detail": ", ".join(f"vehicle {u['vehicle']}: {u['grid']}" + (
             f" (swept obstacle over e_cross {u['swept_cross_range']} m: no window leaves room at "
             f"{up.dx_pos:g} m cells)" if u["grid"] == "full" and u.get("swept_cross_range") else "")
             for u in conc[0])},
        {"goal": f"each update below its {BUDGET_S:g} s budget, the three at once (threads)", "met": worst < BUDGET_S,
         "detail": f"worst {worst:.2f} s over {reps} rounds"},
        {"goal": "nothing compiles during the updates", "met": recompiled == 0, "detail": f"{recompiled} programs"},
        {"goal": f"with the formation images (formation_obstacles=True, off by default) each update below its "
                 f"{BUDGET_S:g} s budget, the three at once", "met": worst_img < BUDGET_S,
         "detail": f"worst {worst_img:.2f} s over {reps} rounds; grids "
                   + ", ".join(f"vehicle {u['vehicle']}: {u['grid']}" for u in images[0])},
    ]
    r = lambda x: f"{x:.3g}"
    print(f"local value update, triangle scenario, vehicle 0, t0 = {t0:g} s ({'quick' if a.quick else 'full'})")
    print(f"table {'x'.join(map(str, res['grid']))} ({tinfo['table_solve_s']:.1f} s to solve), window "
          f"{'x'.join(map(str, res['window']))} ({res['leader_window']}) = {res['region_fraction']:.1%} of the nodes, horizon "
          f"{res['horizon_s']:g} s = {res['chunks']} chunks x {a.chunk:g} s, {res['steps']} steps; "
          f"fits: {res['fits']}; recompiles during updates: {recompiled}")
    print(f"| {'':18} | {'wall s (median)':>15} | {'min':>7} | {'constraint s':>12} | {'solve s':>8} |")
    print(f"|{'-' * 20}|{'-' * 17}|{'-' * 9}|{'-' * 14}|{'-' * 10}|")
    for name, s, st in (("local update", res["local_s"], lv.stats), ("full re-solve", res["full_s"], fv.stats)):
        print(f"| {name:18} | {s['median']:15.3f} | {s['min']:7.3f} | {st['constraint_s']:12.3f} | {st['solve_s']:8.3f} |")
    print(f"ratio full / local: {res['ratio_full_over_local']:.2f}")
    print(f"|V_local - V_full| in the window interior, V range {r(rng)}:")
    for key, lab in (("diff_interior_all", "all nodes, all times"),
                     ("diff_interior_outside_obstacle", f"outside obstacle + {dx:g} m, all times"),
                     ("diff_t0_outside_obstacle", "outside obstacle, at t0")):
        x = res[key]
        print(f"  {lab:36} max {r(x['max'])} ({x['max'] / rng:.1%})  mean {r(x['mean'])} ({x['mean'] / rng:.2%})")
    print(f"  V(t0, e0=0): local {v_e0[0]:.2f}, full {v_e0[1]:.2f}, table (no obstacle) {res['V_at_e0_t0']['table']:.2f}")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    for w in wings:
        print(f"wing {w['vehicle']}: {w['grid']} window {w['wall_s']:.2f} s, full grid {w['full_s']:.2f} s")
    for k, rnd in enumerate(conc):
        print(f"three updates at once, round {k + 1}: " + ", ".join(
            f"vehicle {u['vehicle']} {u['grid']} {u['wall_s']:.2f} s" for u in rnd))
    for k, rnd in enumerate(images):
        print(f"with formation images, round {k + 1}: " + ", ".join(
            f"vehicle {u['vehicle']} {u['grid']} {u['wall_s']:.2f} s" for u in rnd))
    print("goals")
    for g in res["goals"]:
        print(f"  [{'met' if g['met'] else 'NOT met'}] {g['goal']}: {g['detail']}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, default=float))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
