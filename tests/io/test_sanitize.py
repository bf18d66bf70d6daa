"""core/io/sanitize.py's fused kernels against the NumPy rule (tests/reference/sanitize.py): the
same float32 planes bit for bit (signed zeros included) and the same report counts, for float16,
float32 and float64 input full of the hard values (NaN, +-Inf, -0, denormals, values at and around
every threshold). float16 input is the rule on its exact float32 widening (the module doc)."""
import numpy as np
import pytest

from core.config import SKY_DEPTH_TEST
from core.io import sanitize as fused
from tests.reference import sanitize as ref

DTYPES = [np.float16, np.float32, np.float64]


def _hard(rng, shape, dtype, scale=1.0, specials=()):
    """Random values of dtype with a fifth of them drawn from the hard cases."""
    base = rng.normal(0.0, scale, shape)
    pool = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-45, -1e-45, 1e-40, 6e-8, 1e-6, 1.0, -1.0,
                     65504.0, 65520.0, 3e38, -3e38, 1e300, *specials], np.float64)
    pick = rng.random(shape) < 0.2
    base[pick] = rng.choice(pool, int(pick.sum()))
    with np.errstate(over="ignore", invalid="ignore"):
        return base.astype(dtype)


def _oracle_input(x):
    return x.astype(np.float32) if x.dtype == np.float16 else x


def _same(a, b):
    assert a.dtype == b.dtype == np.float32 and a.shape == b.shape
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), np.argwhere(a.view(np.uint32) != b.view(np.uint32))[:5]


@pytest.mark.parametrize("dtype", DTYPES)
def test_depth(dtype):
    rng = np.random.default_rng(1)
    d = np.abs(_hard(rng, (37, 53), dtype, 20.0, specials=(SKY_DEPTH_TEST, SKY_DEPTH_TEST * 0.999, 1e10)))
    d[0, :5] = -np.abs(d[0, :5])
    r1, r2 = {}, {}
    a, sky_a = fused.sanitize_depth(d, r1)
    b, sky_b = ref.sanitize_depth(_oracle_input(d), r2)
    _same(a, b)
    assert np.array_equal(sky_a, sky_b) and r1 == r2 and r1


@pytest.mark.parametrize("dtype", DTYPES)
def test_normal(dtype):
    rng = np.random.default_rng(2)
    n = _hard(rng, (29, 41, 3), dtype, 1.0, specials=(5e-7, 1e-7, 1e-6))
    n[3, :4] = [[1e-7, 0, 0], [6e-7, 0, 0], [0, 0, 0], [3e-7, 3e-7, 3e-7]]  # lengths around 1e-6
    r1, r2 = {}, {}
    _same(fused.sanitize_normal(n, r1), ref.sanitize_normal(_oracle_input(n), r2))
    assert r1 == r2 and r1


@pytest.mark.parametrize("dtype", DTYPES)
def test_roughness(dtype):
    rng = np.random.default_rng(3)
    r = _hard(rng, (31, 17), dtype, 0.7)
    r1, r2 = {}, {}
    _same(fused.sanitize_roughness(r, r1), ref.sanitize_roughness(_oracle_input(r), r2))
    assert r1 == r2 and r1


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("clamp", [65504.0, 1.0, 100.3, 3e38])
def test_radiance(dtype, clamp):
    rng = np.random.default_rng(4)
    c = _hard(rng, (23, 19, 3), dtype, 3.0, specials=(clamp, np.nextafter(clamp, 0), np.nextafter(clamp, np.inf)))
    r1, r2 = {}, {}
    with np.errstate(over="ignore"):
        _same(fused.sanitize_radiance(c, clamp, r1, "combined"), ref.sanitize_radiance(_oracle_input(c), clamp, r2, "combined"))
    assert r1 == r2 and r1


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lo", [0.0, -1.0])
def test_guide(dtype, lo):
    rng = np.random.default_rng(5)
    g = _hard(rng, (13, 27, 3), dtype, 0.8)
    r1, r2 = {}, {}
    _same(fused.sanitize_guide(g, lo, r1, "g"), ref.sanitize_guide(_oracle_input(g), lo, r2, "g"))
    assert r1 == r2 and r1


@pytest.mark.parametrize("dtype", DTYPES)
def test_motion(dtype):
    rng = np.random.default_rng(6)
    m = _hard(rng, (11, 33, 2), dtype, 4.0, specials=(1e9, -1e9, 2e9))
    r1, r2 = {}, {}
    _same(fused.sanitize_motion(m, r1), ref.sanitize_motion(_oracle_input(m), r2))
    assert r1 == r2 and r1


def test_clean_input_reports_nothing_and_keeps_values():
    rng = np.random.default_rng(7)
    c = rng.random((8, 9, 3)).astype(np.float32)
    rep = {}
    out = fused.sanitize_radiance(c, 65504.0, rep, "combined")
    assert rep == {} and np.array_equal(out, c)
