"""Spatial resolve of the reflection denoiser (DN1.0 ResolveSpatial; first stage of the 2020 chain).

Per needs_denoiser pixel of a flagged tile: the centre (weight 1) plus the 15 Halton(2,3) offsets in
7x7, mirrored on each axis by the pixel's position in its 2x2 quad (DN1.0: offset * (2*(x&1)-1)), so
the four pixels of a quad, which share one ray at 1 sample per quad, gather different neighbours.

    w(q) = pow(max(n_c . n_q, 0), spatial_normal_sigma) * exp(-0.5 * (|d_c - d_q| / d_c / spatial_depth_sigma)^2)

d is view depth: the relative difference makes the depth sigma scale-free (DN1.0 used raw device
depth, which depends on the clip range). Neighbours must be glossy (they hold a traced or copied
value, mirrors included); everything that is not a denoised pixel is passed through. The ray
length is passed through, as in DN1.0 (hit reprojection wants the pixel's own hit distance).

The result is sum(w c) / sum(w); the centre makes sum(w) >= 1, and a sum below 1e-6 (only possible
for non-finite weights) falls back to the centre. w = pow(n.n', sigma) (by squaring for an integer
sigma) x exp(-0.5 rel^2) (table, denoise_common.exp_neg). Neighbour weights are scaled by
min(1, (r / spatial_full_roughness)^2) (see the field): below that roughness the reflection lobe
covers fewer pixels than the 7x7 footprint, and DN1.0's fixed kernel blurs shiny reflections.
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit, prange

from .buffers import TILE, Classification
from .config import SSSRConfig
from .denoise_common import (HALTON_OFFSETS, check_tiles, copy_rows, exp_neg, f32c, lobe_scale, neighbour_scale,
                             normal_pow, sigma_as_int)
from .schedule import balanced_order


@njit(cache=True, parallel=True)
def _spatial_kernel(rad, depth, normal, rough, glossy, needs, tiles, offsets, nsig, nsig_int, inv_dsig, r_full, nscale,
                    use_nscale, out, bands):
    h, w = depth.shape
    th, tw = tiles.shape
    touched = np.zeros(th, np.int64)
    n_off = offsets.shape[0]
    for band in prange(th):
        ty = bands[band]  # bands dealt evenly to the threads (core/schedule.py)
        y0 = ty * TILE
        y1 = min(y0 + TILE, h)
        copy_rows(rad, out, y0, y1)  # pass-through, then the denoised pixels are overwritten
        cnt = 0
        for tx in range(tw):
            if not tiles[ty, tx]:
                continue
            x0 = tx * TILE
            x1 = min(x0 + TILE, w)
            for y in range(y0, y1):
                sy = 2 * (y & 1) - 1
                for x in range(x0, x1):
                    if not needs[y, x]:
                        continue
                    cnt += 1
                    sx = 2 * (x & 1) - 1
                    dc = depth[y, x]
                    nx = normal[y, x, 0]
                    ny = normal[y, x, 1]
                    nz = normal[y, x, 2]
                    ar = float(rad[y, x, 0])
                    ag = float(rad[y, x, 1])
                    ab = float(rad[y, x, 2])
                    ws = 1.0
                    inv_dc = 1.0 / dc if dc > 1e-30 else 0.0
                    lobe = lobe_scale(float(rough[y, x]), r_full)
                    if use_nscale:
                        lobe *= nscale[y, x]
                    for k in range(n_off):
                        qx = x + sx * offsets[k, 0]
                        qy = y + sy * offsets[k, 1]
                        if qx < 0 or qy < 0 or qx >= w or qy >= h or not glossy[qy, qx]:
                            continue
                        nd = nx * normal[qy, qx, 0] + ny * normal[qy, qx, 1] + nz * normal[qy, qx, 2]
                        if nd <= 0.0:
                            continue
                        rel = abs(float(dc) - float(depth[qy, qx])) * inv_dc * inv_dsig
                        # pow by squaring for an integer sigma (the default 64: 6 multiplies,
                        # cheaper than the log it replaces)
                        wq = lobe * normal_pow(float(nd), nsig, nsig_int) * exp_neg(0.5 * rel * rel)
                        if wq <= 0.0:
                            continue
                        ar += wq * rad[qy, qx, 0]
                        ag += wq * rad[qy, qx, 1]
                        ab += wq * rad[qy, qx, 2]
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
    through, the same array), stats). With `history` (last frame's TemporalHistory) neighbour
    weights shrink to max(0.1, 1/n) of the pixel's sample count (DN1.2-style: once the history has
    converged, the spatial filter's bias would dominate its noise reduction)."""
    t0 = time.perf_counter()
    h, w = frame.depth.shape
    rad = f32c(radiance)
    if rad.shape != (h, w, 3):
        raise ValueError(f"radiance has shape {rad.shape}, expected {(h, w, 3)}.")
    if out is None:
        out = np.empty_like(rad)
    tiles = check_tiles(classification.tile_needs_denoiser, h, w)
    nscale, use_nscale = neighbour_scale(history, h, w)
    touched = _spatial_kernel(rad, f32c(frame.depth), f32c(frame.normal), f32c(frame.roughness),
                              np.ascontiguousarray(classification.glossy, dtype=np.bool_),
                              np.ascontiguousarray(classification.needs_denoiser, dtype=np.bool_),
                              tiles, HALTON_OFFSETS, float(cfg.spatial_normal_sigma),
                              sigma_as_int(cfg.spatial_normal_sigma),
                              1.0 / float(cfg.spatial_depth_sigma), float(cfg.spatial_full_roughness),
                              nscale, use_nscale, out, balanced_order(tiles.shape[0]))
    stats = {"pixels": int(touched), "tiles": int(np.count_nonzero(tiles)),
             "ms": (time.perf_counter() - t0) * 1e3}
    return out, ray_length, stats
