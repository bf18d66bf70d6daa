"""Run the chain over EXR files on disk: check the sequence, read, run, write results atomically.

All or nothing per invocation: before any work, every input's header is read, the sequence checked,
two inputs mapping to one output name refused, the resolution checked against the memory the
machine has and the output folder proved writable with room for the outputs; results are written
into a hidden staging folder inside the output folder and moved into place only when every frame
has succeeded. A failure, an interrupt or a full disk midway leaves the output folder as it was.
One run at a time per output folder (core.io.locks.FolderLock).
"""
from __future__ import annotations

import collections
import contextlib
import os
import shutil
import signal
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Optional

import numpy as np

import OpenEXR

from .config import SSSRConfig
from .errors import SSSRInputError, SSSROutputError, SSSRResourceError
from .io.exr import EXR_MAGIC, write_layers
from .io.files import HOST, os_error_sentence, owner_alive, prepare_output_dir, remove_stale_temporaries, write_json
from .io.frame import read_layers
from .io.header import check_header, frame_number
from .io.locks import FolderLock
from .pipeline import SequenceState, check_sequence, run_frame, warm_up

# Uncompressed size of one frame's result EXR per pixel (Reflection float32 RGB 12, Composite RGBA
# 16, five float32 debug layers 20, and room for the header), an upper bound for the free-space
# check: EXR compression only makes it smaller.
OUTPUT_BYTES_PER_PIXEL = 56
# Memory one frame needs per pixel, for the check before a run. Measured with tracemalloc on frame 3
# of a camera move at 960x540: 232 B/px at the peak (the passes 78, last frame's history 24, the
# chain's buffers 131); the estimate adds the EXR reader's decoded channels and allocator slack.
PEAK_BYTES_PER_PIXEL = 420
STAGING_PREFIX = ".sssr-staging."
# The frame loop's overlap (run_into): the next input is read while this frame runs, and results are
# compressed and written by writer threads while later frames run (the OpenEXR binding releases the
# GIL while it reads, compresses and writes; ZIP compression is most of a frame's time where the
# chain runs on the GPU: about 1.4 s of a 1920x1080 frame's 1.6 s on one core). Each costs memory:
# a frame read ahead about READ_AHEAD_BYTES_PER_PIXEL (the EXR's decoded channels and the frame's
# planes), a result waiting for its writer OUTPUT_BYTES_PER_PIXEL and its pass-through layers; the
# overlap takes only what the memory beyond the chain's own peak allows.
READ_AHEAD_BYTES_PER_PIXEL = 180
MAX_WRITERS = 4  # writer threads at most: a quarter of the cores, at least one


def output_paths(out_dir, src) -> tuple[Path, Path]:
    stem = Path(src).name
    if stem.lower().endswith(".exr"):
        stem = stem[:-4]
    return Path(out_dir) / f"{stem}.sssr.exr", Path(out_dir) / f"{stem}.sssr.json"


def header_meta(path) -> tuple[str, int, int, int]:
    """(path, frame, width, height) from the header only (cheap), for the sequence check."""
    path = str(path)
    try:
        with open(path, "rb") as fh:
            if fh.read(4) != EXR_MAGIC:
                raise SSSRInputError(f"{path} is not an OpenEXR file; give the multilayer EXR the SSSR add-on renders.")
        with OpenEXR.File(path, header_only=True) as f:
            h = dict(f.parts[0].header)  # the binding's header is gone once the file closes
            dw = h["dataWindow"]
            w, hh = int(dw[1][0] - dw[0][0] + 1), int(dw[1][1] - dw[0][1] + 1)
    except SSSRInputError:
        raise
    except OSError as e:
        raise SSSRInputError(f"{path}: cannot be opened ({e.strerror}).") from None
    except Exception:
        raise SSSRInputError(f"{path} is truncated or corrupt and cannot be read; render it again.") from None
    check_header(h, path)
    return path, frame_number(h), w, hh


def expected_summary(preset_name: str, width: int, height: int) -> dict | None:
    """What the accuracy study measured for this preset (docs/accuracy.md), scaled to this size."""
    from .expectations import expected_for_preset
    e = expected_for_preset(preset_name)
    if e is None:
        return None
    out = {"preset": preset_name, "study": e.get("study"), "rmse_band": e.get("rmse_band"),
           "psnr_band_db": e.get("psnr_band_db"), "ssim_band": e.get("ssim_band"),
           "source": "docs/accuracy.md (analytic scenes; error over glossy pixels)"}
    if e.get("ms_per_megapixel"):
        out["ms_per_frame_estimate"] = round(e["ms_per_megapixel"] * width * height / 1e6, 1)
    return out


def available_memory() -> int | None:
    """Bytes of memory a new allocation can get (Linux MemAvailable, else physical memory), or None."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(width: int, height: int, what: str = "frames", view_layers: int = 1) -> None:
    """Refuse a resolution whose estimated peak memory exceeds what the machine has, with the numbers
    (each view layer holds its own frame and history)."""
    need = PEAK_BYTES_PER_PIXEL * int(width) * int(height) * max(1, int(view_layers))
    have = available_memory()
    if have is not None and need > have:
        layers = f" with {view_layers} view layers" if view_layers > 1 else ""
        raise SSSRResourceError(
            f"{what} of {width}x{height}{layers} need about {need / 2**30:.1f} GiB of memory for the SSSR chain but "
            f"{have / 2**30:.1f} GiB are available: use a smaller resolution or free memory.")


def overlap_plan(width: int, height: int, view_layers: int = 1) -> tuple[bool, int]:
    """(read ahead, writer threads) for run_into: both where the memory beyond the chain's peak
    holds a frame read ahead and a result per writer (module constants), writers a quarter of the
    cores (1 to MAX_WRITERS); (False, 0), the plain loop, where it does not."""
    px = int(width) * int(height) * max(1, int(view_layers))
    have = available_memory()
    writers = max(1, min(MAX_WRITERS, (os.cpu_count() or 1) // 4))
    if have is None:
        return True, writers
    spare = have - PEAK_BYTES_PER_PIXEL * px - READ_AHEAD_BYTES_PER_PIXEL * px
    if spare < OUTPUT_BYTES_PER_PIXEL * px:
        return False, 0
    return True, int(min(writers, spare // (OUTPUT_BYTES_PER_PIXEL * px)))


def view_layer_count(path) -> int:
    """How many view layers of a pass EXR carry a Depth part (header only; at least 1)."""
    with OpenEXR.File(str(path), header_only=True) as f:
        names = [p.name() for p in f.parts]
    return max(1, sum(1 for n in names if n == "Depth" or n.endswith(".Depth")))


def plan_outputs(paths, out_dir) -> list[tuple[Path, Path]]:
    """Each input's (result EXR, report JSON); two inputs that map to one name are an error."""
    outs, seen = [], {}
    for p in paths:
        exr, js = output_paths(out_dir, p)
        if exr.name in seen:
            raise SSSRInputError(f"{seen[exr.name]} and {p} would both write {exr}: give inputs with distinct "
                                 "file names (rename one, or run them into separate --out folders).")
        seen[exr.name] = p
        outs.append((exr, js))
    check_output_names([name for pair in outs for name in pair])
    return outs


def check_output_names(paths) -> None:
    """Each output name is free or a file that a rename can replace: a folder (or anything not a
    file) in the way would fail that rename after the results before it were published."""
    for path in paths:
        if os.path.lexists(path) and not (os.path.isfile(path) or os.path.islink(path)):
            what = "a folder" if os.path.isdir(path) else "not a regular file"
            raise SSSROutputError(f"{path} is {what} and is in the way of a result: remove it or choose another "
                                  "output folder.")


def remove_stale_staging(out_dir: Path) -> None:
    """Staging folders (.sssr-staging.<host>.<pid>.<random>) of this machine's runs that were killed
    (their process is gone) are removed; another machine's are left to it."""
    for d in out_dir.glob(STAGING_PREFIX + "*"):
        bits = d.name[len(STAGING_PREFIX):].split(".")
        if len(bits) != 3 or not bits[1].isdigit():
            continue
        if d.is_dir() and not d.is_symlink() and not owner_alive(bits[0], int(bits[1])):
            shutil.rmtree(d, ignore_errors=True)


def run_files(paths, out_dir, cfg: SSSRConfig, *, preset_name: str = "custom",
              progress: Optional[Callable[[int, int, dict], None]] = None,
              state: SequenceState = SequenceState(), log: Optional[Callable[[str], None]] = None,
              hold_signals_after: bool = False) -> list[Path]:
    """Check, run every frame into a staging folder, publish (module doc). hold_signals_after: once
    publishing starts, SIGINT and SIGTERM stay ignored after the return too (a command line that
    is about to end: the run is complete, there is nothing left to interrupt)."""
    metas = [header_meta(p) for p in paths]
    check_sequence(metas)
    out_dir = Path(out_dir)
    targets = plan_outputs(paths, out_dir)
    w, h = metas[0][2], metas[0][3]
    check_memory(w, h, f"{metas[0][0]} and the frames", view_layer_count(metas[0][0]))
    created = _missing_folders(out_dir)
    prepare_output_dir(out_dir, OUTPUT_BYTES_PER_PIXEL * w * h * len(paths))
    try:
        return _run_locked(paths, out_dir, targets, cfg, preset_name, progress, state, log, hold_signals_after)
    except BaseException:
        for folder in created:  # a failed run leaves no folder it made (each removed only if empty)
            try:
                os.rmdir(folder)
            except OSError:
                break
        raise


def _missing_folders(folder: Path) -> list[Path]:
    """`folder` and those of its parents that do not exist yet, deepest first."""
    out = []
    for p in (folder, *folder.parents):
        if os.path.lexists(p):
            break
        out.append(p)
    return out


def _run_locked(paths, out_dir, targets, cfg, preset_name, progress, state, log, hold_signals_after) -> list[Path]:
    with FolderLock(out_dir):
        remove_stale_temporaries(out_dir)
        remove_stale_staging(out_dir)
        staging = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{HOST}.{os.getpid()}.", dir=out_dir))
        try:
            run_into(paths, staging, cfg, preset_name=preset_name, progress=progress, state=state, log=log,
                     final_dir=out_dir)
            with _signals_held(restore=not hold_signals_after):
                return _publish(staging, targets)
        finally:
            shutil.rmtree(staging, ignore_errors=True)


@contextlib.contextmanager
def _signals_held(restore: bool = True):
    """SIGINT and SIGTERM ignored while the results are moved into place, so publishing is never cut
    in half (main thread only; elsewhere Python delivers no signals anyway)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        if restore:
            for s, h in old.items():
                signal.signal(s, h)


def run_into(paths, folder, cfg: SSSRConfig, *, preset_name: str = "custom",
             progress: Optional[Callable[[int, int, dict], None]] = None,
             state: SequenceState = SequenceState(), log: Optional[Callable[[str], None]] = None,
             final_dir=None, name_view_layers: bool = False, overlap: bool = True) -> dict[str, SequenceState]:
    """Run every frame in order, writing each one's results into `folder` (under output_paths'
    names) before `progress(i, n, report)` is called, in frame order; no checks, no staging
    (run_files does those, the add-on's job publishes frame by frame). `final_dir`: where the
    results will end up, for the reports' "output" field (default `folder`).

    With `overlap` (and the memory for it: overlap_plan), the next input is read while a frame runs
    and results are written by writer threads while later frames run; progress still comes in frame
    order, after each frame's files are complete, and a failure (a bad input, a full disk, an
    exception from `progress`) is raised once every write already started has ended, so no file is
    being written after the return. The results are the same either way.

    A file with several SSSR view layers (a scene that renders several) runs each as its own
    sequence, history included; its results are written as '<view layer>.<layer>' (one layer: the
    plain layer names, unless `name_view_layers`: the add-on's results follow Blender's
    ViewLayer.Pass.Channel for one view layer too, so Blender's Image node sees the layer). Returns
    the last state of each view layer ('' for an unnamed one)."""
    folder = Path(folder)
    final_dir = Path(final_dir) if final_dir is not None else folder
    from .gpu.chain import backend_line
    line = backend_line(cfg)  # backend=gpu without an adapter raises here, before any work
    if log is not None:
        log(line)
        log("preparing the SSSR kernels (compiled on a machine's first run, about half a minute, then loaded from the cache)")
    warm_s = warm_up(cfg, None if log is None else (lambda k, name: log(f"  compiling kernel {k}: {name}")))
    if log is not None:
        log(f"kernels ready in {warm_s:.1f} s")
    read_ahead, writers = False, 0
    if overlap and len(paths) > 1:
        _, _, w, h = header_meta(paths[0])
        read_ahead, writers = overlap_plan(w, h, view_layer_count(paths[0]))
    reads = ThreadPoolExecutor(1, thread_name_prefix="sssr-read") if read_ahead else None
    writes = ThreadPoolExecutor(writers, thread_name_prefix="sssr-write") if writers else None
    pending: collections.deque = collections.deque()  # (frame index, write future, report), in order
    failed = threading.Event()  # a write failed: the writes queued after it do not start

    def read(p):
        return read_layers(p, radiance_clamp=cfg.radiance_clamp)

    def finish(i, future, report):
        if future is not None:
            future.result()  # the write's SSSROutputError, if any
        if progress is not None:
            progress(i, len(paths), report)

    states: dict[str, SequenceState] = {}
    try:
        ahead = reads.submit(read, paths[0]) if reads else None
        for i, p in enumerate(paths):
            try:
                frames = ahead.result() if ahead is not None else read(p)
                ahead = reads.submit(read, paths[i + 1]) if reads and i + 1 < len(paths) else None
                layers, channel_names, report, exr_path, json_path, header = _run_file(
                    p, frames, cfg, states, state, folder, final_dir, preset_name, name_view_layers,
                    warm_s if i == 0 else 0.0)
            except Exception:
                # a bad input or a failed frame: the frames before it end as in the plain loop
                # (written and reported; a failure there is the earlier one, raised instead)
                while pending:
                    finish(*pending.popleft())
                raise
            args = (exr_path, json_path, layers, header, channel_names, report, final_dir, failed)
            if writes is None:
                _write_results(*args)
                finish(i, None, report)
                continue
            pending.append((i, writes.submit(_write_results, *args), report))
            while pending and (len(pending) > writers or pending[0][1].done()):
                finish(*pending.popleft())
        while pending:
            finish(*pending.popleft())
    finally:
        # nothing is left writing (or reading) when this returns or raises: a write already started
        # ends; its error, if the run failed first, is not the one reported
        for pool in (reads, writes):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
    return states


def _run_file(p, frames, cfg, states, state, folder, final_dir, preset_name, name_view_layers, warm_s):
    """One input file's frames (its view layers) through run_frame: (layers, channel names, report,
    the EXR and JSON paths, the EXR header); `states` (view layer -> state) is updated."""
    layers, channel_names, reports = {}, {}, {}
    for frame in frames:  # each view layer is its own sequence, with its own history
        res = run_frame(frame, cfg, states.get(frame.view_layer, state))
        states[frame.view_layer] = res.state
        rep = dict(res.report)
        out, names = pass_through(res.layers, frame, rep)
        prefix = f"{frame.view_layer}." if len(frames) > 1 or (name_view_layers and frame.view_layer) else ""
        layers.update({prefix + k: v for k, v in out.items()})
        channel_names.update({prefix + k: v for k, v in names.items()})
        reports[frame.view_layer] = rep
    frame = frames[0]
    exr_path, json_path = output_paths(folder, p)
    header = frame.camera.to_header()
    header["sssrFrame"] = int(frame.frame_number)
    report = dict(reports[frame.view_layer]) if len(frames) == 1 else _layers_report(reports)
    report["preset"] = preset_name
    report["expected_from_study"] = expected_summary(preset_name, frame.width, frame.height)
    report["kernel_warmup_s"] = round(warm_s, 3)
    report["config"] = cfg.to_dict()
    report["output"] = str(final_dir / exr_path.name)
    return layers, channel_names, report, exr_path, json_path, header


def _write_results(exr_path, json_path, layers, header, channel_names, report, final_dir, failed) -> None:
    """One frame's EXR and JSON (on a writer thread, or in place); once a write has failed, a later
    one does not start (the run is failing: run_into reports the first error)."""
    if failed.is_set():
        raise SSSROutputError("not written: an earlier frame's results could not be written")
    try:
        write_layers(exr_path, layers, header, channel_names)
        write_json(json_path, report)
    except BaseException as e:
        failed.set()
        if isinstance(e, OSError):
            raise SSSROutputError(os_error_sentence(e, final_dir, "write the results into")) from None
        raise


def _layers_report(reports: dict) -> dict:
    """One frame's report over several view layers: each layer's report under "view_layers", and the
    totals a progress line needs (rays, time) at the top."""
    first = next(iter(reports.values()))
    return {"file": first["file"], "frame": first["frame"], "width": first["width"], "height": first["height"],
            "rays_traced": sum(int(r["rays_traced"]) for r in reports.values()),
            "total_ms": round(sum(float(r["total_ms"]) for r in reports.values()), 3),
            "view_layers": reports}


def pass_through(layers: dict, frame, report: dict) -> tuple[dict, dict]:
    """The result layers plus the frame's pass-through layers (the scene's AOVs, light groups, ...)
    unchanged, with their channel letters; one whose name an SSSR layer has is written as
    'Input <name>'. report["pass_through"] lists each with its non-finite count."""
    out, names, listed = dict(layers), {}, {}
    for name, (letters, arr) in frame.pass_through.items():
        target = name if name not in out else f"Input {name}"
        out[target] = arr
        names[target] = letters
        listed[target] = {"pass": name, "channels": "".join(letters),
                          "nonfinite": int(np.count_nonzero(~np.isfinite(arr)))}
    if listed:
        report["pass_through"] = listed
    return out, names


def _publish(staging: Path, targets) -> list[Path]:
    """Move every staged result to its final name (a rename within one folder each)."""
    try:
        for exr, js in targets:
            os.replace(staging / exr.name, exr)
            os.replace(staging / js.name, js)
    except OSError as e:
        raise SSSROutputError(os_error_sentence(e, targets[0][0].parent, "move the results into")) from None
    return [exr for exr, _ in targets]
