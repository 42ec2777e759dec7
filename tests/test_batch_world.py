"""The batch world: reproducible, World's numbers tick for tick, the same statistics, fallbacks."""

import dataclasses

import numpy as np
import pytest

from qbot_runtime.config.scenario import RobotSection, grid_team
from qbot_runtime.errors import ConfigError
from sim_backend.batch.batch_world import BatchWorld, run_batch, supports
from sim_backend.inprocess.world import World
from sim_backend.runs import run_once

from .conftest import short_case1


def _compare_ticks(sc, seed, ticks, tol=1e-6, out=None):
    """Step World and BatchWorld side by side; every per-tick quantity must agree."""
    w, b = World(sc, seed), BatchWorld(sc, seed)
    if out is not None:
        out.append(b)
    fired_total = 0
    worst = 0.0
    for k in range(ticks):
        outs = w.step()
        b.step()
        fired = np.array([o.broadcast is not None for o in outs])
        assert np.array_equal(fired, b.fired), f"trigger decisions differ at tick {k}"
        fired_total += int(fired.sum())
        pairs = [
            (np.array([o.hand for o in outs]), b.hand),
            (np.array([o.hand_velocity for o in outs]), b.hand_velocity),
            (np.array([o.estimate for o in outs]), b.estimate),
            (np.array([o.fused for o in outs]), b.fused),
            (np.array([o.u for o in outs]), b.u),
            (np.array([o.tau for o in outs]), b.tau),
            (np.array([(q.x, q.y, q.theta, q.nu, q.omega) for q in w.bodies]), b.body),
        ]
        for ref, got in pairs:
            worst = max(worst, float(np.max(np.abs(ref - got))))
        assert worst <= tol, f"tick {k}: max difference {worst}"
        # each cloud's spread (what the fusion weighs by): the same sums, so the same bits
        assert [nd.core.pf.spread for nd in w.nodes] == b.spread.tolist(), f"tick {k}: spreads differ"
        # ||M|| of (17) on each robot's view: the same matrix, so the same bits
        m_world = [nd.core.m_norm for nd in w.nodes]
        assert m_world == b.m_norm.tolist(), f"tick {k}: ||M|| {m_world} against {b.m_norm.tolist()}"
        # g_i itself goes through math.hypot (Python's) here and libm's hypot there
        np.testing.assert_allclose([o.g for o in outs], b.g, rtol=1e-12, atol=tol)
        # the dynamic rule's internal variable follows g_i, so it inherits g_i's tolerance
        np.testing.assert_allclose([nd.core.trigger.eta for nd in w.nodes], b.eta, rtol=1e-9, atol=tol)
        informed = b.informed
        lead = np.array([o.leader if o.leader is not None else (np.nan, np.nan) for o in outs])
        np.testing.assert_allclose(lead[informed], b.leader_positions()[informed], rtol=0, atol=tol)
        assert np.all(np.isnan(b.leader_positions()[~informed]))
    assert [nd.core.trigger.events for nd in w.nodes] == b.events.tolist()
    # the recorded event times too (they feed the inter-event distributions of qbot sim --json)
    assert [len(t) for t in w.event_t] == [len(k) for k in b.event_ticks] == b.events.tolist()
    np.testing.assert_allclose(np.concatenate(w.event_t), np.concatenate(b.event_ticks) * b.dt, rtol=0, atol=1e-12)
    assert [nd.core.pf.resamples for nd in w.nodes] == b.pf_resamples.tolist()
    assert [nd.core.pf.reseeds for nd in w.nodes] == b.pf_reseeds.tolist()
    assert [nd.radio.counters.received for nd in w.nodes] == b.radio_received.tolist()
    assert [sum(e.lost for e in nd.core.neighbours) for nd in w.nodes] == \
        (b.lost * b.have).sum(axis=1).tolist()
    return fired_total, worst


def test_same_seed_is_bit_identical_and_another_seed_is_not():
    sc = short_case1("sim.duration=0.4", "particle_filter.particles=500")
    a, c = run_batch(sc, 7), run_batch(sc, 8)
    b = run_batch(sc, 7)
    assert a.fre == b.fre and a.le == b.le and a.events == b.events
    for name in ("body", "hand", "fused", "leader", "le_t"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.counters == b.counters
    assert a.le != c.le
    bb1 = run_batch(sc, 7, noise_streams="batch")
    bb2 = run_batch(sc, 7, noise_streams="batch")
    np.testing.assert_array_equal(bb1.fused, bb2.fused)
    assert bb1.le != a.le  # the batch noise stream is a different run


def test_matches_world_tick_for_tick_on_case1():
    sc = short_case1("particle_filter.particles=1000")
    fired, worst = _compare_ticks(sc, seed=3, ticks=400)
    assert fired > 3  # the comparison covered broadcasts, not only the first announcement
    assert worst == 0.0  # states in fact bit for bit (see the batch_world docstring for the limits)


def test_matches_world_with_the_dynamic_trigger():
    sc = short_case1("particle_filter.particles=500", "trigger.rule=dynamic", "trigger.theta=0.01",
                     "trigger.decay=0.5", "trigger.eta0=0.002")
    out = []
    fired, worst = _compare_ticks(sc, seed=4, ticks=600, out=out)
    assert fired > 3 and worst == 0.0
    assert np.all(out[0].eta > 0.0)  # the variable moved away from eta0 and stayed >= 0


@pytest.mark.parametrize("variant", [
    ("consensus.own_state=broadcast", "trigger.hold=zero", "trigger.rule=floor", "fusion.weights=equal"),  # as printed
    ("fusion.share=fused", "fusion.min_spread=0.5"),
    ("consensus.own_state=broadcast", "trigger.hold=linear", "trigger.horizon=0.05"),
    ("consensus.own_state=current", "trigger.hold=zero", "trigger.rule=literal"),
])
def test_matches_world_on_each_reading_of_35_and_17(variant):
    sc = short_case1("particle_filter.particles=300", "radio.loss=0.2", "radio.latency=0.003", *variant)
    fired, worst = _compare_ticks(sc, seed=6, ticks=500)
    assert fired > 5 and worst == 0.0


def test_matches_world_when_the_detector_reseeds():
    """A gate so tight that the team keeps leaving estimates out: the detector re-seeds, in
    both simulators on the same ticks with the same draws."""
    sc = short_case1("particle_filter.particles=300", "fusion.gate=0.2", "particle_filter.reseed_after=3")
    out = []
    fired, worst = _compare_ticks(sc, seed=5, ticks=400, out=out)
    assert worst == 0.0 and out[0].pf_reseeds.sum() > 3


def test_matches_world_with_loss_latency_timeouts_and_unsorted_ids():
    """Loss draws, delayed delivery, expiry, a robot out of range, ids not in list order,
    one informed robot, fused estimates in the packets."""
    base = short_case1("particle_filter.particles=300", "radio.loss=0.3", "radio.latency=0.002",
                       "radio.neighbour_timeout=0.02", "fusion.share=fused",
                       "particle_filter.predict_noise=gaussian", "trigger.min_interval=0.002")
    robots = [RobotSection(id=5, position=(3.0, 3.0), offset=(0.0, 0.0)),
              RobotSection(id=2, position=(4.0, 3.0), offset=(1.0, 0.0)),
              RobotSection(id=9, position=(3.0, 4.0), offset=(0.0, 1.0)),
              RobotSection(id=4, position=(4.0, 4.0), offset=(1.0, 1.0)),
              RobotSection(id=7, position=(20.0, 20.0), offset=(2.0, 2.0))]
    sc = dataclasses.replace(base, robots=robots,
                             leader=dataclasses.replace(base.leader, informed=[2]))
    fired, _ = _compare_ticks(sc, seed=11, ticks=300)
    assert fired > 10


def test_matches_world_on_a_grid_team():
    sc = grid_team(short_case1("particle_filter.particles=200"), 12, spacing=1.5)
    _compare_ticks(sc, seed=2, ticks=150)


def test_matches_world_when_a_link_inside_a_view_flips():
    """Robots 2 and 3 sit 3 m from robot 1, 4.97 m from each other, and their formation
    offsets open the angle: the link 2-3 breaks while both stay linked to robot 1. Robot 1's
    ||M|| of (17) must follow that flip of a pair in its view (which the batch world
    re-evaluates only once the view's positions have moved by their slack)."""
    import math

    base = short_case1("particle_filter.particles=200")
    a0, a1 = math.radians(55.5), math.radians(60.0)
    robots = [RobotSection(id=1, position=(10.0, 10.0), offset=(0.0, 0.0))]
    for sign, rid in ((1, 2), (-1, 3)):
        robots.append(RobotSection(id=rid, position=(10.0 + 3 * math.cos(a0), 10.0 + sign * 3 * math.sin(a0)),
                                   offset=(3 * math.cos(a1), sign * 3 * math.sin(a1))))
    sc = dataclasses.replace(base, robots=robots)
    worlds = []
    ticks = 1500
    _compare_ticks(sc, seed=4, ticks=ticks, out=worlds)
    b = worlds[0]
    d23 = float(np.hypot(*(b.rpos[0, 1] - b.rpos[0, 2])))
    assert d23 > 5.0  # as robot 1 last heard them, 2 and 3 are out of each other's range
    assert b.m_computed >= 2  # robot 1's view took a second pattern


def test_matches_world_when_a_robot_joins_a_view_and_its_links_then_change():
    """Robots 1 and 2 are linked, robot 3 drives into range and on towards robot 2: the
    join must spend the view's slack budget (a one-member view has none to compare), so
    the link 2-3 that closes later is seen in robot 1's ||M||."""
    base = short_case1("particle_filter.particles=200", "leader.step=0.000000001", "trigger.heartbeat=0.02")
    robots = [RobotSection(id=1, position=(10.0, 10.0), velocity=(0.0, 0.0), offset=(0.0, 0.0)),
              RobotSection(id=2, position=(13.0, 10.0), velocity=(0.0, 0.0), offset=(3.0, 0.0)),
              RobotSection(id=3, position=(11.0, 15.3), velocity=(0.0, -0.4), offset=(1.0, 3.0))]
    sc = dataclasses.replace(base, robots=robots, leader=dataclasses.replace(base.leader, informed=[2]))
    worlds = []
    _compare_ticks(sc, seed=1, ticks=1500, out=worlds)
    b = worlds[0]
    assert b.linked[0, 2] and b.view_adj[0, 1, 2]  # 3 joined robot 1's view, and 2-3 linked


def test_statistics_agree_with_world_over_seeds():
    """Batch noise streams make other samples of the same process: over 8 seeds of a
    shortened case 1 (4 s, N = 2000) the mean fre_i agree within 1 percentage point and the
    mean LE_i within 1.5 m (about 6 and 3 standard errors of the difference measured)."""
    sc = short_case1("sim.duration=4.0")
    seeds = range(8)
    w = [run_once(sc, s) for s in seeds]
    b = [run_batch(sc, s, noise_streams="batch") for s in seeds]
    fre_w, fre_b = np.mean([r.fre for r in w], axis=0), np.mean([r.fre for r in b], axis=0)
    le_w, le_b = np.mean([r.le for r in w], axis=0), np.mean([r.le for r in b], axis=0)
    assert np.all(np.abs(fre_w - fre_b) < 1.0), (fre_w, fre_b)
    assert np.all(np.abs(le_w - le_b) < 1.5), (le_w, le_b)
    assert np.all((fre_b > 1.0) & (fre_b < 60.0)) and np.all(le_b < 5.0)


def test_team_ends_nearer_the_source():
    sc = short_case1()
    r = run_batch(sc, seed=3)
    start, end = r.start_distance(sc.source), r.end_distance(sc.source)
    assert np.all(end < start - 3.0), (start, end)
    assert all(e > 0 for e in r.events) and all(s == sc.steps for s in r.samples)
    assert min(r.counters["radio_received"]) > 0
    assert np.all(np.isfinite(r.le_t)) and r.t[0] == 0.0 and r.t[-1] == pytest.approx(sc.sim.duration)


@pytest.mark.parametrize("override, key", [
    ("estimator.mode=kalman", "estimator.mode"),
    ("mocap.rate=120", "mocap.rate"),
    ("mocap.noise_position=0.001", "mocap.noise_position"),
    ("mocap.noise_yaw=0.01", "mocap.noise_yaw"),
    ("mocap.latency=0.01", "mocap.latency"),
    ("mocap.drop_probability=0.1", "mocap.drop_probability"),
    ("sensor.rate=100", "sensor.rate"),
    ("radio.latency=0.0015", "radio.latency"),
])
def test_unsupported_scenarios_raise_config_error_naming_the_key(override, key):
    sc = short_case1(override)
    ok, reason = supports(sc)
    assert not ok and reason.startswith(key)
    with pytest.raises(ConfigError) as err:
        BatchWorld(sc, 0)
    assert err.value.key == key


def test_supported_scenarios():
    assert supports(short_case1()) == (True, "")
    assert supports(short_case1("mocap.rate=2000", "sensor.rate=4000", "radio.latency=0.003"))[0]
    with pytest.raises(ConfigError):
        BatchWorld(short_case1(), 0, noise_streams="fast")


def test_view_matrix_is_the_leader_matrix_robotcore_builds():
    """The compiled builder of a view's M gives the very floats of leader_matrix on the same
    view: the robot first, adjacent to all it hears, then the linked robots by id."""
    from qbot_runtime.algorithm.graph import leader_matrix
    from sim_backend.batch import batch_kernels as K

    rng = np.random.default_rng(11)
    n = 9
    order = np.argsort(rng.permutation(n), kind="stable").astype(np.int64)
    out = np.full((n + 1, n + 1), np.nan)
    for _ in range(50):
        linked = rng.random((n, n)) < 0.5
        adj = rng.random((n, n, n)) < 0.5
        adj = adj | adj.transpose(0, 2, 1)
        informed = rng.random(n) < 0.4
        i = int(rng.integers(n))
        linked[i, i] = False
        k = K.view_matrix(i, linked, adj, informed, order, out)
        lk = [int(j) for j in order if linked[i, j]]
        a = np.ones((len(lk) + 1, len(lk) + 1))
        a[1:, 1:] = adj[i][np.ix_(lk, lk)]
        np.fill_diagonal(a, 0.0)
        b = [float(informed[i])] + [float(informed[j]) for j in lk]
        assert k == len(lk) + 1
        assert out[:k, :k].tobytes() == leader_matrix(a, b).tobytes()


def _relabelled(sc, first_id, step):
    """``sc`` with robot k's id first_id + step k (the same order), the informed list mapped."""
    new = {r.id: first_id + step * k for k, r in enumerate(sc.robots)}
    robots = [dataclasses.replace(r, id=new[r.id]) for r in sc.robots]
    leader = dataclasses.replace(sc.leader, informed=[new[i] for i in sc.leader.informed])
    return dataclasses.replace(sc, robots=robots, leader=leader)


def test_ids_over_the_radios_run_in_the_batch_world_as_the_same_team(tmp_path):
    """Ids above 254 (no MAVLink system id) label robots only: the batch world gives a team so
    labelled exactly the run of the same team with ids 1..n (the ids cross 256, so a one-byte
    id anywhere would reorder them), and whatever needs World refuses it, naming the key."""
    small = grid_team(short_case1("particle_filter.particles=200", "sim.duration=0.15"), 12, spacing=1.5)
    big = _relabelled(small, 250, 7)  # 250, 257, ... 327: as one byte 250, 1, 8, ...
    a, b = run_once(small, 5), run_once(big, 5)
    assert b.ids == [250 + 7 * k for k in range(12)]
    assert a.events == b.events and sum(b.events) > 12
    assert a.le == b.le and a.fre == b.fre
    np.testing.assert_array_equal(a.fused, b.fused)
    with pytest.raises(ConfigError, match=r"robots\.1\.id: robot id 257 is over 254"):
        World(big, 5)
    with pytest.raises(ConfigError, match=r"robots\.1\.id: robot id 257 is over 254: sim.backend 'world'"):
        run_once(dataclasses.replace(big, sim=dataclasses.replace(big.sim, backend="world")), 5)
    with pytest.raises(ConfigError, match="batch simulator only, and it cannot run this: trial logs"):
        run_once(big, 5, log_dir=tmp_path / "logs")  # trial logs come from World
    assert not (tmp_path / "logs").exists()
    kalman = _relabelled(grid_team(short_case1("estimator.mode=kalman"), 12, spacing=1.5), 250, 7)
    with pytest.raises(ConfigError, match="batch simulator only, and it cannot run this: estimator.mode"):
        run_once(kalman, 5)


def test_a_team_of_three_hundred_robots_runs_in_the_batch_world():
    from qbot_runtime.tools.bench import bench_scenario

    sc = bench_scenario(300, 50, duration=0.01)
    assert len(sc.robots) == 300 and sc.robots[-1].id == 300
    w = BatchWorld(sc, 1, threads=1)
    r = w.run()
    assert len(r.events) == len(r.ids) == 300
    assert w.radio_received.min() > 0  # every robot hears its grid neighbours


def test_bounded_m_caches_change_no_number(monkeypatch):
    """The ||M|| caches keep a bounded set of view patterns: with room for one the same run is
    computed (the patterns that come back computed again, the same bits)."""
    import sim_backend.batch.batch_world as bw

    # on a 1 m grid pairs sit 5 m apart, on the edge of the range: links flicker, patterns recur
    sc = grid_team(short_case1("particle_filter.particles=100", "sim.duration=0.3"), 36, spacing=1.0)
    roomy = BatchWorld(sc, 4, threads=1)
    r1 = roomy.run()
    monkeypatch.setattr(bw, "M_CACHE_BYTES", 1)
    tight = BatchWorld(sc, 4, threads=1)
    r2 = tight.run()
    assert tight.m_computed > roomy.m_computed > 0
    assert len(tight._view_cache) == len(tight._m_cache) == 1  # the budget and one entry
    assert r1.le == r2.le and r1.events == r2.events
    np.testing.assert_array_equal(r1.fused, r2.fused)
