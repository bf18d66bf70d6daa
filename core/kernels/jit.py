"""The kinds of compiled function in the core, and the options each is compiled with.

- `@kernel()`: an entry point Python calls with a block of iterations, kernel(lo, hi, ...), from
  kernels/schedule.parallel_for's threads: it releases the GIL (nogil) so the blocks run at once.
- `@njit(cache=True, ...)` stays on the few other functions Python calls (they need Numba's Python
  wrapper, as kernels do).
- `@helper()`: a function only other compiled functions call. Without the Python and C wrappers
  Numba generates for every function it compiles, a cold compile of the whole chain takes about a
  sixth less time (tools/compile_times.py).
- `@streaming()`: a memory-bound pass over whole arrays that a frame calls several times (the GPU
  transfers' packing and copies, unpacking the flags): compiled with Numba's
  parallel=True, its prange loop over fixed chunks runs on Numba's own thread pool, which starts a
  call in about 4 us, where parallel_for's Python hand-off costs about 20-40 us per thread (on 16
  threads, a few hundred microseconds a call; 25 such calls a frame added ~10 ms at 1080p). The
  loops are a few lines, so the parfor's second compile costs about a second once (cached).
- `@inlined()`: a small helper LLVM must inline into its caller (forceinline): a lane loop
  vectorises only with its callees inlined, and stack scratch (kernels/lanes.py) stays unaliased
  only in the function that allocated it. LLVM does the inlining; Numba's own IR-level inlining
  would type the callee again at every call site.

Every one caches (cache=True: core/kernel_cache.py says where) and uses error_model="numpy":
division by zero gives Inf or NaN, which the kernels guard, instead of raising.
"""
from __future__ import annotations

import contextlib

from .. import kernel_cache

kernel_cache.configure()  # before any kernel is defined: Numba fixes a kernel's cache folder then

from numba import njit  # noqa: E402
from numba.core import cpu, options  # noqa: E402

# Numba has the flag (its parfor gufuncs set it) but no jit option for it: `noalias=True` marks
# every pointer argument of the compiled function noalias, as a prange body gets
if not hasattr(cpu.CPUTargetOptions, "noalias"):
    cpu.CPUTargetOptions.noalias = options._mapping("noalias")

_OPTIONS = dict(cache=True, error_model="numpy", no_cpython_wrapper=True, no_cfunc_wrapper=True)


def kernel(**options):
    """Decorator: a block kernel for parallel_for (see the module doc)."""
    return njit(cache=True, error_model="numpy", nogil=True, noalias=True, **options)


def streaming(**options):
    """Decorator: a parallel=True pass over whole arrays, prange over chunks (see the module doc)."""
    return njit(cache=True, error_model="numpy", nogil=True, parallel=True, **options)


def helper(**options):
    """Decorator: compiled for calls from other compiled functions only (see the module doc)."""
    return njit(**_OPTIONS, **options)


def inlined(**options):
    """Decorator: a helper LLVM always inlines into its caller."""
    return njit(**_OPTIONS, forceinline=True, **options)


@contextlib.contextmanager
def compile_progress(report):
    """While active, report(k, name) is called as Numba starts compiling the k-th function that
    Python called (a kernel; the helpers it compiles on the way are not counted). Only real
    compiles are reported: a kernel loaded from the cache fires no event."""
    from numba.core import event

    class _Listener(event.Listener):
        def __init__(self):
            self.depth = 0
            self.count = 0

        def on_start(self, ev):
            if self.depth == 0:  # nested compiles run in the same thread under Numba's compiler lock
                self.count += 1
                fn = ev.data["dispatcher"].py_func
                report(self.count, f"{fn.__module__.rsplit('.', 1)[-1]} {fn.__name__.strip('_')}")
            self.depth += 1

        def on_end(self, ev):
            self.depth -= 1

    listener = _Listener()
    event.register("numba:compile", listener)
    try:
        yield listener
    finally:
        event.unregister("numba:compile", listener)
