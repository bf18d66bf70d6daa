"""Benchmark of the reflection denoiser stages (spatial, temporal, blur).

`bench_denoise()` times each stage with the JIT warm (median of `repeats`) on frame 2 of a
1920x1080 sequence whose camera moves slightly (so every reprojection path runs), with the real
trace as input (classify + intersect, outside the timings):
- scene="demo": the demo-layout analytic frame (tools/analytic.py, the frame tools/bench_trace.py
  uses): about 1/3 of the pixels are denoised;
- scene="planes": a floor and a wall filling the view, roughness bands over [0, 0.56]: about 61%
  denoised, the heavy case; its input is synthetic noise.
Memory is what the denoiser allocates per frame beyond its inputs, measured with tracemalloc
(NumPy reports its allocations to it) over one spatial -> temporal -> blur call sequence as
core/pipeline.py makes it (the spatial output is dropped once temporal has read it, before the
blur allocates its output), plus, for the peak, the previous history still alive.
"""
from __future__ import annotations

import os
import time
import tracemalloc

import numpy as np

from core.buffers import TILE, Classification
from core.io.camera import look_at_camera
from core.config import MIRROR_ALPHA, SSSRConfig
from core.io.frame import Frame


def _planes_frame(width, height, eye, frame_number, rng):
    cam = look_at_camera(eye, (0.0, 8.0, 1.0), width=width, height=height, fov_x_deg=70.0)
    px, py = cam.pixel_centres()
    pv = cam.unproject(px, py, np.ones((height, width)))          # view point at depth 1
    dirs = cam.view_to_world(pv) - cam.position
    o = cam.position
    # floor z = 0 and wall y = 12
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(dirs[..., 2] < -1e-9, -o[2] / dirs[..., 2], np.inf)
        t_wall = np.where(dirs[..., 1] > 1e-9, (12.0 - o[1]) / dirs[..., 1], np.inf)
    t = np.minimum(t_floor, t_wall)
    on_floor = t_floor <= t_wall
    normal = np.where(on_floor[..., None], np.array([0, 0, 1.0]), np.array([0, -1.0, 0]))
    hit = o + dirs * np.where(np.isfinite(t), t, 0)[..., None]
    depth = np.where(np.isfinite(t), t, 1e10)                     # depth 1 along dirs -> t is depth
    rough = np.clip((np.floor(hit[..., 0] * 0.7) % 8) * 0.08, 0, 1)
    truth = 0.5 + 0.4 * np.sin(hit[..., :1] * 0.9) * np.cos(hit[..., 1:2] * 0.6) * np.array([1.0, 0.8, 0.6])
    radiance = truth + rng.normal(0, 0.2, truth.shape)
    f = Frame.from_arrays(depth=depth, normal=normal, roughness=rough, radiance=np.clip(radiance, 0, None),
                          camera=cam, frame_number=frame_number)
    return f


def classification_from_frame(frame: Frame, cfg: SSSRConfig) -> Classification:
    """Minimal ClassifyTiles (1 ray per quad, no variance rays) for benchmarks and tests."""
    h, w = frame.depth.shape
    alpha = (frame.roughness.astype(np.float32) ** 2)
    glossy = frame.reflective & (frame.roughness < cfg.roughness_threshold)
    mirror = glossy & (alpha < MIRROR_ALPHA)
    needs_dn = glossy & ~mirror
    yy, xx = np.mgrid[0:h, 0:w]
    base = ((xx & 1) == 0) & ((yy & 1) == 0)
    needs_ray = glossy & (~needs_dn | base)
    th, tw = (h + TILE - 1) // TILE, (w + TILE - 1) // TILE
    pad = np.zeros((th * TILE, tw * TILE), bool)
    pad[:h, :w] = needs_dn
    tiles = pad.reshape(th, TILE, tw, TILE).any(axis=(1, 3))
    z = np.zeros((h, w), bool)
    rows, cols = np.nonzero(needs_ray)
    return Classification(glossy=glossy, mirror=mirror, needs_ray=needs_ray, needs_denoiser=needs_dn,
                          copy_h=z, copy_v=z, copy_d=z,
                          ray_list=np.stack([rows, cols], axis=1).astype(np.int32),
                          tile_needs_denoiser=tiles, alpha=alpha)


def _demo_inputs(width, height, cfg):
    from . import analytic as an
    from core.passes.classify import classify_tiles
    from core.passes.depth_pyramid import build_depth_pyramid
    from core.passes.intersect import intersect
    c0 = an.demo_camera(width, height)
    eye = c0.position + np.array([0.03, 0.02, 0.0])
    c1 = look_at_camera(eye, (0.03, 2.5, 0.9), width=width, height=height, fov_x_deg=55.0,
                        clip_start=0.1, clip_end=100.0)
    scene = an.demo_scene()
    out = []
    for k, (cam, prev) in enumerate(((c0, None), (c1, c0))):
        f = an.render(scene, cam, prev_camera=prev, frame_number=k)
        cls = classify_tiles(f, cfg)
        tr = intersect(f, build_depth_pyramid(f), cls, cfg, k)
        out.append((f, cls, tr.radiance, tr.ray_length))
    return out


def _planes_inputs(width, height, cfg):
    rng = np.random.default_rng(1)
    f0 = _planes_frame(width, height, (0.0, 0.0, 1.6), 0, rng)
    f1 = _planes_frame(width, height, (0.02, 0.03, 1.6), 1, rng)
    # motion vectors of the (static) planes under the camera move: project into the previous camera
    p_world = f1.camera.view_to_world(f1.camera.view_positions(f1.depth))
    ppx, ppy, _ = f0.camera.world_to_pixel(p_world)
    px, py = f1.camera.pixel_centres()
    f1.motion = np.nan_to_num(np.stack([ppx - px, ppy - py], -1), nan=1e9).astype(np.float32)
    out = []
    for f in (f0, f1):
        c = classification_from_frame(f, cfg)
        out.append((f, c, f.radiance, np.where(c.glossy, 3.0, 0.0).astype(np.float32)))
    return out


def bench_denoise(width: int = 1920, height: int = 1080, repeats: int = 5, scene: str = "demo") -> dict:
    from core.denoiser.blur import resolve_blur
    from core.denoiser.spatial import resolve_spatial
    from core.denoiser.temporal import resolve_temporal

    cfg = SSSRConfig()
    (f0, c0, r0, l0), (f1, c1, r1, ray_len) = (_demo_inputs if scene == "demo" else _planes_inputs)(width, height, cfg)
    _, _, hist, _ = resolve_temporal(r0, l0, f0, c0, None, cfg)

    times = {"spatial": [], "temporal": [], "blur": []}
    cpu = {"spatial": [], "temporal": [], "blur": []}
    stats = {}
    for _ in range(repeats + 1):  # the first round warms the JIT (and loads the cache)
        t, c = time.perf_counter(), time.process_time()
        s_rad, s_len, stats["spatial"] = resolve_spatial(r1, ray_len, f1, c1, cfg, history=hist)
        times["spatial"].append(time.perf_counter() - t)
        cpu["spatial"].append(time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        t_rad, var, new_hist, stats["temporal"] = resolve_temporal(s_rad, s_len, f1, c1, hist, cfg)
        times["temporal"].append(time.perf_counter() - t)
        cpu["temporal"].append(time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        b_rad, stats["blur"] = resolve_blur(t_rad, f1, c1, cfg, history=new_hist)
        times["blur"].append(time.perf_counter() - t)
        cpu["blur"].append(time.process_time() - c)
    med = {k: float(np.median(v[1:]) * 1e3) for k, v in times.items()}
    npx = width * height
    alloc = new_hist.nbytes + s_rad.nbytes + b_rad.nbytes
    del s_rad, t_rad, var, b_rad, new_hist
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    rad, rl, _ = resolve_spatial(r1, ray_len, f1, c1, cfg, history=hist)
    rad, var, new_hist, _ = resolve_temporal(rad, rl, f1, c1, hist, cfg)   # drops the spatial output
    rad, _ = resolve_blur(rad, f1, c1, cfg, history=new_hist)
    cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del rad, var
    return {
        "width": width, "height": height, "repeats": repeats, "scene": scene,
        "ms_min": {k: round(float(np.min(v[1:]) * 1e3), 2) for k, v in times.items()},
        # CPU time of all threads / 2: what 2 otherwise idle cores would take (the machine is shared)
        "cpu_ms_per_core": {k: round(float(np.median(v[1:]) * 1e3 / 2), 2) for k, v in cpu.items()},
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "ms": {**{k: round(v, 2) for k, v in med.items()}, "total": round(sum(med.values()), 2)},
        "pixels": {k: int(stats[k]["pixels"]) for k in stats},
        "temporal_stats": {k: v for k, v in stats["temporal"].items() if k not in ("ms",)},
        "bytes_per_pixel": {
            "history": new_hist.nbytes / npx,
            "per_frame_allocated": alloc / npx,     # new history + spatial out + blur out
            # measured (tracemalloc) over spatial -> temporal -> blur as the pipeline calls them
            "measured_kept_after_frame": (cur - base) / npx,
            "measured_peak_during_frame": (peak - base) / npx,
            "peak_with_previous_history": (peak - base + hist.nbytes) / npx,
        },
    }


if __name__ == "__main__":
    import json
    print(json.dumps(bench_denoise(), indent=1))
