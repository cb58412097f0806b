"""A new slot-frame problem is one class: register it, precompute a small table, run it online.

The problem below is the kinematic 3-state problem with a softer heading cost
``Q_psi (1 - cos e_psi)`` (half of kinematic3's): nothing outside this file knows about it.
"""

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.job_config import load_config
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.precompute import run_precompute
from reachmpc.reachset.problems import (E_ALONG, E_CROSS, E_PSI, PROBLEMS, SlotFrameProblem, kinematic_weights,
                                        register, steady_speed, steady_yaw_rate)
from reachmpc.sim.simulate import simulate


@register
@dataclass(frozen=True)
class SoftHeading3(SlotFrameProblem):
    """``(e_along, e_cross, e_psi)``, ``w = (u - U_s, r)``, heading cost ``Q_psi (1 - cos e_psi)``."""

    name: ClassVar[str] = "test_soft_heading3"
    grid_axes: ClassVar[tuple] = (E_ALONG, E_CROSS, E_PSI)
    control_names: ClassVar[tuple] = ("u - U_s", "r")
    control_units: ClassVar[tuple] = ("m/s", "rad/s")
    velocity_consistency: ClassVar[bool] = True
    heading_cost: ClassVar[str] = "Q_psi (1 - cos e_psi)"

    @classmethod
    def control_box(cls, p, cost_R, U, trim):
        u_min, u_max = steady_speed(p, max(p.tau_u_min, 0.0)), steady_speed(p, p.tau_u_max)
        r = steady_yaw_rate(p)
        return kinematic_weights(p, cost_R, U), (u_min - U, -r), (u_max - U, r)

    def f0(self, x, xp=np):
        c, s = xp.cos(x[..., 2]), xp.sin(x[..., 2])
        return xp.stack([self.U_s * (c - 1.0), self.U_s * s, xp.zeros_like(c)], axis=-1)

    def G(self, x, xp=np):
        c, s = xp.cos(x[..., 2]), xp.sin(x[..., 2])
        z, o = xp.zeros_like(c), xp.ones_like(c)
        return xp.stack([xp.stack([c, z], -1), xp.stack([s, z], -1), xp.stack([z, o], -1)], -2)

    def state_cost(self, x, xp=np):
        qa, qc, qp = self.Q
        return qa * x[..., 0] ** 2 + qc * x[..., 1] ** 2 + qp * (1.0 - xp.cos(x[..., 2]))


SMALL = {
    "problem": "test_soft_heading3",
    "grid.e_along": [-10.0, 10.0, 21], "grid.e_cross": [-10.0, 10.0, 21], "grid.e_psi": 16,
    "solver.chunk_time": 2.0, "solver.max_time": 20.0,
    "reach.u0": [0.4, 1.6, 4], "reach.v0": [-0.2, 0.2, 3], "reach.r0": [-0.4, 0.4, 5],
    "reach.levelset_cells": [], "reach.fine_tau_u": [-1.2, -0.6, 0.0, 0.6, 1.2],
    "reach.fine_tau_r": [-0.6, -0.2, 0.0, 0.2, 0.6],
}


def test_new_problem_precomputes_and_runs_online(tmp_path):
    assert PROBLEMS["test_soft_heading3"] is SoftHeading3
    out = tmp_path / "soft"
    run_precompute(load_config(None, SMALL), out, progress=False, log=lambda *a: None)
    tb = OnlineTable.from_tables(out)
    assert tb.spec.problem_name == "test_soft_heading3" and tb.spec.axis_names == ("e_along", "e_cross", "e_psi")
    assert tb.u_opt is not None and tb.state_cols == (0, 1, 2)
    pr = tb.spec.problem()
    assert isinstance(pr, SoftHeading3)
    assert pr.state_cost(np.array([[0.0, 0.0, np.pi]]))[0] == 2.0 * pr.Q[2]  # half of kinematic3's 4 Q_psi
    sc = load_scenario(scenario_path("side_by_side")).with_(duration=15.0)
    res = simulate(sc, lambda i: ReachSetController(tb))
    assert np.all(np.isfinite(res.x))
    err = np.linalg.norm(res.x[-1, :, :2] - res.x_ref[-1, :, :2], axis=-1)
    assert np.all(err < 3.0), err
