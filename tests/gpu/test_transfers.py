"""The transfers' host side (core/kernels/staging.py) against NumPy, and the persistent staging
buffers of core/gpu/transfer.py on the device: a frame's planes go up and come back unchanged,
through the same buffers frame after frame."""
import numpy as np
import pytest

from core.gpu.runtime import Recorder
from core.gpu.transfer import Readback, Uploader
from core.kernels.staging import HARDWARE_HALF, copy_words, pack_f16

FORMS = [False] + ([True] if HARDWARE_HALF else [])  # the integer form; the CPU's conversion where it has one


@pytest.mark.parametrize("hardware", FORMS, ids=lambda h: "hardware" if h else "integer")
def test_pack_f16_rounds_as_numpy(hardware):
    """Every class of float32 (normal, float16 subnormal and underflow, ties, overflow, Inf, NaN,
    both signs): the float16 pattern of NumPy's astype(np.float16); NaN stays NaN with its sign.
    Both forms of the conversion: the CPU's instruction and the integer one."""
    rng = np.random.default_rng(7)
    bits = rng.integers(0, 2**32, 200_000, dtype=np.uint64).astype(np.uint32)
    special = np.array([0.0, -0.0, 1.0, 65504.0, 65519.99, 65520.0, 1e-8, 2.0**-24, 2.0**-25, 3 * 2.0**-26,
                        2.0**-14, 1.0 + 2.0**-11, 1.0 + 3 * 2.0**-11, np.inf, -np.inf, np.nan, 3e38, -1e-30],
                       np.float32)
    bits = np.concatenate([bits, special.view(np.uint32), (special.view(np.uint32) | 0x80000000).astype(np.uint32)])
    out = np.empty(bits.size, np.uint16)
    fits = pack_f16(bits, out, hardware)
    with np.errstate(over="ignore"):
        ref = bits.view(np.float32).astype(np.float16)
    nan = np.isnan(ref)
    assert np.array_equal(out[~nan], ref.view(np.uint16)[~nan])
    got = out.view(np.float16)
    assert np.isnan(got[nan]).all() and np.array_equal(np.signbit(got[nan]), np.signbit(ref[nan]))
    assert not fits  # the random patterns hold Inf, NaN and values beyond 65504
    small = np.array([1.0, -65504.0, 0.5, 1e-7], np.float32)
    assert pack_f16(small.view(np.uint32), np.empty(4, np.uint16), hardware)
    assert not pack_f16(np.array([65520.0], np.float32).view(np.uint32), np.empty(1, np.uint16), hardware)


def test_pack_f16_forms_agree_bit_for_bit():
    """The CPU's conversion and the integer form give the same patterns on every float32 exponent,
    but for a NaN's payload (the instruction keeps its top bits, the integer form drops them): both
    give a quiet NaN with the sign."""
    if not HARDWARE_HALF:
        pytest.skip("this CPU has no float16 conversion instruction (or Numba targets a portable CPU)")
    rng = np.random.default_rng(11)
    bits = rng.integers(0, 2**32, 1_000_003, dtype=np.uint64).astype(np.uint32)
    a, b = np.empty(bits.size, np.uint16), np.empty(bits.size, np.uint16)
    assert pack_f16(bits, a, True) == pack_f16(bits, b, False)
    nan = np.isnan(bits.view(np.float32))
    assert np.array_equal(a[~nan], b[~nan])
    assert np.all((a[nan] & 0x7E00) == 0x7E00) and np.all((b[nan] & 0x7E00) == 0x7E00)
    assert np.array_equal(a[nan] >> 15, b[nan] >> 15)


def test_copy_words():
    src = np.arange(100_003, dtype=np.uint32) * np.uint32(2654435761)
    dst = np.zeros_like(src)
    copy_words(src, dst)
    assert np.array_equal(src, dst)


def test_staging_round_trip(gpu):
    """Planes through the Uploader (float32 and float16) and back through the Readback, twice with
    other values and once at another size: what comes back is what went up (float16 planes as
    their float16 values), and the staging buffers are made once per size."""
    up, rb = Uploader(gpu), Readback(gpu)
    rng = np.random.default_rng(1)
    for k, (h, w) in enumerate([(17, 23), (17, 23), (40, 31)]):
        planes = {"depth": rng.uniform(0.1, 100.0, (h, w)).astype(np.float32),
                  "normal": rng.normal(size=(h, w, 3)).astype(np.float32),
                  "roughness": rng.uniform(0, 1, (h, w)).astype(np.float32),
                  "motion": np.full((h, w, 2), 1e9, np.float32)}  # beyond float16: crosses as float32
        rec = Recorder(gpu, timing=False)
        bufs, sent = up.upload(rec, planes, half=True)
        staging = up.staging
        places = rb.record(rec, [(bufs[n], np.float32, a.shape) for n, a in planes.items()])
        rec.submit(block=False)
        got, _ = rb.finish(places)
        assert up.last == {"depth": "float32", "normal": "float16", "roughness": "float16", "motion": "float32"}
        for (name, a), b in zip(planes.items(), got):
            want = a if up.last[name] == "float32" else a.astype(np.float16).astype(np.float32)
            assert np.array_equal(want, b), name
        n = h * w
        r4 = lambda b: -(-b // 4) * 4  # each float16 plane padded to whole words
        assert sent == 4 * n + r4(6 * n) + r4(2 * n) + 8 * n
        if k == 1:
            assert up.staging is staging  # reused at the same size


def test_unpack_flags_matches_numpy():
    from core.kernels.staging import unpack_flags
    rng = np.random.default_rng(3)
    flags = rng.integers(0, 256, (37, 44), dtype=np.uint8)
    masks, counts = unpack_flags(flags, 41, 7)
    for k in range(7):
        ref = (flags[:, :41] & (1 << k)) != 0
        assert np.array_equal(masks[k], ref) and counts[k] == ref.sum()
