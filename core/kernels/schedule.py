"""How work is dealt to threads.

`parallel_for(kernel, n, *args)` runs a kernel's iterations 0 .. n - 1 as one contiguous block per
thread (numba.get_num_threads() of them), each block a call kernel(lo, hi, *args) of a kernel
compiled with nogil=True, the calling thread taking the first block. This is what a prange loop
does, without Numba's parfor machinery: that compiles the loop body a second time as a gufunc,
optimising everything it calls once more, which made a cold compile of the chain a third slower
(tools/compile_times.py) for the same machine code.

SSSR's work is not spread evenly over the screen (sky at the top, floor at the bottom; rays near
the horizon march further), so contiguous blocks of the screen would give one thread most of it.
Iterating in `balanced_order` instead deals chunks round-robin, so every thread gets a share of each
part of the screen while neighbouring work (a chunk of rays of one tile, a band of tiles) stays
together for the caches.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _workers() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max(1, numba.config.NUMBA_NUM_THREADS - 1), thread_name_prefix="sssr-kernel")
        return _pool


def parallel_for(kernel, n: int, *args) -> list:
    """kernel(lo, hi, *args) over [0, n) in one contiguous block per thread (see the module doc);
    returns the blocks' results in block order. kernel must release the GIL (nogil=True)."""
    threads = max(1, min(numba.get_num_threads(), n))
    if threads == 1:
        return [kernel(0, n, *args)]
    cuts = [n * t // threads for t in range(threads + 1)]
    futures = [_workers().submit(kernel, cuts[t], cuts[t + 1], *args) for t in range(1, threads)]
    first = kernel(cuts[0], cuts[1], *args)
    return [first] + [f.result() for f in futures]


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
    for kernels that hand each thread its block explicitly (one parallel_for iteration per block)."""
    threads = numba.get_num_threads() if threads is None else threads
    if threads <= 1 or n <= chunk:
        return np.array([0, n], np.int64)
    n_chunks = (n + chunk - 1) // chunk
    sizes = np.array([len(range(t, n_chunks, threads)) * chunk for t in range(threads)], np.int64)
    last = (n_chunks - 1) % threads          # the block holding the (possibly short) last chunk
    sizes[last] -= n_chunks * chunk - n
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
