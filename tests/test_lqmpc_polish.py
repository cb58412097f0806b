"""The LQ MPC's polished obstacle solve (docs/lqmpc.md, "The obstacle QP"): every accepted
solution satisfies the QP's KKT conditions, checked densely in NumPy (independent of OSQP's own
residuals), and the closed loop equals the plain ADMM path's within the QP tolerance."""

import numpy as np
import pytest

from reachmpc.lqmpc.controller import LQMPC
from reachmpc.lqmpc.qp import POLISH_STAGES
from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.sim.metrics import metrics
from reachmpc.sim.simulate import simulate

#: the triangle meets its obstacle (appears at 40 s) and is past it by 75 s
DURATION = 75.0


def kkt_residuals(P, q, A, l, u, z, y):
    """Max-norm residuals of the KKT conditions of ``min 0.5 z'Pz + q'z, l <= Az <= u``:
    stationarity ``Pz + q + A'y = 0``, primal feasibility, and complementarity with the sign
    convention ``y_i > 0`` only at an active upper bound, ``y_i < 0`` only at an active lower
    one (each dual times the distance to its bound)."""
    Az = A @ z
    stat = np.max(np.abs(P @ z + q + A.T @ y))
    prim = np.max(np.maximum(np.maximum(l - Az, Az - u), 0.0))
    gap_u = np.where(np.isfinite(u), u - Az, np.inf)
    gap_l = np.where(np.isfinite(l), Az - l, np.inf)
    comp = np.max(np.concatenate([np.maximum(y, 0) * np.minimum(gap_u, 1e30),
                                  np.maximum(-y, 0) * np.minimum(gap_l, 1e30)]))
    return stat, prim, comp


class Recording(LQMPC):
    """Keeps the dense QP, OSQP's primal and dual and the info of every solve (OSQP's path)."""

    def __init__(self, **kw):
        super().__init__(**{"solver": "osqp", **kw})

    def reset(self, setup):
        super().reset(setup)
        self.log = []

    def _solve(self, t, m, x0, tau_nom):
        fallback, info = super()._solve(t, m, x0, tau_nom)
        if info.get("polished"):
            self.log.append((self.qp_data(), self.qp_dual(), info))
        return fallback, info


@pytest.fixture(scope="module")
def triangle():
    return load_scenario(scenario_path("triangle_obstacle")).with_(duration=DURATION)


@pytest.mark.parametrize("formation_cost", ["team", "once"])
def test_polished_solutions_satisfy_kkt(triangle, formation_cost):
    ctrls = {}
    kw = {"formation_cost": formation_cost}
    res = simulate(triangle, lambda i: ctrls.setdefault(i, Recording(**kw) if i == 0 else LQMPC(solver="osqp", **kw)),
                   seed=0)
    assert res.fallback_count == 0 and res.collisions == 0
    log = ctrls[0].log
    assert len(log) >= 20  # the leader's nominal cut the grown obstacle for at least 10 s
    stages = np.bincount([info["osqp_stage"] for _, _, info in log], minlength=len(POLISH_STAGES) + 1)
    assert stages[0] > 0 and stages[-1] == 0  # the loosest stage does most, none needed the plain solve
    worst = np.zeros(3)
    for (P, q, A, l, u, z), y, info in log:
        assert info["status"] == "solved"
        r = np.array(kkt_residuals(P, q, A, l, u, z, y))
        r[2] /= max(1.0, float(np.max(np.abs(y))))  # complementarity relative to the duals' size
        worst = np.maximum(worst, r)
    # the plain ADMM path's 1e-4 solutions are at ~1e-4. Measured (session 27): "once" 5.8e-11 /
    # 1.2e-10 / 1.5e-11; "team" (edges at 2 L, duals up to 347) 8.9e-9 / 3.8e-8 / 8.9e-9
    assert np.all(worst < (1e-8 if formation_cost == "once" else 1e-7)), worst


def test_polished_closed_loop_equals_plain_within_qp_tolerance(triangle):
    new = simulate(triangle, lambda i: LQMPC(solver="osqp"), seed=0)
    old = simulate(triangle, lambda i: LQMPC(solver="osqp", polish="never"), seed=0)
    assert new.fallback_count == old.fallback_count == 0
    assert new.collisions == old.collisions == 0
    assert np.max(np.abs(new.x[..., :2] - old.x[..., :2])) < 1e-2
    assert np.max(np.abs(new.x[..., 2] - old.x[..., 2])) < 1e-3
    assert abs(new.min_obstacle_distance - old.min_obstacle_distance) < 1e-2
    mn, mo = metrics(new), metrics(old)
    for k in mn:
        assert abs(mn[k] - mo[k]) <= 1e-3 * abs(mo[k]) + 1e-9, (k, mn[k], mo[k])
    # and the plain path really was the slow one: the same obstacle steps, far fewer iterations
    it_new = [i["iters"] for row in new.infos for i in row if i.get("polished")]
    it_old = [i["iters"] for row, rn in zip(old.infos, new.infos) for i, j in zip(row, rn) if j.get("polished")]
    assert np.median(it_new) * 5 < np.median(it_old)


def test_polish_option_checked():
    with pytest.raises(ValueError, match="polish"):
        LQMPC(solver="osqp", polish="sometimes")


def test_polish_always_is_the_exact_solution_of_the_plain_qp():
    """Without an obstacle the default solve is the plain ADMM one; ``polish="always"`` solves the
    same QP exactly: the two agree within the plain tolerance's effect on the inputs, and only
    the polished solution satisfies the KKT conditions to round-off."""
    from reachmpc.control.interface import Setup

    sc = load_scenario(scenario_path("side_by_side")).with_(initial_error=(0.0, 6.0, 0.8))
    out = {}
    for mode in ("obstacles", "always"):
        c = LQMPC(solver="osqp", polish=mode)
        c.reset(Setup.for_vehicle(sc, 0))
        d = c.step(0.0, sc.initial_states()[0], [])
        assert d.fallback is None
        P, q, A, l, u, z = c.qp_data()
        out[mode] = (z, kkt_residuals(P, q, A, l, u, z, c.qp_dual()), d.info)
    (z0, r0, i0), (z1, r1, i1) = out["obstacles"], out["always"]
    assert not i0["polished"] and i1["polished"]
    assert max(r1) < 1e-8 < max(r0)
    assert np.max(np.abs(z1 - z0)) < 0.05
