"""What a broadcast state means between events (trigger.hold) and which own state (35) takes
(consensus.own_state): the references RobotCore computes, and their effect on a run."""

import numpy as np
import pytest

from qbot_runtime.algorithm.robot import RobotCore
from qbot_runtime.comm.neighbour_table import NeighbourTable
from qbot_runtime.comm.packets import StateMessage
from sim_backend.inprocess.world import World

from .conftest import short_case1


def _msg(sender, t, pos, vel, seq):
    return StateMessage(sender, t, pos, vel, (15.0, 15.0), seq, seq)


def test_a_duplicate_refreshes_expiry_but_not_the_state_time():
    table = NeighbourTable(0.5)
    table.update(_msg(2, 1.0, (3.0, 3.0), (1.0, 0.0), 7), now=1.0)
    entry = table.update(_msg(2, 1.0, (3.0, 3.0), (1.0, 0.0), 7), now=1.2)  # the same seq again
    assert entry.duplicates == 1 and entry.received == 1.2 and entry.state_received == 1.0
    entry = table.update(_msg(2, 1.3, (3.3, 3.0), (1.0, 0.0), 8), now=1.3)
    assert entry.received == entry.state_received == 1.3


def _core(*overrides):
    sc = short_case1(*overrides)
    return RobotCore(sc, 1, np.random.default_rng(0))


@pytest.mark.parametrize("hold", ["linear", "zero"])
def test_own_reference_moves_on_with_the_broadcast_velocity_up_to_the_horizon(hold):
    core = _core(f"trigger.hold={hold}", "trigger.horizon=0.3")
    core.trigger.last_event = 2.0
    core.x_hat, core.v_hat = np.array([4.0, 5.0]), np.array([1.0, -2.0])
    core.leader_hat = (np.array([6.0, 6.0]), np.array([0.5, 0.0]))
    x_ref, l_ref = core._own_reference(2.1)
    if hold == "linear":
        np.testing.assert_allclose(x_ref, [4.1, 4.8])
        np.testing.assert_allclose(l_ref, [6.05, 6.0])
        np.testing.assert_allclose(core._own_reference(9.0)[0], [4.3, 4.4])  # 0.3 s at most
    else:
        np.testing.assert_array_equal(x_ref, [4.0, 5.0])
        np.testing.assert_array_equal(l_ref, [6.0, 6.0])


@pytest.mark.parametrize("hold", ["linear", "zero"])
def test_formation_errors_take_the_neighbours_moved_on_and_the_own_state_now(hold):
    core = _core(f"trigger.hold={hold}", "trigger.horizon=0.3", "leader.informed=[2]")  # robot 1: no leader
    core.neighbours.update(_msg(2, 1.0, (4.0, 3.0), (1.0, 0.5), 1), now=1.0)
    linked = list(core.neighbours)
    # robot 2's offset is (1, 0), robot 1's (0, 0); its own state now: x = (3, 3), v = (0.2, 0)
    y, z = core._formation_errors(linked, 1.2, (np.array([3.0, 3.0]), np.array([0.2, 0.0]), None, None))
    h = 0.2 if hold == "linear" else 0.0
    np.testing.assert_allclose(y, [(4.0 + 1.0 * h - 1.0) - 3.0, (3.0 + 0.5 * h) - 3.0])
    np.testing.assert_allclose(z, [1.0 - 0.2, 0.5])


def _events_between(sc, t0, t1, seed=2):
    """Each robot's events from t0 to t1, and the world at t1."""
    w = World(sc, seed)
    start = None
    for k in range(int(round(t1 / sc.sim.dt))):
        if k == int(round(t0 / sc.sim.dt)):
            start = [nd.core.trigger.events for nd in w.nodes]
        w.step()
    return [nd.core.trigger.events - s for nd, s in zip(w.nodes, start)], w


def test_a_team_moving_at_speed_broadcasts_less_with_the_linear_hold():
    """From 1 s to 3 s the team cruises toward the source at 3 m/s: a held state is wrong by
    v t at once, a moved-on one only by the change of velocity (measured: 425 events against 114)."""
    common = ("particle_filter.particles=300", "trigger.rule=floor", "consensus.own_state=current")
    zero, w = _events_between(short_case1(*common, "trigger.hold=zero"), 1.0, 3.0)
    linear, _ = _events_between(short_case1(*common, "trigger.hold=linear"), 1.0, 3.0)
    speeds = [np.hypot(*b.hand_velocity) for b in w.bodies]
    assert min(speeds) > 2.5  # the team was cruising
    assert all(lin * 2.5 < z for lin, z in zip(linear, zero)), (linear, zero)


def test_the_own_state_now_ends_the_chatter_of_a_converged_team():
    """Once converged, (35) on the robot's own broadcast state keeps the team accelerating on
    its own stale snapshot (events about every 1 / (beta n) s); its state now does not."""
    common = ("particle_filter.particles=300", "trigger.rule=floor", "trigger.hold=zero",
              "leader.step=1e-7")  # a leader that stays put: the team converges and stays
    counts = {}
    for own in ("broadcast", "current"):
        sc = short_case1(*common, f"consensus.own_state={own}", "sim.duration=4")
        counts[own], _ = _events_between(sc, 2.0, 4.0, seed=3)
    # the last 2 s: tens of events a second against a few
    assert all(b > 20 for b in counts["broadcast"]), counts
    assert all(c * 4 < b for c, b in zip(counts["current"], counts["broadcast"])), counts


@pytest.mark.parametrize("hold", ["linear", "zero"])
def test_the_per_tick_float_path_is_35_as_the_consensus_module_writes_it(hold):
    """RobotCore's (35) with moved-on neighbours against consensus.formation_errors on the positions
    moved on by hand, and the saturated control against alpha y + beta z scaled by hand."""
    from qbot_runtime.algorithm.consensus import consensus_control, formation_errors

    core = _core(f"trigger.hold={hold}", "consensus.u_max=3.0")  # robot 1 hosts the leader
    core.neighbours.update(_msg(2, 1.0, (4.2, 3.1), (0.7, -0.4), 1), now=1.0)
    core.neighbours.update(_msg(3, 1.05, (2.9, 4.3), (-0.2, 0.9), 1), now=1.05)
    linked = list(core.neighbours)
    t, x, v = 1.1, np.array([3.05, 2.95]), np.array([0.3, 0.1])
    lx, lv = np.array([3.5, 3.4]), np.array([0.2, 0.2])
    y, z = core._formation_errors(linked, t, (x, v, lx, lv))
    moved = [(np.asarray(n.msg.position) + (np.asarray(n.msg.velocity) * (t - n.state_received)
                                            if hold == "linear" else 0.0),
              n.msg.velocity, core.offsets[n.sender], 1.0) for n in linked]
    ry, rz = formation_errors(x, v, core.offset, moved, (lx, lv, core.sc.leader.offset, 1.0))
    np.testing.assert_allclose(y, ry, rtol=0, atol=1e-15)
    np.testing.assert_allclose(z, rz, rtol=0, atol=1e-15)
    u = consensus_control(y, z, core.alpha, core.beta, core.sc.consensus.u_max)
    raw = core.alpha * np.asarray(ry) + core.beta * np.asarray(rz)
    assert np.hypot(*raw) > 3.0
    np.testing.assert_allclose(u, raw * (3.0 / np.hypot(*raw)), rtol=0, atol=1e-14)
    assert np.hypot(*u) == pytest.approx(3.0)  # saturated
