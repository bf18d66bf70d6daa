"""Reflection denoiser stages one by one: kernels match the plain reference, every stage is a convex
combination of its inputs, degenerate neighbourhoods, HDR/finite outputs, history handling."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import tools.analytic as analytic
from core.io.camera import look_at_camera
from core.passes.classify import classify_tiles
from core.config import SSSRConfig
from core.denoiser.blur import resolve_blur
from core.denoiser.spatial import resolve_spatial
from core.denoiser.history import TemporalHistory
from core.denoiser.temporal import resolve_temporal
from tests.reference.denoiser import blur_reference, spatial_reference, temporal_reference

W, H = 64, 36
CFG = SSSRConfig()


def _camera(dx=0.0):
    cam = analytic.demo_camera(W, H)
    eye = cam.position + np.array([dx, 0.0, 0.0])
    return look_at_camera(eye, (0.0 + dx, 2.5, 0.9), width=W, height=H, fov_x_deg=55.0, clip_start=0.1, clip_end=100.0)


@pytest.fixture(scope="module")
def pair():
    scene = analytic.demo_scene()
    c0, c1 = _camera(0.0), _camera(0.06)
    f0 = analytic.render(scene, c0, frame_number=0)
    f1 = analytic.render(scene, c1, prev_camera=c0, frame_number=1)
    return f0, f1, classify_tiles(f0, CFG), classify_tiles(f1, CFG)


def _noisy(frame, cls, seed, scale=1.0):
    rng = np.random.default_rng(seed)
    rad = (frame.radiance * rng.uniform(0.3, 1.7, frame.radiance.shape) * scale).astype(np.float32)
    return np.where(cls.glossy[..., None], rad, 0.0).astype(np.float32)


def _ray_len(frame, cls, seed):
    rng = np.random.default_rng(seed)
    return np.where(cls.glossy, rng.uniform(0.5, 4.0, frame.depth.shape), 0.0).astype(np.float32)


def _neighbourhood_bounds(img, mask, radius):
    """Per-pixel, per-channel min/max over the (2r+1)^2 window restricted to mask (and the centre)."""
    h, w = mask.shape
    lo = img.astype(np.float64).copy()
    hi = lo.copy()
    for j in range(-radius, radius + 1):
        for i in range(-radius, radius + 1):
            ys, xs = slice(max(0, j), h + min(0, j)), slice(max(0, i), w + min(0, i))
            yd, xd = slice(max(0, -j), h + min(0, -j)), slice(max(0, -i), w + min(0, -i))
            src = img[ys, xs].astype(np.float64)
            ok = mask[ys, xs][..., None]
            lo[yd, xd] = np.where(ok, np.minimum(lo[yd, xd], src), lo[yd, xd])
            hi[yd, xd] = np.where(ok, np.maximum(hi[yd, xd], src), hi[yd, xd])
    return lo, hi


def test_classification_has_denoised_and_mirror_pixels(pair):
    _, f1, _, c1 = pair
    assert c1.needs_denoiser.sum() > 300 and c1.mirror.sum() > 20


def test_spatial_matches_reference(pair):
    _, f1, _, c1 = pair
    rad = _noisy(f1, c1, 1)
    out, rl, stats = resolve_spatial(rad, _ray_len(f1, c1, 2), f1, c1, CFG)
    ref = spatial_reference(rad, f1, c1, CFG)
    np.testing.assert_allclose(out, ref, rtol=2e-4, atol=1e-5)
    assert stats["pixels"] == int(c1.needs_denoiser.sum())
    passthrough = ~c1.needs_denoiser
    assert np.array_equal(out[passthrough], rad[passthrough])  # mirrors and the rest untouched


def test_blur_matches_reference(pair):
    _, f1, _, c1 = pair
    rad = _noisy(f1, c1, 3)
    out, stats = resolve_blur(rad, f1, c1, CFG)
    np.testing.assert_allclose(out, blur_reference(rad, f1, c1, CFG), rtol=1e-5, atol=1e-6)
    assert np.array_equal(out[~c1.needs_denoiser], rad[~c1.needs_denoiser])


def test_history_guided_spatial_and_blur_match_reference(pair):
    """With a history, spatial and blur add the history-guided radiance edge stops (noise estimate
    and sample counts of the history): the kernels still match the plain reference."""
    f0, f1, c0, c1 = pair
    _, _, hist, _ = resolve_temporal(_noisy(f0, c0, 20), _ray_len(f0, c0, 21), f0, c0, None, CFG)
    rad1, rl1 = _noisy(f1, c1, 22), _ray_len(f1, c1, 23)
    _, _, hist1, _ = resolve_temporal(rad1, rl1, f1, c1, hist, CFG)
    assert np.count_nonzero(hist1.samples()[c1.needs_denoiser] > 1) > 100  # the guides are active
    rad2 = _noisy(f1, c1, 24)
    s, _, _ = resolve_spatial(rad2, rl1, f1, c1, CFG, history=hist1)
    np.testing.assert_allclose(s, spatial_reference(rad2, f1, c1, CFG, history=hist1), rtol=2e-4, atol=1e-5)
    assert not np.allclose(s, spatial_reference(rad2, f1, c1, CFG))  # the guide changes the result
    b, _ = resolve_blur(rad2, f1, c1, CFG, history=hist1)
    np.testing.assert_allclose(b, blur_reference(rad2, f1, c1, CFG, history=hist1), rtol=2e-4, atol=1e-5)
    assert not np.allclose(b, blur_reference(rad2, f1, c1, CFG))


def test_history_packing_precision(pair):
    """Packed history channels: normals within 2.5e-3 rad (n.n' > 0.999997, far above the 0.9999 of
    the parallax choice), roughness within 5e-4, depth (bfloat16) within 2^-8 relative; the stored
    bits are float32's top half rounded to nearest, so decoding gives a float32 value."""
    f0, _, c0, _ = pair
    _, _, hist, _ = resolve_temporal(_noisy(f0, c0, 25), None, f0, c0, None, CFG)
    n = f0.normal / np.maximum(np.linalg.norm(f0.normal, axis=-1, keepdims=True), 1e-30)
    # texels with history (glossy); the others store zeros, which nothing reads (n = 0)
    has = (np.linalg.norm(f0.normal, axis=-1) > 0.5) & c0.glossy
    assert np.count_nonzero(has) > 500 and np.all(hist.sample_count[has] > 0)
    assert np.all(hist.sample_count[~c0.glossy] == 0) and np.all(hist.depth[~c0.glossy] == 0)
    cosang = np.sum(hist.normals() * n, -1)[has]
    assert np.all(cosang > np.cos(2.5e-3))
    assert np.max(np.abs(hist.roughness_values() - np.clip(f0.roughness, 0, 1))[has]) <= 5e-4 + 1e-7
    assert hist.depth.dtype == np.uint16
    rel = np.abs(hist.depths().astype(np.float64) / f0.depth - 1.0)[has]
    assert np.max(rel) <= 2.0 ** -8  # half a unit in the 7-bit mantissa's last place
    assert hist.nbytes == 24 * f0.depth.size


def test_temporal_matches_reference(pair):
    f0, f1, c0, c1 = pair
    _, _, hist, s0 = resolve_temporal(_noisy(f0, c0, 4), _ray_len(f0, c0, 5), f0, c0, None, CFG)
    rad1, rl1 = _noisy(f1, c1, 6), _ray_len(f1, c1, 7)
    out, var, new_hist, stats = resolve_temporal(rad1, rl1, f1, c1, hist, CFG)
    ref, ref_var, ref_n, choice = temporal_reference(rad1, rl1, f1, c1, hist, CFG)
    act = c1.needs_denoiser
    # threshold decisions (F >= 0.9, texel cuts) may flip on a handful of pixels: the kernel's exp()
    # is a float32 polynomial (kernels/fast_math.exp2_neg); everything else must agree
    # the variance is stored as float16 (relative rounding <= 2^-11): compare within that too
    var_tol = 2e-4 + np.abs(ref_var) * 2.0 ** -11
    close = np.all(np.abs(out - ref) <= 2e-4 * (1 + np.abs(ref)), axis=-1) & (np.abs(var.astype(np.float32) - ref_var) <= var_tol)
    assert np.mean(close[act]) > 0.995, np.mean(close[act])
    assert np.mean(np.abs(new_hist.samples() - ref_n)[act] <= 1 / 32) > 0.995
    assert stats["hit_reprojected"] == int(np.sum(choice == 2)) or abs(stats["hit_reprojected"] - np.sum(choice == 2)) <= 3
    assert stats["hit_reprojected"] > 0 and stats["surface_reprojected"] > 0


def test_every_stage_is_a_convex_combination(pair):
    f0, f1, c0, c1 = pair
    rad0, rad1 = _noisy(f0, c0, 8), _noisy(f1, c1, 9)
    rl1 = _ray_len(f1, c1, 10)
    s, _, _ = resolve_spatial(rad1, rl1, f1, c1, CFG)
    lo, hi = _neighbourhood_bounds(rad1, c1.glossy, 3)
    assert np.all(s >= lo.astype(np.float32)) and np.all(s <= hi.astype(np.float32))
    b, _ = resolve_blur(rad1, f1, c1, CFG)
    lo, hi = _neighbourhood_bounds(rad1, c1.needs_denoiser, 2)
    assert np.all(b >= lo.astype(np.float32)) and np.all(b <= hi.astype(np.float32))
    # temporal: within [min, max] of the 3x3 current neighbourhood and the history values
    _, _, hist, _ = resolve_temporal(rad0, rl1, f0, c0, None, CFG)
    t, var, _, _ = resolve_temporal(rad1, rl1, f1, c1, hist, CFG)
    lo, hi = _neighbourhood_bounds(rad1, c1.glossy, 1)
    hmin = hist.radiance[c0.glossy].min(axis=0)
    hmax = hist.radiance[c0.glossy].max(axis=0)
    assert np.all(t >= np.minimum(lo, hmin).astype(np.float32)) and np.all(t <= np.maximum(hi, hmax).astype(np.float32))
    assert np.all((var >= 0) & (var <= 1))


def _single_pixel_case(h=9, w=11):
    """One glossy pixel with no glossy neighbour: a zero-weight neighbourhood."""
    cam = look_at_camera((0, -5, 0), (0, 0, 0), width=w, height=h)
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 1] = -1
    depth = np.full((h, w), 5.0, np.float32)
    rough = np.ones((h, w), np.float32)
    rough[4, 5] = 0.3
    f = analytic.Frame.from_arrays(depth=depth, normal=normal, roughness=rough, radiance=np.zeros((h, w, 3)), camera=cam)
    return f, classify_tiles(f, CFG)


def test_isolated_pixel_and_zero_weights():
    f, cls = _single_pixel_case()
    assert cls.needs_denoiser.sum() == 1
    rad = np.zeros((9, 11, 3), np.float32)
    rad[4, 5] = (2.0, 3.0, 4.0)
    s, _, _ = resolve_spatial(rad, np.ones((9, 11), np.float32), f, cls, CFG)
    b, _ = resolve_blur(s, f, cls, CFG)
    _, _, hist, _ = resolve_temporal(s, np.ones((9, 11), np.float32), f, cls, None, CFG)
    t, var, _, _ = resolve_temporal(s, np.ones((9, 11), np.float32), f, cls, hist, CFG)
    for img in (s, b, t):
        assert np.array_equal(img[4, 5], rad[4, 5])
        assert np.count_nonzero(img) == 3
    # neighbours whose normals face away / depth far off give zero weight: centre kept
    f2 = dataclasses.replace(f, normal=f.normal.copy(), depth=f.depth.copy())
    f2.roughness[:] = 0.3
    f2.normal[:] = (0, 1, 0)
    f2.normal[4, 5] = (0, -1, 0)
    f2.depth[:] = 50.0
    f2.depth[4, 5] = 5.0
    cls2 = classify_tiles(f2, CFG)
    rad2 = np.full((9, 11, 3), 7.0, np.float32)
    rad2[4, 5] = 1.0
    s2, _, _ = resolve_spatial(rad2, np.ones((9, 11), np.float32), f2, cls2, CFG)
    assert np.array_equal(s2[4, 5], rad2[4, 5])


@pytest.mark.parametrize("scale", [1.0, 65504.0, 3.0e38])
def test_hdr_inputs_stay_finite_and_in_range(pair, scale):
    f0, f1, c0, c1 = pair
    rad0 = np.minimum(_noisy(f0, c0, 11).astype(np.float64) * scale, 3.0e38).astype(np.float32)
    rad1 = np.minimum(_noisy(f1, c1, 12).astype(np.float64) * scale, 3.0e38).astype(np.float32)
    rl1 = _ray_len(f1, c1, 13)
    s, rl, _ = resolve_spatial(rad1, rl1, f1, c1, CFG)
    _, _, hist, _ = resolve_temporal(rad0, rl1, f0, c0, None, CFG)
    t, var, new_hist, _ = resolve_temporal(s, rl, f1, c1, hist, CFG)
    b, _ = resolve_blur(t, f1, c1, CFG)
    top = max(rad0.max(), rad1.max())
    for img in (s, t, b, var, new_hist.radiance):
        assert np.all(np.isfinite(img))
    for img in (s, t, b):
        assert img.min() >= 0 and img.max() <= top


def test_first_frame_history_and_camera_cut(pair):
    f0, f1, c0, c1 = pair
    rad = _noisy(f0, c0, 14)
    out, var, hist, stats = resolve_temporal(rad, _ray_len(f0, c0, 1), f0, c0, None, CFG)
    assert np.array_equal(out, rad)
    assert np.all(var[c0.needs_denoiser] == 1) and np.all(var[~c0.needs_denoiser] == 0)
    assert np.all(hist.samples()[c0.glossy] == 1) and np.all(hist.samples()[~c0.glossy] == 0)
    assert isinstance(hist, TemporalHistory) and hist.frame_number == 0
    with pytest.raises(ValueError):
        out[0, 0, 0] = 1.0  # the returned buffers are the history's and read-only
    # history of another size: no crash, everything restarts
    small = analytic.render(analytic.demo_scene(), analytic.demo_camera(32, 18))
    _, _, h_small, _ = resolve_temporal(np.zeros((18, 32, 3), np.float32), None, small, classify_tiles(small, CFG), None, CFG)
    o2, v2, _, st = resolve_temporal(_noisy(f1, c1, 15), _ray_len(f1, c1, 2), f1, c1, h_small, CFG)
    assert "history is 32x18" in st["history"] and np.all(v2[c1.needs_denoiser] == 1)
    # an unrelated camera: all history rejected, no crash
    far = look_at_camera((30, 30, 30), (0, 0, 0), width=W, height=H)
    fa = analytic.render(analytic.demo_scene(), far)
    ca = classify_tiles(fa, CFG)
    _, va, _, sa = resolve_temporal(_noisy(fa, ca, 16), _ray_len(fa, ca, 3), fa, ca, hist, CFG)
    # (a few floor pixels may really see the same floor point with the same normal and depth)
    assert sa["rejected"] >= 0.8 * sa["pixels"] and np.all(np.isfinite(va))
    # the old history was not touched by any of this
    assert np.array_equal(hist.radiance, rad)


def test_mirrors_pass_through_and_are_stored(pair):
    f0, f1, c0, c1 = pair
    rad0, rad1 = _noisy(f0, c0, 17), _noisy(f1, c1, 18)
    _, _, hist, _ = resolve_temporal(rad0, None, f0, c0, None, CFG)
    t, var, h1, _ = resolve_temporal(rad1, _ray_len(f1, c1, 4), f1, c1, hist, CFG)
    m = c1.mirror
    assert np.array_equal(t[m], rad1[m]) and np.all(var[m] == 0) and np.all(h1.samples()[m] == 1)


def test_float16_decoder_matches_numpy_on_every_pattern():
    """f16_to_f32 (the parallel float16 -> float32 decode of the Variance layer) on all 65536 bit
    patterns: signs, subnormals, Inf and NaN as NumPy decodes them."""
    from core.kernels.float_codecs import f16_to_f32
    bits = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    out = np.empty(bits.shape, np.float32)
    f16_to_f32(bits, out)
    ref = bits.view(np.float16).astype(np.float32)
    assert np.array_equal(out, ref, equal_nan=True)
    assert np.array_equal(np.signbit(out[~np.isnan(ref)]), np.signbit(ref[~np.isnan(ref)]))


def test_float16_encoder_matches_numpy():
    """f16_code (the branch-free float16 encode of the history's variance and noise, from the
    float64's bits) against NumPy's float16 cast: every finite non-negative pattern's value and the
    midpoints between neighbours (NumPy rounds those to even, f16_code halfway up: one of the two
    neighbours either way), random values over the whole range, and the clamps (NaN and v <= 0 -> 0,
    v >= 65504 -> the largest finite half)."""
    from numba import njit
    from core.kernels.float_codecs import f16_code

    @njit(cache=False)
    def encode(vs, out):
        for i in range(vs.size):
            out[i] = f16_code(vs[i])

    def codes(vs):
        out = np.empty(vs.size, np.int64)
        encode(np.ascontiguousarray(vs, np.float64), out)
        return out

    patterns = np.arange(0x7C00, dtype=np.uint16)  # +0 .. 65504, subnormals included
    values = patterns.view(np.float16).astype(np.float64)
    assert np.array_equal(codes(values), patterns.astype(np.int64))
    mids = (values[:-1] + values[1:]) / 2
    got = codes(mids)
    assert np.all((got == patterns[:-1]) | (got == patterns[1:]))
    assert np.array_equal(got, patterns[1:].astype(np.int64))  # halfway up
    rng = np.random.default_rng(3)
    vs = np.exp(rng.uniform(np.log(1e-9), np.log(65000.0), 200_000))
    ref = vs.astype(np.float16).view(np.uint16).astype(np.int64)
    got = codes(vs)
    off = got != ref  # only where vs is exactly halfway, which random draws almost never are
    assert np.count_nonzero(off) == 0
    special = np.array([np.nan, -1.0, -0.0, 0.0, -np.inf, 65504.0, 65519.0, 1e300, np.inf])
    assert codes(special).tolist() == [0, 0, 0, 0, 0, 0x7BFF, 0x7BFF, 0x7BFF, 0x7BFF]


def test_lane_log2_and_exp2_match_numpy():
    """neg_log2_unit and exp2_neg (the float32 log2 and exp2 from the bits that make the spatial
    weights one power of two) against NumPy in float64: relative error below 5e-7 over the unit
    interval (down to 1e-30, and next to 1 where -log2 is tiny) and over exp2_neg's whole range,
    and the clamps: x <= 0, NaN and x < 1e-30 act as 1e-30, x >= 1 as 1; t <= 0 -> 1, NaN and
    t >= EXP2_RANGE -> 0."""
    from numba import njit
    from core.kernels.fast_math import EXP2_RANGE, exp2_neg, neg_log2_unit

    @njit(cache=False)
    def both(xs, nl, ex):
        for i in range(xs.size):
            nl[i] = neg_log2_unit(xs[i])
            ex[i] = exp2_neg(xs[i])

    def run(xs):
        xs = np.ascontiguousarray(xs, np.float32)
        nl, ex = np.empty_like(xs), np.empty_like(xs)
        both(xs, nl, ex)
        return nl, ex

    rng = np.random.default_rng(4)
    xs = np.concatenate([rng.random(300_000), np.exp(rng.uniform(np.log(1e-30), 0.0, 100_000)),
                         1.0 - np.logspace(-7, -1, 2000)]).astype(np.float32)
    xs = xs[(xs >= 1e-30) & (xs < 1.0)]
    nl, _ = run(xs)
    ref = -np.log2(xs.astype(np.float64))
    assert np.max(np.abs(nl - ref) / ref) < 5e-7
    ts = np.concatenate([rng.uniform(0.0, EXP2_RANGE, 300_000), rng.uniform(0.0, 2.0, 10_000)]).astype(np.float32)
    ts = ts[ts < np.float32(EXP2_RANGE)]
    _, ex = run(ts)
    ref = np.exp2(-ts.astype(np.float64))
    assert np.max(np.abs(ex - ref) / ref) < 5e-7
    nl, ex = run(np.array([0.0, -1.0, np.nan, 1e-38, 1.0, 2.0], np.float32))
    assert np.allclose(nl, [-np.log2(1e-30)] * 4 + [0.0, 0.0], rtol=1e-6)
    nl, ex = run(np.array([0.0, -1.0, np.nan, EXP2_RANGE, 1e30, np.inf], np.float32))
    assert ex.tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]


def test_clip_box_std_of_a_smooth_area_matches_numpy():
    """The temporal clip box's 3x3 mean and std (_box3, and _row_box3 for a whole row) on a nearly
    flat float32 area (0.3 +- 2.4e-5), where the variance E[x^2] - E[x]^2 cancels almost all of
    E[x^2]: both match NumPy's float64 std to 1e-6, on the top, middle and bottom rows (where
    _row_box3 selects the missing row out) and at the left and right edges. Non-glossy pixels hold
    Inf and NaN, which must not leak in. (Numba's float() of a float32 stays float32: squares
    taken that way are rounded in float32 and the std reads 0, which this test catches.)"""
    from numba import njit
    from core.denoiser import temporal

    rng = np.random.default_rng(5)
    rad = (0.3 + rng.normal(0.0, 2.4e-5, (3, 8, 3))).astype(np.float32)
    glossy = np.ones((3, 8), bool)
    glossy[0, 0] = glossy[2, 5] = False
    rad[0, 0] = np.inf
    rad[2, 5] = np.nan

    @njit(cache=False)
    def boxes(rad, glossy, y):
        w = glossy.shape[1]
        lane = np.zeros((16, w))
        col = np.empty((7, w))
        temporal._row_box3(rad, glossy, y, 0, w, col, lane)
        one = np.zeros((6, w))
        for x in range(w):
            one[:, x] = np.array(temporal._box3(rad, glossy, x, y, w, 3))
        return lane[temporal._L_M0:temporal._L_T2 + 1], one

    for y in range(3):
        row, one = boxes(rad, glossy, y)
        for x in range(8):
            if not glossy[y, x]:
                continue
            sl = (slice(max(y - 1, 0), y + 2), slice(max(x - 1, 0), x + 2))
            vals = rad[sl].astype(np.float64)[glossy[sl]]
            ref = np.concatenate([vals.mean(0), vals.std(0)])
            assert ref[3:].min() > 1e-6  # a real spread, which the float32 squares lost
            np.testing.assert_allclose(one[:, x], ref, rtol=1e-6)
            np.testing.assert_allclose(row[:, x], ref, rtol=1e-6)


_STACK_N = 16


def test_stack_arrays_take_only_compile_time_sizes():
    """stack_f64 / stack_f32 allocate in the kernel's entry block: a constant size works and holds
    values; a run-time size must not type (it would be a dynamic allocation)."""
    from numba import carray, njit
    from numba.core.errors import TypingError
    from core.kernels.lanes import stack_f32, stack_f64

    @njit
    def fixed(v):
        a = carray(stack_f64(_STACK_N), _STACK_N)
        b = carray(stack_f32(_STACK_N), _STACK_N)
        for i in range(_STACK_N):
            a[i] = v * i
            b[i] = np.float32(v + i)
        return a[_STACK_N - 1] + b[0]

    assert fixed(2.0) == 2.0 * (_STACK_N - 1) + 2.0

    @njit
    def dynamic(n):
        a = carray(stack_f64(n), n)
        return a.shape[0]

    with pytest.raises(TypingError):
        dynamic(4)
