"""LQ MPC (seed sec. 2.3) against the reach-set MPC (sec. 2.4), side by side in one run.

Same scenarios, seeds, noise realisations and channel for both controllers: every Table 2.1 cell,
the triangle meeting an obstacle (Fig. 2.3 left), the pair with dropouts (Fig. 2.3 right); then the
per-vehicle step time of each, warm (median, p99, max, ratio; the LQ MPC's phases and OSQP's own
solve time) for n = 2, 5, 10, 20, 50 (two neighbours each), with and without an obstacle in view.
Prints TM, FM, CM, C of both beside the seed's numbers, and the goals: reach-set C lower than LQ
MPC in every cell, step median <= 0.1 x LQ MPC, p99 <= 1 ms per vehicle, zero collisions, and the
speed goals of issue 10 (:func:`speed_goals`).

    python benchmarks/compare_controllers.py --quick --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.sim.experiments import (  # noqa: E402
    METRICS, ROW_TITLES, SEED_NOMINAL, SEED_TABLE, Cell, run_cells, table_cells)
from reachmpc.sim.metrics import metrics  # noqa: E402
from reachmpc.reachset.precompute import ensure_table, load_config  # noqa: E402
from reachmpc.mission.reference import Formation  # noqa: E402
from reachmpc.mission.scenario import FormationSection, load_scenario, scenario_path  # noqa: E402
from reachmpc.sim.simulate import simulate  # noqa: E402


def get_table(args) -> str:
    """The default table (reused when valid, else built: about 20 s): the same one the README's
    main job uses, also in --quick mode (a coarser grid resolves the obstacle too poorly)."""
    folder, reused = ensure_table(load_config(None), args.table, progress=False, log=lambda *a: None)
    print(f"table: {folder} ({'reused' if reused else 'built'})")
    return str(folder)


def controllers(table):
    return {"lqmpc": factory("lqmpc"), "reachset": factory("reachset", table=table)}


def mission(make, sc, seed=0):
    res = simulate(sc, make(sc), seed=seed)
    m = metrics(res)
    st = res.step_times[1:].ravel() * 1e3
    return {**m, "collisions": res.collisions, "min_obstacle_distance": res.min_obstacle_distance,
            "median_ms": float(np.median(st)), "p99_ms": float(np.percentile(st, 99)),
            "message_bytes": res.max_message_bytes, "fallbacks": res.fallback_count,
            "local_updates": [r.stats for r in res.local_updates]}


#: Formation sizes of the speed section (fixed neighbour count: two each, line abreast).
SPEED_NS, SPEED_NS_QUICK = (2, 5, 10, 20, 50), (2, 5)
#: An 8 m x 8 m box across the middle of the formation, 20 m ahead, in view from the first step.
SPEED_OBSTACLE = ((20.0, -4.0), (28.0, -4.0), (28.0, 4.0), (20.0, 4.0))
#: Per-phase keys of the LQ MPC's step info (reachmpc.lqmpc.controller.LQMPC._solve), in ms.
LQ_PHASES = ("t_linearise_ms", "t_update_ms", "t_solve_ms", "t_osqp_ms", "t_osqp_update_ms")


def _stats(v):
    v = np.asarray(v, float)
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v))}


def speed_scenario(n, duration, obstacle=False):
    """The side-by-side mission widened to a line abreast of ``n`` (10 m apart, two neighbours
    each) on a straight line at 1 m/s, optionally with :data:`SPEED_OBSTACLE` visible from
    ``t = 0``. Straight, because on the seed's sine (radius of curvature down to 51 m) a slot more
    than about 50 m off the path has a reference the vehicle cannot fly (it stops or reverses on
    the inside of each turn): from n = 10 on the step time would then measure that, not n."""
    from reachmpc.mission.scenario import ObstacleSection, ReferenceSection

    base = load_scenario(scenario_path("side_by_side"))
    f = Formation.line_abreast(n, spacing=10.0, neighbours=2)
    obs = (ObstacleSection(polygon=SPEED_OBSTACLE, appear_time=0.0, safety_radius=2.0),) if obstacle else ()
    return base.with_(formation=FormationSection(offsets=f.offsets, edges=f.edges), duration=float(duration),
                      obstacles=obs, reference=ReferenceSection(kind="line", speed=base.reference.speed))


def _timed_run(make, n, duration, seed=0, obstacle=False):
    """One speed mission: step times (M, n) in ms and the per-step infos."""
    sc = speed_scenario(n, duration, obstacle)
    res = simulate(sc, make(sc), seed=seed)
    return res.step_times * 1e3, res.infos, res.collisions


def _summary(runs):
    """Pool :func:`_timed_run` results (repeats) into the JSON record of :func:`step_times`."""
    st = np.concatenate([r[0][1:].ravel() for r in runs])
    infos = [inf for r in runs for row in r[1][1:] for inf in row]
    out = {**_stats(st), "first_step_ms": float(max(r[0][0].max() for r in runs)), "steps": int(st.size),
           "repeats": len(runs), "collisions": int(sum(r[2] for r in runs))}
    solved = [(t, inf) for t, inf in zip(st, infos) if "t_solve_ms" in inf]
    if solved:
        out["phases"] = {k: _stats([inf[k] for _, inf in solved]) for k in LQ_PHASES}
        # the rest of the step: neighbour estimates (NeighbourModel), tracker hand-over, message
        out["phases"]["t_other_ms"] = _stats([t - inf["t_linearise_ms"] - inf["t_update_ms"] - inf["t_solve_ms"]
                                              for t, inf in solved])
        it = [inf["iters"] for _, inf in solved]
        out["osqp_iters"] = {"median": float(np.median(it)), "p99": float(np.percentile(it, 99))}
    return out


def step_times(make, n, duration, seed=0, obstacle=False):
    """Per-vehicle upper-layer step time (wall, ms) on :func:`speed_scenario`: median / p99 / max
    over every vehicle and step but the first (``first_step_ms``: one-off set-up, reported apart),
    and for the LQ MPC its phases (``phases``: rollout + ZOH, QP update, solve call, OSQP's own
    solve and matrix-update times, the rest) and OSQP iterations."""
    return _summary([_timed_run(make, n, duration, seed, obstacle)])


def speed_section(ctrls, quick, out, repeats=None):
    """Both controllers, the same missions, serial and interleaved (per n and obstacle setting,
    ``repeats`` rounds of LQ MPC then reach-set, times pooled) so they meet the same machine load.
    The reach-set MPC runs with ``local_updates=False`` here: with an obstacle in view its step is
    the obstacle-rejecting step it takes while a local value update is pending (issue 10 item 3);
    the update itself is timed by the missions section."""
    import os

    rs_noupd = factory("reachset", table=ctrls["reachset"].table, local_updates=False)
    makers = {"lqmpc": ctrls["lqmpc"], "reachset": rs_noupd}
    ns = SPEED_NS_QUICK if quick else SPEED_NS
    dur = 15.0 if quick else 40.0
    repeats = repeats or (1 if quick else 2)
    load0, t_start = os.getloadavg(), time.perf_counter()
    warm = {}
    for name, make in makers.items():  # compile / load before any timing (numba, JAX, tables)
        t0 = time.perf_counter()
        step_times(make, 2, 2 * 0.5, obstacle=True)
        warm[name] = time.perf_counter() - t0
    out["speed_warmup_s"] = warm
    print(f"\nper-vehicle step time [ms], line abreast, 2 neighbours each, {dur:g} s missions x {repeats}, "
          f"warm (compile + first load: LQ {warm['lqmpc']:.1f} s, RS {warm['reachset']:.1f} s); "
          f"load average {load0[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'n':>4}{'obst':>5}{'LQ med':>9}{'LQ p99':>9}{'LQ max':>9}{'OSQP med':>10}{'RS med':>9}{'RS p99':>9}"
          f"{'RS max':>9}{'RS/LQ':>8}")
    obst_runs = {}
    for n in ns:
        for obstacle in (False, True):
            runs = {"lqmpc": [], "reachset": []}
            for _ in range(repeats):
                for name, make in makers.items():
                    runs[name].append(_timed_run(make, n, dur, obstacle=obstacle))
            a, b = _summary(runs["lqmpc"]), _summary(runs["reachset"])
            ratio = b["median_ms"] / a["median_ms"]
            row = {"lqmpc": a, "reachset": b, "ratio_median": ratio}
            if obstacle:
                obst_runs[n] = row
            else:
                out["speed"][n] = row
            osqp = a["phases"]["t_osqp_ms"]["median_ms"]
            print(f"{n:>4}{'yes' if obstacle else 'no':>5}{a['median_ms']:>9.3f}{a['p99_ms']:>9.3f}{a['max_ms']:>9.3f}"
                  f"{osqp:>10.3f}{b['median_ms']:>9.3f}{b['p99_ms']:>9.3f}{b['max_ms']:>9.3f}{ratio:>8.3f}")
    out["speed_obstacle"] = obst_runs
    out["speed_machine"] = {"cpus": os.cpu_count(), "loadavg_start": load0, "loadavg_end": os.getloadavg(),
                            "repeats": repeats, "duration_s": dur, "wall_s": time.perf_counter() - t_start}
    for n in (ns[0], ns[-1]):
        ph = out["speed"][n]["lqmpc"]["phases"]
        print(f"LQ MPC phases at n = {n} (median ms): " + ", ".join(
            f"{k[2:-3]} {v['median_ms']:.3f}" for k, v in ph.items())
              + f"; OSQP iterations median {out['speed'][n]['lqmpc']['osqp_iters']['median']:.0f}")


def speed_goals(out, T, wall_s, quick):
    """Issue 10's speed goals, each with its figure (``met`` False where missed)."""
    sp, so = out["speed"], out["speed_obstacle"]
    ns = sorted(sp)
    lq = sp[2]["lqmpc"]
    rows = [(n, o, r) for n in ns for o, r in ((False, sp[n]), (True, so[n]))]
    rs_med = max(r["reachset"]["median_ms"] for _, _, r in rows)
    rs_p99 = max(r["reachset"]["p99_ms"] for _, _, r in rows)
    ratio = max(r["ratio_median"] for _, _, r in rows)
    steps = [r[c]["max_ms"] for _, _, r in rows for c in ("lqmpc", "reachset")]
    # the obstacle and dropout missions (with the reach-set MPC's local value updates) count only
    # if they report their largest step; without it the goal cannot be shown, so it is not met
    mis = [r for m in out["missions"].values() for r in m.values() if r is not None]
    shown = bool(mis) and all("max_ms" in r for r in mis)
    steps_all = steps + [r["max_ms"] for r in mis if "max_ms" in r]
    worst = max(steps_all)
    covered = ("speed runs and missions" if shown else
               f"speed runs only: {max(steps):.1f} ms; the missions report no largest step (max_ms)")
    flat = sp[ns[-1]]["reachset"]["median_ms"] / sp[ns[0]]["reachset"]["median_ms"]
    goals = [
        ("LQ MPC pair, N_p = 20: median step <= 1.0 ms", lq["median_ms"] <= 1.0, f"{lq['median_ms']:.3f} ms"),
        ("LQ MPC pair, N_p = 20: p99 step <= 2 ms", lq["p99_ms"] <= 2.0, f"{lq['p99_ms']:.3f} ms"),
        ("reach-set median <= 0.1 ms per vehicle, with and without obstacle", rs_med <= 0.1,
         f"worst {rs_med:.3f} ms over n = {ns}"),
        ("reach-set p99 <= 0.3 ms per vehicle, with and without obstacle", rs_p99 <= 0.3,
         f"worst {rs_p99:.3f} ms over n = {ns}"),
        ("ratio of medians reach-set / LQ MPC <= 0.1 for every n", ratio <= 0.1, f"worst {ratio:.3f}"),
        (f"max controller step time below T = {T:g} s, every mission", shown and worst < 1e3 * T,
         f"{worst:.1f} ms ({covered})"),
        (f"reach-set per-vehicle time flat in n (n = {ns[-1]} within 1.5x of n = {ns[0]})", flat <= 1.5,
         f"{flat:.2f}x"),
    ]
    if not quick:
        sw = out["speed_machine"]["wall_s"]
        goals.append(("full run >= 4x faster than 334 s", wall_s <= 334.0 / 4,
                      f"{wall_s:.0f} s, of which the speed section {sw:.0f} s, load average "
                      f"{out['speed_machine']['loadavg_start'][0]:.1f}-{out['speed_machine']['loadavg_end'][0]:.1f}"))
    return goals


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 seed, 4 cells, 60 s missions, small table (CI)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 10, quick 1)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes for the Table 2.1 cells")
    ap.add_argument("--table", default=str(ROOT / "tables" / "default"),
                    help="table folder, reused if valid, else built from the built-in default config "
                         "(default: tables/default)")
    ap.add_argument("--json", default=None, help="write every number here")
    args = ap.parse_args(argv)
    seeds = list(range(args.seeds if args.seeds else (1 if args.quick else 10)))
    duration = 60.0 if args.quick else None
    cells = table_cells(no_prediction=False)
    if args.quick:
        cells = [cells[0], Cell("none", (0.0, 0.1)), Cell("ideal", (0.0, 0.25)), Cell("delay", (0.1, 0.02))]
    table = get_table(args)
    ctrls = controllers(table)
    t0 = time.perf_counter()
    out = {"seeds": seeds, "duration": duration, "table": table, "cells": {}, "missions": {}, "speed": {}}

    # --- Table 2.1 cells, both controllers, same seeds ---------------------------------------
    res = {name: run_cells(make, cells, seeds, jobs=args.jobs, duration=duration, progress=False)
           for name, make in ctrls.items()}
    print("\nTable 2.1 cells: mean over seeds (seed's numbers from the chapter's Table 2.1)")
    head = "cell".ljust(44) + "".join(f"{c + ' ' + k:>11}" for c in ("LQ", "RS") for k in METRICS) + f"{'seed C':>9}"
    print(head)
    wins = []
    for label in res["lqmpc"]:
        a, b = res["lqmpc"][label], res["reachset"][label]
        cell = a.cell
        seed_vals = SEED_NOMINAL if tuple(cell.noise) == (0.0, 0.0) else SEED_TABLE.get(cell.row, {}).get(
            tuple(cell.noise))
        title = f"{ROW_TITLES[cell.row]} ({cell.noise[0]:g}, {cell.noise[1]:g})"
        vals = [a.mean(k) for k in METRICS] + [b.mean(k) for k in METRICS]
        print(title.ljust(44) + "".join(f"{v:>11.2f}" for v in vals) + f"{seed_vals[3] if seed_vals else float('nan'):>9.1f}")
        wins.append(b.mean("C") < a.mean("C"))
        out["cells"][label] = {"lqmpc": a.to_json(), "reachset": b.to_json(), "seed": seed_vals}

    # --- obstacle and dropouts -----------------------------------------------------------------
    print("\nmissions".ljust(24) + f"{'ctrl':>10}{'TM':>8}{'FM':>8}{'CM':>8}{'C':>10}{'coll':>6}{'min d':>7}"
          f"{'med ms':>8}{'p99 ms':>8}{'bytes':>7}")
    for name in ("triangle_obstacle", "dropouts"):
        sc = load_scenario(scenario_path(name))
        if args.quick and name == "dropouts":
            sc = sc.with_(duration=100.0)
        out["missions"][name] = {}
        for cname, make in ctrls.items():
            r = mission(make, sc)
            out["missions"][name][cname] = r
            print(f"{name:<23}{cname:>10}{r['TM']:>8.2f}{r['FM']:>8.2f}{r['CM']:>8.2f}{r['C']:>10.1f}"
                  f"{r['collisions']:>6d}{min(r['min_obstacle_distance'], 99.0):>7.2f}{r['median_ms']:>8.3f}"
                  f"{r['p99_ms']:>8.3f}{r['message_bytes']:>7d}")

    # --- step time and scaling (serial, so the two controllers meet the same machine load) ------
    speed_section(ctrls, args.quick, out)

    # --- goals -----------------------------------------------------------------------------------
    sp = out["speed"][2]
    coll = sum(r["collisions"] for m in out["missions"].values() for r in m.values() if r is not None)
    rs_coll = sum(m["reachset"]["collisions"] for m in out["missions"].values())
    goals = [
        ("reach-set C lower than LQ MPC in every cell", all(wins), f"{sum(wins)}/{len(wins)} cells"),
        ("reach-set step median <= 0.1 x LQ MPC", sp["ratio_median"] <= 0.1, f"ratio {sp['ratio_median']:.3f} (n=2)"),
        ("reach-set step p99 <= 1 ms per vehicle", sp["reachset"]["p99_ms"] <= 1.0,
         f"{sp['reachset']['p99_ms']:.3f} ms (n=2)"),
        ("zero collisions (reach-set)", rs_coll == 0, f"{rs_coll} reach-set, {coll} both"),
    ]
    goals += speed_goals(out, load_scenario(scenario_path("side_by_side")).mpc.T, time.perf_counter() - t0, args.quick)
    out["goals"] = [{"goal": g, "met": bool(ok), "detail": d} for g, ok, d in goals]
    print("\ngoals")
    for g, ok, d in goals:
        print(f"  [{'met' if ok else 'NOT met'}] {g}: {d}")
    finite = all(v[c]["finite"] for v in out["cells"].values() for c in ("lqmpc", "reachset"))
    out["all_finite"] = finite
    out["wall_s"] = time.perf_counter() - t0
    print(f"\nall runs finite: {finite}; wall {out['wall_s']:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0 if finite else 1


if __name__ == "__main__":
    sys.exit(main())
