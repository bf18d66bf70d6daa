"""Edge-aware 5x5 blur of the reflection denoiser (DN1.0 Blur; last stage of the 2020 chain).

Separable binomial weights (1, 4, 6, 4, 1)/16 per axis times a roughness-only edge stop
    1 - smoothstep(blur_roughness_sigma_min, blur_roughness_sigma_max, |r_c - r_q|)
on perceptual roughness (frame.roughness, the unit every roughness setting in core/config.py uses;
DN1.0 applies the same sigmas to GGX alpha, which is a looser stop for r > 0.5 and a stricter one
below). Only needs_denoiser pixels of flagged tiles are written; neighbours must be glossy and not
mirrors (needs_denoiser). Neighbour weights are also scaled by min(1, (r / spatial_full_roughness)^2),
as in core/spatial.py (not in DN1.0: its fixed 5x5 blurs shiny reflections).

With `history` (this frame's new TemporalHistory, whose radiance is the blur's input) neighbours
also get a radiance edge stop, SVGF's luminance weight guided by the temporal noise estimate:
    exp(-|L_q - L_c| / (BLUR_LUMINANCE_K * sqrt(nu_c / n_c) * L_c))
with nu and n the history's noise estimate and sample count (core/temporal.py step 7): sqrt(nu/n)
L_c is the expected error of the accumulated value, so the blur removes what is left of the noise
without flattening detail the history has resolved. For n <= 1 (no temporal estimate yet) the stop
is off: DN1.0's blur. This replaced a max(0.1, 1/n) shrink of all neighbour weights.

The centre has weight 36/256, so the weight sum never vanishes. Weights and sums are float32; the
sums' rounding could step a few ulps past the taps' values, so each lane also tracks [min, max] of
its contributing taps (weight > 0) and the result is clamped to it: the output stays within the
range of what it averages, exactly.

Layout (the traversal-lane pattern of core/intersect.py): per band, the radiance and luminance of its
rows +-2 are copied into contiguous per-channel planes; each row of a run of flagged tiles is done
in chunks of LANES pixels with the 24 taps outer and the pixels inner, every weight branch-free
(exp by denoise_common.exp_neg_poly), so LLVM vectorises the pixel loop: 104 -> 71 ms
single-threaded on the bench frame, same results within the weights' 5e-6. In float32 (8 lanes
instead of 4) with the range clamp, 70 -> 50 ms, within 4e-6 of the float64 form. The lane state
is one 2D array per kind (centre, sums, range): as 14 separate arrays LLVM needed more run-time
overlap checks than it allows and did not vectorise at all (181 ms).
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit, prange

from .buffers import TILE, Classification
from .config import SSSRConfig
from .denoise_common import (LANES, SAMPLE_SCALE, check_tiles, copy_rows, exp_neg_poly, f16_value, f32c, lobe_scale,
                             luminance)
from .schedule import balanced_order
from .temporal import history_usable

BINOMIAL5 = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
# Width of the luminance edge stop in expected errors of the accumulated value (SVGF uses 4 on a
# per-frame variance; measured here on tests/test_denoiser_sequences.py's static sequence: 1-2 best).
BLUR_LUMINANCE_K = 1.0


@njit(cache=True, parallel=True, error_model="numpy")
def _blur_kernel(rad, rough, needs, tiles, s_min, s_max, r_full, out, bands, nu, samp, use_lum, k_lum):
    h, w = rough.shape
    th, tw = tiles.shape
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
        ty = bands[band]  # bands dealt evenly to the threads (core/schedule.py)
        y0 = ty * TILE
        y1 = min(y0 + TILE, h)
        copy_rows(rad, out, y0, y1)  # pass-through, then the denoised pixels are overwritten
        band_used = False  # bands without a flagged tile (sky, rough surfaces) need no planes
        for tx in range(tw):
            band_used = band_used or tiles[ty, tx]
        if not band_used:
            touched[ty] = 0
            continue
        # the band's rows y0 - 2 .. y1 + 2 as contiguous planes (radiance per channel, luminance):
        # the taps then load with unit stride, which LLVM vectorises; (H, W, 3) loads of stride 3
        # measured 3x slower. Band-sized, so the frame's peak memory does not grow.
        ly0 = max(y0 - 2, 0)
        nrow = min(y1 + 2, h) - ly0
        p_r = np.empty(nrow * w, np.float32)
        p_g = np.empty(nrow * w, np.float32)
        p_b = np.empty(nrow * w, np.float32)
        p_l = np.empty(nrow * w, np.float32)
        for yy in range(nrow):
            for xx in range(w):
                a = rad[ly0 + yy, xx, 0]
                b = rad[ly0 + yy, xx, 1]
                c = rad[ly0 + yy, xx, 2]
                p_r[yy * w + xx] = a
                p_g[yy * w + xx] = b
                p_b[yy * w + xx] = c
                p_l[yy * w + xx] = luminance(float(a), float(b), float(c))
        # lane state of one row of LANES pixels, one 2D array per kind: LLVM then needs few
        # run-time overlap checks between them (beyond 8 it does not vectorise)
        cen = np.empty((4, LANES), np.float32)  # centre roughness, lobe scale, luminance, 1 / stop width
        acc = np.empty((4, LANES), np.float32)  # weighted sums r, g, b and the weight sum
        rng = np.empty((6, LANES), np.float32)  # range of the contributing taps: the clamp below
        cnt = 0
        tx = 0
        while tx < tw:
            if not tiles[ty, tx]:
                tx += 1
                continue
            te = tx  # a run of flagged tiles
            while te < tw and tiles[ty, te]:
                te += 1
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
                    wc = np.float32(BINOMIAL5[2] * BINOMIAL5[2])  # the centre always counts fully
                    crow = np.uint64((y - ly0) * w + xa)
                    for i in range(np.uint64(n)):
                        x = np.uint64(xa) + i
                        rc = float(rough[y, x])
                        cen[0, i] = rough[y, x]
                        cen[1, i] = lobe_scale(rc, r_full)
                        lc = float(p_l[crow + i])
                        cen[2, i] = p_l[crow + i]
                        isl = 0.0  # 0: luminance stop off (exp(-0) = 1)
                        if use_lum and samp[y, x] > SAMPLE_SCALE:
                            sl = k_lum * np.sqrt(f16_value(nu[y, x]) / (samp[y, x] * (1.0 / SAMPLE_SCALE))) * lc
                            isl = 1.0 / sl if sl > 1e-30 else 0.0
                        cen[3, i] = isl
                        acc[0, i] = wc * p_r[crow + i]
                        acc[1, i] = wc * p_g[crow + i]
                        acc[2, i] = wc * p_b[crow + i]
                        acc[3, i] = wc
                        rng[0, i] = rng[3, i] = p_r[crow + i]
                        rng[1, i] = rng[4, i] = p_g[crow + i]
                        rng[2, i] = rng[5, i] = p_b[crow + i]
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
                                dr = abs(rough[qy, q] - cen[0, i])
                                if step:
                                    t = (dr - s_min32) * inv_range
                                    t = t if t > zero else zero  # ternaries: Numba's min/max do not vectorise
                                    t = t if t < one else one
                                    stop = one - t * t * (three - two * t)
                                else:
                                    stop = zero if dr >= s_max32 else one
                                e = abs(p_l[prow + jj] - cen[2, i]) * cen[3, i]
                                wq = kq * cen[1, i] * stop * exp_neg_poly(e) if needs[qy, q] else zero
                                vr = p_r[prow + jj]
                                vg = p_g[prow + jj]
                                vb = p_b[prow + jj]
                                acc[0, i] += wq * vr
                                acc[1, i] += wq * vg
                                acc[2, i] += wq * vb
                                acc[3, i] += wq
                                # selects of loaded values (a load inside a branch, or `and`,
                                # stops LLVM's vectoriser): the taps' range for the clamp below
                                take = wq > zero
                                l0 = rng[0, i]
                                l1 = rng[1, i]
                                l2 = rng[2, i]
                                h0 = rng[3, i]
                                h1 = rng[4, i]
                                h2 = rng[5, i]
                                m = vr if take else l0
                                rng[0, i] = m if m < l0 else l0
                                m = vg if take else l1
                                rng[1, i] = m if m < l1 else l1
                                m = vb if take else l2
                                rng[2, i] = m if m < l2 else l2
                                m = vr if take else h0
                                rng[3, i] = m if m > h0 else h0
                                m = vg if take else h1
                                rng[4, i] = m if m > h1 else h1
                                m = vb if take else h2
                                rng[5, i] = m if m > h2 else h2
                    for i in range(n):
                        x = xa + i
                        if needs[y, x]:
                            inv = 1.0 / float(acc[3, i])  # >= the centre's 36/256
                            # float32 sums can round a few ulps past the taps' range: clamp
                            out[y, x, 0] = np.float32(min(max(float(acc[0, i]) * inv, float(rng[0, i])), float(rng[3, i])))
                            out[y, x, 1] = np.float32(min(max(float(acc[1, i]) * inv, float(rng[1, i])), float(rng[4, i])))
                            out[y, x, 2] = np.float32(min(max(float(acc[2, i]) * inv, float(rng[2, i])), float(rng[5, i])))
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
