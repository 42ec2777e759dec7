"""Eqs. (16)-(17), (35)/(18), (8)/(32), (36)."""

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from qbot_runtime.config.scenario import TriggerSection
from qbot_runtime.algorithm.consensus import consensus_control, formation_errors
from qbot_runtime.algorithm.event_trigger import EventTrigger, communication_frequency, trigger_function
from qbot_runtime.algorithm.leader import VirtualLeader

Z = (0.0, 0.0)


def test_trigger_function_hand_computed():
    # ||M|| = 2, alpha = 1, beta = 2, gamma = 0.5
    # drift: 2 * ||(1*0.3 + 2*0.1, 1*0.4 + 2*0.1)|| = 2 * ||(0.5, 0.6)||
    # leader: 1 * ||(1*0.1 + 2*0, 0)|| = 0.1
    # threshold: 0.5 * (||(1, 0)|| * 1 + ||(0, 0.5)|| * 2) = 0.5 * (1 + 1) = 1
    g = trigger_function(2.0, 1.0, 2.0, 0.5, (0.3, 0.4), (0.1, 0.1), 1.0, (0.1, 0.0), Z, (1.0, 0.0), (0.0, 0.5))
    assert g == pytest.approx(2 * math.hypot(0.5, 0.6) + 0.1 - 1.0)
    # a_i0 = 0 removes the leader term; the floor is subtracted
    g0 = trigger_function(2.0, 1.0, 2.0, 0.5, (0.3, 0.4), (0.1, 0.1), 0.0, (5.0, 5.0), Z, (1.0, 0.0), (0.0, 0.5), floor=0.25)
    assert g0 == pytest.approx(2 * math.hypot(0.5, 0.6) - 1.0 - 0.25)


def _trigger(**kw):
    return EventTrigger(TriggerSection(**{"rule": "literal", "gamma": 0.5, **kw}), 1.0, 1.0)


@given(ex=st.floats(-2, 2), y=st.floats(-2, 2))
def test_trigger_fires_exactly_when_g_positive(ex, y):
    trig = _trigger()
    assert trig.decide(0.0, 1.0, Z, Z, 0.0, Z, Z, Z, Z)  # the first tick announces the robot
    fired = trig.decide(0.001, 1.0, (ex, 0.0), Z, 0.0, Z, Z, (y, 0.0), Z)
    # g = |ex| - 0.5 |y|
    assert trig.g == pytest.approx(abs(ex) - 0.5 * abs(y))
    assert fired == (trig.g > 0)


def test_trigger_min_interval_and_heartbeat():
    trig = _trigger(min_interval=0.01)
    big = (1.0, 0.0)
    assert trig.decide(0.0, 1.0, Z, Z, 0.0, Z, Z, Z, Z)
    assert not trig.decide(0.005, 1.0, big, Z, 0.0, Z, Z, Z, Z)  # g > 0 but too soon
    assert trig.decide(0.010, 1.0, big, Z, 0.0, Z, Z, Z, Z)
    hb = _trigger(heartbeat=0.5)
    assert hb.decide(0.0, 1.0, Z, Z, 0.0, Z, Z, (9.0, 0.0), Z)
    assert not hb.decide(0.499, 1.0, Z, Z, 0.0, Z, Z, (9.0, 0.0), Z)  # g < 0
    assert hb.decide(0.5, 1.0, Z, Z, 0.0, Z, Z, (9.0, 0.0), Z)  # heartbeat


def test_floor_rule_suppresses_small_drift():
    lit = _trigger()
    flo = EventTrigger(TriggerSection(rule="floor", floor=0.2, gamma=0.5), 1.0, 1.0)
    for trig in (lit, flo):
        trig.decide(0.0, 1.0, Z, Z, 0.0, Z, Z, Z, Z)
    assert lit.decide(1.0, 1.0, (0.1, 0.0), Z, 0.0, Z, Z, Z, Z)
    assert not flo.decide(1.0, 1.0, (0.1, 0.0), Z, 0.0, Z, Z, Z, Z)


def test_dynamic_rule_hand_computed():
    """eta' = -lambda eta - g_i by explicit Euler on the sample times; fire when theta g_i > eta."""
    trig = EventTrigger(TriggerSection(rule="dynamic", floor=1.0, gamma=0.5, theta=0.1, decay=2.0,
                                       eta0=0.05), 1.0, 1.0)
    assert trig.decide(0.0, 1.0, Z, Z, 0.0, Z, Z, (0.4, 0.0), Z)  # announces; h = 0: eta stays
    assert trig.eta == 0.05
    # g = |e_x| - 0.5 |y| - 1 = 1.1 - 0.2 - 1 = -0.1 < 0: no event, eta grows by 0.01 (0.1 - 2 0.05)
    assert not trig.decide(0.01, 1.0, (1.1, 0.0), Z, 0.0, Z, Z, (0.4, 0.0), Z)
    assert trig.eta == pytest.approx(0.05 - 0.01 * (2.0 * 0.05 - 0.1))
    # g = 0.3 > 0 but theta g = 0.03 < eta = 0.05: the floor rule would fire, this one waits
    eta = trig.eta
    assert not trig.decide(0.02, 1.0, (1.5, 0.0), Z, 0.0, Z, Z, (0.4, 0.0), Z)
    assert trig.eta == pytest.approx(eta - 0.01 * (2.0 * eta + 0.3))
    # g = 1.3: theta g = 0.13 > eta: fires; eta then advances with the drift zeroed (g = -0.2 - 1)
    eta = trig.eta
    assert trig.decide(0.03, 1.0, (2.5, 0.0), Z, 0.0, Z, Z, (0.4, 0.0), Z)
    assert trig.eta == pytest.approx(eta - 0.01 * (2.0 * eta - 1.2))
    assert trig.events == 2


@given(rate=st.floats(0.5, 50.0), theta=st.floats(1e-3, 1.0), decay=st.floats(0.01, 10.0))
def test_dynamic_rule_waits_at_least_as_long_as_the_floor_rule(rate, theta, decay):
    """On a drift growing linearly from each event (g_i = rate tau - epsilon), the first event of the
    dynamic rule never comes before the floor rule's (Girard 2015, Theorem 1), and eta stays >= 0."""
    flo = EventTrigger(TriggerSection(rule="floor", floor=1.0), 1.0, 1.0)
    dyn = EventTrigger(TriggerSection(rule="dynamic", floor=1.0, theta=theta, decay=decay), 1.0, 1.0)
    first = {}
    for name, trig in (("floor", flo), ("dynamic", dyn)):
        trig.decide(0.0, 1.0, Z, Z, 0.0, Z, Z, Z, Z)
        last = 0.0
        for k in range(1, 20_000):
            t = k * 1e-3
            if trig.decide(t, 1.0, (rate * (t - last), 0.0), Z, 0.0, Z, Z, Z, Z):
                first.setdefault(name, []).append(t - last)
                last = t
            assert trig.eta >= 0.0
            if len(first.get(name, ())) == 3:
                break
    assert first["dynamic"][0] >= first["floor"][0] - 1e-9
    # and over three events it has waited longer in total unless theta makes it the floor rule
    assert sum(first["dynamic"]) >= sum(first["floor"]) - 3e-3


def test_communication_frequency_eq36():
    assert communication_frequency(25, 1000) == pytest.approx(2.5)
    assert communication_frequency(0, 0) == 0.0
    trig = _trigger()
    for k in range(4):
        trig.decide(k * 0.001, 1.0, Z, Z, 0.0, Z, Z, (1.0, 0.0), Z)
    assert trig.events == 1 and trig.samples == 4 and trig.frequency == pytest.approx(25.0)


def test_consensus_eq35_hand_computed():
    # robot i at (0,0) with offset (0,0); neighbour j at (2,1) with offset (1,0); leader at (1,1), d0 = (0.5, 0.5)
    y, z = formation_errors((0.0, 0.0), (0.1, 0.0), (0.0, 0.0),
                            [((2.0, 1.0), (0.3, 0.2), (1.0, 0.0), 1.0)],
                            ((1.0, 1.0), (0.0, 0.0), (0.5, 0.5), 1.0))
    # y = ((2-1) - 0) + ((1-0.5) - 0), ((1-0) - 0) + ((1-0.5) - 0) = (1.5, 1.5)
    # z = (0.3-0.1) + (0-0.1), (0.2-0) + (0-0) = (0.1, 0.2)
    assert y.tolist() == pytest.approx([1.5, 1.5]) and z.tolist() == pytest.approx([0.1, 0.2])
    u = consensus_control(y, z, 17.0, 22.0)
    assert u.tolist() == pytest.approx([17 * 1.5 + 22 * 0.1, 17 * 1.5 + 22 * 0.2])


def test_consensus_eq18_with_zero_offsets_and_saturation():
    y, z = formation_errors((1.0, 0.0), (0.0, 0.0), (0.0, 0.0), [((3.0, 0.0), (1.0, 0.0), (0.0, 0.0), 1.0)])
    assert y.tolist() == [2.0, 0.0] and z.tolist() == [1.0, 0.0]
    u = consensus_control(y, z, 1.0, 1.0, u_max=1.5)
    assert np.hypot(*u) == pytest.approx(1.5) and u[1] == 0.0


def test_leader_per_sample_step_reading():
    # x0 <- x0 + lambda (p - x0) per sample: lambda = 0.001, dt = 0.001 -> v0 = 1.0 (p - x0)
    lead = VirtualLeader((0.0, 0.0), 0.001, 0.001, 10.0, "per_sample")
    lead.step((1.0, 2.0), 0.001)
    assert lead.v.tolist() == pytest.approx([1.0, 2.0])
    assert lead.x.tolist() == pytest.approx([0.001, 0.002])
    lit = VirtualLeader((0.0, 0.0), 0.001, 0.001, 10.0, "per_second")
    lit.step((1.0, 2.0), 0.001)
    assert lit.v.tolist() == pytest.approx([0.001, 0.002])


def test_leader_saturates_and_ignores_nan():
    lead = VirtualLeader((0.0, 0.0), 0.001, 0.001, 3.0)
    lead.step((30.0, 40.0), 0.001)
    assert np.hypot(*lead.v) == pytest.approx(3.0)
    x = lead.x.copy()
    lead.step((math.nan, 1.0), 0.001)
    assert lead.x.tolist() == x.tolist()
