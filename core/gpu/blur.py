"""The denoiser's 5x5 blur on the GPU (blur.wgsl), the interface of core.denoiser.blur.resolve_blur."""
from __future__ import annotations

import time

import numpy as np

from ..config import SSSRConfig
from ..denoiser.constants import BLUR_LUMINANCE_K
from ..denoiser.history import history_usable
from .buffers import GpuTemporalHistory, upload_classification
from .device import GpuContext
from .runtime import Recorder, bind, dispatch_1d, pipeline, read_many, uniform, upload, zeros


def history_planes(ctx: GpuContext, history, h: int, w: int):
    """The history's noise estimate (float16 bits) and sample count (x 64) in one u32 a pixel, or
    None when the history cannot be used (no luminance stop): a GpuTemporalHistory's own buffer
    (core/gpu/temporal.py), a TemporalHistory's planes uploaded (4 B/px)."""
    if history_usable(history, h, w) is not None:
        return None
    if isinstance(history, GpuTemporalHistory):
        return history.ns
    packed = (history.sample_count.astype(np.uint32) << 16) | history.noise.view(np.uint16).astype(np.uint32)
    return upload(ctx, packed, "history noise and samples")


def encode_blur(rec: Recorder, h: int, w: int, rad_buf, rough_buf, flags_buf, flag_words: int, cfg: SSSRConfig,
                nu_samp_buf=None):
    """Record the blur (stage "blur") of the (H, W, 3) float32 rad_buf; returns the output buffer."""
    ctx = rec.ctx
    out = zeros(ctx, 12 * h * w, "blurred", rec=rec)
    par = uniform(ctx, "blur.wgsl", dict(
        width=w, height=h, use_lum=nu_samp_buf is not None, flag_words=flag_words, s_min=cfg.blur_roughness_sigma_min,
        s_max=cfg.blur_roughness_sigma_max, r_full=cfg.spatial_full_roughness, k_lum=BLUR_LUMINANCE_K))
    pipe = pipeline(ctx, "blur.wgsl", "blur")
    with rec.stage("blur") as p:
        p.set_pipeline(pipe)
        p.set_bind_group(0, bind(ctx, pipe, p=par, rad=rad_buf, rough=rough_buf, flags=flags_buf,
                                 nu_samp=nu_samp_buf or zeros(ctx, 4, "no history", rec=rec), out=out))
        dispatch_1d(p, h * w)
    return out


def resolve_blur(radiance, frame, classification, cfg: SSSRConfig, history=None, *, ctx: GpuContext):
    """(radiance (H, W, 3) float32, stats), as the CPU pass."""
    t0 = time.perf_counter()
    h, w = frame.height, frame.width
    gc = upload_classification(ctx, classification, h, w)
    rec = Recorder(ctx, timing=False)
    out = encode_blur(rec, h, w, upload(ctx, np.ascontiguousarray(radiance, np.float32), "radiance"),
                      upload(ctx, np.ascontiguousarray(frame.roughness, np.float32), "roughness"), gc.flags,
                      gc.flag_words, cfg, history_planes(ctx, history, h, w))
    rec.submit()
    res, = read_many(ctx, [(out, np.float32, (h, w, 3))])
    return res, {"pixels": int(np.count_nonzero(classification.needs_denoiser)),
                 "tiles": int(np.count_nonzero(classification.tile_needs_denoiser)),
                 "ms": (time.perf_counter() - t0) * 1e3}
