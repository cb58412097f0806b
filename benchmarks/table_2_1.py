"""Reproduce the seed's Table 2.1 under each interpretation of its experiment (issue 11).

The pair side by side on the sine wave at 1 m/s (``reachmpc/data/side_by_side.toml``); three
communication modes (none; ideal; 0.1 s delay = 150 m, with prediction) x three noise levels,
10 seeds each, the no-noise no-delay case, and the delay rows without prediction to test the
third conclusion; all of it once per :class:`~reachmpc.sim.experiments.Interpretation`
(navigation: true-state ``fix`` or dead reckoning reset by ``acoustic_fix`` position fixes over
the channel; noise entering the body accelerations or the velocities as a random current; one
draw per period or per simulation step). Prints our mean beside the seed's numbers, checks the
seed's five conclusions (1a, 1b, 2, 3a, 3b) and compares its ratios C(no comm) / C(comm) and
C(mean 0.1) / C(var 0.25) with ours, ranks the interpretations, runs the reach-set MPC under the
embedded scenarios' (default) interpretation and reports its conclusions too, and times the LQ MPC step for N_p in {10, 20, 40} (warm, after one compiling run;
per vehicle median / p99 / max, the phases of the step and OSQP's own solve time).

Every conclusion that fails is explained from the cells themselves (:func:`explain`): for 3b the
seed-paired difference C(prediction) - C(no prediction) with its standard error, and whether the
stale-data row even beats instant communication (then the stale data cannot help by information:
it is a bias, docs/design.md section 4). ``goals`` is a list of ``{goal, met, detail}``.

    python benchmarks/table_2_1.py [--quick] [--jobs 2] [--seeds 10] [--duration S] [--json out.json]
        [--interpretations acoustic_fix/velocity/step ...] [--controllers lqmpc reachset]
        [--runs runs.jsonl [--resume]] [--backend loky|dask [--scheduler ADDRESS]]

``--runs`` streams one JSON line per finished run (cell, controller, seed, metrics); ``--resume``
continues a killed sweep from it; ``--backend dask`` runs on dask.distributed (docs/design.md,
"Sweeps"); the results are identical either way.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.mission.config import ConfigError  # noqa: E402
from reachmpc.mission.scenario import load_scenario, scenario_path  # noqa: E402
from reachmpc.sim.experiments import (INTERPRETATIONS, METRICS, NOISES, ROW_TITLES, SEED_NOMINAL,  # noqa: E402
                                      SEED_TABLE, Cell, Interpretation, check_conclusions, find_cell, paired_difference,
                                      rank_interpretations, ratio_comparison, run_cells, step_time_benchmark,
                                      table_cells, add_sweep_arguments, sweep_options)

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


def run_interpretation(make, ip, seeds, args, duration, progress, sweep=None):
    """Every cell of the table under ``ip`` for one controller: results, conclusions, ratios."""
    res = run_cells(make, table_cells(interpretation=ip), seeds, jobs=args.jobs, duration=duration,
                    progress=progress, **(sweep or {}))
    return res, check_conclusions(res), ratio_comparison(res)


def print_block(title, res, concl, ratios):
    print(f"\n== {title}, {len(next(iter(res.values())).seeds)} seeds")
    print(format_table(res))
    bad = [k for k, v in res.items() if not v.finite]
    print(f"non-finite runs: {len(bad)}; solver fallbacks (all runs): {sum(v.fallbacks for v in res.values())}")
    for c in concl:
        print(f"  [{'holds' if c['holds'] else 'DOES NOT HOLD'}] {c['id']} {c['text']} ({c['detail']})")
    print("  C(no comm)/C(comm): " + ", ".join(f"({k}) {v['ours']:.1f} (seed {v['seed']:.1f})"
                                              for k, v in ratios["comm"].items()))
    print("  C(0.1,0.02)/C(0,0.25): " + ", ".join(f"{k} {v['ours']:.2f} (seed {v['seed']:.2f})"
                                                 for k, v in ratios["mean_vs_var"].items()))
    print(f"  ratio score (mean |log10 ours/seed|, 0 = the seed's): {ratios['score']:.2f}")
    for k, why in explain(res, concl).items():
        print(f"  why {k} fails: {why}")


def explain(res, concl, accounted: dict | None = None) -> dict:
    """Why each failing conclusion fails, from the cells: ``{id: text}``; ``accounted`` (a dict,
    filled when given): ``{id: bool}``, True where every failing noise level gets a reason from the
    cells (3a: both delay rows within two standard errors of the undelayed C, or of each other; 3b:
    the difference within two standard errors of zero, or the stale-data row below instant
    communication), False where the text only states the numbers.

    3a (prediction keeps C closer to the undelayed C): per failing noise level, the seed-paired
    differences of both delay rows from the undelayed C, and whether both are within two standard
    errors of it (then the delay itself makes no measurable difference) or of each other (then
    which row is closer to the undelayed C is not measurable).
    3b (prediction lowers C under delay): per noise level where it fails, the seed-paired
    difference C(prediction) - C(no prediction) +- its standard error (within two standard errors
    of zero: no measurable difference) and C with instant communication. If the no-prediction row costs less than instant communication, the stale
    data cannot be helping through information (instant data is exact): it is a bias that
    happens to cancel another one (docs/design.md section 4: the steady lead an unseen mean
    current causes, against the stale neighbour seen about T behind)."""
    out = {}
    acc = {} if accounted is None else accounted
    for c in concl:
        if c["holds"]:
            continue
        acc[c["id"]] = False
        if c["id"] == "3a":
            parts, reasons = [], []
            for nz in NOISES:
                key = f"{nz[0]:g},{nz[1]:g}"
                try:
                    dp = paired_difference(res, "delay", "ideal", nz)
                    dn = paired_difference(res, "delay-nopred", "ideal", nz)
                except ValueError:
                    continue
                if abs(dp["mean"]) < abs(dn["mean"]):
                    continue
                flat = all(abs(d["mean"]) <= 2 * d["se"] for d in (dp, dn))
                # the two delay rows against each other, paired: when they are within two standard
                # errors, which of them is closer to the undelayed C is not measurable
                dd = paired_difference(res, "delay", "delay-nopred", nz)
                tie = abs(dd["mean"]) <= 2 * dd["se"]
                reasons.append(flat or tie)
                parts.append(f"({key}): C - C(no delay), paired: prediction {dp['mean']:+.1f} +- {dp['se']:.1f}, "
                             f"none {dn['mean']:+.1f} +- {dn['se']:.1f}"
                             + (" -> both within 2 standard errors of the undelayed C: the delay makes no "
                                "measurable difference here" if flat else
                                f" -> the two delay rows differ by {dd['mean']:+.1f} +- {dd['se']:.1f} (paired), within "
                                "2 standard errors: which is closer to the undelayed C is not measurable here"
                                if tie else ""))
            out["3a"] = "; ".join(parts) or c["detail"]
            acc["3a"] = bool(reasons) and all(reasons)
        elif c["id"] == "3b":
            parts, reasons = [], []
            for nz in NOISES:
                key = f"{nz[0]:g},{nz[1]:g}"
                pred, nop, ideal = (find_cell(res, r, nz) for r in ("delay", "delay-nopred", "ideal"))
                if not (pred and nop and ideal) or pred.mean() < nop.mean():
                    continue
                pd = c.get("paired", {}).get(key)
                sig = f"{pd['mean']:+.1f} +- {pd['se']:.1f} (paired over {pd['n']} seeds)" if pd else "n/a"
                if pd and abs(pd["mean"]) <= 2 * pd["se"]:
                    parts.append(f"({key}): C(prediction) - C(none) = {sig} -> within 2 standard errors of 0: "
                                 "prediction makes no measurable difference here")
                    reasons.append(True)
                    continue
                bias = nop.mean() < ideal.mean()
                reasons.append(bias)
                parts.append(f"({key}): C(prediction) - C(none) = {sig}; C(instant communication) = "
                             f"{ideal.mean():.1f} {'>' if bias else '<='} C(no prediction) = {nop.mean():.1f}"
                             + (" -> the stale data beats exact, instant data: a bias, not information (under "
                                "the default reading: the stale neighbour, seen about T behind, holds the vehicle "
                                "back against the steady lead of the unseen mean current; docs/design.md "
                                "section 4)" if bias else ""))
            out["3b"] = "; ".join(parts) or c["detail"]
            acc["3b"] = bool(reasons) and all(reasons)
        else:
            out[c["id"]] = c["detail"]
    return out


def reachset_factory(table):
    from reachmpc.reachset.precompute import ensure_table, load_config

    folder, _ = ensure_table(load_config(None), table, progress=False, log=lambda *a: None)
    return factory("reachset", table=str(folder))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, 20 s missions, the first interpretation and the default only, short timing")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 10, quick 2)")
    ap.add_argument("--duration", type=float, default=None,
                    help="mission length, s (default: the scenario's 200 s; quick 20 s)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes (default 2)")
    ap.add_argument("--json", default=None, help="write every cell (mean, std, values) here")
    ap.add_argument("--no-speed", action="store_true", help="skip the step-time section")
    ap.add_argument("--interpretations", nargs="+", default=None, metavar="NAV/ENTRY/HOLD",
                    help="interpretations to run with the LQ MPC (default: "
                         + " ".join(i.label for i in INTERPRETATIONS) + "; --quick: the first; the "
                         "default interpretation is always added)")
    ap.add_argument("--controllers", nargs="+", choices=("lqmpc", "reachset"), default=["lqmpc", "reachset"],
                    help="the reach-set MPC runs under the default interpretation only")
    ap.add_argument("--table", default=str(ROOT / "tables" / "default"), help="reach-set table folder")
    add_sweep_arguments(ap)
    args = ap.parse_args(argv)
    if args.jobs < 1 or (args.seeds is not None and args.seeds < 1):
        ap.error("--jobs and --seeds must be >= 1")
    if args.duration is not None and not args.duration > 0:
        ap.error(f"--duration must be > 0 s, got {args.duration}")
    try:
        ips = ([Interpretation.parse(t) for t in args.interpretations] if args.interpretations else
               list(INTERPRETATIONS[:1]) if args.quick else list(INTERPRETATIONS))
        for ip in ips:
            Cell("ideal", interpretation=ip).scenario(load_scenario(scenario_path("side_by_side")))
        sweep = sweep_options(args)
    except (ValueError, ConfigError) as exc:
        ap.error(str(exc))
    default = Interpretation.of(load_scenario(scenario_path("side_by_side")))
    if default not in ips:
        ips.append(default)
    n_seeds = args.seeds or (2 if args.quick else 10)
    seeds = range(n_seeds)
    duration = args.duration if args.duration is not None else 20.0 if args.quick else None
    mission_s = duration if duration is not None else load_scenario(scenario_path("side_by_side")).duration
    progress = sys.stderr.isatty() or bool(os.environ.get("TQDM"))
    t0 = time.perf_counter()
    lqmpc = factory("lqmpc")
    print(f"Table 2.1, mean over {n_seeds} seeds, {mission_s:g} s missions; seed's values in "
          f"parentheses; units of reachmpc.sim.metrics. Default (embedded scenarios): {default.label}")
    per, blocks = {}, {}
    for ip in ips:
        res, concl, ratios = run_interpretation(lqmpc, ip, seeds, args, duration, progress, sweep)
        per[ip.label] = res
        blocks[f"lqmpc {ip.label}"] = {"controller": "lqmpc", "interpretation": ip, "results": res,
                                       "conclusions": concl, "ratios": ratios}
        print_block(f"LQ MPC, {ip.label}{' (default)' if ip == default else ''}", res, concl, ratios)
    if "reachset" in args.controllers:
        res, concl, ratios = run_interpretation(reachset_factory(args.table), default, seeds, args, duration,
                                                progress, sweep)
        blocks[f"reachset {default.label}"] = {"controller": "reachset", "interpretation": default,
                                              "results": res, "conclusions": concl, "ratios": ratios}
        print_block(f"reach-set MPC, {default.label} (default)", res, concl, ratios)
        failed = [c["id"] for c in concl if not c["holds"]]
        print(f"  reach-set MPC fails: {', '.join(failed) or 'none'}")
    ranking = rank_interpretations(per)
    print("\nInterpretations, best first (conclusions held, then ratio score):")
    for lab in ranking:
        b = blocks[f"lqmpc {lab}"]
        held = [c["id"] for c in b["conclusions"] if c["holds"]]
        print(f"  {lab:34} holds {len(held)}/5 ({' '.join(held) or '-'}), ratio score {b['ratios']['score']:.2f}"
              f"{'  <- default' if lab == default.label else ''}")
    dflt = blocks[f"lqmpc {default.label}"]
    for b in blocks.values():
        b["why_accounted"] = {}
        b["why"] = explain(b["results"], b["conclusions"], b["why_accounted"])
    settings = f"{n_seeds} seeds, {mission_s:g} s missions"

    def five(b, who, or_explained=False):
        """All five hold; with ``or_explained`` (the reach-set MPC's goal: "the same five
        conclusions, or which fail and why") also met when :func:`explain` gives every failure a
        reason from the cells (its ``accounted``), not only its numbers."""
        concl = {c["id"]: c for c in b["conclusions"]}
        bad = [k for k, c in concl.items() if not c["holds"]]
        held = not bad and len(concl) == 5
        explained = len(concl) == 5 and all(b["why_accounted"].get(k, False) for k in bad)
        why = "; ".join(f"{k}: {b['why'][k]}" for k in bad)
        ok = held or (or_explained and explained)
        return ok, (f"{who}, {default.label}, {settings}: all five hold" if held else
                    f"{who}, {default.label}, {settings}: {', '.join(bad)} fail -- {why}")

    def comm(b, who):
        r = b["ratios"]["comm"]
        return (all(v["ours"] >= 5 for v in r.values()),
                f"{who}: " + ", ".join(f"({k}) {v['ours']:.1f}" for k, v in r.items()) + f" (seed 10.8, 16.5, 100.8; {settings})")

    goals = [("all five seed conclusions hold under the default interpretation, LQ MPC", *five(dflt, "LQ MPC")),
             ("C(no comm) / C(comm) >= 5 at every noise level, LQ MPC, default interpretation", *comm(dflt, "LQ MPC")),
             ("the default interpretation ranks best of those run", ranking[0] == default.label,
              f"best: {ranking[0]}; default: {default.label}")]
    if "reachset" in args.controllers:
        rb = blocks[f"reachset {default.label}"]
        goals.append(("the reach-set MPC shows the same five conclusions (or which fail and why)",
                      *five(rb, "reach-set MPC", or_explained=True)))
        goals.append(("C(no comm) / C(comm) >= 5 at every noise level, reach-set MPC (reported)", *comm(rb, "reach-set MPC")))
    goals = [{"goal": g, "met": bool(ok), "detail": d} for g, ok, d in goals]
    print("\nGoals:")
    for g in goals:
        print(f"  [{'met' if g['met'] else 'NOT met'}] {g['goal']}: {g['detail']}")
    speed = None
    if not args.no_speed:
        speed = step_time_benchmark(lqmpc, duration=15.0 if args.quick else 60.0)
        print("LQ MPC step time, warm (whole step: estimates, linearisation, QP update, solve), ms:")
        for N, per in speed.items():
            veh = [k for k in per if k.startswith("vehicle_")]
            print(f"  N_p = {N:>2}: " + "; ".join(
                f"{v}: median {per[v]['median_ms']:.2f}, p99 {per[v]['p99_ms']:.2f}, max {per[v]['max_ms']:.2f}"
                for v in veh))
            ph = per["phases"]
            qp = "+".join(per.get("qp_solvers", ["osqp"])).upper()
            print(f"           phases (median): rollout+ZOH {ph['t_linearise_ms']['median_ms']:.3f}, QP update "
                  f"{ph['t_update_ms']['median_ms']:.3f}, solve call {ph['t_solve_ms']['median_ms']:.3f} "
                  f"({qp} alone {ph['t_osqp_ms']['median_ms']:.3f}, its matrix update "
                  f"{ph['t_osqp_update_ms']['median_ms']:.3f}); {qp} iterations median "
                  f"{per['osqp_iters']['median']:.0f}, p99 {per['osqp_iters']['p99']:.0f}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    if args.json:
        cells = {f"{b['controller']} {k}": {**v.to_json(), "controller": b["controller"]}
                 for b in blocks.values() for k, v in b["results"].items()}
        out = {"quick": args.quick, "seeds": n_seeds, "duration": duration, "cells": cells,
               "seed_table": {r: {f"{m:g},{v:g}": s for (m, v), s in d.items()} for r, d in SEED_TABLE.items()},
               "seed_nominal": SEED_NOMINAL, "default_interpretation": default.label,
               "conclusions": dflt["conclusions"], "why": dflt["why"],
               "reachset_conclusions": (blocks[f"reachset {default.label}"]["conclusions"]
                                        if "reachset" in args.controllers else None),
               "by_interpretation": {k: {"controller": b["controller"], "interpretation": b["interpretation"].label,
                                         "conclusions": b["conclusions"], "ratios": b["ratios"], "why": b["why"],
                                         "why_accounted": b["why_accounted"]}
                                     for k, b in blocks.items()},
               "ratios": dflt["ratios"], "ranking": ranking, "goals": goals, "step_time": speed}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(args.json).with_name(Path(args.json).name + ".tmp")
        tmp.write_text(json.dumps(out, indent=2))
        tmp.replace(args.json)  # atomic: a killed run never leaves half a file
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
