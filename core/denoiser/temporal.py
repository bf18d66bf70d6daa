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

Layout (per row): a scalar per-pixel pass writes the pass-through and the new history's guide
channels and lists the row's candidates. Steps 1-3 then run as lanes, LANES candidates at a time:
their inputs gathered into stack lanes, both history positions and expected depths
(_reproject_lanes), the surface fetch of every candidate and the hit fetch of those that may take
it (_fetch_lanes: the four texels written out, every test a select), then the choice per pixel
(scalar). The 3x3 boxes of the row's reprojected pixels come from per-column sums over the three
rows (_row_box3), and steps 4-7 for each run of reprojected pixels run as lanes (no branches,
float16 codes included). LLVM vectorises the lane loops and both box loops. What it took: the
per-pixel fetch (a branchy texel loop, a division per unproject, about 100 ns a pixel) became
lanes; a gathering lane loop writes only to stack scratch (denoise_common.stack_f64: LLVM cannot
bound gathers, so with heap scratch the loop stayed scalar); loops of three or four are written
out (they were not unrolled, and the loop around them then stays scalar). On the bench frame
(tools/bench_denoise.py), single-threaded, as an A/B in one process: 130-149 -> 97-101 ms; of the
96 ms now the per-pixel pass takes about 19, the reprojection lanes 10, the fetches 34, the choice
9, the boxes 11 and the tail 11 (cycle counters per section). The fetch then went to float32
(the history is float32 or narrower; the position's fraction is still taken in float64): 95 -> 87
ms in the same A/B, with the choice counts unchanged; LLVM gives it 4 lanes, not 8, because of the
float64 positions and the 64-bit texel indices. Tried and reverted: the per-pixel pass as two lane
loops through stack lanes (not vectorised; 19 -> 33 ms), and, in the seventh session, as a flat row
copy plus the packing through stack lanes (vectorised, but it packs every pixel where the scalar
pass skips the non-glossy half: 95 -> 102 ms). The box sums are float64: Numba's float() of a
float32 stays float32, and float32 squares had lost the std of smooth areas.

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
from numba import carray, njit, prange

from ..buffers import TILE, Classification
from ..io.camera import Camera, pixel_ray, rotate3
from ..config import SSSRConfig
from .denoise_common import (FMA_ONLY, LANES, LOG2E, NOISE_MAX, SAMPLE_SCALE, bf16_bits, bf16_value32, check_tiles,
                             decode_bf16, decode_normal_roughness, exp2_neg, exp_neg, f16_bits, f16_code,
                             f16_value32, f32c, luminance, stack_f64)
from ..kernels.schedule import balanced_order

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


# ---- small matrix helpers (float64 scalars) ---------------------------------------------------
@njit(cache=True, error_model="numpy", inline="always")
def _xform(m, x, y, z):
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3],
            m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3],
            m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3])


# float32 constants of the fetch lanes: a float32 times a Python float is float64 in Numba, which
# halves the vector lanes
_Z32 = np.float32(0.0)
_ONE32 = np.float32(1.0)
_TWO32 = np.float32(2.0)
_THREE32 = np.float32(3.0)
_UNIT11 = np.float32(2.0 / 2047.0)
_UNIT10 = np.float32(1.0 / 1023.0)
_M11 = np.uint32(0x7FF)
_M10 = np.uint32(0x3FF)
_S11 = np.uint32(11)
_S22 = np.uint32(22)


@njit(cache=True, error_model="numpy", inline="always")
def _unpack_nr(b):
    """uint32 -> (nx, ny, nz, roughness) in float32 (_pack_nr; NumPy twin:
    denoise_common.decode_normal_roughness). The octahedral fold is selected, not branched to, so the
    fetch lanes vectorise."""
    u = np.float32(b & _M11) * _UNIT11 - _ONE32
    v = np.float32((b >> _S11) & _M11) * _UNIT11 - _ONE32
    r = np.float32((b >> _S22) & _M10) * _UNIT10
    z = _ONE32 - abs(u) - abs(v)
    fold = z < _Z32
    uu = (_ONE32 - abs(v)) * (_ONE32 if u >= _Z32 else -_ONE32)
    vv = (_ONE32 - abs(u)) * (_ONE32 if v >= _Z32 else -_ONE32)
    u = uu if fold else u
    v = vv if fold else v
    # |(u, v, z)| >= 1/sqrt(3) on the octahedron; relative error ~1e-7, far below the 11-bit steps
    inv = _ONE32 / np.sqrt(u * u + v * v + z * z)
    return u * inv, v * inv, z * inv, r


@njit(cache=True, error_model="numpy", inline="always")
def _pack_nr(nx, ny, nz, r):
    """(normal, roughness) -> uint32: octahedral normal 11 + 11 bits, roughness 10 bits (_unpack_nr).
    Branch-free (selects), so the guide pass vectorises; no normal (sky, sanitised) stores +z."""
    l1 = abs(nx) + abs(ny) + abs(nz)
    none = not (l1 > 1e-20)
    il = 1.0 / (1.0 if none else l1)
    u = 0.0 if none else nx * il
    v = 0.0 if none else ny * il
    fold = (nz < 0.0) & (not none)
    uu = (1.0 - abs(v)) * (1.0 if u >= 0.0 else -1.0)
    vv = (1.0 - abs(u)) * (1.0 if v >= 0.0 else -1.0)
    u = uu if fold else u
    v = vv if fold else v
    ui = np.uint32(_lo(_hi(u * 0.5 + 0.5, 0.0), 1.0) * 2047.0 + 0.5)
    vi = np.uint32(_lo(_hi(v * 0.5 + 0.5, 0.0), 1.0) * 2047.0 + 0.5)
    ri = np.uint32(_lo(_hi(r, 0.0), 1.0) * 1023.0 + 0.5)  # NaN roughness: _hi gives 0.0
    return ui | (vi << np.uint32(11)) | (ri << np.uint32(22))


# ---- the reprojection lanes (steps 1-3) ---------------------------------------------------------
# A row's candidate pixels are done in chunks of LANES: one lane loop computes both history
# positions of every pixel and the depth each should find there (_reproject_lanes), a second one
# the bilinear disocclusion-weighted fetch of each position (_fetch_lanes); the choice between them
# is then a scalar loop per pixel. Every step of the lanes is computed for every lane and selected,
# so LLVM vectorises their loops: the per-pixel form, with its branchy texel loop and a division per
# unproject, took about 100 ns a pixel. Chunk state is flat, indexed channel * SLOTS + slot with
# module-constant offsets (one pointer group per array, see core/denoiser/spatial.py): slot i is pixel i's
# surface fetch; slot LANES + m the m-th fetchable hit position, that of pixel hit_of[m] (compacted
# before the hit fetch).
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


@njit(cache=True, error_model="numpy", inline="always")
def _expected_depth(pproj, px, py, ok, pvx, pvy, pvz, nvx, nvy, nvz, w, h, fin, j):
    """Fetch slot j's inputs for history position (px, py): the position (0.5, 0.5 where not ok, so
    the texel indices stay defined), the depth z_e the history should have there (the previous
    camera's ray through it meets the tangent plane of the pixel, (pv, nv) in previous view space)
    and whether it can be fetched at all."""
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


@njit(cache=True, error_model="numpy", inline="always")
def _reproject_lanes(kn, pin, y, hit_rough, cproj, c2w, pw2n, pw2c, pproj, w, h, fin):
    """Steps 1 and 2's geometry for the chunk's kn pixels of row y (their inputs in pin)."""
    pcy = y + 0.5
    for i in range(np.uint64(kn)):
        d = pin[_I_D + i]
        pcx = pin[_I_X + i] + 0.5
        ox, oy, oz, ex, ey, ez = pixel_ray(cproj, pcx, pcy, w, h)
        vx = ox + d * ex
        vy = oy + d * ey
        vz = oz + d * ez
        wx, wy, wz = _xform(c2w, vx, vy, vz)
        nwx = pin[_I_NX + i]
        nwy = pin[_I_NY + i]
        nwz = pin[_I_NZ + i]
        rc = pin[_I_R + i]
        pvx, pvy, pvz = _xform(pw2c, wx, wy, wz)
        nvx, nvy, nvz = rotate3(pw2c, nwx, nwy, nwz)
        # surface reprojection: the Vector pass (0 for a static scene)
        spx = pcx + pin[_I_MX + i]
        spy = pcy + pin[_I_MY + i]
        _expected_depth(pproj, spx, spy, True, pvx, pvy, pvz, nvx, nvy, nvz, w, h, fin, i)
        # hit (parallax) reprojection: the camera ray extended by the ray length, a virtual point
        # behind the reflector, in the previous camera
        rl = pin[_I_RL + i]
        ld = d * np.sqrt(ex * ex + ey * ey + ez * ez)  # |view point - ray origin|
        good = (rc < hit_rough) & (rl > 0.0) & (ld > 1e-12)
        t = 1.0 + rl / (ld if good else 1.0)
        hx, hy, hz = _xform(c2w, ox + d * ex * t, oy + d * ey * t, oz + d * ez * t)
        cx = pw2n[0, 0] * hx + pw2n[0, 1] * hy + pw2n[0, 2] * hz + pw2n[0, 3]
        cy = pw2n[1, 0] * hx + pw2n[1, 1] * hy + pw2n[1, 2] * hz + pw2n[1, 3]
        cw = pw2n[3, 0] * hx + pw2n[3, 1] * hy + pw2n[3, 2] * hz + pw2n[3, 3]
        good = good & (cw > 1e-12)  # behind the previous camera: no position
        icw = 1.0 / (cw if good else 1.0)
        hpx = (cx * icw + 1.0) * 0.5 * w
        hpy = (1.0 - cy * icw) * 0.5 * h
        j = _HIT + i
        _expected_depth(pproj, hpx, hpy, good, pvx, pvy, pvz, nvx, nvy, nvz, w, h, fin, j)
        fin[_P_NX + i] = nwx
        fin[_P_NY + i] = nwy
        fin[_P_NZ + i] = nwz
        fin[_P_R + i] = rc
        fin[_P_NX + j] = nwx
        fin[_P_NY + j] = nwy
        fin[_P_NZ + j] = nwz
        fin[_P_R + j] = rc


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


@njit(cache=True, error_model="numpy", inline="always")
def _texel(qx, qy, bw, ok, nwx, nwy, nwz, r, z_e, inv_ze, w, h, h_rad, h_nr, h_depth, h_samp, h_nu):
    """One bilinear texel of a fetch, in float32: its weight and the weighted (e, g, R, G, B, samples,
    noise, similarity, roughness), weight 0 where the texel is outside, has no history or fails the
    DN1.2 edge test F_i > 0.45."""
    inb = ok & (qx >= 0) & (qy >= 0) & (qx < w) & (qy < h)
    q = np.uint64(qy * w + qx) if inb else np.uint64(0)  # flat history arrays; unsigned: no wrap check
    s = h_samp[q]
    hnx, hny, hnz, rq = _unpack_nr(h_nr[q])
    sim = nwx * hnx + nwy * hny + nwz * hnz
    zq = bf16_value32(h_depth[q])
    e = (_DN_W32 * abs(_ONE32 - _hi(_Z32, sim)) + _DD_W32 * _lo(abs(zq - z_e) * inv_ze, _E_CAP32))
    dr = abs(rq - r)
    u = _lo(_hi((dr - _RS0_32) * _RS_INV32, _Z32), _ONE32)
    g = _ONE32 - u * u * (_THREE32 - _TWO32 * u)  # 1 - smoothstep(ROUGHNESS_STOP, dr); 1 for dr <= 0.01
    # the exact exponent cut where g = 1 (as before), g exp(-e) where the roughness stop acts
    keep = (g * exp2_neg(e * _LOG2E32) > _TEX_T32) if dr > _RS0_32 else (e < _TEX_E32)
    a = bw if (inb & (s != 0) & (bw > _Z32) & keep) else _Z32
    q3 = q * np.uint64(3)
    # weighted: (weight, and weight times e, g, R, G, B, samples, noise, similarity, roughness)
    return (a, a * e, a * g, a * h_rad[q3], a * h_rad[q3 + np.uint64(1)], a * h_rad[q3 + np.uint64(2)],
            a * (np.float32(s) * _INV_SS32), a * f16_value32(h_nu[q]), a * sim, a * rq)


@njit(cache=True, error_model="numpy", inline="always")
def _add_texel(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5], a[6] + b[6],
            a[7] + b[7], a[8] + b[8], a[9] + b[9])


@njit(cache=True, error_model="numpy", inline="always")
def _fetch_lanes(base, kn, fin, fout, w, h, h_rad, h_nr, h_depth, h_samp, h_nu):
    """Step 2 for fetch slots base .. base + kn - 1: the bilinear, disocclusion-weighted history
    fetch, F the weighted geometric mean of the accepted texels' factors (one exp per fetch).
    In float32 (the history is float32 or narrower; the position's fraction is taken in float64
    first): LLVM still gives the loop 4 lanes, because of the float64 positions and the 64-bit
    texel indices, but 95 -> 87 ms single-threaded on the bench frame against float64."""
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
        nwx = np.float32(fin[_P_NX + j])
        nwy = np.float32(fin[_P_NY + j])
        nwz = np.float32(fin[_P_NZ + j])
        r = np.float32(fin[_P_R + j])
        z_e = np.float32(fin[_P_ZE + j])
        inv_ze = np.float32(fin[_P_IZE + j])
        # the four texels written out: a loop of four is not unrolled there, and its lane loop then
        # stays scalar
        a = _texel(x0, y0, (_ONE32 - tx) * (_ONE32 - ty), ok, nwx, nwy, nwz, r, z_e, inv_ze, w, h,
                   h_rad, h_nr, h_depth, h_samp, h_nu)
        a = _add_texel(a, _texel(x0 + 1, y0, tx * (_ONE32 - ty), ok, nwx, nwy, nwz, r, z_e, inv_ze, w, h,
                                 h_rad, h_nr, h_depth, h_samp, h_nu))
        a = _add_texel(a, _texel(x0, y0 + 1, (_ONE32 - tx) * ty, ok, nwx, nwy, nwz, r, z_e, inv_ze, w, h,
                                 h_rad, h_nr, h_depth, h_samp, h_nu))
        a = _add_texel(a, _texel(x0 + 1, y0 + 1, tx * ty, ok, nwx, nwy, nwz, r, z_e, inv_ze, w, h,
                                 h_rad, h_nr, h_depth, h_samp, h_nu))
        sw, se, sgr, sr, sg, sb, sn, snu, ss, srr = a
        good = ok & (sw >= _MIN_W32)
        inv = _ONE32 / (sw if good else _ONE32)
        fout[_Q_OK + j] = 1.0 if good else 0.0
        fout[_Q_F + j] = np.float64(exp2_neg(se * inv * _LOG2E32) * (sgr * inv))
        fout[_Q_R + j] = np.float64(sr * inv)
        fout[_Q_G + j] = np.float64(sg * inv)
        fout[_Q_B + j] = np.float64(sb * inv)
        fout[_Q_N + j] = np.float64(sn * inv)
        fout[_Q_NU + j] = np.float64(snu * inv)
        fout[_Q_SIM + j] = np.float64(ss * inv) if good else -1.0
        fout[_Q_RR + j] = np.float64(srr * inv)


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
        inv_c = 1.0 / _hi(col[6, xl] * fl + col[6, x] + col[6, xr] * fr, 1.0)
        m0 = (col[0, xl] * fl + col[0, x] + col[0, xr] * fr) * inv_c
        m1 = (col[1, xl] * fl + col[1, x] + col[1, xr] * fr) * inv_c
        m2 = (col[2, xl] * fl + col[2, x] + col[2, xr] * fr) * inv_c
        lane[_L_M0, x] = m0
        lane[_L_M1, x] = m1
        lane[_L_M2, x] = m2
        lane[_L_T0, x] = np.sqrt(_hi((col[3, xl] * fl + col[3, x] + col[3, xr] * fr) * inv_c - m0 * m0, 0.0))
        lane[_L_T1, x] = np.sqrt(_hi((col[4, xl] * fl + col[4, x] + col[4, xr] * fr) * inv_c - m1 * m1, 0.0))
        lane[_L_T2, x] = np.sqrt(_hi((col[5, xl] * fl + col[5, x] + col[5, xr] * fr) * inv_c - m2 * m2, 0.0))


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


@njit(cache=True, parallel=True, error_model="numpy", fastmath=FMA_ONLY)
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
        ty = bands[band]  # bands dealt evenly to the threads (core/kernels/schedule.py)
        # the tail of step 4-7 runs as lanes over each row's runs of reprojected pixels: per pixel
        # the fetch's result, the current value and the 3x3 box (lane), then the arithmetic without
        # branches, which LLVM vectorises (res); one 2D array each, so LLVM needs one overlap check
        lane = np.empty((_L_COUNT, w))
        res = np.empty((_RES_COUNT, w))
        taken = np.empty(w, np.bool_)
        col = np.empty((7, w))
        cand = np.empty(w, np.int64)
        hit_of = np.empty(LANES, np.uint64)
        fin = carray(stack_f64(_P_SIZE), _P_SIZE)  # on the stack: the fetch lanes gather (stack_f64)
        fout = carray(stack_f64(_Q_SIZE), _Q_SIZE)
        pin = carray(stack_f64(_I_SIZE), _I_SIZE)
        # the band's counters in registers (an increment of counts per pixel was a chain of stores)
        n_touched = 0
        n_hit = 0
        n_surface = 0
        n_rejected = 0
        n_offscreen = 0
        for y in range(ty * TILE, min(ty * TILE + TILE, h)):
            x_lo = w
            x_hi = -1
            nc = 0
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
                o_nr[y, x] = _pack_nr(np.float64(normal[y, x, 0]), np.float64(normal[y, x, 1]),
                                      np.float64(normal[y, x, 2]), np.float64(rough[y, x]))
                o_depth[y, x] = bf16_bits(depth_bits[y, x])
                o_samp[y, x] = one
                if not (needs[y, x] and tiles[ty, x >> 3]) or mirror[y, x]:
                    continue
                n_touched += 1
                if not has_hist:
                    o_var[y, x] = f16_one
                    o_nu[y, x] = f16_bits(_nu_start(rad, glossy, x, y, w, h, lum_floor))
                    n_rejected += 1
                    continue
                cand[nc] = x  # reprojected below
                nc += 1
            # steps 1-3 for the row's candidates, LANES at a time
            for k0 in range(0, nc, LANES):
                kn = min(LANES, nc - k0)
                for i in range(np.uint64(kn)):  # the chunk's inputs into lanes (stack: see stack_f64)
                    x = cand[np.uint64(k0) + i]
                    pin[_I_X + i] = x
                    pin[_I_D + i] = depth[y, x]
                    pin[_I_NX + i] = normal[y, x, 0]
                    pin[_I_NY + i] = normal[y, x, 1]
                    pin[_I_NZ + i] = normal[y, x, 2]
                    pin[_I_R + i] = rough[y, x]
                    pin[_I_RL + i] = ray_len[y, x]
                    pin[_I_MX + i] = motion[y, x, 0] if has_motion else 0.0
                    pin[_I_MY + i] = motion[y, x, 1] if has_motion else 0.0
                _reproject_lanes(kn, pin, y, hit_rough, cproj, c2w, pw2n, pw2c, pproj, w, h, fin)
                _fetch_lanes(np.uint64(0), kn, fin, fout, w, h, h_rad, h_nr, h_depth, h_samp, h_nu)
                # only the hit positions that can be fetched (a third of the pixels on the bench
                # frame) go to the hit fetch: slot _HIT + m gets pixel hit_of[m]'s (m <= i)
                nh = 0
                for i in range(np.uint64(kn)):
                    if fin[_P_OK + _HIT + i] == 1.0:
                        for c in range(np.uint64(_P_CHANNELS)):
                            fin[c * np.uint64(SLOTS) + _HIT + np.uint64(nh)] = fin[c * np.uint64(SLOTS) + _HIT + i]
                        hit_of[nh] = i
                        nh += 1
                _fetch_lanes(_HIT, nh, fin, fout, w, h, h_rad, h_nr, h_depth, h_samp, h_nu)
                m = 0
                for i in range(np.uint64(kn)):  # the choice (step 3), per pixel
                    x = cand[np.uint64(k0) + i]
                    rc = fin[_P_R + i]
                    s_ok = fout[_Q_OK + i] == 1.0 and fout[_Q_F + i] >= DISOCCLUSION_THRESHOLD
                    use_hit = False
                    j = _HIT + np.uint64(m)
                    has_hit = m < nh and hit_of[m] == i
                    if has_hit:
                        m += 1
                    if (has_hit and fout[_Q_OK + j] == 1.0 and fout[_Q_F + j] >= DISOCCLUSION_THRESHOLD
                            and fout[_Q_SIM + j] > NORMAL_SIMILARITY_THRESHOLD):
                        s_sim_c = fout[_Q_SIM + i] if s_ok else -1.0
                        s_dr = abs(fout[_Q_RR + i] - rc) if s_ok else 1e30
                        use_hit = fout[_Q_SIM + j] + 1e-3 > s_sim_c and abs(fout[_Q_RR + j] - rc) < s_dr + 1e-3
                    if use_hit:
                        n_hit += 1
                        src = j
                    elif s_ok:
                        n_surface += 1
                        src = i
                    else:
                        o_var[y, x] = f16_one
                        o_nu[y, x] = f16_bits(_nu_start(rad, glossy, x, y, w, h, lum_floor))
                        n_rejected += 1
                        spx = pin[_I_X + i] + 0.5 + pin[_I_MX + i]  # the surface position
                        spy = y + 0.5 + pin[_I_MY + i]
                        if not (spx >= 0.0 and spy >= 0.0 and spx < w and spy < h):
                            n_offscreen += 1
                        continue
                    # clip boxes (step 4): DN1.0's 3x3 box for the change detector, widened by the
                    # history's noise estimate for the blend; the box below, the rest in the lane tail
                    taken[x] = True
                    x_lo = min(x_lo, x)
                    x_hi = max(x_hi, x)
                    lane[_L_KR, x] = fout[_Q_R + src]
                    lane[_L_KG, x] = fout[_Q_G + src]
                    lane[_L_KB, x] = fout[_Q_B + src]
                    lane[_L_KN, x] = fout[_Q_N + src] * fout[_Q_F + src]
                    lane[_L_NU, x] = min(max(fout[_Q_NU + src], 0.0), NOISE_MAX)
                    lane[_L_CAP, x] = min(max_samples, max(8.0, max_samples * (1.0 - exp_neg(100.0 * alpha[y, x]))))
                    lane[_L_F0, x] = rad[y, x, 0]
                    lane[_L_F1, x] = rad[y, x, 1]
                    lane[_L_F2, x] = rad[y, x, 2]
            if x_hi >= 0:
                _row_box3(rad, glossy, y, x_lo, x_hi + 1, col, lane)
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
        counts[ty, _C_TOUCHED] = n_touched
        counts[ty, _C_HIT] = n_hit
        counts[ty, _C_SURFACE] = n_surface
        counts[ty, _C_REJECTED] = n_rejected
        counts[ty, _C_OFFSCREEN] = n_offscreen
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
        np.ascontiguousarray(pproj, np.float64), *(a.reshape(-1) for a in hist),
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
