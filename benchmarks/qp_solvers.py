"""The LQ MPC's QP solved by OSQP (sparse) and by DAQP, ProxQP and PIQP (condensed), side by side
(issue 10 item 1: the LQ MPC at its real cost; docs/lqmpc.md "Solver choice").

The LQ MPC's QP (2.3)-(2.6) has 440 variables and rows in its sparse form for a pair at
``N_p = 20`` (states, inputs and slacks; a new constraint matrix every step, the re-linearised
``Phi_k, Psi_k`` of 2.4), 80 in its condensed form over the inputs
(:mod:`reachmpc.lqmpc.condensed`). This benchmark captures the QPs of vehicle 0 at every step of
three missions, run by the LQ MPC with OSQP (``LQMPC(solver="osqp")``, the sparse QP in hand), and
solves each again:

* ``osqp (in loop)``: what that LQ MPC spent on it inside its step: the QP data written, OSQP's
  matrix update (``t_update_ms``) and the solve call (``t_solve_ms``), warm-started, to 1e-4;
* ``daqp (LQ MPC)``: the default LQ MPC's path (:class:`reachmpc.lqmpc.condensed.CondensedQP`):
  condensing, DAQP on the input box plus the soft rows added lazily; its working set carried
  from QP to QP as in the controller. Exact: its inputs are compared with a tight reference
  (OSQP at 1e-9, polished, on the sparse QP) on every QP;
* ``daqp``, ``proxqp``, ``piqp`` (box only): the condensed QP with the input box alone, built by
  :func:`reachmpc.lqmpc.condensed.condense` (its time added to each), each solver at tight
  tolerance with its workspace updated per QP. Where the box-only optimum violates a soft row
  (velocity box, obstacle half-plane; ``soft rows bind``) it is not the full QP's optimum and
  its time is a lower bound; the accuracy column covers the other QPs.

Peers that are not installed are skipped with a note (``pip install ".[bench]"``).

The ``closed loop`` section then flies whole missions with the LQ MPC under each ``solver``
option (``osqp``, ``auto``, the default, and ``daqp`` where auto mixes the two): the same
scenario and seed, C of (2.3), the largest position difference from the OSQP run and the
per-vehicle step time; the three missions above (the sine also without noise), the triangle +
obstacle and the thrust saturation mission (docs/lqmpc.md, "In the closed loop").

    python benchmarks/qp_solvers.py [--quick] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from reachmpc.lqmpc.condensed import condense  # noqa: E402
from reachmpc.lqmpc.controller import LQMPC  # noqa: E402
from reachmpc.mission.scenario import load_scenario, scenario_path  # noqa: E402
from reachmpc.sim.experiments import Cell  # noqa: E402
from reachmpc.sim.simulate import simulate  # noqa: E402

#: what the condensed problems are solved to (each peer's own tolerance settings)
TIGHT = 1e-9


class CapturingLQMPC(LQMPC):
    """The LQ MPC with OSQP on the sparse QP, recording vehicle 0's QP after every solve (its data,
    OSQP's solution and the step's own QP timings); the control law is that LQ MPC's."""

    name = "lqmpc_capture"

    def __init__(self, **kw):
        super().__init__(**{"solver": "osqp", **kw})

    def reset(self, setup):
        super().reset(setup)
        self.captured = [] if setup.index == 0 else None

    def _solve(self, t, m, x0, tau_shift):
        fallback, info = super()._solve(t, m, x0, tau_shift)
        if self.captured is not None and fallback is None:
            P, q, A, l, u, z = self.qp.data()
            self.captured.append({"P": P, "q": q, "A": A, "l": l, "u": u, "z": z,
                                  "t_loop_ms": info["t_update_ms"] + info["t_solve_ms"],
                                  "iters": info["iters"]})
        return fallback, info


def missions(quick: bool) -> dict:
    """The three missions whose QPs are captured: the seed's sine (Table 2.1's pair, noise (0,
    0.25), communicating), the speed section's straight line, and that line with an obstacle in
    view from t = 0 (``compare_controllers.speed_scenario``)."""
    from compare_controllers import speed_scenario

    dur = 15.0 if quick else 60.0
    sine = Cell("ideal", (0.0, 0.25)).scenario(load_scenario(scenario_path("side_by_side")), dur)
    return {"sine (0, 0.25)": sine, "line": speed_scenario(2, dur), "line + obstacle": speed_scenario(2, dur, obstacle=True)}


def closed_loop_missions(quick: bool) -> dict:
    """The closed-loop section's missions: the sine with and without noise (Table 2.1's pair),
    the speed section's line with and without the obstacle, triangle + obstacle (three blocks per
    vehicle: ``solver="auto"`` mixes OSQP and DAQP there) and the saturation mission."""
    from compare_controllers import speed_scenario

    base = load_scenario(scenario_path("side_by_side"))
    long, short = (20.0, 15.0) if quick else (100.0, 40.0)
    tri = load_scenario(scenario_path("triangle_obstacle"))
    return {"sine (0, 0.25)": Cell("ideal", (0.0, 0.25)).scenario(base, long),
            "sine, no noise": Cell("ideal", (0.0, 0.0)).scenario(base, long),
            "line": speed_scenario(2, short), "line + obstacle": speed_scenario(2, short, obstacle=True),
            "triangle + obstacle": tri.with_(duration=60.0) if quick else tri,
            "saturation": load_scenario(scenario_path("saturation")).with_(duration=short if quick else 60.0)}


def closed_loop(sc, seed: int = 1) -> dict:
    """One mission flown by the LQ MPC under each ``solver`` option: C, the QP solvers used, step
    times (ms, every step but the first) and the largest position difference from OSQP's run."""
    from reachmpc.sim.metrics import metrics

    out, xs = {}, {}
    for solver in ("osqp", "auto", "daqp") if sc.n > 2 else ("osqp", "auto"):
        res = simulate(sc, [LQMPC(solver=solver) for _ in range(sc.n)], seed=seed)
        st = res.step_times[1:].ravel() * 1e3
        out[solver] = {"C": float(metrics(res)["C"]), **_stats(st),
                       "qp_solvers": sorted({i.get("qp_solver", "-") for row in res.infos[1:] for i in row})}
        xs[solver] = res.x[..., :2]
        if solver != "osqp":
            out[solver]["max_dx_vs_osqp_m"] = float(np.max(np.abs(xs[solver] - xs["osqp"])))
    return out


def pieces(qp: dict, blocks) -> dict:
    """``Phi, Psi, qX, qU`` and the input box of one captured sparse QP (read off its rows)."""
    X, U = blocks["X"], blocks["U"]
    A, q, l, u = qp["A"], qp["q"], qp["l"], qp["u"]
    nV, N = X.shape[0], X.shape[1]
    Phi = np.zeros((nV, N, X.shape[2], X.shape[2]))
    Psi = np.zeros((nV, N, X.shape[2], U.shape[2]))
    for b in range(nV):
        for k in range(N):
            Psi[b, k] = A[np.ix_(X[b, k], U[b, k])]
            if k:
                Phi[b, k] = -A[np.ix_(X[b, k], X[b, k - 1])] / A[X[b, k, 0], X[b, k, 0]]
    So = blocks["So"]
    nrm = np.zeros((nV, N, So.shape[2], 2))
    for b in range(nV):
        for k in range(N):
            for o in range(So.shape[2]):
                nrm[b, k, o] = A[So[b, k, o], X[b, k, :2]]
    return {"Phi": Phi, "Psi": Psi, "nrm": nrm, "qX": np.ascontiguousarray(q[X]), "qU": np.ascontiguousarray(q[U]),
            "lb": l[U].ravel(), "ub": u[U].ravel()}


def tight_reference(qp: dict) -> np.ndarray:
    import osqp

    s = osqp.OSQP()
    s.setup(sp.csc_matrix(np.triu(qp["P"])), qp["q"], sp.csc_matrix(qp["A"]), np.maximum(qp["l"], -1e20),
            np.minimum(qp["u"], 1e20), eps_abs=TIGHT, eps_rel=TIGHT, max_iter=200000, polishing=True, verbose=False)
    return s.solve().x


class _Peer:
    """One dense QP solver on the condensed box-constrained problem, its workspace kept across the
    mission's QPs (set up at the first, updated after)."""

    def __init__(self, name):
        self.name, self.ws = name, None

    def solve(self, H, f, lb, ub):
        if self.name == "daqp":
            import daqp

            if self.ws is None:
                self.ws = daqp.Model()
                self.ws.setup(H, f, np.zeros((0, f.size)), ub, lb)
                self.ws.settings = {"primal_tol": TIGHT}
            else:
                self.ws.update(H=H, f=f, bupper=ub, blower=lb)
            x, _, flag, info = self.ws.solve()
            return x, info["iterations"], flag > 0
        if self.name == "proxqp":
            import proxsuite

            if self.ws is None:
                self.ws = proxsuite.proxqp.dense.QP(f.size, 0, 0, True)
                self.ws.settings.eps_abs = TIGHT
                self.ws.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                self.ws.init(H, f, None, None, None, None, None, lb, ub)
            else:
                self.ws.update(H=H, g=f, l_box=lb, u_box=ub)
            self.ws.solve()
            r = self.ws.results
            return r.x.copy(), int(r.info.iter), r.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        import piqp

        if self.ws is None:
            self.ws = piqp.DenseSolver()
            self.ws.settings.eps_abs, self.ws.settings.eps_rel = TIGHT, TIGHT
            self.ws.setup(H, f, None, None, None, None, None, lb, ub)
        else:
            self.ws.update(P=H, c=f, x_l=lb, x_u=ub)
        status = self.ws.solve()
        return self.ws.result.x.copy(), int(self.ws.result.info.iter), status == piqp.PIQP_SOLVED


PEERS = {"daqp": "daqp", "proxqp": "proxsuite", "piqp": "piqp"}


def available_peers() -> tuple[list, dict]:
    have, missing = [], {}
    for name, module in PEERS.items():
        try:
            __import__(module)
            have.append(name)
        except ImportError:
            missing[name] = f"{module} not importable (pip install \".[bench]\")"
    return have, missing


def _stats(v) -> dict:
    v = np.asarray(v, float)
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v))}


def blocks_of(qp: dict, ctrl_qp) -> dict:
    """The sparse QP's variable layout (``X, U, Sb, So`` of :class:`reachmpc.lqmpc.qp.SparseQP`)
    and the pieces of its cost Hessian the condensed form needs: ``W`` the state block of one
    prediction step (the same for every step: checked) and ``PU`` the input diagonal."""
    X, U, Sb, So = ctrl_qp.X, ctrl_qp.U, ctrl_qp.Sb, ctrl_qp.So
    P = qp["P"]
    xs = [X[:, k].ravel() for k in range(X.shape[1])]
    W = P[np.ix_(xs[0], xs[0])].copy()
    if not all(np.array_equal(P[np.ix_(x, x)], W) for x in xs):
        raise AssertionError("the sparse QP's state Hessian differs between prediction steps")
    return {"X": X, "U": U, "Sb": Sb, "So": So, "W": W, "PU": np.diag(P)[U[0, 0]].copy()}


def soft_rows_of(G, nrm, qp: dict, blocks: dict):
    """The sparse QP's soft rows (velocity box, obstacle half-planes in view) as rows over the
    condensed inputs, with their bounds: ``(rows, lo, hi)``."""
    from reachmpc.lqmpc.condensed import soft_rows

    Sb, So = blocks["Sb"], blocks["So"]
    nV, N = G.shape[0], G.shape[1]
    rows = np.zeros((nV * N * (3 + So.shape[2]), nV * N * G.shape[4]))
    soft_rows(G, nrm, rows)
    lo = np.concatenate([qp["l"][Sb].ravel(), qp["l"][So].ravel()])
    hi = np.concatenate([qp["u"][Sb].ravel(), qp["u"][So].ravel()])
    return rows, lo, hi


def run_mission(qps: list, blocks: dict, peers: list, ctrl) -> dict:
    """Every captured QP of one mission solved by the default LQ MPC's path and every peer
    (module docstring); ``ctrl`` the capturing controller (its formation edges and weights)."""
    from reachmpc.lqmpc.condensed import CondensedQP

    X, U = blocks["X"], blocks["U"]
    nV, N, nx, nu = X.shape[0], X.shape[1], X.shape[2], U.shape[2]
    nw = nV * N * nu
    sc = ctrl.sc
    cq = CondensedQP(N, nV, blocks["So"].shape[2], ctrl.edges, sc.cost.Q, sc.cost.R, ctrl.L,
                     ctrl.w_slack, ctrl.w_obs)
    if not np.array_equal(cq.W, blocks["W"]):
        raise AssertionError("CondensedQP's state Hessian differs from the sparse QP's")
    H, f, G = np.zeros((nw, nw)), np.zeros(nw), np.zeros((nV, N, N, nx, nu))
    solvers = {p: _Peer(p) for p in peers}
    t_cond, t_lq, rows_lq, du_lq, bind, du_osqp = [], [], [], 0.0, 0, 0.0
    rec = {p: {"t": [], "iters": [], "ok": True, "du": 0.0} for p in peers}
    for r in qps:
        pc = pieces(r, blocks)
        uref = tight_reference(r)[U.ravel()]
        du_osqp = max(du_osqp, float(np.abs(r["z"][U.ravel()] - uref).max()))
        t0 = time.perf_counter()
        cq.write_A(pc["Phi"], pc["Psi"], pc["nrm"])
        cq.update(r["q"], r["l"], r["u"])
        z, _, info = cq.solve()
        t_lq.append(1e3 * (time.perf_counter() - t0))
        rows_lq.append(cq.last_rows)
        if info.status != "solved":
            raise AssertionError(f"the LQ MPC's DAQP path did not solve a captured QP: {info.status}")
        du_lq = max(du_lq, float(np.abs(z[U.ravel()] - uref).max()))
        t0 = time.perf_counter()
        condense(pc["Phi"], pc["Psi"], blocks["W"], blocks["PU"], pc["qX"], pc["qU"], H, f, G)
        t_cond.append(1e3 * (time.perf_counter() - t0))
        rows, lo, hi = soft_rows_of(G, pc["nrm"], r, blocks)
        binds = False
        for p, s in solvers.items():
            t0 = time.perf_counter()
            x, it, good = s.solve(H, f, pc["lb"], pc["ub"])
            rec[p]["t"].append(1e3 * (time.perf_counter() - t0))
            rec[p]["iters"].append(it)
            rec[p]["ok"] &= bool(good)
            v = rows @ x
            binds = bool(np.any(v < lo - 1e-6) or np.any(v > hi + 1e-6))
            if not binds:  # the box-only optimum is the full QP's: compare with the tight reference
                rec[p]["du"] = max(rec[p]["du"], float(np.abs(x - uref).max()))
        bind += binds
    out = {"qps": len(qps), "variables_sparse": int(qps[0]["q"].size), "variables_condensed": nw,
           "osqp_in_loop": _stats([r["t_loop_ms"] for r in qps]),
           "osqp_iters_median": float(np.median([r["iters"] for r in qps])),
           "osqp_max_du_vs_tight": du_osqp, "condense": _stats(t_cond), "soft_rows_bind": bind,
           "daqp_lqmpc": {**_stats(t_lq), "max_du_vs_tight": du_lq, "soft_rows_median": float(np.median(rows_lq)),
                          "soft_rows_max": int(max(rows_lq))}}
    for p in peers:
        out[p] = {**_stats(np.add(t_cond, rec[p]["t"])), "solver_alone": _stats(rec[p]["t"]),
                  "iters_median": float(np.median(rec[p]["iters"])), "all_solved": rec[p]["ok"],
                  "max_du_vs_tight": rec[p]["du"]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="15 s missions instead of 60 s (CI)")
    ap.add_argument("--json", type=Path, help="write the results as JSON")
    args = ap.parse_args(argv)
    peers, missing = available_peers()
    res = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average "
                      f"{os.getloadavg()[0]:.2f}",
           "tight_tolerance": TIGHT, "peers": peers, "missing_peers": missing, "missions": {}}
    for name, sc in missions(args.quick).items():
        ctrls = [CapturingLQMPC() for _ in range(sc.n)]
        simulate(sc, ctrls, seed=1)
        qps = ctrls[0].captured[1:]  # the first step of a fresh process compiles: left out
        blocks = blocks_of(qps[0], ctrls[0].qp)
        run_mission(qps[:2], blocks, peers, ctrls[0])  # compile condense, load the peers (not timed)
        res["missions"][name] = run_mission(qps, blocks, peers, ctrls[0])
    print(f"LQ MPC's QP (vehicle 0, every step), per QP [ms], median / p99; {res['machine']}")
    for name, m in res["missions"].items():
        print(f"\n{name}: {m['qps']} QPs, sparse {m['variables_sparse']} variables, condensed "
              f"{m['variables_condensed']}; soft rows bind in {m['soft_rows_bind']} (condensed times: lower bounds there)")
        print(f"  {'solver':<22}{'median':>9}{'p99':>9}{'alone':>9}{'iters':>7}{'max |du|':>10}")
        print(f"  {'osqp (in loop)':<22}{m['osqp_in_loop']['median_ms']:>9.3f}{m['osqp_in_loop']['p99_ms']:>9.3f}"
              f"{'':>9}{m['osqp_iters_median']:>7.0f}{m['osqp_max_du_vs_tight']:>10.1e}")
        d = m["daqp_lqmpc"]
        print(f"  {'daqp (LQ MPC)':<22}{d['median_ms']:>9.3f}{d['p99_ms']:>9.3f}{'':>9}{'':>7}{d['max_du_vs_tight']:>10.1e}"
              f"  soft rows in the QP: median {d['soft_rows_median']:.0f}, max {d['soft_rows_max']}")
        print(f"  {'condense (ours)':<22}{m['condense']['median_ms']:>9.3f}{m['condense']['p99_ms']:>9.3f}")
        for p in peers:
            r = m[p]
            print(f"  {p + ' (box only)':<22}{r['median_ms']:>9.3f}{r['p99_ms']:>9.3f}"
                  f"{r['solver_alone']['median_ms']:>9.3f}{r['iters_median']:>7.0f}{r['max_du_vs_tight']:>10.1e}"
                  + ("" if r["all_solved"] else "  (not all solved)"))
    for p, why in missing.items():
        print(f"{p}: skipped, {why}")
    res["closed_loop"] = {name: closed_loop(sc) for name, sc in closed_loop_missions(args.quick).items()}
    print("\nclosed loop, LQ MPC per solver option (seed 1): C; per-vehicle step ms median / p99 / max; "
          "max |dx| from OSQP's run [m]")
    print(f"  {'mission':<22}{'solver':<7}{'C':>12}{'median':>9}{'p99':>8}{'max':>8}{'max |dx|':>10}  QP solvers")
    for name, per in res["closed_loop"].items():
        for solver, r in per.items():
            dx = f"{r['max_dx_vs_osqp_m']:>10.1e}" if "max_dx_vs_osqp_m" in r else f"{'':>10}"
            print(f"  {name:<22}{solver:<7}{r['C']:>12.3f}{r['median_ms']:>9.3f}{r['p99_ms']:>8.2f}"
                  f"{r['max_ms']:>8.2f}{dx}  {'+'.join(r['qp_solvers'])}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
