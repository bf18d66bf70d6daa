"""Cycles half of the accuracy study (tools/study.py), bpy side.

    python -m tools.study_cycles --manifest OUT.json [--quick] [--blend demo.blend]

Renders, for demo.blend (any .blend with --blend):
- the **reference**: a high-sample render whose Glossy Direct + Glossy Indirect, with LAMPS invisible
  to glossy rays (emitters and the world stay visible), is the light SSSR's Reflection stands for
  (docs/conventions.md, "Who supplies which reflected light");
- **Cycles itself** at rising sample counts, the same split, each with its wall-clock render time;
- the **SSSR passes** (sssr_addon.scene.export.render_frames) at one or two sample counts, once.
Reference and curve renders use Filter Glossy 0 and no clamping (both bias the estimate) and a seed
different from the curve's, so the N-spp renders are not the reference's own first samples.
Everything is cached under ~/.cache/blender-sssr/reference/ keyed by the .blend's content hash,
frame, resolution and samples; the scene's settings are restored after each render.

It writes a manifest (paths and seconds) that tools/study.py evaluates; run standalone with
--evaluate it also prints the errors.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from core.io.files import atomic_output, write_json

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("SSSR_REFERENCE_CACHE", Path.home() / ".cache" / "blender-sssr" / "reference"))
REF_SEED = 7919

FULL = {"resolution": (240, 135), "frames": [1, 2, 3, 4], "eval_frame": 4, "reference_samples": 1024,
        "curve": [1, 4, 16, 64, 256], "pass_samples": [4, 16]}
QUICK = {"resolution": (64, 36), "frames": [1, 2], "eval_frame": 2, "reference_samples": 32,
         "curve": [1, 4], "pass_samples": [4]}


def file_hash(path) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()[:16]


def _glossy_channels(path):
    from core.io.exr import read_channels
    ch, _ = read_channels(path)

    def get(names):
        for n in names:
            keys = [f"{lay}.{n}.{c}" for lay in {k.split(".")[0] for k in ch} for c in "RGB"]
            found = [k for k in keys if k in ch]
            if len(found) == 3:
                return np.stack([ch[k] for k in found], -1).astype(np.float32)
        raise RuntimeError(f"{path}: no {names[0]} pass")
    return get(("Glossy Direct", "GlossDir")) + get(("Glossy Indirect", "GlossInd"))


def save_glossy_cache(path: Path, glossy, seconds) -> None:
    """A rendered glossy reference and its render time as `path` (.npz), written atomically under a
    unique temporary name (core.io.files), so concurrent studies never read half a file."""
    with atomic_output(path, suffix=".npz") as tmp:  # .npz: numpy would append it otherwise
        np.savez_compressed(tmp, glossy=glossy, seconds=seconds)


def render_glossy_reference(scene, frame: int, resolution, samples: int, seed: int, tmp_dir: Path):
    """(Glossy Direct + Glossy Indirect (H, W, 3) float32 with lamps glossy-invisible, seconds)."""
    import bpy

    from sssr_addon.scene.setup import SceneRestorer, set_float_exr_output
    stash = SceneRestorer()
    render = scene.render
    try:
        stash.set(render, "engine", "CYCLES")
        stash.set(scene.cycles, "samples", int(samples))
        stash.set(scene.cycles, "seed", int(seed))
        stash.set(scene.cycles, "use_animated_seed", False)
        stash.set(scene.cycles, "use_denoising", False)
        stash.set(scene.cycles, "use_adaptive_sampling", False)
        stash.set(scene.cycles, "blur_glossy", 0.0)
        stash.set(scene.cycles, "sample_clamp_direct", 0.0)
        stash.set(scene.cycles, "sample_clamp_indirect", 0.0)
        stash.set(render, "resolution_x", int(resolution[0]))
        stash.set(render, "resolution_y", int(resolution[1]))
        stash.set(render, "resolution_percentage", 100)
        for attr in ("use_border", "use_stamp", "use_compositing", "use_sequencer", "use_motion_blur"):
            stash.set(render, attr, False)
        set_float_exr_output(stash, render.image_settings)
        layer = scene.view_layers[0]
        for lay in scene.view_layers:
            stash.set(lay, "use", lay == layer)
        stash.set(layer, "use_pass_glossy_direct", True)
        stash.set(layer, "use_pass_glossy_indirect", True)
        for obj in scene.objects:
            if obj.type == "LIGHT":           # lamp highlights are not SSSR's job
                stash.set(obj, "visible_glossy", False)
        tmp_dir.mkdir(parents=True, exist_ok=True)
        out = tmp_dir / f".ref_{os.getpid()}_{frame}_{samples}.exr"
        stash.set(render, "filepath", str(out))
        scene.frame_set(frame)
        t0 = time.perf_counter()
        bpy.ops.render.render(write_still=True, scene=scene.name)
        seconds = time.perf_counter() - t0
        glossy = _glossy_channels(out)
        out.unlink()
    finally:
        stash.restore()
    return glossy, seconds


def cached_glossy(scene, blend_hash, frame, resolution, samples, seed, log=print, timing_repeats=1):
    """timing_repeats > 1: render again and keep the fastest time (the machine is shared)."""
    w, h = resolution
    path = CACHE / f"glossy_{blend_hash}_f{frame:04d}_{w}x{h}_s{samples}_seed{seed}.npz"
    if not path.exists():
        glossy, seconds = render_glossy_reference(scene, frame, resolution, samples, seed, CACHE)
        for _ in range(timing_repeats - 1):
            seconds = min(seconds, render_glossy_reference(scene, frame, resolution, samples, seed, CACHE)[1])
        save_glossy_cache(path, glossy, seconds)
        log(f"  rendered glossy reference frame {frame} {w}x{h} {samples} spp in {seconds:.1f} s")
    with np.load(path) as z:
        return str(path), float(z["seconds"])


def cached_passes(scene, blend_hash, frames, resolution, samples, log=print):
    from sssr_addon.scene.export import render_frames
    w, h = resolution
    folder = CACHE / f"passes_{blend_hash}_{w}x{h}_s{samples}_f{frames[0]}-{frames[-1]}"
    meta = folder / "seconds.json"
    if not meta.exists():
        secs = {}
        render_frames(scene, frames, folder, resolution=(w, h), samples=samples,
                      progress=lambda f, i, n, s: secs.__setitem__(str(f), s))
        write_json(meta, secs)
        log(f"  rendered SSSR passes {w}x{h} {samples} spp, frames {frames[0]}..{frames[-1]}")
    secs = json.loads(meta.read_text())
    return {"files": [str(folder / f"frame_{f:04d}.exr") for f in frames],
            "seconds_per_frame": float(np.median(list(secs.values())))}


def build_manifest(blend=None, quick=False, log=print) -> dict:
    from sssr_addon.scene.blend import open_blend
    p = QUICK if quick else FULL
    blend = Path(blend or ROOT / "demo.blend")
    bh = file_hash(blend)
    scene = open_blend(str(blend))
    res = p["resolution"]
    log(f"cycles: {blend.name} ({bh}), {res[0]}x{res[1]}, reference {p['reference_samples']} spp")
    ref_path, ref_s = cached_glossy(scene, bh, p["eval_frame"], res, p["reference_samples"], REF_SEED, log)
    curve = []
    for spp in p["curve"]:
        path, s = cached_glossy(scene, bh, p["eval_frame"], res, spp, 0, log, timing_repeats=2)
        curve.append({"samples": spp, "seconds": s, "path": path})
    passes = {str(spp): cached_passes(scene, bh, p["frames"], res, spp, log) for spp in p["pass_samples"]}
    import bpy
    return {"blend": str(blend), "hash": bh, "width": res[0], "height": res[1], "frame": p["eval_frame"],
            "frames": p["frames"], "reference": ref_path, "reference_samples": p["reference_samples"],
            "reference_seconds": ref_s, "curve": curve, "passes": passes, "blender": bpy.app.version_string}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.study_cycles", description=__doc__.split("\n")[0])
    ap.add_argument("--manifest", required=True, help="where to write the manifest JSON")
    ap.add_argument("--blend", default=None, help="scene (default demo.blend)")
    ap.add_argument("--quick", action="store_true", help="tiny resolution and few samples (tests)")
    ap.add_argument("--evaluate", action="store_true", help="also run the SSSR sweep and print the errors")
    args = ap.parse_args(argv)
    man = build_manifest(args.blend, args.quick)
    write_json(args.manifest, man, indent=1)
    if args.evaluate:
        from tools.study import evaluate_blend
        print(json.dumps(evaluate_blend(man, quick=args.quick), indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
