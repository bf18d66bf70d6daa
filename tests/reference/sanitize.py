"""The input passes' sanitising rule in plain NumPy (core/io/frame.py's module doc): the oracle of
core/io/sanitize.py's fused kernels. The normal's length sums its squares x, then y, then z (the
kernel's order; NumPy's own reduction order along an axis is its implementation's choice)."""
import numpy as np

from core.config import SKY_DEPTH, SKY_DEPTH_TEST

MOTION_INVALID = 1e9


def _count(report, key, nonfinite, replaced):
    if nonfinite or replaced:
        report[key] = {"nonfinite": int(nonfinite), "replaced": int(replaced)}


def sanitize_depth(depth, report):
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.asarray(depth, np.float32)
    finite = np.isfinite(d)
    bad = ~finite | ~(d >= np.finfo(np.float32).tiny)
    sky = bad | (d >= SKY_DEPTH_TEST)
    _count(report, "depth", np.count_nonzero(~finite), np.count_nonzero(bad))
    return np.where(sky, np.float32(SKY_DEPTH), d).astype(np.float32), sky


def sanitize_normal(n, report):
    finite = np.all(np.isfinite(n), axis=-1)
    n64 = np.where(finite[..., None], n, 0.0).astype(np.float64)
    with np.errstate(over="ignore"):  # float64 input beyond 1e154: the length is Inf, the normal 0
        length = np.sqrt(n64[..., 0] * n64[..., 0] + n64[..., 1] * n64[..., 1] + n64[..., 2] * n64[..., 2])
    ok = finite & (length > 1e-6)
    out = np.where(ok[..., None], n64 / np.where(ok, length, 1.0)[..., None], 0.0).astype(np.float32)
    _count(report, "normal", np.count_nonzero(~finite), np.count_nonzero(~ok & finite) + np.count_nonzero(~finite))
    return out


def sanitize_roughness(r, report):
    nan = np.isnan(r)
    out = np.clip(np.where(nan, 1.0, r), 0.0, 1.0).astype(np.float32)
    _count(report, "roughness", np.count_nonzero(~np.isfinite(r)), np.count_nonzero(nan | (r < 0) | (r > 1)))
    return out


def sanitize_radiance(c, clamp, report, key):
    finite = np.isfinite(c)
    bad = ~finite | (c < 0) | (c > clamp)
    out = np.clip(np.nan_to_num(c, nan=0.0, posinf=clamp, neginf=0.0), 0.0, clamp).astype(np.float32)
    _count(report, key, np.count_nonzero(~finite), np.count_nonzero(bad))
    return out


def sanitize_guide(g, lo, report, key):
    finite = np.isfinite(g)
    out = np.clip(np.where(finite, g, 0.0), lo, 1.0).astype(np.float32)
    _count(report, key, np.count_nonzero(~finite), np.count_nonzero(~finite | (g < lo) | (g > 1.0)))
    return out


def sanitize_motion(m, report):
    finite = np.isfinite(m)
    out = np.clip(np.where(finite, m, MOTION_INVALID), -MOTION_INVALID, MOTION_INVALID).astype(np.float32)
    _count(report, "motion", np.count_nonzero(~finite), np.count_nonzero(~finite))
    return out
