"""Pieces shared by the reflection denoiser stages (core/denoiser/spatial.py, temporal.py, blur.py).

Numba has no float16 on the CPU, so compact history channels are stored as integers here:
normal and roughness packed in one uint32 (octahedral normal 11 + 11 bits, roughness 10 bits),
sample counts as fixed point (SAMPLE_SCALE), and variance / noise as float16 arrays whose bits the
kernels read and write through uint16 views (f16_bits, f16_value).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

from ..buffers import TILE

# Fast-math flags of the denoiser kernels: only 'contract', which lets LLVM fuse a * b + c into one
# fused multiply-add (a single rounding, so never less accurate, and it cannot turn finite values
# into NaN or Inf). The polynomials of neg_log2_unit and exp2_neg and the weighted sums are chains of
# them: 11 % off the spatial and blur stages, 4 % off temporal, single-threaded on the bench frame.
# No other flag: 'nnan' / 'ninf' would let LLVM drop the NaN guards the kernels rely on.
FMA_ONLY = {"contract"}

# The 15 Halton(2,3) points stretched to [-3, 3] (DN1.0/DN1.2 resolve_spatial / prefilter), as
# (dx, dy); the centre tap is added separately: 16 taps inside a 7x7 region.
HALTON_OFFSETS = np.array(
    [(0, 1), (-2, 1), (2, -3), (-3, 0), (1, 2), (-1, -2), (3, 0), (-3, 3), (0, -3), (-1, -1),
     (2, 1), (-2, -2), (1, 0), (0, 2), (3, -1)], dtype=np.int32)

# Rec.601 luma as FidelityFX uses it.
LUMA = (0.299, 0.587, 0.114)

_F32_F16_SUB = np.float32(2.0 ** -24)  # float16's subnormal step
SAMPLE_SCALE = 64.0  # sample count fixed point: n * 64 in uint16 (max 1023 samples > cfg cap 256)


@njit(cache=True, error_model="numpy", inline="always")
def smoothstep(e0, e1, x):
    if e1 <= e0:
        return 1.0 if x >= e1 else 0.0
    t = (x - e0) / (e1 - e0)
    t = min(max(t, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True, error_model="numpy", inline="always")
def copy_rows(src, dst, y0, y1):
    """dst[y0:y1] = src[y0:y1] for (H, W, 3) images: a band's pass-through before its
    denoised pixels are overwritten."""
    for y in range(y0, y1):
        for x in range(src.shape[1]):
            dst[y, x, 0] = src[y, x, 0]
            dst[y, x, 1] = src[y, x, 1]
            dst[y, x, 2] = src[y, x, 2]


@njit(cache=True, error_model="numpy", inline="always")
def band_tile_span(tiles, ty):
    """(first, last) flagged tile of tile row ty; last = -1 when none is flagged."""
    lo = tiles.shape[1]
    hi = -1
    for tx in range(tiles.shape[1]):
        if tiles[ty, tx]:
            lo = min(lo, tx)
            hi = tx
    return lo, hi


@njit(cache=True, error_model="numpy", inline="always")
def next_tile_run(tiles, ty, tx, tx_hi):
    """(start, end) of the first run of flagged tiles of row ty at or after tx, end exclusive;
    start > tx_hi when there is none up to tx_hi."""
    while tx <= tx_hi and not tiles[ty, tx]:
        tx += 1
    te = tx
    while te <= tx_hi and tiles[ty, te]:
        te += 1
    return tx, te


@njit(cache=True, error_model="numpy", inline="always")
def luminance(r, g, b):
    return 0.299 * r + 0.587 * g + 0.114 * b


# exp(-e) for e in [0, EXP_RANGE) by linear interpolation of a table: about 4x cheaper than exp()
# per tap, relative error < 2e-5 (weights only; every result is still normalised by the weight sum).
EXP_RANGE = 40.0
EXP_STEPS = 4096
EXP_SCALE = EXP_STEPS / EXP_RANGE
EXP_LUT = np.exp(-np.arange(EXP_STEPS + 2, dtype=np.float64) / EXP_SCALE)
EXP_LUT[-1] = 0.0


@njit(cache=True, error_model="numpy", inline="always")
def exp_neg(e):
    """exp(-e) for e >= 0 (table); 0 beyond EXP_RANGE; exact 1 at 0."""
    if e <= 0.0:
        return 1.0
    t = e * EXP_SCALE
    if not (t < EXP_STEPS):
        return 0.0
    i = int(t)
    f = t - i
    return EXP_LUT[i] + f * (EXP_LUT[i + 1] - EXP_LUT[i])


@njit(cache=True, error_model="numpy", inline="always")
def lobe_scale(r, r_full):
    """Neighbour weight scale min(1, (r / r_full)^2) = alpha / alpha_full; 1 when r_full = 0."""
    if r_full <= 0.0 or r >= r_full:
        return 1.0
    t = r / r_full
    return t * t


# Cap of the relative noise variance estimate (core/denoiser/temporal.py step 7): a relative std of 4.
NOISE_MAX = 16.0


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


@njit(cache=True, error_model="numpy", inline="always")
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


@njit(cache=True, error_model="numpy", inline="always")
def f16_bits(v):
    """f16_code(v) as the uint16 a float16 array's uint16 view stores."""
    return np.uint16(f16_code(v))


@njit(cache=True, error_model="numpy", inline="always")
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


@njit(cache=True, error_model="numpy", inline="always")
def f16_value(b):
    """f16_value32(b) as float64 (exact)."""
    return np.float64(f16_value32(b))


# bfloat16 (the top 16 bits of a float32: its 8 exponent bits, 7 mantissa bits) keeps the history's
# depth in 2 bytes with float32's range; relative rounding <= 2^-8 (0.4 %), against the ~10 % depth
# difference the disocclusion test (core/denoiser/temporal.py, F >= 0.9) tolerates.


@njit(cache=True, error_model="numpy", inline="always")
def bf16_bits(b):
    """bfloat16 bits (uint16) of a float32 given by its uint32 bit pattern b, rounded to nearest even
    (Inf and NaN patterns are truncated, so they stay Inf and NaN)."""
    special = (b & np.uint32(0x7F800000)) == np.uint32(0x7F800000)
    rounded = (b + np.uint32(0x7FFF) + ((b >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)
    return np.uint16((b >> np.uint32(16)) if special else rounded)  # selected: loops vectorise


@njit(cache=True, error_model="numpy", inline="always")
def bf16_value32(b):
    """Value of a bfloat16 bit pattern (bf16_bits) as float32: its bits are the top half of a
    float32's, so a shift and a bitcast (exact for every pattern; no table or branch)."""
    return f32_from_bits(np.int32(np.uint32(b) << np.uint32(16)))


@njit(cache=True, error_model="numpy", inline="always")
def bf16_value(b):
    """bf16_value32(b) as float64 (exact)."""
    return np.float64(bf16_value32(b))


def decode_bf16(bits: np.ndarray) -> np.ndarray:
    """float32 values of bfloat16 bits (the NumPy twin of bf16_value)."""
    return (bits.astype(np.uint32) << 16).view(np.float32)


@njit(cache=True, parallel=True, error_model="numpy")
def f16_to_f32(bits, out):
    """out[...] = the float16 values of `bits` (uint16 patterns, any: signs, subnormals, Inf, NaN)
    as float32, in parallel; NumPy's float16 -> float32 cast is single-threaded and slower."""
    h, w = bits.shape
    for y in prange(h):
        for x in range(w):
            b = int(bits[y, x])
            if (b & 0x7C00) == 0x7C00:  # exponent all ones: Inf or NaN
                v = np.inf if (b & 0x3FF) == 0 else np.nan
            else:
                v = f16_value(b & 0x7FFF)  # the magnitude; f16_value decodes finite patterns
            out[y, x] = np.float32(-v if b & 0x8000 else v)


def decode_normal_roughness(packed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(normals (H, W, 3) float32, roughness (H, W) float32) from the packed uint32 history channel
    (the NumPy twin of core/denoiser/temporal.py's _unpack_nr)."""
    b = packed.astype(np.uint32)
    u = (b & 0x7FF).astype(np.float64) * (2.0 / 2047.0) - 1.0
    v = ((b >> 11) & 0x7FF).astype(np.float64) * (2.0 / 2047.0) - 1.0
    r = ((b >> 22) & 0x3FF).astype(np.float64) / 1023.0
    z = 1.0 - np.abs(u) - np.abs(v)
    fold = z < 0
    su = np.where(u >= 0, 1.0, -1.0)
    sv = np.where(v >= 0, 1.0, -1.0)
    u2 = np.where(fold, (1.0 - np.abs(v)) * su, u)
    v2 = np.where(fold, (1.0 - np.abs(u)) * sv, v)
    n = np.stack([u2, v2, z], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32), r.astype(np.float32)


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


_F32_ZERO = np.float32(0.0)
_F32_ONE = np.float32(1.0)
_F32_HALF = np.float32(0.5)
_F32_TINY = np.float32(1e-30)
_F32_SQRT2 = np.float32(math.sqrt(2.0))
LOG2E = 1.0 / math.log(2.0)  # exp(-e) = 2^-(e LOG2E)
# log2(m) = (2 / ln 2) atanh(u): the series 2/(2k+1) u^(2k+1), k = 0 .. 4, over ln 2
_F32_LOG2_SERIES = tuple(np.float32(2.0 / (2 * k + 1) / math.log(2.0)) for k in range(5))
# 2^-f = exp(-f ln 2) for f in [-1/2, 1/2]: Taylor coefficients (-ln 2)^k / k!, k = 0 .. 7
_F32_EXP2_SERIES = tuple(np.float32((-math.log(2.0)) ** k / math.factorial(k)) for k in range(8))
EXP2_RANGE = EXP_RANGE / math.log(2.0)  # exp2_neg's cut-off: 2^-t = exp(-EXP_RANGE)
_F32_EXP2_RANGE = np.float32(EXP2_RANGE)


@njit(cache=True, error_model="numpy", inline="always")
def neg_log2_unit(x):
    """-log2(x) for float32 x in (0, 1] in float32, without a libm call, so lane loops vectorise;
    x is clamped to [1e-30, 1] (NaN and x <= 0 -> 1e-30, i.e. about 99.7). x = m 2^k with m in
    [sqrt(1/2), sqrt(2)) from the bits; log2 m = (2 / ln 2) atanh(u), u = (m - 1) / (m + 1),
    |u| <= 0.172, by its series to u^9: relative error about 2e-7, so pow(x, s) = 2^-(s neg_log2_unit(x))
    is off by about 2e-7 |log2 pow| relative."""
    y = x if x > _F32_TINY else _F32_TINY  # NaN -> tiny (the comparison is False)
    y = y if y < _F32_ONE else _F32_ONE
    b = f32_bits(y)
    k = (b >> 23) - 127
    m = f32_from_bits(np.int32((b & 0x7FFFFF) | 0x3F800000))  # [1, 2)
    big = m > _F32_SQRT2
    m = m * _F32_HALF if big else m
    k = k + 1 if big else k
    u = (m - _F32_ONE) / (m + _F32_ONE)
    u2 = u * u
    c1, c3, c5, c7, c9 = _F32_LOG2_SERIES
    return -(np.float32(k) + u * (c1 + u2 * (c3 + u2 * (c5 + u2 * (c7 + u2 * c9)))))


@njit(cache=True, error_model="numpy", inline="always")
def exp2_neg(t):
    """2^-t for float32 t >= 0 in float32, without a table or libm call, so lane loops vectorise:
    t = k + f with k = round(t), 2^-k built from its bits and 2^-f (|f| <= 1/2) by a degree-7 Taylor
    polynomial: relative error < 3e-7. 1 for t <= 0; 0 at and beyond EXP2_RANGE (exp(-EXP_RANGE),
    the cut-off of exp_neg) and for NaN."""
    y = t if t > _F32_ZERO else _F32_ZERO  # NaN -> 0, then 0 by the last select
    y = y if y < _F32_EXP2_RANGE else _F32_EXP2_RANGE
    k = np.int32(y + _F32_HALF)  # y >= 0: truncation rounds
    f = y - np.float32(k)
    c0, c1, c2, c3, c4, c5, c6, c7 = _F32_EXP2_SERIES
    p = c0 + f * (c1 + f * (c2 + f * (c3 + f * (c4 + f * (c5 + f * (c6 + f * c7))))))
    p = p * f32_from_bits(np.int32((127 - k) << 23))  # 2^-k: k <= 58, a normal float32
    return p if t < _F32_EXP2_RANGE else _F32_ZERO
