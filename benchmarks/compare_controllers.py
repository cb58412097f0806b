"""LQ MPC (seed sec. 2.3) against the reach-set MPC (sec. 2.4), side by side in one run.

Same scenarios, seeds, noise realisations and channel for both controllers: every Table 2.1 cell,
the triangle meeting an obstacle (Fig. 2.3 left), the pair with dropouts (Fig. 2.3 right); then the
per-vehicle step time of each (median, p99, ratio) and its scaling with the formation size
(n = 2, 5, 10, 20, two neighbours each). Prints TM, FM, CM, C of both beside the seed's numbers,
and the goals: reach-set C lower than LQ MPC in every cell, step median <= 0.1 x LQ MPC,
p99 <= 1 ms per vehicle, zero collisions.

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


#: formation-in-value tables (docs/design.md sec. 7.1): position weight Q + m L for the Laplacian
#: eigenvalues m of the missions' local formation graphs (pair: 2, triangle: 3)
FORMATION_MODES = (2, 3)


def get_value_tables(args) -> tuple:
    out = []
    for m in FORMATION_MODES:
        cfg = load_config(ROOT / "precompute" / f"formation_n{m}.toml")
        folder, reused = ensure_table(cfg, ROOT / "tables" / f"formation_n{m}", progress=False, log=lambda *a: None)
        print(f"table: {folder} ({'reused' if reused else 'built'})")
        out.append(str(folder))
    return tuple(out)


def controllers(table, value_tables=()):
    return {"lqmpc": factory("lqmpc"), "reachset": factory("reachset", table=table, value_tables=value_tables)}


def mission(make, sc, seed=0):
    res = simulate(sc, make(sc), seed=seed)
    m = metrics(res)
    st = res.step_times[1:].ravel() * 1e3
    return {**m, "collisions": res.collisions, "min_obstacle_distance": res.min_obstacle_distance,
            "median_ms": float(np.median(st)), "p99_ms": float(np.percentile(st, 99)),
            "message_bytes": res.max_message_bytes, "fallbacks": res.fallback_count,
            "local_updates": [r.stats for r in res.local_updates]}


def step_times(make, n, duration, seed=0):
    """Per-vehicle step time on a line-abreast formation of n (two neighbours each)."""
    base = load_scenario(scenario_path("side_by_side"))
    f = Formation.line_abreast(n, spacing=10.0, neighbours=2)
    sc = base.with_(formation=FormationSection(offsets=f.offsets, edges=f.edges), duration=float(duration))
    res = simulate(sc, make(sc), seed=seed)
    st = res.step_times[1:].ravel() * 1e3
    return {"median_ms": float(np.median(st)), "p99_ms": float(np.percentile(st, 99))}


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
    ctrls = controllers(table)  # the speed section's (plain table: any formation size)
    ctrls_fv = controllers(table, get_value_tables(args))  # cells and missions: formation in the value
    t0 = time.perf_counter()
    out = {"seeds": seeds, "duration": duration, "table": table, "cells": {}, "missions": {}, "speed": {}}

    # --- Table 2.1 cells, both controllers, same seeds ---------------------------------------
    res = {name: run_cells(make, cells, seeds, jobs=args.jobs, duration=duration, progress=False)
           for name, make in ctrls_fv.items()}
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
        d = np.asarray(b.metrics["C"].values) - np.asarray(a.metrics["C"].values)  # paired by seed
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        wins.append((title, b.mean("C") <= a.mean("C"), b.mean("C"), a.mean("C"), se))
        out["cells"][label] = {"lqmpc": a.to_json(), "reachset": b.to_json(), "seed": seed_vals}

    # --- obstacle and dropouts -----------------------------------------------------------------
    print("\nmissions".ljust(24) + f"{'ctrl':>10}{'TM':>8}{'FM':>8}{'CM':>8}{'C':>10}{'coll':>6}{'min d':>7}"
          f"{'med ms':>8}{'p99 ms':>8}{'bytes':>7}")
    for name in ("triangle_obstacle", "dropouts"):
        sc = load_scenario(scenario_path(name))
        if args.quick and name == "dropouts":
            sc = sc.with_(duration=100.0)
        out["missions"][name] = {}
        for cname, make in ctrls_fv.items():
            r = mission(make, sc)
            out["missions"][name][cname] = r
            print(f"{name:<23}{cname:>10}{r['TM']:>8.2f}{r['FM']:>8.2f}{r['CM']:>8.2f}{r['C']:>10.1f}"
                  f"{r['collisions']:>6d}{min(r['min_obstacle_distance'], 99.0):>7.2f}{r['median_ms']:>8.3f}"
                  f"{r['p99_ms']:>8.3f}{r['message_bytes']:>7d}")

    # --- step time and scaling (serial, so the two controllers meet the same machine load) ------
    ns = (2, 5) if args.quick else (2, 5, 10, 20)
    dur = 15.0 if args.quick else 40.0
    print(f"\nper-vehicle step time [ms], line abreast, 2 neighbours each, {dur:g} s missions")
    print(f"{'n':>4}{'LQ med':>10}{'LQ p99':>10}{'RS med':>10}{'RS p99':>10}{'RS/LQ':>9}")
    for n in ns:
        a, b = step_times(ctrls["lqmpc"], n, dur), step_times(ctrls["reachset"], n, dur)
        ratio = b["median_ms"] / a["median_ms"]
        out["speed"][n] = {"lqmpc": a, "reachset": b, "ratio_median": ratio}
        print(f"{n:>4}{a['median_ms']:>10.3f}{a['p99_ms']:>10.3f}{b['median_ms']:>10.3f}{b['p99_ms']:>10.3f}{ratio:>9.3f}")

    # --- goals -----------------------------------------------------------------------------------
    sp = out["speed"][2]
    coll = sum(r["collisions"] for m in out["missions"].values() for r in m.values() if r is not None)
    rs_coll = sum(m["reachset"]["collisions"] for m in out["missions"].values())
    lost = [w for w in wins if not w[1]]
    cell_detail = f"{len(wins) - len(lost)}/{len(wins)} cells" + "".join(
        f"; {t}: RS {rs:.1f} vs LQ {lq:.1f} (paired diff SE {se:.1f})" for t, _, rs, lq, se in lost)
    ms = out["missions"]
    obs = [(n, ms[n]["reachset"]["C"], ms[n]["lqmpc"]["C"]) for n in ("triangle_obstacle", "dropouts")]
    goals = [
        ("reach-set C <= LQ MPC C in every Table 2.1 cell (mean over seeds)", not lost, cell_detail),
        ("reach-set C <= LQ MPC C on triangle + obstacle and dropouts", all(r <= q for _, r, q in obs),
         "; ".join(f"{n}: RS {r:.1f} vs LQ {q:.1f}" for n, r, q in obs)),
        ("reach-set step median <= 0.1 x LQ MPC", sp["ratio_median"] <= 0.1, f"ratio {sp['ratio_median']:.3f} (n=2)"),
        ("reach-set step p99 <= 1 ms per vehicle", sp["reachset"]["p99_ms"] <= 1.0,
         f"{sp['reachset']['p99_ms']:.3f} ms (n=2)"),
        ("zero collisions (reach-set)", rs_coll == 0, f"{rs_coll} reach-set, {coll} both"),
    ]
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
