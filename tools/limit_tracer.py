"""The screen-space limit: a brute-force reflection tracer over a frame's passes (an instrument,
NumPy, slow on purpose, written to be read and checked, not fast).

What any screen-space method can reach from the same passes (depth, normal, roughness, Combined):

- **The depth buffer as a surface.** Every non-sky texel is a small planar facet: the view-space
  point of its centre C (from Depth) and its normal N (from Normal, turned to face the camera), with
  a slab behind it reaching `thickness` (metres) further along the view ray (along N that is
  thickness x |N.b|, b the view ray at unit depth: a silhouette's grazing facet has a thin slab, not
  one that swallows every ray passing behind it). A texel without a normal gets the
  facet facing the camera. Inside one texel the surface is that facet's plane, so planar geometry is
  reproduced exactly (no staircase at grazing angles).
- **Exact rays.** From each measured pixel's centre point, the exact mirror ray (alpha below
  MIRROR_ALPHA), or for glossy pixels K GGX VNDF samples (core/passes/vndf.sample_reflection_np, the
  same R2 quasi-random sequence and per-pixel shift as tools/study.py's analytic lobe reference),
  each weighted by Smith G1(l) and 0 below the horizon (BRDF x cos / pdf of VNDF sampling).
- **The march.** The ray runs in view space from its origin to where it leaves the screen, the
  near plane (clip start) or the clip end. Its screen-space line is cut at every texel boundary it
  crosses (a texel-exact walk: no step can skip a texel); in each texel column the ray's signed
  distance to the facet's plane, f(t) = N.(P(t) - C), is linear in t, so the ray meets the slab
  [-thickness |N.b|, 0] of that texel iff it moves into the surface (N.R < 0), f >= -thickness |N.b|
  where it enters the column and f <= 0 where it leaves. The hit is the exact crossing f = 0 inside the
  column (or the column's entry point when the ray enters the slab from the side: a pass just
  behind a silhouette counts as a hit within the thickness, as in any thickness test). This is the
  "fixed small step refined by bisection" taken to its limit: the step is one texel boundary and
  the refinement is the closed-form root. The origin's own texel is skipped.
- **The radiance fetch.** Bilinear over the four texel centres around the sub-pixel hit, each
  weight kept only where that texel's facet passes within one pixel footprint of the hit point and
  its normal lies within ~45 degrees of the hit texel's (no weight across a depth discontinuity or a
  crease such as the base of a wall); if none qualifies, the hit texel's radiance.
- **Misses** (the ray leaves the screen or the clip range without a hit) return the frame's
  environment (Frame.environment_light(1, clamp): the world colour).

Outputs per pixel: the reflection (lobe-weighted mean), the lobe share that landed on screen (hit),
and for mirror pixels the continuous hit pixel. Everything is float64 inside, float32 out; NaN or
infinite inputs are the Frame's problem (Frame.from_arrays sanitises them); a ray whose numbers go
non-finite is a miss.

Cost: at 480x270 the mirror pass takes seconds; glossy K samples cost K mirror passes.

    python -m tools.limit_tracer  # the analytic mirror wall at 480x270: limit vs exact answer
"""
from __future__ import annotations

import sys
import time

import numpy as np
from numba import njit

from core.config import MIRROR_ALPHA

_SAME_SURFACE_COS = 0.7      # bilinear neighbours must face within ~45 degrees of the hit texel
_CHUNK_ELEMENTS = 1_500_000   # rays x texel crossings evaluated at once (memory ~ 40 arrays of this)


class Facets:
    """The depth buffer as per-texel facets (module doc): centre C, unit normal N facing the camera,
    valid (not sky), all view space, (H, W[, 3]) float64."""

    def __init__(self, frame, slab="view"):
        cam = frame.camera
        self.camera = cam
        self.h, self.w = frame.height, frame.width
        self.ortho = cam.is_orthographic
        self.valid = ~frame.sky
        depth = np.where(self.valid, frame.depth, 1.0).astype(np.float64)
        self.C = cam.view_positions(depth)
        n = cam.direction_to_view(frame.normal.astype(np.float64))
        to_cam = np.zeros_like(self.C)
        if self.ortho:
            to_cam[..., 2] = 1.0
        else:
            to_cam = -self.C / np.maximum(np.linalg.norm(self.C, axis=-1, keepdims=True), 1e-30)
        has_n = np.linalg.norm(n, axis=-1) > 0.5
        n = np.where(has_n[..., None], n, to_cam)
        flip = np.sum(n * to_cam, axis=-1) < 0.0       # facets face the camera
        self.N = np.where(flip[..., None], -n, n)
        # the slab is `thickness` deep along the view ray: along the normal that is thickness x |N.b|,
        # b the view ray through the texel centre scaled to unit depth (grazing facets: a thin slab)
        b = -to_cam / np.maximum(np.abs(to_cam[..., 2:3]), 1e-12)
        self.slab_scale = np.abs(np.sum(self.N * b, axis=-1))
        if slab == "normal":      # core/passes/intersect.py's validation: thickness along N
            self.slab_scale = np.ones_like(self.slab_scale)
        elif slab != "view":
            raise ValueError(f"slab must be 'view' or 'normal', not {slab!r}")
        self.radiance = frame.radiance.astype(np.float64)
        self.proj = cam.projection
        self.valid = np.ascontiguousarray(self.valid, np.bool_)
        self.N = np.ascontiguousarray(self.N, np.float64)
        self.C = np.ascontiguousarray(self.C, np.float64)
        self.slab_scale = np.ascontiguousarray(self.slab_scale, np.float64)

    def project(self, p):
        """View points (M, 3) -> (px, py, clip w); w <= 0 gives NaN px, py."""
        clip = p @ self.proj[:, :3].T + self.proj[:, 3]
        w = clip[:, 3]
        ok = w > 1e-12
        iw = np.where(ok, 1.0 / np.where(ok, w, 1.0), np.nan)
        return (clip[:, 0] * iw + 1.0) * 0.5 * self.w, (1.0 - clip[:, 1] * iw) * 0.5 * self.h, w

    def footprint(self, p):
        """World size of one pixel at view points p (M, 3)."""
        px, py, _ = self.project(p)
        d = -p[:, 2]
        a = self.camera.unproject(px, py, d)
        b = self.camera.unproject(px + 1.0, py, d)
        return np.linalg.norm(b - a, axis=1)


def _ray_extent(fac, o, r):
    """Per ray: the screen segment S0 -> S1 (px, py) of the ray clipped to the clip range, its clip w
    at both ends, t at S1, and u_exit in [0, 1]: where the screen segment leaves the screen."""
    cam = fac.camera
    d0 = -o[:, 2]
    rz = r[:, 2]
    big = 1e4 * max(1.0, float(cam.clip_end))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_far = np.where(rz < 0, (cam.clip_end - d0) / -rz, np.where(rz > 0, (d0 - cam.clip_start) / rz, big))
    t_far = np.clip(np.nan_to_num(t_far, nan=0.0, posinf=big), 0.0, big)
    x0, y0, w0 = fac.project(o)
    x1, y1, w1 = fac.project(o + t_far[:, None] * r)
    dx, dy = x1 - x0, y1 - y0
    u_exit = np.ones_like(x0)
    with np.errstate(divide="ignore", invalid="ignore"):
        for delta, start, size in ((dx, x0, fac.w), (dy, y0, fac.h)):  # Liang-Barsky against the screen
            u_hi = np.where(delta > 0, (size - start) / delta, np.where(delta < 0, -start / delta, np.inf))
            u_exit = np.minimum(u_exit, np.where(np.isfinite(u_hi), u_hi, 1.0))
    ok = np.isfinite(x0 + y0 + x1 + y1 + w0 + w1) & (w0 > 0) & (w1 > 0) & (t_far > 0)
    u_exit = np.where(ok, np.clip(u_exit, 0.0, 1.0), 0.0)
    return x0, y0, np.where(ok, dx, 0.0), np.where(ok, dy, 0.0), w0, np.where(ok, w1, 1.0), t_far, u_exit


def _t_of_u(u, t_far, w0, w1):
    """Perspective-correct: the ray parameter t at screen parameter u (1/w is linear in u)."""
    den = (1.0 - u) * w1 + u * w0
    return np.where(den > 0, u * t_far * w0 / np.where(den > 0, den, 1.0), 0.0)


def _crossings(x0, dx, u_exit, n):
    """Screen parameters (R, n) where the line x0 + u dx crosses the texel boundaries x = integer,
    inf where it crosses no more of them before u_exit."""
    k = np.arange(n, dtype=np.float64)[None, :]
    up = (dx > 0)[:, None]
    lines = np.where(up, np.floor(x0)[:, None] + 1.0 + k, np.ceil(x0)[:, None] - 1.0 - k)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (lines - x0[:, None]) / dx[:, None]
    return np.where((dx != 0)[:, None] & (u > 0) & (u < u_exit[:, None]), u, np.inf)


def _march_chunk(fac, o, r, own, thickness):
    """Rays (R, 3) view origin o and unit direction r, own (R, 2) int the origin texel (row, col):
    (hit (R,) bool, hit point (R, 3) view, texel (R, 2))."""
    x0, y0, dx, dy, w0, w1, t_far, u_exit = _ray_extent(fac, o, r)
    nx = int(np.ceil(np.max(np.abs(dx * u_exit), initial=0.0))) + 2
    ny = int(np.ceil(np.max(np.abs(dy * u_exit), initial=0.0))) + 2
    u = np.concatenate([np.zeros((len(o), 1)), _crossings(x0, dx, u_exit, nx), _crossings(y0, dy, u_exit, ny),
                        u_exit[:, None]], axis=1)
    u = np.minimum(u, u_exit[:, None])   # no crossing left: zero-length segments at the exit
    u.sort(axis=1)
    ua, ub = u[:, :-1], u[:, 1:]
    seg = ub > ua
    um = 0.5 * (ua + ub)
    col = np.floor(x0[:, None] + um * dx[:, None])
    row = np.floor(y0[:, None] + um * dy[:, None])
    seg &= (col >= 0) & (col < fac.w) & (row >= 0) & (row < fac.h)
    ci = np.where(seg, col, 0).astype(np.int64)
    ri = np.where(seg, row, 0).astype(np.int64)
    seg &= fac.valid[ri, ci] & ~((ri == own[:, :1]) & (ci == own[:, 1:]))
    ta = _t_of_u(ua, t_far[:, None], w0[:, None], w1[:, None])
    tb = _t_of_u(ub, t_far[:, None], w0[:, None], w1[:, None])
    N = fac.N[ri, ci]
    C = fac.C[ri, ci]
    base = np.einsum("rkc,rkc->rk", N, o[:, None, :] - C)   # f at t = 0
    slope = np.einsum("rkc,rc->rk", N, r)                     # df/dt
    fa = base + slope * ta
    fb = base + slope * tb
    hit = seg & (slope < 0) & (fa >= -thickness * fac.slab_scale[ri, ci]) & (fb <= 0)
    any_hit = hit.any(axis=1)
    k = np.argmax(hit, axis=1)
    idx = np.arange(len(o))
    fa_k, fb_k, ta_k, tb_k = fa[idx, k], fb[idx, k], ta[idx, k], tb[idx, k]
    den = fa_k - fb_k
    s = np.where((fa_k > 0) & (den > 0), fa_k / np.where(den > 0, den, 1.0), 0.0)
    t_hit = ta_k + np.clip(s, 0.0, 1.0) * (tb_k - ta_k)
    p_hit = o + t_hit[:, None] * r
    texel = np.stack([ri[idx, k], ci[idx, k]], -1)
    any_hit &= np.isfinite(p_hit).all(axis=1)
    return any_hit, p_hit, texel


@njit(cache=True)
def _march_rays(x0, y0, dx, dy, w0, w1, t_far, u_exit, o, r, own, valid, N, C, slab, thickness,
                hit, p_hit, texel):
    """_march_chunk's walk, one ray at a time (the same crossings, segments, slab test and root):
    texel boundaries of the screen line x0 + u dx, y0 + u dy taken in increasing u, each segment's
    texel tested as in _march_chunk, the first hit kept."""
    h, w = valid.shape
    for i in range(len(x0)):
        hit[i] = False
        ue = u_exit[i]
        if not ue > 0.0:
            continue
        # next boundary line of each axis (as _crossings: the line through x0 itself is not crossed)
        kx = 0
        ky = 0
        bx = np.floor(x0[i]) + 1.0 if dx[i] > 0 else np.ceil(x0[i]) - 1.0
        by = np.floor(y0[i]) + 1.0 if dy[i] > 0 else np.ceil(y0[i]) - 1.0
        sx = 1.0 if dx[i] > 0 else -1.0
        sy = 1.0 if dy[i] > 0 else -1.0
        ua = 0.0
        while ua < ue:
            ux = np.inf
            while dx[i] != 0.0:
                ux = ((bx + sx * kx) - x0[i]) / dx[i]
                if ux > 0.0:
                    break
                kx += 1
            uy = np.inf
            while dy[i] != 0.0:
                uy = ((by + sy * ky) - y0[i]) / dy[i]
                if uy > 0.0:
                    break
                ky += 1
            ub = min(ux, uy, ue)
            if ux == ub:
                kx += 1
            if uy == ub:
                ky += 1
            if not ub > ua:
                ua = ub
                continue
            um = 0.5 * (ua + ub)
            col = np.floor(x0[i] + um * dx[i])
            row = np.floor(y0[i] + um * dy[i])
            if col >= 0 and col < w and row >= 0 and row < h:
                ci = int(col)
                ri = int(row)
                if valid[ri, ci] and not (ri == own[i, 0] and ci == own[i, 1]):
                    den_a = (1.0 - ua) * w1[i] + ua * w0[i]
                    den_b = (1.0 - ub) * w1[i] + ub * w0[i]
                    ta = ua * t_far[i] * w0[i] / den_a if den_a > 0 else 0.0
                    tb = ub * t_far[i] * w0[i] / den_b if den_b > 0 else 0.0
                    base = (N[ri, ci, 0] * (o[i, 0] - C[ri, ci, 0]) + N[ri, ci, 1] * (o[i, 1] - C[ri, ci, 1])
                            + N[ri, ci, 2] * (o[i, 2] - C[ri, ci, 2]))
                    slope = N[ri, ci, 0] * r[i, 0] + N[ri, ci, 1] * r[i, 1] + N[ri, ci, 2] * r[i, 2]
                    fa = base + slope * ta
                    fb = base + slope * tb
                    if slope < 0 and fa >= -thickness * slab[ri, ci] and fb <= 0:
                        den = fa - fb
                        s = fa / den if (fa > 0 and den > 0) else 0.0
                        s = min(max(s, 0.0), 1.0)
                        t_hit = ta + s * (tb - ta)
                        ok = True
                        for c in range(3):
                            p_hit[i, c] = o[i, c] + t_hit * r[i, c]
                            ok = ok and np.isfinite(p_hit[i, c])
                        texel[i, 0] = ri
                        texel[i, 1] = ci
                        hit[i] = ok
                        break
            ua = ub


def march(fac, o, r, own, thickness, engine="numba"):
    """The limit march (module doc) of rays o, r (N, 3) view space from origin texels own (N, 2):
    (hit (N,) bool, hit point (N, 3) view, hit texel (N, 2) int (row, col)). engine="numba" walks
    one ray at a time (_march_rays); engine="numpy" evaluates every crossing of a chunk of rays at
    once (_march_chunk, the reading reference; tests/tools check the two agree)."""
    if engine == "numba":
        n = len(o)
        hit = np.zeros(n, np.bool_)
        p_hit = np.zeros((n, 3))
        texel = np.zeros((n, 2), np.int64)
        if n:
            o = np.ascontiguousarray(o, np.float64)
            r = np.ascontiguousarray(r, np.float64)
            ext = _ray_extent(fac, o, r)
            _march_rays(*(np.ascontiguousarray(e, np.float64) for e in ext), o, r,
                        np.ascontiguousarray(own, np.int64), fac.valid, fac.N, fac.C, fac.slab_scale,
                        float(thickness), hit, p_hit, texel)
        return hit, p_hit, texel
    if engine != "numpy":
        raise ValueError(f"engine must be 'numba' or 'numpy', not {engine!r}")
    n = len(o)
    hit = np.zeros(n, bool)
    p_hit = np.zeros((n, 3))
    texel = np.zeros((n, 2), np.int64)
    if n == 0:
        return hit, p_hit, texel
    x0, y0, dx, dy, _, _, _, u_exit = _ray_extent(fac, o, r)
    length = np.abs(dx * u_exit) + np.abs(dy * u_exit) + 4.0   # crossings per ray, about
    order = np.argsort(length)
    i = 0
    while i < n:
        per = max(1, int(_CHUNK_ELEMENTS // length[order[min(n - 1, i + 255)]]))
        j = order[i:i + per]
        # the chunk's longest ray sets its width: take rays in length order so chunks stay tight
        while len(j) > 1 and len(j) * length[j[-1]] > 2 * _CHUNK_ELEMENTS:
            j = j[: len(j) // 2]
        hit[j], p_hit[j], texel[j] = _march_chunk(fac, o[j], r[j], own[j], thickness)
        i += len(j)
    return hit, p_hit, texel


def fetch_radiance(fac, p_hit, texel):
    """Radiance (N, 3) at view points p_hit on the surface of hit texels (N, 2): bilinear over the four
    nearest texel centres, each kept only where its facet passes within one pixel footprint of the
    point and faces within ~45 degrees of the hit texel's (module doc); the hit texel's own radiance where none qualifies."""
    if len(p_hit) == 0:
        return np.zeros((0, 3))
    px, py, _ = fac.project(p_hit)
    px = np.where(np.isfinite(px), px, texel[:, 1] + 0.5)
    py = np.where(np.isfinite(py), py, texel[:, 0] + 0.5)
    tol = fac.footprint(p_hit)
    n_hit = fac.N[texel[:, 0], texel[:, 1]]
    gx, gy = px - 0.5, py - 0.5
    x0, y0 = np.floor(gx), np.floor(gy)
    fx, fy = gx - x0, gy - y0
    acc = np.zeros((len(p_hit), 3))
    wsum = np.zeros(len(p_hit))
    for ox, oy, wb in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        c = (x0 + ox).astype(np.int64)
        rr = (y0 + oy).astype(np.int64)
        inside = (c >= 0) & (c < fac.w) & (rr >= 0) & (rr < fac.h)
        c, rr = np.clip(c, 0, fac.w - 1), np.clip(rr, 0, fac.h - 1)
        dist = np.abs(np.einsum("nc,nc->n", fac.N[rr, c], p_hit - fac.C[rr, c]))
        facing = np.einsum("nc,nc->n", fac.N[rr, c], n_hit) >= _SAME_SURFACE_COS
        w = np.where(inside & fac.valid[rr, c] & (dist <= tol) & facing, wb, 0.0)
        acc += w[:, None] * fac.radiance[rr, c]
        wsum += w
    own = fac.radiance[texel[:, 0], texel[:, 1]]
    return np.where((wsum > 1e-12)[:, None], acc / np.where(wsum > 1e-12, wsum, 1.0)[:, None], own)


def _r2(n):
    """R2 low-discrepancy sequence in [0, 1)^2 (tools/study.py's lobe reference uses the same)."""
    g = 1.32471795724474602596
    k = np.arange(n, dtype=np.float64)[:, None]
    return np.mod(0.5 + k * np.array([1.0 / g, 1.0 / (g * g)]), 1.0)


def trace_frame(frame, mask=None, samples: int = 64, thickness: float = 0.05, seed: int = 0,
                radiance_clamp: float = 65504.0, slab: str = "view", engine: str = "numba") -> dict:
    """The screen-space limit of the Reflection of `frame` over the pixels of `mask` (default: what
    SSSR traces, reflective pixels with roughness below SSSRConfig().roughness_threshold). Mirrors (alpha = roughness^2 < MIRROR_ALPHA) get the exact mirror ray, other
    pixels `samples` G1-weighted VNDF rays. slab="normal" measures the thickness along the facet's
    normal instead of the view ray (SSSR's validation: it takes rays passing behind a silhouette's
    grazing facets as hits), for comparison. engine: march's ("numba", or "numpy" the reference).

    Returns radiance (H, W, 3) float32 (0 outside mask), on_screen_fraction (H, W) float32 (lobe
    share that hit on screen), on_screen (H, W) bool (> 1/2, within mask), mirror (H, W) bool,
    hit_pixel (H, W, 2) float32 continuous (px, py) of mirror hits (NaN elsewhere), mask, seconds."""
    from core.passes.vndf import sample_reflection_np, smith_g1
    t0 = time.perf_counter()
    fac = Facets(frame, slab)
    h, w = fac.h, fac.w
    if mask is None:
        from core.config import SSSRConfig
        mask = frame.roughness < SSSRConfig().roughness_threshold
    mask = np.asarray(mask, bool) & frame.reflective
    env = frame.environment_light(1.0, radiance_clamp).astype(np.float64)
    alpha = frame.roughness.astype(np.float64) ** 2
    mirror = mask & (alpha < MIRROR_ALPHA)
    rough = mask & ~mirror
    out = np.zeros((h, w, 3))
    frac = np.zeros((h, w))
    hit_px = np.full((h, w, 2), np.nan)
    view_dir = (np.broadcast_to(np.array([0.0, 0.0, -1.0]), fac.C.shape) if fac.ortho
                else fac.C / np.maximum(np.linalg.norm(fac.C, axis=-1, keepdims=True), 1e-30))

    def shoot(sel, l):
        rows, cols = sel
        hit, p, tex = march(fac, fac.C[rows, cols], l, np.stack([rows, cols], -1), thickness, engine)
        rad = np.where(hit[:, None], fetch_radiance(fac, p, tex), env)
        return hit, p, rad

    sel = np.nonzero(mirror)
    if sel[0].size:
        v = view_dir[sel]
        n = fac.N[sel]
        l = v - 2.0 * np.sum(v * n, axis=1, keepdims=True) * n
        hit, p, rad = shoot(sel, l)
        out[sel] = rad
        frac[sel] = hit
        px, py, _ = fac.project(p)
        hit_px[sel] = np.where(hit[:, None], np.stack([px, py], -1), np.nan)
    sel = np.nonzero(rough)
    if sel[0].size and samples > 0:
        v, n, a = view_dir[sel], fac.N[sel], alpha[sel]
        seq = _r2(samples)
        shift = np.random.default_rng(seed).random((sel[0].size, 2))
        sw = np.zeros(sel[0].size)
        swl = np.zeros((sel[0].size, 3))
        swh = np.zeros(sel[0].size)
        # sampled in world space, as tools/study.py's lobe reference (the tangent frame depends on the space)
        vw, nw = fac.camera.direction_to_world(v), fac.camera.direction_to_world(n)
        for k in range(samples):
            u = np.mod(seq[k][None, :] + shift, 1.0)
            lw, _ = sample_reflection_np(vw, nw, a, u[:, 0], u[:, 1])
            l = fac.camera.direction_to_view(lw)
            cos_l = np.sum(l * n, axis=1)
            wgt = np.where(cos_l > 0, smith_g1(np.clip(cos_l, 1e-6, 1.0), a), 0.0)
            hit, _, rad = shoot(sel, l)
            sw += wgt
            swl += wgt[:, None] * rad
            swh += wgt * hit
        ok = sw > 0
        safe = np.where(ok, sw, 1.0)
        out[sel] = np.where(ok[:, None], swl / safe[:, None], env)
        frac[sel] = np.where(ok, swh / safe, 0.0)
    return {"radiance": out.astype(np.float32), "on_screen_fraction": frac.astype(np.float32),
            "on_screen": mask & (frac > 0.5), "mirror": mirror, "hit_pixel": hit_px.astype(np.float32),
            "mask": mask, "samples": int(samples), "thickness": float(thickness),
            "seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    from tools import analytic, metrics
    w, h = 480, 270
    scene, cam = analytic.mirror_wall_scene(), analytic.mirror_wall_camera(w, h)
    frame = analytic.render(scene, cam)
    gt = analytic.mirror_ground_truth(scene, cam)
    res = trace_frame(frame)
    on = res["on_screen"] & gt["on_screen"]
    err = np.nanmax(np.abs(res["hit_pixel"] - gt["hit_pixel"])[on]) if on.any() else 0.0
    print(f"mirror_wall {w}x{h}: {res['mask'].sum()} pixels in {res['seconds']:.1f} s, on screen "
          f"{on.sum()}, RMSE vs exact (on screen) {metrics.rmse(res['radiance'], gt['radiance'], on):.4f}, "
          f"max hit-pixel error {err:.4f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
