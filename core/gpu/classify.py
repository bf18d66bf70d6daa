"""ClassifyTiles on the GPU (classify.wgsl, indirect_args.wgsl): the per-pixel flags, the ray list
and the intersect's dispatch size, left on the GPU; `to_cpu` reads them back as
core/buffers.py's Classification (the ray list in the GPU's order: equal to the CPU pass's as a set)."""
from __future__ import annotations

import numpy as np

from ..buffers import TILE, Classification
from ..config import MIRROR_ALPHA, SKY_DEPTH_TEST, SSSRConfig
from ..kernels.staging import unpack_flags
from ..passes.classify import f16_floor_bits
from .buffers import FLAG_BITS, GpuClassification, GpuVariance
from .device import GpuContext
from .runtime import Deferred, DeferredFields, Recorder, bind, pipeline, read_many, uniform, upload, zeros

def encode_classify(rec: Recorder, depth_buf, normal_buf, rough_buf, h: int, w: int, cfg: SSSRConfig,
                    variance: np.ndarray | None = None, subgroups: bool | None = None) -> GpuClassification:
    """Record ClassifyTiles (stage "classify") from the frame's buffers: depth (H, W), world normal
    (H, W, 3), roughness (H, W) float32. variance: last frame's temporal variance (float16 or
    float32, or core/gpu/temporal.py's GpuVariance, read where the temporal pass left it) for
    variance-guided rays, or None. subgroups: False forces the workgroup-memory compaction even
    where the device has subgroup operations."""
    ctx = rec.ctx
    th, tw = -(-h // TILE), -(-w // TILE)
    words = -(-w // 4)
    use_var = bool(cfg.variance_guided_tracing and variance is not None)
    var_thr = float(cfg.temporal_variance_threshold)
    packed = use_var and isinstance(variance, GpuVariance)
    if packed:
        if variance.shape != (h, w):
            raise ValueError(f"variance_history has shape {variance.shape}, expected {(h, w)}")
        # float16 codes, as the CPU pass compares them: the same threshold as a float16 array's
        var_thr = float(np.uint16(f16_floor_bits(var_thr)).view(np.float16))
        var_buf = variance.geo
    elif use_var:
        var = np.asarray(variance)
        if var.shape != (h, w):
            raise ValueError(f"variance_history has shape {var.shape}, expected {(h, w)}")
        if var.dtype == np.float16:  # the CPU pass compares float16 bits: the same threshold here
            var_thr = float(np.uint16(f16_floor_bits(var_thr)).view(np.float16))
        # as the CPU pass: NaN gives no ray, +Inf a ray (WGSL may assume neither occurs)
        var = np.nan_to_num(var.astype(np.float32), nan=0.0, posinf=np.finfo(np.float32).max, neginf=0.0)
        var_buf = upload(ctx, var, "variance")
    else:
        var_buf = zeros(ctx, 4, "no variance", rec=rec)
    par = uniform(ctx, "classify.wgsl", dict(
        width=w, height=h, spq=cfg.samples_per_quad, use_var=use_var, tiles_x=tw, flag_words=words,
        threshold=cfg.roughness_threshold, mirror_alpha=MIRROR_ALPHA, var_threshold=var_thr,
        sky_depth_test=SKY_DEPTH_TEST))
    out = GpuClassification(zeros(ctx, 4 * words * h, "flags", rec=rec), zeros(ctx, 4 * h * w, "alpha", rec=rec),
                            zeros(ctx, 4 * th * tw, "tiles", rec=rec), zeros(ctx, 4 * h * w, "rays", rec=rec),
                            zeros(ctx, 16, "counters", rec=rec), zeros(ctx, 16, "indirect args", indirect=True, rec=rec),
                            h, w, words, int(cfg.samples_per_quad))
    defines = {} if subgroups is None or subgroups else {"SUBGROUPS": False}
    if packed:
        defines["VAR_PACKED"] = 1
    pipe = pipeline(ctx, "classify.wgsl", "classify", defines)
    args_pipe = pipeline(ctx, "indirect_args.wgsl", "indirect_args")
    with rec.stage("classify") as p:
        p.set_pipeline(pipe)
        p.set_bind_group(0, bind(ctx, pipe, p=par, depth=depth_buf, normal=normal_buf, roughness=rough_buf,
                                 variance=var_buf, flags=out.flags, alpha=out.alpha, tiles=out.tiles, rays=out.rays,
                                 counters=out.counters))
        p.dispatch_workgroups(tw, th)
        p.set_pipeline(args_pipe)
        p.set_bind_group(0, bind(ctx, args_pipe, count_in=out.counters, args=out.args))
        p.dispatch_workgroups(1)
    return out


class DeferredClassification(DeferredFields, Classification):
    """core/buffers.py's Classification of the GPU pass: the flags (a byte a pixel: the masks the
    report, the debug layers and the composite's rough fill read) and the tiles now; the GGX alpha
    (4 B/px) and the ray list (4 B/ray), which the GPU passes read where classify left them, when
    first read (runtime.Deferred). ray_count: the list's length, known without reading it."""
    alpha = Deferred("alpha")
    ray_list = Deferred("rays")

    def __init__(self, fetch=None, ray_count: int | None = None, **fields):
        super().__init__(fetch, **fields)
        self.__dict__["_ray_count"] = ray_count

    @property
    def ray_count(self) -> int:
        return int(self.ray_list.shape[0]) if self._ray_count is None else int(self._ray_count)


def to_cpu(ctx: GpuContext, gc: GpuClassification, reader=None) -> Classification:
    """The classification as core/buffers.py's Classification (a DeferredClassification; stats as
    the CPU pass reports them): the counters, flags and tiles in one batch; the alpha
    and the ray list when first read. reader(items) -> arrays, items (buffer, dtype, shape): how to
    read (default runtime.read_many)."""
    read_ = reader or (lambda items: read_many(ctx, items))
    h, w = gc.height, gc.width
    th, tw = -(-h // TILE), -(-w // TILE)
    counts, words, tiles = read_([(gc.counters, np.uint32, (4,)), (gc.flags, np.uint32, (h, gc.flag_words)),
                                  (gc.tiles, np.uint32, (th, tw))])
    n = int(counts[0])
    masks, sums = unpack_flags(words.view(np.uint8).reshape(h, 4 * gc.flag_words), w, len(FLAG_BITS))
    bits = {name: masks[k] for k, (name, _) in enumerate(FLAG_BITS)}
    total = {name: int(sums[k]) for k, (name, _) in enumerate(FLAG_BITS)}
    tiles = tiles != 0
    copies = total["copy_h"] + total["copy_v"] + total["copy_d"]
    stats = {"pixels": h * w, "glossy_pixels": total["glossy"], "mirror_pixels": total["mirror"],
             "denoised_pixels": total["needs_denoiser"], "rays": n, "variance_rays": int(counts[1]),
             "copies": copies, "samples_per_quad": gc.spq, "tiles_total": th * tw,
             "tiles_need_denoiser": int(tiles.sum())}

    def fetch(_, group):
        if group == "alpha":
            return {"alpha": read_([(gc.alpha, np.float32, (h, w))])[0]}
        packed, = read_([(gc.rays, np.uint32, (n,))])
        ray_list = np.empty((n, 2), np.int32)
        ray_list[:, 0] = packed >> 16
        ray_list[:, 1] = packed & 0xFFFF
        return {"ray_list": ray_list}
    return DeferredClassification(fetch, n, tile_needs_denoiser=tiles, variance_rays=int(counts[1]), stats=stats, **bits)


def frame_buffers(ctx: GpuContext, frame) -> tuple:
    """The frame's depth, world normal and roughness as float32 storage buffers."""
    return (upload(ctx, np.ascontiguousarray(frame.depth, np.float32), "depth"),
            upload(ctx, np.ascontiguousarray(frame.normal, np.float32), "normal"),
            upload(ctx, np.ascontiguousarray(frame.roughness, np.float32), "roughness"))


def classify_tiles(frame, cfg: SSSRConfig, variance_history=None, *, ctx: GpuContext,
                   subgroups: bool | None = None) -> Classification:
    """The CPU pass's interface (core.passes.classify.classify_tiles) on the GPU."""
    rec = Recorder(ctx, timing=False)
    d, n, r = frame_buffers(ctx, frame)
    gc = encode_classify(rec, d, n, r, frame.height, frame.width, cfg, variance_history, subgroups)
    rec.submit()
    return to_cpu(ctx, gc)
