"""`python -m tools.profile_gpu_host [WxH] [--frames N]`: where run_frame's host time goes with
backend=gpu, on frame 3 of tools/bench_gpu.py's camera move (history of frames 1 and 2).

Prints the median run_frame ms over N frames, the GPU report's upload / wait / readback ms, and the
wall ms per frame spent in each host step, timed by wrapping it: wgpu object creation through
core/gpu/runtime.py (`upload`, `zeros`, `uniform`, `bind`, `pipeline`), the command buffers'
submits, the staging buffers (`Uploader.upload`: packing; `Readback.finish`: waiting for the GPU,
then copying out), and the pipeline's own host steps (debug layers, the camera-cut test, the flags'
unpacking). Then the mapped readback memory's copy rate against ordinary memory (57 MiB).
Wrapped steps nest (Readback.finish holds the wait), so the rows do not add up to the total. For an
A/B of two versions, run it in each checkout alternately on one machine."""
from __future__ import annotations

import argparse
import collections
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.profile_gpu_host", description=__doc__.split("\n\n")[0])
    ap.add_argument("size", nargs="?", default="1920x1080", help="WxH (default 1920x1080)")
    ap.add_argument("--frames", type=int, default=10, help="frames timed (default 10)")
    args = ap.parse_args(argv)
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
        if w < 16 or h < 16:
            raise ValueError
    except ValueError:
        ap.error(f"size must be WxH of at least 16x16, got {args.size!r}")

    import core.gpu.runtime as rt
    import core.gpu.transfer as tr
    import core.kernels.staging as stg
    import core.pipeline as pl
    from core.backend import select_passes
    from .bench_gpu import GPU_CFG, _frames

    acc, cnt = collections.defaultdict(float), collections.Counter()

    def timed(obj, name, label):
        f = getattr(obj, name)

        def g(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                acc[label] += time.perf_counter() - t0
                cnt[label] += 1
        setattr(obj, name, g)

    for n in ("upload", "zeros", "uniform", "bind", "pipeline"):
        timed(rt, n, f"runtime.{n}")
    timed(rt.Recorder, "submit", "Recorder.submit")
    timed(tr.Uploader, "upload", "Uploader.upload")
    timed(tr.Readback, "finish", "Readback.finish")
    for n in ("debug_layers", "camera_cut"):
        timed(pl, n, f"pipeline.{n}")
    timed(stg, "unpack_flags", "staging.unpack_flags")

    frames, cfg = _frames(w, h), GPU_CFG
    state = pl.run_frame(frames[0], cfg).state
    state = pl.run_frame(frames[1], cfg, state).state
    for _ in range(3):  # pipelines, buffers and kernels made
        pl.run_frame(frames[2], cfg, state)
    passes = select_passes(cfg)
    acc.clear()
    cnt.clear()
    ts = []
    for _ in range(args.frames):
        t0 = time.perf_counter()
        res = pl.run_frame(frames[2], cfg, state)
        ts.append((time.perf_counter() - t0) * 1e3)
    b = res.report["backend"]
    print(f"{w}x{h} on {passes.ctx.adapter_name}: run_frame median {np.median(ts):.1f} ms, min {min(ts):.1f} ms "
          f"({args.frames} frames); upload {b['upload_ms']:.2f}, waiting for the GPU {b['wait_ms']:.2f}, "
          f"copying out {b['readback_ms']:.2f} ms")
    for k, v in sorted(acc.items(), key=lambda kv: -kv[1]):
        print(f"  {k:24s} {v / args.frames * 1e3:8.2f} ms a frame  {cnt[k] / args.frames:5.1f} calls")

    import wgpu
    n = 57 * 2**20
    buf = passes.ctx.device.create_buffer(size=n, usage=wgpu.BufferUsage.MAP_READ | wgpu.BufferUsage.COPY_DST)
    pre, src = np.empty(n // 4, np.uint32), np.ones(n // 4, np.uint32)
    rates = []
    for _ in range(3):
        buf.map_sync(wgpu.MapMode.READ)
        mem = np.frombuffer(buf.read_mapped(0, n, copy=False), np.uint32)
        t0 = time.perf_counter()
        stg.copy_words(mem, pre)
        t1 = time.perf_counter()
        stg.copy_words(src, pre)
        t2 = time.perf_counter()
        del mem
        buf.unmap()
        rates.append((t1 - t0, t2 - t1))
    mapped, ordinary = (min(r[i] for r in rates) * 1e3 for i in (0, 1))
    print(f"  57 MiB out of the mapped readback memory {mapped:.2f} ms, between ordinary buffers {ordinary:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
