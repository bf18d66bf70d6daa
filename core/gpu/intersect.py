"""Blue noise and Intersect on the GPU (blue_noise.wgsl, intersect.wgsl): the per-frame disk table,
then one invocation per ray of the classification's list (indirect dispatch), writing
core/buffers.py's TraceResult buffers, left on the GPU for the denoiser and the composite.

A frame's captured world map (frame.environment_map) is read through its prefiltered levels
(core/passes/environment.py prefiltered: the CPU's memory and disk cache), uploaded once per map
and kept on the device keyed by the map's content hash (frame.environment_key, else
environment.content_hash), as the CPU keeps its levels; a flat world is one colour in the
parameter block."""
from __future__ import annotations

import numpy as np

from ..buffers import TraceResult
from ..config import MIRROR_ALPHA, SSSRConfig
from ..kernels.float_codecs import f16_to_f32
from ..passes.blue_noise import blue_noise_tile, frame_shift
from ..passes.depth_pyramid import MAX_TRAVERSAL_MIP
from ..passes import environment
from ..passes.intersect import pixel_footprint, trace_matrices
from .buffers import (MAX_ENV_LEVELS, GpuClassification, GpuEnvironment, GpuPyramid, GpuTrace,
                      upload_classification)
from .device import GpuContext
from .runtime import Deferred, DeferredFields, Recorder, bind, pack_half, pipeline, read_many, uniform, upload, zeros

MAX_LEVELS = 16  # mip offsets the intersect's parameter block holds (frames up to 32768 wide)
ENV_ON_DEVICE = 2   # captured maps kept on the device (a sequence has one; a switch keeps the last)
STATS = 8  # u32 counters of intersect.wgsl's out_stats


def encode_blue_noise(rec: Recorder, frame_index: int):
    """Record the frame's disk table (stage "blue_noise"); the 128x128 tile is uploaded once."""
    ctx = rec.ctx
    if "blue_noise.tile" not in ctx.pipelines:
        ctx.pipelines["blue_noise.tile"] = upload(ctx, blue_noise_tile().astype(np.float32), "blue noise tile")
    disk = zeros(ctx, 128 * 128 * 2 * 4, "disk table", rec=rec)
    par = uniform(ctx, "blue_noise.wgsl", {"shift": frame_shift(frame_index)})
    pipe = pipeline(ctx, "blue_noise.wgsl", "prepare")
    with rec.stage("blue_noise") as p:
        p.set_pipeline(pipe)
        p.set_bind_group(0, bind(ctx, pipe, p=par, tile=ctx.pipelines["blue_noise.tile"], disk=disk))
        p.dispatch_workgroups(128 * 128 // 64)
    return disk


def environment_on_device(ctx: GpuContext, frame) -> tuple[GpuEnvironment | None, int]:
    """(the frame's captured map on the device or None for a flat world, bytes uploaded now): the
    levels go up the first time a map is seen (by content hash) and stay for the next frames."""
    if getattr(frame, "environment_map", None) is None:
        return None, 0
    key = frame.environment_key or environment.content_hash(frame.environment_map)
    cache = ctx.pipelines.setdefault("intersect.environment", {})
    if key in cache:
        cache[key] = cache.pop(key)  # most recently used last
        return cache[key], 0
    levels, _ = environment.prefiltered(frame.environment_map, key)
    genv = GpuEnvironment(ctx, environment.pack(levels))
    cache[key] = genv
    while len(cache) > ENV_ON_DEVICE:
        cache.pop(next(iter(cache)))
    return genv, genv.nbytes


def _params(ctx, frame, gp: GpuPyramid, cfg: SSSRConfig, flag_words: int, genv: GpuEnvironment | None):
    cam = frame.camera
    proj, n_to_view, c2w = trace_matrices(cam)
    if gp.levels > MAX_LEVELS:
        raise ValueError(f"{frame.width}x{frame.height} needs {gp.levels} mips; the GPU intersect holds {MAX_LEVELS}")
    offs = np.zeros(MAX_LEVELS, np.uint32)
    offs[:gp.levels] = gp.offsets
    env = frame.environment_light(cfg.environment_intensity, cfg.radiance_clamp)
    max_mip = min(MAX_TRAVERSAL_MIP, gp.levels - 1)
    fp0, fp1 = pixel_footprint(cam, bool(gp.orthographic))
    table = np.zeros((MAX_ENV_LEVELS, 4), np.uint32) if genv is None else genv.table
    poles = np.zeros((2 * MAX_ENV_LEVELS, 4), np.float32) if genv is None else genv.poles
    return uniform(ctx, "intersect.wgsl", dict(
        proj=proj, n_to_view=n_to_view, c2w=c2w, env=env, mip_offsets=offs.reshape(4, 4), env_level=table,
        env_pole=poles, width=frame.width, height=frame.height, clip_end=cam.clip_end, thickness=cfg.depth_thickness,
        mirror_alpha=MIRROR_ALPHA, sky_test=gp.sky_test_zm, stride=gp.row_stride, levels=gp.levels,
        ortho=gp.orthographic, most_detailed=cfg.most_detailed_mip, max_mip=max_mip,
        max_iter=cfg.max_traversal_iterations, flag_words=flag_words, edge_fade=cfg.screen_edge_fade, fp0=fp0,
        fp1=fp1, behind_steps=cfg.silhouette_steps, env_levels=0 if genv is None else genv.levels,
        env_scale=cfg.environment_intensity, env_clamp=cfg.radiance_clamp,
        env_ray_prefilter=cfg.environment_ray_prefilter, env_mirror=cfg.environment_mirror_fallback,
        glossy_behind_steps=cfg.silhouette_glossy_steps))


def shader_variant(cfg: SSSRConfig, genv: GpuEnvironment | None) -> dict:
    """intersect.wgsl's defines for cfg: the silhouette walk, the hit refinement, the captured map."""
    out = {}
    if cfg.silhouette_steps > 0 or cfg.silhouette_glossy_steps > 0:
        out["SILHOUETTE_WALK"] = 1
    if cfg.hit_refinement:
        out["HIT_REFINEMENT"] = 1
    if genv is not None:
        out["WORLD_MAP"] = 1
    return out


def encode_intersect(rec: Recorder, frame, gp: GpuPyramid, gc: GpuClassification, normal_buf, radiance_buf,
                     cfg: SSSRConfig, frame_index: int, ray_capacity: int | None = None,
                     genv: GpuEnvironment | None = None) -> GpuTrace:
    """Record blue noise and Intersect (stage "intersect") for the rays of gc (indirect dispatch);
    genv: the frame's captured map on the device (environment_on_device), None for a flat world."""
    ctx = rec.ctx
    h, w = frame.height, frame.width
    disk = encode_blue_noise(rec, int(frame_index))
    n_cap = h * w if ray_capacity is None else int(ray_capacity)
    out = GpuTrace(zeros(ctx, 12 * h * w, "trace radiance", rec=rec), zeros(ctx, 4 * h * w, "ray length", rec=rec),
                   zeros(ctx, 4 * h * w, "confidence", rec=rec), zeros(ctx, 8 * h * w, "hit pixel", rec=rec),
                   zeros(ctx, 16 * max(n_cap, 1), "ray ends", rec=rec), zeros(ctx, 4 * STATS, "trace stats", rec=rec), h, w)
    par = _params(ctx, frame, gp, cfg, gc.flag_words, genv)
    pipe = pipeline(ctx, "intersect.wgsl", "intersect", shader_variant(cfg, genv))
    with rec.stage("intersect") as p:
        p.set_pipeline(pipe)
        p.set_bind_group(0, bind(ctx, pipe, p=par, pyr=gp.buffer, rays=gc.rays, counters=gc.counters, normal=normal_buf,
                                 alpha=gc.alpha, radiance=radiance_buf, flags=gc.flags, disk=disk, out_rad=out.rad,
                                 out_len=out.length, out_conf=out.conf, out_hit=out.hit, out_ray=out.ray,
                                 env_tex=None if genv is None else genv.buffer, out_stats=out.stats))
        p.dispatch_workgroups_indirect(gc.args, 0)
    return out


LAYER_PLANES = ("length", "conf")  # what run_frame's debug layers read of the trace (HitDistance, Confidence)


def encode_halves(rec: Recorder, gt: GpuTrace, names=("rad", "length", "conf")) -> dict:
    """Record the float16 copies of the trace's planes `names` (of radiance, ray length and
    confidence) for readback (stage "pack_half"; only where every value lies within float16's
    range: the caller checks). The chain packs LAYER_PLANES alone: the radiance stays on the GPU
    for the denoiser, and comes back as float32 if something reads it."""
    h, w = gt.height, gt.width
    planes = {"rad": (gt.rad, 3 * h * w), "length": (gt.length, h * w), "conf": (gt.conf, h * w)}
    return {k: pack_half(rec, planes[k][0], planes[k][1], "pack_half") for k in names}


class DeferredTrace(DeferredFields, TraceResult):
    """core/buffers.py's TraceResult of a GPU trace, its arrays read back when first read
    (runtime.Deferred): the ray length and confidence together (the Confidence and HitDistance
    debug layers: 4 B/px as float16), the radiance (6 B/px; the denoiser and the composite read it
    on the GPU), the hit pixels (8 B/px, NaN where the confidence is 0) and the per-ray ends and
    iterations (16 B/ray). The stats (the report's counters) come with it, summed on the GPU."""
    radiance = Deferred("radiance")
    ray_length = Deferred("layers")
    confidence = Deferred("layers")
    hit_pixel = Deferred("hit")
    iterations = Deferred("rays")
    ray_hit = Deferred("rays")
    stats = Deferred("stats")


def to_cpu(ctx: GpuContext, gt: GpuTrace, n_rays: int, reader=None, halves: dict | None = None) -> TraceResult:
    """The trace as core/buffers.py's TraceResult (a DeferredTrace): the counters (stats, 32 B) and
    each array when first read; radiance, ray length and confidence from the float16 copies where
    `halves` (encode_halves) holds them, else (or for a plane beyond float16's range: pack_half's
    flag) from the float32 buffer. reader(items) -> arrays, items (buffer, dtype, shape): how to read
    (default runtime.read_many)."""
    read_ = reader or (lambda items: read_many(ctx, items))
    h, w = gt.height, gt.width
    notes = {}  # planes read as float32 though packed (a value beyond float16's range)
    full = {"rad": (gt.rad, np.float32, (h, w, 3)), "length": (gt.length, np.float32, (h, w)),
            "conf": (gt.conf, np.float32, (h, w))}

    def planes(names):
        if not halves or not all(k in halves for k in names):
            return dict(zip(names, read_([full[k] for k in names])))
        got = read_([(halves[k][0], np.float16, full[k][2]) for k in names] +
                    [(halves[k][1], np.uint32, (1,)) for k in names])
        vals = {}
        for k, a in zip(names, got):  # float16 -> float32 in parallel
            vals[k] = np.empty(a.shape, np.float32)
            f16_to_f32(a.view(np.uint16).reshape(a.shape[0], -1), vals[k].reshape(a.shape[0], -1))
        over = [k for k, flag in zip(names, got[len(names):]) if flag[0]]
        if over:  # a value beyond float16's range: the float32 buffer
            vals.update(zip(over, read_([full[k] for k in over])))
            notes.setdefault("read_as_float32", []).extend(over)
        return vals

    def fetch(trace, group):
        if group == "stats":
            counts, = read_(stats_items(gt))
            steps = int(counts[2]) + (int(counts[3]) << 32)
            return {"stats": {"rays": int(n_rays), "mean_iterations": steps / n_rays if n_rays else 0.0,
                              "max_iterations_hit": int(counts[4]), "confident_hits": int(counts[1]),
                              "resumed_behind_silhouettes": int(counts[0]),
                              # of the planes packed (the debug layers')
                              "readback": "float16" if halves else "float32", **notes}}
        if group == "layers":
            v = planes(("length", "conf"))
            return {"ray_length": v["length"], "confidence": v["conf"]}
        if group == "radiance":
            return {"radiance": planes(("rad",))["rad"]}
        if group == "hit":
            hit, = read_([(gt.hit, np.float32, (h, w, 2))])
            hit[~(trace.confidence > 0)] = np.nan
            return {"hit_pixel": hit}
        ray, = read_([(gt.ray, np.float32, (n_rays, 4))])
        return {"iterations": ray[:, 3].astype(np.int32), "ray_hit": np.ascontiguousarray(ray[:, :3])}
    return DeferredTrace(fetch)


def stats_items(gt: GpuTrace) -> list:
    """The readback items of the trace's counters (the report's), 32 B."""
    return [(gt.stats, np.uint32, (STATS,))]


def layer_items(gt: GpuTrace, halves: dict | None) -> list:
    """The readback items to_cpu's "layers" group reads first (the HitDistance and Confidence
    planes: float16 with their overflow flags where `halves` holds them, else float32)."""
    shape = (gt.height, gt.width)
    if halves and all(k in halves for k in LAYER_PLANES):
        return ([(halves[k][0], np.float16, shape) for k in LAYER_PLANES] +
                [(halves[k][1], np.uint32, (1,)) for k in LAYER_PLANES])
    return [(getattr(gt, k), np.float32, shape) for k in LAYER_PLANES]


def intersect(frame, pyramid, classification, cfg: SSSRConfig, frame_index: int = 0, *, ctx: GpuContext) -> TraceResult:
    """The CPU pass's interface (core.passes.intersect.intersect) on the GPU: the rays of
    classification.ray_list in its order, over the given DepthPyramid."""
    h, w = frame.height, frame.width
    gp = GpuPyramid(upload(ctx, pyramid.data, "depth pyramid"), pyramid.offsets, pyramid.widths, pyramid.heights,
                    pyramid.orthographic, pyramid.sky_zm, pyramid.sky_test_zm, pyramid.row_stride,
                    pyramid.stack_rows, int(pyramid.data.shape[0]))
    gc = upload_classification(ctx, classification, h, w)
    rec = Recorder(ctx, timing=False)
    n_buf = upload(ctx, np.ascontiguousarray(frame.normal, np.float32), "normal")
    r_buf = upload(ctx, np.ascontiguousarray(frame.radiance, np.float32), "radiance")
    n = classification.ray_count
    genv, _ = environment_on_device(ctx, frame)
    gt = encode_intersect(rec, frame, gp, gc, n_buf, r_buf, cfg, int(frame_index) + int(cfg.seed), ray_capacity=n,
                          genv=genv)
    rec.submit()
    return to_cpu(ctx, gt, n)
