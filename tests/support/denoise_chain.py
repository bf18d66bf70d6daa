"""Runs classify -> depth pyramid -> intersect -> spatial -> temporal -> blur over a sequence of
analytic frames (the real trace), carrying history and variance, for the denoiser sequence tests."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.denoiser.blur import resolve_blur
from core.passes.classify import classify_tiles
from core.passes.depth_pyramid import build_depth_pyramid
from core.passes.intersect import intersect
from core.denoiser.spatial import resolve_spatial
from core.denoiser.temporal import resolve_temporal


@dataclass
class ChainFrame:
    raw: np.ndarray
    spatial: np.ndarray
    temporal: np.ndarray
    out: np.ndarray
    variance: np.ndarray
    cls: object
    stats: dict = field(default_factory=dict)


def trace(frame, cfg, frame_index, variance=None):
    cls = classify_tiles(frame, cfg, variance)
    tr = intersect(frame, build_depth_pyramid(frame), cls, cfg, frame_index)
    return cls, tr


def run_sequence(frames, cfg, *, seed_offset=0, scale=True):
    history, variance, out = None, None, []
    for k, f in enumerate(frames):
        cls, tr = trace(f, cfg, k + seed_offset, variance)
        s, rl, ss = resolve_spatial(tr.radiance, tr.ray_length, f, cls, cfg, history=history if scale else None) if cfg.spatial_enabled else (tr.radiance, tr.ray_length, {})
        t, variance, history, ts = resolve_temporal(s, rl, f, cls, history, cfg)
        b, bs = resolve_blur(t, f, cls, cfg, history=history if scale else None) if cfg.blur_enabled else (t, {})
        out.append(ChainFrame(tr.radiance, s, t, b, variance, cls, {"spatial": ss, "temporal": ts, "blur": bs}))
    return out


def reference_mean(frame, cfg, n_frames=24, start=1000):
    """Converged expectation of the raw trace: mean of n_frames traces at 4 samples per quad."""
    ref_cfg = cfg.with_overrides(samples_per_quad=4, variance_guided_tracing=False)
    acc = np.zeros((frame.height, frame.width, 3), np.float64)
    for k in range(n_frames):
        _, tr = trace(frame, ref_cfg, start + k)
        acc += tr.radiance
    return (acc / n_frames).astype(np.float32)


def rmse(a, b, mask):
    if not np.any(mask):
        return 0.0
    d = (a.astype(np.float64) - b)[mask]
    return float(np.sqrt(np.mean(d * d)))
