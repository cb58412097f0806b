"""LQ MPC (seed sec. 2.3) against the reach-set MPC (sec. 2.4), side by side in one run.

Same scenarios, seeds, noise realisations and channel for both controllers: every Table 2.1 cell,
the triangle meeting an obstacle (Fig. 2.3 left), the pair with dropouts (Fig. 2.3 right), the
nonlinear missions of issue 9 (large initial error, sharp-turn survey, thrust saturation, five
vehicles; docs/design.md sec. 10.2; with the line-of-sight baseline as a third controller); then the
per-vehicle step time of each, warm (median, p99, max, ratio; the LQ MPC's phases and OSQP's own
solve time; the reach-set step's compiled pass, second step and the rest) for n = 2, 5, 10, 20,
50 (two neighbours each), with and without an obstacle in view,
at least 1000 warm steps per size, obstacle setting and controller (:func:`speed_plan`: 40 s x 7
rounds at n = 2 down to 10 s x 2 at n = 50). Per-section wall times go to ``section_wall_s``.
Prints TM, FM, CM, C of both beside the seed's numbers, and the goals: reach-set C lower than LQ
MPC in every cell, 10 % lower in every nonlinear mission, no higher than line-of-sight in every
mission, step median <= 0.1 x LQ MPC, p99 <= 1 ms per vehicle, zero collisions, and the speed
goals of issue 10 (:func:`speed_goals`).

    python benchmarks/compare_controllers.py --quick --json out.json
        [--runs runs.jsonl [--resume]] [--backend loky|dask [--scheduler ADDRESS]]
        [--full6 PATH | --full6 none] [--full6-only]

``--full6 PATH``: the full six-state value table (issue 15 item 2, ``reachmpc precompute full6 --out
PATH``; never built here) beside the three-state one in every Table 2.1 cell, read plainly and with
the exact six-state LQR core (``lqr_core=True``), with its step time (:func:`full6_section`).
Default: ``tables/full6`` when it holds a table (not in ``--quick``); ``--full6-only`` runs the LQ
MPC, the three-state reach-set MPC and that section only.

``--runs`` / ``--resume`` / ``--backend``: the Table 2.1 cells and the nonlinear missions are
Monte Carlo sweeps (:func:`reachmpc.sim.experiments.run_tasks`, docs/design.md "Sweeps").
"""

from __future__ import annotations

import argparse
import gc
from dataclasses import replace
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.sim.experiments import use_jax_compilation_cache  # noqa: E402

use_jax_compilation_cache()  # before JAX is imported (the local value update's programs)

from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.sim.experiments import (  # noqa: E402
    CURRENT_SUFFIX, METRICS, ROW_TITLES, SEED_NOMINAL, SEED_TABLE, Cell, Interpretation, add_sweep_arguments,
    controller_id, expected_run_s, mean_and_se, run_cells, run_cells_many, run_key, run_tasks, sweep_options,
    table_cells)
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


#: --quick: mission length of the cells, dropouts and nonlinear missions, s (CI time; triangle +
#: obstacle keeps its 150 s: the obstacle appears at 40 s)
QUICK_S = 30.0

#: formation-in-value tables (docs/design.md sec. 7.1): position weight Q + m L for the Laplacian
#: eigenvalues of the missions' local formation graphs (pair: 2, triangle: 3, chain: 1 and 3) times
#: the objective's edge weight (10.27: 2 with formation_cost="team", the default; 1 with "once"), and
#: each vehicle's own weight Q + 2 deg L (the residual's, 7.2)
FORMATION_MODES = (1, 2, 3, 4, 6)

#: the nonlinear missions of issue 9 (docs/design.md sec. 10.2): embedded scenario -> (value table
#: config, formation-in-value table configs) in precompute/; a table serves one nominal speed, so
#: the 1.6 m/s saturation mission has its own
NONLINEAR_MISSIONS = {
    "large_error": None,
    "survey_sharp": None,
    "saturation": ("saturation", ("saturation_formation_n1", "saturation_formation_n2", "saturation_formation_n4")),
    "formation5": None,
}


def _ensure(name, speed=None) -> str:
    """The table of shipped config ``name`` (built when missing or stale); ``speed``: built for that
    slot speed instead of the scenario's (``--set solver.speed=...``, a speed family's member)."""
    over = {"solver.speed": float(speed)} if speed is not None else None
    out = ROOT / "tables" / (name if speed is None else f"{name}_u{speed:g}")
    folder, reused = ensure_table(load_config(ROOT / "precompute" / f"{name}.toml", over), out,
                                  progress=False, log=lambda *a: None)
    print(f"table: {folder} ({'reused' if reused else 'built'})")
    return str(folder)


def get_value_tables(args) -> tuple:
    return tuple(_ensure(f"formation_n{m}") for m in FORMATION_MODES)


def _mission_run(make, sc, seed):
    """One run of a mission: metrics, C split (:func:`cost_parts`), collisions, step times."""
    res = simulate(sc, make(sc), seed=seed)
    st = res.step_times[1:].ravel() * 1e3
    return {**metrics(res), **cost_parts(res), "collisions": res.collisions,
            "min_obstacle_distance": res.min_obstacle_distance, "median_ms": float(np.median(st)),
            "max_ms": float(np.max(st)), "first_step_ms": float(np.max(res.step_times[0]) * 1e3),
            "finite": bool(np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.tau)))}


def run_missions(ctrls_of, names, seeds, jobs, quick, sweep=None):
    """Every nonlinear mission, every controller, the same seeds (so the same noise realisations
    and channel): ``{mission: {controller: {metric: mean, "C_values": [...], ...}}}``; ``sweep``:
    :func:`reachmpc.sim.experiments.run_tasks`' log / backend options."""
    tasks = []
    for name in names:
        sc = load_scenario(scenario_path(name))
        if quick:
            sc = sc.with_(duration=min(sc.duration, QUICK_S))
        for cname, make in ctrls_of(name).items():
            tasks += [(name, cname, s, make, sc) for s in seeds]
    runs = run_tasks(_mission_run, [(run_key(name, controller_id(make), s, sc), (make, sc, s))
                                    for name, _, s, make, sc in tasks], jobs, cost=expected_run_s, **(sweep or {}))
    out = {}
    for (name, cname, s, _, _), r in zip(tasks, runs):
        out.setdefault(name, {}).setdefault(cname, []).append(r)
    summary = {}
    for name, per in out.items():
        summary[name] = {}
        for cname, rs in per.items():
            d = {k: float(np.mean([r[k] for r in rs])) for k in ("TM", "FM", "CM", "C", "C_track", "C_effort",
                                                                "C_form", "median_ms")}
            d.update(C_values=[r["C"] for r in rs], collisions=int(sum(r["collisions"] for r in rs)),
                     max_ms=float(max(r["max_ms"] for r in rs)),
                     first_step_ms=float(max(r["first_step_ms"] for r in rs)),
                     finite=all(r["finite"] for r in rs))
            summary[name][cname] = d
    return summary


def cost_parts(res) -> dict:
    """C of (2.3) split into its tracking (``Q``), effort (``R``) and formation (``L``) sums, same
    samples and formulas as :func:`reachmpc.sim.metrics.metrics` (the three add up to its C)."""
    from reachmpc.vehicle.frames import wrap_angle

    sc = res.scenario
    ks = np.arange(0, len(res.t) - 1, sc.substeps)
    Q, R, L = np.asarray(sc.cost.Q), np.asarray(sc.cost.R), np.asarray(sc.form.weight)
    ey = res.x_ref[ks, :, :3] - res.x[ks, :, :3]
    ey[..., 2] = wrap_angle(ey[..., 2])
    dtau = res.tau[ks] - res.tau_ref[ks]
    form = 0.0
    for i, j in sc.form.edges:
        d = sc.form.desired_offset(sc.ref, i, j, res.t[ks])
        form += 2.0 * float(np.sum(((res.x[ks, i, :2] - res.x[ks, j, :2]) - d) ** 2 * L))
    return {"C_track": float(np.sum(ey**2 * Q)), "C_effort": float(np.sum(dtau**2 * R)), "C_form": form}


def controllers(table, value_tables=(), los=False):
    out = {"lqmpc": factory("lqmpc"), "reachset": factory("reachset", table=table, value_tables=value_tables)}
    if los:
        out["los"] = factory("los")
    return out


def mission(make, sc, seed=0):
    res = simulate(sc, make(sc), seed=seed)
    m = metrics(res)
    st = res.step_times[1:].ravel() * 1e3
    return {**m, "collisions": res.collisions, "min_obstacle_distance": res.min_obstacle_distance,
            "median_ms": float(np.median(st)), "p99_ms": float(np.percentile(st, 99)),
            "max_ms": float(np.max(st)), "first_step_ms": float(np.max(res.step_times[0]) * 1e3),
            "message_bytes": res.max_message_bytes, "fallbacks": res.fallback_count,
            "local_updates": [r.stats for r in res.local_updates]}


def throughput_section(ctrls, quick, out):
    """Issue 10 item 4: missions per second, and how much of a mission is the controller.

    The seed's pair (``side_by_side`` as embedded: ideal channel, no noise; 60 s with ``--quick``,
    else 200 s), seed 0, serially in this process after one warm-up run of the same mission
    (compilation and the per-process caches: its wall is reported apart): per controller the wall
    time of a mission (median of 3, 1 with ``--quick``), the sum of its upper-layer steps (the
    timed ``decide`` calls) and the rest (simulator: RK4 of (2.1), the fast layer of every
    vehicle, navigation, channel, checks; also the controllers' ``reset``, shown apart as
    ``reset_s`` and not counted as controller time in the share). The line-of-sight law's
    near-free step shows the simulator alone (it has no plan tracker, so its substeps take the
    per-step path, :data:`reachmpc.sim.simulate.BATCHED`). Limited by the controller where its
    steps are at least half the wall."""
    sc = load_scenario(scenario_path("side_by_side"))
    sc = sc.with_(duration=60.0 if quick else sc.duration)
    reps = 1 if quick else 3
    rows = {}
    for name, make in ctrls.items():
        t0 = time.perf_counter()
        simulate(sc, make(sc), seed=0)  # warm: compilation, the per-process caches (cores per turn rate)
        first = time.perf_counter() - t0
        walls, steps, resets = [], [], []
        for _ in range(reps):
            c = make(sc)
            t0 = time.perf_counter()
            res = simulate(sc, c, seed=0)
            walls.append(time.perf_counter() - t0)
            steps.append(float(res.step_times.sum()))
            resets.append(res.reset_s)
        k = int(np.argsort(walls)[len(walls) // 2])
        w, st, rs = walls[k], steps[k], resets[k]
        rows[name] = {"wall_s": w, "controller_s": st, "simulator_s": w - st, "reset_s": rs,
                      "missions_per_s": 1.0 / w, "controller_share": st / w, "first_mission_s": first}
    out["throughput"] = {"mission": sc.name, "duration_s": sc.duration, "vehicles": sc.n, "repeats": reps,
                         "controllers": rows}
    print(f"\nthroughput: {sc.name}, {sc.n} vehicles, {sc.duration:g} s, serial (median of {reps})")
    print(f"{'controller':<12}{'missions/s':>11}{'wall s':>9}{'steps s':>9}{'rest s':>8}{'of it reset':>12}"
          f"{'steps share':>13}{'first s':>9}")
    for name, r in rows.items():
        print(f"{name:<12}{r['missions_per_s']:>11.2f}{r['wall_s']:>9.3f}{r['controller_s']:>9.3f}"
              f"{r['simulator_s']:>8.3f}{r['reset_s']:>12.3f}{100 * r['controller_share']:>12.0f}%"
              f"{r['first_mission_s']:>9.2f}")


def throughput_goals(out):
    """Issue 10 item 4: the MPC runs limited by the controllers, not by the simulator."""
    rows = out["throughput"]["controllers"]
    mpcs = [n for n in ("lqmpc", "reachset") if n in rows]
    return [("simulator not the limit: each MPC's upper-layer steps >= 50 % of its mission's wall time",
             all(rows[n]["controller_share"] >= 0.5 for n in mpcs),
             "; ".join(f"{n}: {100 * rows[n]['controller_share']:.0f} % ({rows[n]['missions_per_s']:.2f} missions/s, "
                       f"rest {rows[n]['simulator_s']:.3f} s)" for n in mpcs)
             + (f"; simulator alone (los): {rows['los']['simulator_s']:.3f} s" if "los" in rows else ""))]


#: Formation sizes of the speed section (fixed neighbour count: two each, line abreast).
SPEED_NS, SPEED_NS_QUICK = (2, 5, 10, 20, 50), (2, 5)
#: Warm per-vehicle steps pooled per size, obstacle setting and controller (full run): the p99 is
#: then the 10th largest of at least 1000. Missions last at most SPEED_MAX_S (the obstacle, 20 m
#: ahead, is met within it) and at least SPEED_MIN_S; small formations repeat the mission.
SPEED_SAMPLES, SPEED_MIN_S, SPEED_MAX_S = 1000, 10.0, 40.0


def speed_plan(n: int, T: float, quick: bool) -> tuple[float, int]:
    """``(duration, repeats)`` of the speed section's missions of ``n`` vehicles: at least two
    rounds (LQ MPC and reach-set interleaved, so both meet the same load) and at least
    :data:`SPEED_SAMPLES` warm steps (every step but each run's first) in all; ``quick``: one
    15 s round (CI). Sizes: n = 2: 40 s x 7 (1106 steps), 5: 40 s x 3 (1185), 10: 25.5 s x 2
    (1000), 20: 13 s x 2 (1000), 50: 10 s x 2 (1900) at T = 0.5 s; before, every size ran 40 s x
    2 (316 steps at n = 2, 7900 at n = 50; 2.2x the vehicle-seconds)."""
    import math

    if quick:
        return 15.0, 1
    steps = math.ceil(SPEED_SAMPLES / (2 * n)) + 1  # per run, two rounds
    dur = min(max(steps * T, SPEED_MIN_S), SPEED_MAX_S)
    repeats = max(2, math.ceil(SPEED_SAMPLES / (n * (round(dur / T) - 1))))
    return dur, repeats
#: An 8 m x 8 m box across the middle of the formation, 20 m ahead, in view from the first step.
SPEED_OBSTACLE = ((20.0, -4.0), (28.0, -4.0), (28.0, 4.0), (20.0, 4.0))
#: Per-phase keys of the LQ MPC's step info (reachmpc.lqmpc.controller.LQMPC._solve), in ms. The
#: ``t_osqp_*`` keys keep their names (the JSON's shape) and hold the QP solver's own times whichever
#: solver the LQ MPC uses: DAQP by default (its factorisation and active-set solve, with the lazily
#: added soft rows; ``t_osqp_update_ms`` the condensing), OSQP with ``solver="osqp"``.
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
    if runs[0][0].shape[1] > 1:  # vehicle 0 steps first each period, right after the simulator's work
        out["p99_first_vehicle_ms"] = float(np.percentile(np.concatenate([r[0][1:, 0] for r in runs]), 99))
        out["p99_other_vehicles_ms"] = float(np.percentile(np.concatenate([r[0][1:, 1:].ravel() for r in runs]), 99))
    solved = [(t, inf) for t, inf in zip(st, infos) if "t_solve_ms" in inf]
    if solved:
        out["phases"] = {k: _stats([inf[k] for _, inf in solved]) for k in LQ_PHASES}
        # the rest of the step: neighbour estimates (NeighbourModel), tracker hand-over, message
        out["phases"]["t_other_ms"] = _stats([t - inf["t_linearise_ms"] - inf["t_update_ms"] - inf["t_solve_ms"]
                                              for t, inf in solved])
        it = [inf["iters"] for _, inf in solved]
        out["osqp_iters"] = {"median": float(np.median(it)), "p99": float(np.percentile(it, 99))}
        out["qp_solvers"] = sorted({inf.get("qp_solver", "osqp") for _, inf in solved})
    passed = [(t, inf) for t, inf in zip(st, infos) if "t_pass_ms" in inf]
    if passed:  # the reach-set step: its compiled pass, its second step where it ran, the rest
        second = [inf["t_second_ms"] for _, inf in passed if "t_second_ms" in inf]
        out["phases"] = {"t_pass_ms": _stats([inf["t_pass_ms"] for _, inf in passed]),
                         "t_other_ms": _stats([t - inf["t_pass_ms"] - inf.get("t_second_ms", 0.0)
                                               for t, inf in passed])}
        if second:
            out["phases"]["t_second_ms"] = _stats(second)
        out["second_step_share"] = len(second) / len(passed)
    return out


def step_times(make, n, duration, seed=0, obstacle=False):
    """Per-vehicle upper-layer step time (wall, ms) on :func:`speed_scenario`: median / p99 / max
    over every vehicle and step but the first (``first_step_ms``: one-off set-up, reported apart),
    and for the LQ MPC its phases (``phases``: rollout + ZOH, QP update, solve call, OSQP's own
    solve and matrix-update times, the rest) and OSQP iterations; for the reach-set MPC its phases
    (the first compiled pass with its arguments, the second step where it ran, the rest: the
    validated boundary, messages, the plan's hand-over) and the share of steps with a second step."""
    return _summary([_timed_run(make, n, duration, seed, obstacle)])


def hot_loop(make, calls=2000):
    """The reach-set step of one vehicle of the pair (one neighbour message, no obstacle) in a hot
    loop, in us (median and minimum over ``calls``): ``decide`` (the validated boundary), ``step``
    and the compiled cost pass alone (``fused_costs``): what the step costs when its data stay in
    the caches, beside the in-simulation figures where the simulator's work between steps evicts
    them (docs/design.md sec. 9, "What bounds it")."""
    from reachmpc.control.messages import Message, encode_state

    sc = speed_scenario(2, 2.0)
    ctrls = make(sc)
    simulate(sc, ctrls)
    c = ctrls[1]
    x0 = sc.reference_states(1.5)[0]  # both vehicles on their slots at t = 1.5 s (the one step: within 1 m)
    msg = Message(sender=0, receiver=1, send_time=1.0, payload=encode_state(1.0, x0[0], c.plan, c.T / c.S)[0],
                  size_bytes=40, arrival_time=1.1)

    def decide():
        c._last_t = None
        c.decide(1.5, x0[1], [msg])

    out = {}
    for name, f in (("decide_us", decide), ("step_us", lambda: c.step(1.5, x0[1], [msg])),
                    ("fused_costs_us", lambda: c.fused_costs(1.5, x0[1]))):
        ts = np.empty(calls)
        for k in range(calls):
            t0 = time.perf_counter()
            f()
            ts[k] = time.perf_counter() - t0
        out[name] = {"median": float(np.median(ts) * 1e6), "min": float(ts.min() * 1e6)}
    return out


def _ref_loop(n=1000):
    acc = 0.0
    for i in range(n):
        acc += math.sqrt(i) * 0.5
    return acc


def machine_reference(rounds=25):
    """The box's speed at two fixed workloads, so step times from different machines (or hours:
    the 2-core dev box's speed swung 2-3x between sessions, docs/design.md 10.20) can be set side
    by side: a 1,000-iteration pure-Python loop (``python_loop_us``) and one small NumPy round
    trip, six floats to an array and back (``numpy_call_us``); medians over ``rounds``."""
    x = [0.1, 0.2, 0.3, 1.0, 0.0, 0.0]
    py, nc = np.empty(rounds), np.empty(rounds)
    for r in range(rounds):
        t0 = time.perf_counter()
        _ref_loop()
        t1 = time.perf_counter()
        for _ in range(100):
            np.array(x, dtype=float).tolist()
        t2 = time.perf_counter()
        py[r], nc[r] = (t1 - t0) * 1e6, (t2 - t1) * 1e4
    return {"python_loop_us": float(np.median(py)), "numpy_call_us": float(np.median(nc))}


def speed_section(ctrls, quick, out, repeats=None):
    """Both controllers, the same missions, serial and interleaved (per n and obstacle setting,
    rounds of LQ MPC then reach-set, times pooled) so they meet the same machine load; durations
    and rounds per n from :func:`speed_plan` (``repeats``: the same rounds for every n instead).
    The reach-set MPC runs with ``local_updates=False`` here: with an obstacle in view its step is
    the obstacle-rejecting step it takes while a local value update is pending (issue 10 item 3);
    the update itself is timed by the missions section."""
    rs_noupd = factory("reachset", table=ctrls["reachset"].table, local_updates=False)
    makers = {"lqmpc": ctrls["lqmpc"], "reachset": rs_noupd}
    ns = SPEED_NS_QUICK if quick else SPEED_NS
    T = load_scenario(scenario_path("side_by_side")).mpc.T
    plans = {n: speed_plan(n, T, quick) for n in ns}
    if repeats:  # forced (tests, diagnostics): the same rounds for every size
        plans = {n: (d, repeats) for n, (d, _) in plans.items()}
    # The benchmark's own results (every earlier section's records and per-step infos) are a large
    # long-lived heap that a vehicle's control process would not carry: collected and frozen here,
    # so a generation-2 collection does not rescan it inside a timed step; the collector's pauses
    # during the section are recorded (speed_gc) beside the step times.
    gc.collect()
    gc.freeze()
    pauses = {"n": 0, "gen2": 0, "max_ms": 0.0, "t0": 0.0}

    def _gc_watch(phase, info):
        if phase == "start":
            pauses["t0"] = time.perf_counter()
            return
        dt = (time.perf_counter() - pauses["t0"]) * 1e3
        pauses["n"] += 1
        pauses["gen2"] += info.get("generation") == 2
        pauses["max_ms"] = max(pauses["max_ms"], dt)

    gc.callbacks.append(_gc_watch)
    try:
        _speed_rows(makers, rs_noupd, ns, plans, out)
    finally:
        gc.callbacks.remove(_gc_watch)
        gc.unfreeze()
    out["speed_gc"] = {"collections": pauses["n"], "gen2": pauses["gen2"], "max_pause_ms": pauses["max_ms"]}
    print(f"garbage collector during the section: {pauses['n']} collections ({pauses['gen2']} of generation 2), "
          f"longest pause {pauses['max_ms']:.2f} ms")


def _speed_rows(makers, rs_noupd, ns, plans, out):
    """The body of :func:`speed_section`: warm-up, hot loop, then every size and obstacle setting."""
    load0, t_start = os.getloadavg(), time.perf_counter()
    warm = {}
    for name, make in makers.items():  # compile / load before any timing (numba, JAX, tables)
        t0 = time.perf_counter()
        step_times(make, 2, 2 * 0.5, obstacle=True)
        warm[name] = time.perf_counter() - t0
    out["speed_warmup_s"] = warm
    out["speed_hot_loop"] = hot = hot_loop(rs_noupd)
    print("\nreach-set step in a hot loop (pair, one message; median / min us): " + ", ".join(
        f"{k[:-3]} {v['median']:.1f} / {v['min']:.1f}" for k, v in hot.items()))
    ref = machine_reference()
    print(f"machine reference (median): 1,000-iteration Python loop {ref['python_loop_us']:.1f} us, "
          f"a small NumPy round trip {ref['numpy_call_us']:.2f} us")
    print(f"\nper-vehicle step time [ms], line abreast, 2 neighbours each, missions (s x rounds) "
          + ", ".join(f"n = {n}: {d:g} x {r}" for n, (d, r) in plans.items())
          + f", warm (compile + first load: LQ {warm['lqmpc']:.1f} s, RS {warm['reachset']:.1f} s); "
          f"load average {load0[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'n':>4}{'obst':>5}{'steps':>7}{'LQ med':>9}{'LQ p99':>9}{'LQ max':>9}{'QP med':>10}{'RS med':>9}"
          f"{'RS p99':>9}{'RS max':>9}{'RS/LQ':>8}  LQ MPC's QP solver")
    obst_runs = {}
    for n in ns:
        dur, repeats = plans[n]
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
            print(f"{n:>4}{'yes' if obstacle else 'no':>5}{b['steps']:>7d}{a['median_ms']:>9.3f}{a['p99_ms']:>9.3f}{a['max_ms']:>9.3f}"
                  f"{osqp:>10.3f}{b['median_ms']:>9.3f}{b['p99_ms']:>9.3f}{b['max_ms']:>9.3f}{ratio:>8.3f}  "
                  + "+".join(a.get("qp_solvers", ())))
    out["speed_obstacle"] = obst_runs
    from reachmpc.lqmpc.controller import LQMPC

    lq_opts = dict(getattr(makers["lqmpc"], "options", ()))
    out["speed_machine"] = {"cpus": os.cpu_count(), "loadavg_start": load0, "loadavg_end": os.getloadavg(),
                            "lq_qp_solver": lq_opts.get("solver", LQMPC().solver),  # per row: lqmpc.qp_solvers
                            "repeats": {n: r for n, (_, r) in plans.items()},
                            "duration_s": {n: d for n, (d, _) in plans.items()},
                            "wall_s": time.perf_counter() - t_start, "reference": ref}
    for n in (ns[0], ns[-1]):
        ph = out["speed"][n]["lqmpc"]["phases"]
        print(f"LQ MPC phases at n = {n} (median ms): " + ", ".join(
            f"{k[2:-3]} {v['median_ms']:.3f}" for k, v in ph.items())
              + f"; QP solver iterations median {out['speed'][n]['lqmpc']['osqp_iters']['median']:.0f}")
        rs = out["speed"][n]["reachset"]
        if "phases" in rs:
            print(f"reach-set phases at n = {n} (median ms): " + ", ".join(
                f"{k[2:-3]} {v['median_ms']:.3f}" for k, v in rs["phases"].items())
                  + f" (second step in {100 * rs['second_step_share']:.1f} % of the steps)")


def _p99_split(rows) -> str:
    """The reach-set p99 of the worst row split by stepping position: vehicle 0 steps first in every
    period, right after the simulator has integrated every vehicle and run their lower layers."""
    n, obst, r = max(rows, key=lambda x: x[2]["reachset"]["p99_ms"])
    rs = r["reachset"]
    if "p99_first_vehicle_ms" not in rs:
        return ""
    return (f" (n = {n}{', obstacle' if obst else ''}: vehicle 0, stepped first after the simulator's work, "
            f"{rs['p99_first_vehicle_ms']:.3f} ms; the others {rs['p99_other_vehicles_ms']:.3f} ms)")


def _flat_note(sp, ns) -> str:
    """The flatness beside the first n whose vehicles have the neighbour count of the largest n
    (a pair's vehicles have one neighbour; from n = 5 on the inner ones have all four of the line's
    two each side), so the reader sees how much of the growth is the neighbours' messages."""
    k = next((n for n in ns if n >= 5), None)
    if k is None or k in (ns[0], ns[-1]):
        return ""
    return (f" (n = {ns[-1]} against n = {k}, the first with four-neighbour vehicles: "
            f"{sp[ns[-1]]['reachset']['median_ms'] / sp[k]['reachset']['median_ms']:.2f}x)")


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
    first = max((r.get("first_step_ms", 0.0) for r in mis), default=0.0)
    covered = (f"speed runs and missions, warm: every step after the first; first steps (set-up, compilation "
               f"in a fresh process) up to {first:.0f} ms, reported apart" if shown else
               f"speed runs only: {max(steps):.1f} ms; the missions report no largest step (max_ms)")
    flat = sp[ns[-1]]["reachset"]["median_ms"] / sp[ns[0]]["reachset"]["median_ms"]
    goals = [
        ("LQ MPC pair, N_p = 20: median step <= 1.0 ms", lq["median_ms"] <= 1.0, f"{lq['median_ms']:.3f} ms"),
        ("LQ MPC pair, N_p = 20: p99 step <= 2 ms", lq["p99_ms"] <= 2.0, f"{lq['p99_ms']:.3f} ms"),
        ("reach-set median <= 0.1 ms per vehicle, with and without obstacle", rs_med <= 0.1,
         f"worst {rs_med:.3f} ms over n = {ns}"),
        ("reach-set p99 <= 0.3 ms per vehicle, with and without obstacle", rs_p99 <= 0.3,
         f"worst {rs_p99:.3f} ms over n = {ns}" + _p99_split(rows)),
        ("ratio of medians reach-set / LQ MPC <= 0.1 for every n", ratio <= 0.1, f"worst {ratio:.3f}"),
        (f"max controller step time below T = {T:g} s, every mission", shown and worst < 1e3 * T,
         f"{worst:.1f} ms ({covered})"),
        (f"reach-set per-vehicle time flat in n (n = {ns[-1]} within 1.5x of n = {ns[0]})", flat <= 1.5,
         f"{flat:.2f}x" + _flat_note(sp, ns)),
    ]
    ups = [u for m in out["missions"].values() for r in m.values() if r is not None for u in r.get("local_updates", [])]
    late = [u for u in ups if not u.get("within_budget", True)]
    goals.append(("local value updates finish within their latency budget (the simulation assumes it)", not late,
                  f"{len(ups) - len(late)}/{len(ups)} within; worker wall time max "
                  f"{max((u.get('worker_wall_s') or 0.0 for u in ups), default=0.0):.1f} s against "
                  f"{', '.join(sorted({str(u.get('latency_mode')) for u in ups})) or '-'} s"))
    if not quick:
        # like with like: the 334 s run (issue 10's baseline) was the Table 2.1 cells (10 seeds),
        # triangle + obstacle and dropouts (two controllers) and a speed section of n = 2-20
        # without obstacle (one 40 s round); the sections added since (refinement, value read,
        # speed range, nonlinear missions, line of sight, full6) are reported apart
        sec = out.get("section_wall_s", {})
        like = sum(sec.get(k, 0.0) for k in ("cells", "obstacle_dropouts", "speed"))
        rest = ", ".join(f"{k} {v:.0f}" for k, v in sec.items() if k not in ("cells", "obstacle_dropouts", "speed"))
        goals.append(("full run >= 4x faster than 334 s (the sections the 334 s run had)", like <= 334.0 / 4,
                      f"{like:.0f} s: cells {sec.get('cells', 0):.0f} + obstacle/dropouts "
                      f"{sec.get('obstacle_dropouts', 0):.0f} + speed {sec.get('speed', 0):.0f} s (now n = 2-50, with "
                      f"and without obstacle, >= {SPEED_SAMPLES} steps each); added since: {rest} s; whole run "
                      f"{wall_s:.0f} s, load average {out['speed_machine']['loadavg_start'][0]:.1f}-"
                      f"{out['speed_machine']['loadavg_end'][0]:.1f}"))
    return goals


def _variant_runs(table, vtabs, cells, seeds, jobs, duration, **options):
    """The reach-set MPC with ``options`` on ``cells`` (``{label: CellResult}``), and the median
    step time of the default and of the variant on one 60 s mission of the first cell."""
    make = factory("reachset", table=table, value_tables=vtabs, **options)
    runs = run_cells(make, cells, seeds, jobs=jobs, duration=duration, progress=False)
    sc = cells[0].scenario(load_scenario(scenario_path("side_by_side")), 60.0)
    return runs, tuple(mission(m, sc)["median_ms"] for m in (factory("reachset", table=table, value_tables=vtabs), make))


def refine_section(table, vtabs, cells, seeds, jobs, duration, finite_runs, out, iters=2):
    """The reach-set MPC with its argmin over the finite reach set, and with ``iters`` projected
    coordinate-Newton steps on the chosen input (:mod:`reachmpc.reachset.refine`): mean C over the
    same cells and seeds, and the median step time of both on one 60 s mission of the first cell
    (``out["refinement"]``)."""
    t0 = time.perf_counter()
    ref, (ms_finite, ms_refined) = _variant_runs(table, vtabs, cells, seeds, jobs, duration, refine_iters=iters)
    ms = {"finite": ms_finite, "refined": ms_refined}
    print(f"\nfinite reach set vs continuous refinement ({iters} iterations), mean C over seeds; median step "
          f"{ms['finite']:.3f} ms finite, {ms['refined']:.3f} ms refined ({cells[0].mode}, 60 s)")
    print(f"{'cell':<34}{'C finite':>10}{'C refined':>11}{'gain %':>8}")
    rows = {}
    for label, r in ref.items():
        cf, cr = finite_runs[label].mean("C"), r.mean("C")
        rows[label] = {"C_finite": cf, "C_refined": cr, "gain_pct": 100.0 * (1.0 - cr / cf)}
        print(f"{label:<34}{cf:>10.2f}{cr:>11.2f}{rows[label]['gain_pct']:>8.2f}")
    out["refinement"] = {"iterations": iters, "cells": rows, "median_ms_finite": ms["finite"],
                         "median_ms_refined": ms["refined"], "wall_s": time.perf_counter() - t0}


def second_step_section(table, vtabs, cells, seeds, jobs, duration, default_runs, lq_runs, out):
    """The reach-set MPC's second reach step (docs/design.md 10.13; by default from its 4 best
    candidates where the vehicle is more than 1 m off its slot): the default's C beside the one
    step everywhere (``second_step=0``) and the second step at every step
    (``second_step_beyond=0``), the same cells and seeds, the LQ MPC beside, and the median step
    time of each on one 60 s mission of the first cell (``out["second_step"]``)."""
    t0 = time.perf_counter()
    one, (ms_default, ms_one) = _variant_runs(table, vtabs, cells, seeds, jobs, duration, second_step=0)
    every, (_, ms_every) = _variant_runs(table, vtabs, cells, seeds, jobs, duration, second_step_beyond=0.0)
    print(f"\nthe second reach step: one step everywhere / where > 1 m off the slot (default) / at every step, mean C "
          f"over seeds; median step {ms_one:.3f} / {ms_default:.3f} / {ms_every:.3f} ms ({cells[0].mode}, 60 s)")
    print(f"{'cell':<34}{'C one':>10}{'C default':>11}{'C every':>10}{'C LQ MPC':>10}{'dflt-one':>10}{'SE':>6}")
    rows = {}
    for label, r in default_runs.items():
        if label not in one:
            continue
        d, se = mean_and_se(np.subtract(r.metrics["C"].values, one[label].metrics["C"].values))
        rows[label] = {"C_one_step": one[label].mean("C"), "C_default": r.mean("C"), "C_every_step": every[label].mean("C"),
                       "C_lqmpc": lq_runs[label].mean("C"), "diff_default_one": d, "diff_se": se}
        w = rows[label]
        print(f"{label:<34}{w['C_one_step']:>10.2f}{w['C_default']:>11.2f}{w['C_every_step']:>10.2f}{w['C_lqmpc']:>10.2f}"
              f"{d:>+10.2f}{se:>6.2f}")
    out["second_step"] = {"cells": rows, "median_ms_one_step": ms_one, "median_ms_default": ms_default,
                          "median_ms_every_step": ms_every, "wall_s": time.perf_counter() - t0}


#: the rollout variant of docs/design.md 10.23-10.24: candidates M (spread over the actuator box,
#: the controller's default rollout_spread), periods H (full run; --quick: fewer)
ROLLOUT = {"rollout": 16, "rollout_periods": 20}
ROLLOUT_QUICK = {"rollout": 8, "rollout_periods": 8}
#: ... and the same rollout run beside the control loop, one period ahead (docs/design.md 10.26)
BESIDE = {"rollout_beside": True}


def beside_stats(res) -> dict:
    """The rollout-beside variant's record of one simulated mission: its steps (median / p99 /
    max but the first, and the first, whose rollout runs inline) and its jobs (the wall time of
    each job whose advice reached a step, median / p99 / max; the steps advised, those whose choice
    the advice changed, the jobs late or dropped by the guard)."""
    st = res.step_times[1:].ravel() * 1e3
    ro = [inf["rollout"] for row in res.infos[1:] for inf in row if inf.get("rollout", {}).get("beside")]
    wall = np.array([r["wall_ms"] for r in ro if "wall_ms" in r])
    pct = (lambda q: float(np.percentile(wall, q))) if wall.size else (lambda q: float("nan"))
    return {"median_ms": float(np.median(st)), "p99_ms": float(np.percentile(st, 99)), "max_ms": float(st.max()),
            "first_step_ms": float(res.step_times[0].max() * 1e3), "jobs": int(wall.size),
            "job_median_ms": pct(50), "job_p99_ms": pct(99), "job_max_ms": float(wall.max()) if wall.size else float("nan"),
            "applied": int(sum(bool(r.get("applied")) for r in ro)), "late": int(sum(bool(r.get("late")) for r in ro)),
            "discarded": int(sum(bool(r.get("discarded")) for r in ro))}


def rollout_section(table, vtabs, cells, seeds, jobs, duration, default_runs, lq_runs, quick, out):
    """The reach-set MPC with the rollout of docs/design.md 10.23-10.24 (``reachmpc/reachset/rollout.py``:
    while a member of the local formation is more than 1 m off its slot, the step's own choice and
    the next best candidates by cost (2.7), spread over the actuator box, are flown ``H`` periods
    under the step itself, and the cheapest closed loop is applied): C beside the default and the
    LQ MPC, the same cells and seeds, paired differences from the LQ MPC; its step times (median / p99 / max, and the share
    of steps with a rollout) on one mission of the first cell (``out["rollout"]``). A variant, not
    the default: a step with a rollout takes up to a few hundred milliseconds."""
    t0 = time.perf_counter()
    opts = ROLLOUT_QUICK if quick else ROLLOUT
    make = factory("reachset", table=table, value_tables=vtabs, **opts)
    make_b = factory("reachset", table=table, value_tables=vtabs, **opts, **BESIDE)
    both = run_cells_many({"inline": make, "beside": make_b}, cells, seeds, jobs=jobs, duration=duration,
                          progress=False)
    runs = both["inline"]
    sc = cells[0].scenario(load_scenario(scenario_path("side_by_side")), 60.0 if duration is None else min(duration, 60.0))
    ctrls = make(sc)
    res = simulate(sc, ctrls, seed=seeds[0])
    bs = beside_stats(simulate(sc, make_b(sc), seed=seeds[0]))
    st = res.step_times[1:].ravel() * 1e3
    share = float(np.mean([("rollout" in inf) for row in res.infos[1:] for inf in row]))
    spread = ctrls[0].rollout_spread
    print(f"\nthe rollout (M = {opts['rollout']} candidates spread {spread:g} apart over the actuator box, "
          f"H = {opts['rollout_periods']} periods, while a member "
          f"is > 1 m off its slot), mean C over seeds; its step {np.median(st):.3f} ms median, "
          f"{np.percentile(st, 99):.1f} ms p99, {st.max():.1f} ms max, a rollout in {100 * share:.1f} % of the steps "
          f"({cells[0].mode}, {sc.duration:g} s)")
    print(f"the rollout beside the control loop (10.26), same mission: step {bs['median_ms']:.3f} ms median, "
          f"{bs['p99_ms']:.3f} ms p99, {bs['max_ms']:.2f} ms max (the first, inline: {bs['first_step_ms']:.1f} ms); "
          f"{bs['jobs']} jobs {bs['job_median_ms']:.1f} ms median, {bs['job_max_ms']:.1f} ms max, "
          f"{bs['applied']} applied, {bs['late']} late, {bs['discarded']} dropped by the guard")
    print(f"{'cell':<34}{'C rollout':>10}{'C beside':>10}{'C default':>11}{'C LQ MPC':>10}{'ro-LQ':>9}{'SE':>6}"
          f"{'bes-LQ':>9}{'SE':>6}")
    rows, le, le_b = {}, 0, 0
    for label, r in runs.items():
        lq = lq_runs[label].metrics["C"].values
        d, se = mean_and_se(np.subtract(r.metrics["C"].values, lq))
        rb = both["beside"][label]
        db, seb = mean_and_se(np.subtract(rb.metrics["C"].values, lq))
        rows[label] = {"C_rollout": r.mean("C"), "C_default": default_runs[label].mean("C"),
                       "C_lqmpc": lq_runs[label].mean("C"), "diff_lqmpc": d, "diff_se": se,
                       "C_beside": rb.mean("C"), "diff_beside_lqmpc": db, "diff_beside_se": seb}
        le += r.mean("C") <= lq_runs[label].mean("C")
        le_b += rb.mean("C") <= lq_runs[label].mean("C")
        w = rows[label]
        print(f"{label:<34}{w['C_rollout']:>10.2f}{w['C_beside']:>10.2f}{w['C_default']:>11.2f}{w['C_lqmpc']:>10.2f}"
              f"{d:>+9.2f}{se:>6.2f}{db:>+9.2f}{seb:>6.2f}")
    print(f"the rollout at or below the LQ MPC in {le} of {len(rows)} cells; beside the control loop in {le_b}")
    out["rollout"] = {"options": dict(opts), "spread": spread, "cells": rows, "cells_at_or_below_lqmpc": int(le),
                      "median_ms": float(np.median(st)), "p99_ms": float(np.percentile(st, 99)),
                      "max_ms": float(st.max()), "rollout_share": share, "wall_s": time.perf_counter() - t0,
                      "beside": {"options": {**opts, **BESIDE}, "cells_at_or_below_lqmpc": int(le_b), **bs}}


def rollout_missions_section(mission_tables, names, seeds, jobs, quick, nl, out, sweep=None):
    """The rollout variant (docs/design.md 10.23, :data:`ROLLOUT`; ``--quick``:
    :data:`ROLLOUT_QUICK`) on the nonlinear missions, the same seeds, noise and channel as the
    missions section (``nl``, whose LQ MPC and default reach-set runs it is compared with, paired by
    seed): C, the change from the LQ MPC, and its step times (``out["rollout_missions"]``). Kept
    apart from ``out["missions"]``, whose largest steps are the default controllers' (the max-step
    goal): a rollout step takes up to a few hundred milliseconds."""
    t0 = time.perf_counter()
    opts = ROLLOUT_QUICK if quick else ROLLOUT
    ro = run_missions(lambda n: {"rs_rollout": factory("reachset", table=mission_tables[n][0],
                                                       value_tables=mission_tables[n][1], **opts),
                                 "rs_beside": factory("reachset", table=mission_tables[n][0],
                                                      value_tables=mission_tables[n][1], **opts, **BESIDE)},
                      names, seeds, jobs, quick, sweep)
    print(f"\nthe rollout variant on the nonlinear missions (M = {opts['rollout']}, H = {opts['rollout_periods']}), "
          f"mean C over seeds {seeds[0]}..{seeds[-1]}, paired with the LQ MPC")
    print(f"{'mission':<15}{'C rollout':>11}{'C beside':>11}{'C default':>11}{'C LQ MPC':>11}{'ro/LQ %':>9}"
          f"{'bes/LQ %':>9}{'SE':>8}{'med ms':>8}{'max ms':>8}{'bes max':>8}")
    rows = {}
    for name in names:
        r, lq, rs = ro[name]["rs_rollout"], nl[name]["lqmpc"], nl[name]["reachset"]
        b = ro[name]["rs_beside"]
        d, se = mean_and_se(np.subtract(r["C_values"], lq["C_values"]))
        db, seb = mean_and_se(np.subtract(b["C_values"], lq["C_values"]))
        rows[name] = {"C_rollout": r["C"], "C_default": rs["C"], "C_lqmpc": lq["C"],
                      "pct_lqmpc": 100.0 * (r["C"] / lq["C"] - 1.0), "diff_lqmpc": d, "diff_se": se,
                      "median_ms": r["median_ms"], "max_ms": r["max_ms"], "finite": r["finite"] and b["finite"],
                      "collisions": r["collisions"],
                      "beside": {"C": b["C"], "pct_lqmpc": 100.0 * (b["C"] / lq["C"] - 1.0), "diff_lqmpc": db,
                                 "diff_se": seb, "median_ms": b["median_ms"], "max_ms": b["max_ms"],
                                 "first_step_ms": b["first_step_ms"], "collisions": b["collisions"]}}
        w = rows[name]
        print(f"{name:<15}{w['C_rollout']:>11.1f}{b['C']:>11.1f}{w['C_default']:>11.1f}{w['C_lqmpc']:>11.1f}"
              f"{w['pct_lqmpc']:>+9.1f}{w['beside']['pct_lqmpc']:>+9.1f}{se:>8.1f}{w['median_ms']:>8.3f}"
              f"{w['max_ms']:>8.1f}{b['max_ms']:>8.2f}")
    ten = [n for n, w in rows.items() if w["C_rollout"] <= 0.9 * w["C_lqmpc"]]
    ten_b = [n for n, w in rows.items() if w["beside"]["C"] <= 0.9 * w["C_lqmpc"]]
    print(f"the rollout at least 10 % below the LQ MPC in {len(ten)} of {len(rows)} missions; beside the control "
          f"loop in {len(ten_b)}")
    out["rollout_missions"] = {"options": dict(opts), "missions": rows, "at_least_10pct_below": ten,
                               "beside_at_least_10pct_below": ten_b, "wall_s": time.perf_counter() - t0}


def formation_cost_section(table, vtabs, cells, seeds, jobs, duration, default_runs, lq_runs, out):
    """Both MPCs under the other formation accounting (docs/design.md 10.27): the default counts
    each planned edge at ``2 L`` (``formation_cost="team"``, as Table 2.1's C), the reading before
    session 27 at ``L`` (``"once"``). The LQ MPC, the reach-set MPC and its rollout beside the
    control loop under ``"once"``, the same cells and seeds, beside the defaults (the rollout's
    from ``out["rollout"]``): how many cells the reach-set MPC is at or below the LQ MPC when both
    count the edge the same way, under each accounting (``out["formation_cost"]``)."""
    t0 = time.perf_counter()
    once = {"formation_cost": "once"}
    lq1 = run_cells(factory("lqmpc", **once), cells, seeds, jobs=jobs, duration=duration, progress=False)
    rs1 = run_cells(factory("reachset", table=table, value_tables=vtabs, **once), cells, seeds, jobs=jobs,
                    duration=duration, progress=False)
    ro = out.get("rollout", {})
    opts = {**ro.get("options", ROLLOUT), **BESIDE, **once}
    bs1 = run_cells(factory("reachset", table=table, value_tables=vtabs, **opts), cells, seeds, jobs=jobs,
                    duration=duration, progress=False)
    print("\nformation accounting (design 10.27): each planned edge at 2 L ('team', default) or L ('once'), "
          "mean C over seeds; RS - LQ paired under the same accounting")
    print(f"{'cell':<26}{'LQ team':>11}{'LQ once':>11}{'RS team':>11}{'RS once':>11}{'RS-LQ t':>9}{'RS-LQ o':>9}"
          f"{'bes. t':>11}{'bes. o':>11}{'bs-LQ t':>9}{'bs-LQ o':>9}")
    rows, le = {}, {"team": 0, "once": 0, "beside_team": 0, "beside_once": 0}
    for label, r in default_runs.items():
        if label not in lq1:
            continue
        C = lambda res: res.metrics["C"].values  # noqa: E731
        d2, se2 = mean_and_se(np.subtract(C(r), C(lq_runs[label])))
        d1, se1 = mean_and_se(np.subtract(C(rs1[label]), C(lq1[label])))
        b1, sb1 = mean_and_se(np.subtract(C(bs1[label]), C(lq1[label])))
        b2 = ro.get("cells", {}).get(label, {})
        cb2 = b2.get("C_beside")
        db2 = cb2 - lq_runs[label].mean("C") if cb2 is not None else None
        w = rows[label] = {"C_lqmpc_team": lq_runs[label].mean("C"), "C_lqmpc_once": lq1[label].mean("C"),
                           "C_reachset_team": r.mean("C"), "C_reachset_once": rs1[label].mean("C"),
                           "C_beside_team": cb2, "C_beside_once": bs1[label].mean("C"),
                           "diff_team": d2, "diff_team_se": se2, "diff_once": d1, "diff_once_se": se1,
                           "diff_beside_team": db2, "diff_beside_team_se": b2.get("diff_beside_se"),
                           "diff_beside_once": b1, "diff_beside_once_se": sb1}
        le["team"] += d2 <= 0
        le["once"] += d1 <= 0
        le["beside_team"] += db2 is not None and db2 <= 0
        le["beside_once"] += b1 <= 0
        fmt = lambda v: f"{v:>11.2f}" if v is not None else f"{'-':>11}"  # noqa: E731
        print(f"{label:<26}{w['C_lqmpc_team']:>11.2f}{w['C_lqmpc_once']:>11.2f}{w['C_reachset_team']:>11.2f}"
              f"{w['C_reachset_once']:>11.2f}{d2:>+9.2f}{d1:>+9.2f}{fmt(cb2)}{w['C_beside_once']:>11.2f}"
              + (f"{db2:>+9.2f}" if db2 is not None else f"{'-':>9}") + f"{b1:>+9.2f}")
    n = len(rows)
    print(f"reach-set at or below the LQ MPC under the same accounting: team {le['team']} / {n}, once {le['once']} / {n}; "
          f"the rollout beside: team {le['beside_team']} / {n}, once {le['beside_once']} / {n}")
    out["formation_cost"] = {"cells": rows, "cells_at_or_below_lqmpc": le, "wall_s": time.perf_counter() - t0}


def value_read_section(table, vtabs, cells, seeds, jobs, duration, core_runs, lq_runs, out):
    """Issue 9 item 2, the variants of the value read measured side by side on the same cells and
    seeds (docs/design.md 7.2): the default linear-regime core (``lqr_core``: the table's residual
    plus the exact six-state LQR value at the endpoint) against the kinematic table with the
    swept velocity-consistency term (``lqr_core=False``, ``velocity_weight_scale`` 10);
    ``out["value_read"]``."""
    t0 = time.perf_counter()
    make = factory("reachset", table=table, value_tables=vtabs, lqr_core=False)
    old = run_cells(make, cells, seeds, jobs=jobs, duration=duration, progress=False)
    print("\nvalue read: linear-regime core (default) vs velocity-consistency term, mean C over seeds")
    print(f"{'cell':<34}{'C core':>10}{'C vel. term':>13}{'C LQ MPC':>10}")
    rows = {}
    for label, r in old.items():
        cc, cv, cl = core_runs[label].mean("C"), r.mean("C"), lq_runs[label].mean("C")
        rows[label] = {"C_core": cc, "C_velocity_term": cv, "C_lqmpc": cl}
        print(f"{label:<34}{cc:>10.2f}{cv:>13.2f}{cl:>10.2f}")
    out["value_read"] = {"cells": rows, "wall_s": time.perf_counter() - t0}


def estimated_current_section(ctrls_fv, cells, seeds, jobs, duration, plain, out, sweep=None):
    """The biased cells (noise mean 0.1: a steady unseen current) with the navigation's current
    estimate (``[navigation] estimate_current``, docs/design.md sec. 4), both controllers on the
    same seeds, beside the default cells' ``plain`` runs (``out["estimated_current"]``)."""
    t0 = time.perf_counter()
    ip = Interpretation.of(load_scenario(scenario_path("side_by_side")))  # the default reading, plus the estimate
    ip = replace(ip, navigation=ip.navigation + CURRENT_SUFFIX)
    biased = [replace(c, interpretation=ip) for c in cells if c.noise[0] > 0 and c.mode != "none"]
    res = run_cells_many(ctrls_fv, biased, seeds, jobs=jobs, duration=duration, progress=False, **(sweep or {}))
    print("\nbiased cells with the current estimated from the fixes (both MPCs' models carry it), mean C")
    print(f"{'cell':<34}{'LQ plain':>10}{'RS plain':>10}{'LQ est.':>10}{'RS est.':>10}{'RS-LQ est.':>12}{'SE':>6}")
    rows = {}
    for c in biased:
        a, b = res["lqmpc"][c.label], res["reachset"][c.label]
        key = replace(c, interpretation=None).label
        d, se = mean_and_se(np.subtract(b.metrics["C"].values, a.metrics["C"].values))
        rows[key] = {"lqmpc_plain": plain["lqmpc"][key].mean("C"), "reachset_plain": plain["reachset"][key].mean("C"),
                     "lqmpc_estimated": a.mean("C"), "reachset_estimated": b.mean("C"), "diff": d, "diff_se": se}
        r = rows[key]
        print(f"{key:<34}{r['lqmpc_plain']:>10.2f}{r['reachset_plain']:>10.2f}{a.mean('C'):>10.2f}{b.mean('C'):>10.2f}"
              f"{d:>+12.2f}{se:>6.2f}")
    out["estimated_current"] = {"cells": rows, "interpretation": biased[0].interpretation.label if biased else None,
                                "wall_s": time.perf_counter() - t0}


#: issue 9 item 5: the side-by-side pair at this speed, served by a speed family of tables
FAST_SPEED = 1.2


def speed_range_section(table, vtabs, seeds, quick, out, jobs=2, sweep=None):
    """A table serves one slot speed; the family (1.0 m/s default tables and the same at
    :data:`FAST_SPEED`) serves the side-by-side pair at 1.2 m/s, the step reading the set nearest
    the slot's speed (docs/design.md 10.4). Both controllers, the same seeds; ``out["speed_range"]``."""
    # the pair's modes (Q, Q + 4 L: the edge at 2 L, design 10.27) and each vehicle's own weight
    # Q + 2 L (the residual's, design 7.2)
    fam = (_ensure("default", FAST_SPEED), _ensure("formation_n2", FAST_SPEED), _ensure("formation_n4", FAST_SPEED))
    sc = load_scenario(scenario_path("side_by_side"))
    sc = sc.with_(reference=replace(sc.reference, speed=FAST_SPEED), name=f"side_by_side_u{FAST_SPEED:g}")
    if quick:
        sc = sc.with_(duration=60.0)
    ctrls = {"lqmpc": factory("lqmpc"),
             "reachset": factory("reachset", table=table, value_tables=vtabs, speed_tables=fam)}
    tasks = [(run_key(sc.name, controller_id(make), s, sc), (make, sc, s)) for make in ctrls.values() for s in seeds]
    runs = run_tasks(_mission_run, tasks, jobs, cost=expected_run_s, **(sweep or {}))
    k = len(seeds)
    res = {name: runs[i * k:(i + 1) * k] for i, name in enumerate(ctrls)}
    print(f"\nspeed range: side_by_side at {FAST_SPEED:g} m/s, reach-set tables at 1.0 and {FAST_SPEED:g} m/s "
          f"(mean over seeds {seeds[0]}..{seeds[-1]})")
    out["speed_range"] = {"speed": FAST_SPEED, "tables": list(fam)}
    for name, rs in res.items():
        d = {m: float(np.mean([r[m] for r in rs])) for m in ("TM", "FM", "CM", "C", "median_ms")}
        d["finite"] = all(r["finite"] for r in rs)
        out["speed_range"][name] = d
        print(f"  {name:<10} TM {d['TM']:7.2f}  FM {d['FM']:7.2f}  CM {d['CM']:7.2f}  C {d['C']:9.1f}")


class _Laps:
    """Wall time of each section of :func:`main` since the previous lap, into ``store`` (s)."""

    def __init__(self, store):
        self.store, self.t = store, time.perf_counter()

    def __call__(self, name):
        now = time.perf_counter()
        self.store[name] = now - self.t
        self.t = now


def full6_table(arg, quick: bool):
    """The full6 table folder to compare (:func:`full6_section`), or None: ``arg`` (``--full6``) if
    given (``"none"``: skip), else ``tables/full6`` when it holds a table and not ``quick``."""
    from reachmpc.reachset.tables import TableError, load_table

    if arg is not None and str(arg).lower() == "none":
        return None
    path = Path(arg) if arg is not None else ROOT / "tables" / "full6"
    if arg is None and (quick or not (path / "manifest.json").is_file()):
        return None
    try:
        t = load_table(path)
    except TableError as exc:
        raise SystemExit(f"--full6 {path}: {exc}") from None
    if t.spec is None or t.spec.problem_name != "full6":
        raise SystemExit(f"--full6 {path}: not a full6 table (problem "
                         f"{t.spec.problem_name if t.spec else '?'}); build one with reachmpc precompute full6")
    return str(path)


#: the full6 section's controllers: the full6 table read plainly, with the six-state LQR core, and
#: the three-state table the same way (its own table, no formation-in-value tables: like full6)
FULL6_CONTROLLERS = ("full6", "full6_lqr_core", "kinematic3", "kinematic3_lqr_core")


def full6_section(full6, table, cells, seeds, jobs, duration, out, sweep=None, given=None):
    """The full six-state table (issue 15 item 2; docs/design.md 8.7) beside the three-state one and
    the LQ MPC in every Table 2.1 cell, same seeds: mean C per cell of ``full6`` (the table's V
    interpolated on its 6 axes, no velocity-consistency term), ``full6_lqr_core``
    (``interp(V - q6) + x' P6 x``, :mod:`reachmpc.reachset.lqr_core`), ``kinematic3`` and
    ``kinematic3_lqr_core`` (the 3-state table read both ways, no formation-in-value tables), and, from ``given`` (``{name: run_cells result}``, run here
    when absent), ``lqmpc`` and ``kinematic3_fv`` (the 3-state reach-set MPC of the cells section, with
    the formation-in-value tables). Median / p99 step time of each reach-set variant on one mission
    of the first cell (60 s). The table's build figures come from its manifest. ``out["full6"]``."""
    from reachmpc.reachset.tables import load_table

    t0 = time.perf_counter()
    given = dict(given or {})
    # lqr_core given explicitly: the section's meaning does not follow the controller's default
    makers = {"full6": factory("reachset", table=full6, lqr_core=False),
              "full6_lqr_core": factory("reachset", table=full6, lqr_core=True),
              "kinematic3": factory("reachset", table=table, lqr_core=False),
              "kinematic3_lqr_core": factory("reachset", table=table, lqr_core=True)}
    for name in ("lqmpc", "kinematic3_fv"):
        if name not in given:
            make = factory("lqmpc") if name == "lqmpc" else factory("reachset", table=table,
                                                                     value_tables=get_value_tables(None))
            given[name] = run_cells(make, cells, seeds, jobs=jobs, duration=duration, progress=False, **(sweep or {}))
    runs = run_cells_many(makers, cells, seeds, jobs=jobs, duration=duration, progress=False, **(sweep or {}))
    runs.update(given)
    names = FULL6_CONTROLLERS + ("kinematic3_fv", "lqmpc")
    sc = cells[0].scenario(load_scenario(scenario_path("side_by_side")), 60.0)
    steps = {}
    for name, make in makers.items():
        mission(make, sc.with_(duration=2.0))  # warm: table load, compilation
        r = mission(make, sc)
        steps[name] = {"median_ms": r["median_ms"], "p99_ms": r["p99_ms"], "max_ms": r["max_ms"]}
    m = load_table(full6).manifest
    sm = m["summary"]
    build = {"grid_shape": sm["grid_shape"], "grid_points": sm["grid_points"], "steps": sm["steps"],
             "chunks": sm["chunks"], "residual": sm["residual"], "converged": sm["converged"],
             "converge_tol": m["scheme"]["converge_tol"], "hamiltonian": m["scheme"]["hamiltonian"],
             "value_wall_s": sm["wall_s"].get("value_all_runs", sm["wall_s"]["value_this_run"]),
             "total_wall_s_last_run": sm["wall_s"]["total_this_run"], "peak_rss_mb": sm["peak_rss_mb"]}
    print(f"\nfull6 table {full6}: grid {'x'.join(map(str, build['grid_shape']))} = {build['grid_points']:,} points, "
          f"{build['steps']:,} steps, residual {build['residual']:.2g} "
          f"({'converged' if build['converged'] else 'NOT converged'}), value solve {build['value_wall_s']:.0f} s, "
          f"peak RSS {build['peak_rss_mb']:.0f} MB")
    print(f"mean C over seeds {seeds[0]}..{seeds[-1]}" + (f", {duration:g} s missions" if duration else ""))
    print(f"{'cell':<44}" + "".join(f"{n:>20}" for n in names))
    rows = {}
    for label, lq in runs["lqmpc"].items():
        cell = lq.cell
        title = f"{ROW_TITLES[cell.row]} ({cell.noise[0]:g}, {cell.noise[1]:g})"
        rows[label] = {n: {"C": runs[n][label].mean("C"), "C_values": list(runs[n][label].metrics["C"].values),
                           **{k: runs[n][label].mean(k) for k in METRICS if k != "C"}} for n in names}
        print(f"{title:<44}" + "".join(f"{rows[label][n]['C']:>20.1f}" for n in names))
    print("step time on one 60 s mission of the first cell (median / p99 ms): " + "; ".join(
        f"{n} {v['median_ms']:.3f} / {v['p99_ms']:.3f}" for n, v in steps.items()))
    out["full6"] = {"table": full6, "build": build, "seeds": list(seeds), "duration": duration, "cells": rows,
                    "step_ms": steps, "wall_s": time.perf_counter() - t0}


def full6_goals(f6) -> list:
    """Issue 15's goals for the full6 table (build figures from its manifest, C in every cell)."""
    b = f6["build"]
    rows = f6["cells"].values()
    shown = bool(rows) and all(np.isfinite(r[n]["C"]) for r in rows for n in ("full6", "kinematic3", "lqmpc"))
    best = {n: sum(r[n]["C"] <= r["lqmpc"]["C"] for r in rows) for n in ("full6", "full6_lqr_core")}
    return [
        ("full6 table converged (residual below the default tolerance) with >= 2 M points",
         bool(b["converged"]) and b["residual"] < b["converge_tol"] and b["grid_points"] >= 2_000_000,
         f"{b['grid_points']:,} points, residual {b['residual']:.2g} (tol {b['converge_tol']:g}), {b['steps']:,} steps"),
        ("full6 table built in <= 1 hour on the 2-core box, peak memory reported",
         b["value_wall_s"] <= 3600.0 and b["peak_rss_mb"] > 0,
         f"value solve {b['value_wall_s']:.0f} s (all runs), peak RSS {b['peak_rss_mb']:.0f} MB"),
        ("full6 closed-loop C beside kinematic3 and the LQ MPC in every Table 2.1 cell", shown,
         f"{len(f6['cells'])} cells, {len(f6['seeds'])} seeds; C <= LQ MPC in "
         f"{best['full6']} (plain) / {best['full6_lqr_core']} (LQR core) of {len(f6['cells'])} cells"),
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="1 seed, 4 cells (the refinement and value-read sections: the first 2), 30 s missions "
                         "(triangle + obstacle: all 150 s), no saturation mission and speed range "
                         "(tables of their own) (CI)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 10, quick 1)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes for the Table 2.1 cells")
    ap.add_argument("--table", default=str(ROOT / "tables" / "default"),
                    help="table folder, reused if valid, else built from the built-in default config "
                         "(default: tables/default)")
    ap.add_argument("--json", default=None, help="write every number here")
    ap.add_argument("--full6", default=None, metavar="PATH",
                    help="full6 table folder to compare (default: tables/full6 if it holds a table, not in "
                         "--quick; 'none': skip); never built here")
    ap.add_argument("--full6-only", action="store_true",
                    help="run only the full6 section (with the LQ MPC and the 3-state reach-set MPC beside it)")
    add_sweep_arguments(ap)
    args = ap.parse_args(argv)
    try:
        sweep = sweep_options(args)
    except ValueError as exc:
        ap.error(str(exc))
    seeds = list(range(args.seeds if args.seeds else (1 if args.quick else 10)))
    duration = QUICK_S if args.quick else None
    cells = table_cells(no_prediction=False)
    if args.quick:
        cells = [cells[0], Cell("none", (0.0, 0.1)), Cell("ideal", (0.0, 0.25)), Cell("delay", (0.1, 0.02))]
    full6 = full6_table(args.full6, args.quick)
    if args.full6_only and full6 is None:
        ap.error("--full6-only: needs a full6 table (--full6 PATH, or one in tables/full6)")
    table = get_table(args)
    if args.full6_only:
        return full6_main(full6, table, cells, seeds, args, duration, sweep)
    ctrls = controllers(table)  # the speed section's (plain table: any formation size)
    vtabs = get_value_tables(args)
    ctrls_fv = controllers(table, vtabs)  # cells: formation in the value
    ctrls_m = controllers(table, vtabs, los=True)  # missions: also the line-of-sight baseline
    # --quick leaves out the missions with tables of their own (saturation: three more tables to
    # build, 30 s of a 150 s CI run on the 2-core box; the full run has them)
    nl_names = [n for n, v in NONLINEAR_MISSIONS.items() if not (args.quick and v)]
    mission_tables = {n: ((_ensure(v[0]), tuple(_ensure(x) for x in v[1])) if v else (table, vtabs))
                      for n, v in NONLINEAR_MISSIONS.items() if n in nl_names}
    t0 = time.perf_counter()
    out = {"seeds": seeds, "duration": duration, "table": table, "cells": {}, "missions": {}, "speed": {},
           "section_wall_s": {}}
    lap = _Laps(out["section_wall_s"])

    # --- Table 2.1 cells, both controllers, same seeds ---------------------------------------
    # one sweep for both controllers (no barrier between them), longest runs first (issue 10)
    res = run_cells_many(ctrls_fv, cells, seeds, jobs=args.jobs, duration=duration, progress=False, **sweep)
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
        se = mean_and_se(np.subtract(b.metrics["C"].values, a.metrics["C"].values))[1]  # paired by seed
        wins.append((title, b.mean("C") <= a.mean("C"), b.mean("C"), a.mean("C"), se))
        out["cells"][label] = {"lqmpc": a.to_json(), "reachset": b.to_json(), "seed": seed_vals}
    lap("cells")

    # --- the finite candidate set vs a continuous refinement (issue 9 item 3) ------------------
    # --quick: the first two cells (CI time); full: the communicating cells without delay
    variant_cells = cells[:2] if args.quick else [c for c in cells if c.row == "ideal" or c.noise == (0, 0)]
    refine_section(table, vtabs, variant_cells, seeds, args.jobs, duration, res["reachset"], out)
    lap("refinement")

    value_read_section(table, vtabs, variant_cells, seeds, args.jobs, duration, res["reachset"], res["lqmpc"], out)
    lap("value_read")

    second_step_section(table, vtabs, variant_cells, seeds, args.jobs, duration, res["reachset"], res["lqmpc"], out)
    lap("second_step")

    # --- the rollout variant (docs/design.md 10.23): every cell (--quick: the first two) ------------
    rollout_section(table, vtabs, cells[:2] if args.quick else cells, seeds, args.jobs, duration, res["reachset"],
                    res["lqmpc"], args.quick, out)
    lap("rollout")

    # --- the other formation accounting (docs/design.md 10.27): both MPCs, edges at L -----------------
    formation_cost_section(table, vtabs, cells[:2] if args.quick else cells, seeds, args.jobs, duration,
                           res["reachset"], res["lqmpc"], out)
    lap("formation_cost")

    estimated_current_section(ctrls_fv, cells, seeds, args.jobs, duration, res, out, sweep)
    lap("estimated_current")

    # --- obstacle and dropouts -----------------------------------------------------------------
    print("\nmissions".ljust(24) + f"{'ctrl':>10}{'TM':>8}{'FM':>8}{'CM':>8}{'C':>10}{'coll':>6}{'min d':>7}"
          f"{'med ms':>8}{'p99 ms':>8}{'bytes':>7}")
    # one mission per (scenario, controller), on --jobs processes (issue 10: they ran one after the
    # other in this process; each record is the same, its step times are taken beside another run)
    mtasks = []
    for name in ("triangle_obstacle", "dropouts"):
        sc = load_scenario(scenario_path(name))
        if args.quick and name == "dropouts":
            sc = sc.with_(duration=QUICK_S)
        mtasks += [(name, cname, make, sc) for cname, make in ctrls_m.items()]
    recs = run_tasks(mission, [(run_key(name, controller_id(make), 0, sc), (make, sc)) for name, _, make, sc in mtasks],
                     args.jobs, cost=expected_run_s, **{k: v for k, v in sweep.items() if k != "log"})
    for (name, cname, _, _), r in zip(mtasks, recs):
        out["missions"].setdefault(name, {})[cname] = r
        print(f"{name:<23}{cname:>10}{r['TM']:>8.2f}{r['FM']:>8.2f}{r['CM']:>8.2f}{r['C']:>10.1f}"
              f"{r['collisions']:>6d}{min(r['min_obstacle_distance'], 99.0):>7.2f}{r['median_ms']:>8.3f}"
              f"{r['p99_ms']:>8.3f}{r['message_bytes']:>7d}")
    lap("obstacle_dropouts")

    if args.quick:  # three more tables to build (40 s of a 160 s CI run); tested in test_nonlinear_missions
        out["speed_range"] = {"skipped": "--quick"}
        print("\nspeed range: skipped in --quick (full run; tests/test_nonlinear_missions.py "
              "test_speed_family_serves_a_faster_mission covers the family)")
    else:
        speed_range_section(table, vtabs, seeds, args.quick, out, args.jobs, sweep)
    lap("speed_range")

    # --- missions where linearisation is poor (issue 9, docs/design.md sec. 10.2) ----------------
    # with the one step everywhere beside the default (its second step beyond 1 m; docs/design.md 10.13)
    nl = run_missions(lambda n: {**controllers(*mission_tables[n], los=True), "rs_1step": factory(
        "reachset", table=mission_tables[n][0], value_tables=mission_tables[n][1], second_step=0)},
                      nl_names, seeds, args.jobs, args.quick, sweep)
    print(f"\nnonlinear missions, mean over seeds {seeds[0]}..{seeds[-1]}; C = tracking + effort + formation")
    print(f"{'mission':<15}{'ctrl':>9}{'TM':>8}{'FM':>8}{'CM':>8}{'C':>10}{'C trk':>9}{'C eff':>8}{'C frm':>9}"
          f"{'med ms':>8}")
    for name, per in nl.items():
        out["missions"][name] = per
        for cname, r in per.items():
            print(f"{name:<15}{cname:>9}{r['TM']:>8.2f}{r['FM']:>8.2f}{r['CM']:>8.2f}{r['C']:>10.1f}"
                  f"{r['C_track']:>9.1f}{r['C_effort']:>8.1f}{r['C_form']:>9.1f}{r['median_ms']:>8.3f}")
    lap("nonlinear_missions")
    rollout_missions_section(mission_tables, nl_names, seeds, args.jobs, args.quick, nl, out, sweep)
    lap("rollout_missions")

    # --- step time and scaling (serial, so the two controllers meet the same machine load) ------
    speed_section(ctrls, args.quick, out)
    lap("speed")

    throughput_section(ctrls_m, args.quick, out)
    lap("throughput")

    # --- the full six-state table (issue 15 item 2), when one is available --------------------------
    if full6 is not None:
        full6_section(full6, table, cells, seeds, args.jobs, duration, out, sweep,
                      given={"lqmpc": res["lqmpc"], "kinematic3_fv": res["reachset"]})
        lap("full6")

    # --- goals -----------------------------------------------------------------------------------
    sp = out["speed"][2]
    rs_coll = sum(m["reachset"]["collisions"] for m in out["missions"].values())
    coll = sum(m[c]["collisions"] for m in out["missions"].values() for c in ("lqmpc", "reachset"))
    lost = [w for w in wins if not w[1]]
    cell_detail = f"{len(wins) - len(lost)}/{len(wins)} cells" + "".join(
        f"; {t}: RS {rs:.1f} vs LQ {lq:.1f} (paired diff SE {se:.1f})" for t, _, rs, lq, se in lost)
    ro = out["rollout"]
    cell_detail += (f"; with the rollout variant (docs/design.md 10.23, not the default): {ro['cells_at_or_below_lqmpc']}"
                    f"/{len(ro['cells'])} cells{' of the first two (--quick)' if args.quick else ''}"
                    f"; run beside the control loop (10.26, not the default): {ro['beside']['cells_at_or_below_lqmpc']}"
                    f"/{len(ro['cells'])}")
    fc = out["formation_cost"]["cells_at_or_below_lqmpc"]
    cell_detail += (f"; both MPCs with each planned edge at L instead of 2 L (formation_cost='once', 10.27): "
                    f"{fc['once']}/{len(out['formation_cost']['cells'])}, the rollout beside {fc['beside_once']}")
    ms = out["missions"]
    obs = [(n, ms[n]["reachset"]["C"], ms[n]["lqmpc"]["C"]) for n in ("triangle_obstacle", "dropouts")]
    goals = [
        ("reach-set C <= LQ MPC C in every Table 2.1 cell (mean over seeds)", not lost, cell_detail),
        ("reach-set C <= LQ MPC C on triangle + obstacle and dropouts", all(r <= q for _, r, q in obs),
         "; ".join(f"{n}: RS {r:.1f} vs LQ {q:.1f}" for n, r, q in obs)),
        ("reach-set C at least 10 % below LQ MPC in each new nonlinear mission",
         all(nl[n]["reachset"]["C"] <= 0.9 * nl[n]["lqmpc"]["C"] for n in nl),
         "; ".join(f"{n}: RS {nl[n]['reachset']['C']:.1f} vs LQ {nl[n]['lqmpc']['C']:.1f} "
                   f"({100 * (nl[n]['reachset']['C'] / nl[n]['lqmpc']['C'] - 1):+.1f} %)" for n in nl)
         + "; with the rollout variant (docs/design.md 10.23, not the default): " + ", ".join(
             f"{n} {w['pct_lqmpc']:+.1f} %" for n, w in out["rollout_missions"]["missions"].items())
         + "; beside the control loop (10.26): " + ", ".join(
             f"{n} {w['beside']['pct_lqmpc']:+.1f} %" for n, w in out["rollout_missions"]["missions"].items())),
        ("reach-set C <= line-of-sight C in every mission (LOS runs that collide are not comparable: listed)",
         all(m["reachset"]["C"] <= m["los"]["C"] for m in ms.values() if not m["los"]["collisions"]),
         "; ".join(f"{n}: RS {m['reachset']['C']:.1f} vs LOS {m['los']['C']:.1f}" if not m["los"]["collisions"]
                   else f"{n}: LOS ignores obstacles ({m['los']['collisions']} collision steps), left out"
                   for n, m in ms.items())),
        ("reach-set step median <= 0.1 x LQ MPC", sp["ratio_median"] <= 0.1, f"ratio {sp['ratio_median']:.3f} (n=2)"),
        ("reach-set step p99 <= 1 ms per vehicle", sp["reachset"]["p99_ms"] <= 1.0,
         f"{sp['reachset']['p99_ms']:.3f} ms (n=2)"),
        ("zero collisions (reach-set)", rs_coll == 0, f"{rs_coll} reach-set, {coll} both"),
    ]
    goals += speed_goals(out, load_scenario(scenario_path("side_by_side")).mpc.T, time.perf_counter() - t0, args.quick)
    goals += throughput_goals(out)
    if "full6" in out:
        goals += full6_goals(out["full6"])
    out["goals"] = [{"goal": g, "met": bool(ok), "detail": d} for g, ok, d in goals]
    print("\ngoals")
    for g, ok, d in goals:
        print(f"  [{'met' if ok else 'NOT met'}] {g}: {d}")
    finite = all(v[c]["finite"] for v in out["cells"].values() for c in ("lqmpc", "reachset")) and all(
        m[c]["finite"] for m in nl.values() for c in m) and all(
        w["finite"] for w in out["rollout_missions"]["missions"].values())
    out["all_finite"] = finite
    out["wall_s"] = time.perf_counter() - t0
    print(f"\nall runs finite: {finite}; wall {out['wall_s']:.1f} s (" + ", ".join(
        f"{k} {v:.1f}" for k, v in out["section_wall_s"].items()) + ")")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0 if finite else 1


def full6_main(full6, table, cells, seeds, args, duration, sweep):
    """``--full6-only``: the full6 section alone (its goals; the JSON holds the same ``full6`` key)."""
    t0 = time.perf_counter()
    out = {"seeds": seeds, "duration": duration, "table": table}
    full6_section(full6, table, cells, seeds, args.jobs, duration, out, sweep)
    goals = full6_goals(out["full6"])
    out["goals"] = [{"goal": g, "met": bool(ok), "detail": d} for g, ok, d in goals]
    print("\ngoals")
    for g, ok, d in goals:
        print(f"  [{'met' if ok else 'NOT met'}] {g}: {d}")
    out["all_finite"] = all(np.isfinite(r[n]["C"]) for r in out["full6"]["cells"].values() for n in r)
    out["wall_s"] = time.perf_counter() - t0
    print(f"\nwall {out['wall_s']:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0 if out["all_finite"] else 1


if __name__ == "__main__":
    sys.exit(main())
