"""The environment fallback (core/passes/environment.py) against plain NumPy truth.

- lookups equal tests/reference/environment.py's bilinear rule; at texel centres the map itself;
- the seam and the poles have no crack: directions across u = 0 / 1 and around a pole agree with
  each other and with a direct lookup;
- the prefilter equals a brute-force GGX convolution over every texel (smooth map, and a one-texel
  sun's energy and position), keeps a constant map constant;
- hard maps: a 1e6 sun texel, NaN / Inf texels, 1x1 and 3x1 maps, all zeros: finite and bounded;
- the cache: content-keyed, in memory and on disk (under a temporary SSSR_ENVIRONMENT_CACHE);
- in the chain: a mirror floor whose rays all leave the screen reflects the map along its mirror
  directions; rough pixels get the map along theirs; a 1e6 sun stays finite and within
  radiance_clamp through the denoiser's float16 history.
"""
from __future__ import annotations

import numpy as np
import pytest

from core.config import SSSRConfig
from core.io.camera import look_at_camera
from core.io.frame import Frame
from core.passes import environment as env_mod
from core.passes.environment import lookup, pack, prefilter_levels, sanitize_map, uv_to_direction
from tests.reference import environment as ref


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SSSR_ENVIRONMENT_CACHE", str(tmp_path / "envcache"))
    env_mod._memory.clear()


def smooth_map(h=32, w=64, seed=0):
    rng = np.random.default_rng(seed)
    d = uv_to_direction(((np.arange(w) + 0.5) / w)[None, :], ((np.arange(h) + 0.5) / h)[:, None])
    coef = rng.normal(size=(3, 3))
    return (1.5 + 0.5 * np.tanh(d @ coef)).astype(np.float32)


def random_directions(n, seed=1):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def test_lookup_is_the_bilinear_rule_and_texel_centres_read_the_map():
    img = np.random.default_rng(3).random((16, 24, 3)).astype(np.float32) * 4
    env = pack([img])
    d = random_directions(4000)
    assert np.allclose(lookup(env, d, 0.0), ref.bilinear(img, d), rtol=1e-5, atol=1e-5)
    centres = uv_to_direction(((np.arange(24) + 0.5) / 24)[None, :], ((np.arange(16) + 0.5) / 16)[:, None])
    assert np.allclose(lookup(env, centres, 0.0), img, rtol=1e-5, atol=1e-5)


def test_no_crack_at_the_seam_or_the_poles():
    img = np.random.default_rng(4).random((16, 32, 3)).astype(np.float32)
    env = pack([img])
    # across the seam (u = 0 / 1 is -X): both sides converge to the same value, which is the
    # average of the first and last columns there
    v = np.linspace(0.1, 0.9, 50)
    for eps in (1e-3, 1e-6):
        left, right = uv_to_direction(1.0 - eps, v), uv_to_direction(eps, v)
        a, b = lookup(env, left, 0.0), lookup(env, right, 0.0)
        # 2 eps apart in u, bilinear slope at most w x (the largest texel difference, < 1) = 32
        assert np.abs(a - b).max() < 2 * eps * 32 + 1e-5
    exact = lookup(env, uv_to_direction(0.0, v), 0.0)
    assert np.allclose(exact, ref.bilinear(img, uv_to_direction(0.0, v)), atol=1e-5)
    # at the poles: every azimuth reads the pole value, close to it the values converge
    phis = np.linspace(0, 1, 37)
    for v_pole, row in ((0.0, 0), (1.0, -1)):
        at = lookup(env, uv_to_direction(phis, v_pole), 0.0)
        assert np.allclose(at, img[row].mean(0), atol=1e-5)
        near = lookup(env, uv_to_direction(phis, abs(v_pole - 1e-5)), 0.0)
        assert np.abs(near - img[row].mean(0)).max() < 1e-3
    # straight up / down as (0, 0, +-1): no atan2 ambiguity
    assert np.allclose(lookup(env, [[0, 0, 1], [0, 0, -1]], 0.0), [img[0].mean(0), img[-1].mean(0)], atol=1e-5)


def test_levels_blend_linearly_with_roughness():
    a, b = np.full((4, 8, 3), 1.0, np.float32), np.full((4, 8, 3), 3.0, np.float32)
    env = pack([a, b])
    assert np.allclose(lookup(env, random_directions(10), 0.25), 1.5)
    assert np.allclose(lookup(env, random_directions(10), 2.0), 3.0)     # beyond the last level
    assert np.allclose(lookup(env, random_directions(10), np.nan), 1.0)  # NaN roughness: level 0


@pytest.mark.parametrize("k", [2, 3, 5])
def test_prefilter_matches_brute_force_convolution(k):
    img = smooth_map()
    levels = prefilter_levels(img)
    want = ref.ggx_convolution(img, env_mod.level_roughness(k) ** 2, levels[k].shape[1], levels[k].shape[0])
    rel = np.abs(levels[k] - want) / want
    assert rel.mean() < 0.005 and rel.max() < 0.02


def test_prefilter_integrates_a_one_texel_sun():
    """A sun of 1e6 in one texel: every rough level's solid-angle integral matches the brute-force
    convolution's within 3 %, its peak lies within a texel of the convolution's, and no texel is
    off by more than a quarter of the peak (the sampled lobe of the widest level is the coarsest)."""
    img = np.full((32, 64, 3), 0.5, np.float32)
    img[10, 20] = 1e6
    levels = prefilter_levels(img)
    for k in range(1, env_mod.LEVELS):
        lv = levels[k]
        want = ref.ggx_convolution(img, env_mod.level_roughness(k) ** 2, lv.shape[1], lv.shape[0])
        wt = np.sin((np.arange(lv.shape[0]) + 0.5) / lv.shape[0] * np.pi)[:, None]
        assert abs((lv[..., 0] * wt).sum() / (want[..., 0] * wt).sum() - 1) < 0.03
        got_peak = np.unravel_index(np.argmax(lv[..., 0]), lv.shape[:2])
        want_peak = np.unravel_index(np.argmax(want[..., 0]), lv.shape[:2])
        assert max(abs(a - b) for a, b in zip(got_peak, want_peak)) <= 1
        assert np.abs(lv - want).max() < 0.25 * want.max()


def test_constant_map_stays_constant_at_every_level():
    for level in prefilter_levels(np.full((16, 32, 3), 0.7, np.float32)):
        assert np.allclose(level, 0.7, rtol=1e-5)


@pytest.mark.parametrize("shape", [(1, 1), (1, 3), (2, 3), (5, 1)])
def test_tiny_maps(shape):
    img = np.random.default_rng(5).random((*shape, 3)).astype(np.float32) + 0.1
    levels = prefilter_levels(img)
    assert len(levels) == env_mod.LEVELS and all(np.isfinite(lv).all() for lv in levels)
    env = pack(levels, 1.0, 65504.0)
    out = lookup(env, random_directions(500), np.linspace(0, 1, 500))
    assert np.isfinite(out).all() and out.min() >= img.min() - 1e-5 and out.max() <= img.max() + 1e-5
    if shape == (1, 1):
        assert np.allclose(out, img[0, 0], rtol=1e-5)


def test_hard_texels_are_finite_and_bounded():
    img = np.full((16, 32, 3), 0.25, np.float32)
    img[3, 5] = 1e6
    img[8, 8] = np.nan
    img[9, 9] = np.inf
    img[10, 10] = -5.0
    clean, bad = sanitize_map(img)
    assert bad == 6 and np.isfinite(clean).all() and clean.min() >= 0 and clean[8, 8, 0] == 0
    assert clean[9, 9, 0] == np.float32(env_mod.TEXEL_MAX) and clean[3, 5, 0] == 1e6
    env = pack(prefilter_levels(clean), 1000.0, 65504.0)
    out = lookup(env, random_directions(3000), np.linspace(0, 1, 3000))
    assert np.isfinite(out).all() and out.min() >= 0 and out.max() <= 65504.0
    zeros = pack(prefilter_levels(np.zeros((8, 16, 3), np.float32)), 1.0, 65504.0)
    assert not lookup(zeros, random_directions(100), 0.5).any()
    # directions that are no direction read the +X horizon, never NaN
    assert np.isfinite(lookup(env, [[0, 0, 0], [np.nan, 1, 0], [np.inf, 0, 0]], 0.3)).all()
    with pytest.raises(ValueError, match="shape"):
        sanitize_map(np.zeros((0, 4, 3)))


def test_cache_is_keyed_by_content_in_memory_and_on_disk():
    img = smooth_map(8, 16)
    a, how_a = env_mod.prefiltered(img)
    b, how_b = env_mod.prefiltered(img.copy())
    assert (how_a, how_b) == ("computed", "memory")
    env_mod._memory.clear()
    c, how_c = env_mod.prefiltered(img)
    assert how_c == "disk" and all(np.array_equal(x, y) for x, y in zip(a, c))
    other = img.copy()
    other[0, 0, 0] += 1
    assert env_mod.prefiltered(other)[1] == "computed"
    assert len(list(env_mod.cache_dir().glob("*.npz"))) == 2


# ---- in the chain --------------------------------------------------------------------------
def floor_frame(h=24, w=40, roughness=0.0, env_map=None, **kw):
    """A camera 1 m above an infinite floor looking down at it: every reflected ray points up and
    leaves the screen (nothing above the floor)."""
    cam = look_at_camera((0.0, 0.0, 1.0), (0.0, 3.0, 0.0), width=w, height=h)
    px, py = cam.pixel_centres()
    d = cam.view_to_world(cam.unproject(px, py, np.ones((h, w)))) - cam.position
    t = np.where(d[..., 2] < -1e-6, -cam.position[2] / np.minimum(d[..., 2], -1e-6), 1e10)
    hit = t < 1e9
    p = cam.position + d * np.where(hit, t, 0)[..., None]
    depth = np.where(hit, -cam.world_to_view(p)[..., 2], 1e10)
    normal = np.where(hit[..., None], np.array([0.0, 0.0, 1.0]), 0.0)
    f = Frame.from_arrays(depth=depth, normal=normal, roughness=np.full((h, w), roughness), camera=cam,
                          radiance=np.full((h, w, 3), 0.1), glossy_color=np.ones((h, w, 3)),
                          glossy_indirect=np.zeros((h, w, 3)), environment=(0.3, 0.3, 0.3),
                          environment_map=env_map, **kw)
    mirror = d - 2 * (d[..., 2:3]) * np.array([0.0, 0.0, 1.0])
    return f, mirror, hit


def test_mirror_floor_reflects_the_map_along_its_mirror_directions():
    from core.pipeline import run_frame
    img = smooth_map(32, 64, seed=7) * 3
    f, mirror, hit = floor_frame(env_map=img)
    res = run_frame(f, SSSRConfig())
    refl = res.layers["Reflection"]
    assert res.layers["Confidence"][hit].max() == 0.0  # every ray missed
    # rays within 0.6 degrees of the horizon are lifted clear of it (intersect.py, _above_horizon)
    lifted = mirror[..., 2] / np.linalg.norm(mirror, axis=-1) < 0.0101
    ok = hit & ~lifted
    assert ok.sum() > 0.9 * hit.sum()
    assert np.allclose(refl[ok], ref.bilinear(img, mirror[ok]), rtol=1e-3, atol=1e-4)
    assert not refl[~hit].any()
    # the flat world's answer is its colour: the map is what changed it
    flat = run_frame(floor_frame()[0], SSSRConfig()).layers["Reflection"]
    assert np.allclose(flat[hit], 0.3)


def test_mirror_fallback_reads_the_whole_lobe_along_the_mirror_direction():
    """environment_mirror_fallback: a glossy ray that misses returns the map prefiltered at the
    pixel's roughness along its mirror direction (no jitter: every pixel its own ray, no denoiser)."""
    from core.pipeline import run_frame
    img = smooth_map(32, 64, seed=9)
    f, mirror, hit = floor_frame(roughness=0.3, env_map=img)
    cfg = SSSRConfig().with_overrides(environment_mirror_fallback=True, samples_per_quad=4, spatial_enabled=False,
                                      temporal_enabled=False, blur_enabled=False)
    res = run_frame(f, cfg)
    ok = hit & (res.layers["Confidence"] == 0)
    assert ok.sum() > 0.9 * hit.sum()
    env = pack(prefilter_levels(sanitize_map(img)[0]), 1.0, 65504.0)
    assert np.allclose(res.layers["Reflection"][ok], lookup(env, mirror[ok], 0.3), rtol=1e-4, atol=1e-5)
    jittered = run_frame(f, cfg.with_overrides(environment_mirror_fallback=False)).layers["Reflection"]
    assert not np.allclose(jittered[ok], res.layers["Reflection"][ok], rtol=1e-3)


def test_rough_pixels_get_the_prefiltered_map_along_their_mirror_direction():
    from core.pipeline import run_frame
    img = smooth_map(32, 64, seed=8)
    f, mirror, hit = floor_frame(roughness=0.8, env_map=img)
    res = run_frame(f, SSSRConfig())
    env = pack(prefilter_levels(sanitize_map(img)[0]), 1.0, 65504.0)
    want = lookup(env, mirror[hit], 0.8)   # + Glossy Indirect (0 here)
    assert res.report["glossy_pixels"] == 0
    assert np.allclose(res.layers["Reflection"][hit], want, rtol=1e-4, atol=1e-5)


def test_light_denoiser_takes_the_rough_pixels_map_fill():
    """The Composite's light denoiser (passes/light_denoise.py) splits off SSSR's light, the rough
    pixels' share of the world included: with a captured map that share is an image, not a colour."""
    from core.pipeline import run_frame
    img = smooth_map(32, 64, seed=10)
    f, mirror, hit = floor_frame(roughness=0.8, env_map=img)
    res = run_frame(f, SSSRConfig().with_overrides(light_denoiser="oidn"))
    assert res.report["stages"]["light_denoise"]["ran"]
    assert np.isfinite(res.layers["Composite"]).all()


def test_a_1e6_sun_stays_finite_and_bounded_through_the_history():
    from core.pipeline import SequenceState, run_frame
    img = np.full((32, 64, 3), 0.5, np.float32)
    img[4:6, 30:34] = 1e6      # high in the sky: the glossy floor's lobes reach it
    cfg = SSSRConfig().with_overrides(environment_intensity=1000.0)
    state = SequenceState()
    for k in range(4):
        f, _, hit = floor_frame(roughness=0.35, env_map=img, frame_number=k + 1, motion=np.zeros((24, 40, 2)))
        res = run_frame(f, cfg, state)
        state = res.state
        # Reflection within the clamp; Composite = Combined (0.1) + Glossy Color (1) x Reflection
        for name, bound in (("Reflection", cfg.radiance_clamp), ("Composite", cfg.radiance_clamp + 0.1)):
            layer = res.layers[name]
            assert np.isfinite(layer).all() and layer.min() >= 0 and layer.max() <= np.float32(bound)
        assert np.isfinite(res.layers["Variance"]).all()
    assert res.layers["Reflection"][hit].max() > 1.0   # the sun is there, not lost
