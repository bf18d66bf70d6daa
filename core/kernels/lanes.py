"""Lanes: the SIMD pattern of the denoiser and traversal kernels, and the stack scratch it needs.

A lane loop processes a chunk of LANES pixels (or rays) with every step computed for every lane and
selected, not branched, so LLVM vectorises it. Its state lives in flat arrays of constant channel
stride, channel c of lane i at c * LANES + i, and, where the loop gathers (loads at data-dependent
indices), on the stack of the calling kernel (stack_f64, stack_f32), where nothing can alias it.
"""
from __future__ import annotations

from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

# ---- lane (SIMD) helpers ------------------------------------------------------------------------
# core/denoiser/spatial.py and core/denoiser/blur.py process a row of a run of flagged tiles in chunks of LANES
# pixels: taps outer, pixels inner, every weight branch-free so LLVM vectorises the pixel loop (the
# pattern of core/passes/intersect.py's traversal lanes). 128 rather than 64: fewer loop entries per tap,
# 3-5 % faster on the bench frame; the lane state stays in L1 (about 10 KB).
LANES = 128


def _stack_signature(n, dtype):
    """Signature and code of an n-element stack array of dtype (stack_f64, stack_f32)."""
    if not isinstance(n, types.IntegerLiteral):
        return None
    size = n.literal_value  # the typed constant, not the argument: in a parfor body the argument
    # is a variable loaded after the entry block, where the allocation must be

    def codegen(context, builder, signature, args):
        return cgutils.alloca_once(builder, context.get_value_type(dtype),
                                   size=context.get_constant(types.intp, size))
    return types.CPointer(dtype)(n), codegen


@intrinsic
def stack_f64(typingctx, n):
    """Pointer to n float64 on the stack of the calling kernel (allocated once, in its entry block;
    wrap with numba.carray). Why: a lane loop that gathers (loads at data-dependent indices) and
    stores into a heap scratch array is not vectorised, because LLVM cannot bound the gathers to
    prove the stores do not overwrite them ("cannot identify array bounds"); and a lane loop that
    stores several heap arrays while reading several others needs more run-time overlap checks than
    LLVM allows. A stack array that never escapes cannot alias anything else, so no check is needed.
    n must be a compile-time constant (a static allocation, enforced: a run-time size does not
    type); keep it to a few tens of KB, within a worker thread's stack."""
    return _stack_signature(n, types.float64)


@intrinsic
def stack_f32(typingctx, n):
    """stack_f64 for n float32."""
    return _stack_signature(n, types.float32)

