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
from dataclasses import dataclass

import numpy as np

from ..config import SSSRConfig
from ..denoiser.history import TemporalHistory, history_usable
from .device import GpuContext
from .runtime import Params, Recorder, bind_group, dispatch_1d, pipeline, read_many, upload, zeros

# counters of the shader (the CPU kernel's _C_*): denoised, hit, surface, rejected, off screen
_COUNTERS = ("pixels", "hit_reprojected", "surface_reprojected", "rejected", "offscreen")


def _reader(ctx, reader):
    return reader or (lambda items: read_many(ctx, items))


@dataclass
class GpuVariance:
    """The temporal variance of a GpuTemporalHistory (the high halves of its geo words), where
    classify.wgsl reads it (VAR_PACKED). numpy() -> (H, W) float16, 2 B/px read back."""
    ctx: GpuContext
    geo: object
    height: int
    width: int
    reader: object = None  # reader(items) -> arrays (chain.py counts the bytes); default read_many

    shape = property(lambda self: (self.height, self.width))
    dtype = np.dtype(np.float16)

    def numpy(self) -> np.ndarray:
        ctx, h, w = self.ctx, self.height, self.width
        n = h * w
        codes = zeros(ctx, 2 * n + 2, "variance codes")
        par = Params().vec4(*([None] * 19)).u32(w).u32(h)
        for _ in range(9):  # the rest of temporal.wgsl's Params, unused here
            par.u32(0)
        par = par.buffer(ctx, "variance codes")
        pipe = pipeline(ctx, "temporal.wgsl", "variance_codes", {"CODES": 1})
        bind = ctx.device.create_bind_group(layout=pipe.get_bind_group_layout(0), entries=[
            {"binding": k, "resource": {"buffer": b}} for k, b in ((0, par), (2, self.geo), (3, codes))])
        rec = Recorder(ctx, timing=False)
        with rec.stage("variance codes") as p:
            p.set_pipeline(pipe)
            p.set_bind_group(0, bind)
            dispatch_1d(p, -(-n // 2))
        rec.submit()
        bits, = _reader(ctx, self.reader)([(codes, np.uint16, (h, w))])
        out = bits.view(np.float16)
        out.setflags(write=False)
        return out


@dataclass
class GpuTemporalHistory:
    """A TemporalHistory on the GPU (layout: the module doc). Never written after the pass that
    made it (ping-pong, as the CPU's)."""
    ctx: GpuContext
    rad: object
    geo: object
    ns: object
    height: int
    width: int
    camera: object
    frame_number: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def nbytes(self) -> int:
        return 24 * self.height * self.width

    def variance(self, reader=None) -> GpuVariance:
        return GpuVariance(self.ctx, self.geo, self.height, self.width, reader)

    def numpy(self, reader=None) -> TemporalHistory:
        """Read back as a TemporalHistory (arrays read-only, as the CPU pass returns them)."""
        h, w = self.shape
        rad, geo, ns = _reader(self.ctx, reader)([(self.rad, np.float32, (h, w, 3)), (self.geo, np.uint32, (h, w, 2)),
                                                 (self.ns, np.uint32, (h, w))])
        arrays = (rad, np.ascontiguousarray(geo[..., 0]), (geo[..., 1] & 0xFFFF).astype(np.uint16),
                  (ns >> 16).astype(np.uint16), (geo[..., 1] >> 16).astype(np.uint16).view(np.float16),
                  (ns & 0xFFFF).astype(np.uint16).view(np.float16))
        for a in arrays:
            a.setflags(write=False)
        return TemporalHistory(*arrays, self.camera, int(self.frame_number))

    @classmethod
    def from_cpu(cls, ctx: GpuContext, history: TemporalHistory, upload_=None) -> "GpuTemporalHistory":
        """history's arrays uploaded (24 B/px). upload_(array, label) -> buffer (default runtime.upload)."""
        up = upload_ or (lambda a, label: upload(ctx, a, label))
        h, w = history.shape
        geo = np.empty((h, w, 2), np.uint32)
        geo[..., 0] = history.normal_roughness
        geo[..., 1] = history.depth.astype(np.uint32) | (history.variance.view(np.uint16).astype(np.uint32) << 16)
        ns = history.noise.view(np.uint16).astype(np.uint32) | (history.sample_count.astype(np.uint32) << 16)
        return cls(ctx, up(np.ascontiguousarray(history.radiance, np.float32), "history radiance"),
                   up(geo, "history geo"), up(ns, "history noise and samples"), h, w, history.camera,
                   int(history.frame_number))


def on_gpu(ctx: GpuContext, history, upload_=None):
    """history as a GpuTemporalHistory (uploaded when it is a CPU one); None stays None."""
    if history is None or isinstance(history, GpuTemporalHistory):
        return history
    return GpuTemporalHistory.from_cpu(ctx, history, upload_)


def on_cpu(obj):
    """A GPU history or variance read back for the CPU passes; anything else as it is."""
    return obj.numpy() if isinstance(obj, (GpuTemporalHistory, GpuVariance)) else obj


def _matrices(frame, prev_camera) -> np.ndarray:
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
    m = _matrices(frame, history.camera if use else None)
    par = (Params().vec4(*m).u32(w).u32(h).u32(has_motion).u32(use).u32(flag_words).u32(count)
           .f32(cfg.hit_reprojection_roughness).f32(cfg.clip_box_scale).f32(cfg.temporal_stability)
           .f32(cfg.max_history_samples).f32(cfg.temporal_variance_luminance_floor).buffer(ctx, "temporal"))
    new = GpuTemporalHistory(ctx, zeros(ctx, 12 * h * w, "history radiance"), zeros(ctx, 8 * h * w, "history geo"),
                             zeros(ctx, 4 * h * w, "history noise and samples"), h, w, frame.camera,
                             int(frame.frame_number))
    counters = zeros(ctx, 32, "temporal counters")
    one = zeros(ctx, 4, "unused")
    hist = (history.rad, history.geo, history.ns) if use else (one, one, one)
    motion = bufs["motion"] if has_motion else one
    pipe = pipeline(ctx, "temporal.wgsl", "temporal")
    with rec.stage("temporal") as p:
        p.set_pipeline(pipe)
        p.set_bind_group(0, bind_group(ctx, pipe, [par, flags_buf, rad_buf, len_buf, bufs["depth"], bufs["normal"],
                                                    bufs["roughness"], alpha_buf, motion, *hist, new.rad, new.geo,
                                                    new.ns, counters]))
        dispatch_1d(p, h * w)
    return new, counters


def resolve_temporal(radiance, ray_length, frame, classification, history, cfg: SSSRConfig, *, ctx: GpuContext):
    """The interface of core.denoiser.temporal.resolve_temporal on the GPU: (radiance (H, W, 3)
    float32, variance (H, W) float16, new TemporalHistory (read back), stats). history: a
    TemporalHistory (uploaded) or a GpuTemporalHistory, or None."""
    from .intersect import upload_classification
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
                                    on_gpu(ctx, history) if why_not is None else None, count=True)
    rec.submit()
    cpu = new.numpy()
    counts, = read_many(ctx, [(counters, np.uint32, (8,))])
    stats = {k: int(v) for k, v in zip(_COUNTERS, counts)}
    stats.update({"history": "used" if why_not is None else why_not, "history_bytes": cpu.nbytes,
                  "ms": (time.perf_counter() - t0) * 1e3})
    return cpu.radiance, cpu.variance, cpu, stats
