"""8x8 tiles in kernels: runs of flagged tiles of a tile row, band pass-through, argument checks."""
from __future__ import annotations

import numpy as np

from ..buffers import TILE
from .jit import inlined

@inlined()
def copy_rows(src, dst, y0, y1):
    """dst[y0:y1] = src[y0:y1] for (H, W, 3) images: a band's pass-through before its
    denoised pixels are overwritten."""
    for y in range(y0, y1):
        for x in range(src.shape[1]):
            dst[y, x, 0] = src[y, x, 0]
            dst[y, x, 1] = src[y, x, 1]
            dst[y, x, 2] = src[y, x, 2]


@inlined()
def band_tile_span(tiles, ty):
    """(first, last) flagged tile of tile row ty; last = -1 when none is flagged."""
    lo = tiles.shape[1]
    hi = -1
    for tx in range(tiles.shape[1]):
        if tiles[ty, tx]:
            lo = min(lo, tx)
            hi = tx
    return lo, hi


@inlined()
def next_tile_run(tiles, ty, tx, tx_hi):
    """(start, end) of the first run of flagged tiles of row ty at or after tx, end exclusive;
    start > tx_hi when there is none up to tx_hi."""
    while tx <= tx_hi and not tiles[ty, tx]:
        tx += 1
    te = tx
    while te <= tx_hi and tiles[ty, te]:
        te += 1
    return tx, te


def tiles_shape(h: int, w: int) -> tuple[int, int]:
    return (h + TILE - 1) // TILE, (w + TILE - 1) // TILE


def check_tiles(tile_flags: np.ndarray, h: int, w: int) -> np.ndarray:
    want = tiles_shape(h, w)
    if tile_flags.shape != want:
        raise ValueError(f"tile_needs_denoiser has shape {tile_flags.shape}, expected {want} for {w}x{h}.")
    return np.ascontiguousarray(tile_flags, dtype=np.bool_)


def f32c(a) -> np.ndarray:
    """Contiguous float32 view/copy (no copy when it already is one)."""
    return np.ascontiguousarray(a, dtype=np.float32)

