"""Depth pyramid on the GPU (depth_pyramid.wgsl): the same stacked buffer as
core/passes/depth_pyramid.py builds, left on the GPU for the intersect shader."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import SKY_DEPTH_TEST
from ..passes.depth_pyramid import DepthPyramid, sky_levels, stack_layout
from .device import GpuContext
from .runtime import Params, Recorder, bind_group, groups, pipeline, read, upload, zeros


@dataclass
class GpuPyramid:
    """The pyramid as it stays on the GPU, with the CPU pass's layout (DepthPyramid's fields)."""
    buffer: object        # flat float32 storage buffer, mips stacked (DepthPyramid.data)
    offsets: np.ndarray   # (levels,) int64
    widths: np.ndarray
    heights: np.ndarray
    orthographic: bool
    sky_zm: float
    sky_test_zm: float
    row_stride: int
    stack_rows: int
    size: int             # floats in the buffer

    @property
    def levels(self) -> int:
        return int(self.offsets.shape[0])


def _mip_params(ctx: GpuContext, h: int, w: int, ortho: bool):
    """One uniform block per mip (cached per frame size and projection kind)."""
    key = ("depth_pyramid.params", h, w, ortho)
    if key not in ctx.pipelines:
        widths, heights, offsets, total_rows, stack_rows = stack_layout(h, w)
        sky, _ = sky_levels(ortho)
        blocks = []
        for m in range(len(widths)):
            src = max(m - 1, 0)
            blocks.append(Params().u32(w).u32(ortho).u32(offsets[src]).u32(widths[src]).u32(heights[src])
                          .u32(offsets[m]).u32(widths[m]).u32(heights[m]).f32(sky).f32(SKY_DEPTH_TEST)
                          .buffer(ctx, f"pyramid mip {m}"))
        ctx.pipelines[key] = (blocks, (widths, heights, offsets, total_rows, stack_rows))
    return ctx.pipelines[key]


def encode_depth_pyramid(rec: Recorder, depth_buf, h: int, w: int, orthographic: bool) -> GpuPyramid:
    """Record the pyramid of the (H, W) float32 view depth in depth_buf into rec (stage
    "depth_pyramid"); returns the GPU buffer with its layout."""
    ctx = rec.ctx
    ortho = bool(orthographic)
    blocks, (widths, heights, offsets, total_rows, stack_rows) = _mip_params(ctx, h, w, ortho)
    buf = zeros(ctx, total_rows * w * 4, "depth pyramid")  # padding stays 0, as the CPU pass writes it
    march = pipeline(ctx, "depth_pyramid.wgsl", "march")
    reduce = pipeline(ctx, "depth_pyramid.wgsl", "reduce")
    with rec.stage("depth_pyramid") as p:
        for m in range(len(widths)):
            pipe = march if m == 0 else reduce
            p.set_pipeline(pipe)
            p.set_bind_group(0, bind_group(ctx, pipe, [blocks[m], buf] + ([depth_buf] if m == 0 else [])))
            p.dispatch_workgroups(groups(widths[m], 16), groups(heights[m], 16))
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
