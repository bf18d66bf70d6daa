"""GPU blur against core/denoiser/blur.py (float32 sums against its float64: float16 tolerance),
with and without the history's luminance stop; pass-through exact; the output within the range
of what it averages."""
import numpy as np
import pytest

from core.denoiser import blur, spatial, temporal
from core.gpu import blur as gpu_blur
from tests.gpu.test_spatial import frame2_trace


def temporal_inputs():
    """Frame 2 of the analytic camera move through the CPU chain up to the temporal resolve."""
    f, cls, cfg, tr, state = frame2_trace()
    s, rl, _ = spatial.resolve_spatial(tr.radiance, tr.ray_length, f, cls, cfg, history=state.history)
    t, _, hist, _ = temporal.resolve_temporal(s, rl, f, cls, state.history, cfg)
    return f, cls, cfg, t, hist


@pytest.mark.parametrize("with_history", [True, False])
@pytest.mark.parametrize("sigmas", [(0.001, 0.01), (0.02, 0.02)], ids=["smooth", "step"])
def test_blur_equals_cpu(gpu, with_history, sigmas):
    f, cls, cfg, t, hist = temporal_inputs()
    cfg = cfg.with_overrides(blur_roughness_sigma_min=sigmas[0], blur_roughness_sigma_max=sigmas[1])
    h = hist if with_history else None
    a, _ = blur.resolve_blur(t, f, cls, cfg, history=h)
    b, st = gpu_blur.resolve_blur(t, f, cls, cfg, history=h, ctx=gpu)
    nd = cls.needs_denoiser
    assert nd.sum() > 500 and st["pixels"] == nd.sum()
    assert np.array_equal(b[~nd], t[~nd])
    assert np.allclose(b[nd], a[nd], rtol=1e-3, atol=1e-5)  # float16 tolerance
    assert np.abs(b[nd] - t[nd]).max() > 1e-3  # the blur did change the denoised pixels
    assert np.isfinite(b).all() and b.min() >= 0
    assert np.all(b[nd].max(0) <= t[nd].max(0) * (1 + 1e-6))
