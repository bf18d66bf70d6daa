"""Slow, plain NumPy references for core/passes/environment.py.

- ``bilinear``: a level's value at directions (the lookup's rule written out: wrap in u, the pole
  value within half a row of each pole);
- ``ggx_convolution``: the GGX prefilter by brute force over every texel of the map (no sampling):
  sum of L(l) N.L D(h) dOmega(l) / sum of N.L D(h) dOmega(l), N = V, the expectation the importance
  sampled prefilter estimates.
"""
from __future__ import annotations

import numpy as np

from core.passes.environment import uv_to_direction


def to_uv(d):
    d = np.asarray(d, np.float64)
    n = np.linalg.norm(d, axis=-1)
    z = np.clip(d[..., 2] / np.maximum(n, 1e-300), -1, 1)
    u = (0.5 - np.arctan2(d[..., 1], d[..., 0]) / (2 * np.pi)) % 1.0
    return u, np.arccos(z) / np.pi


def bilinear(level, d):
    level = np.asarray(level, np.float64)
    h, w, _ = level.shape
    u, v = to_uv(d)
    poles = np.stack([level[0].mean(0), level[-1].mean(0)])
    x = u * w - 0.5
    x0 = np.floor(x)
    fx = (x - x0)[..., None]
    x0 = x0.astype(int) % w
    x1 = (x0 + 1) % w
    y = v * h - 0.5
    r0 = np.clip(np.floor(y), 0, h - 1).astype(int)
    r1 = np.clip(r0 + 1, 0, h - 1)
    fy = np.where((y >= 0) & (y <= h - 1), y - r0, 0.0)[..., None]
    top = level[r0, x0] + (level[r0, x1] - level[r0, x0]) * fx
    bot = level[r1, x0] + (level[r1, x1] - level[r1, x0]) * fx
    val = top + (bot - top) * fy
    t = np.where(y < 0, np.minimum(1, -2 * y), np.where(y > h - 1, np.minimum(1, 2 * (y - (h - 1))), 0.0))[..., None]
    pole = np.where((y > h - 1)[..., None], poles[1], poles[0])
    return val + (pole - val) * t


def ggx_convolution(texels, alpha, out_w, out_h):
    """(out_h, out_w, 3) float64: the GGX-prefiltered map by a sum over all its texels."""
    h, w, _ = texels.shape
    src = uv_to_direction(((np.arange(w) + 0.5) / w)[None, :], ((np.arange(h) + 0.5) / h)[:, None]).reshape(-1, 3)
    omega = np.repeat(np.sin((np.arange(h) + 0.5) / h * np.pi), w)
    colour = texels.reshape(-1, 3).astype(np.float64)
    dst = uv_to_direction(((np.arange(out_w) + 0.5) / out_w)[None, :],
                          ((np.arange(out_h) + 0.5) / out_h)[:, None]).reshape(-1, 3)
    a2 = alpha * alpha
    out = np.empty((dst.shape[0], 3))
    for i, n in enumerate(dst):
        n_dot_l = src @ n
        hv = src + n
        hv /= np.maximum(np.linalg.norm(hv, axis=-1, keepdims=True), 1e-300)
        c = hv @ n
        d = a2 / (np.pi * ((a2 - 1) * c * c + 1) ** 2)
        wgt = np.where(n_dot_l > 0, n_dot_l * d * omega, 0.0)
        out[i] = wgt @ colour / max(wgt.sum(), 1e-300)
    return out.reshape(out_h, out_w, 3)
