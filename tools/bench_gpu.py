"""`python -m tools.bench --backend gpu`: the GPU backend's per-pass times against the Numba chain
in the same process, on frame 3 of the analytic camera move (tools/bench.py bench_chain's frames).

Per size (default 1920x1080 and 3840x2160):
- GPU passes: classify, depth pyramid, blue noise, intersect, spatial, temporal, blur and
  composite recorded into one command buffer on the frame's buffers already uploaded (the EXR read
  and the upload excluded; the history of frame 2 on the GPU), each a compute pass with timestamp
  queries where the adapter has them (else only the wall time around the submitted frame); medians
  of --repeats submits;
- the upload of the frame's passes and the readback of what run_frame still reads (the
  classification's flags and the trace's ray length and confidence, for the report and the debug
  layers), measured;
- the chain as run_frame runs it with backend=gpu (the GPU passes with their transfers) and with
  backend=cpu (Numba), medians, per stage.
Targets (issue 22): the whole chain <= 2 ms at 1920x1080 and <= 8 ms at 3840x2160 on an H100 or
H200.
"""
from __future__ import annotations

import time

import numpy as np

from core.config import SSSRConfig

TARGET_MS = {(1920, 1080): 2.0, (3840, 2160): 8.0}


def _frames(w, h):
    from core.io.camera import look_at_camera
    from . import analytic as an
    scene = an.demo_scene()
    cams = [look_at_camera((0.3 + 0.02 * k, -6.5, 2.3), (0.0 + 0.02 * k, 2.5, 0.9), width=w, height=h,
                           fov_x_deg=55.0, clip_start=0.1, clip_end=100.0) for k in range(3)]
    return [an.render(scene, c, prev_camera=cams[k - 1] if k else None, frame_number=k + 1)
            for k, c in enumerate(cams)]


def _chain(frames, cfg, repeats):
    """Median run_frame ms of frame 3 (history from frames 1, 2) and the last report."""
    from core.pipeline import run_frame
    state = run_frame(frames[0], cfg).state
    state = run_frame(frames[1], cfg, state).state
    run_frame(frames[2], cfg, state)  # warm
    ts, rep = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = run_frame(frames[2], cfg, state)
        ts.append((time.perf_counter() - t0) * 1e3)
        rep = res.report
    return float(np.median(ts)), rep, state


def _gpu_passes(ctx, frame, cfg, state, repeats):
    """Per-pass GPU ms (timestamps, or None) and the wall ms of the whole submitted frame, medians;
    the upload and readback ms and bytes."""
    from core.gpu import blur as gb, classify as gc, composite as gco, depth_pyramid as gp, intersect as gi
    from core.gpu import spatial as gs, temporal as gt
    from core.gpu.chain import half_readback_allowed
    from core.gpu.runtime import Recorder, read_many, upload
    t0 = time.perf_counter()
    bufs = gco.frame_buffers(ctx, frame)
    bufs["roughness"] = gc.frame_buffers(ctx, frame)[2]
    up_bytes = sum(getattr(frame, k).nbytes for k in ("depth", "normal", "radiance", "glossy_color",
                                                      "glossy_indirect", "roughness"))
    if frame.motion is not None:
        motion = np.ascontiguousarray(frame.motion, np.float32)
        bufs["motion"] = upload(ctx, motion, "motion")
        up_bytes += motion.nbytes
    upload_ms = (time.perf_counter() - t0) * 1e3
    variance = state.variance
    history = gt.on_gpu(ctx, state.history)  # on the GPU already after the GPU chain's frames
    env = frame.environment_light(cfg.environment_intensity, cfg.radiance_clamp)
    h, w = frame.height, frame.width
    per, walls, last = {}, [], None
    for k in range(repeats + 1):  # the first compiles the pipelines
        rec = Recorder(ctx, timing=True)
        cls = gc.encode_classify(rec, bufs["depth"], bufs["normal"], bufs["roughness"], h, w, cfg, variance)
        pyr = gp.encode_depth_pyramid(rec, bufs["depth"], h, w, frame.camera.is_orthographic)
        tr = gi.encode_intersect(rec, frame, pyr, cls, bufs["normal"], bufs["radiance"], cfg,
                                 frame.frame_number + cfg.seed)  # as run_frame: frame + seed
        halves = gi.encode_halves(rec, tr, gi.LAYER_PLANES) if half_readback_allowed(frame, cfg) else None
        sp = gs.encode_spatial(rec, frame, tr.rad, bufs, cls.flags, cls.flag_words, cfg, history)
        new, _ = gt.encode_temporal(rec, frame, cfg, sp, tr.length, bufs, cls.flags, cls.flag_words, cls.alpha, history)
        planes = gb.history_planes(ctx, new, h, w)  # the blur's luminance stop: the new history's
        blurred = gb.encode_blur(rec, h, w, new.rad, bufs["roughness"], cls.flags, cls.flag_words, cfg, planes)
        gco.encode_composite(rec, h, w, bufs, cls.flags, blurred, env, True, True)
        rec.submit()
        if k:
            walls.append(rec.wall_ms)
            for name, v in rec.times_ms().items():
                per.setdefault(name, []).append(v)
        last = (cls, tr, halves)
    cls, tr, halves = last
    got = []

    def reader(items):  # what the chain still reads back (the report, the debug layers), counted
        out = read_many(ctx, items)
        got.extend(out)
        return out
    t0 = time.perf_counter()
    c = gc.to_cpu(ctx, cls, reader=reader)
    trace = gi.to_cpu(ctx, tr, c.ray_count, reader=reader, halves=halves)
    trace.confidence  # what the debug layers read (with the ray length); the rest stays deferred
    readback_ms = (time.perf_counter() - t0) * 1e3
    rb_bytes = sum(a.nbytes for a in got)
    med = {k: (None if any(x is None for x in v) else float(np.median(v))) for k, v in per.items()}
    return {"pass_ms": med, "frame_wall_ms": float(np.median(walls)), "upload_ms": upload_ms,
            "upload_bytes": int(up_bytes), "readback_ms": readback_ms, "readback_bytes": int(rb_bytes),
            "rays": c.ray_count, "readback_format": trace.stats["readback"]}


def bench_size(ctx, w, h, repeats, gpu_only: bool = False) -> dict:
    """gpu_only: the GPU passes alone, without the Numba chains (no history: the spatial guide and
    the blur's luminance stop are off), for machines where Numba does not run."""
    from core.pipeline import SequenceState
    frames = _frames(w, h)
    gcfg = SSSRConfig(backend="gpu", gpu_allow_cpu_adapter=True)
    if gpu_only:
        passes = _gpu_passes(ctx, frames[2], gcfg, SequenceState(), repeats)
        return {"size": [w, h], "gpu": passes, "rays": passes["rays"], "gpu_only": True}
    cpu_ms, cpu_rep, _ = _chain(frames, SSSRConfig(backend="cpu"), repeats)
    gpu_ms, gpu_rep, state = _chain(frames, gcfg, repeats)
    passes = _gpu_passes(ctx, frames[2], gcfg, state, repeats)
    return {"size": [w, h], "cpu_chain_ms": cpu_ms, "cpu_stages_ms": {k: v["ms"] for k, v in cpu_rep["stages"].items()},
            "gpu_chain_ms": gpu_ms, "gpu_chain_stages_ms": {k: v["ms"] for k, v in gpu_rep["stages"].items()},
            "gpu": passes, "rays": cpu_rep["rays_traced"]}


def _fmt(v):
    return "n/a" if v is None else f"{v:.3f}"


def report(r: dict, ctx) -> None:
    w, h = r["size"]
    g = r["gpu"]
    pm = g["pass_ms"]
    gpu_sum = sum(v for v in pm.values() if v is not None) if all(v is not None for v in pm.values()) else None
    if r.get("gpu_only"):
        print(f"\n{w}x{h}, frame 3 of the camera move (no history), {r['rays']} rays; GPU passes on "
              f"{ctx.adapter_name}: " + ", ".join(f"{k} {_fmt(v)} ms" for k, v in pm.items())
              + f"; sum {_fmt(gpu_sum)} ms, wall {g['frame_wall_ms']:.3f} ms; upload {g['upload_ms']:.1f} ms, "
              f"readback {g['readback_ms']:.1f} ms ({g['readback_bytes'] / 2**20:.1f} MiB)")
        return
    cpu = r["cpu_stages_ms"]
    print(f"\n{w}x{h}, frame 3 of the camera move, {r['rays']} rays")
    print(f"  GPU passes ({ctx.adapter_name}; {'timestamp queries' if ctx.timestamps else 'wall time'}), "
          "frame already uploaded:")
    for k in ("classify", "depth_pyramid", "blue_noise", "intersect", "pack_half", "spatial", "temporal", "blur",
              "composite"):
        cpu_k = cpu.get(k)
        extra = f"   Numba {cpu_k:.1f} ms" if cpu_k is not None else {
            "blue_noise": "   (Numba: inside intersect)", "pack_half": "   (the trace as float16 for readback)"}[k]
        print(f"    {k:14s} {_fmt(pm.get(k)):>9s} ms{extra}")
    print(f"    {'sum':14s} {_fmt(gpu_sum):>9s} ms; wall time of the submitted frame {g['frame_wall_ms']:.3f} ms")
    print(f"  upload of the frame's passes {g['upload_ms']:.1f} ms ({g['upload_bytes'] / 2**20:.1f} MiB); readback "
          f"of the classification and the trace {g['readback_ms']:.1f} ms ({g['readback_bytes'] / 2**20:.1f} MiB, "
          f"trace as {g['readback_format']})")
    target = TARGET_MS.get((w, h))
    t = f" (target {target} ms for the whole chain on an H100/H200)" if target else ""
    print(f"  chain as run_frame runs it: backend=gpu {r['gpu_chain_ms']:.1f} ms, backend=cpu (Numba) "
          f"{r['cpu_chain_ms']:.1f} ms{t}")
    if gpu_sum:
        same = sum(cpu[k] for k in ("classify", "depth_pyramid", "intersect", "spatial", "temporal", "blur", "composite"))
        print(f"  GPU passes vs the same Numba stages: {same / gpu_sum:.1f}x")


def main(args) -> int:
    from core.gpu.device import open_device
    from .bench import machine
    ctx = open_device(allow_cpu_adapter=True)
    m = machine()
    print(f"machine: {m['cpu']}, {m['cores']} cores, Numba {m['numba']} ({m['numba_threads']} threads), "
          f"load {m['load_average']}")
    print(f"GPU adapter: {ctx.adapter_name}; subgroups {ctx.subgroups}; timestamp queries {ctx.timestamps}")
    sizes = [tuple(int(x) for x in s.lower().split("x")) for s in args.sizes.split(",")]
    out = {"machine": m, "adapter": ctx.describe(), "sizes": []}
    for w, h in sizes:
        r = bench_size(ctx, w, h, args.repeats, gpu_only=getattr(args, "gpu_only", False))
        out["sizes"].append(r)
        report(r, ctx)
    if getattr(args, "json", None):
        from core.io.files import write_json
        write_json(args.json, out, indent=1)
        print(f"wrote {args.json}")
    return 0
