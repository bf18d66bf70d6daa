"""Intersect pass (SDK ffx_sssr_intersect.h; ffx_sssr.md sections 4, 5): per ray in the ray list,
GGX VNDF direction from blue noise, Hi-Z traversal of the depth hierarchy, hit validation,
environment fallback, then the quad copies. One @njit(parallel) kernel, prange over rays.

Screen space here is (px, py, zm): continuous pixel coordinates (row 0 top) and the march depth of
core/depth_pyramid.py (1/d, inverted-depth comparisons). Cells of mip m are 2^m pixels wide, so
FFX's uv boundary formula becomes (floor(p / 2^m) + floor_offset) 2^m + offset, offset = 0.005 2^md
pixels (FFX's uv_offset in pixel units).

Deviations from the SDK, each for robustness on arbitrary frames:
- Near plane: FFX projects P + R even when it lies behind the camera. Here R is shortened so its
  end stays at half the origin's clip w; the projected line is the same, and the part of the ray
  reaching the camera plane runs off screen or toward zm -> inf (always "above"), i.e. a miss where
  it leaves the screen.
- A ray whose screen direction is below 1e-9 px (pointing straight along the view ray) is a miss
  without marching (it can only re-hit its own pixel, which the 2-pixel guard rejects anyway).
- The march stops as soon as the ray leaves the screen (FFX keeps looping on out-of-bounds loads).
- Thickness distance uses the mip-0 depth at the hit texel (SDK: mip 1, the min of 2x2, which at
  grazing 1080p floors differs from the hit surface by more than the thickness), and is measured
  along the hit texel's normal, from its tangent plane (SDK: along the view ray, which at grazing
  angles exceeds any thickness inside one pixel). The background test stays on mip 1 as in the SDK.
- Ray length (world units) uses the stop point with its depth clamped to the clip end (misses that
  reached the sky plane would otherwise report 1e10).
- environment * environment_intensity is clamped to cfg.radiance_clamp (float32/half stay finite).

Outputs (core/buffers.py TraceResult): radiance = lerp(environment, hit texel, confidence) on traced
pixels and their quad copies, 0 elsewhere; ray_length likewise (0 untraced); hit_pixel = continuous
(col, row) of the hit where confidence > 0, NaN elsewhere; iterations and ray_hit (raw traversal end
px, py, zm) per ray in ray_list order. Misses and capped rays keep FFX's semantics: a ray at the
iteration cap is validated where it stopped (SDK valid_hit is always true).
"""
from __future__ import annotations

import math
import time

import numpy as np
from numba import njit, prange

from .blue_noise import blue_noise_for_frame
from .buffers import TraceResult
from .camera import rotate3, unproject_point
from .config import SSSRConfig
from .denoise_common import smoothstep
from .depth_pyramid import MAX_TRAVERSAL_MIP, DepthPyramid
from .schedule import balanced_order
from .vndf import disk_table, sample_reflection_disk

_BIG = 1e30
_SELF_HIT_PX = 2.0
_VIGNETTE = 0.05
_UV_OFFSET = 0.005
_MIN_HORIZON_COS = 0.01  # reflected rays leave the surface at >= ~0.6 degrees


@njit(cache=True, error_model="numpy")
def environment_radiance(env, dx, dy, dz):
    """World light along world direction d. Constant world colour for now (the one place an
    equirectangular lookup slots in)."""
    return env[0], env[1], env[2]


@njit(cache=True, error_model="numpy")
def _project(proj, ortho, x, y, z, width, height):
    """View point -> (px, py, zm). Caller guarantees clip w > 0."""
    cx = proj[0, 0] * x + proj[0, 1] * y + proj[0, 2] * z + proj[0, 3]
    cy = proj[1, 0] * x + proj[1, 1] * y + proj[1, 2] * z + proj[1, 3]
    cw = proj[3, 0] * x + proj[3, 1] * y + proj[3, 2] * z + proj[3, 3]
    iw = 1.0 / cw
    px = (cx * iw + 1.0) * 0.5 * width
    py = (1.0 - cy * iw) * 0.5 * height
    if ortho:
        zm = z
    else:
        zm = 1.0 / max(-z, 1e-30)
    return px, py, zm


@njit(cache=True, error_model="numpy")
def _unproject(proj, ortho, px, py, zm, width, height):
    """(px, py, zm) -> view point: march depth back to view depth, then the shared solve."""
    d = -zm if ortho else 1.0 / max(zm, 1e-30)
    return unproject_point(proj, px, py, d, width, height)


@njit(cache=True, error_model="numpy")
def hiz_traverse(pyr, offs, widths, heights, ox, oy, oz, dx, dy, dz, md, max_mip, max_iter,
                 width, height):
    """FFX Hi-Z march from o along d (px, py, zm). Returns (x, y, z, iterations, on_screen)."""
    ix = 1.0 / dx if dx != 0.0 else _BIG
    iy = 1.0 / dy if dy != 0.0 else _BIG
    iz = 1.0 / dz if dz != 0.0 else _BIG
    cell = float(1 << md)
    offx = _UV_OFFSET * cell if dx >= 0.0 else -_UV_OFFSET * cell
    offy = _UV_OFFSET * cell if dy >= 0.0 else -_UV_OFFSET * cell
    fox = 1.0 if dx >= 0.0 else 0.0
    foy = 1.0 if dy >= 0.0 else 0.0
    # initial advance to the boundary of the origin's cell at mip md (avoids self-hit)
    tx = ((math.floor(ox / cell) + fox) * cell + offx - ox) * ix
    ty = ((math.floor(oy / cell) + foy) * cell + offy - oy) * iy
    t = min(tx, ty)
    px = ox + t * dx
    py = oy + t * dy
    pz = oz + t * dz
    mip = md
    i = 0
    while mip >= md and i < max_iter:
        if not (px >= 0.0 and px < width and py >= 0.0 and py < height):
            return px, py, pz, i, False
        icx = int(px) >> mip  # px >= 0: truncation == floor
        icy = int(py) >> mip
        s = pyr[offs[mip] + icy * widths[mip] + icx]
        cell = float(1 << mip)
        tx = ((icx + fox) * cell + offx - ox) * ix
        ty = ((icy + foy) * cell + offy - oy) * iy
        tz = (s - oz) * iz if dz < 0.0 else _BIG
        tmin = min(tx, ty, tz)
        above = s < pz
        # branch-free form of FFX's update (selects instead of unpredictable branches)
        t = tmin if above else t
        px = ox + t * dx
        py = oy + t * dy
        pz = oz + t * dz
        skipped = above and tmin != tz
        mip = min(mip + 1, max_mip) if skipped else mip - 1
        i += 1
    on = px >= 0.0 and px < width and py >= 0.0 and py < height
    return px, py, pz, i, on


@njit(cache=True, error_model="numpy")
def _above_horizon(lx, ly, lz, nx, ny, nz):
    """Fold a reflected direction that points into the surface back above it (mirror it in the
    tangent plane). VNDF gives such directions for rough lobes at grazing views; FFX traces them
    as they are, and they re-hit the surface itself a few pixels away: dark stripes on floors.
    Their BRDF weight is zero (shadowing), so any above-horizon stand-in near the lobe is better."""
    nl = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nl < 1e-12:
        return lx, ly, lz
    nx /= nl
    ny /= nl
    nz /= nl
    d = lx * nx + ly * ny + lz * nz
    if d >= _MIN_HORIZON_COS:
        return lx, ly, lz
    if d < 0.0:  # mirror in the tangent plane: L.N becomes -d
        lx -= 2.0 * d * nx
        ly -= 2.0 * d * ny
        lz -= 2.0 * d * nz
        d = -d
    if d < _MIN_HORIZON_COS:  # lift a tangent direction just clear of the surface
        lx += (_MIN_HORIZON_COS - d) * nx
        ly += (_MIN_HORIZON_COS - d) * ny
        lz += (_MIN_HORIZON_COS - d) * nz
    ll = math.sqrt(lx * lx + ly * ly + lz * lz)
    if ll < 1e-12:
        return nx, ny, nz
    return lx / ll, ly / ll, lz / ll


@njit(cache=True, parallel=True, error_model="numpy")
def _intersect_kernel(rays, pyr, offs, widths, heights, depth_mip0_levels, radiance, normal, alpha, noise,
                      proj, n_to_view, c2w, ortho, sky_test, clip_end, copy_h, copy_v, copy_d, env,
                      max_iter, most_detailed, max_mip, thickness, width, height, mirror_alpha,
                      out_rad, out_len, out_conf, out_hit, out_iter, out_rayhit, debug, dbg_o, dbg_d):
    n_rays = rays.shape[0]
    fw = float(width)
    fh = float(height)
    mip1 = 1 if depth_mip0_levels > 1 else 0
    for k in prange(n_rays):
        row = rays[k, 0]
        col = rays[k, 1]
        a = alpha[row, col]
        md = 0 if a < mirror_alpha else most_detailed
        if md > max_mip:
            md = max_mip
        ox = col + 0.5
        oy = row + 0.5
        oz = pyr[offs[md] + (row >> md) * widths[md] + (col >> md)]
        vx, vy, vz = _unproject(proj, ortho, ox, oy, oz, fw, fh)
        wx, wy, wz = normal[row, col, 0], normal[row, col, 1], normal[row, col, 2]
        nx, ny, nz = rotate3(n_to_view, wx, wy, wz)
        p1 = noise[row & 127, col & 127, 0]
        p2 = noise[row & 127, col & 127, 1]
        if ortho:
            # orthographic view rays are parallel to -Z
            lx, ly, lz = sample_reflection_disk(0.0, 0.0, -1.0, nx, ny, nz, a, p1, p2)
        else:
            lx, ly, lz = sample_reflection_disk(vx, vy, vz, nx, ny, nz, a, p1, p2)
        lx, ly, lz = _above_horizon(lx, ly, lz, nx, ny, nz)
        # screen-space direction, with the end point kept in front of the camera
        w0 = proj[3, 0] * vx + proj[3, 1] * vy + proj[3, 2] * vz + proj[3, 3]
        wl = proj[3, 0] * lx + proj[3, 1] * ly + proj[3, 2] * lz
        s = 1.0
        if wl < 0.0:
            s = min(1.0, 0.5 * w0 / (-wl))
        ex, ey, ez = _project(proj, ortho, vx + s * lx, vy + s * ly, vz + s * lz, fw, fh)
        dx = ex - ox
        dy = ey - oy
        dz = ez - oz
        if debug:
            dbg_o[k, 0] = ox
            dbg_o[k, 1] = oy
            dbg_o[k, 2] = oz
            dbg_d[k, 0] = dx
            dbg_d[k, 1] = dy
            dbg_d[k, 2] = dz
        if abs(dx) < 1e-9 and abs(dy) < 1e-9:
            hx, hy, hz, it, on = ox, oy, oz, 0, False
        else:
            hx, hy, hz, it, on = hiz_traverse(pyr, offs, widths, heights, ox, oy, oz, dx, dy, dz, md,
                                              max_mip, max_iter, fw, fh)
        out_iter[k] = it
        out_rayhit[k, 0] = hx
        out_rayhit[k, 1] = hy
        out_rayhit[k, 2] = hz
        # ---- hit validation (FFX_SSSR_ValidateHit) ----
        conf = 0.0
        hit_r, hit_g, hit_b = 0.0, 0.0, 0.0
        if on:
            hix = int(hx)  # on screen: hx >= 0
            hiy = int(hy)
            if not (abs(hx - ox) < _SELF_HIT_PX and abs(hy - oy) < _SELF_HIT_PX):
                s1 = pyr[offs[mip1] + (hiy >> mip1) * widths[mip1] + (hix >> mip1)]
                if s1 > sky_test:
                    px_, py_, pz_ = _unproject(proj, ortho, hx, hy, hz, fw, fh)
                    qx = px_ - vx
                    qy = py_ - vy
                    qz = pz_ - vz
                    rx, ry, rz = rotate3(c2w, qx, qy, qz)
                    back = (normal[hiy, hix, 0] * rx + normal[hiy, hix, 1] * ry
                            + normal[hiy, hix, 2] * rz) > 0.0
                    s0 = pyr[hiy * width + hix]
                    if (not back) and s0 > sky_test:
                        # Thickness = how far the ray point lies behind the hit texel's surface,
                        # measured along that surface's normal (its tangent plane through the
                        # texel centre). FFX measures along the view ray, which at grazing angles
                        # exceeds any thickness within one pixel and rejected valid floor hits
                        # in stripes; the plane distance is what "thickness" means.
                        sx, sy, sz = _unproject(proj, ortho, hix + 0.5, hiy + 0.5, s0, fw, fh)
                        hnx = normal[hiy, hix, 0]
                        hny = normal[hiy, hix, 1]
                        hnz = normal[hiy, hix, 2]
                        mx, my, mz = rotate3(n_to_view, hnx, hny, hnz)
                        if mx * mx + my * my + mz * mz > 0.25:
                            dist = abs(mx * (px_ - sx) + my * (py_ - sy) + mz * (pz_ - sz))
                        else:  # no usable normal at the hit: distance to the texel's surface point
                            dist = math.sqrt((sx - px_) ** 2 + (sy - py_) ** 2 + (sz - pz_) ** 2)
                        c = 1.0 - smoothstep(0.0, thickness, dist)
                        u = hx / fw
                        v = hy / fh
                        fx = _VIGNETTE * fh / fw
                        fy = _VIGNETTE
                        if u >= fx and u <= 1.0 - fx and v >= fy and v <= 1.0 - fy:
                            vig = 1.0  # inside the border: every smoothstep factor is 1
                        else:
                            vig = (smoothstep(0.0, fx, u) * (1.0 - smoothstep(1.0 - fx, 1.0, u))
                                   * smoothstep(0.0, fy, v) * (1.0 - smoothstep(1.0 - fy, 1.0, v)))
                        conf = vig * c * c
                        if conf > 0.0:
                            hit_r = radiance[hiy, hix, 0]
                            hit_g = radiance[hiy, hix, 1]
                            hit_b = radiance[hiy, hix, 2]
        # ---- shading: lerp(environment, hit, confidence) ----
        gx, gy, gz = rotate3(c2w, lx, ly, lz)
        er, eg, eb = environment_radiance(env, gx, gy, gz)
        cr = er + (hit_r - er) * conf
        cg = eg + (hit_g - eg) * conf
        cb = eb + (hit_b - eb) * conf
        # ray length to where the march stopped, depth clamped to the clip end
        if ortho:
            zs = min(max(hz, -clip_end), -1e-6)
        else:
            zs = max(hz, 1.0 / clip_end)
        tx_, ty_, tz_ = _unproject(proj, ortho, hx, hy, zs, fw, fh)
        qx = tx_ - vx
        qy = ty_ - vy
        qz = tz_ - vz
        rx, ry, rz = rotate3(c2w, qx, qy, qz)
        length = math.sqrt(rx * rx + ry * ry + rz * rz)
        if not (length < 3.0e38):
            length = 0.0
        hpx = hx if conf > 0.0 else np.nan
        hpy = hy if conf > 0.0 else np.nan
        # write the pixel and its quad copies (each target has exactly one writer)
        for c in range(4):
            if c == 0:
                tr, tc = row, col
            elif c == 1:
                if not copy_h[row, col]:
                    continue
                tr, tc = row, col ^ 1
            elif c == 2:
                if not copy_v[row, col]:
                    continue
                tr, tc = row ^ 1, col
            else:
                if not copy_d[row, col]:
                    continue
                tr, tc = row ^ 1, col ^ 1
            out_rad[tr, tc, 0] = cr
            out_rad[tr, tc, 1] = cg
            out_rad[tr, tc, 2] = cb
            out_len[tr, tc] = length
            out_conf[tr, tc] = conf
            out_hit[tr, tc, 0] = hpx
            out_hit[tr, tc, 1] = hpy


@njit(cache=True, parallel=True)
def _clear(rad, length, conf, hit):
    h, w = length.shape
    for y in prange(h):
        for x in range(w):
            rad[y, x, 0] = 0.0
            rad[y, x, 1] = 0.0
            rad[y, x, 2] = 0.0
            length[y, x] = 0.0
            conf[y, x] = 0.0
            hit[y, x, 0] = np.nan
            hit[y, x, 1] = np.nan


RAY_CHUNK = 64  # rays of one tile stay together on one thread (core/schedule.py)


def _matrices(camera):
    proj = np.ascontiguousarray(camera.projection, np.float64)
    w2c3 = camera.world_to_camera[:3, :3]
    n_to_view = np.ascontiguousarray(np.linalg.inv(w2c3).T, np.float64)
    c2w3 = np.ascontiguousarray(camera.camera_to_world[:3, :3], np.float64)
    return proj, n_to_view, c2w3


def intersect(frame, pyramid: DepthPyramid, classification, cfg: SSSRConfig, frame_index: int = 0,
              debug: bool = False) -> TraceResult:
    """Trace every ray of classification.ray_list. Deterministic for a given (frame_index, cfg.seed).

    debug=True also returns, in stats, the per-ray screen-space origin and direction
    ("ray_origin", "ray_dir": (N, 3) float32 (px, py, zm)) for reference-march tests.
    """
    from .config import MIRROR_ALPHA
    t0 = time.perf_counter()
    h, w = frame.height, frame.width
    cam = frame.camera
    proj, n_to_view, c2w3 = _matrices(cam)
    noise = disk_table(blue_noise_for_frame(int(frame_index) + int(cfg.seed)))
    rays_in = np.ascontiguousarray(classification.ray_list, np.int32)
    n = rays_in.shape[0]
    order = balanced_order(n, chunk=RAY_CHUNK)
    rays = np.ascontiguousarray(rays_in[order])
    out_rad = np.empty((h, w, 3), np.float32)
    out_len = np.empty((h, w), np.float32)
    out_conf = np.empty((h, w), np.float32)
    out_hit = np.empty((h, w, 2), np.float32)
    _clear(out_rad, out_len, out_conf, out_hit)  # parallel first touch
    out_iter = np.zeros(n, np.int32)
    out_rayhit = np.zeros((n, 3), np.float32)
    dbg_o = np.zeros((n if debug else 0, 3), np.float64)
    dbg_d = np.zeros((n if debug else 0, 3), np.float64)
    # clamped like the input radiance so the result stays finite in float32/half (intensity up to 1000)
    env = frame.environment_light(cfg.environment_intensity, cfg.radiance_clamp).astype(np.float64)
    max_mip = min(MAX_TRAVERSAL_MIP, pyramid.levels - 1)
    _intersect_kernel(rays, pyramid.data, pyramid.offsets, pyramid.widths, pyramid.heights, pyramid.levels,
                      frame.radiance, frame.normal, classification.alpha, noise, proj, n_to_view, c2w3,
                      bool(pyramid.orthographic), float(pyramid.sky_test_zm), float(cam.clip_end),
                      classification.copy_h, classification.copy_v, classification.copy_d, env,
                      int(cfg.max_traversal_iterations), int(cfg.most_detailed_mip), int(max_mip),
                      float(cfg.depth_thickness), int(w), int(h), float(MIRROR_ALPHA),
                      out_rad, out_len, out_conf, out_hit, out_iter, out_rayhit, bool(debug), dbg_o, dbg_d)
    # per-ray outputs back in ray_list order
    out_iter[order] = out_iter.copy()
    out_rayhit[order] = out_rayhit.copy()
    if debug:
        dbg_o[order] = dbg_o.copy()
        dbg_d[order] = dbg_d.copy()
    rays = rays_in
    stats = {
        "rays": int(n),
        "mean_iterations": float(out_iter.mean()) if n else 0.0,
        "max_iterations_hit": int(np.count_nonzero(out_iter >= cfg.max_traversal_iterations)),
        "confident_hits": int(np.count_nonzero(out_conf[rays[:, 0], rays[:, 1]] > 0)) if n else 0,
        "seconds": time.perf_counter() - t0,
    }
    if debug:
        stats["ray_origin"] = dbg_o
        stats["ray_dir"] = dbg_d
    return TraceResult(radiance=out_rad, ray_length=out_len, confidence=out_conf, hit_pixel=out_hit,
                       iterations=out_iter, stats=stats, ray_hit=out_rayhit)
