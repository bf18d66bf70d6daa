"""`python -m tools.bench`: median per-stage timings on 1920x1080 analytic frames (JIT warm).

Prints, with the machine it ran on, each figure next to the project's target for it
(docs/performance.md has the current numbers and what bounds each stage):
- tracing (depth pyramid, classify, intersect) at 1 and 4 samples per quad (targets:
  classify + intersect <= 120 ms at 1 spq, <= 350 ms at 4 spq);
- the denoiser (spatial, temporal, blur) and its memory per pixel (targets: <= 150 ms, <= 64 B/px);
- the whole chain, classification to composite, on frame 3 of a camera move (<= 400 ms);
- the cost against the share of reflective pixels, 0/10/50/100 % (the cost should follow the content);
- a process start with the Numba cache warm (<= 3 s).
Timings on a shared machine are noisy: each figure is a median, the load average is printed. To
compare two versions of the core, use `python -m tools.ab_stages A B` (both in one process,
interleaved), not two runs of this.
"""
from __future__ import annotations

import os
import platform
import subprocess
import sys
import time

import numpy as np

from core.config import FFX_TRACE, SSSRConfig
from core.io.files import write_json


def machine() -> dict:
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numba
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "numba": numba.__version__, "numba_threads": numba.config.NUMBA_NUM_THREADS,
            "load_average": [round(x, 2) for x in os.getloadavg()]}


def _median_ms(fn, repeats):
    fn()  # warm (JIT compile or cache load)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def bench_chain(width=1920, height=1080, repeats=5) -> dict:
    """Whole run_frame (classify .. composite) on frame 3 of a slow camera move: the steady state.
    (Frame 2 traces at full rate: FFX marks every pixel without history with variance 1.)"""
    from . import analytic as an
    from core.io.camera import look_at_camera
    from core.pipeline import run_frame
    cfg = SSSRConfig()
    scene = an.demo_scene()
    cams = [look_at_camera((0.3 + 0.02 * k, -6.5, 2.3), (0.0 + 0.02 * k, 2.5, 0.9), width=width, height=height,
                           fov_x_deg=55.0, clip_start=0.1, clip_end=100.0) for k in range(3)]
    frames = [an.render(scene, c, prev_camera=cams[k - 1] if k else None, frame_number=k + 1)
              for k, c in enumerate(cams)]
    state = run_frame(frames[0], cfg).state
    state = run_frame(frames[1], cfg, state).state
    res = {}

    def once():
        res["r"] = run_frame(frames[2], cfg, state)
    ms = _median_ms(once, repeats)
    rep = res["r"].report
    return {"total_ms": ms, "stages_ms_last": {k: v["ms"] for k, v in rep["stages"].items()},
            "rays": rep["rays_traced"], "variance_rays": rep["variance_rays"],
            "denoised_pixels": rep["denoised_pixels"]}


def bench_light_denoise(width=1920, height=1080, repeats=3) -> dict | None:
    """Open Image Denoise on the Composite's non-SSSR light (passes/light_denoise.py), per quality,
    on the analytic frame with albedo and normal guides; None without pyoidn."""
    from . import analytic as an
    from core.passes import light_denoise
    from core.pipeline import run_frame
    if light_denoise.oidn_module() is None:
        return None
    f = an.demo_frame(width, height, frame_number=1)
    f = type(f).from_arrays(depth=f.depth, normal=f.normal, roughness=f.roughness, radiance=f.radiance,
                            camera=f.camera, glossy_color=f.glossy_color, glossy_direct=f.glossy_direct,
                            glossy_indirect=f.glossy_indirect, environment=f.environment, frame_number=1,
                            denoise_albedo=np.clip(f.glossy_color, 0, 1), denoise_normal=f.normal)
    res = run_frame(f, SSSRConfig(light_denoiser="off"))
    env = f.environment_light(1.0, 65504.0)
    return {q: _median_ms(lambda: light_denoise.denoise_composite(f, res.layers["Reflection"], res.classification,
                                                                   env, q), repeats)
            for q in light_denoise.QUALITIES}


def bench_reflective_share(width=1920, height=1080, repeats=3, shares=(0.0, 0.1, 0.5, 1.0)) -> list[dict]:
    """run_frame time when only a share of the pixels is glossy (the rest rough: no rays, no denoiser)."""
    from . import analytic as an
    from core.io.frame import Frame
    from core.pipeline import run_frame
    cam = an.demo_camera(width, height)
    base = an.render(an.demo_scene(), cam)
    cfg = SSSRConfig()
    rows = []
    order = np.argsort(np.random.default_rng(0).random(width * height // 64))  # random 8x8 tiles
    tile_id = (np.arange(height)[:, None] // 8) * ((width + 7) // 8) + np.arange(width)[None, :] // 8
    for share in shares:
        n_tiles = int(round(share * order.size))
        chosen = np.zeros(tile_id.max() + 1, bool)
        chosen[order[:n_tiles]] = True
        glossy = chosen[tile_id]
        rough = np.where(glossy, 0.15, 0.9).astype(np.float32)
        f = Frame.from_arrays(depth=base.depth, normal=base.normal, roughness=rough, radiance=base.radiance, camera=cam,
                              glossy_color=np.full((height, width, 3), 0.5, np.float32),
                              glossy_indirect=np.zeros((height, width, 3), np.float32),
                              environment=base.environment)
        out = {}

        def once():
            out["r"] = run_frame(f, cfg)
        ms = _median_ms(once, repeats)
        rep = out["r"].report
        rows.append({"share_target": share, "glossy_share": round(rep["glossy_pixels"] / (width * height), 3),
                     "rays": rep["rays_traced"], "total_ms": round(ms, 1)})
    return rows


def cold_start_s() -> float:
    """Seconds for a new process to import the core and run a small frame, Numba cache warm."""
    code = ("from tools import analytic; from core.pipeline import run_frame; "
            "from core.config import SSSRConfig; run_frame(analytic.demo_frame(64, 36), SSSRConfig())")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run([sys.executable, "-c", code], cwd=root, check=True)  # make sure the cache is filled
    ts = []
    for _ in range(3):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], cwd=root, check=True)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main(args) -> int:
    from .bench_denoise import bench_denoise
    from .bench_trace import bench_trace
    w, h, n = args.width, args.height, args.repeats
    out = {"machine": machine(), "size": [w, h]}
    print(f"machine: {out['machine']['cpu']}, {out['machine']['cores']} cores, load {out['machine']['load_average']}")
    print(f"frame: {w}x{h} analytic demo layout, medians of {n} runs, JIT warm\n")
    out["trace"] = {}
    for spq, bar in ((1, 120), (4, 350)):
        t = bench_trace(w, h, samples_per_quad=spq, repeats=n)
        out["trace"][spq] = t
        ci = t["classify_ms"] + t["intersect_ms"]
        print(f"trace {spq} spq: pyramid {t['pyramid_ms']:.1f} ms, classify {t['classify_ms']:.1f} ms, intersect "
              f"{t['intersect_ms']:.1f} ms -> classify+intersect {ci:.1f} ms (bar {bar}); {t['rays']} rays, "
              f"{t['mean_iterations']:.1f} iterations/ray, {t['rays_per_s'] / 1e6:.2f} M rays/s")
        kt = t["intersect_kernels_ms"]
        print(f"  intersect kernels: set-up {kt['setup']:.1f} ms, traversal {kt['traverse']:.1f} ms "
              f"({t['traversal_ns_per_step']:.2f} ns per Hi-Z step, all threads), validation {kt['validate']:.1f} ms")
    # the trace without the fixes measured against the screen-space limit (docs/accuracy.md): what
    # they cost, each a setting
    t = bench_trace(w, h, samples_per_quad=1, repeats=n, cfg=SSSRConfig(**FFX_TRACE))
    out["trace_ffx"] = t
    ci = t["classify_ms"] + t["intersect_ms"]
    d1 = out["trace"][1]["classify_ms"] + out["trace"][1]["intersect_ms"]
    print(f"trace 1 spq, FFX's trace ({' '.join(f'{k}={str(v).lower()}' for k, v in FFX_TRACE.items())}): "
          f"classify+intersect {ci:.1f} ms (bar 120); the defaults' walks and refinement cost {d1 - ci:+.1f} ms")
    d = bench_denoise(w, h, repeats=n)
    out["denoise"] = d
    med, bpp = d["ms"], d["bytes_per_pixel"]
    print(f"denoise: spatial {med['spatial']:.1f} ms, temporal {med['temporal']:.1f} ms, blur {med['blur']:.1f} ms "
          f"-> {med['total']:.1f} ms (bar 150); memory {bpp['per_frame_allocated']:.0f} B/px allocated per frame, "
          f"{bpp['peak_with_previous_history']:.0f} B/px peak with last frame's history (bar 64)")
    c = bench_chain(w, h, repeats=n)
    out["chain"] = c
    print(f"whole chain (frame 3 of a camera move): {c['total_ms']:.1f} ms (bar 400); {c['rays']} rays "
          f"({c['variance_rays']} added by variance-guided tracing)")
    od = bench_light_denoise(w, h, repeats=max(3, n // 2))
    out["light_denoise_ms"] = od
    print("light denoiser (OIDN on the non-SSSR light, the scene's quality; only where the scene denoises): "
          + (", ".join(f"{q} {ms:.0f} ms" for q, ms in od.items()) if od else "pyoidn not installed"))
    rows = bench_reflective_share(w, h, repeats=max(3, n // 2))
    out["reflective_share"] = rows
    print("cost vs reflective share: " + ", ".join(f"{r['glossy_share']:.0%}: {r['total_ms']:.0f} ms ({r['rays']} rays)"
                                                  for r in rows))
    cs = cold_start_s()
    out["cold_start_s"] = cs
    print(f"process start + small frame, Numba cache warm: {cs:.2f} s (bar 3)")
    if getattr(args, "json", None):
        write_json(args.json, out, indent=1)
        print(f"wrote {args.json}")
    return 0


def cli(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m tools.bench", description="median per-stage timings on analytic frames")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", metavar="FILE", help="also write every figure to FILE")
    ap.add_argument("--backend", choices=("cpu", "gpu"), default="cpu",
                    help="gpu: the GPU passes' times against the Numba chain in the same run (tools/bench_gpu.py)")
    ap.add_argument("--sizes", default="1920x1080,3840x2160", help="with --backend gpu: frame sizes, WxH,...")
    ap.add_argument("--gpu-only", action="store_true", help="with --backend gpu: the GPU passes alone, no Numba chain")
    args = ap.parse_args(argv)
    if args.backend == "gpu":
        from .bench_gpu import main as gpu_main
        return gpu_main(args)
    for name in ("width", "height"):
        if getattr(args, name) < 16:
            ap.error(f"--{name} {getattr(args, name)}: the bench frame needs at least 16 pixels")
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: at least 1")
    return main(args)


if __name__ == "__main__":
    sys.exit(cli())
