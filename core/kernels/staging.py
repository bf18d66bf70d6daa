"""Host-side packing of the GPU backend's transfers (core/gpu/transfer.py), in parallel: NumPy's
float32 -> float16 cast and its copies are single-threaded (a 127 MiB frame: about 140 ms to cast,
27 ms to copy on one core), where these kernels write straight into the wgpu staging buffer's
mapped memory from every thread.

`pack_f16(bits, out)`: float32 values given as their uint32 bit patterns -> IEEE float16 bit
patterns, rounded to nearest even as NumPy's astype(np.float16) (subnormals, overflow to Inf, NaN
kept a quiet NaN with its sign), so a float16-exact value passes unchanged; it says whether every
value fits float16's finite range. Where the CPU converts in hardware (x86-64 with F16C, every x86
CPU since 2012-13; arm64) the conversion is LLVM's `fptrunc` to half, which compiles to
vcvtps2ph / fcvt on vectors (about 7x the software form's rate on one core here; the same
patterns but a NaN's payload, which the instruction keeps and the integer form drops); elsewhere, or with NUMBA_CPU_NAME set to a CPU that may lack it, the branch-free
integer form `f16_of_f32_bits` (also the test's second oracle).
`copy_words(src, dst)`: dst[:] = src of equal-length uint32 arrays."""
from __future__ import annotations

import platform

import numpy as np
from numba import prange, types
from numba.extending import intrinsic

from .float_codecs import f32_bits, f32_from_bits
from .jit import inlined, streaming


_U = np.uint32
_F16_MAX_BITS = _U((127 + 16) << 23)      # 65536.0: from here on float16 overflows
_F16_NORMAL_BITS = _U((127 - 14) << 23)   # 2^-14: below it float16 is subnormal
_DENORM_MAGIC = _U(((127 - 15) + (23 - 10) + 1) << 23)  # 0.5: adding it rounds to the subnormal step
_REBIAS = _U((1 << 32) - ((127 - 15) << 23) + 0xFFF)  # exponent 127 -> 15 (mod 2^32), plus 0xFFF
_INF_BITS, _ABS, _SIGN = _U(0x7F800000), _U(0x7FFFFFFF), _U(0x8000)
_H_INF, _H_NAN, _ONE = _U(0x7C00), _U(0x7E00), _U(1)
_S13, _S16 = _U(13), _U(16)


@inlined()
def f16_of_f32_bits(b):
    """The float16 pattern nearest (ties to even) the float32 of bit pattern b (a uint32), branch
    free in 32-bit integers so the packing loop vectorises (after F. Giesen's
    float_to_half_fast3): normal results by an integer add that rounds the 13 dropped bits to
    even, subnormal ones by a float add of 0.5 that leaves the value rounded to float16's
    subnormal step in the low bits, then selects."""
    x = _U(b)
    sign = (x >> _S16) & _SIGN
    a = x & _ABS
    normal = (a + _REBIAS + ((a >> _S13) & _ONE)) >> _S13
    sub = _U(f32_bits(f32_from_bits(np.int32(a)) + f32_from_bits(np.int32(_DENORM_MAGIC)))) - _DENORM_MAGIC
    big = _H_NAN if a > _INF_BITS else _H_INF  # NaN stays a quiet NaN; Inf and overflow: Inf
    h = sub if a < _F16_NORMAL_BITS else normal
    return sign | (big if a >= _F16_MAX_BITS else h)


@intrinsic
def f16_of_f32_hw(typingctx, v):
    """The float16 pattern nearest (ties to even) the float32 v, as a uint16: LLVM's fptrunc to half
    (vcvtps2ph on x86 with F16C, fcvt on arm64; IEEE rounding as NumPy's cast). Only for CPUs that
    have the instruction (HARDWARE_HALF): elsewhere LLVM calls a runtime function Numba may lack."""
    if not isinstance(v, types.Float) or v.bitwidth != 32:
        return None

    def codegen(context, builder, signature, args):
        from llvmlite import ir
        return builder.bitcast(builder.fptrunc(args[0], ir.HalfType()), ir.IntType(16))
    return types.uint16(types.float32), codegen


def _hardware_half() -> bool:
    """Whether the host CPU Numba compiles for converts float32 -> float16 in hardware."""
    import numba
    if numba.config.CPU_NAME not in (None, "host") or numba.config.CPU_FEATURES:
        return False  # a portable target: the instruction may be missing where the code runs
    machine = platform.machine().lower()
    if machine in ("arm64", "aarch64"):
        return True
    if machine in ("x86_64", "amd64"):
        try:
            from llvmlite import binding
            return "+f16c" in binding.get_host_cpu_features().flatten().split(",")
        except Exception:  # noqa: BLE001 - no feature list: the software form is always right
            return False
    return False


HARDWARE_HALF = _hardware_half()


CHUNK = 1 << 16  # values per prange iteration: 256 KiB of float32, a few hundred chunks a frame


@inlined()
def _chunk(c, n):
    """[lo, hi) of chunk c of n values."""
    return c * CHUNK, min(n, (c + 1) * CHUNK)


@streaming()
def _pack_f16_soft(bits, out):
    """out = float16 patterns of the float32 patterns `bits` (the integer form); returns how many
    values float16 cannot hold (not finite, or beyond +-65504)."""
    n = bits.shape[0]
    far = 0
    for c in prange((n + CHUNK - 1) // CHUNK):
        lo, hi = _chunk(c, n)
        src, dst = bits[lo:hi], out[lo:hi]
        k = 0
        for i in range(src.shape[0]):  # a loop from 0 over a slice: see _copy_words
            h = f16_of_f32_bits(src[i])
            k += (h & _H_INF) == _H_INF
            dst[i] = np.uint16(h)
        far += k
    return far


@streaming()
def _pack_f16_hw(values, out):
    """_pack_f16_soft on the float32 values (the same bits), converted by the CPU."""
    n = values.shape[0]
    far = 0
    for c in prange((n + CHUNK - 1) // CHUNK):
        lo, hi = _chunk(c, n)
        src, dst = values[lo:hi], out[lo:hi]
        k = 0
        for i in range(src.shape[0]):
            h = f16_of_f32_hw(src[i])
            k += (h & _H_INF) == _H_INF
            dst[i] = h
        far += k
    return far


@streaming()
def _copy_words(src, dst):
    """dst[:] = src. Each chunk's loop runs over a slice from 0: indexed from the chunk's start, an
    index Numba cannot prove non-negative gets its wraparound test on every access, which keeps
    LLVM from vectorising the loop (a copy of 124 MB on one core: 64 ms that way, 12 ms this way;
    the float16 packing 72 against 10 ms)."""
    n = src.shape[0]
    for c in prange((n + CHUNK - 1) // CHUNK):
        lo, hi = _chunk(c, n)
        s, d = src[lo:hi], dst[lo:hi]
        for i in range(s.shape[0]):
            d[i] = s[i]


def pack_f16(bits: np.ndarray, out: np.ndarray, hardware: bool | None = None) -> bool:
    """out[i] = float16 pattern of the float32 pattern bits[i] (flat uint32 -> flat uint16); True
    when every value fits (finite, within +-65504 after rounding), else the caller sends float32.
    hardware: the CPU's conversion (default: where HARDWARE_HALF) or the integer form."""
    if HARDWARE_HALF if hardware is None else hardware:
        return _pack_f16_hw(bits.view(np.float32), out) == 0
    return _pack_f16_soft(bits, out) == 0


def copy_words(src: np.ndarray, dst: np.ndarray) -> None:
    """dst[:] = src, flat uint32 arrays of one length, in parallel."""
    _copy_words(src, dst)


@streaming()
def _unpack_flags(flags, masks):
    """masks[k, y, x] = bit k of flags[y, x]; returns the count of each bit."""
    h, w, bits = masks.shape[1], masks.shape[2], masks.shape[0]
    counts = np.zeros((h, bits), np.int64)
    for y in prange(h):
        row = flags[y]
        for k in range(bits):  # one mask at a time along the row: the loop vectorises
            mask = masks[k, y]
            c = 0
            for x in range(w):
                b = (row[x] >> k) & 1
                mask[x] = b != 0
                c += b
            counts[y, k] = c
    return counts.sum(axis=0)


def unpack_flags(flags: np.ndarray, width: int, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """The classification's flag bytes ((H, >= width) uint8, bit k a mask) as `bits` boolean masks
    (bits, H, width) and their counts, in one parallel pass (NumPy takes a pass per mask and per
    count)."""
    masks = np.empty((bits, flags.shape[0], width), np.bool_)
    counts = _unpack_flags(flags, masks)
    return masks, counts
