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
is off: DN1.0's blur. This replaced a max(0.1, 1/n) shrink of all neighbour weights.

The centre has weight 36/256, so the weight sum never vanishes. The weights are float32, their sums
float64: a float64 sum of float32 products (each exact in float64) divided by the weight sum stays
within float64 rounding of [min, max] of the taps, and rounding it to float32 cannot cross a float32
bound, so the output stays within the range of what it averages, exactly.

Layout (the traversal-lane pattern of core/passes/intersect.py): per band, the radiance and luminance of its
rows +-2 over the columns its taps reach are copied into contiguous per-channel planes; each row of
a run of flagged tiles is done in chunks of LANES pixels with the 24 taps outer and the pixels
inner, every weight branch-free (exp by denoise_common.exp2_neg), so LLVM vectorises the pixel loop:
104 -> 71 ms single-threaded on the bench frame. Per tap a float32 pass computes the weights
(8 vector lanes), a float64 pass adds them up (4 lanes); the lane state sits in flat arrays of
constant channel stride, so LLVM needs run-time overlap checks only against the planes it reads:
as 2D rows of run-time stride it counted more than it allows and did not vectorise the tap loop
(the form of the last session, float32 sums with a per-lane range clamp, ran 50 ms that way).
51 -> 41 ms, within 4e-6 of that form.
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit, prange

from ..buffers import TILE, Classification
from ..config import SSSRConfig
from .denoise_common import (FMA_ONLY, LANES, LOG2E, SAMPLE_SCALE, band_tile_span, check_tiles, copy_rows, exp2_neg,
                             f16_value, f32c, lobe_scale, luminance, next_tile_run)
from ..kernels.schedule import balanced_order
from .temporal import history_usable

BINOMIAL5 = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
# Width of the luminance edge stop in expected errors of the accumulated value (SVGF uses 4 on a
# per-frame variance; measured here on tests/denoiser/test_denoiser_sequences.py's static sequence: 1-2 best).
BLUR_LUMINANCE_K = 1.0

# Lane state channels (offsets into the flat state arrays, uint64 as the lane index): float32, the
# centre's roughness, lobe scale, luminance, log2(e) / stop width; float64, the weighted sums r, g, b
# and the weight sum.
(_O_ROUGH, _O_LOBE, _O_LUM, _O_INV_L) = (np.uint64(c * LANES) for c in range(4))
(_O_R, _O_G, _O_B, _O_W) = (np.uint64(c * LANES) for c in range(4))


@njit(cache=True, parallel=True, error_model="numpy", fastmath=FMA_ONLY)
def _blur_kernel(rad, rough, needs, tiles, s_min, s_max, r_full, out, bands, nu, samp, use_lum, k_lum):
    h, w = rough.shape
    th = tiles.shape[0]
    touched = np.zeros(th, np.int64)
    step = s_max > s_min  # else the roughness stop is a step at s_max (smoothstep's degenerate case)
    # float32 lane math: 8 vector lanes where float64 gives 4 (module docstring)
    inv_range = np.float32(1.0 / (s_max - s_min) if step else 0.0)
    s_min32 = np.float32(s_min)
    s_max32 = np.float32(s_max)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    two = np.float32(2.0)
    three = np.float32(3.0)
    for band in prange(th):
        ty = bands[band]  # bands dealt evenly to the threads (core/kernels/schedule.py)
        y0 = ty * TILE
        y1 = min(y0 + TILE, h)
        copy_rows(rad, out, y0, y1)  # pass-through, then the denoised pixels are overwritten
        tx_lo, tx_hi = band_tile_span(tiles, ty)
        if tx_hi < 0:  # no flagged tile in this band (sky, rough surfaces): no planes
            touched[ty] = 0
            continue
        # the band's rows y0 - 2 .. y1 + 2 as contiguous planes (radiance per channel, luminance),
        # filled over the columns its taps reach: the taps then load with unit stride, which LLVM
        # vectorises; (H, W, 3) loads of stride 3 measured 3x slower. Band-sized, so the frame's
        # peak memory does not grow.
        ly0 = max(y0 - 2, 0)
        nrow = min(y1 + 2, h) - ly0
        p_r = np.empty(nrow * w, np.float32)
        p_g = np.empty(nrow * w, np.float32)
        p_b = np.empty(nrow * w, np.float32)
        p_l = np.empty(nrow * w, np.float32)
        for yy in range(nrow):
            for xx in range(max(tx_lo * TILE - 2, 0), min((tx_hi + 1) * TILE + 2, w)):
                a = rad[ly0 + yy, xx, 0]
                b = rad[ly0 + yy, xx, 1]
                c = rad[ly0 + yy, xx, 2]
                p_r[yy * w + xx] = a
                p_g[yy * w + xx] = b
                p_b[yy * w + xx] = c
                p_l[yy * w + xx] = luminance(float(a), float(b), float(c))
        # lane state of one row of LANES pixels in flat arrays, channel c of lane i at c * LANES + i:
        # a constant channel stride, so LLVM sees one pointer group per array and needs run-time
        # overlap checks only against what it reads (as 2D rows it counted too many); wts holds
        # one tap's float32 weights between the weight pass and the float64 sum pass
        st = np.empty(4 * LANES, np.float32)
        acc = np.empty(4 * LANES, np.float64)
        wts = np.empty(LANES, np.float32)
        cnt = 0
        tx = tx_lo
        while tx <= tx_hi:
            tx, te = next_tile_run(tiles, ty, tx, tx_hi)  # a run of flagged tiles
            if tx > tx_hi:
                break
            run0 = tx * TILE
            run1 = min(te * TILE, w)
            tx = te
            for y in range(y0, y1):
                for xa in range(run0, run1, LANES):
                    n = min(LANES, run1 - xa)
                    nneed = 0
                    for i in range(n):
                        nneed += needs[y, xa + i]
                    if nneed == 0:
                        continue
                    cnt += nneed
                    wc = BINOMIAL5[2] * BINOMIAL5[2]  # the centre always counts fully
                    crow = np.uint64((y - ly0) * w + xa)
                    for i in range(np.uint64(n)):
                        x = np.uint64(xa) + i
                        rc = float(rough[y, x])
                        st[_O_ROUGH + i] = rough[y, x]
                        st[_O_LOBE + i] = lobe_scale(rc, r_full)
                        lc = float(p_l[crow + i])
                        st[_O_LUM + i] = p_l[crow + i]
                        isl = 0.0  # 0: luminance stop off (2^-0 = 1)
                        if use_lum and samp[y, x] > SAMPLE_SCALE:
                            sl = k_lum * np.sqrt(f16_value(nu[y, x]) / (samp[y, x] * (1.0 / SAMPLE_SCALE))) * lc
                            isl = LOG2E / sl if sl > 1e-30 else 0.0
                        st[_O_INV_L + i] = isl
                        vr = p_r[crow + i]
                        vg = p_g[crow + i]
                        vb = p_b[crow + i]
                        acc[_O_R + i] = wc * np.float64(vr)
                        acc[_O_G + i] = wc * np.float64(vg)
                        acc[_O_B + i] = wc * np.float64(vb)
                        acc[_O_W + i] = wc
                    for j in range(-2, 3):
                        qy = y + j
                        if qy < 0 or qy >= h:
                            continue
                        for di in range(-2, 3):
                            if di == 0 and j == 0:
                                continue
                            kq = np.float32(BINOMIAL5[j + 2] * BINOMIAL5[di + 2])
                            i0 = max(0, -(xa + di))
                            i1 = min(n, w - (xa + di))
                            if i1 <= i0:
                                continue
                            # unsigned indices: Numba wraps negative signed ones, and that select
                            # hides the unit stride from LLVM's vectoriser
                            u0 = np.uint64(i0)
                            qb = np.uint64(xa + di + i0)
                            prow = np.uint64((qy - ly0) * w + xa + di + i0)
                            for jj in range(np.uint64(i1 - i0)):
                                i = u0 + jj
                                q = qb + jj
                                dr = abs(rough[qy, q] - st[_O_ROUGH + i])
                                if step:
                                    t = (dr - s_min32) * inv_range
                                    t = t if t > zero else zero  # ternaries: Numba's min/max do not vectorise
                                    t = t if t < one else one
                                    stop = one - t * t * (three - two * t)
                                else:
                                    stop = zero if dr >= s_max32 else one
                                e = abs(p_l[prow + jj] - st[_O_LUM + i]) * st[_O_INV_L + i]
                                wq = kq * st[_O_LOBE + i] * stop * exp2_neg(e)
                                wts[i] = wq if needs[qy, q] else zero
                            for jj in range(np.uint64(i1 - i0)):
                                i = u0 + jj
                                wq = np.float64(wts[i])  # np.float64: Numba's float() of a float32 stays float32
                                # float64 sums of float32 products (exact in float64): the weighted
                                # mean stays within float64 rounding of the taps' [min, max], and
                                # rounding it to float32 cannot cross a float32 bound
                                acc[_O_R + i] += wq * np.float64(p_r[prow + jj])
                                acc[_O_G + i] += wq * np.float64(p_g[prow + jj])
                                acc[_O_B + i] += wq * np.float64(p_b[prow + jj])
                                acc[_O_W + i] += wq
                    for i in range(np.uint64(n)):
                        x = np.uint64(xa) + i
                        if needs[y, x]:
                            inv = 1.0 / acc[_O_W + i]  # >= the centre's 36/256
                            out[y, x, 0] = np.float32(acc[_O_R + i] * inv)
                            out[y, x, 1] = np.float32(acc[_O_G + i] * inv)
                            out[y, x, 2] = np.float32(acc[_O_B + i] * inv)
        touched[ty] = cnt
    return touched.sum()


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
    touched = _blur_kernel(rad, f32c(frame.roughness), np.ascontiguousarray(classification.needs_denoiser, np.bool_),
                           tiles, float(cfg.blur_roughness_sigma_min),
                           float(cfg.blur_roughness_sigma_max), float(cfg.spatial_full_roughness),
                           out, balanced_order(tiles.shape[0]), nu, samp, use_lum, BLUR_LUMINANCE_K)
    return out, {"pixels": int(touched), "tiles": int(np.count_nonzero(tiles)),
                 "ms": (time.perf_counter() - t0) * 1e3}
