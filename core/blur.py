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

The centre has weight 36/256, so the weight sum never vanishes; float64 accumulation rounded once
to float32 keeps the result within [min, max] of the contributing taps.
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit, prange

from .buffers import TILE, Classification
from .config import SSSRConfig
from .denoise_common import (SAMPLE_SCALE, check_tiles, copy_rows, exp_neg, f16_value, f32c, lobe_scale, luminance,
                             smoothstep)
from .schedule import balanced_order

BINOMIAL5 = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
# Width of the luminance edge stop in expected errors of the accumulated value (SVGF uses 4 on a
# per-frame variance; measured here on tests/test_denoiser_sequences.py's static sequence: 1-2 best).
BLUR_LUMINANCE_K = 1.0


@njit(cache=True, parallel=True, error_model="numpy")
def _blur_kernel(rad, rough, needs, tiles, kern, s_min, s_max, r_full, out, bands, nu, samp, use_lum, k_lum):
    h, w = rough.shape
    th, tw = tiles.shape
    touched = np.zeros(th, np.int64)
    for band in prange(th):
        ty = bands[band]  # bands dealt evenly to the threads (core/schedule.py)
        y0 = ty * TILE
        y1 = min(y0 + TILE, h)
        copy_rows(rad, out, y0, y1)  # pass-through, then the denoised pixels are overwritten
        # the band's luminance (rows y0 - 2 .. y1 + 2), once per pixel instead of once per tap; a
        # band-sized buffer, so the frame's peak memory does not grow
        ly0 = max(y0 - 2, 0)
        band_used = False  # bands without a flagged tile (sky, rough surfaces) need none
        for tx in range(tw):
            band_used = band_used or tiles[ty, tx]
        lum = np.empty((min(y1 + 2, h) - ly0, w) if use_lum and band_used else (1, 1))
        if use_lum and band_used:
            for yy in range(ly0, min(y1 + 2, h)):
                for xx in range(w):
                    lum[yy - ly0, xx] = luminance(float(rad[yy, xx, 0]), float(rad[yy, xx, 1]),
                                                  float(rad[yy, xx, 2]))
        cnt = 0
        for tx in range(tw):
            if not tiles[ty, tx]:
                continue
            x0 = tx * TILE
            x1 = min(x0 + TILE, w)
            for y in range(y0, y1):
                for x in range(x0, x1):
                    if not needs[y, x]:
                        continue
                    cnt += 1
                    rc = float(rough[y, x])
                    lobe = lobe_scale(rc, r_full)
                    lc = lum[y - ly0, x] if use_lum else 0.0
                    lum_stop = False
                    inv_sl = 0.0
                    if use_lum and samp[y, x] > SAMPLE_SCALE:
                        sl = k_lum * np.sqrt(f16_value(nu[y, x]) / (samp[y, x] * (1.0 / SAMPLE_SCALE))) * lc
                        if sl > 1e-30:
                            lum_stop = True
                            inv_sl = 1.0 / sl
                    ar = 0.0
                    ag = 0.0
                    ab = 0.0
                    ws = 0.0
                    for j in range(-2, 3):
                        qy = y + j
                        if qy < 0 or qy >= h:
                            continue
                        ky = BINOMIAL5[j + 2]  # the module constant: LLVM unrolls the 5x5 loops
                        for i in range(-2, 3):
                            qx = x + i
                            if qx < 0 or qx >= w or not needs[qy, qx]:
                                continue
                            if i == 0 and j == 0:
                                wq = ky * BINOMIAL5[2]  # the centre always counts fully
                            else:
                                dr = abs(float(rough[qy, qx]) - rc)
                                if dr >= s_max and s_max > s_min:
                                    continue
                                wq = lobe * ky * BINOMIAL5[i + 2]
                                if dr > s_min:
                                    wq *= 1.0 - smoothstep(s_min, s_max, dr)
                                if lum_stop:
                                    wq *= exp_neg(abs(lum[qy - ly0, qx] - lc) * inv_sl)
                            if wq <= 0.0:
                                continue
                            ar += wq * rad[qy, qx, 0]
                            ag += wq * rad[qy, qx, 1]
                            ab += wq * rad[qy, qx, 2]
                            ws += wq
                    if ws > 1e-9:
                        inv = 1.0 / ws
                        out[y, x, 0] = np.float32(ar * inv)
                        out[y, x, 1] = np.float32(ag * inv)
                        out[y, x, 2] = np.float32(ab * inv)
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
    use_lum = history is not None and tuple(history.depth.shape) == (h, w)
    if use_lum:
        nu, samp = history.noise.view(np.uint16), history.sample_count
    else:
        nu, samp = np.zeros((1, 1), np.uint16), np.zeros((1, 1), np.uint16)
    touched = _blur_kernel(rad, f32c(frame.roughness), np.ascontiguousarray(classification.needs_denoiser, np.bool_),
                           tiles, BINOMIAL5, float(cfg.blur_roughness_sigma_min),
                           float(cfg.blur_roughness_sigma_max), float(cfg.spatial_full_roughness),
                           out, balanced_order(tiles.shape[0]), nu, samp, use_lum, BLUR_LUMINANCE_K)
    return out, {"pixels": int(touched), "tiles": int(np.count_nonzero(tiles)),
                 "ms": (time.perf_counter() - t0) * 1e3}
