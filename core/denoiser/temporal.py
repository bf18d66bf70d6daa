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
   the blur use as a radiance edge stop (core/denoiser/spatial.py, core/denoiser/blur.py).

First frame (history None), a history of another size, or an unrelated camera (everything rejected):
out = current, n = 1, v = 1 for denoised pixels, like a full-frame disocclusion, so frame 2 traces
at full rate. Mirrors pass through (n = 1, v = 0; they trace every frame anyway) but are stored.
Non-glossy pixels pass through with n = 0 (no history) and zeros in the normal, roughness and depth
channels, which nothing reads where n = 0 (saves the packing of about half the frame).

Layout: _temporal_kernel runs a thread's block of the bands of tile rows, row by row. _row_prepare
is the scalar per-pixel pass: the pass-through, the new history's guide channels and the row's list
of candidates. _row_reproject runs steps 1-3 as lanes, LANES candidates at a time: their inputs
gathered into stack lanes, both history positions and expected depths (_reproject_lanes), the
surface fetch of every candidate and the hit fetch of those that may take it
(_fetch_lanes: the four texels written out, every test a select), then the choice per pixel
(_choose, scalar). The 3x3 boxes of the row's reprojected pixels come from per-column sums over the
three rows (_row_box3), and _row_tail runs steps 4-7 for each run of reprojected pixels as lanes
(_tail_lanes: no branches, float16 codes included). LLVM vectorises the lane loops and both box
loops; what that takes: a gathering lane loop writes only to stack scratch (kernels/lanes.stack_f64:
LLVM cannot bound gathers, so with heap scratch the loop stays scalar), and loops of three or four
are written out (LLVM does not unroll them there, and the loop around them then stays scalar). The
fetch is float32 (the history is float32 or narrower; the position's fraction is taken in float64).
The per-pixel pass stays scalar: it skips the non-glossy half of the frame, which a branch-free lane
form would pack too. The box sums are float64: Numba's float() of a float32 stays float32, and
float32 squares lose the standard deviation of smooth areas to cancellation.

History storage (24 bytes/pixel): radiance float32 RGB (12), normal and roughness packed in one
uint32 (4: octahedral normal 11 + 11 bits, measured at most 1.9e-3 rad off, n.n' > 0.999998;
roughness 10 bits, +-5e-4), depth bfloat16 (2: float32's range, relative rounding <= 2^-8, 0.4 %,
which moves the disocclusion factor of step 2 by at most 0.4 % where 10 % decides; the 2 bytes
bring the denoiser's peak under 64 B/px), sample count uint16 fixed point x64 (2), variance
float16 (2: [0, 1], relative error <= 2^-11, 0.05 %, far below the 0.002 threshold it is compared
with) and noise float16 (2). Numba has no float16, so the kernel writes their bits through a
uint16 view (f16_bits). The function returns a NEW history; its radiance and
variance arrays are also the returned radiance (float32) and variance (float16), marked read-only
so nothing downstream can modify the history in place.
"""
from __future__ import annotations

import time
from typing import NamedTuple, Optional

import numpy as np
from numba import carray

from ..buffers import TILE, Classification
from ..config import SSSRConfig
from ..io.camera import pixel_ray, rotate3
from ..kernels.fast_math import (F32_ONE, F32_THREE, F32_TWO, F32_ZERO, FMA_ONLY, LOG2E, exp2_neg, exp_neg, hi,
                                 lo, luminance)
from ..kernels.float_codecs import bf16_bits, bf16_value32, f16_bits, f16_code, f16_value32
from ..kernels.jit import helper, inlined, kernel
from ..kernels.lanes import LANES, stack_f64
from ..kernels.schedule import balanced_order, parallel_for
from ..kernels.tiles import check_tiles, f32c
from .constants import (DISOCCLUSION_DEPTH_WEIGHT, DISOCCLUSION_NORMAL_WEIGHT, DISOCCLUSION_THRESHOLD, INV_SAMPLE_SCALE,
                        NOISE_MAX, NORMAL_SIMILARITY_THRESHOLD, ROUGHNESS_STOP, SAMPLE_SCALE, TEXEL_EXPONENT,
                        TEXEL_THRESHOLD)
from .history import TemporalHistory, history_usable, pack_nr, unpack_nr



# ---- small matrix helpers (float64 scalars) ---------------------------------------------------
@inlined()
def _xform(m, x, y, z):
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3],
            m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3],
            m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3])


# ---- the buffers the kernel reads and writes, documented once ------------------------------------
class TemporalInputs(NamedTuple):
    """This frame, as the temporal kernel reads it: (H, W[, C]) float32 unless noted."""
    rad: np.ndarray         # (H, W, 3) the spatial resolve's result (the current value)
    ray_len: np.ndarray     # (H, W) world-space hit distance (hit reprojection)
    depth: np.ndarray       # (H, W) view depth
    depth_bits: np.ndarray  # (H, W) uint32 view of depth (its bfloat16 code is stored)
    normal: np.ndarray      # (H, W, 3) world normal
    rough: np.ndarray       # (H, W) perceptual roughness
    alpha: np.ndarray       # (H, W) GGX alpha (sample-count cap)
    motion: np.ndarray      # (H, W, 2) the Vector pass in pixels, y down; (1, 1, 2) when static
    glossy: np.ndarray      # (H, W) bool: SSSR's pixels (3x3 boxes, history guide channels)
    mirror: np.ndarray      # (H, W) bool: passed through (traced every frame)
    needs: np.ndarray       # (H, W) bool: denoised pixels
    tiles: np.ndarray       # (TH, TW) bool: tiles holding a denoised pixel


class Reprojection(NamedTuple):
    """Camera matrices (4x4 float64, column-vector form) of this frame and the history's."""
    cproj: np.ndarray  # this camera's view -> clip projection
    c2w: np.ndarray    # this camera's camera -> world
    pw2n: np.ndarray   # the previous camera's world -> NDC
    pw2c: np.ndarray   # the previous camera's world -> camera
    pproj: np.ndarray  # the previous camera's projection


class HistoryIn(NamedTuple):
    """Last frame's TemporalHistory as flat arrays (pixel q = y * W + x; radiance 3 q + c)."""
    rad: np.ndarray    # (H W 3,) float32 radiance
    nr: np.ndarray     # (H W,) uint32 packed normal and roughness (_pack_nr)
    depth: np.ndarray  # (H W,) uint16 bfloat16 view depth
    samp: np.ndarray   # (H W,) uint16 sample count x SAMPLE_SCALE; 0 = no history
    nu: np.ndarray     # (H W,) uint16 float16 noise estimate


class HistoryOut(NamedTuple):
    """The new TemporalHistory's arrays, written by the kernel (layout as TemporalHistory)."""
    rad: np.ndarray    # (H, W, 3) float32
    nr: np.ndarray     # (H, W) uint32
    depth: np.ndarray  # (H, W) uint16 bfloat16
    samp: np.ndarray   # (H, W) uint16
    var: np.ndarray    # (H, W) uint16 float16 codes of the temporal variance
    nu: np.ndarray     # (H, W) uint16 float16 codes of the noise estimate


class TemporalParams(NamedTuple):
    """The settings the kernel uses (SSSRConfig fields, see core/config.py) and two flags."""
    hit_rough: float    # hit_reprojection_roughness
    clip_scale: float   # clip_box_scale
    stability: float    # temporal_stability
    max_samples: float  # max_history_samples
    lum_floor: float    # temporal_variance_luminance_floor
    has_motion: bool    # motion holds the Vector pass
    has_hist: bool      # the history can be reprojected (else: every pixel starts anew)


# ---- the reprojection lanes (steps 1-3) ---------------------------------------------------------
# A row's candidate pixels are done in chunks of LANES: one lane loop computes both history
# positions of every pixel and the depth each should find there (_reproject_lanes), a second one
# the bilinear disocclusion-weighted fetch of each position (_fetch_lanes); the choice between them
# is then a scalar loop per pixel. Every step of the lanes is computed for every lane and selected,
# so LLVM vectorises their loops. Chunk state is flat, indexed channel * SLOTS + slot with
# module-constant offsets (one pointer group per array, see core/denoiser/spatial.py): slot i is
# pixel i's surface fetch; slot LANES + m the m-th fetchable hit position, that of pixel hit_of[m]
# (compacted before the hit fetch). The chunk state lives on the stack of _row_reproject
# (kernels/lanes.stack_f64): LLVM vectorises a gathering loop only into scratch it can prove
# unaliased, so the lane helpers are inlined into it.
SLOTS = 2 * LANES


def _offsets(channels: int, stride: int) -> tuple:
    """Offsets c * stride of a flat chunk layout's channels (uint64, as the lane index)."""
    return tuple(np.uint64(c * stride) for c in range(channels))


# per pixel: column, depth, normal, roughness, ray length, motion
_I_CHANNELS = 9
_I_X, _I_D, _I_NX, _I_NY, _I_NZ, _I_R, _I_RL, _I_MX, _I_MY = _offsets(_I_CHANNELS, LANES)
_I_SIZE = _I_CHANNELS * LANES
# per fetch slot: position, expected depth and its inverse, fetchable, normal, roughness
_P_CHANNELS = 9
_P_X, _P_Y, _P_ZE, _P_IZE, _P_OK, _P_NX, _P_NY, _P_NZ, _P_R = _offsets(_P_CHANNELS, SLOTS)
_P_SIZE = _P_CHANNELS * SLOTS
# per fetch slot, the fetch's result: valid, F, radiance, samples, noise, similarity, roughness
_Q_CHANNELS = 9
_Q_OK, _Q_F, _Q_R, _Q_G, _Q_B, _Q_N, _Q_NU, _Q_SIM, _Q_RR = _offsets(_Q_CHANNELS, SLOTS)
_Q_SIZE = _Q_CHANNELS * SLOTS
_HIT = np.uint64(LANES)


@inlined()
def _expected_depth(pproj, px, py, ok, pv, nv, w, h, fin, j):
    """Fetch slot j's inputs for history position (px, py): the position (0.5, 0.5 where not ok, so
    the texel indices stay defined), the depth z_e the history should have there (the previous
    camera's ray through it meets the pixel's tangent plane: point pv and normal nv in previous view
    space) and whether it can be fetched at all.

    pproj: previous projection; ok: the position exists; w, h: frame size; fin: chunk state."""
    pvx, pvy, pvz = pv
    nvx, nvy, nvz = nv
    inside = ok & (px >= 0.0) & (py >= 0.0) & (px < w) & (py < h)  # False for NaN
    qx = px if inside else 0.5
    qy = py if inside else 0.5
    ax, ay, az, ex, ey, ez = pixel_ray(pproj, qx, qy, w, h)
    den = nvx * ex + nvy * ey + nvz * ez
    z0 = -pvz
    use_t = abs(den) > 1e-4
    t = (nvx * (pvx - ax) + nvy * (pvy - ay) + nvz * (pvz - az)) / (den if use_t else 1.0)
    use_t = use_t & (t > 0.0) & (t < 4.0 * z0 + 1.0)  # a grazing plane would send it to infinity
    z_e = t if use_t else z0
    good = inside & (z_e > 1e-6)
    fin[_P_X + j] = qx
    fin[_P_Y + j] = qy
    fin[_P_ZE + j] = z_e
    fin[_P_IZE + j] = 1.0 / (z_e if good else 1.0)
    fin[_P_OK + j] = 1.0 if good else 0.0


@inlined()
def _reproject_lanes(kn, pin, y, hit_rough, cams, w, h, fin):
    """Steps 1 and 2's geometry for the chunk's kn pixels of row y (their inputs in pin): both
    history positions of each pixel and the depth each should find there, into fin.

    hit_rough: hit reprojection only below this roughness; cams: Reprojection; w, h: frame size."""
    pcy = y + 0.5
    for i in range(np.uint64(kn)):
        d = pin[_I_D + i]
        pcx = pin[_I_X + i] + 0.5
        ox, oy, oz, ex, ey, ez = pixel_ray(cams.cproj, pcx, pcy, w, h)
        wx, wy, wz = _xform(cams.c2w, ox + d * ex, oy + d * ey, oz + d * ez)
        nwx = pin[_I_NX + i]
        nwy = pin[_I_NY + i]
        nwz = pin[_I_NZ + i]
        rc = pin[_I_R + i]
        pv = _xform(cams.pw2c, wx, wy, wz)
        nv = rotate3(cams.pw2c, nwx, nwy, nwz)
        # surface reprojection: the Vector pass (0 for a static scene)
        _expected_depth(cams.pproj, pcx + pin[_I_MX + i], pcy + pin[_I_MY + i], True, pv, nv, w, h, fin, i)
        # hit (parallax) reprojection: the camera ray extended by the ray length, a virtual point
        # behind the reflector, in the previous camera
        rl = pin[_I_RL + i]
        ld = d * np.sqrt(ex * ex + ey * ey + ez * ez)  # |view point - ray origin|
        good = (rc < hit_rough) & (rl > 0.0) & (ld > 1e-12)
        t = 1.0 + rl / (ld if good else 1.0)
        hx, hy, hz = _xform(cams.c2w, ox + d * ex * t, oy + d * ey * t, oz + d * ez * t)
        m = cams.pw2n
        cx = m[0, 0] * hx + m[0, 1] * hy + m[0, 2] * hz + m[0, 3]
        cy = m[1, 0] * hx + m[1, 1] * hy + m[1, 2] * hz + m[1, 3]
        cw = m[3, 0] * hx + m[3, 1] * hy + m[3, 2] * hz + m[3, 3]
        good = good & (cw > 1e-12)  # behind the previous camera: no position
        icw = 1.0 / (cw if good else 1.0)
        j = _HIT + i
        _expected_depth(cams.pproj, (cx * icw + 1.0) * 0.5 * w, (1.0 - cy * icw) * 0.5 * h, good, pv, nv, w, h,
                        fin, j)
        fin[_P_NX + i] = nwx
        fin[_P_NY + i] = nwy
        fin[_P_NZ + i] = nwz
        fin[_P_R + i] = rc
        fin[_P_NX + j] = nwx
        fin[_P_NY + j] = nwy
        fin[_P_NZ + j] = nwz
        fin[_P_R + j] = rc


# float32 constants of the fetch lanes: a float32 times a Python float is float64 in Numba, which
# halves the vector lanes
_DN_W32 = np.float32(DISOCCLUSION_NORMAL_WEIGHT)
_DD_W32 = np.float32(DISOCCLUSION_DEPTH_WEIGHT)
_E_CAP32 = np.float32(100.0)
_RS0_32 = np.float32(ROUGHNESS_STOP[0])
_RS_INV32 = np.float32(1.0 / (ROUGHNESS_STOP[1] - ROUGHNESS_STOP[0]))
_TEX_T32 = np.float32(TEXEL_THRESHOLD)
_TEX_E32 = np.float32(TEXEL_EXPONENT)
_LOG2E32 = np.float32(LOG2E)
_INV_SS32 = np.float32(INV_SAMPLE_SCALE)
_MIN_W32 = np.float32(1e-3)


@inlined()
def _texel(hist, w, h, qx, qy, bw, ok, nw, r, z_e, inv_ze):
    """One bilinear texel of a fetch, in float32: its weight and the weighted (e, g, R, G, B, samples,
    noise, similarity, roughness), weight 0 where the texel is outside, has no history or fails the
    DN1.2 edge test F_i > 0.45.

    hist: HistoryIn; w, h: frame size; (qx, qy): the texel; bw: its bilinear weight; ok: the
    position is fetchable; nw: the pixel's world normal (3 float32); r: its roughness; z_e, inv_ze:
    the expected depth and its inverse."""
    nwx, nwy, nwz = nw
    inb = ok & (qx >= 0) & (qy >= 0) & (qx < w) & (qy < h)
    q = np.uint64(qy * w + qx) if inb else np.uint64(0)  # flat history arrays; unsigned: no wrap check
    s = hist.samp[q]
    hnx, hny, hnz, rq = unpack_nr(hist.nr[q])
    sim = nwx * hnx + nwy * hny + nwz * hnz
    zq = bf16_value32(hist.depth[q])
    e = (_DN_W32 * abs(F32_ONE - hi(F32_ZERO, sim)) + _DD_W32 * lo(abs(zq - z_e) * inv_ze, _E_CAP32))
    dr = abs(rq - r)
    u = lo(hi((dr - _RS0_32) * _RS_INV32, F32_ZERO), F32_ONE)
    g = F32_ONE - u * u * (F32_THREE - F32_TWO * u)  # 1 - smoothstep(ROUGHNESS_STOP, dr); 1 for dr <= 0.01
    # the exact exponent cut where g = 1, g exp(-e) where the roughness stop acts
    keep = (g * exp2_neg(e * _LOG2E32) > _TEX_T32) if dr > _RS0_32 else (e < _TEX_E32)
    a = bw if (inb & (s != 0) & (bw > F32_ZERO) & keep) else F32_ZERO
    q3 = q * np.uint64(3)
    # weighted: (weight, and weight times e, g, R, G, B, samples, noise, similarity, roughness)
    return (a, a * e, a * g, a * hist.rad[q3], a * hist.rad[q3 + np.uint64(1)], a * hist.rad[q3 + np.uint64(2)],
            a * (np.float32(s) * _INV_SS32), a * f16_value32(hist.nu[q]), a * sim, a * rq)


@inlined()
def _add_texel(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5], a[6] + b[6],
            a[7] + b[7], a[8] + b[8], a[9] + b[9])


@inlined()
def _fetch_lanes(base, kn, fin, fout, w, h, hist):
    """Step 2 for fetch slots base .. base + kn - 1 of fin: the bilinear, disocclusion-weighted
    fetch of HistoryIn hist, into fout; F is the weighted geometric mean of the accepted texels'
    factors (one exp per fetch). In float32 (the history is float32 or narrower; the position's
    fraction is taken in float64 first): LLVM gives the loop 4 lanes, the float64 positions and
    64-bit texel indices keeping it from 8, and it runs 8 % faster than a float64 fetch."""
    for i in range(np.uint64(kn)):
        j = base + i
        ok = fin[_P_OK + j] == 1.0
        fx = fin[_P_X + j] - 0.5
        fy = fin[_P_Y + j] - 0.5
        x0f = np.floor(fx)
        y0f = np.floor(fy)
        tx = np.float32(fx - x0f)
        ty = np.float32(fy - y0f)
        x0 = np.int64(x0f)
        y0 = np.int64(y0f)
        nw = (np.float32(fin[_P_NX + j]), np.float32(fin[_P_NY + j]), np.float32(fin[_P_NZ + j]))
        r = np.float32(fin[_P_R + j])
        z_e = np.float32(fin[_P_ZE + j])
        inv_ze = np.float32(fin[_P_IZE + j])
        # the four texels written out: a loop of four is not unrolled there, and its lane loop then
        # stays scalar
        a = _texel(hist, w, h, x0, y0, (F32_ONE - tx) * (F32_ONE - ty), ok, nw, r, z_e, inv_ze)
        a = _add_texel(a, _texel(hist, w, h, x0 + 1, y0, tx * (F32_ONE - ty), ok, nw, r, z_e, inv_ze))
        a = _add_texel(a, _texel(hist, w, h, x0, y0 + 1, (F32_ONE - tx) * ty, ok, nw, r, z_e, inv_ze))
        a = _add_texel(a, _texel(hist, w, h, x0 + 1, y0 + 1, tx * ty, ok, nw, r, z_e, inv_ze))
        sw, se, sgr, sr, sg, sb, sn, snu, ss, srr = a
        good = ok & (sw >= _MIN_W32)
        inv = F32_ONE / (sw if good else F32_ONE)
        fout[_Q_OK + j] = 1.0 if good else 0.0
        fout[_Q_F + j] = np.float64(exp2_neg(se * inv * _LOG2E32) * (sgr * inv))
        fout[_Q_R + j] = np.float64(sr * inv)
        fout[_Q_G + j] = np.float64(sg * inv)
        fout[_Q_B + j] = np.float64(sb * inv)
        fout[_Q_N + j] = np.float64(sn * inv)
        fout[_Q_NU + j] = np.float64(snu * inv)
        fout[_Q_SIM + j] = np.float64(ss * inv) if good else -1.0
        fout[_Q_RR + j] = np.float64(srr * inv)


# lane rows of the tail (_row_tail), one (count, W) float64 array: per reprojected pixel the
# fetched history (radiance, samples x F, noise), its sample cap, the current value and the 3x3 box
(_L_KR, _L_KG, _L_KB, _L_KN, _L_NU, _L_CAP, _L_F0, _L_F1, _L_F2, _L_M0, _L_M1, _L_M2, _L_T0, _L_T1,
 _L_T2, _L_COUNT) = range(16)
# the tail's results per pixel: radiance, sample count, variance and noise (float16 codes)
_RES_R, _RES_G, _RES_B, _RES_N, _RES_VAR, _RES_NU, _RES_COUNT = range(7)
# per-band counters: denoised pixels, hit / surface reprojected, rejected, of those off screen
_C_TOUCHED, _C_HIT, _C_SURFACE, _C_REJECTED, _C_OFFSCREEN = range(5)



@inlined()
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


@inlined()
def _row_box3(rad, glossy, y, xa, xb, col, lane):
    """_box3 of the pixels xa .. xb - 1 of row y (xa - 1 and xb included where in the image), into
    their lane rows (the tail reads the reprojected ones): the glossy pixels' sums (r, g, b, their squares,
    count) over rows y - 1 .. y + 1 per column, then over three columns. Each column's sums serve
    three pixels; rows and columns outside the image and non-glossy pixels are selected out, not
    branched over, and the three rows are written out (a loop of three is not unrolled, which
    kept the column loop scalar), so both loops vectorise (the same sums up to their order)."""
    h, w = glossy.shape
    ya = y - 1 if y > 0 else y  # a missing row is read again and weighted 0
    yb = y + 1 if y < h - 1 else y
    ca = max(xa - 1, 0)
    cb = min(xb + 1, w)
    for x in range(ca, cb):
        ka = glossy[ya, x] & (y > 0)
        km = glossy[y, x]
        kb = glossy[yb, x] & (y < h - 1)
        # selected, not multiplied by 0: a non-glossy pixel may hold Inf or NaN
        a0 = np.float64(rad[ya, x, 0]) if ka else 0.0
        a1 = np.float64(rad[ya, x, 1]) if ka else 0.0
        a2 = np.float64(rad[ya, x, 2]) if ka else 0.0
        m0 = np.float64(rad[y, x, 0]) if km else 0.0
        m1 = np.float64(rad[y, x, 1]) if km else 0.0
        m2 = np.float64(rad[y, x, 2]) if km else 0.0
        b0 = np.float64(rad[yb, x, 0]) if kb else 0.0
        b1 = np.float64(rad[yb, x, 1]) if kb else 0.0
        b2 = np.float64(rad[yb, x, 2]) if kb else 0.0
        col[0, x] = a0 + m0 + b0
        col[1, x] = a1 + m1 + b1
        col[2, x] = a2 + m2 + b2
        col[3, x] = a0 * a0 + m0 * m0 + b0 * b0
        col[4, x] = a1 * a1 + m1 * m1 + b1 * b1
        col[5, x] = a2 * a2 + m2 * m2 + b2 * b2
        col[6, x] = (1.0 if ka else 0.0) + (1.0 if km else 0.0) + (1.0 if kb else 0.0)
    for x in range(xa, xb):
        xl = x - 1 if x > 0 else x  # at the image's edge the missing column adds nothing:
        xr = x + 1 if x < w - 1 else x  # a flag f takes it out
        fl = 1.0 if x > 0 else 0.0
        fr = 1.0 if x < w - 1 else 0.0
        inv_c = 1.0 / hi(col[6, xl] * fl + col[6, x] + col[6, xr] * fr, 1.0)
        m0 = (col[0, xl] * fl + col[0, x] + col[0, xr] * fr) * inv_c
        m1 = (col[1, xl] * fl + col[1, x] + col[1, xr] * fr) * inv_c
        m2 = (col[2, xl] * fl + col[2, x] + col[2, xr] * fr) * inv_c
        lane[_L_M0, x] = m0
        lane[_L_M1, x] = m1
        lane[_L_M2, x] = m2
        lane[_L_T0, x] = np.sqrt(hi((col[3, xl] * fl + col[3, x] + col[3, xr] * fr) * inv_c - m0 * m0, 0.0))
        lane[_L_T1, x] = np.sqrt(hi((col[4, xl] * fl + col[4, x] + col[4, xr] * fr) * inv_c - m1 * m1, 0.0))
        lane[_L_T2, x] = np.sqrt(hi((col[5, xl] * fl + col[5, x] + col[5, xr] * fr) * inv_c - m2 * m2, 0.0))


@inlined()
def _clip_ratio(p0, p1, p2, e0, e1, e2):
    """ClipAABB's scale: 1 / max |offset / extent| when > 1, else 1 (extents > 0); branch-free
    for the lane tail."""
    ratio = hi(abs(p0) / e0, hi(abs(p1) / e1, abs(p2) / e2))
    return 1.0 / ratio if ratio > 1.0 else 1.0


@inlined()
def _nu_start(rad, glossy, x, y, w, h, lum_floor):
    """Noise estimate of a pixel without history: relative variance of its 3x3 luminance."""
    m0, m1, m2, e0, e1, e2 = _box3(rad, glossy, x, y, w, h)
    r = luminance(e0, e1, e2) / max(luminance(m0, m1, m2), lum_floor)
    return min(r * r, NOISE_MAX)



# ---- one band of tile rows ----------------------------------------------------------------------
class RowScratch(NamedTuple):
    """A band's working arrays (W = frame width), reused row by row."""
    lane: np.ndarray    # (_L_COUNT, W) float64: the tail's inputs per reprojected pixel
    res: np.ndarray     # (_RES_COUNT, W) float64: the tail's results
    taken: np.ndarray   # (W,) bool: the pixel was reprojected this row
    col: np.ndarray     # (7, W) float64: per-column sums of the 3x3 boxes
    cand: np.ndarray    # (W,) int64: the row's candidate columns
    hit_of: np.ndarray  # (LANES,) uint64: the pixel of each compacted hit fetch


@helper(fastmath=FMA_ONLY)
def _row_prepare(y, ty, cur, par, out, sc):
    """The per-pixel pass of row y (tile row ty): every pixel's pass-through value and the new
    history's guide channels; denoised pixels without history start anew (n = 1, v = 1); the
    others are listed in sc.cand for reprojection. Returns (candidates, denoised, rejected)."""
    h, w = cur.depth.shape
    one = np.uint16(SAMPLE_SCALE)
    f16_one = f16_bits(1.0)
    nc = 0
    n_touched = 0
    n_rejected = 0
    for x in range(w):
        sc.taken[x] = False
        out.rad[y, x, 0] = cur.rad[y, x, 0]
        out.rad[y, x, 1] = cur.rad[y, x, 1]
        out.rad[y, x, 2] = cur.rad[y, x, 2]
        out.var[y, x] = 0
        out.nu[y, x] = 0
        if not cur.glossy[y, x]:
            # no history here (n = 0): nothing reads its guide channels, store zeros
            out.samp[y, x] = 0
            out.nr[y, x] = 0
            out.depth[y, x] = 0
            continue
        out.nr[y, x] = pack_nr(np.float64(cur.normal[y, x, 0]), np.float64(cur.normal[y, x, 1]),
                                np.float64(cur.normal[y, x, 2]), np.float64(cur.rough[y, x]))
        out.depth[y, x] = bf16_bits(cur.depth_bits[y, x])
        out.samp[y, x] = one
        if not (cur.needs[y, x] and cur.tiles[ty, x >> 3]) or cur.mirror[y, x]:
            continue
        n_touched += 1
        if not par.has_hist:
            out.var[y, x] = f16_one
            out.nu[y, x] = f16_bits(_nu_start(cur.rad, cur.glossy, x, y, w, h, par.lum_floor))
            n_rejected += 1
            continue
        sc.cand[nc] = x
        nc += 1
    return nc, n_touched, n_rejected


@inlined()
def _gather_inputs(kn, k0, y, cur, par, cand, pin):
    """The chunk's per-pixel inputs into the lanes pin (stack: see kernels/lanes.stack_f64)."""
    for i in range(np.uint64(kn)):
        x = cand[np.uint64(k0) + i]
        pin[_I_X + i] = x
        pin[_I_D + i] = cur.depth[y, x]
        pin[_I_NX + i] = cur.normal[y, x, 0]
        pin[_I_NY + i] = cur.normal[y, x, 1]
        pin[_I_NZ + i] = cur.normal[y, x, 2]
        pin[_I_R + i] = cur.rough[y, x]
        pin[_I_RL + i] = cur.ray_len[y, x]
        pin[_I_MX + i] = cur.motion[y, x, 0] if par.has_motion else 0.0
        pin[_I_MY + i] = cur.motion[y, x, 1] if par.has_motion else 0.0


@inlined()
def _compact_hits(kn, fin, hit_of):
    """Move the fetchable hit positions to the front of the hit slots: slot _HIT + m gets pixel
    hit_of[m]'s (m <= i). Returns their count (a third of the pixels on the bench frame)."""
    nh = 0
    for i in range(np.uint64(kn)):
        if fin[_P_OK + _HIT + i] == 1.0:
            for c in range(np.uint64(_P_CHANNELS)):
                fin[c * np.uint64(SLOTS) + _HIT + np.uint64(nh)] = fin[c * np.uint64(SLOTS) + _HIT + i]
            hit_of[nh] = i
            nh += 1
    return nh


@inlined()
def _choose(i, j, has_hit, fin, fout):
    """Step 3 for chunk pixel i (its hit fetch in slot j if has_hit): 1 = hit, 0 = surface,
    -1 = history rejected."""
    s_ok = fout[_Q_OK + i] == 1.0 and fout[_Q_F + i] >= DISOCCLUSION_THRESHOLD
    if (has_hit and fout[_Q_OK + j] == 1.0 and fout[_Q_F + j] >= DISOCCLUSION_THRESHOLD
            and fout[_Q_SIM + j] > NORMAL_SIMILARITY_THRESHOLD):
        rc = fin[_P_R + i]
        s_sim_c = fout[_Q_SIM + i] if s_ok else -1.0
        s_dr = abs(fout[_Q_RR + i] - rc) if s_ok else 1e30
        if fout[_Q_SIM + j] + 1e-3 > s_sim_c and abs(fout[_Q_RR + j] - rc) < s_dr + 1e-3:
            return 1
    return 0 if s_ok else -1


@helper(fastmath=FMA_ONLY)
def _row_reproject(y, nc, cur, cams, hist, par, out, sc):
    """Steps 1-3 for row y's nc candidates (sc.cand), LANES at a time: reproject, fetch, choose.
    Reprojected pixels get their lane rows (sc.lane) and sc.taken; rejected ones start anew.
    Returns (first and last reprojected column, -1 if none; hit, surface, rejected, off screen)."""
    h, w = cur.depth.shape
    f16_one = f16_bits(1.0)
    fin = carray(stack_f64(_P_SIZE), _P_SIZE)  # on this function's stack (see the section comment)
    fout = carray(stack_f64(_Q_SIZE), _Q_SIZE)
    pin = carray(stack_f64(_I_SIZE), _I_SIZE)
    x_lo = w
    x_hi = -1
    n_hit = 0
    n_surface = 0
    n_rejected = 0
    n_offscreen = 0
    for k0 in range(0, nc, LANES):
        kn = min(LANES, nc - k0)
        _gather_inputs(kn, k0, y, cur, par, sc.cand, pin)
        _reproject_lanes(kn, pin, y, par.hit_rough, cams, w, h, fin)
        _fetch_lanes(np.uint64(0), kn, fin, fout, w, h, hist)
        nh = _compact_hits(kn, fin, sc.hit_of)
        _fetch_lanes(_HIT, nh, fin, fout, w, h, hist)
        m = 0
        for i in range(np.uint64(kn)):  # the choice (step 3), per pixel
            x = sc.cand[np.uint64(k0) + i]
            j = _HIT + np.uint64(m)
            has_hit = m < nh and sc.hit_of[m] == i
            if has_hit:
                m += 1
            choice = _choose(i, j, has_hit, fin, fout)
            if choice < 0:
                out.var[y, x] = f16_one
                out.nu[y, x] = f16_bits(_nu_start(cur.rad, cur.glossy, x, y, w, h, par.lum_floor))
                n_rejected += 1
                spx = pin[_I_X + i] + 0.5 + pin[_I_MX + i]  # the surface position
                spy = y + 0.5 + pin[_I_MY + i]
                if not (spx >= 0.0 and spy >= 0.0 and spx < w and spy < h):
                    n_offscreen += 1
                continue
            if choice > 0:
                n_hit += 1
                src = j
            else:
                n_surface += 1
                src = i
            sc.taken[x] = True
            x_lo = min(x_lo, x)
            x_hi = max(x_hi, x)
            lane = sc.lane
            lane[_L_KR, x] = fout[_Q_R + src]
            lane[_L_KG, x] = fout[_Q_G + src]
            lane[_L_KB, x] = fout[_Q_B + src]
            lane[_L_KN, x] = fout[_Q_N + src] * fout[_Q_F + src]
            lane[_L_NU, x] = min(max(fout[_Q_NU + src], 0.0), NOISE_MAX)
            lane[_L_CAP, x] = min(par.max_samples, max(8.0, par.max_samples * (1.0 - exp_neg(100.0 * cur.alpha[y, x]))))
            lane[_L_F0, x] = cur.rad[y, x, 0]
            lane[_L_F1, x] = cur.rad[y, x, 1]
            lane[_L_F2, x] = cur.rad[y, x, 2]
    return x_lo, x_hi, n_hit, n_surface, n_rejected, n_offscreen


@inlined()
def _tail_lanes(x, xe, par, lane, res):
    """Steps 4-7 for the reprojected pixels x .. xe - 1 of a row, as branch-free lanes: clip (the
    3x3 box for the change detector, the noise-widened box for the blend), accumulate, variance,
    noise, the last two as float16 codes."""
    clip_scale = par.clip_scale
    lum_floor = par.lum_floor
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
        ratio_box3 = _clip_ratio(p0, p1, p2, clip_scale * t0 + 1e-7 * (1.0 + m0),
                                 clip_scale * t1 + 1e-7 * (1.0 + m1), clip_scale * t2 + 1e-7 * (1.0 + m2))
        ratio_blend = _clip_ratio(p0, p1, p2, clip_scale * np.sqrt(t0 * t0 + k_nu * m0 * m0) + 1e-7 * (1.0 + m0),
                                  clip_scale * np.sqrt(t1 * t1 + k_nu * m1 * m1) + 1e-7 * (1.0 + m1),
                                  clip_scale * np.sqrt(t2 * t2 + k_nu * m2 * m2) + 1e-7 * (1.0 + m2))
        c0 = m0 + p0 * ratio_blend
        c1 = m1 + p1 * ratio_blend
        c2 = m2 + p2 * ratio_blend
        # accumulate (step 5)
        n = lo(lane[_L_CAP, i], lane[_L_KN, i] + 1.0)
        inv_n = 1.0 / n  # n >= 1
        weight = lo(1.0 - inv_n, par.stability)
        f0 = lane[_L_F0, i]
        f1 = lane[_L_F1, i]
        f2 = lane[_L_F2, i]
        # rounding guard: stay between the current value and the clipped history
        res[_RES_R, i] = lo(hi(f0 + weight * (c0 - f0), lo(f0, c0)), hi(f0, c0))
        res[_RES_G, i] = lo(hi(f1 + weight * (c1 - f1), lo(f1, c1)), hi(f1, c1))
        res[_RES_B, i] = lo(hi(f2 + weight * (c2 - f2), lo(f2, c2)), hi(f2, c2))
        res[_RES_N, i] = n
        # temporal variance (step 6) from the blend with the 3x3-clipped history
        ls = luminance(f0, f1, f2)
        l3 = luminance(m0 + p0 * ratio_box3, m1 + p1 * ratio_box3, m2 + p2 * ratio_box3)
        l_out = ls + weight * (l3 - ls)
        lh = luminance(k_r, k_g, k_b)
        rel = abs(l_out - lh) / hi(hi(l_out, lh), lum_floor)
        res[_RES_VAR, i] = f16_code(lo(rel * rel, 1.0))
        # noise estimate (step 7)
        dd = hi(abs(f0 - c0) / hi(0.5 * (f0 + c0), lum_floor),
                 hi(abs(f1 - c1) / hi(0.5 * (f1 + c1), lum_floor),
                     abs(f2 - c2) / hi(0.5 * (f2 + c2), lum_floor)))
        res[_RES_NU, i] = f16_code(lo(k_nu + (lo(dd * dd, NOISE_MAX) - k_nu) * inv_n, NOISE_MAX))


@helper(fastmath=FMA_ONLY)
def _row_tail(y, par, out, sc):
    """Steps 4-7 over each run of row y's reprojected pixels (_tail_lanes), then their results into
    the new history."""
    w = sc.taken.shape[0]
    res = sc.res
    x = 0
    while x < w:
        if not sc.taken[x]:
            x += 1
            continue
        xe = x  # a run of reprojected pixels
        while xe < w and sc.taken[xe]:
            xe += 1
        _tail_lanes(x, xe, par, sc.lane, res)
        for xx in range(x, xe):
            out.rad[y, xx, 0] = np.float32(res[_RES_R, xx])
            out.rad[y, xx, 1] = np.float32(res[_RES_G, xx])
            out.rad[y, xx, 2] = np.float32(res[_RES_B, xx])
            out.samp[y, xx] = np.uint16(res[_RES_N, xx] * SAMPLE_SCALE + 0.5)
            out.var[y, xx] = np.uint16(res[_RES_VAR, xx])  # float16 codes, exact in float64
            out.nu[y, xx] = np.uint16(res[_RES_NU, xx])
        x = xe


@kernel()
def _temporal_kernel(b0, b1, bands, cur, cams, hist, par, out):
    """The temporal resolve of the tile rows bands[b0 .. b1 - 1] (balanced order,
    kernels/schedule.py), row by row: the per-pixel pass, steps 1-3 for the candidates, the 3x3
    boxes of the reprojected pixels, steps 4-7. cur: TemporalInputs; cams: Reprojection; hist:
    HistoryIn; par: TemporalParams; out: HistoryOut (written). Returns the counters (_C_*)."""
    h, w = cur.depth.shape
    sc = RowScratch(np.empty((_L_COUNT, w)), np.empty((_RES_COUNT, w)), np.empty(w, np.bool_),
                    np.empty((7, w)), np.empty(w, np.int64), np.empty(LANES, np.uint64))
    total = np.zeros(5, np.int64)
    for b in range(b0, b1):
        ty = bands[b]
        for y in range(ty * TILE, min(ty * TILE + TILE, h)):
            nc, touched, fresh = _row_prepare(y, ty, cur, par, out, sc)
            x_lo, x_hi, hit, surface, rejected, offscreen = _row_reproject(y, nc, cur, cams, hist, par, out, sc)
            if x_hi >= 0:
                _row_box3(cur.rad, cur.glossy, y, x_lo, x_hi + 1, sc.col, sc.lane)
            _row_tail(y, par, out, sc)
            total[_C_TOUCHED] += touched
            total[_C_HIT] += hit
            total[_C_SURFACE] += surface
            total[_C_REJECTED] += fresh + rejected
            total[_C_OFFSCREEN] += offscreen
    return total


_EMPTY_HIST = None


def _empty_history_arrays():
    """Stand-ins for a missing history, read-only like a real one's arrays, so the first frame and
    the later ones call the kernel with the same types (one compiled specialisation)."""
    global _EMPTY_HIST
    if _EMPTY_HIST is None:
        arrays = (np.zeros((1, 1, 3), np.float32), np.zeros((1, 1), np.uint32), np.zeros((1, 1), np.uint16),
                  np.zeros((1, 1), np.uint16), np.zeros((1, 1), np.uint16))
        for a in arrays:
            a.setflags(write=False)
        _EMPTY_HIST = arrays
    return _EMPTY_HIST


def _bool(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.bool_)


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
    cur = TemporalInputs(rad, rlen, depth, depth.view(np.uint32), f32c(frame.normal), f32c(frame.roughness),
                         f32c(classification.alpha), motion_arr, _bool(classification.glossy),
                         _bool(classification.mirror), _bool(classification.needs_denoiser), tiles)
    cams = Reprojection(np.ascontiguousarray(cam.projection, np.float64),
                        np.ascontiguousarray(cam.camera_to_world, np.float64), np.ascontiguousarray(pw2n, np.float64),
                        np.ascontiguousarray(pw2c, np.float64), np.ascontiguousarray(pproj, np.float64))
    par = TemporalParams(float(cfg.hit_reprojection_roughness), float(cfg.clip_box_scale),
                         float(cfg.temporal_stability), float(cfg.max_history_samples),
                         float(cfg.temporal_variance_luminance_floor), has_motion, why_not is None)
    out = HistoryOut(o_rad, o_nr, o_depth, o_samp, o_var.view(np.uint16), o_nu.view(np.uint16))
    counts = sum(parallel_for(_temporal_kernel, tiles.shape[0], balanced_order(tiles.shape[0]), cur, cams,
                              HistoryIn(*(a.reshape(-1) for a in hist)), par, out))
    for a in (o_rad, o_nr, o_depth, o_samp, o_var, o_nu):
        a.setflags(write=False)
    new_history = TemporalHistory(o_rad, o_nr, o_depth, o_samp, o_var, o_nu, cam, int(frame.frame_number))
    touched = int(counts[_C_TOUCHED])
    stats = {"pixels": touched, "hit_reprojected": int(counts[_C_HIT]),
             "surface_reprojected": int(counts[_C_SURFACE]), "rejected": int(counts[_C_REJECTED]),
             "offscreen": int(counts[_C_OFFSCREEN]), "history": "used" if why_not is None else why_not,
             "history_bytes": new_history.nbytes, "ms": (time.perf_counter() - t0) * 1e3}
    return o_rad, o_var, new_history, stats
