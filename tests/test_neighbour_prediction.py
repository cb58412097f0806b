"""The LQ MPC's neighbour prediction through the 0.1 s delay, in the closed loop (issue 11, 3b).

With the seed's 0.1 s delay a neighbour's message, sent at ``t - T``, is read at the next step
``t``; the vehicle runs its model of the neighbour (2.1) from the message's state under the
neighbour's shared plan and the scenario's *known* current (seed sec. 2.3, step 3;
:class:`reachmpc.control.neighbours.NeighbourModel`). Checked here against the simulator's true
neighbour: exact (to the float32 payload) for a neighbour that applies its shared plan in the
model's dynamics, and off by exactly ``w T`` for an unseen constant noise current ``w`` (which
neither the model nor the neighbour's own navigation knows of). Also: the Table 2.1 comparison
is paired by seed (:func:`reachmpc.sim.experiments.paired_difference`), and a sweep's run log
keys the reach-set MPC's runs by their table.
"""

import numpy as np
import pytest

from reachmpc.lqmpc.controller import LQMPC
from reachmpc.mission.scenario import ChannelSection, NavigationSection, NoiseSection, load_scenario, scenario_path
from reachmpc.sim.experiments import Cell, CellResult, RunResult, paired_difference
from reachmpc.sim.simulate import simulate

KNOWN_CURRENT = (0.05, -0.03)  # m/s, in the scenario: the neighbour model integrates it


def _pair(noise=NoiseSection(), predict=True, inner_gain=False, duration=8.0):
    sc = load_scenario(scenario_path("side_by_side")).with_(
        duration=duration, current=KNOWN_CURRENT, noise=noise,
        channel=ChannelSection(mode="delay", delay=0.1, predict=predict),
        navigation=NavigationSection(kind="fix"))
    return sc, simulate(sc, lambda i: LQMPC(inner_gain=inner_gain), seed=3)


def _errors(sc, res):
    """(steps, vehicles, 2): neighbour estimate minus the true neighbour position, from step 2."""
    S, out = sc.substeps, []
    for m in range(2, len(res.infos)):
        out.append([res.infos[m][i]["neighbour_estimates"][1 - i][:2] - res.x[m * S, 1 - i, :2]
                    for i in range(2)])
    return np.array(out)


def test_prediction_is_exact_for_a_neighbour_following_its_shared_plan():
    """Zero-order hold of the MPC input (the neighbour applies exactly the plan it shared), a
    known current, no noise: the predicted neighbour equals the true one to the float32 payload,
    for both vehicles, while the stale message is 0.5 s (about 0.5 m) behind."""
    sc, res = _pair()
    assert all(res.infos[m][i]["neighbour_source"][1 - i] == "predicted"
               for m in range(2, len(res.infos)) for i in range(2))
    err = np.linalg.norm(_errors(sc, res), axis=-1)
    assert err.max() < 2e-5, err.max()
    _, stale = _pair(predict=False)
    e_stale = np.linalg.norm(_errors(sc, stale), axis=-1)
    assert e_stale.min() > 0.3


def test_prediction_with_the_fast_lower_layer_stays_close():
    """With the lower layer's LQR correction (``tau_plan + K e``) the neighbour deviates from its
    shared plan only by the lower layer's own small corrections: still within 1e-4 m (measured
    1.5e-5; stale: about 0.5 m)."""
    sc, res = _pair(inner_gain=True)
    assert np.linalg.norm(_errors(sc, res), axis=-1).max() < 1e-4


def test_unseen_noise_current_is_exactly_the_prediction_error():
    """A constant noise current ``w`` (velocity entry, mean 0.1, no variance) moves the true
    neighbour by ``w T`` more than the model predicts, exactly: it does not act on (u, v, r),
    and the prediction uses the known current only."""
    T = 0.5
    sc, res = _pair(noise=NoiseSection(mean=0.1, variance=0.0, entry="velocity", hold="step"))
    np.testing.assert_allclose(_errors(sc, res), -0.1 * T, atol=2e-5)


def _cell(row_predict, values):
    cell = Cell("delay", (0.1, 0.02), predict=row_predict)
    runs = [RunResult(s, {"TM": v, "FM": v, "CM": v, "C": v}, 0, True) for s, v in enumerate(values)]
    return cell.label, CellResult.from_runs(cell, range(len(values)), runs)


def test_paired_difference_by_seed():
    a = [10.0, 12.0, 11.0, 15.0]
    b = [9.0, 12.5, 10.0, 13.0]
    res = dict([_cell(True, a), _cell(False, b)])
    d = paired_difference(res, "delay", "delay-nopred", (0.1, 0.02))
    diff = np.subtract(a, b)
    assert d["mean"] == pytest.approx(diff.mean())
    assert d["se"] == pytest.approx(diff.std(ddof=1) / 2.0)
    assert d["n"] == 4 and d["seeds"] == [0, 1, 2, 3]
    # a mismatch of seeds is refused, never silently unpaired
    lab, short = _cell(False, b[:3])
    with pytest.raises(ValueError, match="seeds"):
        paired_difference({**res, lab: short}, "delay", "delay-nopred", (0.1, 0.02))


def test_run_log_key_names_the_reachset_table():
    """A run log keyed by controller never hands one table's reach-set runs to another."""
    from reachmpc.control.registry import factory
    from reachmpc.sim.experiments import controller_id

    a, b = controller_id(factory("reachset", table="tables/a")), controller_id(factory("reachset", table="tables/b"))
    assert a != b and "tables/a" in a
    assert controller_id(factory("lqmpc")) == "lqmpc"
    assert controller_id(factory("reachset", table="t", lqr_core=False)) == "reachset(table=t, lqr_core=False)"
