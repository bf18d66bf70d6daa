"""Edge-aware 5x5 blur of the reflection denoiser (DN1.0 Blur; last stage of the 2020 chain).

Separable binomial weights (1, 4, 6, 4, 1)/16 per axis times a roughness-only edge stop
    1 - smoothstep(blur_roughness_sigma_min, blur_roughness_sigma_max, |r_c - r_q|)
on perceptual roughness (frame.roughness, the unit every roughness setting in core/config.py uses;
DN1.0 applies the same sigmas to GGX alpha, which is a looser stop for r > 0.5 and a stricter one
below). Only needs_denoiser pixels of flagged tiles are written; neighbours must be glossy and not
mirrors (needs_denoiser). Neighbour weights are also scaled by min(1, (r / spatial_full_roughness)^2),
as in core/denoiser/spatial.py (not in DN1.0: its fixed 5x5 blurs shiny reflections).

With `history` (this frame's new TemporalHistory, whose radiance is the blur's input) neighbours
also get a radiance edge stop, SVGF's luminance weight guided by the temporal noise estimate:
    exp(-|L_q - L_c| / (BLUR_LUMINANCE_K * sqrt(nu_c / n_c) * L_c))
with nu and n the history's noise estimate and sample count (core/denoiser/temporal.py step 7): sqrt(nu/n)
L_c is the expected error of the accumulated value, so the blur removes what is left of the noise
without flattening detail the history has resolved. For n <= 1 (no temporal estimate yet) the stop
is off: DN1.0's blur.

The centre has weight 36/256, so the weight sum never vanishes. The weights are float32, their sums
float64: a float64 sum of float32 products (each exact in float64) divided by the weight sum stays
within float64 rounding of [min, max] of the taps, and rounding it to float32 cannot cross a float32
bound, so the output stays within the range of what it averages, exactly.

Layout (the traversal-lane pattern of core/passes/intersect.py): _blur_kernel runs a thread's block
of the bands of tile rows; per band it copies the radiance and luminance of its rows +-2, over the
columns its taps reach, into contiguous per-channel planes (_band_planes); each row of a run of
flagged tiles is done in chunks of LANES pixels (_blur_chunk) with the 24 taps outer and the pixels
inner, every weight branch-free (exp by kernels/fast_math.exp2_neg), so LLVM vectorises the pixel
loop. Per tap a float32 pass computes the weights (8 vector lanes) and a float64 pass adds them up
(4 lanes) (_tap_lanes); the lane state sits in flat arrays of constant channel stride, so LLVM needs
run-time overlap checks only against the planes it reads (as 2D rows of run-time stride it counts
more than it allows and leaves the tap loop scalar).
"""
from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from ..buffers import TILE, Classification
from ..config import SSSRConfig
from ..kernels.fast_math import (F32_ONE, F32_THREE, F32_TWO, F32_ZERO, FMA_ONLY, LOG2E, exp2_neg, lobe_scale,
                                 luminance)
from ..kernels.float_codecs import f16_value
from ..kernels.jit import inlined, kernel
from ..kernels.lanes import LANES
from ..kernels.schedule import balanced_order, parallel_for
from ..kernels.tiles import band_tile_span, check_tiles, copy_rows, f32c, next_tile_run
from .constants import BINOMIAL5, BLUR_LUMINANCE_K, SAMPLE_SCALE
from .history import history_usable


# Lane state channels (offsets into the flat state arrays, uint64 as the lane index): float32, the
# centre's roughness, lobe scale, luminance, log2(e) / stop width; float64, the weighted sums r, g, b
# and the weight sum.
(_O_ROUGH, _O_LOBE, _O_LUM, _O_INV_L) = (np.uint64(c * LANES) for c in range(4))
(_O_R, _O_G, _O_B, _O_W) = (np.uint64(c * LANES) for c in range(4))


class BlurInputs(NamedTuple):
    """What the blur reads: (H, W[, C]) float32 unless noted."""
    rad: np.ndarray    # (H, W, 3) the temporal resolve's result
    rough: np.ndarray  # (H, W) perceptual roughness
    needs: np.ndarray  # (H, W) bool: denoised pixels (written, and the only neighbours)
    tiles: np.ndarray  # (TH, TW) bool: tiles holding a denoised pixel
    nu: np.ndarray     # (H, W) uint16 float16 codes of the history's noise estimate; (1, 1) without
    samp: np.ndarray   # (H, W) uint16 history sample counts x SAMPLE_SCALE; (1, 1) without


class BlurParams(NamedTuple):
    s_min: float    # blur_roughness_sigma_min
    s_max: float    # blur_roughness_sigma_max
    r_full: float   # spatial_full_roughness (lobe scale)
    use_lum: bool   # nu and samp hold this frame's history: the luminance stop is on
    k_lum: float    # BLUR_LUMINANCE_K


class BandPlanes(NamedTuple):
    """A band's rows ly0 .. ly0 + nrow as contiguous float32 planes of width W."""
    r: np.ndarray
    g: np.ndarray
    b: np.ndarray
    lum: np.ndarray
    ly0: int


@inlined()
def _band_planes(rad, y0, y1, xa, xb):
    """The radiance and luminance of rows y0 - 2 .. y1 + 2 (clipped to the image) over columns
    xa .. xb as contiguous planes: the taps then load with unit stride, which LLVM vectorises
    ((H, W, 3) loads of stride 3 run 3x slower). Band-sized, so the frame's peak memory does not
    grow."""
    h, w = rad.shape[0], rad.shape[1]
    ly0 = max(y0 - 2, 0)
    nrow = min(y1 + 2, h) - ly0
    pl = BandPlanes(np.empty(nrow * w, np.float32), np.empty(nrow * w, np.float32), np.empty(nrow * w, np.float32),
                    np.empty(nrow * w, np.float32), ly0)
    for yy in range(nrow):
        for xx in range(xa, xb):
            a = rad[ly0 + yy, xx, 0]
            b = rad[ly0 + yy, xx, 1]
            c = rad[ly0 + yy, xx, 2]
            pl.r[yy * w + xx] = a
            pl.g[yy * w + xx] = b
            pl.b[yy * w + xx] = c
            pl.lum[yy * w + xx] = luminance(float(a), float(b), float(c))
    return pl


@inlined()
def _centre_lanes(inp, par, pl, y, xa, n, st, acc):
    """The lane state of the chunk's n pixels xa .. xa + n - 1 of row y: the centre's roughness,
    lobe scale, luminance and luminance-stop width, and the centre as the first term of the sums
    (weight 36/256, which every pixel gets, so the weight sum never vanishes)."""
    w = inp.rough.shape[1]
    wc = BINOMIAL5[2] * BINOMIAL5[2]
    crow = np.uint64((y - pl.ly0) * w + xa)
    for i in range(np.uint64(n)):
        x = np.uint64(xa) + i
        rc = float(inp.rough[y, x])
        st[_O_ROUGH + i] = inp.rough[y, x]
        st[_O_LOBE + i] = lobe_scale(rc, par.r_full)
        lc = float(pl.lum[crow + i])
        st[_O_LUM + i] = pl.lum[crow + i]
        isl = 0.0  # 0: luminance stop off (2^-0 = 1)
        if par.use_lum and inp.samp[y, x] > SAMPLE_SCALE:
            sl = par.k_lum * np.sqrt(f16_value(inp.nu[y, x]) / (inp.samp[y, x] * (1.0 / SAMPLE_SCALE))) * lc
            isl = LOG2E / sl if sl > 1e-30 else 0.0
        st[_O_INV_L + i] = isl
        acc[_O_R + i] = wc * np.float64(pl.r[crow + i])
        acc[_O_G + i] = wc * np.float64(pl.g[crow + i])
        acc[_O_B + i] = wc * np.float64(pl.b[crow + i])
        acc[_O_W + i] = wc


@inlined()
def _tap_lanes(inp, stop, pl, tap, st, acc, wts):
    """One tap for lanes i0 .. i1 - 1 of a chunk. tap = (qy, xa + di, i0, i1, binomial weight);
    stop = (s_min, s_max, 1 / (s_max - s_min) or 0 for a step) in float32. Float32 weights (8
    vector lanes), then their float64 products added to the sums (4 lanes)."""
    qy, qx0, i0, i1, kq = tap
    s_min32, s_max32, inv_range = stop
    step = inv_range > F32_ZERO
    w = inp.rough.shape[1]
    # unsigned indices: Numba wraps negative signed ones, and that select hides the unit stride
    # from LLVM's vectoriser
    u0 = np.uint64(i0)
    qb = np.uint64(qx0 + i0)
    prow = np.uint64((qy - pl.ly0) * w + qx0 + i0)
    for jj in range(np.uint64(i1 - i0)):
        i = u0 + jj
        q = qb + jj
        dr = abs(inp.rough[qy, q] - st[_O_ROUGH + i])
        if step:
            t = (dr - s_min32) * inv_range
            t = t if t > F32_ZERO else F32_ZERO  # ternaries: Numba's min/max do not vectorise
            t = t if t < F32_ONE else F32_ONE
            rstop = F32_ONE - t * t * (F32_THREE - F32_TWO * t)
        else:
            rstop = F32_ZERO if dr >= s_max32 else F32_ONE
        e = abs(pl.lum[prow + jj] - st[_O_LUM + i]) * st[_O_INV_L + i]
        wq = kq * st[_O_LOBE + i] * rstop * exp2_neg(e)
        wts[i] = wq if inp.needs[qy, q] else F32_ZERO
    for jj in range(np.uint64(i1 - i0)):
        i = u0 + jj
        wq = np.float64(wts[i])  # np.float64: Numba's float() of a float32 stays float32
        # float64 sums of float32 products (exact in float64): the weighted mean stays within
        # float64 rounding of the taps' [min, max], and rounding it to float32 cannot cross a
        # float32 bound
        acc[_O_R + i] += wq * np.float64(pl.r[prow + jj])
        acc[_O_G + i] += wq * np.float64(pl.g[prow + jj])
        acc[_O_B + i] += wq * np.float64(pl.b[prow + jj])
        acc[_O_W + i] += wq


@inlined()
def _write_lanes(needs, y, xa, n, acc, out):
    """The weighted means of the chunk's denoised pixels into out."""
    for i in range(np.uint64(n)):
        x = np.uint64(xa) + i
        if needs[y, x]:
            inv = 1.0 / acc[_O_W + i]  # >= the centre's 36/256
            out[y, x, 0] = np.float32(acc[_O_R + i] * inv)
            out[y, x, 1] = np.float32(acc[_O_G + i] * inv)
            out[y, x, 2] = np.float32(acc[_O_B + i] * inv)


@inlined(fastmath=FMA_ONLY)
def _blur_chunk(inp, par, stop, pl, y, xa, n, lanes, out):
    """The 5x5 blur of the chunk's n pixels xa .. xa + n - 1 of row y: the centre, the 24 taps
    outer and the pixels inner, the means. lanes = (st, acc, wts), the lane state."""
    h, w = inp.rough.shape
    st, acc, wts = lanes
    _centre_lanes(inp, par, pl, y, xa, n, st, acc)
    for j in range(-2, 3):
        qy = y + j
        if qy < 0 or qy >= h:
            continue
        for di in range(-2, 3):
            if di == 0 and j == 0:
                continue
            i0 = max(0, -(xa + di))
            i1 = min(n, w - (xa + di))
            if i1 <= i0:
                continue
            kq = np.float32(BINOMIAL5[j + 2] * BINOMIAL5[di + 2])
            _tap_lanes(inp, stop, pl, (qy, xa + di, i0, i1, kq), st, acc, wts)
    _write_lanes(inp.needs, y, xa, n, acc, out)


@kernel(fastmath=FMA_ONLY)
def _blur_kernel(b0, b1, bands, inp, par, out):
    """The blur of the tile rows bands[b0 .. b1 - 1] (balanced order, kernels/schedule.py): per
    band the pass-through, then every denoised pixel of its runs of flagged tiles, LANES pixels at
    a time (_blur_chunk). inp: BlurInputs; par: BlurParams; out: (H, W, 3) float32, written.
    Returns the pixels done."""
    h, w = inp.rough.shape
    step = par.s_max > par.s_min  # else the roughness stop is a step at s_max (smoothstep's limit)
    # float32 lane math: 8 vector lanes where float64 gives 4
    stop = (np.float32(par.s_min), np.float32(par.s_max), np.float32(1.0 / (par.s_max - par.s_min) if step else 0.0))
    # the lane state in flat arrays, channel c of lane i at c * LANES + i: a constant channel
    # stride, so LLVM sees one pointer group per array and needs run-time overlap checks only
    # against what it reads; wts holds one tap's weights between the two passes
    lanes = (np.empty(4 * LANES, np.float32), np.empty(4 * LANES, np.float64), np.empty(LANES, np.float32))
    cnt = 0
    for b in range(b0, b1):
        ty = bands[b]
        y0 = ty * TILE
        y1 = min(y0 + TILE, h)
        copy_rows(inp.rad, out, y0, y1)  # pass-through, then the denoised pixels are overwritten
        tx_lo, tx_hi = band_tile_span(inp.tiles, ty)
        if tx_hi < 0:  # no flagged tile in this band (sky, rough surfaces): no planes
            continue
        pl = _band_planes(inp.rad, y0, y1, max(tx_lo * TILE - 2, 0), min((tx_hi + 1) * TILE + 2, w))
        tx = tx_lo
        while tx <= tx_hi:
            tx, te = next_tile_run(inp.tiles, ty, tx, tx_hi)  # a run of flagged tiles
            if tx > tx_hi:
                break
            run1 = min(te * TILE, w)
            for y in range(y0, y1):
                for xa in range(tx * TILE, run1, LANES):
                    n = min(LANES, run1 - xa)
                    nneed = 0
                    for i in range(n):
                        nneed += inp.needs[y, xa + i]
                    if nneed:
                        cnt += nneed
                        _blur_chunk(inp, par, stop, pl, y, xa, n, lanes, out)
            tx = te
    return cnt


def resolve_blur(radiance: np.ndarray, frame, classification: Classification, cfg: SSSRConfig,
                 out: np.ndarray | None = None, history=None):
    """Edge-aware blur. Returns (radiance (H, W, 3) float32, stats). `out` may be a spare buffer
    (e.g. the spatial result, no longer needed once temporal has run) to avoid an allocation; it
    must not be `radiance` itself. `history` (this frame's new TemporalHistory, or None) enables the
    luminance edge stop of the module docstring."""
    t0 = time.perf_counter()
    h, w = frame.depth.shape
    rad = f32c(radiance)
    if rad.shape != (h, w, 3):
        raise ValueError(f"radiance has shape {rad.shape}, expected {(h, w, 3)}.")
    if out is None:
        out = np.empty((h, w, 3), np.float32)
    elif out is rad or np.shares_memory(out, rad):
        raise ValueError("resolve_blur: out must not alias the input radiance.")
    tiles = check_tiles(classification.tile_needs_denoiser, h, w)
    use_lum = history_usable(history, h, w) is None
    if use_lum:
        nu, samp = history.noise.view(np.uint16), history.sample_count
    else:
        nu, samp = np.zeros((1, 1), np.uint16), np.zeros((1, 1), np.uint16)
    inp = BlurInputs(rad, f32c(frame.roughness), np.ascontiguousarray(classification.needs_denoiser, np.bool_), tiles,
                     nu, samp)
    par = BlurParams(float(cfg.blur_roughness_sigma_min), float(cfg.blur_roughness_sigma_max),
                     float(cfg.spatial_full_roughness), use_lum, BLUR_LUMINANCE_K)
    touched = sum(parallel_for(_blur_kernel, tiles.shape[0], balanced_order(tiles.shape[0]), inp, par, out))
    return out, {"pixels": int(touched), "tiles": int(np.count_nonzero(tiles)),
                 "ms": (time.perf_counter() - t0) * 1e3}
