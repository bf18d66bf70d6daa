"""Command-line batch: render a .blend's SSSR passes and run the SSSR core on them.

    python -m sssr_addon.batch scene.blend --frames 1-24 --out DIR --preset balanced
    blender -b scene.blend -P sssr_addon/batch.py -- --frames 1-24 --out DIR --preset balanced

Run ``--help`` for what it renders, where outputs go, resume semantics and exit codes.
"""
# Run as a script (blender -P sssr_addon/batch.py, python sssr_addon/batch.py): make the package
# importable and hand over to the package module, so the relative imports below work.
if __name__ == "__main__" and not __package__:
    import sys as _sys
    from pathlib import Path as _Path
    _here = _Path(__file__).resolve().parent
    _sys.path.insert(0, str(_here.parent))
    import importlib as _importlib
    _batch = _importlib.import_module(f"{_here.name}.batch")
    _argv = _sys.argv[_sys.argv.index("--") + 1:] if "--" in _sys.argv else _sys.argv[1:]
    _batch.leave(_batch.main(_argv))

import argparse
import json
import os
import re
import sys
import time
import traceback
import types
from pathlib import Path

from .interrupts import EXIT_INTERRUPTED, InterruptGuard, Interrupted
from .limits import DEFAULT_MAX_FRAMES, LimitError, check_samples, check_span

# the core command line's (core/errors.py), so a failure exits the same from either
EXIT_OK = 0
EXIT_FAILED = 1       # a user-fixable problem (one sentence on stderr)
EXIT_USAGE = 2        # bad command line or setting

DEMO_RESOLUTION = (320, 180)
DEMO_SAMPLES = 32

DESCRIPTION = """\
Render the SSSR passes of a .blend with Cycles and run FidelityFX-style stochastic screen-space
reflections plus the reflection denoiser on them, frame by frame (the temporal history carries
from frame to frame)."""

EPILOG = """\
what it renders
  For each frame, one multilayer EXR with exactly the passes SSSR needs: Combined, Depth, Normal,
  a Roughness AOV, Glossy Color/Indirect, Emission when something emits, and Vector when something
  moves. The render is the scene's own (nothing is hidden from any ray): Cycles keeps the light its
  glossy surfaces get straight from lamps, the sky and emitters, and SSSR supplies the light they
  reflect off lit surfaces wherever it sees them on screen (Cycles' own elsewhere). Where the scene
  renders with Cycles' denoiser, the pass render keeps it: Combined is your own denoised frame, and
  the Composite is that frame averaged with SSSR's where the two agree (Noisy Image and the
  Denoising Albedo/Normal come with it). The scene and the .blend on disk are left unchanged. If
  the scene's engine is not Cycles it is switched to Cycles for the render and back.

where outputs go (DIR = --out)
  DIR/passes/frame_NNNN.exr     rendered passes (kept, so a resume does not render them again)
  DIR/frame_NNNN.sssr.exr       result layers Reflection, Composite, Share, TileClass,
                                RaysPerPixel, Confidence, HitDistance (+ Variance); the five
                                diagnostics left out with --set debug_layers=false
  DIR/frame_NNNN.sssr.json      per-frame report: stage times, what ran or was skipped, rays
  DIR/sssr-run.json             the settings the folder was made with
  DIR/batch-report.json         this run's summary (per-frame times, rays, rendered/ran/skipped)
  with --demo also DIR/previews/*.png and DIR/REPORT.md
  with --scene-output also each finished frame (the Composite) where the scene's Output
                                properties say: its path ('//' = next to the .blend, '#' = the
                                zero-padded frame; --render-output replaces it), file format and
                                colour management, as 'blender -b scene.blend -a' saves a frame
                                (Overwrite off keeps files that exist); a line "Saved: 'PATH'"
                                for each, as Blender prints

resume
  A frame whose DIR/frame_NNNN.sssr.exr and .sssr.json both exist is complete and is skipped
  (not rendered, not rewritten) unless --force. Pass EXRs already in DIR/passes are reused.
  Because the temporal denoiser carries history from frame to frame, the core is replayed from
  the first frame up to the last incomplete one using the kept pass EXRs (cheap next to
  rendering) and only the incomplete frames' outputs are written: a resumed run gives exactly
  the files of an uninterrupted run. Every file appears by an atomic rename, so an interrupted
  frame leaves no partial file; stale hidden temporaries are removed at the next start. If DIR
  was made with other settings (preset, --set, resolution, samples, a changed .blend) the run
  stops with a message; --force redoes everything. With --demo (the demo's own folder) such a
  folder is redone, with a line saying which settings differ.

limits (checked before anything is rendered)
  --frames: at most --max-frames frames (default 10000) spanning at most as many from the first to
  the last (the scene is checked at each), each within Blender's -1048574..1048574. --samples:
  Cycles' 1..16777216.
  Render size: at least 4x4, at most 65536 per side, and within the memory the machine has
  (about 420 bytes per pixel for the chain). Output folder: writable, with room for the passes and
  results (about 152 bytes per pixel per frame, uncompressed). Jobs with disjoint frames (farm
  chunks) may share a folder; one whose frames another live job holds refuses, naming it.

exit status
  0 success; 1 the job failed (one sentence on stderr says why: no camera, nothing glossy,
  unreadable file, output folder unusable or in use, disk full, not enough memory, missing
  dependency, ...); 2 bad command line (also a frame list or size beyond the limits, an unknown
  preset or --set value); 130 interrupted (Ctrl-C or SIGTERM, in any phase, a Cycles render
  included, within a few seconds; finished frames are complete, run again to resume).

examples
  python -m sssr_addon.batch demo.blend --out out/demo --demo
  python -m sssr_addon.batch shot.blend --frames 1-24 --out out/shot --preset high --resolution 50%
  python -m sssr_addon.batch shot.blend --frames 1,5,9-12 --out out/s --set samples_per_quad=4
  blender -b shot.blend -P sssr_addon/batch.py -- --frames 1-24 --out out/shot
  python -m core settings        # every --set key with its default, range and meaning
"""


class UsageError(Exception):
    pass




# Blender's frame numbers lie in [-MAXFRAME, MAXFRAME] (DNA_scene_types.h MAXFRAME)
BLENDER_MAXFRAME = 1048574


def _frame_number(digits: str) -> int:
    # more digits than any frame has: no need to build a huge int to say it is out of range
    return int(digits) if len(digits.lstrip("-")) <= 12 else (-1 if digits.startswith("-") else 1) * 10 ** 12


def parse_frames(text: str, max_frames: int = DEFAULT_MAX_FRAMES) -> list[int]:
    """'1-24', '1-24x2' (every second frame), '1,3,5-8', '1..10': the frames in increasing order,
    each once. The count is taken from the ranges before any list is built, so a huge range is
    refused at once."""
    spans = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(-?\d+)(?:\s*(?:-|\.\.)\s*(-?\d+)(?:\s*[x:]\s*(\d+))?)?", part)
        if not m:
            raise UsageError(f"--frames '{text}' is not a frame list like 1-24, 1-24x2 or 1,3,5-8.")
        a = _frame_number(m.group(1))
        b = _frame_number(m.group(2)) if m.group(2) is not None else a
        step = 1 if m.group(3) is None else (int(m.group(3)) if len(m.group(3)) <= 7 else 0)  # 0: refused below
        for v in (a, b):
            if abs(v) > BLENDER_MAXFRAME:
                shown = v if abs(v) < 10 ** 12 else part
                raise UsageError(f"--frames '{part}': frame {shown} is outside Blender's frame range "
                                 f"(-{BLENDER_MAXFRAME} to {BLENDER_MAXFRAME}).")
        if b < a:
            raise UsageError(f"--frames range '{part}' ends before it starts.")
        if not 1 <= step <= BLENDER_MAXFRAME:
            raise UsageError(f"--frames '{part}': the step must be a whole number from 1 to {BLENDER_MAXFRAME}.")
        spans.append(range(a, b + 1, step))
    count = sum(len(r) for r in spans)  # overlaps counted twice: an upper bound, enough for the cap
    if count > max_frames:
        raise UsageError(f"--frames '{text}' asks for {count:,} frames, more than the limit of {max_frames:,}: "
                         "split the job, or pass --max-frames N to raise the limit.")
    frames = sorted(set().union(*spans))
    try:
        check_span(frames, max_frames, f"--frames '{text}'")
    except LimitError as e:
        raise UsageError(str(e)) from None
    return frames


def parse_resolution(text: str):
    t = text.strip().lower()
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*%", t)
    if m:
        pct = float(m.group(1))
        if not 1 <= pct <= 10000:
            raise UsageError(f"--resolution {text}: the percentage must be between 1% and 10000%.")
        return int(round(pct))
    m = re.fullmatch(r"(\d+)\s*x\s*(\d+)", t)
    if m:
        w, h = int(m.group(1)), int(m.group(2))
        check_size(w, h, f"--resolution {text}")
        return (w, h)
    raise UsageError(f"--resolution '{text}' must be a percentage like 50% or a size like 640x360.")


# Blender's largest render size per side (DNA: 65536 / 100 %), and the smallest frame the chain runs
MAX_SIDE = 65536
MIN_SIDE = 4


def check_size(w: int, h: int, what: str) -> None:
    """A render size the job can do: at least 4x4, at most Blender's limit per side (a usage error)."""
    if w < MIN_SIDE or h < MIN_SIDE:
        raise UsageError(f"{what} gives {w}x{h} pixels, too small: the chain needs at least {MIN_SIDE}x{MIN_SIDE}.")
    if w > MAX_SIDE or h > MAX_SIDE:
        raise UsageError(f"{what} gives {w}x{h} pixels; Blender renders at most {MAX_SIDE} per side.")


# Uncompressed size of one rendered pass EXR per pixel (Combined RGBA, Depth, Normal, Roughness,
# three Glossy passes, Vector; float32), for the free-space check before rendering
PASS_BYTES_PER_PIXEL = 96


def check_settings(preset_name: str, sets: dict) -> None:
    """The preset and --set values make a valid configuration (a usage error otherwise), checked
    before Blender loads anything."""
    from . import core_bridge
    config = core_bridge.core_module("config")
    try:
        config.preset(preset_name, **sets)
    except config.SSSRConfigError as e:
        raise UsageError(str(e)) from None


def _scene_frames(scene, max_frames: int) -> list[int]:
    n = scene.frame_end - scene.frame_start + 1
    if n > max_frames:
        raise UsageError(f"scene '{scene.name}' has {n:,} frames ({scene.frame_start}-{scene.frame_end}), more than "
                         f"the limit of {max_frames:,}: pass --frames, or --max-frames N to raise the limit.")
    return list(range(scene.frame_start, scene.frame_end + 1, max(1, scene.frame_step)))


def parse_sets(items) -> dict:
    """--set KEY=VALUE options, parsed by the core's own rule (a usage error here)."""
    from . import core_bridge
    config = core_bridge.core_module("config")
    try:
        return config.parse_assignments(items)
    except config.SSSRConfigError as e:
        raise UsageError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sssr_addon.batch", description=DESCRIPTION, epilog=EPILOG,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("blend", nargs="?", help="the .blend to render (omit inside 'blender -b file.blend -P ...': "
                    "the open file's scene is used)")
    ap.add_argument("--frames", help="frames to do, e.g. 1-24, 1-24x2 (every second) or 1,3,5-8 (default: the "
                    "scene's frame range and step)")
    ap.add_argument("--out", help="output folder (default out/sssr; with --demo out/demo)")
    ap.add_argument("--preset", default="balanced", help="fast, balanced, high or reference (default balanced)")
    ap.add_argument("--resolution", help="render size: a percentage of the scene's (50%%) or WxH (640x360); "
                    "default the scene's (with --demo 320x180)")
    ap.add_argument("--samples", type=int, help="Cycles samples per pixel (default or 0: the scene's; --demo 32)")
    ap.add_argument("--scene", help="scene name in the .blend (default the active scene)")
    ap.add_argument("--force", action="store_true", help="redo every frame even if complete outputs exist")
    ap.add_argument("--scene-output", action="store_true", help="also save each finished frame (the Composite) "
                    "where the scene's Output properties say, in their file format and colour management")
    ap.add_argument("--render-output", metavar="PATH", help="save the finished frames at PATH instead of the "
                    "scene's Output path ('#' = the zero-padded frame, '//' = next to the .blend), as 'blender -o' "
                    "does; implies --scene-output")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override one core setting (repeatable); 'python -m core settings' lists them")
    ap.add_argument("--demo", action="store_true", help="small default resolution and samples, PNG previews of "
                    "passes and results, and a REPORT.md in the output folder")
    ap.add_argument("--preroll", type=int, metavar="N",
                    help="for a chunk that starts after the scene's first frame: run N earlier frames first "
                    "(not written) so the temporal history matches a single run's (default: what the history "
                    "needs, 25 frames with the default settings (docs/farm.md), also -1; 0: none)")
    ap.add_argument("--scheduler", metavar="ADDRESS", help="run the frames as chunks on a Dask cluster "
                    "(tcp://host:8786; needs --frames): each worker renders and runs its chunks into the shared "
                    "--out folder, a lost worker's chunk runs again elsewhere (docs/farm.md)")
    ap.add_argument("--chunk", type=int, metavar="N", help="frames per chunk with --scheduler (default: the fewest "
                    "that keep the job within 1.25x the frames of one run with the default pre-roll, 100 frames "
                    "with the default settings)")
    ap.add_argument("--max-frames", type=int, default=DEFAULT_MAX_FRAMES, metavar="N",
                    help=f"refuse a job of more than N frames (default {DEFAULT_MAX_FRAMES})")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    return ap


def _say(quiet):
    def log(msg):
        if quiet:
            return
        try:
            print(msg, flush=True)
        except BrokenPipeError:  # the reader stopped reading (| head -1): the job goes on without its lines
            from .core_bridge import core_module
            core_module("console").silence_stdout()
    return log


def _get_scene(args):
    import bpy
    from .scene.blend import open_blend
    from .scene.errors import RenderSetupError
    if args.blend:
        scene = open_blend(args.blend)
        blend_path = str(Path(args.blend).resolve())
    elif bpy.data.filepath:
        scene = bpy.context.scene
        blend_path = bpy.data.filepath
    else:
        raise UsageError(no_blend_message(__package__))
    if args.scene:
        found = bpy.data.scenes.get(args.scene)
        if found is None:
            raise RenderSetupError(
                f"No scene named '{args.scene}' in {blend_path}; it has {', '.join(s.name for s in bpy.data.scenes)}.")
        scene = found
        if bpy.context.window is not None:
            bpy.context.window.scene = scene
    return scene, blend_path


def no_blend_message(package: str) -> str:
    """What to type when no .blend was given: the installed extension's command line has no
    sssr_addon/batch.py to point to."""
    if package.startswith("bl_ext."):
        return ("Give the .blend to render: blender -c sssr render scene.blend [options] "
                "(blender -c sssr render --help lists them).")
    return ("Give the .blend to render (python -m sssr_addon.batch scene.blend ...), or run "
            "inside Blender with a file open (blender -b scene.blend -P sssr_addon/batch.py -- ...).")


def run(args, guard) -> int:
    from . import core_bridge, job as jobmod
    from .scene.export import expected_resolution

    log = _say(args.quiet)
    if args.max_frames < 1:
        raise UsageError("--max-frames must be at least 1.")
    if args.preroll is not None and not -1 <= args.preroll <= 10000:
        raise UsageError("--preroll must be between 0 and 10000 frames (or -1 for the default).")
    if args.preroll == -1:
        args.preroll = None
    frames_given = parse_frames(args.frames, args.max_frames) if args.frames else None  # before Blender loads
    sets = parse_sets(args.set)
    check_settings(args.preset, sets)
    resolution = parse_resolution(args.resolution) if args.resolution else None
    samples = args.samples or None  # 0: the scene's (what a job template passes for "unset")
    try:
        check_samples(samples)
    except LimitError as e:
        raise UsageError(str(e)) from None
    if args.demo:
        resolution = resolution if resolution is not None else DEMO_RESOLUTION
        samples = samples if samples is not None else DEMO_SAMPLES
    out = Path(args.out or ("out/demo" if args.demo else "out/sssr"))
    args.scene_output = args.scene_output or bool(args.render_output)
    if args.scheduler:
        return _run_on_dask(args, frames_given, resolution, samples, out, log)

    core_bridge.check_dependencies()
    files = core_bridge.core_module("io.files")
    files.check_output_dir(out)  # before the scene loads: a bad folder costs no time (nothing created yet)
    with guard.native(), quiet_native(args.quiet):
        scene, blend_path = _get_scene(args)
    if args.render_output:  # this process's copy of the scene only: the .blend is never saved
        scene.render.filepath = args.render_output
    frames = frames_given or _scene_frames(scene, args.max_frames)
    w, h = expected_resolution(scene, resolution)
    check_size(w, h, "the render size" if resolution is None else f"--resolution {args.resolution}")
    runner = core_bridge.core_module("runner")
    from .scene.objects import rendered_view_layers
    runner.check_memory(w, h, "frames", len(rendered_view_layers(scene)))
    files.prepare_output_dir(out, (PASS_BYTES_PER_PIXEL + runner.OUTPUT_BYTES_PER_PIXEL) * w * h * len(frames))

    settings = jobmod.JobSettings(frames=frames, out_dir=out, preset=args.preset, overrides=sets,
                                  resolution=resolution, samples=samples, force=args.force,
                                  blend_path=blend_path, preroll=args.preroll, scene_start=scene.frame_start,
                                  scene_output=args.scene_output,
                                  redo_changed=args.demo, max_frames=args.max_frames)
    job = jobmod.Job(scene, settings, log=log)
    for folder in (job.out, job.passes):
        guard.watch_folder(folder)
    guard.watch_tree(job.work)
    guard.on_hard_exit.append(job.unlock)
    try:
        with quiet_native(args.quiet):  # --quiet: Blender's own log lines too
            return _run_job(args, guard, job, scene, frames, (w, h), samples, out, log)
    finally:
        job.unlock()


def _run_on_dask(args, frames, resolution, samples, out, log) -> int:
    """--scheduler: the same batch, chunk by chunk, on a Dask cluster's workers (dask_runner.py)."""
    try:
        from . import dask_runner
    except ImportError:  # the installed extension ships without it (and without network access)
        raise UsageError("--scheduler (a Dask farm) is not part of the installed extension: run the batch from "
                         "a checkout of the repository (python -m sssr_addon.batch ...), where dask is installed.") from None
    if frames is None:
        raise UsageError("--scheduler needs --frames (the client does not open the scene).")
    if args.chunk is None:
        from . import chunks, core_bridge
        args.chunk = chunks.default_chunk(core_bridge.core_module("config").preset(args.preset, **parse_sets(args.set)))
    if args.chunk < 1:
        raise UsageError("--chunk must be at least 1.")
    if not args.blend:
        raise UsageError("--scheduler needs the .blend path (the workers open it).")
    argv = [str(Path(args.blend).resolve()), "--out", str(out.resolve()), "--preset", args.preset]
    if resolution is not None:
        argv += ["--resolution", f"{resolution[0]}x{resolution[1]}" if isinstance(resolution, tuple) else f"{resolution}%"]
    if samples is not None:
        argv += ["--samples", str(samples)]
    for item in args.set:
        argv += ["--set", item]
    render_output = args.render_output
    if render_output and not render_output.startswith("//"):  # the workers' working folder is not ours
        render_output = str(Path(render_output).resolve())
    for flag, value in (("--preroll", args.preroll), ("--scene", args.scene), ("--render-output", render_output)):
        if value is not None:
            argv += [flag, str(value)]
    if args.force:
        argv.append("--force")
    if args.scene_output:
        argv.append("--scene-output")
    return dask_runner.run_on_dask(args.scheduler, argv, frames, args.chunk, log)


def _run_job(args, guard, job, scene, frames, size, samples, out, log) -> int:
    from . import job as jobmod
    w, h = size
    t_start = time.perf_counter()
    job.prepare()
    log(f"SSSR batch: scene '{scene.name}' frames {frames[0]}-{frames[-1]} ({len(frames)}), {w}x{h}, "
        f"preset {args.preset}, output {out}")
    for note in job.notes + list(job.plan.warnings):
        log(f"note: {note}")
    skipped = [f for f in frames if job.records[f].status == "skipped"]
    if skipped:
        log(f"resume: {len(skipped)} frame(s) complete, skipped: {jobmod.frame_ranges(skipped)}")
    if job.to_render:
        log(f"rendering passes for {len(job.to_render)} frame(s) (Cycles, "
            f"{samples or scene.cycles.samples} samples) into {job.passes}")
    from . import warmup
    # the kernels compile while Cycles renders (warmup.py: one warm-up a process)
    warming = warmup.start(args.preset) if job.to_render and job.core_frames else None
    try:
        for i, frame in enumerate(job.to_render):
            with guard.native():  # Cycles holds the main thread: the signal waits (interrupts.py)
                seconds = job.render_frame(frame)
            log(f"  render frame {frame:4d}  [{i + 1}/{len(job.to_render)}]  {seconds:6.2f} s")
    finally:
        if warming is not None and guard.signum is None:  # an interrupted job leaves at once
            _wait_for_kernels(log)
    if job.core_frames:
        replay = [f for f in job.core_frames if job.records[f].status == "skipped"]
        extra = f" (replaying {len(replay)} complete frame(s) for the temporal history)" if replay else ""
        log(f"running SSSR on {len(job.core_frames)} frame(s){extra}")

    def on_core(rec, i, n):
        if rec.status == "skipped":
            log(f"  sssr   frame {rec.frame:4d}  [{i + 1}/{n}]  replayed (complete, not rewritten)")
        elif rec.status == "preroll":
            log(f"  sssr   frame {rec.frame:4d}  [{i + 1}/{n}]  pre-roll (warms the temporal history, not written)")
        else:
            render = f"render {rec.render_s:.2f} s, " if rec.render_s is not None else ""
            log(f"  sssr   frame {rec.frame:4d}  [{i + 1}/{n}]  {render}core {(rec.core_ms or 0) / 1000:.2f} s, "
                f"{rec.rays:,} rays")

    job.run_core(on_core, log=log)
    saved = job.save_finished_frames()
    for path in saved:  # Blender's own line for a written frame: Flamenco's Worker shows it as the last render
        log(f"Saved: '{path}'")
    if saved:
        log(f"finished frames: {len(saved)} saved at the scene's Output path ({saved[0].parent})")
    summary = job.summary()
    summary["command"] = "batch"
    summary["wall_seconds"] = round(time.perf_counter() - t_start, 3)
    summary["resolution"] = [w, h]
    jobmod.merge_report(out / "batch-report.json", summary)
    if args.demo:
        _demo_outputs(job, summary, log)
    pre = len(summary["preroll_rendered"])
    log(f"done in {summary['wall_seconds']:.1f} s: {len(summary['rendered'])} rendered"
        + (f" (+{pre} pre-roll)" if pre else "") + f", {len(summary['ran'])} "
        f"run, {len(summary['skipped'])} skipped, {summary['rays_traced']:,} rays traced")
    log(f"outputs: {out.resolve()}")
    return EXIT_OK


def _wait_for_kernels(log) -> None:
    """The kernels the warm-up thread prepared during the renders: wait for the rest, say what it did."""
    from . import warmup
    if warmup.running():
        k, name = warmup.status["kernels"], warmup.status["kernel"]
        log(f"preparing the SSSR kernels (compiling {k}: {name}; first time only)" if k else "preparing the SSSR kernels")
    warmup.join()
    if warmup.status["done"] and warmup.status["kernels"]:
        log(f"SSSR kernels: {warmup.status['kernels']} compiled beside the renders in {warmup.status['seconds']} s")


def _demo_outputs(job, summary, log) -> None:
    from . import core_bridge, previews
    from .job import frame_ranges
    core = types.SimpleNamespace(frame=core_bridge.core_module("io.frame"), exr=core_bridge.core_module("io.exr"))
    from .scene.colour import scene_display
    display = scene_display(job.scene)  # the previews look like the user's render (AgX by default)
    pdir = job.out / "previews"
    n_png = 0
    for f in job.frames:
        written = previews.frame_previews(job.pass_path(f), job.result_for(f), pdir, core, display=display)
        n_png += len(written)
    log(f"previews: {n_png} PNG files in {pdir}")
    lines = ["# SSSR demo report", "",
             f"- scene: `{job.scene.name}` ({job.s.blend_path})",
             f"- resolution: {summary['resolution'][0]}x{summary['resolution'][1]}, Cycles samples: "
             f"{job.s.samples or job.scene.cycles.samples}, preset: `{job.s.preset}`",
             f"- wall time: {summary['wall_seconds']:.1f} s; rays traced (frames run): {summary['rays_traced']:,}",
             f"- frames rendered: {frame_ranges(summary['rendered']) or 'none'}; run: {frame_ranges(summary['ran']) or 'none'}; "
             f"skipped (complete): {frame_ranges(summary['skipped']) or 'none'}",
             f"- passes: {', '.join(job.plan.passes)}",
             ""]
    mid = job.frames[len(job.frames) // 2]
    if (pdir / f"{job.pass_path(mid).stem}_sheet.png").is_file():
        lines += [f"![frame {mid}](previews/{job.pass_path(mid).stem}_sheet.png)", "",
                  f"Frame {mid}. Top: Cycles' Combined (emitters and sky invisible to glossy rays), SSSR's "
                  "Composite, SSSR's Reflection. Bottom: Cycles' Glossy Indirect (what SSSR replaces), roughness, "
                  "tile classes (blue: denoised glossy, yellow: mirror, grey: rough, black: sky).", ""]
    lines += ["| frame | status | render s | core s | rays | stages run | skipped stages (reason) |",
             "|---:|---|---:|---:|---:|---|---|"]
    for f in job.frames:
        rec = job.records[f]
        ran, skipped = "", ""
        js = job.result_paths(f)[1]
        if js.is_file():
            rep = json.loads(js.read_text())
            st = rep.get("stages", {})
            ran = ", ".join(k for k, v in st.items() if v.get("ran"))
            skipped = "; ".join(f"{k} ({v.get('reason')})" for k, v in st.items() if not v.get("ran"))
            rays = rep.get("rays_traced", "")
            core_s = f"{rep.get('total_ms', 0) / 1000:.2f}"
        else:
            rays, core_s = "", ""
        render = f"{rec.render_s:.2f}" if rec.render_s is not None else "reused"
        lines.append(f"| {f} | {rec.status} | {render} | {core_s} | {rays} | {ran} | {skipped} |")
    if summary["notes"]:
        lines += ["", "Notes:"] + [f"- {n}" for n in summary["notes"]]
    lines += ["", "Files: `passes/` (rendered EXRs), `frame_NNNN.sssr.exr/.json` (results, reports), "
              "`previews/` (PNG: combined, depth, normal, roughness, glossy passes, SSSR reflection, composite, "
              "tile classes, confidence; radiance through the scene's colour management, as its render shows it), "
              "`batch-report.json`."]
    path = job.out / "REPORT.md"
    with core_bridge.core_module("io.files").atomic_output(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    log(f"report: {path}")


INTERRUPTED_MESSAGE = ("interrupted: finished frames are complete and no partial file was left; run the same "
                       "command again to resume")


def main(argv=None) -> int:
    guard = InterruptGuard(INTERRUPTED_MESSAGE).install()  # first: an interrupt from here on is the job's
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as e:  # --help (0) or a usage error (2, message already printed)
            return int(e.code or 0)
        except Interrupted:
            print(INTERRUPTED_MESSAGE, file=sys.stderr)
            return EXIT_INTERRUPTED
        return _main(args, guard)
    finally:
        guard.uninstall()


def _main(args, guard) -> int:
    try:
        # it imports core_bridge and the scene modules (a missing one surfaces here) and bpy: Blender's
        # start-up runs Python that swallows exceptions, so an interrupt there waits for the import
        with guard.native():
            from . import job as jobmod
        errors = (UsageError,) + jobmod.user_errors()
        usage_errors = (UsageError,) + _config_errors()
    except ImportError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except Interrupted:
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return EXIT_INTERRUPTED
    try:
        return run(args, guard)
    except usage_errors as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except (KeyboardInterrupt, Interrupted):
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return EXIT_INTERRUPTED
    except MemoryError:
        print("error: out of memory: use a smaller --resolution or free memory (finished frames are complete; "
              "run again to resume)", file=sys.stderr)
        return EXIT_FAILED
    except OSError as e:
        from .core_bridge import core_module
        print(f"error: {core_module('io.files').os_error_sentence(e, e.filename or args.out, 'use')}", file=sys.stderr)
        return EXIT_FAILED
    except Exception as e:  # a bug, not the user's fault: still one sentence (traceback on request)
        if guard.signum is not None:  # what the interrupt broke where it was swallowed (a callback from
            print(INTERRUPTED_MESSAGE, file=sys.stderr)  # native code: Numba's compile cut short)
            return EXIT_INTERRUPTED
        if os.environ.get("SSSR_DEBUG"):
            traceback.print_exc()
        print(f"error: internal error {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} "
              "(set SSSR_DEBUG=1 for the traceback)", file=sys.stderr)
        return EXIT_FAILED


def _config_errors() -> tuple:
    """The core's bad-setting error (a setting refused while the job runs: backend=gpu without an
    adapter), a usage error as in the core's command line."""
    from . import core_bridge
    try:
        return (core_bridge.core_module("errors").SSSRConfigError,)
    except core_bridge.DependencyError:
        return ()


def quiet_native(quiet: bool):
    """--quiet: what Blender's C code prints (file reads, saves, Cycles' log) goes to the null
    device too; this process's own error sentences are printed after it, as before."""
    from contextlib import nullcontext
    if not quiet:
        return nullcontext()
    from .native_output import silenced
    return silenced()


def ignore_late_signals() -> None:
    """The job is over: SIGINT and SIGTERM are ignored through the interpreter's shutdown, which
    would otherwise restore their default action and could kill a finished job (core/__main__.py)."""
    import signal
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


def leave(status: int) -> None:
    """Exit with status. An interrupted job (130) leaves without the interpreter's shutdown, as
    `python -m core` does (core/__main__.py leave): the interrupt can land inside an import or a
    native call (bpy, Numba, llvmlite) and leave objects whose destructors then fail during the
    shutdown ("Exception ignored in ObjectRef.__del__", or a crash instead of 130). Nothing is
    lost: every file is complete or absent, and main() has removed its work folder and claim."""
    ignore_late_signals()
    if status == EXIT_INTERRUPTED:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:  # a closed pipe: nothing more to say
                pass
        os._exit(EXIT_INTERRUPTED)
    sys.exit(status)


if __name__ == "__main__":
    leave(main())
