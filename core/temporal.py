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
   box = mean +- clip_box_scale * sqrt(std^2 + nu_hist * mean^2) per channel, mean and std over the
   glossy pixels of the 3x3 neighbourhood of the current (spatial) result (DN1.0's box) and nu_hist
   the reprojected history's noise estimate (step 7). Why: the spatial result is correlated over its
   7x7 footprint, so its 3x3 std is far below its real frame-to-frame noise; DN1.0's box then clips
   valid static history toward the noisy current value every frame and accumulation stalls (frame 8
   error 0.63 of frame 1's with DN1.0's box, 0.54 with no box at all). DN1.2 widens its box the same
   way, with moments over 9x9 and its per-pixel variance; SSSR1.0 used 8x the box for a static
   reprojection. Here the width follows the measured noise, so a real change (several noise
   widths) is still clipped. The clipped history lies on the segment between the box mean and the
   history, so the blend below stays a convex combination of its inputs.
5. Accumulate (DN1.2 sample count): n = min(cap, n_hist * F + 1), cap = min(max_history_samples,
   max(8, max_history_samples * (1 - exp(-100 alpha)))); history weight
   h = min(1 - 1/n, temporal_stability): a running mean while the history is short, capped by the
   DN1.0 stability factor once converged. out = lerp(current, clipped history, h).
6. Temporal variance (DN1.2's squared relative luminance difference, against the *unclipped*
   reprojected history so a changed reflection is seen even though the clip already hides it):
   v = (|L(out3) - L(hist)| / max(L(out3), L(hist), temporal_variance_luminance_floor))^2, where
   out3 is the blend of step 5 with the history clipped to DN1.0's plain 3x3 box (clip_box_scale *
   std): a change detector as sensitive as DN1.0's, independent of the wider blend box of step 4
   (DN1.0 also derived its variance bit from its own comparison, not from the blend).
   Rejected history -> out = current, n = 1, v = 1 (DN1.2: forces rays next frame).
   Compared with cfg.temporal_variance_threshold by the next frame's classification.
7. Noise estimate (the role of DN1.2's variance buffer and SVGF's temporal moments, on the same
   relative scale as v): nu = lerp(nu_hist, d^2, 1/n) with d = max over channels of
   |current - clipped history| / max((current + clipped history) / 2, luminance floor), capped at
   NOISE_MAX; started (n = 1) from the relative 3x3 variance of the current result. sqrt(nu / n) * L
   is then the expected error of the accumulated result, which the spatial resolve (next frame) and
   the blur use as a radiance edge stop (core/spatial.py, core/blur.py).

First frame (history None), a history of another size, or an unrelated camera (everything rejected):
out = current, n = 1, v = 1 for denoised pixels, like a full-frame disocclusion, so frame 2 traces
at full rate. Mirrors pass through (n = 1, v = 0; they trace every frame anyway) but are stored.
Non-glossy pixels pass through with n = 0 (no history) and zeros in the normal, roughness and depth
channels, which nothing reads where n = 0 (saves the packing of about half the frame).

Layout: per row, the fetches and the choice (steps 1-3) run per pixel; the 3x3 boxes of the row's
reprojected pixels then come from per-column sums over the three rows (_row_box3: each column
serves three pixels, loads selected rather than branched over; 136 -> 126 ms single-threaded);
steps 4-7 for each run of reprojected pixels then run as lanes (the results of the pixel pass
stored per row, the arithmetic without branches, float16 codes included), which LLVM vectorises:
145 -> 135 ms single-threaded on the bench frame, bit-identical. Its fourteen divisions and six
square roots per pixel were most of the scalar tail's 63 ms. The box sums are float64: Numba's
float() of a float32 stays float32, and float32 squares had lost the std of smooth areas.

History storage (24 bytes/pixel): radiance float32 RGB (12), normal and roughness packed in one
uint32 (4: octahedral normal 11 + 11 bits, measured at most 1.9e-3 rad off, n.n' > 0.999998;
roughness 10 bits, +-5e-4), depth bfloat16 (2: float32's range, relative rounding <= 2^-8, 0.4 %,
which moves the disocclusion factor of step 2 by at most 0.4 % where 10 % decides; it was float32,
and the 2 bytes bring the denoiser's peak under 64 B/px), sample count uint16 fixed point x64 (2), variance
float16 (2: [0, 1], relative error <= 2^-11, 0.05 %, far below the 0.002 threshold it is compared
with) and noise float16 (2). Numba has no float16, so the kernel writes their bits through a
uint16 view (denoise_common.f16_bits). The function returns a NEW history; its radiance and
variance arrays are also the returned radiance (float32) and variance (float16), marked read-only
so nothing downstream can modify the history in place.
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
from .denoise_common import (NOISE_MAX, SAMPLE_SCALE, bf16_bits, bf16_value, check_tiles, decode_bf16,
                             decode_normal_roughness, exp_neg, f16_bits, f16_code, f16_value, f32c,
                             luminance, smoothstep)
from .schedule import balanced_order

DISOCCLUSION_NORMAL_WEIGHT = 1.4   # DN1.2
DISOCCLUSION_DEPTH_WEIGHT = 1.0    # DN1.2
DISOCCLUSION_THRESHOLD = 0.9       # DN1.2
TEXEL_THRESHOLD = 0.45             # DN1.2 edge path: texels below this F get no bilinear weight
TEXEL_EXPONENT = float(-np.log(TEXEL_THRESHOLD))
NORMAL_SIMILARITY_THRESHOLD = 0.9999  # DN1.2 parallax choice
ROUGHNESS_STOP = (0.01, 0.1)       # SSSR1.0 temporal roughness weight, on perceptual roughness
INV_SAMPLE_SCALE = 1.0 / SAMPLE_SCALE
# lane rows of the temporal tail (_temporal_kernel): inputs and results
(_L_KR, _L_KG, _L_KB, _L_KN, _L_NU, _L_CAP, _L_F0, _L_F1, _L_F2, _L_M0, _L_M1, _L_M2, _L_T0, _L_T1,
 _L_T2, _L_COUNT) = range(16)
_RES_R, _RES_G, _RES_B, _RES_N, _RES_VAR, _RES_NU, _RES_COUNT = range(7)
# per-band counters
_C_TOUCHED, _C_HIT, _C_SURFACE, _C_REJECTED, _C_OFFSCREEN = range(5)


@dataclass(frozen=True)
class TemporalHistory:
    """What the temporal resolve carries from one frame to the next (ping-pong: never mutated)."""
    radiance: np.ndarray          # (H, W, 3) float32 temporal output (pre-blur, as FFX)
    normal_roughness: np.ndarray  # (H, W) uint32: octahedral normal 11+11 bits, roughness 10 bits
    depth: np.ndarray             # (H, W) uint16: view depth as bfloat16 bits (depths() decodes)
    sample_count: np.ndarray      # (H, W) uint16, samples * SAMPLE_SCALE; 0 = no history
    variance: np.ndarray          # (H, W) float16 temporal variance (fed to classification)
    noise: np.ndarray             # (H, W) float16 relative noise variance of the input (step 7)
    camera: Camera
    frame_number: int

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.depth.shape)

    def depths(self) -> np.ndarray:
        return decode_bf16(self.depth)

    def samples(self) -> np.ndarray:
        return self.sample_count.astype(np.float32) / SAMPLE_SCALE

    def normals(self) -> np.ndarray:
        return decode_normal_roughness(self.normal_roughness)[0]

    def roughness_values(self) -> np.ndarray:
        return decode_normal_roughness(self.normal_roughness)[1]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.radiance, self.normal_roughness, self.depth, self.sample_count,
                                      self.variance, self.noise))


_unproject = unproject_point  # one scalar unproject for every kernel (core/camera.py)


# ---- small matrix helpers (float64 scalars) ---------------------------------------------------
@njit(cache=True, error_model="numpy", inline="always")
def _xform(m, x, y, z):
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3],
            m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3],
            m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3])


@njit(cache=True, error_model="numpy", inline="always")
def _to_pixel(m, x, y, z, w, h):
    """World point -> previous frame's continuous pixel coords; NaN when behind the camera."""
    cx = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
    cy = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
    cw = m[3, 0] * x + m[3, 1] * y + m[3, 2] * z + m[3, 3]
    if not (cw > 1e-12):
        return np.nan, np.nan
    return (cx / cw + 1.0) * 0.5 * w, (1.0 - cy / cw) * 0.5 * h


@njit(cache=True, error_model="numpy", inline="always")
def _unpack_nr(b):
    """uint32 -> (nx, ny, nz, roughness) (_pack_nr; NumPy twin: denoise_common.decode_normal_roughness)."""
    u = (b & 0x7FF) * (2.0 / 2047.0) - 1.0
    v = ((b >> 11) & 0x7FF) * (2.0 / 2047.0) - 1.0
    r = ((b >> 22) & 0x3FF) * (1.0 / 1023.0)
    z = 1.0 - abs(u) - abs(v)
    if z < 0.0:
        uu = (1.0 - abs(v)) * (1.0 if u >= 0.0 else -1.0)
        v = (1.0 - abs(u)) * (1.0 if v >= 0.0 else -1.0)
        u = uu
    # |(u, v, z)| >= 1/sqrt(3) on the octahedron; float32 square root and division (relative error
    # ~1e-7, far below the 11-bit quantisation): 4 or 8 per pixel, the fetch's costliest part
    inv = float(np.float32(1.0) / np.sqrt(np.float32(u * u + v * v + z * z)))
    return u * inv, v * inv, z * inv, r


@njit(cache=True, error_model="numpy", inline="always")
def _pack_nr(nx, ny, nz, r):
    l1 = abs(nx) + abs(ny) + abs(nz)
    if not (l1 > 1e-20):  # no normal (sky / sanitised): store +z
        nx, ny, nz, l1 = 0.0, 0.0, 1.0, 1.0
    il = 1.0 / l1
    u = nx * il
    v = ny * il
    if nz < 0.0:
        uu = (1.0 - abs(v)) * (1.0 if u >= 0.0 else -1.0)
        v = (1.0 - abs(u)) * (1.0 if v >= 0.0 else -1.0)
        u = uu
    ui = np.uint32(min(max(u * 0.5 + 0.5, 0.0), 1.0) * 2047.0 + 0.5)
    vi = np.uint32(min(max(v * 0.5 + 0.5, 0.0), 1.0) * 2047.0 + 0.5)
    ri = np.uint32(min(max(r, 0.0), 1.0) * 1023.0 + 0.5)
    return ui | (vi << np.uint32(11)) | (ri << np.uint32(22))


@njit(cache=True, error_model="numpy", inline="always")
def _sample_history(px, py, wx, wy, wz, nwx, nwy, nwz, r,
                    pproj, pw2c, hw, hh, h_rad, h_nr, h_depth, h_samp, h_nu):
    """Bilinear, disocclusion-weighted history fetch at prev pixel (px, py).

    Returns (ok, F, R, G, B, samples, noise, normal similarity, roughness)."""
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
    snu = 0.0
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
        hnx, hny, hnz, rq = _unpack_nr(h_nr[qy, qx])
        sim = nwx * hnx + nwy * hny + nwz * hnz
        e = (DISOCCLUSION_NORMAL_WEIGHT * abs(1.0 - max(0.0, sim))
             + DISOCCLUSION_DEPTH_WEIGHT * min(abs(bf16_value(h_depth[qy, qx]) - z_e) * inv_ze, 100.0))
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
        snu += bw * f16_value(h_nu[qy, qx])
    if sw < 1e-3:
        return fail
    inv = 1.0 / sw
    # F: weighted geometric mean of the texels' factors (one exp per fetch instead of four)
    f = exp_neg(se * inv) * (sgr * inv)
    return (True, f, sr * inv, sg * inv, sb * inv, sn * inv, snu * inv, ss * inv, srr * inv)


@njit(cache=True, error_model="numpy", inline="always")
def _box3(rad, glossy, x, y, w, h):
    """Mean and std per channel over the glossy pixels of the 3x3 neighbourhood (centre glossy).
    Sums in float64 (np.float64: Numba's float() of a float32 stays float32, whose squares lose
    the variance of a smooth area to cancellation: it read 0 where NumPy gives 2.4e-5 on 0.3)."""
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
            a = np.float64(rad[qy, qx, 0])
            b = np.float64(rad[qy, qx, 1])
            e = np.float64(rad[qy, qx, 2])
            m0 += a
            m1 += b
            m2 += e
            q0 += a * a
            q1 += b * b
            q2 += e * e
            cnt += 1
    inv_c = 1.0 / max(cnt, 1)
    m0 *= inv_c
    m1 *= inv_c
    m2 *= inv_c
    return (m0, m1, m2, np.sqrt(max(q0 * inv_c - m0 * m0, 0.0)), np.sqrt(max(q1 * inv_c - m1 * m1, 0.0)),
            np.sqrt(max(q2 * inv_c - m2 * m2, 0.0)))


@njit(cache=True, error_model="numpy", inline="always")
def _row_box3(rad, glossy, y, xa, xb, col, lane, taken):
    """_box3 of every taken pixel of row y (all within xa .. xb - 1, xa - 1 and xb included where in
    the image), into its lane rows: the glossy pixels' sums (r, g, b, their squares, count) over
    rows y - 1 .. y + 1 per column, then over three columns. Each column's sums serve three pixels
    and the loads are selected, not branched over: 9 loads per pixel instead of 27 checked ones
    (the same sums up to the order of the additions)."""
    h, w = glossy.shape
    ya = max(y - 1, 0)
    yb = min(y + 2, h)
    ca = max(xa - 1, 0)
    cb = min(xb + 1, w)
    for x in range(ca, cb):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        q0 = 0.0
        q1 = 0.0
        q2 = 0.0
        cnt = 0.0
        for qy in range(ya, yb):
            g = glossy[qy, x]
            a = np.float64(rad[qy, x, 0])
            b = np.float64(rad[qy, x, 1])
            c = np.float64(rad[qy, x, 2])
            a = a if g else 0.0
            b = b if g else 0.0
            c = c if g else 0.0
            s0 += a
            s1 += b
            s2 += c
            q0 += a * a
            q1 += b * b
            q2 += c * c
            cnt += 1.0 if g else 0.0
        col[0, x] = s0
        col[1, x] = s1
        col[2, x] = s2
        col[3, x] = q0
        col[4, x] = q1
        col[5, x] = q2
        col[6, x] = cnt
    for x in range(xa, xb):
        if not taken[x]:
            continue
        xl = x - 1 if x > 0 else x  # at the image's edge the missing column adds nothing:
        xr = x + 1 if x < w - 1 else x  # a flag f takes it out
        fl = 1.0 if x > 0 else 0.0
        fr = 1.0 if x < w - 1 else 0.0
        inv_c = 1.0 / max(col[6, xl] * fl + col[6, x] + col[6, xr] * fr, 1.0)
        m0 = (col[0, xl] * fl + col[0, x] + col[0, xr] * fr) * inv_c
        m1 = (col[1, xl] * fl + col[1, x] + col[1, xr] * fr) * inv_c
        m2 = (col[2, xl] * fl + col[2, x] + col[2, xr] * fr) * inv_c
        lane[_L_M0, x] = m0
        lane[_L_M1, x] = m1
        lane[_L_M2, x] = m2
        lane[_L_T0, x] = np.sqrt(max((col[3, xl] * fl + col[3, x] + col[3, xr] * fr) * inv_c - m0 * m0, 0.0))
        lane[_L_T1, x] = np.sqrt(max((col[4, xl] * fl + col[4, x] + col[4, xr] * fr) * inv_c - m1 * m1, 0.0))
        lane[_L_T2, x] = np.sqrt(max((col[5, xl] * fl + col[5, x] + col[5, xr] * fr) * inv_c - m2 * m2, 0.0))


@njit(cache=True, error_model="numpy", inline="always")
def _lo(a, b):
    return a if a < b else b  # ternaries, not min/max: Numba's min/max stop LLVM vectorising


@njit(cache=True, error_model="numpy", inline="always")
def _hi(a, b):
    return a if a > b else b


@njit(cache=True, error_model="numpy", inline="always")
def _clip_ratio(p0, p1, p2, e0, e1, e2):
    """ClipAABB's scale: 1 / max |offset / extent| when > 1, else 1 (extents > 0); branch-free
    for the lane tail."""
    ratio = _hi(abs(p0) / e0, _hi(abs(p1) / e1, abs(p2) / e2))
    return 1.0 / ratio if ratio > 1.0 else 1.0


@njit(cache=True, error_model="numpy", inline="always")
def _nu_start(rad, glossy, x, y, w, h, lum_floor):
    """Noise estimate of a pixel without history: relative variance of its 3x3 luminance."""
    m0, m1, m2, e0, e1, e2 = _box3(rad, glossy, x, y, w, h)
    r = luminance(e0, e1, e2) / max(luminance(m0, m1, m2), lum_floor)
    return min(r * r, NOISE_MAX)


@njit(cache=True, parallel=True, error_model="numpy")
def _temporal_kernel(rad, ray_len, depth, depth_bits, normal, rough, alpha, glossy, mirror, needs, tiles,
                     motion, has_motion, has_hist, cproj, c2w, pw2n, pw2c, pproj,
                     h_rad, h_nr, h_depth, h_samp, h_nu,
                     hit_rough, clip_scale, stability, max_samples, lum_floor,
                     o_rad, o_nr, o_depth, o_samp, o_var, o_nu, bands):
    h, w = depth.shape
    th = tiles.shape[0]
    counts = np.zeros((th, 5), np.int64)
    one = np.uint16(SAMPLE_SCALE)
    f16_one = f16_bits(1.0)
    for band in prange(th):
        ty = bands[band]  # bands dealt evenly to the threads (core/schedule.py)
        # the tail of step 4-7 runs as lanes over each row's runs of reprojected pixels: per pixel
        # the fetch's result, the current value and the 3x3 box (lane), then the arithmetic without
        # branches, which LLVM vectorises (res); one 2D array each, so LLVM needs one overlap check
        lane = np.empty((_L_COUNT, w))
        res = np.empty((_RES_COUNT, w))
        taken = np.empty(w, np.bool_)
        col = np.empty((7, w))
        for y in range(ty * TILE, min(ty * TILE + TILE, h)):
            x_lo = w
            x_hi = -1
            for x in range(w):
                taken[x] = False
                r0 = rad[y, x, 0]
                g0 = rad[y, x, 1]
                b0 = rad[y, x, 2]
                o_rad[y, x, 0] = r0
                o_rad[y, x, 1] = g0
                o_rad[y, x, 2] = b0
                o_var[y, x] = 0
                o_nu[y, x] = 0
                if not glossy[y, x]:
                    # no history here (n = 0): nothing reads its guide channels, store zeros
                    o_samp[y, x] = 0
                    o_nr[y, x] = 0
                    o_depth[y, x] = 0
                    continue
                # guide channels of the new history
                o_nr[y, x] = _pack_nr(float(normal[y, x, 0]), float(normal[y, x, 1]), float(normal[y, x, 2]),
                                      float(rough[y, x]))
                o_depth[y, x] = bf16_bits(depth_bits[y, x])
                o_samp[y, x] = one
                if not (needs[y, x] and tiles[ty, x >> 3]) or mirror[y, x]:
                    continue
                counts[ty, _C_TOUCHED] += 1
                if not has_hist:
                    o_var[y, x] = f16_one
                    o_nu[y, x] = f16_bits(_nu_start(rad, glossy, x, y, w, h, lum_floor))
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
                    h_rad, h_nr, h_depth, h_samp, h_nu)
                s_ok = s_ok and s_f >= DISOCCLUSION_THRESHOLD
                use_hit = False
                k_f = 0.0
                k_r = 0.0
                k_g = 0.0
                k_b = 0.0
                k_n = 0.0
                k_nu = 0.0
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
                            h_rad, h_nr, h_depth, h_samp, h_nu)
                        if h_ok and h_f >= DISOCCLUSION_THRESHOLD and h_sim > NORMAL_SIMILARITY_THRESHOLD:
                            s_sim_c = s_sim if s_ok else -1.0
                            s_dr = abs(s_rr - rc) if s_ok else 1e30
                            if h_sim + 1e-3 > s_sim_c and abs(h_rr - rc) < s_dr + 1e-3:
                                use_hit = True
                                k_f, k_r, k_g, k_b, k_n, k_nu = h_f, h_r, h_g, h_b, h_n, h_v
                if use_hit:
                    counts[ty, _C_HIT] += 1
                elif s_ok:
                    counts[ty, _C_SURFACE] += 1
                    k_f, k_r, k_g, k_b, k_n, k_nu = s_f, s_r, s_g, s_b, s_n, s_v
                else:
                    o_var[y, x] = f16_one
                    o_nu[y, x] = f16_bits(_nu_start(rad, glossy, x, y, w, h, lum_floor))
                    counts[ty, _C_REJECTED] += 1
                    if not (spx >= 0.0 and spy >= 0.0 and spx < w and spy < h):
                        counts[ty, _C_OFFSCREEN] += 1
                    continue
                # clip boxes (step 4): DN1.0's 3x3 box for the change detector, widened by the
                # history's noise estimate for the blend; the box below, the rest in the lane tail
                taken[x] = True
                x_lo = min(x_lo, x)
                x_hi = x
                lane[_L_KR, x] = k_r
                lane[_L_KG, x] = k_g
                lane[_L_KB, x] = k_b
                lane[_L_KN, x] = k_n * k_f
                lane[_L_NU, x] = min(max(k_nu, 0.0), NOISE_MAX)
                lane[_L_CAP, x] = min(max_samples, max(8.0, max_samples * (1.0 - exp_neg(100.0 * alpha[y, x]))))
                lane[_L_F0, x] = r0
                lane[_L_F1, x] = g0
                lane[_L_F2, x] = b0
            if x_hi >= 0:
                _row_box3(rad, glossy, y, x_lo, x_hi + 1, col, lane, taken)
            x = 0
            while x < w:
                if not taken[x]:
                    x += 1
                    continue
                xe = x  # a run of reprojected pixels
                while xe < w and taken[xe]:
                    xe += 1
                for i in range(np.uint64(x), np.uint64(xe)):  # unsigned: no negative-index wrap
                    k_r = lane[_L_KR, i]
                    k_g = lane[_L_KG, i]
                    k_b = lane[_L_KB, i]
                    k_nu = lane[_L_NU, i]
                    m0 = lane[_L_M0, i]
                    m1 = lane[_L_M1, i]
                    m2 = lane[_L_M2, i]
                    t0 = lane[_L_T0, i]
                    t1 = lane[_L_T1, i]
                    t2 = lane[_L_T2, i]
                    p0 = k_r - m0
                    p1 = k_g - m1
                    p2 = k_b - m2
                    s3 = _clip_ratio(p0, p1, p2, clip_scale * t0 + 1e-7 * (1.0 + m0),
                                      clip_scale * t1 + 1e-7 * (1.0 + m1), clip_scale * t2 + 1e-7 * (1.0 + m2))
                    sb_ = _clip_ratio(p0, p1, p2, clip_scale * np.sqrt(t0 * t0 + k_nu * m0 * m0) + 1e-7 * (1.0 + m0),
                                       clip_scale * np.sqrt(t1 * t1 + k_nu * m1 * m1) + 1e-7 * (1.0 + m1),
                                       clip_scale * np.sqrt(t2 * t2 + k_nu * m2 * m2) + 1e-7 * (1.0 + m2))
                    c0 = m0 + p0 * sb_
                    c1 = m1 + p1 * sb_
                    c2 = m2 + p2 * sb_
                    # accumulate (step 5)
                    n = _lo(lane[_L_CAP, i], lane[_L_KN, i] + 1.0)
                    inv_n = 1.0 / n  # n >= 1
                    hw_ = _lo(1.0 - inv_n, stability)
                    f0 = lane[_L_F0, i]
                    f1 = lane[_L_F1, i]
                    f2 = lane[_L_F2, i]
                    # rounding guard: stay between the current value and the clipped history
                    res[_RES_R, i] = _lo(_hi(f0 + hw_ * (c0 - f0), _lo(f0, c0)), _hi(f0, c0))
                    res[_RES_G, i] = _lo(_hi(f1 + hw_ * (c1 - f1), _lo(f1, c1)), _hi(f1, c1))
                    res[_RES_B, i] = _lo(_hi(f2 + hw_ * (c2 - f2), _lo(f2, c2)), _hi(f2, c2))
                    res[_RES_N, i] = n
                    # temporal variance (step 6) from the blend with the 3x3-clipped history
                    ls = luminance(f0, f1, f2)
                    l3 = luminance(m0 + p0 * s3, m1 + p1 * s3, m2 + p2 * s3)
                    lo = ls + hw_ * (l3 - ls)
                    lh = luminance(k_r, k_g, k_b)
                    rel = abs(lo - lh) / _hi(_hi(lo, lh), lum_floor)
                    res[_RES_VAR, i] = f16_code(_lo(rel * rel, 1.0))
                    # noise estimate (step 7)
                    dd = _hi(abs(f0 - c0) / _hi(0.5 * (f0 + c0), lum_floor),
                             _hi(abs(f1 - c1) / _hi(0.5 * (f1 + c1), lum_floor),
                                 abs(f2 - c2) / _hi(0.5 * (f2 + c2), lum_floor)))
                    res[_RES_NU, i] = f16_code(_lo(k_nu + (_lo(dd * dd, NOISE_MAX) - k_nu) * inv_n, NOISE_MAX))
                for xx in range(x, xe):
                    o_rad[y, xx, 0] = np.float32(res[_RES_R, xx])
                    o_rad[y, xx, 1] = np.float32(res[_RES_G, xx])
                    o_rad[y, xx, 2] = np.float32(res[_RES_B, xx])
                    o_samp[y, xx] = np.uint16(res[_RES_N, xx] * SAMPLE_SCALE + 0.5)
                    o_var[y, xx] = np.uint16(res[_RES_VAR, xx])  # float16 codes, exact in float64
                    o_nu[y, xx] = np.uint16(res[_RES_NU, xx])
                x = xe
    return counts.sum(axis=0)


_EMPTY_HIST = None


def _empty_history_arrays():
    global _EMPTY_HIST
    if _EMPTY_HIST is None:
        _EMPTY_HIST = (np.zeros((1, 1, 3), np.float32), np.zeros((1, 1), np.uint32), np.zeros((1, 1), np.uint16),
                       np.zeros((1, 1), np.uint16), np.zeros((1, 1), np.uint16))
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
    """Temporal resolve. Returns (radiance (H, W, 3) float32, variance (H, W) float16,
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
        hist = (history.radiance, history.normal_roughness, history.depth, history.sample_count,
                history.noise.view(np.uint16))
        pw2n, pw2c, pproj = prev.world_to_ndc, prev.world_to_camera, prev.projection
    else:
        hist = _empty_history_arrays()
        pw2n = pw2c = pproj = np.eye(4)
    motion = frame.motion
    has_motion = motion is not None
    motion_arr = f32c(motion) if has_motion else np.zeros((1, 1, 2), np.float32)
    o_rad = np.empty((h, w, 3), np.float32)
    o_nr = np.empty((h, w), np.uint32)
    o_depth = np.empty((h, w), np.uint16)
    o_samp = np.empty((h, w), np.uint16)
    o_var = np.empty((h, w), np.float16)
    o_nu = np.empty((h, w), np.float16)
    depth = f32c(frame.depth)
    counts = _temporal_kernel(
        rad, rlen, depth, depth.view(np.uint32), f32c(frame.normal), f32c(frame.roughness), f32c(classification.alpha),
        np.ascontiguousarray(classification.glossy, np.bool_), np.ascontiguousarray(classification.mirror, np.bool_),
        np.ascontiguousarray(classification.needs_denoiser, np.bool_), tiles, motion_arr, has_motion,
        why_not is None, np.ascontiguousarray(cam.projection), np.ascontiguousarray(cam.camera_to_world),
        np.ascontiguousarray(pw2n, np.float64), np.ascontiguousarray(pw2c, np.float64),
        np.ascontiguousarray(pproj, np.float64), *hist,
        float(cfg.hit_reprojection_roughness), float(cfg.clip_box_scale), float(cfg.temporal_stability),
        float(cfg.max_history_samples), float(cfg.temporal_variance_luminance_floor),
        o_rad, o_nr, o_depth, o_samp, o_var.view(np.uint16), o_nu.view(np.uint16), balanced_order(tiles.shape[0]))
    for a in (o_rad, o_nr, o_depth, o_samp, o_var, o_nu):
        a.setflags(write=False)
    new_history = TemporalHistory(o_rad, o_nr, o_depth, o_samp, o_var, o_nu, cam, int(frame.frame_number))
    touched = int(counts[_C_TOUCHED])
    stats = {"pixels": touched, "hit_reprojected": int(counts[_C_HIT]),
             "surface_reprojected": int(counts[_C_SURFACE]), "rejected": int(counts[_C_REJECTED]),
             "offscreen": int(counts[_C_OFFSCREEN]), "history": "used" if why_not is None else why_not,
             "history_bytes": new_history.nbytes, "ms": (time.perf_counter() - t0) * 1e3}
    return o_rad, o_var, new_history, stats
