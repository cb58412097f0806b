"""A neighbour whose data is stale flown by its own reach-set step (docs/design.md 10.25,
``ReachSetController(stale_policy=True)``, the default): during a dropout the model follows the
neighbour it stands for, where the open-loop prediction (trim, relaxed toward the slot) drifts;
on a channel that never leaves data stale the closed loop is the one without it, bit for bit."""

from dataclasses import replace

import numpy as np
import pytest

from reachmpc.mission.scenario import LossSection, load_scenario, scenario_path
from reachmpc.reachset.controller import ReachSetController
from reachmpc.reachset.online_table import OnlineTable
from reachmpc.sim.simulate import simulate
from small_table import build_small_table


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    return OnlineTable.from_tables(build_small_table(tmp_path_factory.mktemp("tables") / "small"))


def _deaf_pair(duration, dropout, channel_mode="delay"):
    """The dropouts pair on the sine without noise or random loss: vehicle 1 hears nothing of
    vehicle 0 during ``dropout`` (start, end); vehicle 0 hears vehicle 1 throughout."""
    sc = load_scenario(scenario_path("dropouts"))
    return sc.with_(duration=duration, noise=replace(sc.noise, mean=0.0, variance=0.0),
                    channel=replace(sc.channel, mode=channel_mode, loss=LossSection(),
                                    dropouts=((dropout[0], dropout[1], 0, 1),) if dropout else ()))


def _prediction_errors(table, stale_policy, sc):
    """Vehicle 1's predicted position of vehicle 0 at ``t + T`` after each of its steps (the
    step's own neighbour prediction, :meth:`_neighbour_data_ref`, the compiled one's reference),
    against where vehicle 0 then is: ``{t + T: metres}``."""
    ctrls = [ReachSetController(table, stale_policy=stale_policy) for _ in range(2)]
    c1, rec = ctrls[1], {}
    step = c1.step

    def recording(t, state, inbox, obstacles=()):
        d = step(t, state, inbox, obstacles)
        k = int(round(t / c1.T))
        pos, _ = c1._neighbour_data_ref(k, k * c1.T)
        rec[(k + 1) * c1.T] = pos[0].copy()
        return d

    c1.step = recording
    res = simulate(sc, ctrls, seed=0)
    err = {tt: float(np.hypot(*(res.x[int(round(tt / sc.dt)), 0, :2] - p))) for tt, p in rec.items()
           if tt <= res.t[-1]}
    return err, c1, res


def test_the_stale_model_follows_the_deaf_neighbour(table):
    """Vehicle 0 flies its own reach-set step with vehicle 1's messages; vehicle 1, deaf to it for
    16 s, flies a shadow of that step from the last message on. Without noise the shadow is the
    neighbour's own closed loop, so its prediction stays within centimetres of the true vehicle
    0 (measured: 4 cm at most on this small table, 1 cm over 40 s on the default one,
    docs/design.md 10.25), where the open-loop prediction relaxed toward the slot is off by
    0.9 m on average here; before the dropout (fresh data) both predictions are the same."""
    sc = _deaf_pair(24.0, (8.0, 24.0))
    err_cl, c_cl, _ = _prediction_errors(table, True, sc)
    err_ol, c_ol, _ = _prediction_errors(table, False, sc)
    fresh = [tt for tt in err_cl if tt <= 8.0]
    assert fresh and all(err_cl[tt] == err_ol[tt] for tt in fresh)
    late = [tt for tt in err_cl if 12.0 <= tt <= 24.0]
    cl, ol = max(err_cl[tt] for tt in late), float(np.mean([err_ol[tt] for tt in late]))
    assert cl < 0.1, f"the shadow left the neighbour it stands for: {cl:.3f} m"
    assert cl < 0.25 * ol, f"the model ({cl:.3f} m) is no closer than the open-loop prediction ({ol:.3f} m)"
    assert c_cl.n_stale_model >= 25 and c_ol.n_stale_model == 0  # one shadow step per stale step
    # asked twice at the same step, the model does not advance twice; a pass for a later time
    # (the second reach step's) steps it from there without keeping it
    t = c_cl._stale_x[0][1]
    assert t == c_cl._step_t  # the mission's last step is in the outage
    kept = c_cl._stale_x[0]
    again = c_cl._stale_model(t)
    assert np.array_equal(again[0], kept[3])
    ahead = c_cl._stale_model(t + c_cl.T)
    assert c_cl._stale_x[0] is kept and not np.array_equal(ahead[0], kept[3])


def test_without_stale_data_the_closed_loop_is_unchanged(table):
    """A channel that never leaves data older than 2 T (instant, no loss): the model never runs
    and the closed loop is the one without it, bit for bit."""
    sc = _deaf_pair(6.0, None, channel_mode="ideal")
    a = simulate(sc, [ReachSetController(table, stale_policy=True) for _ in range(2)], seed=0)
    b = simulate(sc, [ReachSetController(table, stale_policy=False) for _ in range(2)], seed=0)
    np.testing.assert_array_equal(a.x, b.x)


def test_the_stale_model_sees_the_obstacles_the_vehicle_sees(table):
    """A box on the deaf neighbour's slot path (a line, both vehicles rejecting candidates that
    enter it, no local value updates): vehicle 0 swerves more than 3 m off its track, and vehicle
    1's shadow of it, told the same obstacle, swerves with it (measured: 0.27 m mean error, 0.86 m
    at most; a shadow blind to the obstacle would stay on the slot: 3.5 m mean, 6.8 m at most)."""
    import shapely

    from reachmpc.control.interface import Setup
    from reachmpc.mission.scenario import Obstacle, ReferenceSection

    sc = _deaf_pair(24.0, (4.0, 24.0)).with_(initial_error=(0.0, 0.0, 0.0),
                                             reference=ReferenceSection(kind="line", speed=1.0))
    probe = ReachSetController(table)
    probe.reset(Setup.for_vehicle(sc, 0))
    c = probe.x_ref[int(round(12.0 / probe.T)), 0, :2]  # vehicle 0's slot at 12 s
    box = Obstacle(polygon=shapely.box(c[0] - 2.0, c[1] - 2.0, c[0] + 2.0, c[1] + 2.0), appear_time=0.0,
                   safety_radius=1.0)
    sc = sc.with_(obstacles=(box,))
    ctrls = [ReachSetController(table, local_updates=False) for _ in range(2)]
    c1, preds = ctrls[1], []
    step = c1.step

    def recording(t, state, inbox, obstacles=()):
        d = step(t, state, inbox, obstacles)
        if 0 in c1._stale_x:
            preds.append((c1._stale_x[0][1] + c1.T, c1._stale_x[0][3][:2].copy()))
        return d

    c1.step = recording
    res = simulate(sc, ctrls, seed=0)
    slot_y = probe.x_ref[0, 0, 1]
    assert np.max(np.abs(res.x[:, 0, 1] - slot_y)) > 3.0  # the neighbour does go round the box
    err = [np.hypot(*(res.x[int(round(tt / sc.dt)), 0, :2] - p)) for tt, p in preds if tt <= res.t[-1]]
    assert len(err) > 30 and float(np.mean(err)) < 1.0, f"the shadow missed the detour: {np.mean(err):.2f} m"
