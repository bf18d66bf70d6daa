"""Scalar maths for Numba kernels: exp / log2 without libm calls (so lane loops vectorise), edge-stop
shapes, luminance, and the kernels' fast-math flags.
"""
from __future__ import annotations

import math

import numpy as np

from .float_codecs import f32_bits, f32_from_bits
from .jit import inlined

# Fast-math flags of the denoiser kernels: only 'contract', which lets LLVM fuse a * b + c into one
# fused multiply-add (a single rounding, so never less accurate, and it cannot turn finite values
# into NaN or Inf). The polynomials of neg_log2_unit and exp2_neg and the weighted sums are chains of
# them: 11 % off the spatial and blur stages, 4 % off temporal, single-threaded on the bench frame.
# No other flag: 'nnan' / 'ninf' would let LLVM drop the NaN guards the kernels rely on.
FMA_ONLY = {"contract"}


@inlined()
def smoothstep(e0, e1, x):
    if e1 <= e0:
        return 1.0 if x >= e1 else 0.0
    t = (x - e0) / (e1 - e0)
    t = min(max(t, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@inlined()
def luminance(r, g, b):
    return 0.299 * r + 0.587 * g + 0.114 * b


# exp(-e) for e in [0, EXP_RANGE) by linear interpolation of a table: about 4x cheaper than exp()
# per tap, relative error < 2e-5 (weights only; every result is still normalised by the weight sum).
EXP_RANGE = 40.0


EXP_STEPS = 4096


EXP_SCALE = EXP_STEPS / EXP_RANGE


EXP_LUT = np.exp(-np.arange(EXP_STEPS + 2, dtype=np.float64) / EXP_SCALE)


EXP_LUT[-1] = 0.0


@inlined()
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


@inlined()
def lobe_scale(r, r_full):
    """Neighbour weight scale min(1, (r / r_full)^2) = alpha / alpha_full; 1 when r_full = 0."""
    if r_full <= 0.0 or r >= r_full:
        return 1.0
    t = r / r_full
    return t * t


F32_ZERO = np.float32(0.0)


F32_ONE = np.float32(1.0)


F32_HALF = np.float32(0.5)
F32_TWO = np.float32(2.0)
F32_THREE = np.float32(3.0)


_F32_TINY = np.float32(1e-30)


_F32_SQRT2 = np.float32(math.sqrt(2.0))


LOG2E = 1.0 / math.log(2.0)  # exp(-e) = 2^-(e LOG2E)


# log2(m) = (2 / ln 2) atanh(u): the series 2/(2k+1) u^(2k+1), k = 0 .. 4, over ln 2
_F32_LOG2_SERIES = tuple(np.float32(2.0 / (2 * k + 1) / math.log(2.0)) for k in range(5))


# 2^-f = exp(-f ln 2) for f in [-1/2, 1/2]: Taylor coefficients (-ln 2)^k / k!, k = 0 .. 7
_F32_EXP2_SERIES = tuple(np.float32((-math.log(2.0)) ** k / math.factorial(k)) for k in range(8))


EXP2_RANGE = EXP_RANGE / math.log(2.0)  # exp2_neg's cut-off: 2^-t = exp(-EXP_RANGE)


_F32_EXP2_RANGE = np.float32(EXP2_RANGE)


@inlined()
def neg_log2_unit(x):
    """-log2(x) for float32 x in (0, 1] in float32, without a libm call, so lane loops vectorise;
    x is clamped to [1e-30, 1] (NaN and x <= 0 -> 1e-30, i.e. about 99.7). x = m 2^k with m in
    [sqrt(1/2), sqrt(2)) from the bits; log2 m = (2 / ln 2) atanh(u), u = (m - 1) / (m + 1),
    |u| <= 0.172, by its series to u^9: relative error about 2e-7, so pow(x, s) = 2^-(s neg_log2_unit(x))
    is off by about 2e-7 |log2 pow| relative."""
    y = x if x > _F32_TINY else _F32_TINY  # NaN -> tiny (the comparison is False)
    y = y if y < F32_ONE else F32_ONE
    b = f32_bits(y)
    k = (b >> 23) - 127
    m = f32_from_bits(np.int32((b & 0x7FFFFF) | 0x3F800000))  # [1, 2)
    big = m > _F32_SQRT2
    m = m * F32_HALF if big else m
    k = k + 1 if big else k
    u = (m - F32_ONE) / (m + F32_ONE)
    u2 = u * u
    c1, c3, c5, c7, c9 = _F32_LOG2_SERIES
    return -(np.float32(k) + u * (c1 + u2 * (c3 + u2 * (c5 + u2 * (c7 + u2 * c9)))))


@inlined()
def exp2_neg(t):
    """2^-t for float32 t >= 0 in float32, without a table or libm call, so lane loops vectorise:
    t = k + f with k = round(t), 2^-k built from its bits and 2^-f (|f| <= 1/2) by a degree-7 Taylor
    polynomial: relative error < 3e-7. 1 for t <= 0; 0 at and beyond EXP2_RANGE (exp(-EXP_RANGE),
    the cut-off of exp_neg) and for NaN."""
    y = t if t > F32_ZERO else F32_ZERO  # NaN -> 0, then 0 by the last select
    y = y if y < _F32_EXP2_RANGE else _F32_EXP2_RANGE
    k = np.int32(y + F32_HALF)  # y >= 0: truncation rounds
    f = y - np.float32(k)
    c0, c1, c2, c3, c4, c5, c6, c7 = _F32_EXP2_SERIES
    p = c0 + f * (c1 + f * (c2 + f * (c3 + f * (c4 + f * (c5 + f * (c6 + f * c7))))))
    p = p * f32_from_bits(np.int32((127 - k) << 23))  # 2^-k: k <= 58, a normal float32
    return p if t < _F32_EXP2_RANGE else F32_ZERO



@inlined()
def lo(a, b):
    """min(a, b) as a select: Numba's min and max keep LLVM from vectorising a loop."""
    return a if a < b else b


@inlined()
def hi(a, b):
    """max(a, b) as a select (see lo)."""
    return a if a > b else b
