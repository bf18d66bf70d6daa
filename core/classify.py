"""ClassifyTiles (SDK ffx_sssr_classify_tiles.h; ffx_sssr.md section 3), vectorised per pixel.

Rules per pixel: glossy = reflective & roughness < cfg.roughness_threshold (perceptual; FFX tests
alpha against 0.2, see the config doc); mirror = glossy & alpha < MIRROR_ALPHA; needs_denoiser =
glossy & ~mirror; needs_ray = glossy & (~needs_denoiser | base); variance-guided extra rays where
needs_denoiser & ~needs_ray & variance_history > threshold; require_copy = needs_denoiser & ~needs_ray;
a base pixel copies to its x^1 neighbour (spq != 4), y^1 and diagonal (spq == 1).

Deviation from the SDK (why: the SDK leaves glossy pixels with neither a ray nor a copy when the
quad's designated base pixel is sky or not glossy, e.g. along silhouettes): if the designated base
pixel is not glossy, the first pixel needing the denoiser in raster order of the quad (spq 1) or of
the base's quad row (spq 2) becomes the base. Every needs_denoiser pixel is then traced or copied.

Ray list: (row, col) tile by tile (tiles in raster order), raster order inside each 8x8 tile, so
consecutive rays touch neighbouring texels (performance.md: ray order is first-order).
tile_needs_denoiser: any pixel of the tile glossy (mirrors included), as the SDK's tile list.
"""
from __future__ import annotations

import numpy as np

from .buffers import TILE, Classification
from .config import MIRROR_ALPHA, SSSRConfig


def _pad_even(a: np.ndarray) -> np.ndarray:
    h, w = a.shape
    return np.pad(a, ((0, h & 1), (0, w & 1)), constant_values=False)


def _quads(a):
    return a[0::2, 0::2], a[0::2, 1::2], a[1::2, 0::2], a[1::2, 1::2]


def _unquads(tl, tr, bl, br):
    h2, w2 = tl.shape
    out = np.empty((2 * h2, 2 * w2), tl.dtype)
    out[0::2, 0::2], out[0::2, 1::2], out[1::2, 0::2], out[1::2, 1::2] = tl, tr, bl, br
    return out


def _base_mask(glossy_p, nd_p, spq):
    """Which pixels are the base ray of their quad (padded, even-sized arrays)."""
    if spq == 4:
        return np.ones_like(glossy_p)
    g_tl, g_tr, g_bl, g_br = _quads(glossy_p)
    n_tl, n_tr, n_bl, n_br = _quads(nd_p)
    if spq == 2:
        top_tr = ~g_tl & n_tr
        bot_bl = ~g_br & n_bl
        return _unquads(g_tl, top_tr, bot_bl, g_br)
    b_tr = ~g_tl & n_tr
    b_bl = ~g_tl & ~n_tr & n_bl
    b_br = ~g_tl & ~n_tr & ~n_bl & n_br
    return _unquads(g_tl, b_tr, b_bl, b_br)


def _xor_neighbour(a, axis_x: bool, axis_y: bool):
    """a at (y ^ axis_y, x ^ axis_x) (even-sized arrays)."""
    out = a
    if axis_x:
        out = out.reshape(out.shape[0], -1, 2)[:, :, ::-1].reshape(out.shape)
    if axis_y:
        out = out.reshape(-1, 2, out.shape[1])[:, ::-1, :].reshape(out.shape)
    return out


def tile_raster_ray_list(mask: np.ndarray) -> np.ndarray:
    """(N, 2) int32 (row, col) of True pixels, tile by tile, raster order inside a tile."""
    h, w = mask.shape
    th, tw = -(-h // TILE), -(-w // TILE)
    m = np.zeros((th * TILE, tw * TILE), np.bool_)
    m[:h, :w] = mask
    ty, tx, iy, ix = np.nonzero(m.reshape(th, TILE, tw, TILE).transpose(0, 2, 1, 3))
    out = np.empty((ty.shape[0], 2), np.int32)
    out[:, 0] = ty * TILE + iy
    out[:, 1] = tx * TILE + ix
    return out


def classify_tiles(frame, cfg: SSSRConfig, variance_history=None) -> Classification:
    h, w = frame.height, frame.width
    rough = frame.roughness.astype(np.float32)
    alpha = (rough * rough).astype(np.float32)
    glossy = frame.reflective & (rough < np.float32(cfg.roughness_threshold))
    mirror = glossy & (alpha < np.float32(MIRROR_ALPHA))
    needs_denoiser = glossy & ~mirror
    spq = int(cfg.samples_per_quad)

    g_p, nd_p = _pad_even(glossy), _pad_even(needs_denoiser)
    base_p = _base_mask(g_p, nd_p, spq)
    ray_p = g_p & (~nd_p | base_p)
    variance_rays = 0
    if cfg.variance_guided_tracing and variance_history is not None:
        var = np.asarray(variance_history, np.float32)
        if var.shape != (h, w):
            raise ValueError(f"variance_history has shape {var.shape}, expected {(h, w)}")
        extra = _pad_even(nd_p[:h, :w] & ~ray_p[:h, :w] & (np.nan_to_num(var, nan=0.0)
                                                           > np.float32(cfg.temporal_variance_threshold)))
        variance_rays = int(np.count_nonzero(extra))
        ray_p = ray_p | extra
    require_copy = nd_p & ~ray_p
    base_ray = base_p & ray_p
    copy_h = base_ray & _xor_neighbour(require_copy, True, False) if spq != 4 else np.zeros_like(ray_p)
    if spq == 1:
        copy_v = base_ray & _xor_neighbour(require_copy, False, True)
        copy_d = base_ray & _xor_neighbour(require_copy, True, True)
    else:
        copy_v = np.zeros_like(ray_p)
        copy_d = np.zeros_like(ray_p)

    needs_ray = ray_p[:h, :w]
    copy_h, copy_v, copy_d = copy_h[:h, :w], copy_v[:h, :w], copy_d[:h, :w]
    ray_list = tile_raster_ray_list(needs_ray)

    th, tw = -(-h // TILE), -(-w // TILE)
    gt = np.zeros((th * TILE, tw * TILE), np.bool_)
    gt[:h, :w] = glossy
    tile_needs_denoiser = gt.reshape(th, TILE, tw, TILE).any(axis=(1, 3))

    n_copies = int(np.count_nonzero(copy_h) + np.count_nonzero(copy_v) + np.count_nonzero(copy_d))
    stats = {
        "pixels": h * w,
        "glossy_pixels": int(np.count_nonzero(glossy)),
        "mirror_pixels": int(np.count_nonzero(mirror)),
        "denoised_pixels": int(np.count_nonzero(needs_denoiser)),
        "rays": int(ray_list.shape[0]),
        "variance_rays": variance_rays,
        "copies": n_copies,
        "samples_per_quad": spq,
        "tiles_total": int(th * tw),
        "tiles_need_denoiser": int(np.count_nonzero(tile_needs_denoiser)),
    }
    return Classification(glossy=glossy, mirror=mirror, needs_ray=needs_ray, needs_denoiser=needs_denoiser,
                          copy_h=copy_h, copy_v=copy_v, copy_d=copy_d, ray_list=ray_list,
                          tile_needs_denoiser=tile_needs_denoiser, alpha=alpha, variance_rays=variance_rays,
                          stats=stats)
