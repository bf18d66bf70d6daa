"""Temporal resolve of the reflection denoiser: reproject, reject disocclusions, clip, accumulate,
estimate temporal variance (DN1.0 ResolveTemporal in the 2020 spatial -> temporal -> blur chain,
with the DN1.2 parts that do better, marked "DN1.2" below).

Per needs_denoiser pixel c (view depth d, world normal n, perceptual roughness r, alpha = r^2):

1. Two history positions (continuous pixel coords in the previous frame):
   * surface: prev = (col + 0.5 + dx, row + 0.5 + dy) from frame.motion (None: static, dx = dy = 0);
   * hit (parallax): the camera ray to c extended by the hit distance ray_length (a virtual point
     behind the reflector), projected with history.camera. Only for r < hit_reprojection_roughness.
2. Each position is sampled bilinearly; every one of the 4 texels gets the DN1.2 disocclusion
   factor F_i = exp(-1.4 |1 - max(0, n.n_i)|) * exp(-1.0 |z_i - z_e| / z_e), times a roughness stop
   1 - smoothstep(0.01, 0.1, |r - r_i|) (SSSR1.0's roughness weight), and counts only if F_i > 0.45
   (DN1.2's edge slow path, done always); F is the weighted geometric mean of the accepted
   texels' factors (one exp per fetch; DN1.2 takes F of the bilinear normal and depth). z_e is the depth the history should have there: the
   previous camera's ray through the position intersected with c's tangent plane. DN1.2 compares
   with the current depth, which rejects valid history when the camera moves along its axis.
   Texels outside the image or without history (sample count 0) count 0. F = weighted mean F_i.
3. Choice (DN1.2 rule): hit if r < hit_reprojection_roughness, its F >= 0.9, normal similarity
   > 0.9999, similarity + 1e-3 > surface similarity, and |r_hit - r| < |r_surf - r| + 1e-3;
   else surface if its F >= 0.9; else the history is rejected (disocclusion / off screen).
4. Clip (DN1.2's ClipAABB toward the box centre, which keeps hue better than a per-channel clamp):
   box = mean +- clip_box_scale * std over the glossy pixels of the 3x3 neighbourhood of the
   current (spatial) result (DN1.0's box). The clipped history lies on the segment between the box
   mean and the history, so the blend below stays a convex combination of its inputs.
5. Accumulate (DN1.2 sample count): n = min(cap, n_hist * F + 1), cap = min(max_history_samples,
   max(8, max_history_samples * (1 - exp(-100 alpha)))); history weight
   h = min(1 - 1/n, temporal_stability): a running mean while the history is short, capped by the
   DN1.0 stability factor once converged. out = lerp(current, clipped history, h).
6. Temporal variance (DN1.2's squared relative luminance difference, against the *unclipped*
   reprojected history so a changed reflection is seen even though the clip already hides it):
   v = (|L(out) - L(hist)| / max(L(out), L(hist), temporal_variance_luminance_floor))^2.
   Rejected history -> out = current, n = 1, v = 1 (DN1.2: forces rays next frame).
   Compared with cfg.temporal_variance_threshold by the next frame's classification.

First frame (history None), a history of another size, or an unrelated camera (everything rejected):
out = current, n = 1, v = 1 for denoised pixels, like a full-frame disocclusion, so frame 2 traces
at full rate. Mirrors pass through (n = 1, v = 0; they trace every frame anyway) but are stored.
Non-glossy pixels pass through with n = 0 (no history).

History storage (30 bytes/pixel): radiance float32 RGB, normal snorm16 xyz, roughness unorm16,
depth float32, sample count uint16 fixed point (x64), variance float32. The function returns a
NEW history; its radiance and variance arrays are also the returned radiance and variance, marked
read-only so nothing downstream can modify the history in place.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
from numba import njit, prange

from .buffers import TILE, Classification
from .camera import Camera, unproject_point
from .config import SSSRConfig
from .denoise_common import SAMPLE_SCALE, SNORM16, UNORM16, check_tiles, exp_neg, f32c, smoothstep
from .schedule import balanced_order

DISOCCLUSION_NORMAL_WEIGHT = 1.4   # DN1.2
DISOCCLUSION_DEPTH_WEIGHT = 1.0    # DN1.2
DISOCCLUSION_THRESHOLD = 0.9       # DN1.2
TEXEL_THRESHOLD = 0.45             # DN1.2 edge path: texels below this F get no bilinear weight
TEXEL_EXPONENT = float(-np.log(TEXEL_THRESHOLD))
NORMAL_SIMILARITY_THRESHOLD = 0.9999  # DN1.2 parallax choice
ROUGHNESS_STOP = (0.01, 0.1)
INV_SNORM16 = 1.0 / SNORM16
INV_UNORM16 = 1.0 / UNORM16
INV_SAMPLE_SCALE = 1.0 / SAMPLE_SCALE       # SSSR1.0 temporal roughness weight, on perceptual roughness
# per-band counters
_C_TOUCHED, _C_HIT, _C_SURFACE, _C_REJECTED, _C_OFFSCREEN = range(5)


@dataclass(frozen=True)
class TemporalHistory:
    """What the temporal resolve carries from one frame to the next (ping-pong: never mutated)."""
    radiance: np.ndarray      # (H, W, 3) float32 temporal output (pre-blur, as FFX)
    normal: np.ndarray        # (H, W, 3) int16 snorm world normal
    roughness: np.ndarray     # (H, W) uint16 unorm perceptual roughness
    depth: np.ndarray         # (H, W) float32 view depth
    sample_count: np.ndarray  # (H, W) uint16, samples * SAMPLE_SCALE; 0 = no history
    variance: np.ndarray      # (H, W) float32 temporal variance
    camera: Camera
    frame_number: int

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.depth.shape)

    def samples(self) -> np.ndarray:
        return self.sample_count.astype(np.float32) / SAMPLE_SCALE

    def normals(self) -> np.ndarray:
        return self.normal.astype(np.float32) / SNORM16

    def roughness_values(self) -> np.ndarray:
        return self.roughness.astype(np.float32) / UNORM16

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.radiance, self.normal, self.roughness, self.depth,
                                      self.sample_count, self.variance))


_unproject = unproject_point  # one scalar unproject for every kernel (core/camera.py)


# ---- small matrix helpers (float64 scalars) ---------------------------------------------------
@njit(cache=True, inline="always")
def _xform(m, x, y, z):
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3],
            m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3],
            m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3])


@njit(cache=True, inline="always")
def _to_pixel(m, x, y, z, w, h):
    """World point -> previous frame's continuous pixel coords; NaN when behind the camera."""
    cx = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
    cy = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
    cw = m[3, 0] * x + m[3, 1] * y + m[3, 2] * z + m[3, 3]
    if not (cw > 1e-12):
        return np.nan, np.nan
    return (cx / cw + 1.0) * 0.5 * w, (1.0 - cy / cw) * 0.5 * h


@njit(cache=True, inline="always")
def _sample_history(px, py, wx, wy, wz, nwx, nwy, nwz, r,
                    pproj, pw2c, hw, hh, h_rad, h_nrm, h_rough, h_depth, h_samp, h_var):
    """Bilinear, disocclusion-weighted history fetch at prev pixel (px, py).

    Returns (ok, F, R, G, B, samples, variance, normal similarity, roughness)."""
    fail = (False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0)
    if not (px >= 0.0 and py >= 0.0 and px < hw and py < hh):  # also False for NaN
        return fail
    # expected history depth: previous camera ray through (px, py) meets the tangent plane of c
    pvx, pvy, pvz = _xform(pw2c, wx, wy, wz)
    nvx = pw2c[0, 0] * nwx + pw2c[0, 1] * nwy + pw2c[0, 2] * nwz
    nvy = pw2c[1, 0] * nwx + pw2c[1, 1] * nwy + pw2c[1, 2] * nwz
    nvz = pw2c[2, 0] * nwx + pw2c[2, 1] * nwy + pw2c[2, 2] * nwz
    ax, ay, az = _unproject(pproj, px, py, 0.0, hw, hh)
    bx, by, bz = _unproject(pproj, px, py, 1.0, hw, hh)
    den = nvx * (bx - ax) + nvy * (by - ay) + nvz * (bz - az)
    z_e = -pvz
    if abs(den) > 1e-4:
        t = (nvx * (pvx - ax) + nvy * (pvy - ay) + nvz * (pvz - az)) / den
        if t > 0.0 and t < 4.0 * z_e + 1.0:  # a grazing plane would send it to infinity
            z_e = t
    if not (z_e > 1e-6):
        return fail
    fx = px - 0.5
    fy = py - 0.5
    x0 = int(np.floor(fx))
    y0 = int(np.floor(fy))
    tx = fx - x0
    ty = fy - y0
    inv_ze = 1.0 / z_e
    sw = 0.0
    se = 0.0
    sgr = 0.0
    sr = 0.0
    sg = 0.0
    sb = 0.0
    sn = 0.0
    ss = 0.0
    srr = 0.0
    for k in range(4):
        qx = x0 + (k & 1)
        qy = y0 + (k >> 1)
        if qx < 0 or qy < 0 or qx >= hw or qy >= hh:
            continue
        if h_samp[qy, qx] == 0:
            continue
        bw = (tx if (k & 1) else 1.0 - tx) * (ty if (k >> 1) else 1.0 - ty)
        if bw <= 0.0:
            continue
        # snorm16 normals are unit to 3e-5: no renormalisation needed for these thresholds
        sim = (nwx * h_nrm[qy, qx, 0] + nwy * h_nrm[qy, qx, 1] + nwz * h_nrm[qy, qx, 2]) * INV_SNORM16
        e = (DISOCCLUSION_NORMAL_WEIGHT * abs(1.0 - max(0.0, sim))
             + DISOCCLUSION_DEPTH_WEIGHT * min(abs(float(h_depth[qy, qx]) - z_e) * inv_ze, 100.0))
        rq = h_rough[qy, qx] * INV_UNORM16
        dr = abs(rq - r)
        g = 1.0
        if dr > ROUGHNESS_STOP[0]:
            g = 1.0 - smoothstep(ROUGHNESS_STOP[0], ROUGHNESS_STOP[1], dr)
            if g * exp_neg(e) <= TEXEL_THRESHOLD:
                continue
        elif e >= TEXEL_EXPONENT:  # exp(-e) <= TEXEL_THRESHOLD without the exp
            continue
        sw += bw
        se += bw * e
        sgr += bw * g
        sr += bw * h_rad[qy, qx, 0]
        sg += bw * h_rad[qy, qx, 1]
        sb += bw * h_rad[qy, qx, 2]
        sn += bw * (h_samp[qy, qx] * INV_SAMPLE_SCALE)
        ss += bw * sim
        srr += bw * rq
    if sw < 1e-3:
        return fail
    inv = 1.0 / sw
    # F: weighted geometric mean of the texels' factors (one exp per fetch instead of four)
    f = exp_neg(se * inv) * (sgr * inv)
    return (True, f, sr * inv, sg * inv, sb * inv, sn * inv, 0.0, ss * inv, srr * inv)


@njit(cache=True, parallel=True)
def _temporal_kernel(rad, ray_len, depth, normal, rough, alpha, glossy, mirror, needs, tiles,
                     motion, has_motion, has_hist, cproj, c2w, pw2n, pw2c, pproj,
                     h_rad, h_nrm, h_rough, h_depth, h_samp, h_var,
                     hit_rough, clip_scale, stability, max_samples, lum_floor,
                     o_rad, o_nrm, o_rough, o_depth, o_samp, o_var, bands):
    h, w = depth.shape
    th = tiles.shape[0]
    counts = np.zeros((th, 5), np.int64)
    one = np.uint16(SAMPLE_SCALE)
    for band in prange(th):
        ty = bands[band]  # bands dealt evenly to the threads (core/schedule.py)
        for y in range(ty * TILE, min(ty * TILE + TILE, h)):
            for x in range(w):
                # guide channels of the new history
                for c in range(3):
                    v = min(max(float(normal[y, x, c]), -1.0), 1.0)
                    o_nrm[y, x, c] = np.int16(np.floor(v * SNORM16 + 0.5))
                o_rough[y, x] = np.uint16(min(max(float(rough[y, x]), 0.0), 1.0) * UNORM16 + 0.5)
                o_depth[y, x] = depth[y, x]
                r0 = rad[y, x, 0]
                g0 = rad[y, x, 1]
                b0 = rad[y, x, 2]
                o_rad[y, x, 0] = r0
                o_rad[y, x, 1] = g0
                o_rad[y, x, 2] = b0
                o_var[y, x] = 0.0
                o_samp[y, x] = one if glossy[y, x] else np.uint16(0)
                if not (needs[y, x] and tiles[ty, x >> 3]) or mirror[y, x]:
                    continue
                counts[ty, _C_TOUCHED] += 1
                if not has_hist:
                    o_var[y, x] = 1.0
                    counts[ty, _C_REJECTED] += 1
                    continue
                d = float(depth[y, x])
                pcx = x + 0.5
                pcy = y + 0.5
                vx, vy, vz = _unproject(cproj, pcx, pcy, d, w, h)
                wx, wy, wz = _xform(c2w, vx, vy, vz)
                nwx = float(normal[y, x, 0])
                nwy = float(normal[y, x, 1])
                nwz = float(normal[y, x, 2])
                rc = float(rough[y, x])
                # surface reprojection
                if has_motion:
                    spx = pcx + motion[y, x, 0]
                    spy = pcy + motion[y, x, 1]
                else:
                    spx = pcx
                    spy = pcy
                s_ok, s_f, s_r, s_g, s_b, s_n, s_v, s_sim, s_rr = _sample_history(
                    spx, spy, wx, wy, wz, nwx, nwy, nwz, rc, pproj, pw2c, w, h,
                    h_rad, h_nrm, h_rough, h_depth, h_samp, h_var)
                s_ok = s_ok and s_f >= DISOCCLUSION_THRESHOLD
                use_hit = False
                k_f = 0.0
                k_r = 0.0
                k_g = 0.0
                k_b = 0.0
                k_n = 0.0
                if rc < hit_rough and ray_len[y, x] > 0.0:
                    # hit (parallax) reprojection: virtual point ray_length behind the surface
                    ox, oy, oz = _unproject(cproj, pcx, pcy, 0.0, w, h)
                    dx = vx - ox
                    dy = vy - oy
                    dz = vz - oz
                    ld = np.sqrt(dx * dx + dy * dy + dz * dz)
                    if ld > 1e-12:
                        t = float(ray_len[y, x]) / ld
                        hx, hy, hz = _xform(c2w, vx + dx * t, vy + dy * t, vz + dz * t)
                        hpx, hpy = _to_pixel(pw2n, hx, hy, hz, w, h)
                        h_ok, h_f, h_r, h_g, h_b, h_n, h_v, h_sim, h_rr = _sample_history(
                            hpx, hpy, wx, wy, wz, nwx, nwy, nwz, rc, pproj, pw2c, w, h,
                            h_rad, h_nrm, h_rough, h_depth, h_samp, h_var)
                        if h_ok and h_f >= DISOCCLUSION_THRESHOLD and h_sim > NORMAL_SIMILARITY_THRESHOLD:
                            s_sim_c = s_sim if s_ok else -1.0
                            s_dr = abs(s_rr - rc) if s_ok else 1e30
                            if h_sim + 1e-3 > s_sim_c and abs(h_rr - rc) < s_dr + 1e-3:
                                use_hit = True
                                k_f, k_r, k_g, k_b, k_n = h_f, h_r, h_g, h_b, h_n
                if use_hit:
                    counts[ty, _C_HIT] += 1
                elif s_ok:
                    counts[ty, _C_SURFACE] += 1
                    k_f, k_r, k_g, k_b, k_n = s_f, s_r, s_g, s_b, s_n
                else:
                    o_var[y, x] = 1.0
                    counts[ty, _C_REJECTED] += 1
                    if not (spx >= 0.0 and spy >= 0.0 and spx < w and spy < h):
                        counts[ty, _C_OFFSCREEN] += 1
                    continue
                # 3x3 clip box of the current result over glossy pixels
                m0 = 0.0
                m1 = 0.0
                m2 = 0.0
                q0 = 0.0
                q1 = 0.0
                q2 = 0.0
                cnt = 0
                for j in range(-1, 2):
                    qy = y + j
                    if qy < 0 or qy >= h:
                        continue
                    for i in range(-1, 2):
                        qx = x + i
                        if qx < 0 or qx >= w or not glossy[qy, qx]:
                            continue
                        a = float(rad[qy, qx, 0])
                        b = float(rad[qy, qx, 1])
                        e = float(rad[qy, qx, 2])
                        m0 += a
                        m1 += b
                        m2 += e
                        q0 += a * a
                        q1 += b * b
                        q2 += e * e
                        cnt += 1
                inv_c = 1.0 / cnt  # >= 1: the centre is glossy
                m0 *= inv_c
                m1 *= inv_c
                m2 *= inv_c
                e0 = clip_scale * np.sqrt(max(q0 * inv_c - m0 * m0, 0.0)) + 1e-7 * (1.0 + m0)
                e1 = clip_scale * np.sqrt(max(q1 * inv_c - m1 * m1, 0.0)) + 1e-7 * (1.0 + m1)
                e2 = clip_scale * np.sqrt(max(q2 * inv_c - m2 * m2, 0.0)) + 1e-7 * (1.0 + m2)
                p0 = k_r - m0
                p1 = k_g - m1
                p2 = k_b - m2
                ratio = max(abs(p0) / e0, max(abs(p1) / e1, abs(p2) / e2))
                if ratio > 1.0:
                    inv_r = 1.0 / ratio
                    c0 = m0 + p0 * inv_r
                    c1 = m1 + p1 * inv_r
                    c2 = m2 + p2 * inv_r
                else:
                    c0 = k_r
                    c1 = k_g
                    c2 = k_b
                # accumulate
                cap = min(max_samples, max(8.0, max_samples * (1.0 - np.exp(-100.0 * alpha[y, x]))))
                n = min(cap, k_n * k_f + 1.0)
                hw_ = min(1.0 - 1.0 / n, stability)
                f0 = float(r0)
                f1 = float(g0)
                f2 = float(b0)
                out0 = f0 + hw_ * (c0 - f0)
                out1 = f1 + hw_ * (c1 - f1)
                out2 = f2 + hw_ * (c2 - f2)
                # rounding guard: stay between the current value and the clipped history
                out0 = min(max(out0, min(f0, c0)), max(f0, c0))
                out1 = min(max(out1, min(f1, c1)), max(f1, c1))
                out2 = min(max(out2, min(f2, c2)), max(f2, c2))
                o_rad[y, x, 0] = np.float32(out0)
                o_rad[y, x, 1] = np.float32(out1)
                o_rad[y, x, 2] = np.float32(out2)
                o_samp[y, x] = np.uint16(n * SAMPLE_SCALE + 0.5)
                lo = 0.299 * out0 + 0.587 * out1 + 0.114 * out2
                lh = 0.299 * k_r + 0.587 * k_g + 0.114 * k_b
                den = max(max(lo, lh), lum_floor)
                rel = abs(lo - lh) / den
                o_var[y, x] = np.float32(min(rel * rel, 1.0))
    return counts.sum(axis=0)


_EMPTY_HIST = None


def _empty_history_arrays():
    global _EMPTY_HIST
    if _EMPTY_HIST is None:
        _EMPTY_HIST = (np.zeros((1, 1, 3), np.float32), np.zeros((1, 1, 3), np.int16),
                       np.zeros((1, 1), np.uint16), np.zeros((1, 1), np.float32),
                       np.zeros((1, 1), np.uint16), np.zeros((1, 1), np.float32))
    return _EMPTY_HIST


def history_usable(history: Optional[TemporalHistory], h: int, w: int) -> Optional[str]:
    """None when the history can be reprojected into an (h, w) frame, else why not."""
    if history is None:
        return "no history (first frame)"
    if history.shape != (h, w) or history.camera.width != w or history.camera.height != h:
        return f"history is {history.shape[1]}x{history.shape[0]}, frame is {w}x{h}"
    return None


def resolve_temporal(radiance: np.ndarray, ray_length: np.ndarray, frame, classification: Classification,
                     history: Optional[TemporalHistory], cfg: SSSRConfig):
    """Temporal resolve. Returns (radiance (H, W, 3) float32, variance (H, W) float32,
    new_history, stats); radiance and variance are the new history's (read-only) arrays."""
    t0 = time.perf_counter()
    h, w = frame.depth.shape
    rad = f32c(radiance)
    if rad.shape != (h, w, 3):
        raise ValueError(f"radiance has shape {rad.shape}, expected {(h, w, 3)}.")
    rlen = f32c(ray_length) if ray_length is not None else np.zeros((h, w), np.float32)
    tiles = check_tiles(classification.tile_needs_denoiser, h, w)
    why_not = history_usable(history, h, w)
    cam = frame.camera
    if why_not is None:
        prev = history.camera
        hist = (history.radiance, history.normal, history.roughness, history.depth,
                history.sample_count, history.variance)
        pw2n, pw2c, pproj = prev.world_to_ndc, prev.world_to_camera, prev.projection
    else:
        hist = _empty_history_arrays()
        pw2n = pw2c = pproj = np.eye(4)
    motion = frame.motion
    has_motion = motion is not None
    motion_arr = f32c(motion) if has_motion else np.zeros((1, 1, 2), np.float32)
    o_rad = np.empty((h, w, 3), np.float32)
    o_nrm = np.empty((h, w, 3), np.int16)
    o_rough = np.empty((h, w), np.uint16)
    o_depth = np.empty((h, w), np.float32)
    o_samp = np.empty((h, w), np.uint16)
    o_var = np.empty((h, w), np.float32)
    counts = _temporal_kernel(
        rad, rlen, f32c(frame.depth), f32c(frame.normal), f32c(frame.roughness), f32c(classification.alpha),
        np.ascontiguousarray(classification.glossy, np.bool_), np.ascontiguousarray(classification.mirror, np.bool_),
        np.ascontiguousarray(classification.needs_denoiser, np.bool_), tiles, motion_arr, has_motion,
        why_not is None, np.ascontiguousarray(cam.projection), np.ascontiguousarray(cam.camera_to_world),
        np.ascontiguousarray(pw2n, np.float64), np.ascontiguousarray(pw2c, np.float64),
        np.ascontiguousarray(pproj, np.float64), *hist,
        float(cfg.hit_reprojection_roughness), float(cfg.clip_box_scale), float(cfg.temporal_stability),
        float(cfg.max_history_samples), float(cfg.temporal_variance_luminance_floor),
        o_rad, o_nrm, o_rough, o_depth, o_samp, o_var, balanced_order(tiles.shape[0]))
    for a in (o_rad, o_nrm, o_rough, o_depth, o_samp, o_var):
        a.setflags(write=False)
    new_history = TemporalHistory(o_rad, o_nrm, o_rough, o_depth, o_samp, o_var, cam, int(frame.frame_number))
    touched = int(counts[_C_TOUCHED])
    stats = {"pixels": touched, "hit_reprojected": int(counts[_C_HIT]),
             "surface_reprojected": int(counts[_C_SURFACE]), "rejected": int(counts[_C_REJECTED]),
             "offscreen": int(counts[_C_OFFSCREEN]), "history": "used" if why_not is None else why_not,
             "history_bytes": new_history.nbytes, "ms": (time.perf_counter() - t0) * 1e3}
    return o_rad, o_var, new_history, stats
