"""Plain Python/NumPy reference of the reflection denoiser stages (slow, obviously correct).

Written from the rules in the docstrings of core/denoiser/spatial.py, core/denoiser/temporal.py and core/denoiser/blur.py, with
the geometry done through core.io.camera.Camera methods instead of the kernels' inlined matrices
and with exact exp() instead of the kernels' table and polynomial approximations. Only for small
images.
"""
from __future__ import annotations

import math

import numpy as np

from core.denoiser.constants import (BLUR_LUMINANCE_K, DISOCCLUSION_DEPTH_WEIGHT, DISOCCLUSION_NORMAL_WEIGHT,
                                     DISOCCLUSION_THRESHOLD, HALTON_OFFSETS, NOISE_MAX, NORMAL_SIMILARITY_THRESHOLD,
                                     ROUGHNESS_STOP, SAMPLE_SCALE, SPATIAL_GUIDE_K, TEXEL_THRESHOLD)


def _smoothstep(e0, e1, x):
    if e1 <= e0:
        return 1.0 if x >= e1 else 0.0
    t = min(max((x - e0) / (e1 - e0), 0.0), 1.0)
    return t * t * (3 - 2 * t)


def _lobe(r, cfg):
    rf = cfg.spatial_full_roughness
    return 1.0 if rf <= 0 or r >= rf else (r / rf) ** 2


def _active(cls, y, x):
    return bool(cls.needs_denoiser[y, x]) and bool(cls.tile_needs_denoiser[y // 8, x // 8])


LUMA = np.array([0.299, 0.587, 0.114])


def _hist_lum(hist, x, y):
    h, w = hist.shape
    if not (0 <= x < w and 0 <= y < h) or hist.sample_count[y, x] == 0:
        return None
    return float(hist.radiance[y, x].astype(np.float64) @ LUMA)


def _guide_pos(frame, x, y):
    """The history pixel the spatial guide reads for pixel (x, y): where its own motion vector points."""
    if frame.motion is not None and np.all(np.abs(frame.motion[y, x]) < 1e6):
        return tuple(int(math.floor(float(v) + 0.5)) + c for v, c in zip(frame.motion[y, x], (x, y)))
    return x, y


def spatial_reference(radiance, frame, cls, cfg, history=None):
    h, w = frame.depth.shape
    out = radiance.astype(np.float64).copy()
    for y in range(h):
        for x in range(w):
            if not _active(cls, y, x):
                continue
            sx, sy = 2 * (x & 1) - 1, 2 * (y & 1) - 1
            dc = float(frame.depth[y, x])
            nc = frame.normal[y, x].astype(np.float64)
            acc = radiance[y, x].astype(np.float64).copy()
            ws = 1.0
            lobe = _lobe(float(frame.roughness[y, x]), cfg)
            lgc = None
            if history is not None:
                gx, gy = _guide_pos(frame, x, y)
                lgc = _hist_lum(history, gx, gy)
                if lgc is not None:
                    n = history.samples()[gy, gx]
                    sg = SPATIAL_GUIDE_K * math.sqrt(float(history.noise[gy, gx]) / n) * lgc
                    lgc = (lgc, sg) if sg > 1e-30 else None
            for ox, oy in HALTON_OFFSETS:
                qx, qy = x + sx * ox, y + sy * oy
                if not (0 <= qx < w and 0 <= qy < h) or not cls.glossy[qy, qx]:
                    continue
                nd = float(np.dot(nc, frame.normal[qy, qx]))
                if nd <= 0:
                    continue
                rel = abs(dc - float(frame.depth[qy, qx])) / dc / cfg.spatial_depth_sigma
                wq = lobe * min(nd, 1.0) ** cfg.spatial_normal_sigma * math.exp(-0.5 * rel * rel)
                if lgc is not None:
                    lq = _hist_lum(history, *_guide_pos(frame, qx, qy))
                    if lq is not None:
                        wq *= math.exp(-abs(lq - lgc[0]) / lgc[1])
                acc += wq * radiance[qy, qx]
                ws += wq
            out[y, x] = acc / ws
    return out.astype(np.float32)


def blur_reference(radiance, frame, cls, cfg, history=None):
    h, w = frame.depth.shape
    k = np.array([1, 4, 6, 4, 1], np.float64) / 16
    out = radiance.astype(np.float64).copy()
    for y in range(h):
        for x in range(w):
            if not _active(cls, y, x):
                continue
            acc = np.zeros(3)
            ws = 0.0
            lc = float(radiance[y, x].astype(np.float64) @ LUMA)
            sl = None
            if history is not None and history.sample_count[y, x] > SAMPLE_SCALE:
                sl = BLUR_LUMINANCE_K * math.sqrt(float(history.noise[y, x]) / history.samples()[y, x]) * lc
                sl = sl if sl > 1e-30 else None
            for j in range(-2, 3):
                for i in range(-2, 3):
                    qx, qy = x + i, y + j
                    if not (0 <= qx < w and 0 <= qy < h) or not cls.needs_denoiser[qy, qx]:
                        continue
                    dr = abs(float(frame.roughness[qy, qx]) - float(frame.roughness[y, x]))
                    stop = 1.0 if (i == 0 and j == 0) else _lobe(float(frame.roughness[y, x]), cfg) * (1.0 - _smoothstep(
                        cfg.blur_roughness_sigma_min, cfg.blur_roughness_sigma_max, dr))
                    wq = k[i + 2] * k[j + 2] * stop
                    if sl is not None and not (i == 0 and j == 0):
                        wq *= math.exp(-abs(float(radiance[qy, qx].astype(np.float64) @ LUMA) - lc) / sl)
                    acc += wq * radiance[qy, qx]
                    ws += wq
            out[y, x] = acc / ws
    return out.astype(np.float32)


def _fetch(hist, prev, px, py, p_world, n_world, r):
    """Bilinear disocclusion-weighted history fetch (rules of core/denoiser/temporal.py, step 2)."""
    h, w = hist.shape
    if not (np.isfinite(px) and np.isfinite(py) and 0 <= px < w and 0 <= py < h):
        return None
    pv = prev.world_to_view(p_world)
    nv = prev.world_to_camera[:3, :3] @ n_world
    a = prev.unproject(px, py, 0.0)
    b = prev.unproject(px, py, 1.0)
    den = float(nv @ (b - a))
    z_e = -pv[2]
    if abs(den) > 1e-4:
        t = float(nv @ (pv - a)) / den
        if 0 < t < 4 * z_e + 1:
            z_e = t
    if not z_e > 1e-6:
        return None
    normals, rough, samples = hist.normals(), hist.roughness_values(), hist.samples()
    fx, fy = px - 0.5, py - 0.5
    x0, y0 = int(math.floor(fx)), int(math.floor(fy))
    tx, ty = fx - x0, fy - y0
    acc = {"w": 0.0, "e": 0.0, "g": 0.0, "rad": np.zeros(3), "n": 0.0, "sim": 0.0, "r": 0.0, "nu": 0.0}
    for k in range(4):
        qx, qy = x0 + (k & 1), y0 + (k >> 1)
        if not (0 <= qx < w and 0 <= qy < h) or hist.sample_count[qy, qx] == 0:
            continue
        bw = (tx if k & 1 else 1 - tx) * (ty if k >> 1 else 1 - ty)
        if bw <= 0:
            continue
        sim = float(n_world @ normals[qy, qx])
        e = (DISOCCLUSION_NORMAL_WEIGHT * abs(1 - max(0.0, sim))
             + DISOCCLUSION_DEPTH_WEIGHT * min(abs(float(hist.depths()[qy, qx]) - z_e) / z_e, 100.0))
        dr = abs(float(rough[qy, qx]) - r)
        g = 1.0 if dr <= ROUGHNESS_STOP[0] else 1 - _smoothstep(*ROUGHNESS_STOP, dr)
        if g * math.exp(-e) <= TEXEL_THRESHOLD:
            continue
        acc["w"] += bw
        acc["e"] += bw * e
        acc["g"] += bw * g
        acc["rad"] = acc["rad"] + bw * hist.radiance[qy, qx]
        acc["n"] += bw * float(samples[qy, qx])
        acc["sim"] += bw * sim
        acc["r"] += bw * float(rough[qy, qx])
        acc["nu"] += bw * float(hist.noise[qy, qx])
    if acc["w"] < 1e-3:
        return None
    ww = acc["w"]
    return {"F": math.exp(-acc["e"] / ww) * acc["g"] / ww, "rad": acc["rad"] / ww, "n": acc["n"] / ww,
            "sim": acc["sim"] / ww, "r": acc["r"] / ww, "nu": acc["nu"] / ww}


def temporal_reference(radiance, ray_length, frame, cls, hist, cfg):
    """Returns (radiance, variance, samples, choice) with choice 0 none, 1 surface, 2 hit, 3 rejected."""
    h, w = frame.depth.shape
    cam = frame.camera
    out = radiance.astype(np.float64).copy()
    var = np.zeros((h, w))
    samples = np.where(cls.glossy, 1.0, 0.0)
    choice = np.zeros((h, w), np.int8)
    usable = hist is not None and hist.shape == (h, w)
    for y in range(h):
        for x in range(w):
            if not _active(cls, y, x) or cls.mirror[y, x]:
                continue
            if not usable:
                var[y, x], choice[y, x] = 1.0, 3
                continue
            prev = hist.camera
            pxc, pyc = x + 0.5, y + 0.5
            pview = cam.unproject(pxc, pyc, float(frame.depth[y, x]))
            pw = cam.view_to_world(pview)
            n = frame.normal[y, x].astype(np.float64)
            r = float(frame.roughness[y, x])
            m = frame.motion[y, x] if frame.motion is not None else (0.0, 0.0)
            spx, spy = pxc + float(m[0]), pyc + float(m[1])
            s = _fetch(hist, prev, spx, spy, pw, n, r)
            s_ok = s is not None and s["F"] >= DISOCCLUSION_THRESHOLD
            pick = s if s_ok else None
            choice[y, x] = 1 if s_ok else 3
            if r < cfg.hit_reprojection_roughness and ray_length[y, x] > 0:
                o = cam.unproject(pxc, pyc, 0.0)
                d = pview - o
                virt = pview + d / np.linalg.norm(d) * float(ray_length[y, x])
                hpx, hpy, _ = prev.world_to_pixel(cam.view_to_world(virt))
                hh = _fetch(hist, prev, float(hpx), float(hpy), pw, n, r)
                if hh is not None and hh["F"] >= DISOCCLUSION_THRESHOLD and hh["sim"] > NORMAL_SIMILARITY_THRESHOLD:
                    s_sim = s["sim"] if s_ok else -1.0
                    s_dr = abs(s["r"] - r) if s_ok else 1e30
                    if hh["sim"] + 1e-3 > s_sim and abs(hh["r"] - r) < s_dr + 1e-3:
                        pick, choice[y, x] = hh, 2
            if pick is None:
                var[y, x] = 1.0
                continue
            nb = [radiance[qy, qx].astype(np.float64) for qy in range(max(0, y - 1), min(h, y + 2))
                  for qx in range(max(0, x - 1), min(w, x + 2)) if cls.glossy[qy, qx]]
            nb = np.array(nb)
            mean = nb.mean(axis=0)
            std = np.sqrt(np.maximum((nb ** 2).mean(axis=0) - mean ** 2, 0))
            nu = min(max(pick["nu"], 0.0), NOISE_MAX)
            old = pick["rad"]

            def clip(ext):
                ratio = np.max(np.abs(old - mean) / ext)
                return mean + (old - mean) / ratio if ratio > 1 else old
            clipped3 = clip(cfg.clip_box_scale * std + 1e-7 * (1 + mean))            # change detector
            clipped = clip(cfg.clip_box_scale * np.sqrt(std ** 2 + nu * mean ** 2) + 1e-7 * (1 + mean))  # blend
            cap = min(cfg.max_history_samples,
                      max(8.0, cfg.max_history_samples * (1 - math.exp(-100 * float(cls.alpha[y, x])))))
            nn = min(cap, pick["n"] * pick["F"] + 1)
            hw = min(1 - 1 / nn, cfg.temporal_stability)
            cur = radiance[y, x].astype(np.float64)
            res = cur + hw * (clipped - cur)
            out[y, x] = res
            samples[y, x] = nn
            lo, lh = float((cur + hw * (clipped3 - cur)) @ LUMA), float(old @ LUMA)
            rel = abs(lo - lh) / max(lo, lh, cfg.temporal_variance_luminance_floor)
            var[y, x] = min(rel * rel, 1.0)
    return out.astype(np.float32), var.astype(np.float32), samples, choice
