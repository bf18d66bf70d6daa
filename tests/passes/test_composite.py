"""The fused composite kernel equals the plain NumPy reflection_layer + composite (its oracle)."""
import numpy as np
import pytest

from core.passes import composite as cmp
from core.buffers import Classification
from core.io.camera import look_at_camera
from core.io.frame import Frame


def random_frame(h, w, seed, big=False, with_passes=True):
    rng = np.random.default_rng(seed)
    depth = np.where(rng.random((h, w)) < 0.2, 1e10, rng.uniform(0.5, 50, (h, w)))
    normal = rng.normal(size=(h, w, 3))
    normal[rng.random((h, w)) < 0.1] = 0
    scale = 3e38 if big else 4.0
    rad = lambda: rng.random((h, w, 3)) * scale  # noqa: E731
    kw = dict(glossy_color=rng.random((h, w, 3)), glossy_indirect=rad()) if with_passes else {}
    f = Frame.from_arrays(depth=depth, normal=normal, roughness=rng.random((h, w)), radiance=rad(),
                          camera=look_at_camera((0, -5, 1), (0, 0, 0), width=w, height=h),
                          radiance_clamp=3.0e38 if big else 65504.0, **kw)
    glossy = f.reflective & (f.roughness < 0.45)
    z = np.zeros((h, w), bool)
    cls = Classification(glossy=glossy, mirror=z, needs_ray=glossy, needs_denoiser=glossy, copy_h=z, copy_v=z,
                         copy_d=z, ray_list=np.zeros((0, 2), np.int32), tile_needs_denoiser=np.zeros((1, 1), bool),
                         alpha=f.roughness ** 2)
    traced = (rng.random((h, w, 3)) * scale).astype(np.float32)
    return f, cls, traced


@pytest.mark.parametrize("h,w,seed,big,passes,has_traced", [
    (17, 23, 0, False, True, True), (1, 1, 1, False, True, True), (9, 31, 2, True, True, True),
    (12, 8, 3, False, False, True), (12, 8, 4, False, True, False)])
def test_fused_kernel_matches_numpy_oracle(h, w, seed, big, passes, has_traced):
    f, cls, traced = random_frame(h, w, seed, big, passes)
    if not has_traced:
        traced = None
        cls.glossy[:] = False
    env = np.array([0.3, 0.5, 0.9]) * (1e38 if big else 1)
    refl_ref = cmp.reflection_layer(f, traced, cls, env)
    comp_ref, why_ref = cmp.composite(f, refl_ref)
    refl, comp, why = cmp.reflection_and_composite(f, traced, cls, env)
    np.testing.assert_allclose(refl, refl_ref, rtol=1e-6)
    assert why == why_ref
    if comp_ref is None:
        assert comp is None
    else:
        np.testing.assert_allclose(comp, comp_ref, rtol=1e-5, atol=1e-6)
        assert np.all(np.isfinite(comp)) and comp.min() >= 0
