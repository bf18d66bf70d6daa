"""Reflection and Composite on the GPU (composite.wgsl), the interface of
core.passes.composite.reflection_and_composite. With a captured world map the rough pixels' fill
(environment.rough_fill) is looked up in the same pass from the levels the intersect uploaded
(GpuRoughFill), instead of computed on the CPU and uploaded (12 B/px)."""
from __future__ import annotations

import numpy as np

from ..config import SKY_DEPTH_TEST
from ..passes import composite as cpu_composite
from ..passes.intersect import trace_matrices
from .buffers import GpuRoughFill, upload_classification
from .device import GpuContext
from .runtime import Recorder, bind, dispatch_1d, pipeline, read, uniform, upload, zeros


def _world_map_params(fill: GpuRoughFill | None) -> dict:
    """composite.wgsl's camera and map rows (zero for a flat world or an uploaded fill)."""
    if fill is None:
        return {"proj": None, "c2w": None, "env_level": None, "env_pole": None}
    proj, _, c2w = trace_matrices(fill.camera)
    return {"proj": proj, "c2w": c2w, "env_level": fill.genv.table, "env_pole": fill.genv.poles}


def encode_composite(rec: Recorder, h: int, w: int, bufs: dict, flags_buf, traced_buf, environment,
                     has_comp: bool, has_gind: bool, env_buf=None):
    """Record the composite (stage "composite"). bufs: the frame's "depth", "normal", "radiance",
    "glossy_color", "glossy_indirect" buffers (stand-ins where absent) and, for a GpuRoughFill,
    "roughness"; traced_buf None: no trace. environment: the rough pixels' world light: one colour
    ((3,) or (1, 1, 3)); (H, W, 3) per pixel (environment.rough_fill of a captured map), then
    uploaded unless env_buf holds it; or a GpuRoughFill, looked up here (its buffer set to the fill).
    Returns (Reflection buffer, Composite buffer or None), (H, W, 3) float32 each."""
    ctx = rec.ctx
    dummy = zeros(ctx, 16, "absent", rec=rec)
    refl = zeros(ctx, 12 * h * w, "reflection", rec=rec)
    comp = zeros(ctx, 12 * h * w, "composite", rec=rec) if has_comp else zeros(ctx, 16, "no composite", rec=rec)
    fill = environment if isinstance(environment, GpuRoughFill) else None
    if fill is not None:
        mode, colour = 2, np.zeros(3, np.float32)
        fill.buffer = zeros(ctx, 12 * h * w, "rough fill", rec=rec)
    else:
        env = np.asarray(environment, np.float32)
        mode = 1 if env.size > 3 else 0
        if mode and env_buf is None:
            env_buf = upload(ctx, np.ascontiguousarray(env.reshape(h, w, 3)), "rough fill")
        colour = np.zeros(3, np.float32) if mode else env.reshape(3)
    ortho, levels, scale, clamp = ((0, 0, 0.0, 0.0) if fill is None else
                                   (fill.camera.is_orthographic, fill.genv.levels, fill.env.scale, fill.env.clamp))
    par = uniform(ctx, "composite.wgsl", dict(
        env=colour, **_world_map_params(fill), width=w, height=h, has_traced=traced_buf is not None, has_gind=has_gind,
        has_comp=has_comp, sky_depth_test=SKY_DEPTH_TEST, env_per_pixel=mode, ortho=ortho, env_levels=levels,
        env_scale=scale, env_clamp=clamp))
    pipe = pipeline(ctx, "composite.wgsl", "composite", {} if fill is None else {"WORLD_MAP": 1})
    with rec.stage("composite") as p:
        p.set_pipeline(pipe)
        world = {} if fill is None else {"roughness": bufs["roughness"], "env_tex": fill.genv.buffer,
                                         "fill_out": fill.buffer}
        p.set_bind_group(0, bind(ctx, pipe, p=par, depth=bufs["depth"], normal=bufs["normal"], flags=flags_buf,
                                 radiance=bufs["radiance"], gcol=bufs.get("glossy_color") or dummy,
                                 gind=bufs.get("glossy_indirect") or dummy, traced=traced_buf or dummy,
                                 refl_out=refl, comp_out=comp, env_px=env_buf if mode == 1 else dummy, **world))
        dispatch_1d(p, h * w)
    return refl, (comp if has_comp else None)


def frame_buffers(ctx: GpuContext, frame) -> dict:
    """The frame's passes the composite reads, as float32 storage buffers."""
    out = {"depth": upload(ctx, np.ascontiguousarray(frame.depth, np.float32), "depth"),
           "normal": upload(ctx, np.ascontiguousarray(frame.normal, np.float32), "normal"),
           "radiance": upload(ctx, np.ascontiguousarray(frame.radiance, np.float32), "radiance")}
    for name in ("glossy_color", "glossy_indirect"):
        a = getattr(frame, name)
        if a is not None:
            out[name] = upload(ctx, np.ascontiguousarray(a, np.float32), name)
    return out


def reflection_and_composite(frame, traced, classification, environment, *, ctx: GpuContext):
    """(Reflection, Composite or None, reason), as the CPU pass."""
    h, w = frame.height, frame.width
    has_comp = frame.glossy_color is not None and frame.glossy_indirect is not None
    gc = upload_classification(ctx, classification, h, w)
    rec = Recorder(ctx, timing=False)
    t_buf = None if traced is None else upload(ctx, np.ascontiguousarray(traced, np.float32), "traced")
    refl, comp = encode_composite(rec, h, w, frame_buffers(ctx, frame), gc.flags, t_buf, environment, has_comp,
                                  frame.glossy_indirect is not None)
    rec.submit()
    r = read(ctx, refl, np.float32, (h, w, 3))
    if comp is None:
        return r, *cpu_composite.composite(frame, r)
    return r, read(ctx, comp, np.float32, (h, w, 3)), "ran"
