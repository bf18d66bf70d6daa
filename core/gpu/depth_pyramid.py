"""Depth pyramid on the GPU (depth_pyramid.wgsl): the same stacked buffer as
core/passes/depth_pyramid.py builds, left on the GPU for the intersect shader."""
from __future__ import annotations

import numpy as np

from ..config import SKY_DEPTH_TEST
from ..passes.depth_pyramid import DepthPyramid, sky_levels, stack_layout
from .buffers import GpuPyramid
from .constants import TILE_MIPS  # the mips below mip 0 that `tiles` writes (the shader's too)
from .device import GpuContext
from .runtime import Recorder, bind, groups, pipeline, read, uniform, upload, zeros


MAX_LEVELS = 16  # mips the parameter block holds (frames up to 32768 wide)
TILE = 1 << TILE_MIPS  # depth_pyramid.wgsl `tiles`: mip-0 texels a workgroup takes each way


def _params(ctx: GpuContext, h: int, w: int, ortho: bool):
    """The uniform block of depth_pyramid.wgsl and the layout (cached per frame size and
    projection kind)."""
    key = ("depth_pyramid.params", h, w, ortho)
    if key not in ctx.pipelines:
        widths, heights, offsets, total_rows, stack_rows = stack_layout(h, w)
        if len(widths) > MAX_LEVELS:
            raise ValueError(f"{w}x{h} needs {len(widths)} mips; the GPU pyramid holds {MAX_LEVELS}")
        mips = np.zeros((MAX_LEVELS, 4), np.uint32)
        mips[:len(widths), 0] = offsets
        mips[:len(widths), 1] = widths
        mips[:len(widths), 2] = heights
        sky, _ = sky_levels(ortho)
        block = uniform(ctx, "depth_pyramid.wgsl", dict(mip=mips, stride=w, ortho=ortho, levels=len(widths), sky_zm=sky,
                                                        sky_depth_test=SKY_DEPTH_TEST))
        ctx.pipelines[key] = (block, (widths, heights, offsets, total_rows, stack_rows))
    return ctx.pipelines[key]


def encode_depth_pyramid(rec: Recorder, depth_buf, h: int, w: int, orthographic: bool) -> GpuPyramid:
    """Record the pyramid of the (H, W) float32 view depth in depth_buf into rec (stage
    "depth_pyramid": mips 0-5 by 32x32 tiles, then the rest in one workgroup); returns the GPU
    buffer with its layout."""
    ctx = rec.ctx
    ortho = bool(orthographic)
    block, (widths, heights, offsets, total_rows, stack_rows) = _params(ctx, h, w, ortho)
    buf = zeros(ctx, total_rows * w * 4, "depth pyramid", rec=rec)  # padding stays 0, as the CPU pass writes it
    tiles = pipeline(ctx, "depth_pyramid.wgsl", "tiles")
    rest = pipeline(ctx, "depth_pyramid.wgsl", "rest")
    with rec.stage("depth_pyramid") as p:
        p.set_pipeline(tiles)
        p.set_bind_group(0, bind(ctx, tiles, p=block, pyr=buf, depth=depth_buf))
        p.dispatch_workgroups(groups(w, TILE), groups(h, TILE))
        if len(widths) > TILE_MIPS + 1:  # mips beyond the tiles' 0 .. TILE_MIPS
            p.set_pipeline(rest)
            p.set_bind_group(0, bind(ctx, rest, p=block, pyr=buf))
            p.dispatch_workgroups(1)
    sky, sky_test = sky_levels(ortho)
    return GpuPyramid(buf, np.asarray(offsets, np.int64), np.array(widths, np.int64), np.array(heights, np.int64),
                      ortho, float(sky), float(sky_test), int(w), int(stack_rows), int(total_rows * w))


def to_cpu(ctx: GpuContext, gp: GpuPyramid) -> DepthPyramid:
    """Read the pyramid back as core/passes/depth_pyramid.py's DepthPyramid."""
    data = read(ctx, gp.buffer, np.float32, (gp.size,))
    return DepthPyramid(data, gp.offsets, gp.widths, gp.heights, gp.orthographic, gp.sky_zm, gp.sky_test_zm,
                        gp.row_stride, gp.stack_rows)


def build_depth_pyramid(frame, ctx: GpuContext) -> DepthPyramid:
    """The CPU pass's interface (core.passes.depth_pyramid.build_depth_pyramid): upload the depth,
    build on the GPU, read back."""
    depth = np.ascontiguousarray(frame.depth, np.float32)
    h, w = depth.shape
    rec = Recorder(ctx, timing=False)
    gp = encode_depth_pyramid(rec, upload(ctx, depth, "depth"), h, w, frame.camera.is_orthographic)
    rec.submit()
    return to_cpu(ctx, gp)
