"""How close the LQ MPC is to the optimum of its own problem (issue 9; docs/design.md 10.10).

The LQ MPC of seed sec. 2.3 linearises (2.1) once per step, along a nominal trajectory, and solves
one QP. Whether that single linearisation or its plan's knowledge of the input box is what the
reach-set MPC would have to beat is measured here, beside it, on the same seeds (so the same noise,
channel and position-fix realisations, paired):

* ``lqmpc_sqp3``: three linearise-solve passes per step (``LQMPC(sqp_iterations=3)``: each pass
  re-linearises (2.4) about the plan the one before returned), i.e. the LQ MPC moved to (near) the
  optimum of the nonlinear MPC problem over the same horizon and cost;
* ``lqmpc_future_unboxed``: the LQ MPC with its input box on the first planned input only (the
  applied input is still inside the box; the plan's later inputs are free): the look-ahead the
  reach-set MPC's unconstrained linear-regime core (docs/design.md 7.2) lacks;
* ``lqmpc_u2``: the LQ MPC with its soft surge-speed bound (2.6) at 2.0 m/s instead of 1.6 m/s
  (the LAUV's documented top speed, shared/reference/vehicle_and_channel.md; the model's
  thrust-limited steady speed is 1.79 m/s): the bound is the reference speed of the saturation
  mission, so it forbids catching up there.

Cases: the Table 2.1 cells with communication (the noise-free one, ideal and 0.1 s delay x the
three noise levels; 10 seeds, 200 s) and the missions (large_error, survey_sharp, formation5,
saturation: 10 seeds; dropouts and triangle + obstacle: seed 0), at their full lengths. Prints C per case and
controller and the seed-paired difference from the LQ MPC (mean +- standard error).

    python benchmarks/lq_optimality.py [--quick] [--seeds 10] [--jobs 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.lqmpc.controller import LQMPC  # noqa: E402
from reachmpc.mission.scenario import load_scenario, scenario_path  # noqa: E402
from reachmpc.sim.experiments import mean_and_se, run_cells_many, run_tasks, table_cells  # noqa: E402
from reachmpc.sim.metrics import metrics  # noqa: E402
from reachmpc.sim.simulate import simulate  # noqa: E402

MISSIONS = ("large_error", "survey_sharp", "formation5", "saturation", "dropouts", "triangle_obstacle")
#: missions run on seed 0 only (as compare_controllers.py runs them)
SEED0_MISSIONS = ("dropouts", "triangle_obstacle")


class FutureUnboxedLQMPC(LQMPC):
    """The LQ MPC with the input box on each vehicle's first planned input only: the bounds of
    inputs 2..N_p of its QP are lifted (+-1e4) after :meth:`LQMPC._vectors` builds them. The input
    applied is the first one, still inside the box, so only the plan's look-ahead changes."""

    name = "lqmpc_future_unboxed"

    def _vectors(self, t, m, xbar, tau_nom):
        q, lo, hi, nrm = super()._vectors(t, m, xbar, tau_nom)
        later = self.U[:, 1:]
        lo[later], hi[later] = -1e4, 1e4
        return q, lo, hi, nrm


class FutureUnboxed:
    """Picklable factory of :class:`FutureUnboxedLQMPC` (one per vehicle)."""

    name = "lqmpc_future_unboxed"

    def __call__(self, scenario):
        return [FutureUnboxedLQMPC() for _ in range(scenario.n)]


def makers() -> dict:
    return {"lqmpc": factory("lqmpc"), "lqmpc_sqp3": factory("lqmpc", sqp_iterations=3),
            "lqmpc_future_unboxed": FutureUnboxed(), "lqmpc_u2": factory("lqmpc", u_bounds=(0.0, 2.0))}


def _mission_c(make, sc, seed):
    return metrics(simulate(sc, make(sc), seed=seed))["C"]


def paired(a, b) -> dict:
    """``b - a`` per seed: mean, standard error (NaN for one seed), relative mean."""
    mean, se = mean_and_se(np.subtract(b, a))
    return {"mean": mean, "se": se, "pct": 100.0 * mean / float(np.mean(a))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 cells and saturation, 1 seed, 30 s (CI)")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..n-1 (default 10)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--json", default=None, help="write every number here")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.jobs < 1:
        ap.error("--seeds and --jobs must be >= 1")
    t0 = time.perf_counter()
    seeds = [0] if args.quick else list(range(args.seeds))
    duration = 30.0 if args.quick else None
    cells = [c for c in table_cells(no_prediction=False) if c.row != "none"]
    missions = ("saturation",) if args.quick else MISSIONS
    if args.quick:
        cells = cells[:2]
    mk = makers()
    res = run_cells_many(mk, cells, seeds, jobs=args.jobs, duration=duration, progress=False)
    rows = {}
    for c in cells:
        vals = {n: res[n][c.label].metrics["C"].values for n in mk}
        rows[c.label] = vals
    tasks, index = [], []
    for name in missions:
        sc = load_scenario(scenario_path(name))
        if duration:
            sc = sc.with_(duration=min(sc.duration, duration))
        ss = [0] if name in SEED0_MISSIONS else seeds
        for n, make in mk.items():
            for s in ss:
                tasks.append(({"mission": name, "controller": n, "seed": s}, (make, sc, s)))
                index.append((name, n))
    Cs = run_tasks(_mission_c, tasks, args.jobs)
    for (name, n), C in zip(index, Cs):
        rows.setdefault(name, {}).setdefault(n, []).append(float(C))
    out = {"seeds": seeds, "duration_s": duration, "cases": {}}
    names = list(mk)
    print(f"C (2.3), mean over seeds; change from the LQ MPC, paired by seed (mean +- SE, %)")
    print(f"{'case':<28}{'lqmpc':>11}" + "".join(f"{n:>36}" for n in names[1:]))
    for case, vals in rows.items():
        rec = {n: {"C": float(np.mean(v)), "C_values": list(map(float, v))} for n, v in vals.items()}
        line = f"{case:<28}{rec['lqmpc']['C']:>11.2f}"
        for n in names[1:]:
            rec[n]["vs_lqmpc"] = p = paired(vals["lqmpc"], vals[n])
            se = "" if math.isnan(p["se"]) else f" +- {p['se']:.2f}"
            line += f"{rec[n]['C']:>11.2f} ({p['mean']:+.2f}{se}, {p['pct']:+.2f} %)".rjust(36)
        out["cases"][case] = rec
        print(line)
    return finish(out, all(math.isfinite(c) for r in rows.values() for v in r.values() for c in v), t0, args.json)


def finish(out, finite, t0, path) -> int:
    """Record ``all_finite`` and the wall time in ``out``, print them, write ``out`` to ``path``
    (JSON) when given; the exit code (1 when any C was not finite)."""
    out["all_finite"], out["wall_s"] = bool(finite), time.perf_counter() - t0
    print(f"all finite: {out['all_finite']}; wall {out['wall_s']:.1f} s")
    if path:
        Path(path).write_text(json.dumps(out, indent=1))
        print(f"wrote {path}")
    return 0 if out["all_finite"] else 1


if __name__ == "__main__":
    sys.exit(main())
