"""Depth hierarchy (FFX DepthDownsample / SPD): the closest surface of every 2^m x 2^m cell.

Marched quantity ("march depth", zm). FFX marches uv-z with z = device depth because x/w, y/w, z/w
are affine along a projected line. Blender's Depth pass is view depth d, so we derive an equivalent:
- perspective: zm = 1 / d (reversed-Z with the far plane at infinity: larger zm = closer),
- orthographic: zm = -d (also larger = closer; affine in view space since w = 1).
Both are affine along projected lines, so a straight march in (px, py, zm) is exact, and both
use FFX's *inverted-depth* comparisons: the hierarchy keeps the MAX zm (= min depth), a ray is above
the surface when surface_zm < ray_zm, and the z-plane only counts when the ray moves away (dzm < 0).
1/d keeps float32 relative precision at every distance, unlike OpenGL NDC depth near the far plane.
Sky is the far plane: zm = 0 (perspective) or -SKY_DEPTH (orthographic).

Mip sizes are ceil(size / 2^m) and every texel is the max over the texels it covers (odd edges
included: conservative, unlike SPD which drops them). A texel (x, y) of mip m covers pixels
[x 2^m, (x+1) 2^m) x [y 2^m, (y+1) 2^m), so the traversal can use cell size 2^m in pixel units and
FFX's res(m) = size 0.5^m mismatch for odd sizes does not arise. Levels go down to 1x1.

Layout (a CPU choice; a GPU keeps one texture with mips): the mips are stacked vertically in one
flat float32 buffer with the row stride of mip 0 (width W). Mip m <= MAX_TRAVERSAL_MIP starts at
row 2 Hp - 2 Hp / 2^m, where Hp is the height rounded up to a multiple of 2^MAX_TRAVERSAL_MIP, so the
trace kernel finds a texel from the cell size it already carries, without a per-mip table lookup
(core/passes/intersect.py's vectorised step). Coarser mips follow the last one. About 2 W Hp floats.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import SKY_DEPTH, SKY_DEPTH_TEST
from ..kernels.jit import helper, kernel
from ..kernels.schedule import parallel_for

# Traversal never climbs above this mip (SDK FFX_SSSR_DEPTH_HIERARCHY_MAX_MIP).
MAX_TRAVERSAL_MIP = 6


@dataclass
class DepthPyramid:
    data: np.ndarray      # flat float32, mips stacked vertically with row stride `row_stride`
    offsets: np.ndarray   # (levels,) int64 start of each mip in data (a multiple of row_stride)
    widths: np.ndarray    # (levels,) int64
    heights: np.ndarray   # (levels,) int64
    orthographic: bool    # zm = -d (True) or 1/d (False)
    sky_zm: float         # zm stored for sky pixels (the far plane)
    sky_test_zm: float    # zm <= this is sky
    row_stride: int = 0   # = mip-0 width
    stack_rows: int = 0   # 2 Hp: mip m <= MAX_TRAVERSAL_MIP starts at row stack_rows (1 - 2^-m)

    @property
    def levels(self) -> int:
        return int(self.offsets.shape[0])

    def mip(self, m: int) -> np.ndarray:
        """(h, w) view of mip m."""
        o, h, w, s = int(self.offsets[m]), int(self.heights[m]), int(self.widths[m]), int(self.row_stride)
        return self.data[o:o + h * s].reshape(h, s)[:, :w]

    def depth_of(self, zm):
        """View depth from march depth (sky -> SKY_DEPTH)."""
        zm = np.asarray(zm, np.float64)
        if self.orthographic:
            return np.where(zm <= self.sky_test_zm, SKY_DEPTH, -zm)
        return np.where(zm <= self.sky_test_zm, SKY_DEPTH, 1.0 / np.maximum(zm, 1e-30))


def march_depth(depth: np.ndarray, orthographic: bool = False) -> np.ndarray:
    """March depth zm (module doc) of a view-depth image; sky (>= SKY_DEPTH_TEST) -> far plane."""
    d = np.asarray(depth, np.float64)
    sky = ~(d < SKY_DEPTH_TEST) | ~(d > 0)
    if orthographic:
        zm = np.where(sky, -SKY_DEPTH, -d)
    else:
        zm = np.where(sky, 0.0, 1.0 / np.where(sky, 1.0, d))
    return zm.astype(np.float32)


def sky_levels(orthographic: bool) -> tuple[float, float]:
    if orthographic:
        return -SKY_DEPTH, -SKY_DEPTH_TEST
    return 0.0, 1.0 / SKY_DEPTH_TEST


@helper()
def _march_depth_rows(y_lo, y_hi, depth, out, orthographic, sky_zm, sky_depth_test):
    """March depth (see march_depth) of rows y_lo .. y_hi - 1 into the flat mip 0 `out`."""
    w = depth.shape[1]
    for y in range(y_lo, y_hi):
        for x in range(w):
            d = depth[y, x]
            if not (d < sky_depth_test and d > 0.0):
                out[y * w + x] = sky_zm
            elif orthographic:
                out[y * w + x] = -d
            else:
                out[y * w + x] = 1.0 / d


@helper()
def _reduce_max_rows(y_lo, y_hi, data, stride, src, dst):
    """Rows y_lo .. y_hi - 1 of the mip dst = (offset, height, width) in data from the mip src,
    both with row stride `stride`: the max of each 2x2 block (min depth, as march depth is 1/d)."""
    so, sh, sw = src
    do, dh, dw = dst
    for y in range(y_lo, y_hi):
        y0 = 2 * y
        y1 = min(y0 + 1, sh - 1)
        r0 = so + y0 * stride
        r1 = so + y1 * stride
        for x in range(dw):
            x0 = 2 * x
            x1 = min(x0 + 1, sw - 1)
            a = max(data[r0 + x0], data[r0 + x1])
            b = max(data[r1 + x0], data[r1 + x1])
            data[do + y * stride + x] = max(a, b)
        for x in range(dw, stride):  # the row's padding: never read, but defined
            data[do + y * stride + x] = 0.0


# Mips 0 .. BLOCK_MIPS are built in blocks of 2^BLOCK_MIPS rows of mip 0, one block after another
# per thread: a block's rows of mip m need only that block's rows of mip m - 1 (mip sizes round
# up, so the last block also holds each mip's last row), so the threads need no barrier between
# mips, and a frame is two calls, not one per mip. The coarser mips, a few rows each, follow in
# the calling thread.
BLOCK_MIPS = MAX_TRAVERSAL_MIP


@kernel()
def _pyramid_blocks(k0, k1, depth, data, stride, layout, levels, sky):
    """Blocks k0 .. k1 - 1 of mips 0 .. levels - 1 (see BLOCK_MIPS). layout = (offsets, heights,
    widths) int64 arrays of every mip; sky = (orthographic, sky march depth, sky depth test)."""
    offsets, heights, widths = layout
    orthographic, sky_zm, sky_test = sky
    h = depth.shape[0]
    for kb in range(k0, k1):
        a = kb << BLOCK_MIPS
        b = min(h, a + (1 << BLOCK_MIPS))
        _march_depth_rows(a, b, depth, data[:h * stride], orthographic, sky_zm, sky_test)
        for m in range(1, levels):
            y_hi = (b + (1 << m) - 1) >> m if b == h else b >> m
            _reduce_max_rows(a >> m, y_hi, data, stride, (offsets[m - 1], heights[m - 1], widths[m - 1]),
                             (offsets[m], heights[m], widths[m]))


@kernel()
def _coarse_mips(m0, m1, data, stride, layout):
    """Mips m0 .. m1 - 1, whole, in order (each from the one before)."""
    offsets, heights, widths = layout
    for m in range(m0, m1):
        _reduce_max_rows(0, heights[m], data, stride, (offsets[m - 1], heights[m - 1], widths[m - 1]),
                         (offsets[m], heights[m], widths[m]))


def stack_layout(h: int, w: int) -> tuple[list[int], list[int], np.ndarray, int, int]:
    """Mip sizes and row offsets of the stacked layout (module doc): widths, heights, offsets,
    total rows, stack_rows (2 Hp)."""
    widths, heights = [w], [h]
    while widths[-1] > 1 or heights[-1] > 1:
        widths.append((widths[-1] + 1) // 2)
        heights.append((heights[-1] + 1) // 2)
    cell = 1 << MAX_TRAVERSAL_MIP
    hp = -(-h // cell) * cell
    stack_rows = 2 * hp
    rows = []
    for m in range(len(heights)):
        if m <= MAX_TRAVERSAL_MIP:
            rows.append(stack_rows - (stack_rows >> m))  # heights[m] <= hp >> m: no overlap
        else:
            rows.append(rows[-1] + heights[m - 1])
    total = rows[-1] + heights[-1]
    offsets = np.array(rows, np.int64) * w
    return widths, heights, offsets, total, stack_rows


def build_depth_pyramid(frame=None, *, depth=None, orthographic=None) -> DepthPyramid:
    """Build the hierarchy from a core.io.frame.Frame (or a raw view-depth image + projection kind)."""
    if frame is not None:
        depth = frame.depth
        orthographic = bool(frame.camera.is_orthographic)
    orthographic = bool(orthographic)
    depth = np.asarray(depth)
    if depth.dtype != np.float32:
        depth = depth.astype(np.float32)
    h, w = depth.shape
    sky, sky_test = sky_levels(orthographic)
    widths, heights, offsets, total_rows, stack_rows = stack_layout(h, w)
    data = np.empty(total_rows * w, np.float32)
    layout = (offsets, np.array(heights, np.int64), np.array(widths, np.int64))
    levels = min(len(widths), BLOCK_MIPS + 1)
    blocks = -(-h // (1 << BLOCK_MIPS))
    parallel_for(_pyramid_blocks, blocks, depth, data, w, layout, levels,
                 (orthographic, np.float32(sky), np.float32(SKY_DEPTH_TEST)))
    _coarse_mips(levels, len(widths), data, w, layout)
    # the rows between mips: never read either, zeroed so the whole buffer is defined
    ends = offsets + np.array(heights, np.int64) * w
    for m in range(len(widths)):
        data[ends[m]:offsets[m + 1] if m + 1 < len(widths) else data.shape[0]] = 0.0
    return DepthPyramid(data, offsets, np.array(widths, np.int64), np.array(heights, np.int64),
                        orthographic, float(sky), float(sky_test), int(w), int(stack_rows))
