"""Rows shared over threads: every row once per tick, the same numbers for any thread count."""

import gc
import threading
import time

import numba
import numpy as np
import pytest

from sim_backend.batch.batch_world import run_batch
from sim_backend.batch.row_threads import RowThreads, ThreadChoice, claim, finish, row_done

from .conftest import short_case1


@numba.njit(nogil=True)
def _row(i, tick, hits, who, me):
    x = 0.0
    for k in range(20000):  # a few us: long enough for a helper to wake within a tick
        x += k * 1e-9
    tick[0] = x
    hits[i] += 1
    who[i] = me


@numba.njit(nogil=True)
def _rows(ctrl, helper, tick, hits, who):
    n = hits.shape[0]
    i = claim(ctrl, n, helper)
    while i >= 0:
        _row(i, tick, hits, who, 1 if helper else 0)
        row_done(ctrl)
        i = claim(ctrl, n, helper)
    finish(ctrl, n, helper)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_every_row_is_done_once_per_tick(threads):
    hits, who, tick = np.zeros(37, np.int64), np.full(37, -1), np.zeros(1)
    with RowThreads(_rows, (tick, hits, who), threads) as rt:
        for k in range(1, 301):
            rt.run()
            assert np.all(hits == k), f"tick {k}: rows done {hits.tolist()}"
    if threads == 1:
        assert np.all(who == 0)


def test_a_sleeping_helper_is_woken_and_helpers_stop():
    hits, who, tick = np.zeros(64, np.int64), np.full(64, -1), np.zeros(1)
    before = threading.active_count()
    rt = RowThreads(_rows, (tick, hits, who), 2)
    assert threading.active_count() == before + 1
    rt.run()
    time.sleep(0.05)  # idle far past the spin: the helper sleeps on its Event
    helped = 0
    for k in range(200):
        who.fill(-1)
        rt.run()
        helped += int((who == 1).sum())
    assert np.all(hits == 201) and helped > 0  # the helper came back and took rows
    rt.close()
    rt.close()
    assert threading.active_count() == before
    with pytest.raises(RuntimeError):
        rt.run()
    RowThreads(_rows, (tick, hits, who), 2)  # dropped at once: garbage collection stops it
    gc.collect()
    assert threading.active_count() == before


def test_bad_thread_counts_are_refused():
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError):
            RowThreads(_rows, (), bad)


def test_solo_ticks_are_done_by_the_caller_alone():
    hits, who, tick = np.zeros(40, np.int64), np.full(40, -1), np.zeros(1)
    with RowThreads(_rows, (tick, hits, who), 2) as rt:
        rt.solo = True
        for k in range(1, 51):
            who.fill(-1)
            rt.run()
            assert np.all(hits == k) and np.all(who == 0)
        rt.solo = False  # and the helper takes rows again afterwards
        helped = 0
        for _ in range(200):
            rt.run()
            helped += int((who == 1).sum())
        assert np.all(hits == 250) and helped > 0


def test_thread_choice_keeps_the_helpers_only_while_they_are_faster():
    """Whole-tick times fed in: the choice follows the faster mode, probe after probe."""
    hits, who, tick = np.zeros(8, np.int64), np.full(8, -1), np.zeros(1)
    with RowThreads(_rows, (tick, hits, who), 2) as rt:
        choice = ThreadChoice(rt, window=5, rounds=2, every=30)
        cost = {True: 1000, False: 1500}  # ns a tick alone / with the helpers
        seen = []
        for _ in range(20):  # the first probe: 2 windows of each mode
            seen.append(rt.solo)
            choice.tick(cost[rt.solo])
        assert seen.count(True) == seen.count(False) == 10
        assert rt.solo and choice.threads == 1 and choice.probes == 1
        assert choice.speedup == pytest.approx(1000 / 1500)
        assert choice.describe().startswith("1 thread of 2")
        cost = {True: 1000, False: 600}  # the load went away: helpers pay again
        for _ in range(30):
            assert rt.solo  # kept until the next probe
            choice.tick(cost[rt.solo])
        for _ in range(10):  # the next probe: one window of each
            choice.tick(cost[rt.solo])
        assert not rt.solo and choice.threads == 2 and choice.probes == 2
        assert choice.describe().startswith("2 threads: 1.67x")
    single = RowThreads(_rows, (tick, hits, who), 1)
    alone = ThreadChoice(single)
    alone.tick(5)
    assert not single.solo and alone.threads == 1 and alone.describe() == "1 thread"


def test_batch_world_says_how_many_threads_it_used():
    sc = short_case1("sim.duration=0.7", "particle_filter.particles=300")  # past the first probe
    from sim_backend.batch.batch_world import BatchWorld

    w = BatchWorld(sc, 5, threads=2)
    try:
        w.run()
        assert w.thread_choice.probes >= 1 and w.threads_used in (1, 2)
        assert w.thread_note.startswith(f"{w.threads_used} thread")
    finally:
        w.close()


def test_batch_world_numbers_do_not_depend_on_threads():
    sc = short_case1("sim.duration=0.3", "particle_filter.particles=700")
    one, two = run_batch(sc, 5, threads=1), run_batch(sc, 5, threads=2)
    for name in ("body", "fused", "le_t"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    assert one.events == two.events and one.counters == two.counters


def _helpers_waiting(rt) -> int:
    """How many of rt's helper threads are blocked in Event.wait right now."""
    import sys

    frames = sys._current_frames()
    waiting = 0
    for th in threading.enumerate():
        if not th.name.startswith("rows-") or th.ident not in frames:
            continue
        f = frames[th.ident]
        while f is not None:
            if f.f_code.co_name == "wait" and f.f_code.co_filename.endswith("threading.py"):
                waiting += 1
                break
            f = f.f_back
    return waiting


def test_a_sleeping_helper_is_always_counted_so_a_post_wakes_it():
    """With several helpers, one may sleep while another spins on: every helper blocked on
    its Event must be counted in ASLEEP, or posts stop waking it and its share is lost for
    as long as ticks keep coming (found with 3 threads: a shared flag was cleared by the
    other helper)."""
    from sim_backend.batch.row_threads import ASLEEP

    rng = np.random.default_rng(0)
    hits, who, tick = np.zeros(48, np.int64), np.full(48, -1), np.zeros(1)
    with RowThreads(_rows, (tick, hits, who), 3) as rt:
        for k in range(400):
            rt.run()
            if rng.random() < 0.15:
                time.sleep(float(rng.uniform(0.0005, 0.004)))  # around the ~1 ms spin
            waiting = _helpers_waiting(rt)
            assert waiting <= rt.ctrl[ASLEEP], f"tick {k}: {waiting} helpers wait, {rt.ctrl[ASLEEP]} counted"
        assert np.all(hits == 400)
