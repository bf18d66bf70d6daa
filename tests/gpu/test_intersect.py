"""GPU blue noise and Intersect against the CPU pass, ray by ray (the same ray list uploaded): the
march ends within a texel, the hit confidence and radiance agree; float32 against the CPU's
float64 moves a few rays grazing a cell boundary, so the agreement is asserted per ray and as a
share. The hard-case guarantees of the trace (finite, bounded, confidence in [0, 1]) hold."""
import numpy as np
import pytest

import tools.analytic as A
from core.config import SSSRConfig
from core.gpu.chain import GPU_TRACE
from core.gpu import intersect as gpu_intersect
from core.gpu.runtime import Recorder, read
from core.io.camera import look_at_camera
from core.io.frame import Frame
from core.passes import classify, depth_pyramid, intersect
from core.passes.blue_noise import blue_noise_for_frame
from core.passes.vndf import disk_table
from tests.support.hard_guarantees import check_trace, env_of, floor_arrays, make_frame, ortho_camera


def demo(w, h, k=0):
    cam = look_at_camera((0.3 + 0.02 * k, -6.5, 2.3), (0.0, 2.5, 0.9), width=w, height=h, fov_x_deg=55.0,
                         clip_start=0.1, clip_end=100.0)
    return A.render(A.demo_scene(), cam, frame_number=k + 1)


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
    check_trace(f, cfg, cls, b, env_of(f, cfg))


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
def test_demo_scene(gpu, spq):
    f = demo(160, 90)
    cfg = SSSRConfig(**GPU_TRACE, samples_per_quad=spq)
    cls, a, b = both(gpu, f, cfg)
    assert_parity(f, cfg, cls, a, b)
    assert np.mean(b.iterations == a.iterations) >= 0.99
    assert (b.confidence > 0).sum() > 0.2 * cls.ray_count  # the scene has hits to compare


def test_floor_and_settings(gpu):
    f = Frame.from_arrays(**floor_arrays(64, 48))
    for cfg in (SSSRConfig(**GPU_TRACE), SSSRConfig(**GPU_TRACE, most_detailed_mip=2, max_traversal_iterations=7, depth_thickness=0.0),
                SSSRConfig(**GPU_TRACE, seed=12345, environment_intensity=1000.0)):
        cls, a, b = both(gpu, f, cfg, frame_index=5)
        assert_parity(f, cfg, cls, a, b)


def test_orthographic(gpu):
    rng = np.random.default_rng(4)
    depth = np.linspace(2.0, 8.0, 48)[:, None] + rng.uniform(0, 0.05, (48, 64))
    f = make_frame(48, 64, cam=ortho_camera(64, 48), depth=depth, roughness=rng.uniform(0, 0.4, (48, 64)),
                   radiance=rng.uniform(0, 1, (48, 64, 3)))
    cls, a, b = both(gpu, f, SSSRConfig(**GPU_TRACE))
    assert_parity(f, SSSRConfig(**GPU_TRACE), cls, a, b)


def test_hard_environment_stays_finite(gpu):
    """Intensity 1000 at a clamp near the float32 maximum: the environment saturates, never Inf."""
    f = Frame.from_arrays(**{**floor_arrays(32, 20), "radiance_clamp": 3e38})
    cfg = SSSRConfig(**GPU_TRACE, environment_intensity=1000.0, radiance_clamp=3e38)
    cls, a, b = both(gpu, f, cfg)
    assert np.isfinite(b.radiance).all() and np.isfinite(b.ray_length).all()
    check_trace(f, cfg, cls, b, env_of(f, cfg))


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
