"""particle_filter.draws: counter: the counter stream, its gaussians, and the filters on it."""

import math

import numba
import numpy as np
import pytest

from qbot_runtime.algorithm.counter_stream import counter_doubles_numpy, counter_normals_numpy, new_key
from qbot_runtime.algorithm.vmath import cos_sin_turn, counter_double, counter_normals

from .conftest import short_case1


@numba.njit
def _doubles(key, start, out):
    for m in range(out.shape[0]):
        out[m] = counter_double(key, start + numba.uint64(m))


@numba.njit(error_model="numpy", fastmath={"contract"})
def _normals(key, start, out):
    counter_normals(key, start, out)


@numba.njit(error_model="numpy", fastmath={"contract"})
def _turns(u, c, s):
    for m in range(u.shape[0]):
        c[m], s[m] = cos_sin_turn(u[m])


def test_the_stream_is_splitmix64():
    """Draw i of seed k is SplitMix64's output i for seed k: its published first outputs."""
    for key, want in ((0, [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]),
                      (1234567, [6457827717110365317, 3203168211198807973])):
        got = counter_doubles_numpy(key, 0, len(want))
        assert got.tolist() == [(w >> 11) * 2.0 ** -53 for w in want]


def test_compiled_draws_are_the_reference_bit_for_bit():
    rng = np.random.default_rng(8)
    for _ in range(5):
        key = new_key(rng)
        for start in (0, 17, 2 ** 63 + 5, 2 ** 64 - 3):  # the index wraps as uint64
            out = np.empty(1001)
            _doubles(np.uint64(key), np.uint64(start), out)
            np.testing.assert_array_equal(out, counter_doubles_numpy(key, start, 1001))
            assert out.min() >= 0.0 and out.max() < 1.0


def test_the_draws_are_uniform_and_the_gaussians_gaussian():
    from scipy import stats as scipy_stats  # scipy comes with filterpy, a dependency
    key = new_key(np.random.default_rng(3))
    u = counter_doubles_numpy(key, 0, 200_000)
    assert scipy_stats.kstest(u, "uniform").pvalue > 1e-3
    z = np.empty(200_001)  # odd: the last pair gives its cosine only
    _normals(np.uint64(key), np.uint64(40), z)
    assert scipy_stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(z.mean()) < 0.01 and abs(z.var() - 1.0) < 0.01
    assert abs(np.corrcoef(z[0:-1:2], z[1::2])[0, 1]) < 0.01  # the two of a pair are independent
    ref = counter_normals_numpy(key, 40, len(z))
    np.testing.assert_allclose(z, ref, rtol=0, atol=1e-13)


def test_cos_sin_of_a_turn_within_a_few_ulp():
    u = np.concatenate([np.random.default_rng(1).random(200_000), np.arange(0, 8) / 8.0,
                        np.nextafter(np.arange(1, 8) / 8.0, 0.0), [np.nextafter(1.0, 0.0)]])
    c, s = np.empty_like(u), np.empty_like(u)
    _turns(u, c, s)
    # the reference in extended precision: float64's 2 pi u alone rounds by up to 7e-16
    two_pi = 2 * np.longdouble("3.14159265358979323846264338327950288")
    if np.finfo(np.longdouble).eps < np.finfo(float).eps:
        ref_c, ref_s, tol = np.cos(two_pi * u.astype(np.longdouble)), np.sin(two_pi * u.astype(np.longdouble)), 3e-16
    else:  # pragma: no cover - no extended type here: numpy's float64 functions, and their rounding
        ref_c, ref_s, tol = np.cos(2 * math.pi * u), np.sin(2 * math.pi * u), 1.5e-15
    np.testing.assert_allclose(c, ref_c.astype(float), rtol=0, atol=tol)
    np.testing.assert_allclose(s, ref_s.astype(float), rtol=0, atol=tol)
    quarters = np.array([0.0, 0.25, 0.5, 0.75])  # exact at the quarter turns
    cq, sq = np.empty(4), np.empty(4)
    _turns(quarters, cq, sq)
    assert cq.tolist() == [1.0, 0.0, -1.0, 0.0] and sq.tolist() == [0.0, 1.0, 0.0, -1.0]


def _filter(draws: str, use_numba: bool, noise: str = "uniform"):
    from qbot_runtime.algorithm.particle_filter import ParticleFilter
    from qbot_runtime.algorithm.signal_model import SignalModel

    sc = short_case1(f"particle_filter.draws={draws}", "particle_filter.particles=3000",
                     f"particle_filter.predict_noise={noise}")
    return sc, ParticleFilter(sc.particle_filter, sc.arena, SignalModel.from_config(sc.field),
                              np.random.default_rng(21), use_numba=use_numba)


@pytest.mark.parametrize("noise", ["uniform", "gaussian"])
def test_the_compiled_and_numpy_filters_take_the_same_counter_draws(noise):
    sc, a = _filter("counter", True, noise)
    _, b = _filter("counter", False, noise)
    assert a.key == b.key != 0
    model_rng = np.random.default_rng(5)
    x = np.array([4.0, 4.0])
    for k in range(300):
        x = x + 0.01
        reading = -60.0 - 9.8 * math.log10(math.dist(x, sc.source)) + model_rng.standard_normal()
        a.update(x, reading)
        b.update(x, reading)
        assert a.drawn == b.drawn
        np.testing.assert_allclose(a.particles, b.particles, rtol=0, atol=1e-9)
    assert a.resamples == b.resamples > 0  # the roughening's gaussians were drawn too
    np.testing.assert_allclose(a.estimate, b.estimate, atol=1e-9)
    # and not the generator's stream: the default filter takes other numbers
    _, c = _filter("generator", True, noise)
    assert c.key == 0 and c.drawn == 0


def test_batch_world_repeats_world_with_counter_draws():
    from sim_backend.batch.batch_world import run_batch
    from sim_backend.inprocess.world import World

    sc = short_case1("particle_filter.draws=counter", "sim.duration=0.4", "particle_filter.particles=2000")
    w = World(sc, 4).run()
    b = run_batch(sc, 4, threads=1)
    for name in ("body", "fused", "le_t"):
        np.testing.assert_array_equal(getattr(w, name), getattr(b, name))
    assert w.events == b.events and w.counters["pf_resamples"] == b.counters["pf_resamples"]
    g = run_batch(short_case1("sim.duration=0.4", "particle_filter.particles=2000"), 4, threads=1)
    assert not np.array_equal(g.fused, b.fused)  # another stream: another run
    assert np.array_equal(run_batch(sc, 4, threads=2).fused, b.fused)  # the same seed: the same run
