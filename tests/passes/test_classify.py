"""ClassifyTiles: per-quad ray counts, mirrors, copy coverage, empty frames, ray order, variance rays."""
import numpy as np
import pytest

from core.io.camera import look_at_camera
from core.passes.classify import classify_tiles, classify_tiles_numpy
from core.config import SKY_DEPTH, SSSRConfig
from core.io.frame import Frame

FIELDS = ["glossy", "mirror", "needs_ray", "needs_denoiser", "copy_h", "copy_v", "copy_d", "ray_list",
          "tile_needs_denoiser", "alpha"]


def make_frame(h, w, roughness, sky=None, zero_normal=None):
    cam = look_at_camera((0, -5, 1), (0, 0, 1), width=w, height=h)
    depth = np.full((h, w), 3.0, np.float32)
    if sky is not None:
        depth[sky] = SKY_DEPTH
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 1] = -1.0
    if zero_normal is not None:
        normal[zero_normal] = 0.0
    return Frame.from_arrays(depth=depth, normal=normal, roughness=np.broadcast_to(roughness, (h, w)),
                             radiance=np.zeros((h, w, 3)), camera=cam)


def random_frame(h, w, seed):
    rng = np.random.default_rng(seed)
    r = rng.choice([0.0, 0.1, 0.3, 0.44, 0.46, 0.9], size=(h, w)).astype(np.float32)
    return make_frame(h, w, r, sky=rng.random((h, w)) < 0.2, zero_normal=rng.random((h, w)) < 0.05)


def copy_targets(c):
    """(H, W) count of copies each pixel receives."""
    h, w = c.needs_ray.shape
    got = np.zeros((h + 1, w + 1), np.int64)
    for flag, dy, dx in ((c.copy_h, 0, 1), (c.copy_v, 1, 0), (c.copy_d, 1, 1)):
        ys, xs = np.nonzero(flag)
        np.add.at(got, (ys ^ dy, xs ^ dx), 1)
    assert got[h, :].sum() == 0 and got[:, w].sum() == 0, "copy to a pixel outside the frame"
    return got[:h, :w]


@pytest.mark.parametrize("spq", [1, 2, 4])
def test_rays_per_quad_on_a_glossy_frame(spq):
    c = classify_tiles(make_frame(16, 24, 0.3), SSSRConfig(samples_per_quad=spq))
    per_quad = c.needs_ray.reshape(8, 2, 12, 2).sum(axis=(1, 3))
    assert np.all(per_quad == spq)
    assert c.ray_count == 8 * 12 * spq
    if spq == 1:
        assert np.array_equal(c.needs_ray, np.indices((16, 24)).sum(0) * 0 + ((np.arange(16)[:, None] % 2 == 0) & (np.arange(24) % 2 == 0)))
    if spq == 2:
        yy, xx = np.indices((16, 24))
        assert np.array_equal(c.needs_ray, (yy & 1) == (xx & 1))
    # every denoised pixel traced or copied exactly once
    cov = c.needs_ray.astype(int) + copy_targets(c)
    assert np.all(cov[c.needs_denoiser] == 1)


@pytest.mark.parametrize("spq", [1, 2, 4])
def test_mirrors_always_trace(spq):
    f = make_frame(10, 14, np.where(np.arange(14) % 3 == 0, 0.0, 0.2).astype(np.float32)[None, :].repeat(10, 0))
    c = classify_tiles(f, SSSRConfig(samples_per_quad=spq))
    assert c.mirror.sum() == 10 * 5
    assert np.all(c.needs_ray[c.mirror])
    assert not np.any(c.needs_denoiser[c.mirror])


@pytest.mark.parametrize("spq", [1, 2, 4])
@pytest.mark.parametrize("shape,seed", [((1, 1), 0), ((1, 9), 1), ((7, 3), 2), ((33, 47), 3), ((64, 64), 4)])
def test_copies_cover_every_denoised_pixel(spq, shape, seed):
    f = random_frame(*shape, seed)
    c = classify_tiles(f, SSSRConfig(samples_per_quad=spq))
    got = copy_targets(c)
    assert np.all(got <= 1)
    # copies go exactly to the denoised pixels that do not trace
    assert np.array_equal(got == 1, c.needs_denoiser & ~c.needs_ray)
    # copies come only from traced pixels of the same quad
    for flag in (c.copy_h, c.copy_v, c.copy_d):
        assert np.all(c.needs_ray[flag])
    assert not np.any(c.needs_ray & ~c.glossy)
    # quad rule: a fully denoised quad never has more rays than spq without variance
    # and the NumPy spec agrees with the Numba kernel field by field
    ref = classify_tiles_numpy(f, SSSRConfig(samples_per_quad=spq))
    for k in FIELDS:
        assert np.array_equal(getattr(c, k), getattr(ref, k)), k
    assert c.stats == ref.stats


def test_all_sky_and_all_diffuse_trace_nothing():
    for f in (make_frame(20, 30, 0.1, sky=np.ones((20, 30), bool)), make_frame(20, 30, 0.9),
              make_frame(20, 30, 0.0, zero_normal=np.ones((20, 30), bool))):
        for spq in (1, 2, 4):
            c = classify_tiles(f, SSSRConfig(samples_per_quad=spq), variance_history=np.ones((20, 30)))
            assert c.ray_count == 0 and not c.needs_ray.any() and not c.glossy.any()
            assert not c.tile_needs_denoiser.any()
            assert c.stats["rays"] == 0 and c.stats["tiles_need_denoiser"] == 0


def test_threshold_is_perceptual_and_strict():
    f = make_frame(2, 4, np.array([[0.449, 0.45, 0.451, 0.0]] * 2, np.float32))
    c = classify_tiles(f, SSSRConfig(roughness_threshold=0.45, samples_per_quad=4))
    assert c.glossy[0].tolist() == [True, False, False, True]
    np.testing.assert_allclose(c.alpha, f.roughness ** 2)


def test_ray_list_is_tile_major_raster():
    f = random_frame(37, 53, 9)
    c = classify_tiles(f, SSSRConfig(samples_per_quad=2))
    ys, xs = c.ray_list[:, 0].astype(int), c.ray_list[:, 1].astype(int)
    key = ((ys // 8) * 100 + xs // 8) * 64 + (ys % 8) * 8 + xs % 8
    assert np.all(np.diff(key) > 0)
    assert np.array_equal(np.sort(ys * 53 + xs), np.flatnonzero(c.needs_ray))
    assert c.ray_list.dtype == np.int32


def test_tile_metadata():
    r = np.full((20, 20), 0.9, np.float32)
    r[3, 3] = 0.0     # a mirror pixel alone: the SDK lists the tile
    r[12, 17] = 0.2
    c = classify_tiles(make_frame(20, 20, r), SSSRConfig())
    assert c.tile_needs_denoiser.shape == (3, 3)
    assert np.array_equal(np.argwhere(c.tile_needs_denoiser), [[0, 0], [1, 2]])
    assert c.stats["tiles_total"] == 9 and c.stats["tiles_need_denoiser"] == 2


def test_variance_guided_rays():
    f = make_frame(8, 8, 0.3)
    var = np.zeros((8, 8), np.float32)
    var[1, 1] = 0.01    # above the threshold: gets its own ray
    var[3, 2] = 0.001   # below
    cfg = SSSRConfig(samples_per_quad=1, temporal_variance_threshold=0.002)
    c = classify_tiles(f, cfg, variance_history=var)
    assert c.needs_ray[1, 1] and not c.needs_ray[3, 2]
    assert c.variance_rays == 1 and c.ray_count == 16 + 1
    # the base of that quad does not copy diagonally to it (the pixel traces its own ray)
    assert not c.copy_d[0, 0] and c.copy_h[0, 0] and c.copy_v[0, 0]
    off = classify_tiles(f, cfg.with_overrides(variance_guided_tracing=False), variance_history=var)
    assert off.ray_count == 16 and off.variance_rays == 0



def test_float16_variance_is_compared_as_bits_like_float32():
    """The temporal resolve hands its float16 variance over as is (compared as bits): the same rays as
    the float32 path, for values around the threshold, 0, NaN, +-inf and negative ones."""
    rng = np.random.default_rng(3)
    f = make_frame(32, 32, 0.3)
    thr = 0.002
    var = rng.choice(np.array([0.0, 0.0019989, 0.002, 0.0020008, 0.01, 1.0, np.nan, np.inf, -np.inf, -0.5,
                               65504.0], np.float32), size=(32, 32)).astype(np.float16)
    cfg = SSSRConfig(samples_per_quad=1, temporal_variance_threshold=thr)
    c16 = classify_tiles(f, cfg, variance_history=var)
    c32 = classify_tiles(f, cfg, variance_history=var.astype(np.float32))
    assert c16.variance_rays == c32.variance_rays > 0
    assert np.array_equal(c16.needs_ray, c32.needs_ray) and np.array_equal(c16.ray_list, c32.ray_list)
    assert c16.variance_rays < np.count_nonzero(c32.needs_denoiser & ~classify_tiles(f, cfg).needs_ray)


def test_fallback_base_when_the_quad_corner_is_sky():
    sky = np.zeros((2, 2), bool)
    sky[0, 0] = True
    c = classify_tiles(make_frame(2, 2, 0.3, sky=sky), SSSRConfig(samples_per_quad=1))
    assert c.ray_count == 1 and c.needs_ray[0, 1]
    assert c.copy_v[0, 1] and c.copy_d[0, 1] and not c.copy_h[0, 1]
