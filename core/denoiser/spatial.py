"""Spatial resolve of the reflection denoiser (DN1.0 ResolveSpatial; first stage of the 2020 chain).

Per needs_denoiser pixel of a flagged tile: the centre (weight 1) plus the 15 Halton(2,3) offsets in
7x7, mirrored on each axis by the pixel's position in its 2x2 quad (DN1.0: offset * (2*(x&1)-1)), so
the four pixels of a quad, which share one ray at 1 sample per quad, gather different neighbours.

    w(q) = lobe * pow(max(n_c . n_q, 0), spatial_normal_sigma) * exp(-0.5 * (|d_c - d_q| / d_c / spatial_depth_sigma)^2) * g(q)

d is view depth: the relative difference makes the depth sigma scale-free (DN1.0 used raw device
depth, which depends on the clip range). Neighbours must be glossy (they hold a traced or copied
value, mirrors included); everything that is not a denoised pixel is passed through. The ray
length is passed through, as in DN1.0 (hit reprojection wants the pixel's own hit distance).

lobe = min(1, (r / spatial_full_roughness)^2) (see the field): below that roughness the reflection
lobe covers fewer pixels than the 7x7 footprint, and DN1.0's fixed kernel blurs shiny reflections.

g(q) is a radiance edge stop guided by last frame's history (`history`, a TemporalHistory), the
idea of the recurrent blurs the FidelityFX denoiser slides cite (NVIDIA, "Fast Denoising with
Self-Stabilizing Recurrent Blurs", 2020) in the place of DN1.2's variance-scaled prefilter weight:
    g(q) = exp(-|L_h(q) - L_h(c)| / (SPATIAL_GUIDE_K * sqrt(nu_c / n_c) * L_h(c)))
L_h(p) is the history's luminance at the pixel p's own motion vector points to (rounded), nu and n
the history's noise estimate and sample count at the centre's (core/denoiser/temporal.py step 7), so
sqrt(nu / n) * L_h is the expected error of the history. Both are computed once per pixel into two
planes (_guide_planes) that the taps read in place (the centre's shift applied to every tap would
be a scattered read per tap). A single frame cannot tell texture from noise; the accumulated
history can, and taps across a real edge of the history stop while taps within its noise keep full
weight. Without a history there (first frame, n = 0) g = 1: DN1.0's filter; at n = 1 nu is the 3x3
start estimate. A uniform shrink of all neighbour weights by the sample count (max(0.1, 1/n)) would
remove bias and noise reduction alike; the guide removes only what the history shows to be noise.
The planes' rows are dealt to the threads in interleaved blocks (kernels/schedule.balanced_order):
the glossy floor at the bottom of a frame would otherwise give one thread most of the work.

The result is sum(w c) / sum(w); the centre makes sum(w) >= 1, and a sum below 1e-6 (only possible
for non-finite weights) falls back to the centre.

Layout (the lane pattern of core/denoiser/blur.py and core/passes/intersect.py): _spatial_kernel
runs a thread's block of the bands of tile rows; per band it copies every pixel a tap can
reach (rows and columns +-3 of its flagged tiles) once into float32 planes (_fill_planes: normal,
depth, guide luminance, radiance), split into even and odd columns, with empty entries (zero normal:
weight 0) outside the image and at non-glossy pixels. Each row of a run of flagged tiles is done
one column parity at a time (one mirror pattern), in chunks of LANES pixels, taps outer and pixels
inner (_run_row: _centre_lanes, _tap_lanes, _write_lanes): every tap then loads with unit stride and no
bounds, glossy or n.n' <= 0 test, and the pixel loop vectorises. The three stops are one power of
two,
    w(q) = lobe * 2^-(rel'^2 + g' + sigma * -log2(n . n'))
with float32 log2 and exp2 built from the bits (kernels/fast_math.neg_log2_unit, exp2_neg; relative
error about 3e-7): pow by squaring, besides needing a loop per pixel, goes subnormal for small
powers, which stalls vector lanes. The weights are float32 (8 lanes); the sums float64, so the
weighted mean of float32 values cannot round past them. The lane state lives in flat stack arrays
of constant channel stride (kernels/lanes.stack_f32): LLVM needs no run-time overlap checks for
them (as 2D heap rows it counted about 300 and did not vectorise). The planes are band-sized (14
rows), so the frame's peak memory does not grow.
"""
from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np
from numba import carray

from ..buffers import TILE, Classification
from ..config import SSSRConfig
from ..kernels.fast_math import FMA_ONLY, LOG2E, exp2_neg, lobe_scale, luminance, neg_log2_unit
from ..kernels.float_codecs import f16_value
from ..kernels.jit import inlined, kernel
from ..kernels.lanes import LANES, stack_f32, stack_f64
from ..kernels.schedule import balanced_order, parallel_for
from ..kernels.tiles import band_tile_span, check_tiles, copy_rows, f32c, next_tile_run
from .constants import HALTON_OFFSETS, SAMPLE_SCALE, SPATIAL_GUIDE_K
from .history import history_usable

N_TAPS = HALTON_OFFSETS.shape[0]



@kernel(fastmath=FMA_ONLY)
def _guide_planes(k0, k1, rows, hist, glossy, needs, motion, has_motion, k_guide, lum_out, inv_sigma_out):
    """Rows rows[k0 .. k1 - 1] (balanced order: the glossy floor is at the bottom) of the guide: per
    pixel q of this frame, the history's luminance at the pixel q's motion vector points to
    (rounded), -1 where there is none, and at denoised pixels the inverse width of the edge stop
    1 / (k sqrt(nu / n) L_h), 0 where the stop is off. Read by the taps as one plane each.
    hist = (radiance (H, W, 3) float32, noise (H, W) float16 bits, sample count (H, W) uint16)."""
    g_rad, g_nu, g_samp = hist
    h, w = glossy.shape
    for k in range(k0, k1):
        y = rows[k]
        for x in range(w):
            lum_out[y, x] = -1.0
            inv_sigma_out[y, x] = 0.0
            if not glossy[y, x]:
                continue
            ox = 0
            oy = 0
            if has_motion:
                mx = float(motion[y, x, 0])
                my = float(motion[y, x, 1])
                if abs(mx) < 1e6 and abs(my) < 1e6:  # also False for NaN
                    ox = int(np.floor(mx + 0.5))
                    oy = int(np.floor(my + 0.5))
            gx = x + ox
            gy = y + oy
            if gx < 0 or gy < 0 or gx >= w or gy >= h or g_samp[gy, gx] == 0:
                continue
            lh = luminance(float(g_rad[gy, gx, 0]), float(g_rad[gy, gx, 1]), float(g_rad[gy, gx, 2]))
            lum_out[y, x] = lh
            if needs[y, x]:
                sg = k_guide * np.sqrt(f16_value(g_nu[gy, gx]) / (g_samp[gy, gx] * (1.0 / SAMPLE_SCALE))) * lh
                if sg > 1e-30:
                    inv_sigma_out[y, x] = 1.0 / sg


# Neighbour planes: per band, the rows y0 - 3 .. y1 + 3 of every pixel a tap can read, split into
# even and odd columns, one float32 plane per channel, with a border of empty entries around the
# image. Column x of a row lives at half-column (x - parity) / 2 + HP of its parity's plane, so the
# taps of a run of same-parity pixels (one mirror pattern) load with unit stride.
PAD = 3
HP = 2  # half-columns of border: x = -3 is half-column -2
REC = 8
_R_NX, _R_NY, _R_NZ, _R_DEPTH, _R_GUIDE, _R_R, _R_G, _R_B = range(REC)
# Lane state in flat arrays, channel c of lane i at c * LANES + i: with a constant channel stride
# LLVM sees one array each and needs run-time overlap checks only against the 8 plane rows; as 2D
# rows (run-time stride) it counted about 300 checks and did not vectorise. float32: the centre's
# normal, depth, sqrt(log2(e) / 2) / (depth sigma depth), guide luminance, log2(e) / guide width,
# lobe scale. float64: the sums r, g, b and the weight sum. Offsets as uint64: the lane index is
# unsigned (see the tap loop).
(_O_NX, _O_NY, _O_NZ, _O_DEPTH, _O_INV_D, _O_GUIDE, _O_INV_G, _O_LOBE) = (np.uint64(c * LANES) for c in range(8))
(_O_R, _O_G, _O_B, _O_W) = (np.uint64(c * LANES) for c in range(4))
_ST_SIZE = 8 * LANES
_ACC_SIZE = 4 * LANES
_DEPTH_STOP2 = math.sqrt(0.5 * LOG2E)  # exp(-rel^2 / 2) = 2^-(rel * this)^2


class SpatialInputs(NamedTuple):
    """What the spatial kernel reads: (H, W[, C]) float32 unless noted."""
    rad: np.ndarray     # (H, W, 3) the trace's radiance
    depth: np.ndarray   # (H, W) view depth
    normal: np.ndarray  # (H, W, 3) world normal
    rough: np.ndarray   # (H, W) perceptual roughness
    glossy: np.ndarray  # (H, W) bool: holds a traced or copied value (may be a neighbour)
    needs: np.ndarray   # (H, W) bool: denoised here
    tiles: np.ndarray   # (TH, TW) bool: tiles holding a denoised pixel
    g_lum: np.ndarray   # (H, W) history luminance at each pixel's motion (_guide_planes); (1, 1) without
    g_isg: np.ndarray   # (H, W) inverse width of the guide stop, 0 = off; (1, 1) without


class SpatialParams(NamedTuple):
    nsig: float       # spatial_normal_sigma
    inv_dsig: float   # 1 / spatial_depth_sigma
    r_full: float     # spatial_full_roughness (lobe scale)
    use_guide: bool   # g_lum and g_isg hold this frame's guide


class PlaneLayout(NamedTuple):
    """Where a band's neighbour planes sit: rows ry0 .. ry0 + nrow, hw half-columns a row."""
    ry0: int
    nrow: int
    hw: int


@inlined()
def _fill_planes(planes, inp, lay, xa, xb, use_guide):
    """planes[c, (parity * nrow + row - ry0) * hw + (x - parity) // 2 + HP] for the rows of lay and
    cols xa .. xb (PAD outside the image allowed): normal, depth, guide luminance and radiance of
    glossy pixels; empty entries (zero normal, guide -1) elsewhere, which every tap weights 0."""
    h, w = inp.depth.shape
    for yy in range(lay.nrow):
        y = lay.ry0 + yy
        for x in range(xa, xb):
            par = x & 1
            k = (par * lay.nrow + yy) * lay.hw + ((x - par) >> 1) + HP
            if y >= 0 and y < h and x >= 0 and x < w and inp.glossy[y, x]:
                planes[_R_NX, k] = inp.normal[y, x, 0]
                planes[_R_NY, k] = inp.normal[y, x, 1]
                planes[_R_NZ, k] = inp.normal[y, x, 2]
                planes[_R_DEPTH, k] = inp.depth[y, x]
                planes[_R_GUIDE, k] = inp.g_lum[y, x] if use_guide else np.float32(-1.0)
                planes[_R_R, k] = inp.rad[y, x, 0]
                planes[_R_G, k] = inp.rad[y, x, 1]
                planes[_R_B, k] = inp.rad[y, x, 2]
            else:
                for c in range(REC):
                    planes[c, k] = np.float32(0.0)
                planes[_R_GUIDE, k] = np.float32(-1.0)


@inlined()
def _centre_lanes(inp, par, planes, cb, y, ja, n, px, st, acc):
    """The lane state of the chunk's n pixels x = 2 (ja + i) + px of row y (plane entries from
    cb): the centre's normal, depth, depth and guide stop widths, lobe scale, and the centre
    as the first term (weight 1) of the sums."""
    zero = np.float32(0.0)
    gy = y if par.use_guide else 0  # g_isg is (1, 1) without the guide
    for i in range(np.uint64(n)):  # unsigned indices and selects: vectorised
        x = np.uint64(2) * (np.uint64(ja) + i) + np.uint64(px)
        c = cb + i
        dc = planes[_R_DEPTH, c]
        st[_O_NX + i] = planes[_R_NX, c]
        st[_O_NY + i] = planes[_R_NY, c]
        st[_O_NZ + i] = planes[_R_NZ, c]
        st[_O_DEPTH + i] = dc
        okd = dc > 1e-30
        inv_d = 1.0 / (np.float64(dc) if okd else 1.0)
        st[_O_INV_D + i] = np.float32((inv_d if okd else 0.0) * par.inv_dsig * _DEPTH_STOP2)
        st[_O_GUIDE + i] = planes[_R_GUIDE, c]
        # history guide (module docstring): on when the centre has a width for it
        isg = inp.g_isg[gy, x if par.use_guide else np.uint64(0)]
        on = par.use_guide & (isg > zero)
        st[_O_INV_G + i] = np.float32(np.float64(isg) * LOG2E) if on else zero
        st[_O_LOBE + i] = lobe_scale(np.float64(inp.rough[y, x]), par.r_full)
        acc[_O_R + i] = planes[_R_R, c]  # the centre, weight 1
        acc[_O_G + i] = planes[_R_G, c]
        acc[_O_B + i] = planes[_R_B, c]
        acc[_O_W + i] = 1.0


@inlined()
def _tap_lanes(planes, qb, n, nsig32, st, acc, wts):
    """One tap for the chunk's n lanes, its plane entries from qb: float32 weights (8 vector
    lanes), then their float64 products added to the sums."""
    zero = np.float32(0.0)
    for i in range(np.uint64(n)):
        q = qb + i
        nd = (st[_O_NX + i] * planes[_R_NX, q] + st[_O_NY + i] * planes[_R_NY, q]
              + st[_O_NZ + i] * planes[_R_NZ, q])
        rel = (st[_O_DEPTH + i] - planes[_R_DEPTH, q]) * st[_O_INV_D + i]
        lq = planes[_R_GUIDE, q]
        g = abs(lq - st[_O_GUIDE + i]) * st[_O_INV_G + i]
        g = g if lq >= zero else zero
        # the normal, depth and guide stops as one power of 2: n.n' <= 0 (empty entries too) gives
        # -log2 >= 99.7, beyond exp2_neg's range: 0
        t = rel * rel + g + nsig32 * neg_log2_unit(nd)
        wts[i] = st[_O_LOBE + i] * exp2_neg(t)
    for i in range(np.uint64(n)):
        q = qb + i
        wq = np.float64(wts[i])  # np.float64: Numba's float() of a float32 stays float32
        # float64 sums of float32 products (exact in float64): the weighted mean stays within
        # float64 rounding of the taps' [min, max], and rounding it to float32 cannot cross a
        # float32 bound
        acc[_O_R + i] += wq * np.float64(planes[_R_R, q])
        acc[_O_G + i] += wq * np.float64(planes[_R_G, q])
        acc[_O_B + i] += wq * np.float64(planes[_R_B, q])
        acc[_O_W + i] += wq


@inlined()
def _write_lanes(needs, y, ja, n, px, acc, out):
    """The weighted means of the chunk's denoised pixels into out."""
    for i in range(np.uint64(n)):
        x = 2 * (ja + int(i)) + px
        ws = acc[_O_W + i]
        # ws >= 1 (centre); a NaN sum leaves the centre (already copied)
        if needs[y, x] and ws > 1e-6:
            inv = 1.0 / ws
            out[y, x, 0] = np.float32(acc[_O_R + i] * inv)
            out[y, x, 1] = np.float32(acc[_O_G + i] * inv)
            out[y, x, 2] = np.float32(acc[_O_B + i] * inv)


@inlined(fastmath=FMA_ONLY)
def _run_row(inp, par, planes, lay, y, run, nsig32, lanes, out):
    """Row y of a run of flagged tiles (columns run = (start, end)): both column parities, LANES
    pixels at a time: the centre, the taps, the means. lanes = (st, acc, wts), the lane state.
    Returns the pixels denoised."""
    st, acc, wts = lanes
    run0, run1 = run
    cnt = 0
    sy = 2 * (y & 1) - 1
    for px in range(2):  # one mirror parity at a time: unit-stride taps
        sx = 2 * px - 1
        j_lo = (run0 - px + 1) >> 1  # the run's pixels x = 2 j + px
        j_hi = (run1 - px + 1) >> 1
        for ja in range(j_lo, j_hi, LANES):
            n = min(LANES, j_hi - ja)
            nneed = 0
            for i in range(n):
                nneed += inp.needs[y, 2 * (ja + i) + px]
            if nneed == 0:
                continue
            cnt += nneed
            row = px * lay.nrow + y - lay.ry0
            _centre_lanes(inp, par, planes, np.uint64(row * lay.hw + ja + HP), y, ja, n, px, st, acc)
            for k in range(N_TAPS):
                dx = HALTON_OFFSETS[k, 0]
                dy = HALTON_OFFSETS[k, 1]
                qpar = (px + dx) & 1
                sj = (px + sx * dx - qpar) >> 1  # tap x + sx dx = 2 (j + sj) + qpar
                # unsigned indices: Numba wraps negative signed ones, and that select hides the
                # unit stride from LLVM's vectoriser
                qb = np.uint64((qpar * lay.nrow + y - lay.ry0 + sy * dy) * lay.hw + ja + HP + sj)
                _tap_lanes(planes, qb, n, nsig32, st, acc, wts)
            _write_lanes(inp.needs, y, ja, n, px, acc, out)
    return cnt


@kernel(fastmath=FMA_ONLY)
def _spatial_kernel(b0, b1, bands, inp, par, out):
    """The spatial resolve of the tile rows bands[b0 .. b1 - 1] (balanced order,
    kernels/schedule.py): per band the pass-through, then every denoised pixel of its runs of
    flagged tiles (_run_row). inp: SpatialInputs; par: SpatialParams; out: (H, W, 3) float32,
    written. Returns the pixels done."""
    h, w = inp.depth.shape
    # on the stack (kernels/lanes.stack_f64), where nothing can alias it: no run-time overlap
    # checks against the planes' rows
    lanes = (carray(stack_f32(_ST_SIZE), _ST_SIZE), carray(stack_f64(_ACC_SIZE), _ACC_SIZE),
             carray(stack_f32(LANES), LANES))
    nsig32 = np.float32(par.nsig)
    cnt = 0
    for b in range(b0, b1):
        ty = bands[b]
        y0 = ty * TILE
        y1 = min(y0 + TILE, h)
        copy_rows(inp.rad, out, y0, y1)  # pass-through, then the denoised pixels are overwritten
        tx_lo, tx_hi = band_tile_span(inp.tiles, ty)
        if tx_hi < 0:  # no flagged tile in this band (sky, rough surfaces)
            continue
        # half-columns -HP .. (w + PAD) // 2
        lay = PlaneLayout(y0 - PAD, y1 - y0 + 2 * PAD, w // 2 + 2 * HP + 2)
        planes = np.empty((REC, 2 * lay.nrow * lay.hw), np.float32)
        _fill_planes(planes, inp, lay, tx_lo * TILE - PAD, min((tx_hi + 1) * TILE, w) + PAD, par.use_guide)
        tx = tx_lo
        while tx <= tx_hi:
            tx, te = next_tile_run(inp.tiles, ty, tx, tx_hi)  # a run of flagged tiles
            if tx > tx_hi:
                break
            for y in range(y0, y1):
                cnt += _run_row(inp, par, planes, lay, y, (tx * TILE, min(te * TILE, w)), nsig32, lanes, out)
            tx = te
    return cnt


def resolve_spatial(radiance: np.ndarray, ray_length: np.ndarray, frame, classification: Classification,
                    cfg: SSSRConfig, out: np.ndarray | None = None, history=None):
    """Spatial resolve. Returns (radiance (H, W, 3) float32 new array or `out`, ray_length (passed
    through, the same array), stats). `history` (last frame's TemporalHistory, or None) guides the
    radiance edge stop described in the module docstring."""
    t0 = time.perf_counter()
    h, w = frame.depth.shape
    rad = f32c(radiance)
    if rad.shape != (h, w, 3):
        raise ValueError(f"radiance has shape {rad.shape}, expected {(h, w, 3)}.")
    if out is None:
        out = np.empty_like(rad)
    tiles = check_tiles(classification.tile_needs_denoiser, h, w)
    use_guide = history_usable(history, h, w) is None
    glossy = np.ascontiguousarray(classification.glossy, dtype=np.bool_)
    needs = np.ascontiguousarray(classification.needs_denoiser, dtype=np.bool_)
    if use_guide:
        g_lum = np.empty((h, w), np.float32)
        g_isg = np.empty((h, w), np.float32)
        has_motion = frame.motion is not None
        motion = f32c(frame.motion) if has_motion else np.zeros((1, 1, 2), np.float32)
        hist = (history.radiance, history.noise.view(np.uint16), history.sample_count)
        parallel_for(_guide_planes, h, balanced_order(h, chunk=TILE), hist, glossy, needs, motion, has_motion,
                     SPATIAL_GUIDE_K, g_lum, g_isg)
    else:
        g_lum = g_isg = np.zeros((1, 1), np.float32)
    inp = SpatialInputs(rad, f32c(frame.depth), f32c(frame.normal), f32c(frame.roughness), glossy, needs, tiles,
                        g_lum, g_isg)
    par = SpatialParams(float(cfg.spatial_normal_sigma), 1.0 / float(cfg.spatial_depth_sigma),
                        float(cfg.spatial_full_roughness), use_guide)
    touched = sum(parallel_for(_spatial_kernel, tiles.shape[0], balanced_order(tiles.shape[0]), inp, par, out))
    stats = {"pixels": int(touched), "tiles": int(np.count_nonzero(tiles)),
             "ms": (time.perf_counter() - t0) * 1e3}
    return out, ray_length, stats
