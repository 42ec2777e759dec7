"""Eq. (9), M, and the fusion (15) with given adjacency."""

from pathlib import Path

import numpy as np
import pytest

from qbot_runtime.algorithm.fusion import fuse, fuse_all
from qbot_runtime.algorithm.graph import adjacency_by_range, laplacian, leader_matrix, spectral_norm


def test_laplacian_of_a_path_hand_computed():
    a = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    assert laplacian(a).tolist() == [[1, -1, 0], [-1, 2, -1], [0, -1, 1]]
    assert laplacian(a).sum(axis=1).tolist() == [0, 0, 0]


def test_laplacian_ignores_self_loops():
    a = np.array([[1, 1], [1, 1]])
    assert laplacian(a).tolist() == [[1, -1], [-1, 1]]


def test_leader_matrix_and_norm():
    a = np.ones((3, 3)) - np.eye(3)
    M = leader_matrix(a, [1, 0, 0])
    assert M.tolist() == [[3, -1, -1], [-1, 2, -1], [-1, -1, 2]]
    # complete graph of 3 with every robot informed: M = 4 I - J, eigenvalues 1, 4, 4
    assert spectral_norm(leader_matrix(a, [1, 1, 1])) == pytest.approx(4.0)


def test_spectral_norm_is_the_largest_singular_value():
    """The symmetric path (eigenvalues) agrees with the SVD on random views, leader links and
    all, and on symmetric matrices with negative eigenvalues; others take the SVD."""
    rng = np.random.default_rng(5)
    for k in (1, 2, 5, 17, 40):
        for _ in range(5):
            a = adjacency_by_range(rng.uniform(0.0, 8.0, (k, 2)), 5.0)
            M = leader_matrix(a, (rng.random(k) < 0.3).astype(float))
            assert spectral_norm(M) == pytest.approx(np.linalg.svd(M, compute_uv=False)[0], rel=1e-13)
    S = np.array([[1.0, 2.0], [2.0, -2.0]])  # eigenvalues 2 and -3: the norm is 3
    assert spectral_norm(S) == pytest.approx(3.0, rel=1e-14)
    N = np.array([[0.0, 2.0], [0.0, 0.0]])  # not symmetric: eigenvalues 0, norm 2
    assert spectral_norm(N) == pytest.approx(2.0, rel=1e-14)
    assert spectral_norm(np.zeros((0, 0))) == 0.0


def test_adjacency_by_range():
    pos = np.array([[0, 0], [3, 0], [7, 0]])
    a = adjacency_by_range(pos, 5.0)
    assert a.tolist() == [[0, 1, 0], [1, 0, 1], [0, 1, 0]]


def test_fusion_eq15_hand_computed():
    est = np.array([[1.0, 1.0], [3.0, 5.0], [10.0, -2.0]])
    assert fuse(est, [1, 1, 0]).tolist() == [2.0, 3.0]
    assert fuse(est, [0, 1, 1]).tolist() == [6.5, 1.5]
    a = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    out = fuse_all(est, a, include_self=True)
    assert out[0].tolist() == [2.0, 3.0]
    assert out[1] == pytest.approx([14 / 3, 4 / 3])
    # a_ii = 0 leaves the robot's own estimate out, as (15) is printed
    assert fuse_all(est, a, include_self=False)[0].tolist() == [3.0, 5.0]
    assert np.all(np.isnan(fuse(est, [0, 0, 0])))


def test_components_and_a_team_that_starts_disconnected(capsys, tmp_path):
    import json

    from qbot_runtime.algorithm.graph import components, start_components
    from qbot_runtime.config.scenario import load_scenario
    from qbot_runtime.tools.cli import main

    a = np.zeros((5, 5), bool)
    a[0, 1] = a[1, 0] = a[1, 2] = a[2, 1] = True  # 0-1-2, then 3 and 4 alone
    assert components(a) == [[0, 1, 2], [3], [4]]
    root = Path(__file__).resolve().parents[1] / "config"
    assert start_components(load_scenario(root / "scenarios" / "disconnected_start.yaml")) == [[1], [2], [3]]
    assert start_components(load_scenario(root / "scenarios" / "sparse_chain.yaml")) == [[1, 2, 3, 4, 5]]
    out = tmp_path / "d.json"
    assert main(["sim", str(root / "scenarios" / "disconnected_start.yaml"), "--quiet", "--json", str(out),
                 "--set", "sim.duration=0.1", "--set", "particle_filter.particles=200"]) == 0
    assert "the team starts disconnected: 3 groups" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["connected_at_start"] is False and doc["start_groups"] == [[1], [2], [3]]


def test_fusion_by_spread_is_inverse_variance_with_a_floor():
    from qbot_runtime.algorithm.fusion import fuse_by_spread

    # own (0, 0) spread 0.1; heard (1, 0) spread 0.2 and (0, 3) spread 1.0: weights 100, 25, 1
    fused, spread, _ = fuse_by_spread((0.0, 0.0), 0.1, [((1.0, 0.0), 0.2), ((0.0, 3.0), 1.0)], True, 0.05)
    np.testing.assert_allclose(fused, [25.0 / 126.0, 3.0 / 126.0])
    assert spread == pytest.approx(126.0 ** -0.5)
    # a collapsed cloud counts as min_spread: weights 400 (0.05) and 100, not 1e6 and 100
    fused, _, _ = fuse_by_spread((0.0, 0.0), 0.001, [((1.0, 0.0), 0.1)], True, 0.05)
    np.testing.assert_allclose(fused, [100.0 / 500.0, 0.0])
    # without the own estimate, or alone
    fused, _, _ = fuse_by_spread((9.0, 9.0), 0.1, [((1.0, 0.0), 0.2), ((3.0, 0.0), 0.2)], False, 0.05)
    np.testing.assert_allclose(fused, [2.0, 0.0])
    fused, spread, _ = fuse_by_spread((9.0, 9.0), 0.1, [], False, 0.05)
    assert fused.tolist() == [9.0, 9.0] and spread == pytest.approx(0.1)


def test_fusion_by_spread_falls_back_to_15_when_a_spread_was_not_sent():
    from qbot_runtime.algorithm.fusion import fuse_by_spread

    fused, spread, _ = fuse_by_spread((0.0, 0.0), 0.1, [((3.0, 0.0), None), ((0.0, 3.0), 0.2)], True, 0.05)
    np.testing.assert_allclose(fused, [1.0, 1.0])
    assert spread == 0.1


def test_one_wrong_wide_filter_no_longer_drags_the_team():
    """Three robots, one of whose clouds is 1.6 m off and 1.2 m wide (case 1, seed 1, measured):
    (15) gives every robot a third of the error; the weights by spread almost none of it."""
    from qbot_runtime.algorithm.fusion import fuse_by_spread

    good1, good3, bad = ((15.05, 15.0), 0.3), ((15.0, 15.04), 0.15), ((16.6, 15.0), 1.2)
    equal = fuse([good1[0], bad[0], good3[0]], [1, 1, 1])
    weighted, _, _ = fuse_by_spread(bad[0], bad[1], [good1, good3], True, 0.05)
    src = np.array([15.0, 15.0])
    assert np.hypot(*(equal - src)) > 0.5
    assert np.hypot(*(weighted - src)) < 0.1


def test_the_gate_leaves_out_a_collapsed_cloud_the_others_contradict():
    """A cloud collapsed 1.5 m from the source (spread 5 mm: at the floor, the heaviest
    weight) against two that agree: with the gate it is left out, whoever fuses."""
    from qbot_runtime.algorithm.fusion import fuse_by_spread

    bad, good2, good3 = ((16.5, 15.0), 0.005), ((15.02, 15.0), 0.1), ((15.0, 14.97), 0.12)
    src = np.array([15.0, 15.0])
    kept, _, left = fuse_by_spread(bad[0], bad[1], [good2, good3], True, 0.05, gate=0.0)
    assert np.hypot(*(kept - src)) > 1.0 and not left  # the collapsed cloud outweighs both
    fused, spread, left = fuse_by_spread(bad[0], bad[1], [good2, good3], True, 0.05, gate=3.0)
    assert left and np.hypot(*(fused - src)) < 0.05  # the bad robot itself takes the team's
    assert spread == pytest.approx((1 / 0.1 ** 2 + 1 / 0.12 ** 2) ** -0.5)
    fused, _, left = fuse_by_spread(good2[0], good2[1], [bad, good3], True, 0.05, gate=3.0)
    assert not left and np.hypot(*(fused - src)) < 0.05  # and a good one leaves it out too
    # two estimates that disagree: no majority, nothing left out
    fused, _, left = fuse_by_spread(bad[0], bad[1], [good2], True, 0.05, gate=3.0)
    assert not left and np.hypot(*(fused - src)) > 1.0
    # estimates that agree within their spreads: all kept, as without the gate
    agree = [((15.1, 15.0), 0.3), ((14.9, 15.1), 0.2)]
    a, _, _ = fuse_by_spread((15.0, 14.9), 0.25, agree, True, 0.05, gate=3.0)
    b, _, _ = fuse_by_spread((15.0, 14.9), 0.25, agree, True, 0.05, gate=0.0)
    assert a.tolist() == b.tolist()


def test_recent_cache_keeps_what_is_used_within_its_budget():
    from qbot_runtime.algorithm.graph import RecentCache

    cache = RecentCache(budget=10 * (8 + RecentCache.ENTRY_BYTES))  # ten keys of 8 bytes
    cache.put(b"hot-0000", 1.0)
    for k in range(1000):
        cache.put(k.to_bytes(8, "little"), float(k))
        assert cache.get(b"hot-0000") == 1.0  # used at every step: never dropped
        assert cache.held_bytes() <= 10 * (8 + RecentCache.ENTRY_BYTES) + 8 + RecentCache.ENTRY_BYTES
    assert cache.get((999).to_bytes(8, "little")) == 999.0  # the latest stay
    assert cache.get((3).to_bytes(8, "little")) is None  # the oldest went
    assert 2 <= len(cache) <= 11
    with pytest.raises(ValueError):
        RecentCache(0)
