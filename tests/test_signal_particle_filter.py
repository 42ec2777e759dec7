"""Eqs. (11)-(14), (33), (34), (38); resamplers."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from qbot_runtime.config.scenario import ArenaSection, ParticleFilterSection
from qbot_runtime.algorithm.particle_filter import ParticleFilter, paper_update
from qbot_runtime.algorithm.resampling import RESAMPLERS, effective_sample_size, multinomial, stratified, systematic
from qbot_runtime.algorithm.signal_model import SignalModel

ARENA = ArenaSection()


def test_field_hand_computed_natural_and_log10():
    m = SignalModel(log_base="e")
    # 10 ln(0.001) - 1.96 ln(2)
    assert m.mean((2.0, 0.0), (0.0, 0.0)) == pytest.approx(10 * math.log(0.001) - 1.96 * math.log(2.0))
    m10 = SignalModel(log_base="10")
    assert m10.mean((0.0, 10.0), (0.0, 0.0)) == pytest.approx(-30.0 - 1.96)
    # clamped at min_distance: finite at the source
    assert math.isfinite(m.mean((1.0, 1.0), (1.0, 1.0)))


def test_field_noise_is_uniform_on_0_sqrtR():
    m = SignalModel(noise_variance=5.0, noise="uniform")
    v = m.noise(np.random.default_rng(3), 200_000)
    assert v.min() >= 0.0 and v.max() <= math.sqrt(5.0)
    assert v.mean() == pytest.approx(math.sqrt(5.0) / 2, rel=0.01)
    assert SignalModel(noise_variance=0.0).noise(np.random.default_rng(0)) == 0.0  # eq. (38)


@pytest.mark.parametrize("name", sorted(RESAMPLERS))
def test_resamplers_are_seeded_and_in_range(name):
    w = np.random.default_rng(1).random(1000)
    w /= w.sum()
    a = RESAMPLERS[name](w, np.random.default_rng(5))
    b = RESAMPLERS[name](w, np.random.default_rng(5))
    assert a.tolist() == b.tolist()
    assert a.min() >= 0 and a.max() < 1000 and len(a) == 1000


def test_resampler_round_off_guard():
    # weights whose cumulative sum rounds below 1: filterpy's systematic_resample can
    # index one past the end; ours must not, for any draw
    w = np.full(10, 0.1 - 1e-12)
    for seed in range(50):
        for f in (systematic, stratified, multinomial):
            assert f(w, np.random.default_rng(seed)).max() <= 9


def test_systematic_counts_within_one_of_expected():
    w = np.array([0.5, 0.25, 0.125, 0.125])
    idx = systematic(w, np.random.default_rng(0))
    counts = np.bincount(idx, minlength=4)
    assert np.all(np.abs(counts - 4 * w) <= 1)
    w = np.array([0.0, 1.0, 0.0])
    assert systematic(w, np.random.default_rng(0)).tolist() == [1, 1, 1]


def test_effective_sample_size():
    assert effective_sample_size(np.full(4, 0.25)) == pytest.approx(4.0)
    assert effective_sample_size(np.array([1.0, 0.0])) == pytest.approx(1.0)


def _pf(seed=0, use_numba=True, **kw):
    cfg = ParticleFilterSection(**{"particles": 2000, **kw})
    return ParticleFilter(cfg, ARENA, SignalModel(noise_variance=5.0), np.random.default_rng(seed), use_numba)


@settings(max_examples=40, deadline=None)
@given(x=st.floats(0, 30), y=st.floats(0, 30), reading=st.floats(-200, 50))
def test_weights_stay_a_distribution(x, y, reading):
    pf = _pf(particles=500)
    for _ in range(3):
        pf.update(np.array([x, y]), reading)
        assert np.all(pf.weights >= 0) and pf.weights.sum() == pytest.approx(1.0)
        assert np.all(np.isfinite(pf.estimate))
        assert np.all(pf.particles >= 0) and np.all(pf.particles <= 30)


@pytest.mark.parametrize("use_numba", [True, False], ids=["compiled", "numpy"])
def test_filter_literal_form_equals_paper_transcription(use_numba):
    """threshold 1 (resample every step), no roughening == (11)-(14) as printed, same draws."""
    pf = _pf(seed=7, use_numba=use_numba, particles=1000, resample_threshold=1.0, roughening=0.0, min_jitter=0.0)
    rng = np.random.default_rng(7)
    particles = rng.uniform(pf.lo, pf.hi, size=(1000, 2))
    np.testing.assert_array_equal(particles, pf.particles)
    model = SignalModel(noise_variance=5.0)
    x = np.array([4.0, 6.0])
    for reading in (-72.0, -73.5, -71.0):
        particles, est, _ = paper_update(particles, x, reading, model, 5.0, rng)
        pf.update(x, reading)
        np.testing.assert_allclose(pf.particles, particles, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pf.estimate, est, rtol=1e-12)


def test_filter_localises_a_source_from_several_positions():
    model = SignalModel(noise_variance=5.0)
    rng = np.random.default_rng(11)
    pf = _pf(seed=2, particles=4000)
    src = np.array([20.0, 9.0])
    for k in range(6000):
        ang = 2 * math.pi * k / 6000
        x = np.array([15 + 6 * math.cos(ang), 15 + 6 * math.sin(ang)])
        pf.update(x, float(model.sample(x, src, rng)))
    assert np.linalg.norm(pf.estimate - src) < 1.0
    assert pf.spread < 2.0 and pf.resamples > 0


def test_degenerate_weights_reinitialise_and_nan_reading_is_skipped():
    pf = _pf()
    pf.log_w[:] = -np.inf
    pf.update(np.array([1.0, 1.0]), -70.0)
    assert pf.reinitialisations == 1 and np.all(np.isfinite(pf.weights))
    est = pf.estimate.copy()
    assert not pf.update(np.array([1.0, 1.0]), math.nan)
    assert pf.skipped == 1 and pf.estimate.tolist() == est.tolist()


def test_same_seed_same_filter():
    a, b = _pf(seed=4), _pf(seed=4)
    for r in (-70.0, -71.0):
        a.update(np.array([2.0, 3.0]), r)
        b.update(np.array([2.0, 3.0]), r)
    assert a.particles.tolist() == b.particles.tolist()
    assert _pf(seed=5).particles.tolist() != a.particles.tolist()


def test_compiled_and_numpy_kernels_agree_over_many_updates():
    """The fast filter (roughening, ESS resampling) is the same maths in both kernels."""
    a, b = _pf(seed=9, use_numba=True), _pf(seed=9, use_numba=False)
    model = SignalModel(noise_variance=5.0)
    rng = np.random.default_rng(1)
    src = np.array([12.0, 18.0])
    for k in range(400):
        x = np.array([5.0 + 0.02 * k, 5.0 + 0.01 * k])
        r = float(model.sample(x, src, rng))
        a.update(x, r)
        b.update(x, r)
    assert a.resamples == b.resamples > 0
    np.testing.assert_allclose(a.particles, b.particles, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.estimate, b.estimate, rtol=0, atol=1e-9)


def test_a_copied_filter_draws_from_its_own_generator():
    """The compiled kernel draws through the generator's addresses: a deep copy must use the
    copy's generator, leaving the original's state alone."""
    import copy

    a = _pf(seed=21)
    b = copy.deepcopy(a)
    state = a.rng.bit_generator.state
    b.update(np.array([5.0, 5.0]), -71.0)
    assert a.rng.bit_generator.state == state
    a.update(np.array([5.0, 5.0]), -71.0)
    np.testing.assert_array_equal(a.particles, b.particles)
    np.testing.assert_array_equal(a.estimate, b.estimate)


def test_a_nan_particle_makes_the_update_degenerate_in_both_kernels():
    for use in (True, False):
        pf = _pf(seed=3, use_numba=use)
        pf.particles[7] = (math.nan, 1.0)
        pf.update(np.array([5.0, 5.0]), -71.0)
        assert pf.reinitialisations == 1, use
        assert np.all(np.isfinite(pf.particles))


@pytest.mark.parametrize("n", [1, 2, 17, 1000])
def test_fused_systematic_resampling_is_systematic_then_gather(n):
    """Indexes and gather in one compiled pass: the same cloud, extent and draw as
    resampling.systematic followed by a gather."""
    from qbot_runtime.algorithm.pf_kernels import gather, resample_systematic
    from qbot_runtime.algorithm.resampling import systematic

    for seed in range(10):
        rng = np.random.default_rng(seed)
        w = rng.random(n) ** 8  # uneven weights: many particles never chosen
        w /= w.sum()
        src = rng.uniform(0.0, 30.0, (2, n))
        a, b = np.empty((2, n)), np.empty((2, n))
        r1, r2 = np.random.default_rng(seed + 50), np.random.default_rng(seed + 50)
        ext = resample_systematic(w, r1, src, a)
        assert ext == gather(src, systematic(w, r2), b)
        np.testing.assert_array_equal(a, b)
        assert r1.random() == r2.random()  # one draw each
