"""Reproduce the seed's Table 2.1 with the decentralised LQ MPC (section 2.3).

The pair side by side on the sine wave at 1 m/s (``reachmpc/data/side_by_side.toml``); three
communication modes (none; ideal; 0.1 s delay = 150 m, with prediction) x three noise levels,
10 seeds each, the no-noise no-delay case, and the delay rows without prediction to test the
third conclusion. Prints our mean (std) beside the seed's numbers, checks the seed's three
conclusions, and times the LQ MPC step for N_p in {10, 20, 40} (warm, after one compiling run;
per vehicle median / p99 / max, the phases of the step and OSQP's own solve time).

    python benchmarks/table_2_1.py [--quick] [--jobs 2] [--seeds 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from reachmpc.control.registry import factory
from reachmpc.mission.scenario import MPCSection, load_scenario, scenario_path
from reachmpc.sim.experiments import (METRICS, NOISES, ROW_TITLES, SEED_NOMINAL, SEED_TABLE, Cell, check_conclusions,
                                      find_cell, run_cells, table_cells)
from reachmpc.sim.simulate import simulate

#: Phases of the LQ MPC step (reachmpc.lqmpc.controller.LQMPC._solve info), ms.
PHASES = ("t_linearise_ms", "t_update_ms", "t_solve_ms", "t_osqp_ms", "t_osqp_update_ms")


def _stats(v):
    v = np.asarray(v, float)
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v))}


def step_times(make, horizons=(10, 20, 40), duration=60.0, seed=0) -> dict:
    """Upper-layer step time (the whole :meth:`step`) of the pair, ideal channel, noise (0, 0.1),
    per prediction horizon: per vehicle median / p99 / max (ms), the step's phases and OSQP's
    iterations. Warm: one short run per horizon first (numba compilation, OSQP set-up), and the
    first step of the timed run (controller set-up) is reported apart as ``first_step_ms``."""
    base = load_scenario(scenario_path("side_by_side"))
    out = {}
    for N in horizons:
        sc = Cell("ideal", NOISES[0]).scenario(base, duration)
        sc = sc.with_(mpc=MPCSection(horizon=int(N), control_horizon=1, T=sc.mpc.T))
        simulate(sc.with_(duration=2.0), make(sc), seed=seed)
        res = simulate(sc, make(sc), seed=seed)
        st = res.step_times[1:] * 1e3
        per = {f"vehicle_{i}": _stats(st[:, i]) for i in range(st.shape[1])}
        infos = [inf for row in res.infos[1:] for inf in row if "t_solve_ms" in inf]
        per["phases"] = {k: _stats([inf[k] for inf in infos]) for k in PHASES}
        per["osqp_iters"] = {"median": float(np.median([inf["iters"] for inf in infos])),
                             "p99": float(np.percentile([inf["iters"] for inf in infos], 99))}
        per["first_step_ms"] = float(res.step_times[0].max() * 1e3)
        out[int(N)] = per
    return out


def format_table(results) -> str:
    """The seed's layout: one line per row and noise level block, ours then (seed)."""
    by = {(v.cell.row, tuple(v.cell.noise)): v for v in results.values()}
    head = f"{'':32}" + "".join(f"{f'mean={m:g} var={v:g}':^44}" for m, v in NOISES)
    sub = f"{'':32}" + "".join("".join(f"{k:>11}" for k in METRICS) for _ in NOISES)
    lines = [head, sub]
    for row in ("none", "ideal", "delay", "delay-nopred"):
        if not any(r == row for r, _ in by):
            continue
        ours, seed = f"{ROW_TITLES[row]:32}", f"{'  seed':32}"
        for nz in NOISES:
            m = by.get((row, nz))
            for j, k in enumerate(METRICS):
                ours += f"{m.mean(k):>11.1f}" if m else f"{'-':>11}"
                s = SEED_TABLE.get(row, {}).get(nz)
                seed += f"{'(' + format(s[j], '.1f') + ')':>11}" if s else f"{'':>11}"
        lines += [ours, seed]
    nom = find_cell(results, "ideal", (0.0, 0.0))
    if nom:
        lines.append("no noise, no delay: " + ", ".join(
            f"{k} = {nom.mean(k):.1f} (seed {s})" for k, s in zip(METRICS, SEED_NOMINAL)))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, 60 s missions, short timing (< 1 min)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 10, quick 2)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes (default 2)")
    ap.add_argument("--json", default=None, help="write every cell (mean, std, values) here")
    ap.add_argument("--no-speed", action="store_true", help="skip the step-time section")
    args = ap.parse_args(argv)
    if args.jobs < 1 or (args.seeds is not None and args.seeds < 1):
        ap.error("--jobs and --seeds must be >= 1")
    n_seeds = args.seeds or (2 if args.quick else 10)
    duration = 60.0 if args.quick else None
    t0 = time.perf_counter()
    lqmpc = factory("lqmpc")
    results = run_cells(lqmpc, table_cells(), range(n_seeds), jobs=args.jobs,
                        duration=duration, progress=sys.stderr.isatty() or bool(os.environ.get("TQDM")))
    print(f"Table 2.1 (LQ MPC, mean over {n_seeds} seeds{', 60 s missions' if args.quick else ''}; "
          "seed's values in parentheses; units of reachmpc.sim.metrics)")
    print(format_table(results))
    bad = [k for k, v in results.items() if not v.finite]
    fb = sum(v.fallbacks for v in results.values())
    print(f"non-finite runs: {len(bad)}; solver fallbacks (all runs): {fb}")
    concl = check_conclusions(results)
    print("Seed's conclusions in our numbers:")
    for c in concl:
        print(f"  [{'holds' if c['holds'] else 'DOES NOT HOLD'}] {c['id']} {c['text']} ({c['detail']})")
    speed = None
    if not args.no_speed:
        speed = step_times(lqmpc, duration=15.0 if args.quick else 60.0)
        print("LQ MPC step time, warm (whole step: estimates, linearisation, QP update, solve), ms:")
        for N, per in speed.items():
            veh = [k for k in per if k.startswith("vehicle_")]
            print(f"  N_p = {N:>2}: " + "; ".join(
                f"{v}: median {per[v]['median_ms']:.2f}, p99 {per[v]['p99_ms']:.2f}, max {per[v]['max_ms']:.2f}"
                for v in veh))
            ph = per["phases"]
            print(f"           phases (median): rollout+ZOH {ph['t_linearise_ms']['median_ms']:.3f}, QP update "
                  f"{ph['t_update_ms']['median_ms']:.3f}, solve call {ph['t_solve_ms']['median_ms']:.3f} "
                  f"(OSQP alone {ph['t_osqp_ms']['median_ms']:.3f}, its matrix update "
                  f"{ph['t_osqp_update_ms']['median_ms']:.3f}); OSQP iterations median "
                  f"{per['osqp_iters']['median']:.0f}, p99 {per['osqp_iters']['p99']:.0f}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    if args.json:
        out = {"quick": args.quick, "seeds": n_seeds, "duration": duration, "cells": {k: v.to_json() for k, v in results.items()},
               "seed_table": {r: {f"{m:g},{v:g}": s for (m, v), s in d.items()} for r, d in SEED_TABLE.items()},
               "seed_nominal": SEED_NOMINAL, "conclusions": concl, "step_time": speed}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
