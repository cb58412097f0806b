"""Why prediction does or does not lower C under the 0.1 s delay (Table 2.1, conclusion 3b; issue 11).

The LQ MPC on the side-by-side pair (``reachmpc/data/side_by_side.toml``, its default
interpretation) at one noise level, paired by seed, in five cells: instant communication, and the
0.1 s delay with the neighbour prediction and the own-fix prediction each on or off (Table 2.1's
"no prediction" row turns both off). Per cell: C, TM, FM, CM and their seed-paired difference
from the delay-with-prediction cell (mean +- standard error); how far the neighbour estimate the
LQ MPC starts its QP from lies from the true neighbour and from the neighbour's own navigation
estimate (RMS, and its mean along-track component: negative = seen behind); the vehicles' mean
along- and cross-track offset from their slots (true state, after the first 10 s); the RMS own
navigation error.

    python benchmarks/delay_prediction.py [--quick] [--noise 0.1,0.02] [--seeds 10] [--duration S]
        [--jobs 2] [--json out.json]

Goals: the prediction is closer to the true neighbour than the stale data (at least 3x, RMS);
prediction lowers C under delay (3b at this noise level), with the paired difference.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.mission.scenario import load_scenario, scenario_path  # noqa: E402
from reachmpc.sim.experiments import Cell, mean_and_se, run_tasks  # noqa: E402
from reachmpc.sim.metrics import metrics  # noqa: E402
from reachmpc.sim.simulate import simulate  # noqa: E402

#: (label, channel mode, neighbour prediction, own-fix prediction)
CELLS = (("instant communication", "ideal", True, True),
         ("delay, both predicted (Table 2.1 'prediction')", "delay", True, True),
         ("delay, neither (Table 2.1 'no prediction')", "delay", False, False),
         ("delay, neighbour predicted, own fix stale", "delay", True, False),
         ("delay, neighbour stale, own fix predicted", "delay", False, True))
REF = 1  # the cell the paired differences are taken from
SETTLE_S = 10.0  # s: offsets averaged after the initial 3 m offset has decayed


def scenario(mode, nb, nav, noise, duration):
    sc = Cell(mode, noise).scenario(load_scenario(scenario_path("side_by_side")), duration)
    return sc.with_(channel=replace(sc.channel, predict=nb), navigation=replace(sc.navigation, predict=nav))


def one_run(mode, nb, nav, noise, duration, seed) -> dict:
    """One closed loop, with what each controller was told (its own estimate) recorded."""
    sc = scenario(mode, nb, nav, noise, duration)
    ctrls = factory("lqmpc")(sc)
    told = {i: [] for i in range(sc.n)}
    for i, c in enumerate(ctrls):
        def step(t, state, inbox, obstacles=(), _step=c.step, _i=i):
            told[_i].append(np.array(state, float))
            return _step(t, state, inbox, obstacles)
        c.step = step  # the instance's own step, wrapped: decide() still validates first
    res = simulate(sc, ctrls, seed=seed)
    S = sc.substeps
    xh = np.array([told[i] for i in range(sc.n)]).transpose(1, 0, 2)  # (M, n, 6) estimates
    M = xh.shape[0]
    xt, xr = res.x[: M * S : S], res.x_ref[: M * S : S]
    e_true, e_hat, along = [], [], []
    for m in range(1, M):
        for i in range(sc.n):
            for j, est in res.infos[m][i]["neighbour_estimates"].items():
                d = est[:2] - xt[m, j, :2]
                e_true.append(d @ d)
                e_hat.append(np.sum((est[:2] - xh[m, j, :2]) ** 2))
                along.append(d[0] * np.cos(xt[m, j, 2]) + d[1] * np.sin(xt[m, j, 2]))
    k0 = int(round(SETTLE_S / sc.mpc.T))
    d = xt[k0:, :, :2] - xr[k0:, :, :2]
    c, s = np.cos(xr[k0:, :, 2]), np.sin(xr[k0:, :, 2])
    return {"seed": int(seed), **{k: float(v) for k, v in metrics(res).items()},
            "nb_err_true_m": float(np.sqrt(np.mean(e_true))), "nb_err_own_estimate_m": float(np.sqrt(np.mean(e_hat))),
            "nb_along_m": float(np.mean(along)),
            "along_offset_m": float(np.mean(d[..., 0] * c + d[..., 1] * s)),
            "cross_offset_m": float(np.mean(-d[..., 0] * s + d[..., 1] * c)),
            "nav_rms_m": float(res.navigation["rms_error_m"])}


KEYS = ("C", "TM", "FM", "CM", "nb_err_true_m", "nb_err_own_estimate_m", "nb_along_m", "along_offset_m",
        "cross_offset_m", "nav_rms_m")


def paired(a, b):
    return mean_and_se(np.subtract(a, b))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, 60 s missions")
    ap.add_argument("--noise", default="0.1,0.02", help="mean,variance (default 0.1,0.02)")
    ap.add_argument("--seeds", type=int, default=None, help="default 10 (quick 2)")
    ap.add_argument("--duration", type=float, default=None, help="s (default 200; quick 60)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    try:
        noise = tuple(float(v) for v in args.noise.split(","))
        if len(noise) != 2 or noise[1] < 0:
            raise ValueError
    except ValueError:
        ap.error(f"--noise: write mean,variance with variance >= 0, e.g. 0.1,0.02 (got {args.noise!r})")
    n_seeds = args.seeds or (2 if args.quick else 10)
    duration = args.duration or (60.0 if args.quick else 200.0)
    if n_seeds < 1 or args.jobs < 1 or not duration > 0:
        ap.error("--seeds and --jobs must be >= 1, --duration > 0")
    t0 = time.perf_counter()
    tasks = [(None, (mode, nb, nav, noise, duration, s)) for _, mode, nb, nav in CELLS for s in range(n_seeds)]
    recs = run_tasks(one_run, tasks, jobs=args.jobs)
    per = [recs[k * n_seeds:(k + 1) * n_seeds] for k in range(len(CELLS))]
    ref = per[REF]
    print(f"LQ MPC, side by side, noise (mean, variance) = {noise}, {n_seeds} seeds, {duration:g} s; "
          f"paired differences from '{CELLS[REF][0]}'")
    print(f"{'cell':48}{'C':>8}{'dC +- SE':>16}{'TM':>7}{'FM':>7}{'CM':>7}{'nb err':>8}{'vs est':>8}"
          f"{'nb along':>9}{'along':>7}{'cross':>7}{'nav':>7}")
    out = []
    for (lab, mode, nb, nav), rs in zip(CELLS, per):
        mean = {k: float(np.mean([r[k] for r in rs])) for k in KEYS}
        dC, se = paired([r["C"] for r in rs], [r["C"] for r in ref])
        out.append({"cell": lab, "mode": mode, "neighbour_predict": nb, "fix_predict": nav, "mean": mean,
                    "paired_dC": dC, "paired_se": se, "runs": rs})
        print(f"{lab:48}{mean['C']:>8.1f}{f'{dC:+.1f} +- {se:.1f}':>16}{mean['TM']:>7.2f}{mean['FM']:>7.2f}"
              f"{mean['CM']:>7.2f}{mean['nb_err_true_m']:>8.3f}{mean['nb_err_own_estimate_m']:>8.3f}"
              f"{mean['nb_along_m']:>+9.3f}{mean['along_offset_m']:>+7.3f}{mean['cross_offset_m']:>+7.3f}"
              f"{mean['nav_rms_m']:>7.3f}")
    print("columns: neighbour estimate's RMS error against the true neighbour ('nb err') and against the "
          "neighbour's own navigation estimate ('vs est'), its mean along-track error ('nb along', - = behind), "
          "the vehicles' mean along/cross-track offset from their slots, RMS own navigation error; m")
    pred, nopred, ideal = out[1], out[2], out[0]
    e_p, e_s = pred["mean"]["nb_err_true_m"], out[4]["mean"]["nb_err_true_m"]
    goals = [{"goal": "the neighbour prediction is at least 3x closer to the true neighbour than the stale data (RMS)",
              "met": bool(3 * e_p <= e_s), "detail": f"{e_p:.3f} m predicted, {e_s:.3f} m stale"},
             {"goal": "prediction lowers C under delay (conclusion 3b at this noise level)",
              "met": bool(nopred["paired_dC"] > 0),
              "detail": f"C(no prediction) - C(prediction) = {nopred['paired_dC']:+.1f} +- {nopred['paired_se']:.1f} "
                        f"(paired SE, {n_seeds} seeds); C(instant communication) = {ideal['mean']['C']:.1f}"}]
    print("goals")
    for g in goals:
        print(f"  [{'met' if g['met'] else 'NOT met'}] {g['goal']}: {g['detail']}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(args.json).with_name(Path(args.json).name + ".tmp")
        tmp.write_text(json.dumps({"quick": args.quick, "noise": list(noise), "seeds": n_seeds,
                                   "duration": duration, "cells": out, "goals": goals}, indent=2))
        tmp.replace(args.json)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
