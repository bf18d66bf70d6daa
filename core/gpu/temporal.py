"""The denoiser's temporal resolve on the GPU (temporal.wgsl), with its history kept on the GPU
between frames.

`GpuTemporalHistory` is core/denoiser/history.py's TemporalHistory as three GPU buffers, 24 B/px:
radiance (H, W, 3) float32; geo (H, W, 2) u32: [packed normal and roughness (history.pack_nr),
bfloat16 depth | float16 variance << 16]; ns (H, W) u32: float16 noise | samples x 64 << 16, the
layout the spatial guide (spatial.wgsl) and the blur (blur.wgsl) read. It has what
history_usable and the camera-cut logic read (shape, camera, frame_number); `numpy()` reads it back
as a TemporalHistory (a run can switch backends; the tests compare), `from_cpu` uploads one.
`GpuVariance` is its variance plane where the next frame's classification reads it; `numpy()`
reads back only the float16 codes (2 B/px), for the Variance layer.

`resolve_temporal(..., ctx=)` has the interface of core.denoiser.temporal.resolve_temporal (upload,
run, read back: the parity tests use it); `encode_temporal` records the pass on buffers already on
the GPU (core/gpu/chain.py).
"""
from __future__ import annotations

import dataclasses
import time
import numpy as np

from ..config import SSSRConfig
from ..denoiser.history import history_usable
from .buffers import GpuTemporalHistory, GpuVariance, history_on_gpu, upload_classification  # noqa: F401 (GpuVariance: this module's output type, named here)
from .device import GpuContext
from .runtime import Recorder, bind, dispatch_1d, pipeline, read_many, uniform, upload, zeros

on_gpu = history_on_gpu  # the name the tests and the bench use

# counters of the shader (the CPU kernel's _C_*): denoised, hit, surface, rejected, off screen
_COUNTERS = ("pixels", "hit_reprojected", "surface_reprojected", "rejected", "offscreen")


# temporal.wgsl's matrix rows, in the order reprojection_rows gives them
MATRIX_ROWS = ("cp0", "cp1", "cp2", "cp3", "vv0", "vv1", "vv2", "vv3", "vc0", "vc1", "vc2", "vc3",
               "pp0", "pp1", "pp2", "pp3", "nv0", "nv1", "nv2")


def reprojection_rows(frame, prev_camera) -> np.ndarray:
    """The shader's 19 matrix rows (Params cp0 .. nv2), composed in float64: this projection, this view ->
    previous view, this view -> previous clip, the previous projection, the previous world -> view's
    3x3 (normals); identities where there is no previous camera."""
    cam = frame.camera
    c2w = np.asarray(cam.camera_to_world, np.float64)
    if prev_camera is None:
        pw2c = pw2n = pproj = np.eye(4)
    else:
        pw2c, pw2n, pproj = (np.asarray(m, np.float64) for m in (prev_camera.world_to_camera,
                                                                  prev_camera.world_to_ndc, prev_camera.projection))
    return np.concatenate([np.asarray(cam.projection, np.float64), pw2c @ c2w, pw2n @ c2w, pproj,
                           np.pad(pw2c[:3, :3], ((0, 0), (0, 1)))])


def encode_temporal(rec: Recorder, frame, cfg: SSSRConfig, rad_buf, len_buf, bufs: dict, flags_buf, flag_words: int,
                    alpha_buf, history=None, count: bool = False):
    """Record the temporal resolve (stage "temporal") of the (H, W, 3) float32 rad_buf (this frame's
    spatial result) with the (H, W) ray lengths len_buf; bufs holds the frame's "depth", "normal",
    "roughness" and, where the frame has it, "motion" buffers. history: last frame's
    GpuTemporalHistory or None. count: the shader adds up the CPU pass's counters.
    Returns (the new GpuTemporalHistory, the counters buffer)."""
    ctx = rec.ctx
    h, w = frame.height, frame.width
    why_not = history_usable(history, h, w)
    use = why_not is None
    has_motion = use and frame.motion is not None and "motion" in bufs
    m = reprojection_rows(frame, history.camera if use else None)
    par = uniform(ctx, "temporal.wgsl", dict(
        zip(MATRIX_ROWS, m), width=w, height=h, has_motion=has_motion, has_hist=use, flag_words=flag_words,
        count=count, hit_rough=cfg.hit_reprojection_roughness, clip_scale=cfg.clip_box_scale,
        stability=cfg.temporal_stability, max_samples=cfg.max_history_samples,
        lum_floor=cfg.temporal_variance_luminance_floor))
    new = GpuTemporalHistory(ctx, zeros(ctx, 12 * h * w, "history radiance", rec=rec), zeros(ctx, 8 * h * w, "history geo", rec=rec),
                             zeros(ctx, 4 * h * w, "history noise and samples", rec=rec), h, w, frame.camera,
                             int(frame.frame_number))
    counters = zeros(ctx, 32, "temporal counters", rec=rec)
    one = zeros(ctx, 4, "unused", rec=rec)
    hist = (history.rad, history.geo, history.ns) if use else (one, one, one)
    motion = bufs["motion"] if has_motion else one
    pipe = pipeline(ctx, "temporal.wgsl", "temporal")
    with rec.stage("temporal") as p:
        p.set_pipeline(pipe)
        p.set_bind_group(0, bind(ctx, pipe, p=par, flags=flags_buf, rad=rad_buf, ray_len=len_buf, depth=bufs["depth"],
                                 normal=bufs["normal"], rough=bufs["roughness"], alpha=alpha_buf, motion=motion,
                                 h_rad=hist[0], h_geo=hist[1], h_ns=hist[2], o_rad=new.rad, o_geo=new.geo,
                                 o_ns=new.ns, counters=counters))
        dispatch_1d(p, h * w)
    return new, counters


def resolve_temporal(radiance, ray_length, frame, classification, history, cfg: SSSRConfig, *, ctx: GpuContext):
    """The interface of core.denoiser.temporal.resolve_temporal on the GPU: (radiance (H, W, 3)
    float32, variance (H, W) float16, new TemporalHistory (read back), stats). history: a
    TemporalHistory (uploaded) or a GpuTemporalHistory, or None."""
    t0 = time.perf_counter()
    h, w = frame.height, frame.width
    rad = np.ascontiguousarray(radiance, np.float32)
    if rad.shape != (h, w, 3):
        raise ValueError(f"radiance has shape {rad.shape}, expected {(h, w, 3)}.")
    rlen = np.zeros((h, w), np.float32) if ray_length is None else np.ascontiguousarray(ray_length, np.float32)
    # the CPU kernel denoises a pixel only where its tile is listed too
    tiles = np.asarray(classification.tile_needs_denoiser, bool)
    listed = np.repeat(np.repeat(tiles, 8, 0), 8, 1)[:h, :w]
    gc = upload_classification(ctx, dataclasses.replace(classification,
                                                        needs_denoiser=classification.needs_denoiser & listed), h, w)
    bufs = {k: upload(ctx, np.ascontiguousarray(getattr(frame, k), np.float32), k)
            for k in ("depth", "normal", "roughness")}
    if frame.motion is not None:
        bufs["motion"] = upload(ctx, np.ascontiguousarray(frame.motion, np.float32), "motion")
    why_not = history_usable(history, h, w)
    rec = Recorder(ctx, timing=False)
    new, counters = encode_temporal(rec, frame, cfg, upload(ctx, rad, "radiance"), upload(ctx, rlen, "ray length"),
                                    bufs, gc.flags, gc.flag_words, gc.alpha,
                                    history_on_gpu(ctx, history) if why_not is None else None, count=True)
    rec.submit()
    cpu = new.numpy()
    counts, = read_many(ctx, [(counters, np.uint32, (8,))])
    stats = {k: int(v) for k, v in zip(_COUNTERS, counts)}
    stats.update({"history": "used" if why_not is None else why_not, "history_bytes": cpu.nbytes,
                  "ms": (time.perf_counter() - t0) * 1e3})
    return cpu.radiance, cpu.variance, cpu, stats
