"""One SSSR job (used by the operators and the batch): render the passes, run the core, collect a summary.

Layout of an output folder DIR::

    DIR/passes/frame_NNNN.exr        the rendered multilayer pass EXRs (scene.export)
    DIR/frame_NNNN.sssr.exr          core result: Reflection, Composite and the debug layers
    DIR/frame_NNNN.sssr.json         per-frame report (stage times, rays traced, ...)
    DIR/sssr-run.json                the settings the folder was made with (resume check)

Resume: a frame whose .sssr.exr and .sssr.json both exist is complete and is not written again;
a frame whose pass EXR exists is not rendered again. The denoiser's temporal history runs from frame
to frame, so the core is replayed from the first frame up to the last incomplete one, from the kept
pass EXRs, into a hidden work folder; only the outputs of incomplete frames are moved into DIR (one
rename each, .exr then .json), the replayed ones are discarded. Result: a resumed run writes exactly
what an uninterrupted run writes. Every file appears under its final name by an atomic rename, so an
interrupted frame leaves no partial file under a final name; stale hidden temporaries are removed at
the next start. A folder made with other settings is refused unless ``force`` (which redoes all).

The job is split into steps (``prepare``, ``render_frame`` per frame, ``run_core``) so the modal
operator can run them from a timer and stop between steps; ``run_all`` runs them in order.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from . import core_bridge
from .scene.errors import NothingToReflect, RenderSetupError
from .scene.export import expected_resolution, render_frames
from .scene.plan import inspect_scene

RUN_FILE = "sssr-run.json"
WORK_DIR = ".sssr-work"
PASSES_DIR = "passes"
SIGNATURE_VERSION = 1
# Tests only: seconds to wait after each frame's outputs are published (so a test can kill a run
# between frames deterministically). Unset in normal use.
TEST_FRAME_DELAY = float(os.environ.get("SSSR_TEST_FRAME_DELAY", "0") or 0)


class JobError(Exception):
    """A one-sentence problem with the job itself (settings, folder)."""


class Cancelled(Exception):
    """Raised between frames when the user cancelled."""


@dataclass
class JobSettings:
    frames: list
    out_dir: Path
    preset: str = "balanced"
    overrides: dict = field(default_factory=dict)
    resolution: object = None        # None, percentage (int) or (width, height)
    samples: Optional[int] = None
    force: bool = False
    blend_path: str = ""             # for the resume signature


@dataclass
class FrameRecord:
    frame: int
    render_s: Optional[float] = None       # None: pass EXR reused
    core_ms: Optional[float] = None
    rays: Optional[int] = None
    status: str = "pending"               # rendered/ran/skipped
    note: str = ""


def frame_name(frame: int) -> str:
    return f"frame_{int(frame):04d}"


def user_errors() -> tuple:
    """Exception types whose message is a one-sentence user error."""
    errors = (RenderSetupError, core_bridge.DependencyError, JobError)
    try:
        errors += (core_bridge.core_module("errors").SSSRError,)
    except core_bridge.DependencyError:
        pass
    return errors


class Job:
    def __init__(self, scene, settings: JobSettings, log: Callable[[str], None] = print):
        self.scene = scene
        self.s = settings
        self.log = log
        self.out = Path(settings.out_dir)
        self.passes = self.out / PASSES_DIR
        self.work = self.out / WORK_DIR
        self.records = {int(f): FrameRecord(int(f)) for f in settings.frames}
        self.frames = sorted(self.records)
        self.cfg = None
        self.plan = None
        self.to_render: list[int] = []
        self.core_frames: list[int] = []
        self.outputs: list[Path] = []
        self.started = time.perf_counter()
        self.notes: list[str] = []
        self._lock = None

    # -- paths --------------------------------------------------------------------------------
    def pass_path(self, frame) -> Path:
        return self.passes / f"{frame_name(frame)}.exr"

    def result_paths(self, frame) -> tuple[Path, Path]:
        return self.out / f"{frame_name(frame)}.sssr.exr", self.out / f"{frame_name(frame)}.sssr.json"

    def complete(self, frame) -> bool:
        exr, js = self.result_paths(frame)
        return exr.is_file() and js.is_file()

    # -- the output folder is ours for the length of the job ----------------------------------
    def lock(self) -> None:
        """Take the output folder's lock (core.io.files.FolderLock): a second job into the same
        folder refuses with this process's id instead of mixing its files with ours."""
        if self._lock is None:
            lock = core_bridge.core_module("io.files").FolderLock(self.out)
            lock.__enter__()
            self._lock = lock

    def unlock(self) -> None:
        if self._lock is not None:
            self._lock.__exit__(None, None, None)
            self._lock = None

    # -- steps --------------------------------------------------------------------------------
    def prepare(self) -> None:
        """Check dependencies, settings, scene and folder; decide what to render and run."""
        if not self.frames:
            raise JobError("No frames to render.")
        config = core_bridge.core_module("config")
        self.cfg = config.preset(self.s.preset, **self.s.overrides)
        self.plan = inspect_scene(self.scene, self.frames[0], self.frames[-1],
                                  self.cfg.roughness_threshold)
        if not self.plan.needs_sssr:
            raise NothingToReflect(
                f"No material in scene '{self.scene.name}' is glossy enough to reflect (roughness below "
                f"{self.cfg.roughness_threshold:.2f}): add a Principled or Glossy BSDF with low roughness.")
        if self.plan.engine_note != "Cycles":
            self.notes.append(self.plan.engine_note)
        files = core_bridge.core_module("io.files")
        files.prepare_output_dir(self.out)
        self.lock()
        self.passes.mkdir(parents=True, exist_ok=True)
        if self.work.exists():  # the lock is ours: no other run is using it
            shutil.rmtree(self.work)
        for folder in (self.out, self.passes):
            files.remove_stale_temporaries(folder)
        self._check_signature()

        if self.s.force:
            incomplete = list(self.frames)
        else:
            incomplete = [f for f in self.frames if not self.complete(f)]
        for f in self.frames:
            if f not in incomplete:
                self.records[f].status = "skipped"
                self.records[f].note = "complete outputs exist"
        if incomplete:
            last = self.frames.index(incomplete[-1])
            self.core_frames = self.frames[:last + 1]
        need_pass = self.core_frames if self.s.force else [f for f in self.core_frames
                                                            if not self.pass_path(f).is_file()]
        self.to_render = list(need_pass)

    def _signature(self) -> dict:
        blend = {}
        if self.s.blend_path and os.path.isfile(self.s.blend_path):
            st = os.stat(self.s.blend_path)
            blend = {"path": os.path.abspath(self.s.blend_path), "size": st.st_size, "mtime": st.st_mtime}
        return {
            "version": SIGNATURE_VERSION,
            "blend": blend,
            "scene": self.scene.name,
            "resolution": list(expected_resolution(self.scene, self.s.resolution)),
            "samples": self.s.samples if self.s.samples is not None else int(self.scene.cycles.samples),
            "passes": list(self.plan.passes),
            "preset": self.s.preset,
            "config": self.cfg.to_dict(),
        }

    def _check_signature(self) -> None:
        sig = self._signature()
        path = self.out / RUN_FILE
        if path.is_file() and not self.s.force:
            try:
                old = json.loads(path.read_text())
            except (OSError, ValueError):
                old = None
            if old != json.loads(json.dumps(sig)):
                diff = sorted(k for k in sig if old is None or json.dumps(old.get(k)) != json.dumps(sig[k]))
                raise JobError(f"{self.out} holds results made with other settings ({', '.join(diff) or 'unknown'} "
                               "differ): pass --force (or pick another output folder) to redo them.")
        core_bridge.core_module("io.files").write_json(path, sig)

    def render_frame(self, frame: int) -> float:
        t0 = time.perf_counter()
        render_frames(self.scene, [frame], self.passes, plan=self.plan,
                      resolution=self.s.resolution, samples=self.s.samples)
        seconds = time.perf_counter() - t0
        rec = self.records[frame]
        rec.render_s = round(seconds, 3)
        return seconds

    def run_core(self, progress: Optional[Callable[[FrameRecord, int, int], None]] = None,
                 cancelled: Optional[Callable[[], bool]] = None, log: Optional[Callable[[str], None]] = None) -> None:
        """Run the core over self.core_frames (one run_files call: the history carries across)."""
        if not self.core_frames:
            return
        runner = core_bridge.core_module("runner")
        paths = [self.pass_path(f) for f in self.core_frames]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise JobError(f"Pass EXR {missing[0]} is missing; run again to render it.")
        self.work.mkdir(parents=True, exist_ok=True)
        n = len(paths)

        def on_frame(i, total, report):
            frame = self.core_frames[i]
            rec = self.records[frame]
            src_exr, src_json = runner.output_paths(self.work, paths[i])
            if rec.status == "skipped":
                for p in (src_exr, src_json):
                    p.unlink(missing_ok=True)
                rec.note = "complete outputs exist (replayed for the temporal history, not rewritten)"
            else:
                dst_exr, dst_json = self.result_paths(frame)
                os.replace(src_exr, dst_exr)
                os.replace(src_json, dst_json)
                rec.status = "ran" if rec.render_s is None else "rendered+ran"
                self.outputs.append(dst_exr)
            rec.core_ms = report.get("total_ms")
            rec.rays = int(report.get("rays_traced", 0))
            if TEST_FRAME_DELAY and rec.status != "skipped":
                time.sleep(TEST_FRAME_DELAY)  # tests only: widen the window for a kill between frames
            if progress is not None:
                progress(rec, i, n)
            if cancelled is not None and cancelled() and i + 1 < n:
                raise Cancelled()

        try:
            runner.run_into([str(p) for p in paths], self.work, self.cfg, preset_name=self.s.preset,
                            progress=on_frame, log=log, final_dir=self.out)
        finally:
            shutil.rmtree(self.work, ignore_errors=True)

    def run_all(self, on_render=None, on_core=None, cancelled=None) -> dict:
        try:
            self.prepare()
            for i, frame in enumerate(self.to_render):
                if cancelled is not None and cancelled():
                    raise Cancelled()
                seconds = self.render_frame(frame)
                if on_render is not None:
                    on_render(frame, i, len(self.to_render), seconds)
            self.run_core(on_core, cancelled)
            return self.summary()
        finally:
            self.unlock()

    # -- results ------------------------------------------------------------------------------
    def summary(self) -> dict:
        recs = [self.records[f] for f in self.frames]
        rays = sum(r.rays or 0 for r in recs if r.status != "skipped")
        return {
            "frames": [r.__dict__ for r in recs],
            "rendered": [r.frame for r in recs if r.render_s is not None],
            "ran": [r.frame for r in recs if r.status in ("ran", "rendered+ran")],
            "skipped": [r.frame for r in recs if r.status == "skipped"],
            "rays_traced": rays,
            "seconds": round(time.perf_counter() - self.started, 3),
            "out_dir": str(self.out),
            "preset": self.s.preset,
            "notes": list(self.notes) + (list(self.plan.warnings) if self.plan else []),
        }

    def result_for(self, frame: int) -> Optional[Path]:
        exr, js = self.result_paths(frame)
        return exr if exr.is_file() and js.is_file() else None
