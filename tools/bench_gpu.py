"""`python -m tools.bench --backend gpu` (or `python -m tools.bench_gpu`, with --sequence): the GPU
backend's per-pass times against the Numba chain in the same process, on frame 3 of the analytic
camera move (tools/bench.py bench_chain's frames).

Per size (default 1920x1080 and 3840x2160):
- GPU passes: classify, depth pyramid, blue noise, intersect, spatial, temporal, blur and
  composite recorded into one command buffer on the frame's buffers already uploaded (the history
  of frame 2 on the GPU), each a compute pass with timestamp queries where the adapter has them
  (else only the wall time around the submitted frame); medians of --repeats submits;
- the transfers as the chain makes them (core/gpu/transfer.py): the frame's passes packed into the
  persistent staging buffer (float16 but depth; host time) and copied and widened on the GPU (the
  submit's wall time), the readback of what run_frame reads (the layers, the classification's
  counters and flags, the trace's counters and layer planes) through the persistent readback
  buffer; medians;
- the chain as run_frame runs it with backend=gpu (the GPU passes with their transfers, EXR
  decoding excluded) and with backend=cpu (Numba), medians, per stage, with the GPU report's
  transfer times (upload: host packing; wait: the submitted work running; readback: copying out);
  and with backend=gpu and debug_layers=false (the diagnostic layers neither built nor read back);
- with --sequence N (`python -m tools.bench_gpu`; default 24 at the first size), `core run`'s loop
  (core/runner.py run_into: EXR read, run_frame, EXR and JSON written) over N frames written as
  Blender-like EXRs, frames per second on each backend (the first frame, which compiles the
  shaders, left out).
Targets (issue 31): 1080p GPU passes <= 1.5 ms and run_frame backend=gpu <= 8 ms; 4K passes <= 6 ms
and run_frame <= 30 ms; backend=gpu faster than backend=cpu at every size.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from core.config import SSSRConfig

TARGET_MS = {(1920, 1080): (1.5, 8.0), (3840, 2160): (6.0, 30.0)}  # (GPU passes, run_frame backend=gpu)
GPU_CFG = SSSRConfig(backend="gpu", gpu_allow_cpu_adapter=True)
PASS_ORDER = ("upload", "classify", "depth_pyramid", "blue_noise", "intersect", "pack_half", "spatial", "temporal",
              "blur", "composite", "variance_codes")


def _frames(w, h):
    from core.io.camera import look_at_camera
    from . import analytic as an
    scene = an.demo_scene()
    cams = [look_at_camera((0.3 + 0.02 * k, -6.5, 2.3), (0.0 + 0.02 * k, 2.5, 0.9), width=w, height=h,
                           fov_x_deg=55.0, clip_start=0.1, clip_end=100.0) for k in range(3)]
    return [an.render(scene, c, prev_camera=cams[k - 1] if k else None, frame_number=k + 1)
            for k, c in enumerate(cams)]


def _med(xs):
    return None if not xs or any(x is None for x in xs) else float(np.median(xs))


def _chain(frames, cfg, repeats):
    """Median run_frame ms of frame 3 (history from frames 1, 2), the last report and the medians
    of the GPU report's transfer figures."""
    from core.pipeline import run_frame
    state = run_frame(frames[0], cfg).state
    state = run_frame(frames[1], cfg, state).state
    run_frame(frames[2], cfg, state)  # warm
    ts, rep, tr = [], None, {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = run_frame(frames[2], cfg, state)
        ts.append((time.perf_counter() - t0) * 1e3)
        rep = res.report
        for k in ("upload_ms", "wait_ms", "readback_ms"):
            if k in rep["backend"]:
                tr.setdefault(k, []).append(rep["backend"][k])
    return float(np.median(ts)), rep, state, {k: _med(v) for k, v in tr.items()}


def _gpu_passes(ctx, frame, cfg, state, repeats):
    """Per-pass GPU ms (timestamps, or None) and the wall ms of the whole submitted frame, medians;
    the upload's host packing and GPU copy ms and bytes; the readback's ms and bytes."""
    from core.gpu import blur as gb, classify as gc, composite as gco, depth_pyramid as gp, intersect as gi
    from core.gpu import spatial as gs
    from core.gpu.buffers import history_on_gpu
    from core.gpu.chain import INPUTS, half_readback_allowed
    from core.gpu.runtime import Recorder
    from core.gpu.transfer import Readback, Uploader
    planes = {k: getattr(frame, k) for k in INPUTS if getattr(frame, k) is not None}
    up, rb = Uploader(ctx), Readback(ctx)
    pack, copy = [], []
    for k in range(repeats + 1):  # the first makes the buffers and compiles the widening shader
        t0 = time.perf_counter()
        rec = Recorder(ctx, timing=False)
        bufs, sent = up.upload(rec, planes, cfg.gpu_half_inputs)
        t1 = time.perf_counter()
        rec.submit()
        if k:
            pack.append((t1 - t0) * 1e3)
            copy.append((time.perf_counter() - t1) * 1e3)
    host = _host_copies(planes, up, repeats)
    variance = state.variance
    from core.gpu import temporal as gt
    history = history_on_gpu(ctx, state.history)  # on the GPU already after the GPU chain's frames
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
        planes_ns = gb.history_planes(ctx, new, h, w)  # the blur's luminance stop: the new history's
        blurred = gb.encode_blur(rec, h, w, new.rad, bufs["roughness"], cls.flags, cls.flag_words, cfg, planes_ns)
        refl, comp = gco.encode_composite(rec, h, w, bufs, cls.flags, blurred, env, True, True)
        rec.submit()
        if k:
            walls.append(rec.wall_ms)
            for name, v in rec.times_ms().items():
                per.setdefault(name, []).append(v)
        last = (cls, tr, halves, refl, comp)
    cls, tr, halves, refl, comp = last
    th, tw = -(-h // 8), -(-w // 8)
    items = ([(cls.counters, np.uint32, (4,)), (cls.flags, np.uint32, (h, cls.flag_words)), (cls.tiles, np.uint32, (th, tw))]
             + gi.stats_items(tr) + gi.layer_items(tr, halves)
             + [(refl, np.float32, (h, w, 3)), (comp, np.float32, (h, w, 3))])
    rbs, rbw, got = [], [], None
    for k in range(repeats + 1):
        t0 = time.perf_counter()
        rec = Recorder(ctx, timing=False)
        places = rb.record(rec, items)
        rec.submit(block=False)
        got, waited = rb.finish(places)
        if k:
            rbs.append((time.perf_counter() - t0) * 1e3)
            rbw.append(waited)
    return {"pass_ms": {k: _med(v) for k, v in per.items()}, "frame_wall_ms": float(np.median(walls)), **host,
            "upload_pack_ms": _med(pack), "upload_copy_ms": _med(copy), "upload_bytes": int(sent),
            "upload_bytes_float32": int(sum(np.asarray(a).size * 4 for a in planes.values())),
            "inputs_as": dict(up.last), "readback_ms": _med(rbs), "readback_wait_ms": _med(rbw), "readback_bytes": int(sum(a.nbytes for a in got)),
            "rays": int(got[0][0]), "readback_format": "float16" if halves else "float32"}


def _host_copies(planes, up, repeats) -> dict:
    """What bounds the host side of a transfer: the same packing into ordinary memory instead of
    the mapped staging buffer, and a plain parallel copy of the packed bytes into the mapped
    buffer and out of ordinary memory (medians)."""
    from core.kernels.staging import copy_words, pack_f16
    from core.gpu.transfer import HALF_PLANES
    import wgpu
    arrays = {k: np.ascontiguousarray(a, np.float32).reshape(-1) for k, a in planes.items()}
    nbytes = sum(a.size * (2 if k in HALF_PLANES else 4) for k, a in arrays.items())
    nbytes -= nbytes % 4
    host = np.empty(up.size, np.uint8)
    other = np.empty(up.size, np.uint8)
    pack_host, to_mapped, host_copy = [], [], []
    for k in range(repeats + 1):
        t0 = time.perf_counter()
        o = 0
        for name, a in arrays.items():
            if name in HALF_PLANES:
                pack_f16(a.view(np.uint32), host[o:o + 2 * a.size].view(np.uint16))
            else:
                copy_words(a.view(np.uint32), host[o:o + 4 * a.size].view(np.uint32))
            o += -(-(4 * a.size) // 256) * 256
        t1 = time.perf_counter()
        up.staging.map_sync(wgpu.MapMode.WRITE)
        mem = np.frombuffer(up.staging._experimental_get_mapped_range(0, up.size), np.uint8)
        t2 = time.perf_counter()
        copy_words(host[:nbytes].view(np.uint32), mem[:nbytes].view(np.uint32))
        t3 = time.perf_counter()
        del mem
        up.staging.unmap()
        copy_words(host[:nbytes].view(np.uint32), other[:nbytes].view(np.uint32))
        t4 = time.perf_counter()
        if k:
            pack_host.append((t1 - t0) * 1e3)
            to_mapped.append((t3 - t2) * 1e3)
            host_copy.append((t4 - t3) * 1e3)
    return {"pack_into_host_memory_ms": _med(pack_host), "copy_packed_into_mapped_ms": _med(to_mapped),
            "copy_packed_host_to_host_ms": _med(host_copy), "packed_bytes": int(nbytes)}


def bench_size(ctx, w, h, repeats, gpu_only: bool = False) -> dict:
    """gpu_only: the GPU passes alone, without the Numba chains (no history: the spatial guide and
    the blur's luminance stop are off), for machines where Numba does not run."""
    from core.pipeline import SequenceState
    frames = _frames(w, h)
    if gpu_only:
        passes = _gpu_passes(ctx, frames[2], GPU_CFG, SequenceState(), repeats)
        return {"size": [w, h], "gpu": passes, "rays": passes["rays"], "gpu_only": True}
    cpu_ms, cpu_rep, _, _ = _chain(frames, SSSRConfig(backend="cpu"), repeats)
    gpu_ms, gpu_rep, state, transfers = _chain(frames, GPU_CFG, repeats)
    lean_ms, lean_rep, _, _ = _chain(frames, GPU_CFG.with_overrides(debug_layers=False), repeats)
    passes = _gpu_passes(ctx, frames[2], GPU_CFG, state, repeats)
    be = gpu_rep["backend"]
    return {"size": [w, h], "cpu_chain_ms": cpu_ms, "cpu_stages_ms": {k: v["ms"] for k, v in cpu_rep["stages"].items()},
            "gpu_chain_ms": gpu_ms, "gpu_chain_stages_ms": {k: v["ms"] for k, v in gpu_rep["stages"].items()},
            "gpu_chain_transfers_ms": transfers, "gpu_chain_gpu_ms": be.get("gpu_ms"),
            "gpu_chain_bytes": {"upload": be["upload_bytes"], "readback": be["readback_bytes"],
                                "readback_by_stage": be["readback_bytes_by_stage"]},
            "gpu_chain_lean_ms": lean_ms, "gpu_chain_lean_readback_bytes": lean_rep["backend"]["readback_bytes"],
            "gpu": passes, "rays": cpu_rep["rays_traced"]}


def _write_sequence(folder: Path, w: int, h: int, n: int) -> list[Path]:
    """n Blender-like EXRs of the analytic camera move (its three frames in turn, numbered 1 .. n)."""
    from tests.support.exr_fixtures import write_blender_like_exr
    frames = _frames(w, h)
    paths = []
    for k in range(n):
        f = frames[k % 3]
        rgba = np.concatenate([f.radiance, np.ones((h, w, 1), np.float32)], -1)
        passes = {"Combined": (("R", "G", "B", "A"), rgba), "Depth": (("Z",), f.depth[..., None]),
                  "Normal": (("X", "Y", "Z"), f.normal), "Roughness": (("X",), f.roughness[..., None]),
                  "Glossy Color": (("R", "G", "B"), f.glossy_color),
                  "Glossy Direct": (("R", "G", "B"), f.glossy_direct if f.glossy_direct is not None
                                    else np.zeros((h, w, 3), np.float32)),
                  "Glossy Indirect": (("R", "G", "B"), f.glossy_indirect),
                  "Vector": (("X", "Y", "Z", "W"), np.zeros((h, w, 4), np.float32))}
        p = folder / f"seq_{k + 1:04d}.exr"
        write_blender_like_exr(p, passes, camera=f.camera, frame=k + 1)
        paths.append(p)
    return paths


def bench_sequence(w: int, h: int, n: int) -> dict:
    """Frames per second of core/runner.py run_into over n EXRs, backend=gpu and backend=cpu (the
    first frame left out: it compiles the GPU's pipelines)."""
    from core.runner import run_into
    out = {"size": [w, h], "frames": n}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        paths = _write_sequence(tmp, w, h, n)
        for name, cfg in (("gpu", GPU_CFG), ("cpu", SSSRConfig(backend="cpu"))):
            done = []
            dest = tmp / name
            dest.mkdir()
            run_into(paths, dest, cfg, progress=lambda i, total, rep: done.append(time.perf_counter()))
            steady = (len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 else None
            out[f"{name}_fps"] = steady
    return out


def _fmt(v):
    return "n/a" if v is None else f"{v:.3f}"


def report(r: dict, ctx) -> None:
    w, h = r["size"]
    g = r["gpu"]
    pm = g["pass_ms"]
    gpu_sum = sum(v for k, v in pm.items() if v is not None and k != "upload") if all(
        v is not None for v in pm.values()) else None
    if r.get("gpu_only"):
        print(f"\n{w}x{h}, frame 3 of the camera move (no history), {r['rays']} rays; GPU passes on "
              f"{ctx.adapter_name}: " + ", ".join(f"{k} {_fmt(v)} ms" for k, v in pm.items())
              + f"; sum {_fmt(gpu_sum)} ms, wall {g['frame_wall_ms']:.3f} ms; upload {_fmt(g['upload_pack_ms'])} + "
              f"{_fmt(g['upload_copy_ms'])} ms, readback {_fmt(g['readback_ms'])} ms ({g['readback_bytes'] / 2**20:.1f} MiB)")
        return
    cpu = r["cpu_stages_ms"]
    print(f"\n{w}x{h}, frame 3 of the camera move, {r['rays']} rays")
    print(f"  GPU passes ({ctx.adapter_name}; {'timestamp queries' if ctx.timestamps else 'wall time'}), "
          "frame already uploaded:")
    for k in PASS_ORDER:
        if k not in pm:
            continue
        cpu_k = cpu.get(k)
        extra = f"   Numba {cpu_k:.1f} ms" if cpu_k is not None else {
            "blue_noise": "   (Numba: inside intersect)", "pack_half": "   (the trace's layer planes as float16)",
            "upload": "", "variance_codes": ""}.get(k, "")
        print(f"    {k:14s} {_fmt(pm.get(k)):>9s} ms{extra}")
    print(f"    {'sum':14s} {_fmt(gpu_sum):>9s} ms; wall time of the submitted frame {g['frame_wall_ms']:.3f} ms")
    print(f"  upload of the frame's passes: {g['upload_bytes'] / 2**20:.1f} MiB ({g['upload_bytes_float32'] / 2**20:.1f} MiB "
          f"as float32), packed on the host {_fmt(g['upload_pack_ms'])} ms, copied and widened on the GPU "
          f"{_fmt(g['upload_copy_ms'])} ms (submit to done)")
    print(f"  host side, what bounds it: the same packing into ordinary memory {_fmt(g['pack_into_host_memory_ms'])} ms; "
          f"the packed {g['packed_bytes'] / 2**20:.1f} MiB copied into the mapped staging buffer "
          f"{_fmt(g['copy_packed_into_mapped_ms'])} ms, between two ordinary buffers {_fmt(g['copy_packed_host_to_host_ms'])} ms")
    print(f"  readback of what run_frame reads: {g['readback_bytes'] / 2**20:.1f} MiB in {_fmt(g['readback_ms'])} ms "
          f"(the copies {_fmt(g['readback_wait_ms'])} ms, then copying out of the mapped buffer; trace planes as "
          f"{g['readback_format']})")
    t = r["gpu_chain_transfers_ms"]
    tp, tf = TARGET_MS.get((w, h), (None, None))
    print(f"  run_frame backend=gpu {r['gpu_chain_ms']:.1f} ms (upload {_fmt(t.get('upload_ms'))} ms, waiting for the "
          f"GPU {_fmt(t.get('wait_ms'))} ms, copying out {_fmt(t.get('readback_ms'))} ms), backend=cpu (Numba) "
          f"{r['cpu_chain_ms']:.1f} ms" + (f"; targets: passes <= {tp} ms, run_frame <= {tf} ms" if tp else ""))
    print(f"  run_frame backend=gpu with debug_layers=false {r['gpu_chain_lean_ms']:.1f} ms (reads back "
          f"{r['gpu_chain_lean_readback_bytes'] / 2**20:.1f} MiB, against {r['gpu_chain_bytes']['readback'] / 2**20:.1f} "
          "with the diagnostics)")
    print("  run_frame backend=gpu stages (host ms): " + ", ".join(
        f"{k} {v:.1f}" for k, v in r["gpu_chain_stages_ms"].items()))
    if gpu_sum:
        same = sum(cpu[k] for k in ("classify", "depth_pyramid", "intersect", "spatial", "temporal", "blur", "composite"))
        print(f"  GPU passes vs the same Numba stages: {same / gpu_sum:.1f}x")


def main(args) -> int:
    from core.gpu.device import open_device
    from core.io.files import write_json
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
        if getattr(args, "json", None):  # after each size: a run cut short keeps what it measured
            write_json(args.json, out, indent=1)
    n = getattr(args, "sequence", 0)
    if n and not getattr(args, "gpu_only", False):
        w, h = sizes[0]
        s = bench_sequence(w, h, n)
        out["sequence"] = s
        print(f"\ncore run's loop over {n} frames at {w}x{h} (EXR read, run_frame, EXR and JSON written): "
              f"backend=gpu {_fmt(s['gpu_fps'])} frames/s, backend=cpu {_fmt(s['cpu_fps'])} frames/s")
    if getattr(args, "json", None):
        write_json(args.json, out, indent=1)
        print(f"wrote {args.json}")
    return 0


def cli(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m tools.bench_gpu", description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1920x1080,3840x2160", help="frame sizes, WxH,...")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sequence", type=int, default=24, help="frames of the core run loop at the first size (0: none)")
    ap.add_argument("--gpu-only", action="store_true", help="the GPU passes alone, no Numba chain")
    ap.add_argument("--json", metavar="FILE", help="also write every figure to FILE")
    return main(ap.parse_args(argv))


if __name__ == "__main__":
    import sys
    sys.exit(cli())
