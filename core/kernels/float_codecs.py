"""Bit-level number codecs for Numba kernels: IEEE bit patterns, float16 and bfloat16.

Numba has no float16 on the CPU, so compact history channels are stored as integers: variance and
noise as float16 arrays whose bits the kernels read and write through uint16 views (f16_bits,
f16_value32), depth as bfloat16 (the top 16 bits of a float32: its 8 exponent bits and 7 mantissa
bits, so float32's range in 2 bytes; relative rounding <= 2^-8, 0.4 %, against the ~10 % depth
difference the temporal disocclusion test tolerates). Every codec is branch-free (both cases
computed, one selected), so lane loops that call it vectorise.
"""
from __future__ import annotations

import numpy as np
from numba import types
from numba.extending import intrinsic

from .jit import inlined, kernel
from .schedule import parallel_for

_F32_F16_SUB = np.float32(2.0 ** -24)  # float16's subnormal step


@intrinsic
def f64_bits(typingctx, v):
    """The IEEE bit pattern of a float64 as an int64 (a register move; Numba has no scalar view)."""
    if not isinstance(v, types.Float) or v.bitwidth != 64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.int64))
    return types.int64(types.float64), codegen


@intrinsic
def f32_bits(typingctx, v):
    """The IEEE bit pattern of a float32 as an int32 (a register move, so lane loops vectorise)."""
    if not isinstance(v, types.Float) or v.bitwidth != 32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.int32))
    return types.int32(types.float32), codegen


@intrinsic
def f32_from_bits(typingctx, b):
    """The float32 whose IEEE bit pattern is the int32 b (f32_bits' inverse)."""
    if not isinstance(b, types.Integer) or b.bitwidth != 32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float32))
    return types.float32(types.int32), codegen


@inlined()
def f16_code(v):
    """float16 bit pattern of v >= 0 as an int64, rounded to nearest (halfway up); clamped to
    [0, 65504]; NaN -> 0. Without branches (every case is computed, then selected), so loops
    calling it vectorise. Normal results come from v's float64 bits: the top 10 of its 52 mantissa
    bits, rounded, carry into the exponent by the integer add (no frexp call)."""
    normal = ((f64_bits(v) + (1 << 41)) >> 42) - ((1023 - 15) << 10)  # half of the 42 dropped bits' unit
    small = v if v < 6.103515625e-05 else 0.0  # subnormal: multiples of 2^-24 (NaN -> 0.0)
    code = normal if v >= 6.103515625e-05 else int(small * 16777216.0 + 0.5)
    code = 0x7BFF if v >= 65504.0 else code
    return code if v > 0.0 else 0


@inlined()
def f16_bits(v):
    """f16_code(v) as the uint16 a float16 array's uint16 view stores."""
    return np.uint16(f16_code(v))


@inlined()
def f16_value32(b):
    """Value of a float16 bit pattern as float32 (finite patterns as f16_bits writes them; the sign
    bit is ignored; every float16 is exact in float32). Normal patterns by moving the exponent and
    mantissa into a float32's bits (a shift, an add and a bitcast), subnormal ones as
    mantissa * 2^-24; both computed and one selected, so lane loops that gather float16 channels
    vectorise."""
    x = np.int32(b) & np.int32(0x7FFF)
    nrm = f32_from_bits(np.int32((x << 13) + ((127 - 15) << 23)))
    sub = np.float32(x & np.int32(0x3FF)) * _F32_F16_SUB
    return nrm if x >= np.int32(0x400) else sub


@inlined()
def f16_value(b):
    """f16_value32(b) as float64 (exact)."""
    return np.float64(f16_value32(b))


@inlined()
def bf16_bits(b):
    """bfloat16 bits (uint16) of a float32 given by its uint32 bit pattern b, rounded to nearest even
    (Inf and NaN patterns are truncated, so they stay Inf and NaN)."""
    special = (b & np.uint32(0x7F800000)) == np.uint32(0x7F800000)
    rounded = (b + np.uint32(0x7FFF) + ((b >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)
    return np.uint16((b >> np.uint32(16)) if special else rounded)  # selected: loops vectorise


@inlined()
def bf16_value32(b):
    """Value of a bfloat16 bit pattern (bf16_bits) as float32: its bits are the top half of a
    float32's, so a shift and a bitcast (exact for every pattern; no table or branch)."""
    return f32_from_bits(np.int32(np.uint32(b) << np.uint32(16)))


@inlined()
def bf16_value(b):
    """bf16_value32(b) as float64 (exact)."""
    return np.float64(bf16_value32(b))


def decode_bf16(bits: np.ndarray) -> np.ndarray:
    """float32 values of bfloat16 bits (the NumPy twin of bf16_value)."""
    return (bits.astype(np.uint32) << 16).view(np.float32)


@kernel()
def _f16_to_f32_rows(y0, y1, bits, out):
    """Rows y0 .. y1 - 1 of f16_to_f32 (each row's loop over row slices from 0)."""
    w = bits.shape[1]
    for y in range(y0, y1):
        src, dst = bits[y], out[y]
        for x in range(w):
            b = int(src[x])
            if (b & 0x7C00) == 0x7C00:  # exponent all ones: Inf or NaN
                v = np.inf if (b & 0x3FF) == 0 else np.nan
            else:
                v = f16_value(b & 0x7FFF)  # the magnitude; f16_value decodes finite patterns
            dst[x] = np.float32(-v if b & 0x8000 else v)


def f16_to_f32(bits: np.ndarray, out: np.ndarray) -> None:
    """out[...] = the float16 values of `bits` ((H, W) uint16 patterns, any: signs, subnormals, Inf,
    NaN) as float32, in parallel; NumPy's float16 -> float32 cast is single-threaded and slower."""
    parallel_for(_f16_to_f32_rows, bits.shape[0], bits, out)
