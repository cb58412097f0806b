"""How the MPCs' objectives count a formation edge (docs/design.md 10.27): at 2 L ("team", the
sum of the planned vehicles' costs (2.3), as Table 2.1's C counts it) or L ("once")."""

import numpy as np
import pytest

from reachmpc.control.interface import Setup
from reachmpc.control.objective import FORMATION_COSTS, formation_factor
from reachmpc.lqmpc.controller import LQMPC
from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.sim.metrics import metrics
from reachmpc.sim.simulate import simulate


def test_formation_factor_and_bad_choices():
    assert formation_factor("team") == 2.0 and formation_factor("once") == 1.0
    assert set(FORMATION_COSTS) == {"team", "once"}
    for bad in ("twice", None, 2):
        with pytest.raises(ValueError, match="formation_cost must be one of"):
            formation_factor(bad)
    with pytest.raises(ValueError, match="formation_cost"):
        LQMPC(formation_cost="both")


def test_team_cost_of_the_pair_is_table_2_1s_c():
    """For the pair the LQ MPC's "team" objective, summed over its horizon's first stage, is the
    stage cost Table 2.1's C sums: both vehicles' tracking and effort and the edge at 2 L. Checked
    on a closed loop: C from the metrics equals the per-step sum of both vehicles' (2.3) stage
    costs, each with its own edge (so the edge twice), and the QP's formation weight is 2 L."""
    sc = load_scenario(scenario_path("side_by_side")).with_(duration=20.0)
    res = simulate(sc, [LQMPC(), LQMPC()], seed=0)
    S = sc.substeps
    ks = np.arange(0, len(res.t) - 1, S)
    Q, R, L = (np.asarray(v, float) for v in (sc.cost.Q, sc.cost.R, sc.form.weight))
    total = 0.0
    for i in range(2):  # vehicle i's own (2.3) at the sampling instants
        e = res.x_ref[ks, i, :3] - res.x[ks, i, :3]
        e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
        total += float(np.sum(e**2 * Q)) + float(np.sum((res.tau[ks, i] - res.tau_ref[ks, i]) ** 2 * R))
        j = 1 - i
        d = sc.form.desired_offset(sc.ref, i, j, res.t)[ks]
        total += float(np.sum(((res.x[ks, i, :2] - res.x[ks, j, :2]) - d) ** 2 * L))
    assert metrics(res)["C"] == pytest.approx(total, rel=1e-12)
    c = LQMPC()
    c.reset(Setup.for_vehicle(sc, 0))
    np.testing.assert_array_equal(c.L, 2.0 * L)
    o = LQMPC(formation_cost="once")
    o.reset(Setup.for_vehicle(sc, 0))
    np.testing.assert_array_equal(o.L, L)
