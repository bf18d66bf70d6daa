"""How work is dealt to Numba's threads.

prange hands each thread one contiguous block of the iteration space, but SSSR's work is not spread
evenly over the screen (sky at the top, floor at the bottom; rays near the horizon march further).
Iterating in `balanced_order` instead deals chunks round-robin, so every thread gets a share of each
part of the screen while neighbouring work (a chunk of rays of one tile, a band of tiles) stays
together for the caches.
"""
from __future__ import annotations

import numba
import numpy as np


def balanced_order(n: int, threads: int | None = None, chunk: int = 1) -> np.ndarray:
    """Permutation of range(n): chunks of `chunk` items dealt round-robin to `threads` blocks."""
    threads = numba.get_num_threads() if threads is None else threads
    if threads <= 1 or n <= chunk:
        return np.arange(n, dtype=np.int64)
    chunks = np.arange((n + chunk - 1) // chunk, dtype=np.int64)
    dealt = np.concatenate([chunks[t::threads] for t in range(threads)])
    idx = (dealt[:, None] * chunk + np.arange(chunk, dtype=np.int64)[None, :]).ravel()
    return idx[idx < n]


def balanced_block_starts(n: int, threads: int | None = None, chunk: int = 1) -> np.ndarray:
    """(threads + 1,) int64 start of each thread's block within `balanced_order(n, threads, chunk)`,
    for kernels that hand each thread its block explicitly (one prange iteration per block)."""
    threads = numba.get_num_threads() if threads is None else threads
    if threads <= 1 or n <= chunk:
        return np.array([0, n], np.int64)
    n_chunks = (n + chunk - 1) // chunk
    sizes = np.array([len(range(t, n_chunks, threads)) * chunk for t in range(threads)], np.int64)
    last = (n_chunks - 1) % threads          # the block holding the (possibly short) last chunk
    sizes[last] -= n_chunks * chunk - n
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
