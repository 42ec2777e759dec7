"""The in-process SIL: the team moves toward the source, seeds reproduce runs."""

import numpy as np

from sim_backend.inprocess.world import World
from sim_backend.runs import run_once

from .conftest import short_case1


def test_team_ends_nearer_the_source_than_it_started():
    sc = short_case1()
    r = run_once(sc, seed=3)
    start, end = r.start_distance(sc.source), r.end_distance(sc.source)
    assert np.all(end < start - 3.0), (start, end)  # 3 s at up to 3 m/s along the diagonal
    assert all(0 < f < 100 for f in r.fre)
    assert all(e > 0 for e in r.events) and all(s == sc.steps for s in r.samples)
    assert r.counters["radio_received"][0] > 0  # the robots hear each other
    assert np.all(np.isfinite(r.le_t))


def test_same_seed_same_numbers_different_seed_different_run():
    sc = short_case1("sim.duration=1.0")
    a, b, c = run_once(sc, 5), run_once(sc, 5), run_once(sc, 6)
    assert a.fre == b.fre and a.le == b.le
    np.testing.assert_array_equal(a.hand, b.hand)
    assert a.le != c.le


def test_formation_offsets_hold():
    """Hand positions keep the offsets d_i of (35) while they travel."""
    r = run_once(short_case1("sim.duration=4.0"), seed=1)
    end = r.hand[:, -1]
    np.testing.assert_allclose(end[1] - end[0], (1.0, 0.0), atol=0.15)
    np.testing.assert_allclose(end[2] - end[0], (0.0, 1.0), atol=0.15)


def test_out_of_range_robot_is_not_heard():
    sc = short_case1("sim.duration=0.2", "robots.2.position=[25, 25]")
    w = World(sc, 1)
    for _ in range(100):
        outs = w.step()
    assert [o.neighbours for o in outs] == [1, 1, 0]
    assert w.nodes[2].radio.counters.received == 0


def test_garbage_packets_are_dropped_and_counted():
    sc = short_case1("sim.duration=0.05")
    w = World(sc, 1)
    w.step()
    w.nodes[0].radio.inbox.append((0.0, -1.0, b"\x00garbage", "x"))
    w.step()
    assert w.nodes[0].bad_packets == 1
