"""Benchmark of the tracing passes on the demo-layout analytic frame (the trace's speed targets:
classify + intersect <= 120 ms at 1 sample per quad, <= 350 ms at 4, at 1920x1080).

bench_trace() builds the frame with tools/analytic.py (outside the timings), warms the JIT, then
reports median per-stage wall times over `repeats` runs.
"""
from __future__ import annotations

import os
import time

import numpy as np

from core.passes.classify import classify_tiles
from core.config import SSSRConfig
from core.passes.depth_pyramid import build_depth_pyramid
from core.passes.intersect import intersect

from . import analytic


def bench_trace(width=1920, height=1080, samples_per_quad=1, repeats=5, frame=None, cfg=None) -> dict:
    """Median ms per stage (pyramid, classify, intersect), rays, iterations/ray, rays/s.

    Pass `frame` to time another frame (then width/height are ignored)."""
    t0 = time.perf_counter()
    if frame is None:
        frame = analytic.demo_frame(width, height)
    build_s = time.perf_counter() - t0
    cfg = (cfg or SSSRConfig()).with_overrides(samples_per_quad=samples_per_quad)
    t0 = time.perf_counter()
    pyr = build_depth_pyramid(frame)
    cls = classify_tiles(frame, cfg)
    intersect(frame, pyr, cls, cfg, 0)
    warm_s = time.perf_counter() - t0
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    times = {"pyramid": [], "classify": [], "intersect": []}
    kernels = {"setup": [], "traverse": [], "validate": []}
    res = None
    for i in range(max(1, int(repeats))):
        t = time.perf_counter()
        pyr = build_depth_pyramid(frame)
        t1 = time.perf_counter()
        cls = classify_tiles(frame, cfg)
        t2 = time.perf_counter()
        res = intersect(frame, pyr, cls, cfg, i)
        t3 = time.perf_counter()
        times["pyramid"].append(t1 - t)
        times["classify"].append(t2 - t1)
        times["intersect"].append(t3 - t2)
        for k in kernels:
            kernels[k].append(res.stats[k + "_seconds"])
    med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    best = {k: float(np.min(v)) * 1e3 for k, v in times.items()}
    rays = cls.ray_count
    return {
        "width": frame.width, "height": frame.height, "samples_per_quad": int(samples_per_quad),
        "repeats": int(repeats),
        "pyramid_ms": med["pyramid"], "classify_ms": med["classify"], "intersect_ms": med["intersect"],
        "classify_plus_intersect_ms": med["classify"] + med["intersect"],
        # intersect's three kernels: ray set-up + VNDF, Hi-Z traversal, validation + quad copies
        "intersect_kernels_ms": {k: float(np.median(v)) * 1e3 for k, v in kernels.items()},
        "total_ms": sum(med.values()),
        "rays": int(rays), "mean_iterations": float(res.iterations.mean()) if rays else 0.0,
        "rays_per_s": float(rays / (med["intersect"] / 1e3)) if med["intersect"] > 0 else 0.0,
        "iterations_per_s": float(res.iterations.sum() / (med["intersect"] / 1e3)) if med["intersect"] > 0 else 0.0,
        "traversal_ns_per_step": (float(np.median(kernels["traverse"])) * 1e9 / max(1, int(res.iterations.sum()))),
        "confident_hits": int(res.stats["confident_hits"]),
        "min_ms": best,  # least-disturbed run: the machine is shared, medians include others' load
        "frame_build_s": build_s, "warmup_s": warm_s,
        "load_average_1min": load_before,  # > cores means the timings are inflated
    }


if __name__ == "__main__":
    import json
    for spq in (1, 4):
        print(json.dumps(bench_trace(samples_per_quad=spq), indent=1))
