"""GPU blue noise and Intersect against the CPU pass, ray by ray (the same ray list uploaded): the
march ends within a texel, the hit confidence and radiance agree; float32 against the CPU's
float64 moves a few rays grazing a cell boundary, so the agreement is asserted per ray and as a
share. The default settings (the silhouette walks and the mirror hit refinement) and FFX's
(core/config.py FFX_TRACE), a flat world and a captured world map. The hard-case guarantees of the trace (finite,
bounded, confidence in [0, 1]) hold."""
import numpy as np
import pytest

import tools.analytic as A
from core.config import FFX_TRACE, MIRROR_ALPHA, SSSRConfig
from core.gpu import intersect as gpu_intersect
from core.gpu.runtime import Recorder, read
from core.io.camera import look_at_camera
from core.io.frame import Frame
from core.passes import classify, depth_pyramid, intersect
from core.passes.blue_noise import blue_noise_for_frame
from core.passes.vndf import disk_table
from tests.support.hard_guarantees import check_trace, env_of, floor_arrays, make_frame, ortho_camera


@pytest.fixture(autouse=True)
def _own_environment_cache(tmp_path, monkeypatch):
    """Prefiltered maps under a temporary cache (never the user's)."""
    from core.passes import environment
    monkeypatch.setenv("SSSR_ENVIRONMENT_CACHE", str(tmp_path / "envcache"))
    environment._memory.clear()


def demo(w, h, k=0, env_map=None):
    cam = look_at_camera((0.3 + 0.02 * k, -6.5, 2.3), (0.0, 2.5, 0.9), width=w, height=h, fov_x_deg=55.0,
                         clip_start=0.1, clip_end=100.0)
    f = A.render(A.demo_scene(), cam, frame_number=k + 1)
    if env_map is None:
        return f
    return Frame.from_arrays(depth=f.depth, normal=f.normal, roughness=f.roughness, radiance=f.radiance, camera=cam,
                             environment=f.environment, environment_map=env_map, frame_number=k + 1)


def both(gpu, f, cfg, frame_index=1):
    cls = classify.classify_tiles(f, cfg)
    pyr = depth_pyramid.build_depth_pyramid(f)
    a = intersect.intersect(f, pyr, cls, cfg, frame_index)
    b = gpu_intersect.intersect(f, pyr, cls, cfg, frame_index, ctx=gpu)
    return cls, a, b


def assert_parity(f, cfg, cls, a, b, share=0.995):
    n = cls.ray_count
    assert n > 0
    d = np.abs(a.ray_hit[:, :2].astype(np.float64) - b.ray_hit[:, :2])
    within = (d[:, 0] <= 1.0) & (d[:, 1] <= 1.0)
    assert within.mean() >= share, f"{(~within).sum()} of {n} rays end more than a texel from the CPU's"
    g = cls.glossy
    same_hit = (a.confidence[g] > 0) == (b.confidence[g] > 0)
    assert same_hit.mean() >= share, "hit / miss decisions differ"
    close = np.abs(a.radiance[g] - b.radiance[g]).max(-1) <= 1e-3 * (1.0 + np.abs(a.radiance[g]).max(-1))
    assert close.mean() >= share
    rel = np.abs(a.ray_length[g] - b.ray_length[g]) / np.maximum(a.ray_length[g], 1e-3)
    assert np.mean(rel <= 2e-3) >= share
    assert np.all(b.radiance[~g] == 0) and np.all(b.ray_length[~g] == 0)
    check_trace(f, cfg, cls, b, env_bound(f, cfg))
    assert_counters(cls, cfg, b)
    assert abs(a.stats["confident_hits"] - b.stats["confident_hits"]) <= (1.0 - share) * n


def assert_counters(cls, cfg, b):
    """The report's counters, summed on the GPU, equal what the per-ray arrays read back give: a
    ray writes its own pixel, so the confidence there is the ray's."""
    rows, cols = cls.ray_list[:, 0], cls.ray_list[:, 1]
    assert b.stats["confident_hits"] == np.count_nonzero(b.confidence[rows, cols] > 0)
    assert b.stats["mean_iterations"] == pytest.approx(b.iterations.mean() if cls.ray_count else 0.0, rel=1e-12)
    assert b.stats["max_iterations_hit"] == np.count_nonzero(b.iterations >= cfg.max_traversal_iterations)


def env_bound(f, cfg):
    """The largest environment light a ray can return: the world colour, or the captured map's
    largest texel (over its levels, per channel) x the intensity, clamped."""
    if f.environment_map is None:
        return env_of(f, cfg)
    from core.passes import environment
    env = environment.for_frame(f, cfg)
    top = env.data.reshape(-1, 3).astype(np.float64).max(0) * cfg.environment_intensity
    return np.minimum(top, cfg.radiance_clamp)


def test_blue_noise_equals_cpu_disk_table(gpu):
    for k in (0, 1, 77, 300):
        rec = Recorder(gpu, timing=False)
        disk = gpu_intersect.encode_blue_noise(rec, k)
        rec.submit()
        got = read(gpu, disk, np.float32, (128, 128, 2))
        want = disk_table(blue_noise_for_frame(k))
        assert np.abs(got - want).max() < 2e-5  # float32 sin and cos (lavapipe: 4e-6 off)
        assert np.all(np.hypot(got[..., 0], got[..., 1]) <= 1.0 + 1e-6)


@pytest.mark.parametrize("spq", [1, 4])
@pytest.mark.parametrize("trace", ["default", "ffx"])
def test_demo_scene(gpu, spq, trace):
    f = demo(160, 90)
    cfg = SSSRConfig(samples_per_quad=spq, **(FFX_TRACE if trace == "ffx" else {}))
    cls, a, b = both(gpu, f, cfg)
    assert_parity(f, cfg, cls, a, b)
    assert np.mean(b.iterations == a.iterations) >= 0.99
    assert (b.confidence > 0).sum() > 0.2 * cls.ray_count  # the scene has hits to compare
    assert b.stats["resumed_behind_silhouettes"] == a.stats["resumed_behind_silhouettes"]


def test_floor_and_settings(gpu):
    f = Frame.from_arrays(**floor_arrays(64, 48))
    for cfg in (SSSRConfig(), SSSRConfig(most_detailed_mip=2, max_traversal_iterations=7, depth_thickness=0.0),
                SSSRConfig(seed=12345, environment_intensity=1000.0), SSSRConfig(**FFX_TRACE)):
        cls, a, b = both(gpu, f, cfg, frame_index=5)
        assert_parity(f, cfg, cls, a, b)


@pytest.mark.parametrize("world", ["colour", "map", "map_mirror_fallback"])
def test_orthographic(gpu, world):
    """An orthographic camera: parallel view rays, march depth -d; with a map, the mirror
    fallback's direction from the parallel view ray."""
    import dataclasses
    from tests.passes.test_environment import smooth_map
    rng = np.random.default_rng(4)
    depth = np.linspace(2.0, 8.0, 48)[:, None] + rng.uniform(0, 0.05, (48, 64))
    f = make_frame(48, 64, cam=ortho_camera(64, 48), depth=depth, roughness=rng.uniform(0, 0.4, (48, 64)),
                   radiance=rng.uniform(0, 1, (48, 64, 3)))
    if world != "colour":
        f = dataclasses.replace(f, environment_map=smooth_map(32, 64, seed=5) * 2)
    cfg = SSSRConfig(environment_mirror_fallback=world == "map_mirror_fallback", samples_per_quad=4)
    cls, a, b = both(gpu, f, cfg)
    assert_parity(f, cfg, cls, a, b)
    miss = cls.glossy & (a.confidence == 0)
    if world != "colour":  # the misses read the map, not one colour
        assert miss.sum() > 50 and np.ptp(b.radiance[miss], axis=0).max() > 0.05


def test_hard_environment_stays_finite(gpu):
    """Intensity 1000 at a clamp near the float32 maximum: the environment saturates, never Inf."""
    f = Frame.from_arrays(**{**floor_arrays(32, 20), "radiance_clamp": 3e38})
    cfg = SSSRConfig(environment_intensity=1000.0, radiance_clamp=3e38)
    cls, a, b = both(gpu, f, cfg)
    assert np.isfinite(b.radiance).all() and np.isfinite(b.ray_length).all()
    check_trace(f, cfg, cls, b, env_of(f, cfg))


def test_silhouette_walk_resumes_rays_on_the_gpu(gpu):
    """The demo scene's mirror rays that stop behind a silhouette walk on and resume the march on
    the GPU, as many as on the CPU; without the walk none does, and the trace differs."""
    f = demo(160, 90)
    cls, a, b = both(gpu, f, SSSRConfig())
    assert a.stats["resumed_behind_silhouettes"] > 20
    assert b.stats["resumed_behind_silhouettes"] == a.stats["resumed_behind_silhouettes"]
    _, ag, bg = both(gpu, f, SSSRConfig(silhouette_steps=0))  # the glossy rays' walk alone
    assert ag.stats["resumed_behind_silhouettes"] > 0
    assert bg.stats["resumed_behind_silhouettes"] == ag.stats["resumed_behind_silhouettes"]
    _, a0, b0 = both(gpu, f, SSSRConfig(silhouette_steps=0, silhouette_glossy_steps=0))
    assert a0.stats["resumed_behind_silhouettes"] == b0.stats["resumed_behind_silhouettes"] == 0
    moved = np.abs(b.ray_hit[:, :2] - b0.ray_hit[:, :2]).max(-1) > 1.0
    assert moved.sum() >= a.stats["resumed_behind_silhouettes"] // 2  # the walk moved the GPU's ray ends
    assert np.mean(moved == (np.abs(a.ray_hit[:, :2] - a0.ray_hit[:, :2]).max(-1) > 1.0)) >= 0.995
    assert (b.iterations > b0.iterations).sum() > 0  # resumed marches add their steps


def test_silhouette_walk_crosses_texels_in_float32(gpu):
    """At 1280x720 a walk step's nudge past a texel boundary along the minor axis is below the
    float32 rounding of a pixel position; the shader then sets the crossed coordinate past the
    boundary, so the walk resumes the same rays as the CPU's float64 walk (without it about 15 %
    fewer). The glossy rays' walk (up to 128 texels, so float32 positions drift further from the
    CPU's along it) resumes the same rays within 0.5 % (1594 against 1593 measured), and the trace
    meets the parity bounds."""
    f = demo(1280, 720)
    cfg = SSSRConfig(silhouette_glossy_steps=0)   # the mirror rays' walk
    cls, a, b = both(gpu, f, cfg)
    assert a.stats["resumed_behind_silhouettes"] > 500
    assert b.stats["resumed_behind_silhouettes"] == a.stats["resumed_behind_silhouettes"]
    assert_parity(f, cfg, cls, a, b)
    cfg = SSSRConfig()   # both walks
    cls, a, b = both(gpu, f, cfg)
    n_cpu, n_gpu = a.stats["resumed_behind_silhouettes"], b.stats["resumed_behind_silhouettes"]
    assert n_cpu > 1000 and abs(n_gpu - n_cpu) <= 0.005 * n_cpu
    assert_parity(f, cfg, cls, a, b)


def test_hit_refinement_changes_the_mirror_hits_as_on_the_cpu(gpu):
    """Refinement on: the mirror rays' hits are sub-pixel points and their radiance the depth-aware
    bilinear fetch; off: the march's end and the hit texel's radiance. The GPU follows the CPU in
    both, and the two differ (so the parity above covers the refinement)."""
    f = demo(160, 90)
    cls, a, b = both(gpu, f, SSSRConfig())
    _, a0, b0 = both(gpu, f, SSSRConfig(hit_refinement=False))
    hit = cls.mirror & (b.confidence > 0) & (b0.confidence > 0)
    assert hit.sum() > 100
    shift = np.abs(b.hit_pixel[hit] - b0.hit_pixel[hit]).max(-1)
    cpu_shift = np.abs(a.hit_pixel[hit] - a0.hit_pixel[hit]).max(-1)
    assert np.mean(shift > 1e-3) > 0.3  # refined hits moved inside their texel (on facing walls the end is the cut)
    assert np.mean((shift > 1e-3) == (cpu_shift > 1e-3)) >= 0.995
    assert np.all(shift <= 1.0 + 1e-4)
    changed = np.abs(b.radiance[hit] - b0.radiance[hit]).max(-1) > 1e-3
    assert changed.mean() > 0.1
    assert np.mean(np.abs(a.hit_pixel[hit] - b.hit_pixel[hit]).max(-1) <= 1e-2) >= 0.995
    rl = np.asarray(cls.ray_list)
    rl = rl[cls.alpha[rl[:, 0], rl[:, 1]] >= MIRROR_ALPHA]  # glossy rays keep the texel's radiance either way
    assert rl.shape[0] > 100
    assert np.array_equal(b.radiance[rl[:, 0], rl[:, 1]], b0.radiance[rl[:, 0], rl[:, 1]])


def _world_map():
    from tests.support.hdri import procedural_hdri
    return procedural_hdri(128, 64)


@pytest.mark.parametrize("cfg", [SSSRConfig(), SSSRConfig(samples_per_quad=4),
                                 SSSRConfig(samples_per_quad=4, environment_mirror_fallback=True),
                                 SSSRConfig(environment_ray_prefilter=0.0, environment_intensity=3.0)],
                         ids=["default", "spq4", "mirror_fallback", "raw_map"])
def test_captured_world_map(gpu, cfg):
    """A frame whose world is a captured map: the misses read the prefiltered levels along each ray
    (environment.ray_sample) on the GPU as on the CPU, and the map is what they read (the flat
    world gives other radiance)."""
    f = demo(160, 90, env_map=_world_map())
    cls, a, b = both(gpu, f, cfg)
    assert_parity(f, cfg, cls, a, b)
    miss = cls.glossy & (a.confidence == 0)
    assert miss.sum() > 100
    flat = gpu_intersect.intersect(demo(160, 90), depth_pyramid.build_depth_pyramid(f), cls, cfg, 1, ctx=gpu)
    assert np.mean(np.abs(flat.radiance[miss] - b.radiance[miss]).max(-1) > 1e-2) > 0.5


def test_world_map_on_a_glossy_floor(gpu):
    """A glossy floor whose rays all leave the screen: every ray reads the map."""
    from tests.passes.test_environment import floor_frame, smooth_map
    f, _, hit = floor_frame(roughness=0.3, env_map=smooth_map(32, 64, seed=7) * 3)
    cfg = SSSRConfig()
    cls, a, b = both(gpu, f, cfg)
    assert_parity(f, cfg, cls, a, b)
    assert (a.confidence == 0).all() and np.ptp(b.radiance[cls.glossy], axis=0).max() > 0.1


def test_world_map_at_the_pole_and_across_the_seam(gpu):
    """A mirror floor seen from straight above through a narrow lens: its rays leave close to +Z,
    within half a row of the map's pole and on both sides of the seam (u = 0 / 1), where the
    lookup blends towards the pole value and wraps."""
    from tests.passes.test_environment import smooth_map
    h, w = 36, 48
    cam = look_at_camera((0.0, 0.0, 3.0), (0.0, 0.02, 0.0), width=w, height=h, fov_x_deg=12.0)
    px, py = cam.pixel_centres()
    d = cam.view_to_world(cam.unproject(px, py, np.ones((h, w)))) - cam.position
    p = cam.position + d * (-cam.position[2] / d[..., 2])[..., None]
    img = smooth_map(32, 64, seed=11) * 2
    img[:2] = [4.0, 0.5, 0.2]  # the rows around the pole unlike their mean: the pole rule shows
    img[:2, ::2] = [0.2, 0.5, 4.0]
    f = Frame.from_arrays(depth=-cam.world_to_view(p)[..., 2], normal=np.broadcast_to([0.0, 0.0, 1.0], (h, w, 3)),
                          roughness=np.zeros((h, w)), radiance=np.full((h, w, 3), 0.1), camera=cam,
                          environment=(0.3, 0.3, 0.3), environment_map=img)
    mirror = d * np.array([1.0, 1.0, -1.0])
    u = np.mod(0.5 - np.arctan2(mirror[..., 1], mirror[..., 0]) / (2 * np.pi), 1.0)  # environment.py's equirect
    v = np.arccos(mirror[..., 2] / np.linalg.norm(mirror, axis=-1)) / np.pi
    assert np.mean(v < 0.5 / 32) > 0.2 and (u < 0.1).any() and (u > 0.9).any()
    cfg = SSSRConfig()
    cls, a, b = both(gpu, f, cfg)
    assert cls.ray_count == h * w and (a.confidence == 0).all()
    assert_parity(f, cfg, cls, a, b)


def test_world_map_goes_up_once(gpu):
    """The prefiltered levels are uploaded the first time a map is seen and kept by content hash."""
    from core.passes import environment
    gpu.pipelines.pop("intersect.environment", None)  # start empty: earlier tests on this device uploaded maps
    f = demo(32, 18, env_map=_world_map())
    g1, n1 = gpu_intersect.environment_on_device(gpu, f)
    g2, n2 = gpu_intersect.environment_on_device(gpu, f)
    assert n1 == environment.for_frame(f, SSSRConfig()).data.nbytes and g2 is g1 and n2 == 0
    other = demo(32, 18, env_map=_world_map()[::-1].copy())
    g3, n3 = gpu_intersect.environment_on_device(gpu, other)
    assert g3 is not g1 and n3 == n1
    assert gpu_intersect.environment_on_device(gpu, demo(32, 18)) == (None, 0)


def test_hard_world_map_stays_finite(gpu):
    """A map at TEXEL_MAX (a 1e30 sun) at intensity 1000 and a clamp near the float32 maximum:
    the lookups saturate at the clamp, never Inf."""
    img = np.full((16, 32, 3), 0.5, np.float32)
    img[4:6, 10:12] = np.inf  # sanitised to environment.TEXEL_MAX
    f = demo(64, 36, env_map=img)
    cfg = SSSRConfig(environment_intensity=1000.0, radiance_clamp=3e38, environment_ray_prefilter=0.0)
    cls, a, b = both(gpu, f, cfg)
    assert np.isfinite(b.radiance).all() and np.isfinite(b.ray_length).all()
    assert b.radiance.max() <= 3e38 and np.abs(b.radiance - a.radiance).max() <= 1e-3 * (1.0 + np.abs(a.radiance)).max()


def test_half_readback_rounds_and_flags_overflow(gpu):
    from core.gpu.runtime import pack_half, read_many, upload
    vals = np.array([0.5, -2.0, 1.0 / 3.0, 65504.0, 1e-3, 7.0], np.float32)
    for data, flagged in ((vals, False), (np.append(vals, 7e4).astype(np.float32), True)):
        rec = Recorder(gpu, timing=False)
        half, flag = pack_half(rec, upload(gpu, data), data.size, "pack_half")
        rec.submit()
        got, f = read_many(gpu, [(half, np.float16, (data.size,)), (flag, np.uint32, (1,))])
        assert bool(f[0]) == flagged
        if not flagged:
            assert np.array_equal(got, data.astype(np.float16))


def test_one_dimensional_passes_beyond_the_workgroup_limit(gpu):
    """More than 32768 x 64 invocations (a 3840x2160 frame needs 129600 workgroups of 64): the
    dispatch goes 2-D (runtime.dispatch_1d) and every element is still written once."""
    from core.gpu.runtime import pack_half, read_many, upload
    n = 2 * 64 * 32768 + 2 * 64 * 3 + 6  # floats: words beyond the first row of workgroups
    data = (np.arange(n) % 2048).astype(np.float32)
    rec = Recorder(gpu, timing=False)
    half, flag = pack_half(rec, upload(gpu, data), n, "pack_half")
    rec.submit()
    got, f = read_many(gpu, [(half, np.float16, (n,)), (flag, np.uint32, (1,))])
    assert not f[0] and np.array_equal(got, data.astype(np.float16))
