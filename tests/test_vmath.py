"""The vectorisable log and exp of the particle filter, and draws from a generator's state."""

import math

import numba
import numpy as np
import pytest

from qbot_runtime.algorithm.vmath import draw_source, exp_weight, fill_uniform, generator_addresses, next_double, vlog

_FLAGS = dict(error_model="numpy", fastmath={"contract"})  # the particle filter's flags


@numba.njit(**_FLAGS)
def _logs(x, out):
    for m in range(x.shape[0]):
        out[m] = vlog(x[m])


@numba.njit(**_FLAGS)
def _exps(v, out):
    for m in range(v.shape[0]):
        out[m] = exp_weight(v[m])


@numba.njit
def _draws(fn, state, out):
    for m in range(out.shape[0]):
        out[m] = next_double(fn, state)


@numba.njit
def _fill(fn, state, out):
    fill_uniform(fn, state, out)


def _ulps(got, want):
    return np.abs(got - want) / np.spacing(np.abs(want))


def test_log_within_two_ulp_over_the_normal_range():
    rng = np.random.default_rng(3)
    x = np.concatenate([np.exp(rng.uniform(-700.0, 700.0, 500_000)),  # all magnitudes
                        rng.uniform(0.5, 2.0, 500_000),                 # around 1, where log is small
                        [1.0, 2.0, 0.5, math.sqrt(0.5), math.sqrt(2.0), np.finfo(float).tiny,
                         np.finfo(float).max, 1e-4, 900.0]])
    out = np.empty_like(x)
    _logs(x, out)
    want = np.log(x)
    nz = want != 0
    assert _ulps(out[nz], want[nz]).max() <= 2.0
    assert out[x == 1.0].tolist() == [0.0]
    # the particle filter's domain: squared distances from d_min^2 to the arena's diagonal
    d2 = np.linspace(1e-4, 1800.0, 100_001)
    _logs(d2, out := np.empty_like(d2))
    assert _ulps(out, np.log(d2)).max() <= 2.0


def test_exp_weight_within_two_ulp_and_flushes_below_minus_354():
    rng = np.random.default_rng(4)
    v = np.concatenate([-rng.exponential(5.0, 500_000), rng.uniform(-354.0, 0.0, 500_000),
                        [0.0, -0.0, -1e-300, -math.log(2.0), -353.999]])
    out = np.empty_like(v)
    _exps(v, out)
    assert _ulps(out, np.exp(v)).max() <= 2.0
    assert out[v == 0.0].tolist() == [1.0, 1.0]
    low = np.array([-354.0, -354.0001, -700.0, -746.0, -1e300, -math.inf])
    _exps(low, got := np.empty_like(low))
    assert got.tolist() == [0.0] * len(low)  # no subnormal weight is ever made
    assert np.all(out[out > 0] >= np.finfo(float).tiny ** 0.5)  # so w^2 stays normal too


@pytest.mark.parametrize("bitgen", [np.random.PCG64, np.random.SFC64, np.random.Philox, np.random.MT19937])
def test_compiled_draws_are_the_generators_own(bitgen):
    """next_double through the ctypes addresses == Generator.random, and advances the state."""
    a = np.random.Generator(bitgen(12))
    b = np.random.Generator(bitgen(12))
    fn, state = generator_addresses(a)
    got = np.empty(1001)
    _draws(fn, state, got)
    np.testing.assert_array_equal(got, b.random(1001))
    # the generator goes on from where the kernel left it, for every kind of draw
    assert a.random() == b.random()
    np.testing.assert_array_equal(a.standard_normal(7), b.standard_normal(7))
    _draws(fn, state, got[:5])
    np.testing.assert_array_equal(got[:5], b.random(5))


@pytest.mark.parametrize("bitgen", [np.random.PCG64, np.random.SFC64, np.random.MT19937])
def test_the_inline_pcg64_draws_are_the_generators_own(bitgen):
    """fill_uniform steps a PCG64 itself (four states at a time) and calls any other bit
    generator: either way Generator.random's numbers, for every length (the four-at-a-time
    loop and its tail), and the generator goes on from where the kernel left it."""
    a = np.random.Generator(bitgen(2026))
    b = np.random.Generator(bitgen(2026))
    fn, state = draw_source(a)
    assert (fn == 0) == (bitgen is np.random.PCG64)  # inline exactly for numpy's PCG64
    for n in (0, 1, 3, 4, 5, 7, 8, 9, 1000, 1003):
        got = np.empty(n)
        _fill(fn, state, got)
        np.testing.assert_array_equal(got, b.random(n))
    assert a.random() == b.random()
    np.testing.assert_array_equal(a.standard_normal(5), b.standard_normal(5))
    a.bit_generator.state = np.random.Generator(bitgen(7)).bit_generator.state  # a state set anew
    got = np.empty(9)
    _fill(fn, state, got)
    np.testing.assert_array_equal(got, np.random.Generator(bitgen(7)).random(9))


def test_a_cached_kernel_is_compiled_again_when_a_module_it_inlines_changes(tmp_path):
    """numba checks only the kernel's own file; bind_to_inlined adds the inlined sources.
    Also the race a long-lived process makes: it imports, the inlined module is edited, and
    only then it compiles and saves the old code; a new process must not take that."""
    import subprocess
    import sys
    import textwrap

    pkg = tmp_path / "jitpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    dep = pkg / "dep.py"
    dep.write_text("import numba\n\n@numba.njit(inline='always')\ndef g():\n    return 1\n")
    (pkg / "kern.py").write_text(textwrap.dedent("""
        from pathlib import Path
        import numba
        from qbot_runtime.algorithm.jit_cache import bind_to_inlined
        from . import dep

        @numba.njit(cache=True)
        def f():
            return dep.g()

        BOUND = bind_to_inlined(globals(), [Path(__file__).with_name("dep.py")])
    """))

    def run(code):
        out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return out.stdout.split()

    assert run("from jitpkg import kern; print(kern.BOUND, kern.f())") == ["1", "1"]
    assert run("from jitpkg import kern; print(kern.f())") == ["1"]  # from the cache
    dep.write_text(dep.read_text().replace("return 1", "return 2"))
    assert run("from jitpkg import kern; print(kern.f())") == ["2"]  # recompiled
    # the long-lived process: imported with g() == 3 in the file... then the file changes
    dep.write_text(dep.read_text().replace("return 2", "return 3"))
    stale = ("from pathlib import Path; from jitpkg import kern, dep; "
             "p = Path(dep.__file__); p.write_text(p.read_text().replace('return 3', 'return 4')); "
             "print(kern.f())")
    assert run(stale) == ["3"]  # it compiled (and saved) what it had imported
    assert run("from jitpkg import kern; print(kern.f())") == ["4"]  # not taken from that save
