"""The linear-regime core read in its own coordinates near the slot (docs/design.md 10.25,
``ReachSetController(body_core_within=1.0)``, the default): under a steady water current that
no controller models, a vehicle settles at a standing offset from its slot that the core's own
linear theory fixes, the exact discrete LQR about the slot in body-frame deviations
(``benchmarks/single_vehicle_gap.py``'s ``SlotLQR``, the same model, weights and horizon). Read
in the slot-frame velocity error there, the core sees a sway error the crab does not have
(10.11) and settles further off; read in body-frame deviations it settles near the LQR."""

import sys
from pathlib import Path

import numpy as np
import pytest

from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.sim.simulate import simulate
from reachmpc.vehicle.frames import to_slot
from small_table import build_small_table

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from single_vehicle_gap import SlotLQR, scenario  # noqa: E402


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def _standing_offset(sc, ctrl):
    """Mean slot-frame (along, cross) error over the last 40 % of the mission."""
    res = simulate(sc, [ctrl], seed=0)
    _, x_ref, _ = sc.sampled_reference
    e = [to_slot(res.x[ix, 0][None], x_ref[int(round(res.t[ix] / sc.mpc.T)), 0])[0][:2]
         for ix in np.flatnonzero(res.t >= 0.6 * res.t[-1])[::10]]
    return np.mean(e, axis=0)


def test_the_standing_offset_under_an_unseen_current_is_the_cores_own(table):
    """One vehicle on a line, a steady 0.1 m/s north and east current nobody models, 60 s. The
    slot LQR settles 0.26 m along and 0.47 m across; the step with the body-frame read near
    the slot within 0.05 m of it (measured 0.034 m on this table, 0.025 m on the default
    one), the slot-frame read everywhere (``body_core_within=0``) at least 1.5 times further
    (0.072 m; 0.053 m)."""
    sc = scenario("line", 0.0, 60.0, 0.1, known=False)
    lqr = _standing_offset(sc, SlotLQR(table.spec))
    assert 0.2 < lqr[0] < 0.35 and 0.35 < lqr[1] < 0.6  # the current does displace it
    near = np.linalg.norm(_standing_offset(sc, ReachSetController(table)) - lqr)
    slot = np.linalg.norm(_standing_offset(sc, ReachSetController(table, body_core_within=0.0)) - lqr)
    assert near < 0.05, f"the body-frame read settles {near:.3f} m from the core's linear theory"
    assert slot > 1.5 * near, f"slot-frame read {slot:.3f} m, body-frame read {near:.3f} m from it"


def test_body_core_within_is_checked():
    with pytest.raises(ValueError, match="body_core_within"):
        ReachSetController(None, body_core_within=-1.0)
    with pytest.raises(ValueError, match="body_core_within"):
        ReachSetController(None, body_core_within=float("nan"))
