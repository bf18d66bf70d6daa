"""GPU Reflection and Composite against the CPU pass (float32 against its float64 sums), and the
saturation at the float32 maximum where the CPU pass saturates."""
import numpy as np
import pytest

from core.config import SSSRConfig
from core.gpu import composite as gpu_composite
from core.io.frame import Frame
from core.passes import classify, composite
from tests.support.hard_guarantees import floor_arrays

F32_MAX = float(np.finfo(np.float32).max)


def both(gpu, f, traced, env):
    cls = classify.classify_tiles(f, SSSRConfig())
    return (composite.reflection_and_composite(f, traced, cls, env),
            gpu_composite.reflection_and_composite(f, traced, cls, env, ctx=gpu))


@pytest.mark.parametrize("traced", [True, False])
def test_equals_cpu(gpu, traced):
    f = Frame.from_arrays(**floor_arrays(61, 37))
    tr = np.random.default_rng(1).uniform(0, 2, (37, 61, 3)).astype(np.float32) if traced else None
    (ra, ca, wa), (rb, cb, wb) = both(gpu, f, tr, f.environment_light(1.0, 65504.0))
    assert wa == wb == "ran"
    assert np.array_equal(ra, rb)
    assert np.allclose(cb, ca, rtol=1e-6, atol=1e-7)


def test_rough_fill_per_pixel(gpu):
    """A captured map's rough fill (environment.rough_fill: (H, W, 3), one value per rough pixel),
    a few at the float32 maximum: the rough pixels take their own value, saturated as on the CPU."""
    f = Frame.from_arrays(**floor_arrays(61, 37))
    cls = classify.classify_tiles(f, SSSRConfig())
    rough = f.reflective & ~cls.glossy
    assert rough.sum() > 50
    env = np.where(rough[..., None], np.random.default_rng(2).uniform(0, 3, (37, 61, 3)), 0.0).astype(np.float32)
    ys, xs = np.nonzero(rough)
    env[ys[:5], xs[:5]] = F32_MAX
    tr = np.random.default_rng(1).uniform(0, 2, (37, 61, 3)).astype(np.float32)
    (ra, ca, wa), (rb, cb, wb) = both(gpu, f, tr, env)
    assert wa == wb == "ran" and np.array_equal(ra, rb)
    assert np.allclose(cb, ca, rtol=1e-6, atol=1e-7) and np.isfinite(cb).all()
    assert np.unique(rb[rough][:, 0]).size > rough.sum() // 2  # per pixel, not one colour


def test_without_glossy_passes(gpu):
    a = floor_arrays(24, 16)
    a["glossy_color"] = None
    f = Frame.from_arrays(**a)
    (ra, ca, wa), (rb, cb, wb) = both(gpu, f, None, f.environment_light(1.0, 65504.0))
    assert ca is None and cb is None and wa == wb and np.array_equal(ra, rb)


def test_saturates_at_the_float32_maximum(gpu):
    a = floor_arrays(24, 16)
    a.update(radiance=np.full((16, 24, 3), 3e38), glossy_color=np.full((16, 24, 3), 3e38),
             glossy_indirect=np.full((16, 24, 3), 2e38), radiance_clamp=3.4e38)
    f = Frame.from_arrays(**a)
    env = np.full(3, 3e38, np.float32)
    tr = np.full((16, 24, 3), 3.3e38, np.float32)
    (ra, ca, _), (rb, cb, _) = both(gpu, f, tr, env)
    assert np.isfinite(rb).all() and np.isfinite(cb).all() and cb.min() >= 0
    assert np.array_equal(ra, rb)  # rough pixels: Indirect + environment saturated in both
    assert np.allclose(cb, ca, rtol=1e-6)


@pytest.mark.parametrize("ortho", [False, True])
def test_rough_fill_of_a_world_map_looked_up_on_the_gpu(gpu, ortho, tmp_path, monkeypatch):
    """A captured map's rough fill computed by the composite (GpuRoughFill, composite.wgsl
    WORLD_MAP) against environment.rough_fill on the CPU: the prefiltered map along each rough
    pixel's mirror direction at its roughness, 0 elsewhere; float32 against the CPU's float64, so a
    handful of pixels at a texel edge of a bright sun may differ more. The Reflection of a rough
    pixel is its Glossy Indirect plus that fill, as with the fill made on the CPU."""
    from core.gpu import intersect as gpu_intersect
    from core.passes import environment
    from tests.support.hard_guarantees import ortho_camera
    from tests.support.hdri import procedural_hdri
    monkeypatch.setenv("SSSR_ENVIRONMENT_CACHE", str(tmp_path / "envcache"))
    environment._memory.clear()
    gpu.pipelines.pop("intersect.environment", None)
    h, w = 37, 61
    a = floor_arrays(w, h)
    rng = np.random.default_rng(3)
    a["roughness"] = rng.uniform(0.0, 1.0, (h, w))  # mirrors, glossy and rough pixels
    n = np.asarray(a["normal"], np.float64) + np.where(np.any(a["normal"] != 0, -1, keepdims=True),
                                                       rng.normal(0, 0.3, (h, w, 3)), 0.0)
    a["normal"] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    if ortho:
        a["camera"] = ortho_camera(w, h)
    f = Frame.from_arrays(**a, environment_map=procedural_hdri(64, 32))
    cfg = SSSRConfig(environment_intensity=1.5)
    cls = classify.classify_tiles(f, cfg)
    env = environment.for_frame(f, cfg)
    mask = f.reflective & ~cls.glossy
    assert mask.sum() > 200 and not env.constant
    want = environment.rough_fill(f, env, mask)
    genv, _ = gpu_intersect.environment_on_device(gpu, f)
    fill = gpu_composite.GpuRoughFill(gpu, genv, env, f.camera)
    rec = gpu_composite.Recorder(gpu, timing=False)
    bufs = gpu_composite.frame_buffers(gpu, f)
    bufs["roughness"] = gpu_composite.upload(gpu, np.ascontiguousarray(f.roughness, np.float32), "roughness")
    gc = gpu_intersect.upload_classification(gpu, cls, h, w)
    refl, _ = gpu_composite.encode_composite(rec, h, w, bufs, gc.flags, None, fill, True, True)
    rec.submit()
    got = fill.numpy()
    assert np.isfinite(got).all() and np.all(got[~mask] == 0)
    close = np.abs(got - want).max(-1) <= 1e-3 * (1.0 + np.abs(want).max(-1))
    assert close[mask].mean() >= 0.99, f"{(~close[mask]).sum()} of {mask.sum()} rough pixels differ"
    assert np.unique(got[mask][:, 0]).size > mask.sum() // 2  # per pixel, not one colour
    cpu_refl, _, _ = composite.reflection_and_composite(f, None, cls, want)
    r = gpu_composite.read(gpu, refl, np.float32, (h, w, 3))
    ok = np.abs(r - cpu_refl).max(-1) <= 1e-3 * (1.0 + np.abs(cpu_refl).max(-1))
    assert ok[mask].mean() >= 0.99
