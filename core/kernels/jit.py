"""The kinds of compiled function in the core, and the options each is compiled with.

- `@kernel()`: an entry point Python calls with a block of iterations, kernel(lo, hi, ...), from
  kernels/schedule.parallel_for's threads: it releases the GIL (nogil) so the blocks run at once.
- `@njit(cache=True, ...)` stays on the few other functions Python calls (they need Numba's Python
  wrapper, as kernels do).
- `@helper()`: a function only other compiled functions call. Without the Python and C wrappers
  Numba generates for every function it compiles, a cold compile of the whole chain takes about a
  sixth less time (tools/compile_times.py).
- `@inlined()`: a small helper LLVM must inline into its caller (forceinline): a lane loop
  vectorises only with its callees inlined, and stack scratch (kernels/lanes.py) stays unaliased
  only in the function that allocated it. LLVM does the inlining; Numba's own IR-level inlining
  would type the callee again at every call site.

Every one caches (cache=True: core/kernel_cache.py says where) and uses error_model="numpy":
division by zero gives Inf or NaN, which the kernels guard, instead of raising.
"""
from __future__ import annotations

from numba import njit
from numba.core import cpu, options

# Numba has the flag (its parfor gufuncs set it) but no jit option for it: `noalias=True` marks
# every pointer argument of the compiled function noalias, as a prange body gets
if not hasattr(cpu.CPUTargetOptions, "noalias"):
    cpu.CPUTargetOptions.noalias = options._mapping("noalias")

_OPTIONS = dict(cache=True, error_model="numpy", no_cpython_wrapper=True, no_cfunc_wrapper=True)


def kernel(**options):
    """Decorator: a block kernel for parallel_for (see the module doc)."""
    return njit(cache=True, error_model="numpy", nogil=True, noalias=True, **options)


def helper(**options):
    """Decorator: compiled for calls from other compiled functions only (see the module doc)."""
    return njit(**_OPTIONS, **options)


def inlined(**options):
    """Decorator: a helper LLVM always inlines into its caller."""
    return njit(**_OPTIONS, forceinline=True, **options)
