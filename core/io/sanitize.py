"""The input passes' sanitising rule (frame.py's module doc) as one fused pass per plane.

Each function takes a pass as read (float16, float32 or float64; (H, W) or (H, W, C)) and returns
the float32 plane with the rule applied, with the counts the frame's `sanitized` report holds
(non-finite values, values replaced). NumPy would take six to ten full passes per plane (finite
tests, selects, clips, counts, the float32 cast), single-threaded: 0.37 s of reading a 1920x1080
frame on one core. Here each is one block kernel over rows (kernels/schedule.py parallel_for: a
frame makes a few such calls, so the plain kernels' shorter compile wins over @streaming's quicker
thread start), each row's loop over a slice from 0 so it vectorises. Comparisons are made in the
input's own precision as NumPy makes them (a threshold is cast to the input's dtype first), so the
planes and counts are NumPy's bit for bit (tests/reference/sanitize.py holds the NumPy form;
tests/io/test_sanitize.py compares them).
float16 input is widened to float32 first (exact; Numba has no float16 on the CPU) and the rule
applied in float32, as the EXR reader always did; NumPy's own float16 clip would round a bound
such as 100.3 to float16 (100.3125).
"""
from __future__ import annotations

import math

import numpy as np

from ..config import SKY_DEPTH, SKY_DEPTH_TEST
from ..kernels.jit import kernel
from ..kernels.schedule import parallel_for

MOTION_INVALID = 1e9
_TINY32 = float(np.finfo(np.float32).tiny)


def _sums(blocks) -> tuple[int, int]:
    """The blocks' (non-finite, replaced) counts added up."""
    return sum(int(b[0]) for b in blocks), sum(int(b[1]) for b in blocks)


def _rows(a: np.ndarray, channels: int) -> np.ndarray:
    """a as a C-contiguous (H, W * C) array of float32 or float64 (float16 widened, exact)."""
    if a.dtype not in (np.float32, np.float64):
        a = a.astype(np.float32) if a.dtype == np.float16 else a.astype(np.float64)
    a = np.ascontiguousarray(a)
    return a.reshape(a.shape[0], -1)


@kernel()
def _depth_rows(y0, y1, d, tiny, sky_test, sky_depth, out, sky):
    """out = sky_depth where the depth is not finite, below float32's smallest normal (0, negative,
    denormal) or at least sky_test (sky = those), else d; returns (non-finite, replaced)."""
    w = d.shape[1]
    nonfinite = 0
    bad = 0
    for y in range(y0, y1):
        src, dst, s = d[y], out[y], sky[y]
        for x in range(w):
            v = src[x]
            fin = math.isfinite(v)
            nonfinite += not fin
            inval = (not fin) or not (v >= tiny)
            bad += inval
            is_sky = inval or v >= sky_test
            s[x] = is_sky
            dst[x] = sky_depth if is_sky else np.float32(v)
    return nonfinite, bad


def sanitize_depth(depth, report: dict) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float32 -> +-Inf: sky
        d = np.ascontiguousarray(np.asarray(depth, np.float32))
    out = np.empty(d.shape, np.float32)
    sky = np.empty(d.shape, np.bool_)
    nf, bad = _sums(parallel_for(_depth_rows, d.shape[0], d, np.float32(_TINY32), np.float32(SKY_DEPTH_TEST),
                                 np.float32(SKY_DEPTH), out, sky))
    count(report, "depth", nf, bad)
    return out, sky


@kernel()
def _normal_rows(y0, y1, n, out):
    """(H, W * 3): each pixel's normal / its length (in float64), 0 where a component is not finite
    or the length is at most 1e-6; returns (pixels with a non-finite component, pixels replaced)."""
    w3 = n.shape[1]
    nonfinite = 0
    replaced = 0
    for y in range(y0, y1):
        src, dst = n[y], out[y]
        for x in range(w3 // 3):
            a = np.float64(src[3 * x])
            b = np.float64(src[3 * x + 1])
            c = np.float64(src[3 * x + 2])
            fin = math.isfinite(a) and math.isfinite(b) and math.isfinite(c)
            if not fin:
                a = 0.0
                b = 0.0
                c = 0.0
            length = math.sqrt(a * a + b * b + c * c)
            ok = fin and length > 1e-6
            nonfinite += not fin
            replaced += not ok
            inv = length if ok else 1.0
            dst[3 * x] = np.float32(a / inv) if ok else np.float32(0.0)
            dst[3 * x + 1] = np.float32(b / inv) if ok else np.float32(0.0)
            dst[3 * x + 2] = np.float32(c / inv) if ok else np.float32(0.0)
    return nonfinite, replaced


def sanitize_normal(n, report: dict) -> np.ndarray:
    rows = _rows(n, 3)
    out = np.empty(rows.shape, np.float32)
    nf, rp = _sums(parallel_for(_normal_rows, rows.shape[0], rows, out))
    count(report, "normal", nf, rp)
    return out.reshape(n.shape)


@kernel()
def _clip_rows(y0, y1, c, lo, hi, nan_to, posinf_to, neginf_to, out):
    """out = clip(v, lo, hi) with NaN -> nan_to, +Inf -> posinf_to, -Inf -> neginf_to first (all
    in v's precision); returns (non-finite, replaced: not finite or outside [lo, hi]). As NumPy's
    clip, the bound is kept where v equals it (-0 becomes +0 at lo = 0)."""
    w = c.shape[1]
    nonfinite = 0
    replaced = 0
    for y in range(y0, y1):
        src, dst = c[y], out[y]
        for x in range(w):
            v = src[x]
            fin = math.isfinite(v)
            nonfinite += not fin
            replaced += (not fin) or v < lo or v > hi
            if not fin:
                v = nan_to if math.isnan(v) else (posinf_to if v > 0 else neginf_to)
            v = v if v > lo else lo
            v = v if v < hi else hi
            dst[x] = np.float32(v)
    return nonfinite, replaced


def _clipped(a, channels, lo, hi, nan_to, posinf_to, neginf_to):
    a = np.asarray(a)
    rows = _rows(a, channels)
    t = rows.dtype.type  # thresholds in the input's precision, as NumPy compares
    out = np.empty(rows.shape, np.float32)
    nf, rp = _sums(parallel_for(_clip_rows, rows.shape[0], rows, t(lo), t(hi), t(nan_to), t(posinf_to),
                                t(neginf_to), out))
    return out.reshape(a.shape), nf, rp


def sanitize_roughness(r, report: dict) -> np.ndarray:
    """NaN -> 1 (fully rough), clipped to [0, 1] (+-Inf to the nearer end)."""
    out, nf, rp = _clipped(r, 1, 0.0, 1.0, 1.0, 1.0, 0.0)
    count(report, "roughness", nf, rp)
    return out


def sanitize_radiance(c, clamp, report: dict, key: str) -> np.ndarray:
    """NaN -> 0, +Inf -> clamp, -Inf and negatives -> 0, clipped to [0, clamp]."""
    out, nf, rp = _clipped(c, 3, 0.0, clamp, 0.0, clamp, 0.0)
    count(report, key, nf, rp)
    return out


def sanitize_guide(g, lo, report: dict, key: str) -> np.ndarray:
    """Not finite -> 0, clipped to [lo, 1] (a denoising guide: albedo in [0, 1], normal in [-1, 1])."""
    out, nf, rp = _clipped(g, 3, lo, 1.0, 0.0, 0.0, 0.0)
    count(report, key, nf, rp)
    return out


def sanitize_motion(m, report: dict) -> np.ndarray:
    """Not finite -> MOTION_INVALID (off screen), clipped to +-MOTION_INVALID."""
    out, nf, _ = _clipped(m, 2, -MOTION_INVALID, MOTION_INVALID, MOTION_INVALID, MOTION_INVALID, MOTION_INVALID)
    count(report, "motion", nf, nf)
    return out


def count(report, key, nonfinite, replaced) -> None:
    if nonfinite or replaced:
        report[key] = {"nonfinite": int(nonfinite), "replaced": int(replaced)}
