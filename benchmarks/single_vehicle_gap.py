"""Where the reach-set MPC loses to the LQ MPC without any formation (issue 9; docs/design.md 10.9).

One vehicle on the side-by-side mission's slot (5 m off the path), no noise, started 0-3 m off its
slot on a straight line and on the seed's sine; and on its slot on the line under a steady water
current of 0.1 m/s north and east that neither controller models (the biased cells' noise mean
without its variance: where the biased cells' gap comes from, docs/design.md 10.11). Beside the LQ
MPC and the shipped reach-set MPC:

* ``reachset_refined``: the reach-set step with its chosen input refined continuously
  (``refine_iters=2``; the shipped candidates are constant over the step, so the refinement is
  one constant input), i.e. what the finite candidate set costs;
* ``reachset_interpolated``: ``interpolate=True``, the argmin moved to the vertex of the parabolas
  through its grid neighbours' costs (no extra evaluation);
* ``reachset_no_turn_sway``: ``turn_sway=False``, the slots' reference with ``v = 0``;
* ``slot_lqr``: the exact discrete LQR of the six-state model (2.1) linearised about the slot's
  motion, over the LQ MPC's horizon and weights, continuous input clipped to the box: the LQ
  MPC's problem without its re-linearisation along its own plan and without its constraints;
* ``lqmpc_sqp3``: the LQ MPC with three linearise-solve passes per step (``sqp_iterations=3``,
  sequential QP: each pass re-linearises (2.4) about the plan the one before returned), i.e. near
  the optimum of the nonlinear MPC problem over the same horizon: how much the LQ MPC's single
  linearisation costs it;
* ``lqmpc_future_unboxed``: the LQ MPC with its input box on the first planned input only (the
  later ones free): whether its plan's knowledge of the future fin and thrust limits is what the
  reach-set MPC's unconstrained linear-regime core lacks (``benchmarks/lq_optimality.py`` runs
  both LQ MPC variants on the Table 2.1 cells and the missions; docs/design.md 10.10);
* ``reachset_two_segments`` (full run only): the reach-set MPC on the candidate family before
  session 8 (2 piecewise-constant segments per step, 812 candidates), built into
  ``tables/default_2seg`` (about 10 s).

Prints C (2.3) per case and controller and its excess over the LQ MPC.

    python benchmarks/single_vehicle_gap.py [--quick] [--duration S] [--json out.json]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reachmpc.control.interface import Controller, Decision  # noqa: E402
from reachmpc.control.lowlevel import PlanTracker  # noqa: E402
from reachmpc.control.registry import factory  # noqa: E402
from reachmpc.mission.paths import sample_index  # noqa: E402
from reachmpc.mission.scenario import FormationSection, ReferenceSection, load_scenario, scenario_path  # noqa: E402
from reachmpc.reachset import lqr_core  # noqa: E402
from reachmpc.reachset.precompute import ensure_table, load_config  # noqa: E402
from reachmpc.reachset.tables import load_table  # noqa: E402
from reachmpc.sim.metrics import metrics  # noqa: E402
from reachmpc.sim.simulate import simulate  # noqa: E402
from reachmpc.vehicle.discretize import zoh  # noqa: E402
from reachmpc.vehicle.frames import to_slot  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lq_optimality import FutureUnboxed, finish  # noqa: E402  (the LQ MPC boxed on its first input only)

#: m/s: the biased Table 2.1 cells' noise mean (0.1), as a steady current with no variance
CURRENT = 0.1
#: (label, reference kind, initial cross-track offset (m), steady current (m/s, north and east), whether
#: the controllers know it (the scenario's ``current``) or not (the noise's mean))
CASES = (("line, 1 m off", "line", 1.0, 0.0, False), ("line, 3 m off", "line", 3.0, 0.0, False),
         ("sine, 1 m off", "sine", 1.0, 0.0, False), ("sine, 3 m off", "sine", 3.0, 0.0, False),
         ("sine, on the slot", "sine", 0.0, 0.0, False), ("line, unseen current", "line", 0.0, CURRENT, False),
         ("line, known current", "line", 0.0, CURRENT, True))
QUICK_CASES = (CASES[0], CASES[3], CASES[5], CASES[6])
#: the candidate family before session 8 (precompute/default.toml then): two segments of the 5 x 5
#: box grid plus 21 x 9 constant fine offsets
TWO_SEGMENTS = {"reach.segments": 2, "reach.levels": 5,
                "reach.fine_tau_r": [-1.2, -0.6, -0.3, -0.1, 0.0, 0.1, 0.3, 0.6, 1.2]}


class SlotLQR(Controller):
    """The exact discrete LQR about the slot: ``tau = clip(tau_ref - K x)``, ``x`` the slot-frame
    error ``(e_along, e_cross, e_psi, u - u_s, v - v_s, r - r_s)`` and ``K`` the first gain of the
    finite-horizon Riccati recursion of the ZOH model (2.4) of (2.1) linearised about the slot's
    motion at ``t + T`` (:func:`reachmpc.reachset.lqr_core.slot_model`), with the LQ MPC's stage
    cost ``e'Q e + dtau' R dtau`` over ``N_p`` steps. Same lower layer as the MPCs."""

    name = "slot_lqr"

    def __init__(self, spec):
        self.spec = spec
        self._gains = {}

    def reset(self, setup):
        super().reset(setup)
        sc = setup.scenario
        self.T, self.N = sc.mpc.T, sc.mpc.horizon
        self.ref_times, self.x_ref, self.tau_ref = sc.sampled_reference
        self.low = PlanTracker(setup.params, sc.dt, self.T, sc.cost.R, current=sc.current)

    def _gain(self, U, omega):
        key = lqr_core.slot_motion(self.spec, U, omega)
        K = self._gains.get(key)
        if K is None:
            six, A, B = lqr_core.slot_model(self.spec, *key)
            d = zoh(A, B, np.zeros(6), self.T)
            # the first gain with N periods to go (the LQ MPC's horizon)
            K = self._gains[key] = lqr_core.discrete_recursion(d.Phi, d.Psi, lqr_core.state_weight(six),
                                                               np.diag(six.R), self.N)[0][-1]
        return K

    def step(self, t, state, inbox, obstacles=()):
        i, p = self.setup.index, self.setup.params
        k = sample_index(t, self.T)
        s0, s1 = self.x_ref[k, i], self.x_ref[k + 1, i]
        e = to_slot(state[None], s0)[0]
        # a known water current: about the crab that holds the slot (heading offset psi_c, water
        # speed u_eq, its trim thrust), as the reach-set MPC's read (ReachSetController._current_shift)
        c = np.asarray(self.setup.scenario.current, float)
        da, dc = math.cos(s0[2]) * c[0] + math.sin(s0[2]) * c[1], -math.sin(s0[2]) * c[0] + math.cos(s0[2]) * c[1]
        psi_c, u_eq = math.atan2(-dc, s0[3] - da), math.hypot(s0[3] - da, dc)
        x = np.array([e[0], e[1], e[2] - psi_c, state[3] - u_eq, state[4] - s0[4], state[5] - s0[5]])
        ff = self.tau_ref[k, i] + np.array([p.trim_thrust(u_eq) - p.trim_thrust(s0[3]), 0.0])
        tau = np.clip(ff - self._gain(s1[3], s1[5]) @ x, p.tau_lb, p.tau_ub)
        self.low.plan(t, state, tau[None])
        return Decision(tau=tau)

    def inner(self, t, state, tau):
        return self.low.command(t, state)


def scenario(kind, offset, duration, current=0.0, known=False):
    """The pair's vehicle 0 alone on its slot; ``current`` (m/s, north and east): with ``known``
    the scenario's water current, which both controllers' models carry; without, the noise's mean
    with zero variance, i.e. a steady water current that no controller models (the Table 2.1
    cells' noise enters as a random current, docs/design.md sec. 4)."""
    base = load_scenario(scenario_path("side_by_side"))
    c = float(current)
    return base.with_(formation=FormationSection(offsets=((0.0, -5.0),), edges=()), duration=float(duration),
                      reference=ReferenceSection(kind=kind, speed=base.reference.speed) if kind == "line"
                      else base.reference, initial_error=(0.0, float(offset), 0.0),
                      noise=replace(base.noise, mean=0.0 if known else c, variance=0.0),
                      current=(c, c) if known else (0.0, 0.0))


def controllers(table, two_seg=None):
    spec = load_table(table).spec
    out = {"lqmpc": factory("lqmpc"), "lqmpc_sqp3": factory("lqmpc", sqp_iterations=3),
           "lqmpc_future_unboxed": FutureUnboxed(),
           "reachset": factory("reachset", table=table),
           "reachset_refined": factory("reachset", table=table, refine_iters=2),
           "reachset_interpolated": factory("reachset", table=table, interpolate=True),
           "reachset_no_turn_sway": factory("reachset", table=table, turn_sway=False),
           "slot_lqr": lambda sc: [SlotLQR(spec) for _ in range(sc.n)]}
    if two_seg is not None:
        out["reachset_two_segments"] = factory("reachset", table=two_seg)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="4 cases (line 1 m, sine 3 m, the two currents), 20 s, no two-segment table (CI)")
    ap.add_argument("--duration", type=float, default=None, help="mission length, s (default 60, quick 20)")
    ap.add_argument("--table", default=str(ROOT / "tables" / "default"), help="the shipped default table (built when missing)")
    ap.add_argument("--json", default=None, help="write every number here")
    args = ap.parse_args(argv)
    if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 1.0):
        ap.error(f"--duration: a mission length in seconds > 1, got {args.duration}")
    duration = args.duration or (20.0 if args.quick else 60.0)
    t0 = time.perf_counter()
    table, _ = ensure_table(load_config(None), args.table, progress=False, log=lambda *a: None)
    two = None
    if not args.quick:
        two, _ = ensure_table(load_config(None, TWO_SEGMENTS), ROOT / "tables" / "default_2seg", progress=False,
                              log=lambda *a: None)
    ctrls = controllers(str(table), None if two is None else str(two))
    cases = QUICK_CASES if args.quick else CASES
    out = {"duration_s": duration, "table": str(table), "cases": {}}
    names = list(ctrls)
    print(f"one vehicle, no noise (the last cases: a steady current of {CURRENT:g} m/s north and east, unseen / known), "
          f"{duration:g} s, seed 0: C (2.3), and its excess over the LQ MPC")
    print(f"{'case':<20}" + "".join(f"{n:>24}" for n in names))
    for label, kind, off, cur, known in cases:
        sc = scenario(kind, off, duration, cur, known)
        row = {}
        for n, make in ctrls.items():
            res = simulate(sc, make(sc), seed=0)
            row[n] = metrics(res)["C"]
        out["cases"][label] = {n: {"C": c, "excess_pct": 100.0 * (c / row["lqmpc"] - 1.0)} for n, c in row.items()}
        print(f"{label:<20}" + "".join(f"{row[n]:>14.3f} ({100.0 * (row[n] / row['lqmpc'] - 1.0):+5.1f} %)"
                                       for n in names))
    return finish(out, all(np.isfinite(v["C"]) for r in out["cases"].values() for v in r.values()), t0, args.json)


if __name__ == "__main__":
    sys.exit(main())
