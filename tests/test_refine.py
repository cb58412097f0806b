"""Continuous refinement of the reach-set step's input (issue 9 item 3): the optimiser against an
exact box-constrained minimiser, the rollout against the model's RK4, and never worse than the
best candidate in the closed-loop step."""

import numpy as np
import pytest

from reachmpc.control.interface import Setup
from reachmpc.mission.scenario import load_scenario, scenario_path
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.reachset.refine import refine, rollout_body
from reachmpc.vehicle.frames import to_slot
from reachmpc.vehicle.model import LAUV, packed_params, rk4_step
from small_table import build_small_table


def test_refine_finds_the_box_constrained_minimiser_of_a_separable_quadratic():
    """J(u) = sum a (u - c)^2: one Newton step per coordinate lands on clip(c, lo, hi) exactly."""
    a = np.array([[2.0, 0.5], [1.0, 3.0]])
    c = np.array([[0.3, -2.0], [5.0, 0.1]])
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])

    def cost(plans):
        return (a * (plans - c) ** 2).sum((1, 2)), plans.reshape(len(plans), -1)

    u, J, aux, J0, n = refine(cost, np.zeros((2, 2)), lo, hi, iters=3)
    np.testing.assert_allclose(u, np.clip(c, lo, hi), atol=1e-9)
    assert J < J0 and J == pytest.approx(cost(u[None])[0][0]) and n > 1


def test_refine_never_increases_the_cost():
    rng = np.random.default_rng(0)
    lo, hi = np.array([-1.0, -0.5]), np.array([1.0, 0.5])
    for _ in range(20):
        w = rng.normal(size=(2, 2))

        def cost(plans):  # a rugged, non-convex cost
            return np.sin(5 * plans).sum((1, 2)) + (w * plans ** 2).sum((1, 2)), None

        u0 = rng.uniform(lo, hi, size=(2, 2))
        u, J, _, J0, _ = refine(cost, u0, lo, hi, iters=3)
        assert J <= J0 and np.all((u >= lo) & (u <= hi))


def test_rollout_equals_the_model_rk4():
    p = LAUV
    x0 = np.array([3.0, -2.0, 0.7, 1.1, 0.05, -0.1])
    plans = np.array([[[2.0, 0.1], [-1.0, -0.2]], [[0.0, 0.0], [5.0, 0.3]]])
    out = rollout_body(x0, plans, 0.05, 5, packed_params(p), 0.1, -0.05, np.empty((2, 6)))
    for b in range(2):
        x = x0.copy()
        for sg in range(2):
            for _ in range(5):
                x = rk4_step(x, plans[b, sg], 0.05, p, (0.1, -0.05))
        body = to_slot(x[None], x0)[0]  # the state in x0's body frame
        body[2] = x[2] - x0[2]
        np.testing.assert_allclose(out[b], body, atol=1e-12)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def test_refined_step_is_never_worse_than_the_best_candidate(table):
    sc = load_scenario(scenario_path("side_by_side"))
    c = ReachSetController(table, refine_iters=2)
    c.reset(Setup.for_vehicle(sc, 1))
    rng = np.random.default_rng(1)
    gains = []
    for k in range(6):
        t = 0.5 * (6 + 5 * k)
        xr, _ = sc.reference_states(t)
        x = xr[1] + rng.normal(scale=[1.0, 1.0, 0.2, 0.1, 0.03, 0.05])
        d = c.step(t, x, [])
        kk = d.info["vertex"]
        J_best, _ = c.batch_costs(t, x, table.controls[kk][None])
        J_ref, world = c.batch_costs(t, x, c.plan[None])
        assert J_ref[0] <= J_best[0] + 1e-12
        assert d.info["refined_gain"] == pytest.approx(J_best[0] - J_ref[0], abs=1e-9)
        np.testing.assert_allclose(d.planned_state, world[0], atol=1e-12)
        p = sc.params
        assert np.all((c.plan >= p.tau_lb - 1e-12) & (c.plan <= p.tau_ub + 1e-12))
        gains.append(d.info["refined_gain"])
    assert max(gains) > 0  # it does find something on the small table's coarse candidate set
