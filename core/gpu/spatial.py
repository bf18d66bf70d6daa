"""The denoiser's spatial resolve on the GPU (spatial.wgsl), the interface of
core.denoiser.spatial.resolve_spatial."""
from __future__ import annotations

import time

import numpy as np

from ..config import SSSRConfig
from ..denoiser.constants import SPATIAL_GUIDE_K
from ..denoiser.history import history_usable
from .blur import history_planes
from .buffers import GpuTemporalHistory, upload_classification
from .device import GpuContext
from .runtime import Recorder, bind, dispatch_1d, pipeline, read_many, uniform, upload, zeros


def _dispatch(p, pipe, bind, n):
    p.set_pipeline(pipe)
    p.set_bind_group(0, bind)
    dispatch_1d(p, n)


def encode_spatial(rec: Recorder, frame, rad_buf, bufs: dict, flags_buf, flag_words: int, cfg: SSSRConfig,
                   history=None):
    """Record the spatial resolve (stage "spatial") of the (H, W, 3) float32 rad_buf; bufs holds the
    frame's "depth", "normal", "roughness" buffers and, where uploaded, "motion". history: last
    frame's history for the guide: a GpuTemporalHistory (core/gpu/temporal.py, read where it is), a
    TemporalHistory (its radiance and planes uploaded), or None. Returns the output buffer."""
    ctx = rec.ctx
    h, w = frame.height, frame.width
    use_guide = history_usable(history, h, w) is None
    has_motion = use_guide and frame.motion is not None
    par = uniform(ctx, "spatial.wgsl", dict(
        width=w, height=h, use_guide=use_guide, has_motion=has_motion, flag_words=flag_words,
        nsig=cfg.spatial_normal_sigma, inv_dsig=1.0 / cfg.spatial_depth_sigma, r_full=cfg.spatial_full_roughness,
        k_guide=SPATIAL_GUIDE_K))
    out = zeros(ctx, 12 * h * w, "spatial", rec=rec)
    g_lum = zeros(ctx, 4 * h * w if use_guide else 4, "guide luminance", rec=rec)
    g_isg = zeros(ctx, 4 * h * w if use_guide else 4, "guide stop", rec=rec)
    spatial = pipeline(ctx, "spatial.wgsl", "spatial")
    with rec.stage("spatial") as p:
        if use_guide:
            guide = pipeline(ctx, "spatial.wgsl", "guide", {"GUIDE": 1})
            motion = zeros(ctx, 4, rec=rec)
            if has_motion:
                motion = bufs.get("motion") or upload(ctx, np.ascontiguousarray(frame.motion, np.float32), "motion")
            h_rad = (history.rad if isinstance(history, GpuTemporalHistory) else
                     upload(ctx, np.ascontiguousarray(history.radiance, np.float32), "history radiance"))
            _dispatch(p, guide, bind(ctx, guide, p=par, flags=flags_buf, g_lum=g_lum, g_isg=g_isg, h_rad=h_rad,
                                     nu_samp=history_planes(ctx, history, h, w), motion=motion), h * w)
        _dispatch(p, spatial, bind(ctx, spatial, p=par, flags=flags_buf, g_lum=g_lum, g_isg=g_isg, rad=rad_buf,
                                   depth=bufs["depth"], normal=bufs["normal"], rough=bufs["roughness"], out=out), h * w)
    return out


def resolve_spatial(radiance, ray_length, frame, classification, cfg: SSSRConfig, history=None, *,
                    ctx: GpuContext):
    """(radiance (H, W, 3) float32, ray_length passed through, stats), as the CPU pass."""
    t0 = time.perf_counter()
    h, w = frame.height, frame.width
    gc = upload_classification(ctx, classification, h, w)
    bufs = {k: upload(ctx, np.ascontiguousarray(getattr(frame, k), np.float32), k)
            for k in ("depth", "normal", "roughness")}
    rec = Recorder(ctx, timing=False)
    out = encode_spatial(rec, frame, upload(ctx, np.ascontiguousarray(radiance, np.float32), "radiance"), bufs,
                         gc.flags, gc.flag_words, cfg, history)
    rec.submit()
    res, = read_many(ctx, [(out, np.float32, (h, w, 3))])
    return res, ray_length, {"pixels": int(np.count_nonzero(classification.needs_denoiser)),
                             "ms": (time.perf_counter() - t0) * 1e3}
