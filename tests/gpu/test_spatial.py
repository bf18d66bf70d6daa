"""GPU spatial resolve against core/denoiser/spatial.py (float32 sums and libm-free stops against
the CPU's: float16 tolerance), with last frame's history as the guide and without; pass-through
exact; within the range of what it averages."""
import numpy as np
import pytest

from core.config import SSSRConfig
from core.denoiser import spatial
from core.gpu import spatial as gpu_spatial
from core.passes import classify, depth_pyramid, intersect
from core.pipeline import SequenceState, run_frame
from tests.gpu.test_chain import sequence


def frame2_trace():
    """Frame 2 of the analytic camera move (96x64) traced by the CPU chain: (frame, classification,
    config, trace, the state after frame 1)."""
    frames = sequence(96, 64, 2)
    cfg = SSSRConfig(backend="cpu")
    state = run_frame(frames[0], cfg, SequenceState()).state
    f = frames[1]
    cls = classify.classify_tiles(f, cfg, state.variance)
    tr = intersect.intersect(f, depth_pyramid.build_depth_pyramid(f), cls, cfg, f.frame_number + cfg.seed)
    return f, cls, cfg, tr, state


@pytest.mark.parametrize("with_history", [True, False])
def test_spatial_equals_cpu(gpu, with_history):
    f, cls, cfg, tr, state = frame2_trace()
    hist = state.history if with_history else None
    a, rl_a, _ = spatial.resolve_spatial(tr.radiance, tr.ray_length, f, cls, cfg, history=hist)
    b, rl_b, _ = gpu_spatial.resolve_spatial(tr.radiance, tr.ray_length, f, cls, cfg, history=hist, ctx=gpu)
    nd = cls.needs_denoiser
    assert nd.sum() > 500 and rl_b is tr.ray_length
    assert np.array_equal(b[~nd], tr.radiance[~nd])
    assert np.allclose(b[nd], a[nd], rtol=1e-3, atol=1e-5)
    assert np.abs(b[nd] - tr.radiance[nd]).max() > 1e-2  # the resolve did average
    assert np.isfinite(b).all() and b.min() >= 0
    assert np.all(b[nd].max(0) <= tr.radiance[cls.glossy].max(0) * (1 + 1e-6))
