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
the history's noise estimate and sample count at the centre's (core/temporal.py step 7), so
sqrt(nu / n) * L_h is the expected error of the history. Both are computed once per pixel into two
planes (_guide_planes) that the taps read in place; taking the centre's shift for every tap, as
this did before, was a scattered read per tap that cost more than the rest of the guide. A single
frame cannot tell texture from noise; the accumulated history can, and taps across a real edge of
the history stop while taps within its noise keep full weight. Without a history there (first
frame, n = 0) g = 1: DN1.0's filter; at n = 1 nu is the 3x3 start estimate. This replaced the earlier
max(0.1, 1/n) shrink of all neighbour weights, which removed bias and noise reduction alike.

The result is sum(w c) / sum(w); the centre makes sum(w) >= 1, and a sum below 1e-6 (only possible
for non-finite weights) falls back to the centre. pow by squaring for an integer sigma; the two
exponential stops share one exp from a table (denoise_common.exp_neg). The offsets are the module's
constant table with a constant count, so LLVM unrolls the tap loop (122 vs 135 ms single-threaded).

Layout: per band of tile rows, every pixel a tap can reach (rows and columns +-3 of the band's
flagged tiles) is copied once into a float32 record (normal, depth, guide luminance, radiance),
with empty records (zero normal: weight 0) outside the image and at non-glossy pixels. A tap is then
one 32-byte record at a per-quad-position offset, with no bounds, glossy or n.n' <= 0 test: 123 ->
101 ms single-threaded on the bench frame (core/bench_denoise.py) with the same results; the stop
arguments are float32, as the records (within 2e-7 of the float64 form). The records are band-sized
(14 rows), so the frame's peak memory does not grow.
A pixels-inner SIMD form (taps outer, 64-pixel lanes, as core/intersect.py's traversal) vectorised
but ran at 11 ns per lane and tap against 8 here: the stride-3 normal and radiance loads, the
two mirror parities and the non-denoised pixels of a tile make it do 2.6x the taps.
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit, prange

from .buffers import TILE, Classification
from .config import SSSRConfig
from .denoise_common import (HALTON_OFFSETS, SAMPLE_SCALE, check_tiles, copy_rows, exp_neg, f16_value, f32c,
                             lobe_scale, luminance, normal_pow, sigma_as_int)
from .schedule import balanced_order
from .temporal import history_usable

N_TAPS = HALTON_OFFSETS.shape[0]

# Width of the history-guided radiance edge stop, in expected errors of the history (see above).
SPATIAL_GUIDE_K = 0.7


@njit(cache=True, parallel=True, error_model="numpy")
def _guide_planes(g_rad, g_nu, g_samp, glossy, needs, motion, has_motion, k_guide, lum_out, inv_sigma_out):
    """Per pixel q of this frame: the history's luminance at the pixel q's motion vector points to
    (rounded), -1 where there is none, and at denoised pixels the inverse width of the edge stop
    1 / (k sqrt(nu / n) L_h), 0 where the stop is off. Read by the taps as one plane each."""
    h, w = glossy.shape
    for y in prange(h):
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


# Neighbour records: per band, the rows y0 - 3 .. y1 + 3 of every pixel a tap can read, as one
# float32 record each, with a 3-pixel border of empty records around the image.
PAD = 3
REC = 8
_R_NX, _R_NY, _R_NZ, _R_DEPTH, _R_GUIDE, _R_R, _R_G, _R_B = range(REC)


@njit(cache=True, error_model="numpy", inline="always")
def _fill_records(recs, rad, depth, normal, glossy, g_lum, use_guide, ry0, nrow, xa, xb, stride):
    """recs[(row - ry0) * stride + col + PAD] for rows ry0 .. ry0 + nrow and cols xa .. xb
    (PAD outside the image allowed): normal, depth, guide luminance and radiance of glossy pixels;
    empty records (zero normal, guide -1) elsewhere, which every tap weights 0 (n . n_q = 0)."""
    h, w = depth.shape
    for yy in range(nrow):
        y = ry0 + yy
        base = yy * stride + PAD
        for x in range(xa, xb):
            k = base + x
            if y >= 0 and y < h and x >= 0 and x < w and glossy[y, x]:
                recs[k, _R_NX] = normal[y, x, 0]
                recs[k, _R_NY] = normal[y, x, 1]
                recs[k, _R_NZ] = normal[y, x, 2]
                recs[k, _R_DEPTH] = depth[y, x]
                recs[k, _R_GUIDE] = g_lum[y, x] if use_guide else np.float32(-1.0)
                recs[k, _R_R] = rad[y, x, 0]
                recs[k, _R_G] = rad[y, x, 1]
                recs[k, _R_B] = rad[y, x, 2]
            else:
                for c in range(REC):
                    recs[k, c] = np.float32(0.0)
                recs[k, _R_GUIDE] = np.float32(-1.0)


@njit(cache=True, parallel=True, error_model="numpy")
def _spatial_kernel(rad, depth, normal, rough, glossy, needs, tiles, nsig, nsig_int, inv_dsig, r_full,
                    out, bands, g_lum, g_isg, use_guide):
    h, w = depth.shape
    th, tw = tiles.shape
    touched = np.zeros(th, np.int64)
    stride = w + 2 * PAD
    for band in prange(th):
        ty = bands[band]  # bands dealt evenly to the threads (core/schedule.py)
        y0 = ty * TILE
        y1 = min(y0 + TILE, h)
        copy_rows(rad, out, y0, y1)  # pass-through, then the denoised pixels are overwritten
        tx_lo = tw
        tx_hi = -1
        for tx in range(tw):
            if tiles[ty, tx]:
                tx_lo = min(tx_lo, tx)
                tx_hi = tx
        if tx_hi < 0:  # no flagged tile in this band (sky, rough surfaces)
            touched[ty] = 0
            continue
        # the records the band's taps can reach: one contiguous 32-byte record per tap, no bounds
        # or glossy test (empty records weigh 0)
        ry0 = y0 - PAD
        nrow = y1 - y0 + 2 * PAD
        xa = tx_lo * TILE - PAD
        xb = min((tx_hi + 1) * TILE, w) + PAD
        recs = np.empty((nrow * stride, REC), np.float32)
        _fill_records(recs, rad, depth, normal, glossy, g_lum, use_guide, ry0, nrow, xa, xb, stride)
        offs = np.empty((4, N_TAPS), np.int64)  # per quad position (y & 1, x & 1): record offsets
        for p in range(4):
            sx = 2 * (p & 1) - 1
            sy = 2 * (p >> 1) - 1
            for k in range(N_TAPS):
                offs[p, k] = sy * HALTON_OFFSETS[k, 1] * stride + sx * HALTON_OFFSETS[k, 0]
        cnt = 0
        for tx in range(tx_lo, tx_hi + 1):
            if not tiles[ty, tx]:
                continue
            x0 = tx * TILE
            x1 = min(x0 + TILE, w)
            for y in range(y0, y1):
                crow = (y - ry0) * stride + PAD
                for x in range(x0, x1):
                    if not needs[y, x]:
                        continue
                    cnt += 1
                    c = crow + x
                    par = ((y & 1) << 1) | (x & 1)
                    nx = recs[c, _R_NX]
                    ny = recs[c, _R_NY]
                    nz = recs[c, _R_NZ]
                    dc = recs[c, _R_DEPTH]
                    ar = float(recs[c, _R_R])
                    ag = float(recs[c, _R_G])
                    ab = float(recs[c, _R_B])
                    ws = 1.0
                    inv_dc = np.float32((1.0 / float(dc) if dc > 1e-30 else 0.0) * inv_dsig)
                    lobe = lobe_scale(float(rough[y, x]), r_full)
                    # history guide (module docstring): on when the centre has a width for it
                    lgc = recs[c, _R_GUIDE]
                    isg = g_isg[y, x] if use_guide else np.float32(0.0)
                    if not (isg > 0.0):
                        isg = np.float32(0.0)
                    for k in range(N_TAPS):  # the global table and a constant count: unrolled
                        q = c + offs[par, k]
                        nd = nx * recs[q, _R_NX] + ny * recs[q, _R_NY] + nz * recs[q, _R_NZ]
                        # float32 stop arguments: the records are float32 already
                        rel = (dc - recs[q, _R_DEPTH]) * inv_dc
                        lq = recs[q, _R_GUIDE]
                        e = np.float32(0.5) * rel * rel + (abs(lq - lgc) * isg if lq >= np.float32(0.0)
                                                           else np.float32(0.0))
                        # both exponential stops in one exp; nd <= 0 (and empty records) -> 0
                        wq = lobe * normal_pow(float(nd), nsig, nsig_int) * exp_neg(float(e))
                        ar += wq * recs[q, _R_R]
                        ag += wq * recs[q, _R_G]
                        ab += wq * recs[q, _R_B]
                        ws += wq
                    # ws >= 1 (centre). Accumulating in float64 keeps the weighted mean within
                    # float64 rounding of [min, max] of the taps, and rounding to the nearest
                    # float32 cannot cross a float32 bound: the output stays in the input range.
                    if ws > 1e-6:
                        inv = 1.0 / ws
                        out[y, x, 0] = np.float32(ar * inv)
                        out[y, x, 1] = np.float32(ag * inv)
                        out[y, x, 2] = np.float32(ab * inv)
                    # else: the centre stays (already copied)
        touched[ty] = cnt
    return touched.sum()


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
        _guide_planes(history.radiance, history.noise.view(np.uint16), history.sample_count, glossy, needs,
                      motion, has_motion, SPATIAL_GUIDE_K, g_lum, g_isg)
    else:
        g_lum = g_isg = np.zeros((1, 1), np.float32)
    touched = _spatial_kernel(rad, f32c(frame.depth), f32c(frame.normal), f32c(frame.roughness), glossy, needs,
                              tiles, float(cfg.spatial_normal_sigma),
                              sigma_as_int(cfg.spatial_normal_sigma),
                              1.0 / float(cfg.spatial_depth_sigma), float(cfg.spatial_full_roughness),
                              out, balanced_order(tiles.shape[0]), g_lum, g_isg, use_guide)
    stats = {"pixels": int(touched), "tiles": int(np.count_nonzero(tiles)),
             "ms": (time.perf_counter() - t0) * 1e3}
    return out, ray_length, stats
