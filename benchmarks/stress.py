"""Channel and obstacle stress of both controllers (issue 13, item 6).

Channel stress: the side_by_side pair under loss 0-90 % (Bernoulli), Gilbert-Elliott bursts, a
2 s delay, reordering (0.3 s delay + 0.5 s jitter), duplicates (50 %) and corrupted payloads
(bit flips and truncations of the wire image, :mod:`reachmpc.sim.faults`), each kind ``--runs``
times (randomised parameters and seeds). Obstacle stress: the triangle_obstacle mission (seed
Fig. 2.3 left) with the obstacle's position, size and appearance time randomised around the
embedded scenario, ``--missions`` times. Every run for the LQ MPC and the reach-set MPC.

Counted per kind and controller: exceptions, NaN (non-finite state, command or outgoing message),
divergence (a vehicle ending more than :data:`DIVERGED_M` from its slot), collisions, minimum
obstacle distance, safe-command fallbacks, damaged messages, and C (2.3) per run (on the obstacle
missions the reach-set MPC's C against the LQ MPC's, paired by mission). Goals: 0 collisions,
0 NaN, 0 exceptions, 0 diverged runs, reach-set C <= LQ MPC C on the obstacle missions (printed
NOT met where missed).

    python benchmarks/stress.py --quick --json out.json
    python benchmarks/stress.py --no-channel --formation-obstacles --missions 10   # + the images option

``--formation-obstacles`` adds a third controller on the obstacle missions, the reach-set MPC with
the obstacle's formation images in its local value update (``formation_obstacles=True``,
docs/design.md 7.1.1); ``--no-channel`` runs the obstacle missions only (the same draws as a full run).
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.sim.experiments import use_jax_compilation_cache  # noqa: E402

use_jax_compilation_cache()  # before JAX is imported (the local value update's programs)
sys.path.insert(0, str(ROOT / "benchmarks"))

from compare_controllers import controllers, cost_parts, get_table, get_value_tables  # noqa: E402
from reachmpc.sim.experiments import mean_and_se  # noqa: E402
from reachmpc.sim.metrics import metrics  # noqa: E402
from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.mission.scenario import load_scenario, scenario_path  # noqa: E402
from reachmpc.sim.faults import PayloadFaults  # noqa: E402
from reachmpc.sim.results import write_json  # noqa: E402
from reachmpc.sim.simulate import simulate  # noqa: E402

#: a vehicle this far (m) from its slot at the end of a run has diverged (the product test's bound,
#: tests/test_defects.py)
DIVERGED_M = 10.0
CHANNEL_KINDS = ("loss", "bursts", "delay_2s", "reorder", "duplicates", "corrupted")


def _base(name) -> dict:
    return tomllib.loads(scenario_path(name).read_text())


def channel_case(kind: str, k: int, runs: int, rng, duration: float):
    """Run ``k`` of ``runs`` of a channel stress kind: ``(scenario dict, PayloadFaults, params)``."""
    d = _base("side_by_side")
    d["duration"] = duration
    ch = {"mode": "delay", "delay": 0.1}
    faults = PayloadFaults()
    if kind == "loss":  # evenly over 0..90 %
        p = round(0.9 * k / max(runs - 1, 1), 3)
        ch["loss"] = {"kind": "bernoulli", "p": p}
        params = {"p_loss": p}
    elif kind == "bursts":  # mean burst 2-10 messages, 10-60 % of the time bad
        p_bg = float(rng.uniform(0.1, 0.5))
        bad = float(rng.uniform(0.1, 0.6))
        p_gb = round(p_bg * bad / (1 - bad), 4)
        ch["loss"] = {"kind": "gilbert_elliott", "p_good_to_bad": p_gb, "p_bad_to_good": round(p_bg, 4)}
        params = {"p_good_to_bad": p_gb, "p_bad_to_good": round(p_bg, 4)}
    elif kind == "delay_2s":
        ch.update(delay=2.0, jitter_std=round(float(rng.uniform(0.0, 0.2)), 3))
        params = {"delay": 2.0, "jitter_std": ch["jitter_std"]}
    elif kind == "reorder":
        ch.update(delay=0.3, jitter_std=0.5)
        params = {"delay": 0.3, "jitter_std": 0.5}
    elif kind == "duplicates":
        ch.update(duplicate_prob=0.5, jitter_std=0.1)
        params = {"duplicate_prob": 0.5, "jitter_std": 0.1}
    elif kind == "corrupted":
        faults = PayloadFaults(corrupt_prob=0.3, bit_flips=int(rng.integers(1, 4)), truncate_prob=0.1)
        params = {"corrupt_prob": 0.3, "bit_flips": faults.bit_flips, "truncate_prob": 0.1}
    else:
        raise ValueError(kind)
    d["channel"] = ch
    d["seed"] = int(rng.integers(0, 2**31))
    return d, faults, params


def obstacle_case(rng, duration: float | None):
    """The triangle_obstacle mission with its obstacle moved (+-10 m along, +-6 m across) and scaled
    (0.6-1.4), appearing when the formation's front slot is 15-35 m short of its grown front edge
    (the embedded mission: 24 m; an obstacle that appears on top of a vehicle cannot be avoided).
    ``duration`` None: until the rear slot is 10 m past the obstacle. Returns
    ``(scenario dict, PayloadFaults(), params)``."""
    d = _base("triangle_obstacle")
    ob = d["obstacles"][0]
    poly = np.asarray(ob["polygon"], float)
    c = poly.mean(axis=0)
    shift = np.array([rng.uniform(-10, 10), rng.uniform(-6, 6)])
    scale = rng.uniform(0.6, 1.4)
    poly = (poly - c) * scale + c + shift
    ob["polygon"] = poly.round(3).tolist()
    speed, along = d["reference"]["speed"], [o[0] for o in d["formation"]["offsets"]]
    clearance = rng.uniform(15.0, 35.0)
    front = poly[:, 0].min() - ob.get("safety_radius", 0.0)
    ob["appear_time"] = round(float(max(0.0, (front - clearance - max(along)) / speed)), 2)
    back = poly[:, 0].max() + ob.get("safety_radius", 0.0)
    d["duration"] = duration or float(np.ceil((back + 10.0 - min(along)) / speed / d["mpc"]["T"]) * d["mpc"]["T"])
    d["seed"] = int(rng.integers(0, 2**31))
    return d, PayloadFaults(), {"shift": shift.round(3).tolist(), "scale": round(float(scale), 3),
                                "appear_time": ob["appear_time"], "clearance_m": round(float(clearance), 2),
                                "duration": d["duration"]}


def run_case(make, d, faults) -> dict:
    """One closed-loop run; never raises (an exception is the outcome, by type and message)."""
    out = {"exception": None, "nan": False, "diverged": False, "collisions": 0,
           "min_obstacle_distance": None, "safe_fallbacks": 0, "damaged": 0, "max_slot_error": None, "C": None}
    try:
        sc = load_scenario(d)
        res = simulate(sc, make(sc), faults=faults)
    except Exception as exc:  # noqa: BLE001 - the count is the point
        msg = str(exc).splitlines()[0] if str(exc) else ""
        out["exception"] = f"{type(exc).__name__}: {msg}"
        out["nan"] = "non-finite" in msg
        return out
    err = np.linalg.norm(res.x[-1, :, :2] - res.x_ref[-1, :, :2], axis=-1)
    out["nan"] = bool(not (np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.tau)))
                      or res.faults.get("non_finite_sent", 0))
    out["max_slot_error"] = float(np.max(err)) if np.all(np.isfinite(err)) else None
    out["diverged"] = bool(not np.all(err <= DIVERGED_M))
    out["collisions"] = int(res.collisions)
    if np.isfinite(res.min_obstacle_distance):
        out["min_obstacle_distance"] = float(res.min_obstacle_distance)
    out["safe_fallbacks"] = sum(bool(f) and f.startswith("safe:") for step in res.fallbacks for f in step)
    out["damaged"] = res.faults.get("corrupted", 0) + res.faults.get("truncated", 0)
    out["loss_rate"] = res.channel_stats.total.loss_rate
    if not out["nan"]:  # the mission's cost (2.3) and its parts (compare_controllers.cost_parts)
        out.update({k: float(v) for k, v in metrics(res).items() if k in ("C", "TM", "FM", "CM")}, **cost_parts(res))
    return out


def summarise(runs: list) -> dict:
    dists = [r["min_obstacle_distance"] for r in runs if r["min_obstacle_distance"] is not None]
    errs = [r["max_slot_error"] for r in runs if r["max_slot_error"] is not None]
    return {"runs": len(runs), "exceptions": sum(r["exception"] is not None for r in runs),
            "nan": sum(r["nan"] for r in runs), "diverged": sum(r["diverged"] for r in runs),
            "collisions": sum(r["collisions"] for r in runs),
            "min_obstacle_distance": min(dists) if dists else None,
            "worst_slot_error": max(errs) if errs else None,
            "safe_fallbacks": sum(r["safe_fallbacks"] for r in runs), "damaged": sum(r["damaged"] for r in runs),
            "first_exception": next((r["exception"] for r in runs if r["exception"]), None),
            "mean_C": float(np.mean(cs)) if (cs := [r["C"] for r in runs if r.get("C") is not None]) else None}


def paired_cost(per: dict, a: str = "reachset", b: str = "lqmpc") -> dict | None:
    """Controller ``a`` against ``b`` on the same missions (run ``k`` of each is the same draw):
    mean C of each, the paired difference ``a - b`` with its standard error, how many missions
    ``a`` costs no more than ``b``; over the missions both finished with a cost."""
    if a not in per or b not in per:
        return None
    pairs = [(x["C"], y["C"]) for x, y in zip(per[a], per[b]) if x.get("C") is not None and y.get("C") is not None]
    if not pairs:
        return None
    ca, cb = np.array(pairs).T
    d, se = mean_and_se(ca - cb)
    return {"missions": len(pairs), f"C_{a}": float(ca.mean()), f"C_{b}": float(cb.mean()), "diff": d, "diff_se": se,
            "a_not_above_b": int(np.sum(ca <= cb)), "a": a, "b": b}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 run per channel kind (10 s), 1 obstacle mission (until passed) (CI)")
    ap.add_argument("--runs", type=int, default=None, help="runs per channel kind (default 20, quick 1)")
    ap.add_argument("--missions", type=int, default=None, help="randomised obstacle missions (default 50, quick 1)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes")
    ap.add_argument("--seed", type=int, default=0, help="seed of the randomised parameters")
    ap.add_argument("--table", default=str(ROOT / "tables" / "default"),
                    help="reach-set table folder, reused if valid, else built (default: tables/default)")
    ap.add_argument("--json", default=None, help="write every run and the goals here")
    ap.add_argument("--formation-obstacles", action="store_true",
                    help="also run the obstacle missions with ReachSetController(formation_obstacles=True) "
                         "(the obstacle's formation images in the local value update, docs/design.md 7.1.1)")
    ap.add_argument("--no-channel", action="store_true", help="the obstacle missions only (no channel kinds)")
    ap.add_argument("--value-tables", action="store_true",
                    help="the reach-set MPC with the formation-in-value tables (tables/formation_n1..n6, built if "
                         "missing), as benchmarks/compare_controllers.py runs it on its cells and missions")
    args = ap.parse_args(argv)
    runs = args.runs or (1 if args.quick else 20)
    missions = args.missions or (1 if args.quick else 50)
    ch_dur, ob_dur = (10.0, None) if args.quick else (60.0, 150.0)
    t0 = time.perf_counter()
    ctrls = controllers(get_table(args), get_value_tables(args) if args.value_tables else ())
    rng = np.random.default_rng(args.seed)
    cases = [(kind, *channel_case(kind, k, runs, rng, ch_dur)) for kind in CHANNEL_KINDS for k in range(runs)]
    if args.no_channel:  # the same obstacle missions as a full run (the channel draws consumed first)
        cases = []
    cases += [("obstacle", *obstacle_case(rng, ob_dur)) for _ in range(missions)]
    tasks = [(kind, cname, make, d, faults, params) for kind, d, faults, params in cases
             for cname, make in ctrls.items()]
    if args.formation_obstacles:
        fo = factory("reachset", table=ctrls["reachset"].table, formation_obstacles=True)
        tasks += [(kind, "rs_formob", fo, d, faults, params) for kind, d, faults, params in cases if kind == "obstacle"]
    from joblib import Parallel, delayed

    for _, d, _, params in cases:
        params["seed"] = d["seed"]  # with the rest of params, enough to rebuild the run
    results = Parallel(n_jobs=args.jobs)(delayed(run_case)(make, d, faults) for _, _, make, d, faults, _ in tasks)
    wall = time.perf_counter() - t0
    per: dict = {}
    out = {"quick": args.quick, "runs_per_channel_kind": runs, "obstacle_missions": missions,
           "durations_s": {"channel": ch_dur, "obstacle": ob_dur}, "wall_s": wall, "runs": [], "summary": {}}
    for (kind, cname, _, _, _, params), r in zip(tasks, results):
        per.setdefault(kind, {}).setdefault(cname, []).append(r)
        out["runs"].append({"kind": kind, "controller": cname, "params": params, **r})
    print(f"stress: {len(tasks)} runs in {wall:.0f} s ({'quick' if args.quick else 'full'}, {args.jobs} jobs)")
    head = (f"{'kind':<12}{'controller':<10}{'runs':>5}{'exc':>5}{'NaN':>5}{'div':>5}{'coll':>6}{'min d m':>9}"
            f"{'slot err m':>11}{'safe':>6}{'damaged':>8}")
    print(head)
    for kind, by in per.items():
        out["summary"][kind] = {}
        for cname, rs in by.items():
            s = out["summary"][kind][cname] = summarise(rs)
            md = "-" if s["min_obstacle_distance"] is None else f"{s['min_obstacle_distance']:.2f}"
            se = "-" if s["worst_slot_error"] is None else f"{s['worst_slot_error']:.2f}"
            print(f"{kind:<12}{cname:<10}{s['runs']:>5}{s['exceptions']:>5}{s['nan']:>5}{s['diverged']:>5}"
                  f"{s['collisions']:>6}{md:>9}{se:>11}{s['safe_fallbacks']:>6}{s['damaged']:>8}")
    cost = paired_cost(per.get("obstacle", {}))
    if cost is not None:
        out["obstacle_cost"] = cost
        print(f"\nobstacle missions, C (2.3), paired by mission: reach-set {cost['C_reachset']:.1f}, LQ MPC "
              f"{cost['C_lqmpc']:.1f}; reach-set - LQ MPC {cost['diff']:+.1f} +- {cost['diff_se']:.1f} "
              f"(reach-set <= LQ MPC in {cost['a_not_above_b']} of {cost['missions']})")
    allsum = [s for by in out["summary"].values() for s in by.values() if isinstance(s, dict) and "runs" in s]
    tot = {k: sum(s[k] for s in allsum) for k in ("runs", "exceptions", "nan", "collisions", "diverged")}
    first = next((s["first_exception"] for s in allsum if s["first_exception"]), None)
    goals = [
        ("0 collisions", tot["collisions"] == 0, f"{tot['collisions']} collision samples over {tot['runs']} runs"),
        ("0 NaN", tot["nan"] == 0, f"{tot['nan']} runs with a non-finite state, command or message"),
        ("0 exceptions", tot["exceptions"] == 0,
         f"{tot['exceptions']} runs raised" + (f" (first: {first})" if first else "")),
        (f"0 diverged runs (a vehicle more than {DIVERGED_M:g} m from its slot at the end: stuck or lost)",
         tot["diverged"] == 0, f"{tot['diverged']} of {tot['runs']} runs" + "".join(
             f"; {kind} / {cname}: {s['diverged']}" for kind, by in out["summary"].items() for cname, s in by.items()
             if s["diverged"])),
    ]
    if cost is not None:  # issue 9 item 6: C on the randomised obstacle missions, with zero collisions
        goals.append(("reach-set C <= LQ MPC C on the randomised obstacle missions (mean, paired by mission)",
                      cost["diff"] <= 0.0, f"{cost['C_reachset']:.1f} vs {cost['C_lqmpc']:.1f}, difference "
                      f"{cost['diff']:+.1f} +- {cost['diff_se']:.1f} over {cost['missions']} missions; reach-set "
                      f"not above in {cost['a_not_above_b']}" + ("" if args.value_tables else
                                                                  " (plain table; --value-tables: the cells' reach-set MPC)")))
    out["diverged_runs"] = tot["diverged"]
    out["goals"] = [{"goal": g, "met": bool(ok), "detail": det} for g, ok, det in goals]
    print("\ngoals")
    for g, ok, det in goals:
        print(f"  [{'met' if ok else 'NOT met'}] {g}: {det}")
    if args.json:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
