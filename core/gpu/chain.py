"""The GPU backend's passes as core/pipeline.py's run_frame calls them.

`GpuPasses` implements core/backend.py's Passes (classify_tiles, build_depth_pyramid, intersect,
resolve_spatial, resolve_temporal, resolve_blur, reflection_and_composite); one object serves a
run (core/backend.py select_passes), with its persistent staging buffers (transfer.py). A frame is
two command buffers: the upload of its passes (float16 but depth, gpu_half_inputs) with the
classification, whose counters and flags run_frame reads to plan the frame; then every later pass,
recorded without a wait between them, and the copies of what the CPU reads (the layers, the
report's counters, the debug layers' planes) into the readback buffer, mapped once. The buffers stay
on the GPU from pass to pass: the pyramid is never read back,
the intersect reads the classification's flags, ray list and indirect dispatch size where classify
left them, the denoiser's stages hand their results on as GpuImage, and the composite reads
whichever buffer the last stage left. The temporal history stays on the GPU between frames
(core/gpu/temporal.py GpuTemporalHistory, which SequenceState carries), and so does the variance
the next frame's classification reads (GpuVariance). What comes back to the CPU is what the CPU
still needs: the counters and flags of the classification and the trace (the report, the debug
layers' masks) and the trace's ray length and confidence as float16 (the HitDistance and
Confidence layers), the variance's float16 codes for the Variance layer, a captured map's rough
fill where the light denoiser runs, the layers for the EXR; the rest of the classification and
the trace comes back only if something reads it (runtime.Deferred).

`describe(stages)` is the report's "backend" entry: the adapter, which stage ran where, the GPU
time of each pass (timestamp queries, where the adapter has them) and the upload and readback
times and bytes, and those bytes per stage ("upload_bytes_by_stage", "readback_bytes_by_stage").
"""
from __future__ import annotations

import time

import numpy as np

from ..buffers import TraceResult
from ..config import SSSRConfig
from ..passes import environment
from . import classify as gclassify
from . import blur as gblur
from . import spatial as gspatial
from . import composite as gcomposite
from . import depth_pyramid as gpyramid
from . import intersect as gintersect
from . import temporal as gtemporal
from .buffers import GpuImage, GpuRoughFill, GpuTemporalHistory, GpuVariance, history_on_gpu, upload_classification
from .constants import F16_MAX
from .device import BackendChoice, select_backend
from .runtime import Recorder, upload
from .transfer import Readback, Uploader

GPU_STAGES = ("classify", "depth_pyramid", "intersect", "spatial", "temporal", "blur", "gather",
              "composite")  # blue noise in intersect; gather: the intersect again (GpuPasses.regather)
CPU_STAGES = ()
INPUTS = ("depth", "normal", "roughness", "radiance", "glossy_color", "glossy_indirect", "motion")
CLASSIFY_INPUTS = ("depth", "normal", "roughness")  # go up first; the rest is packed while classify runs



def half_readback_allowed(frame, cfg: SSSRConfig) -> bool:
    """The trace's planes that come back (intersect.py LAYER_PLANES: ray length and confidence)
    come back as float16 (FFX keeps the trace in RGBA16F) when the radiance is bounded by it
    (radiance_clamp <= 65504; the environment is clamped to it too); a ray length beyond it is
    caught by pack_half.wgsl's overflow flag and read as float32."""
    return cfg.radiance_clamp <= F16_MAX


def backend_line(cfg: SSSRConfig) -> str:
    """One line: which backend cfg runs, why, and which stages run where."""
    choice = select_backend(cfg.backend, cfg.gpu_allow_cpu_adapter)
    if choice.name != "gpu":
        return choice.reason
    line = f"{choice.reason}; on the GPU: {', '.join(GPU_STAGES)} (blue noise inside intersect)"
    return line + (f"; on the CPU (not yet ported): {', '.join(CPU_STAGES)}" if CPU_STAGES else "")


def _key(buf, dtype, shape):
    return id(buf), np.dtype(dtype).str, tuple(shape)


class GpuPasses:
    name = "gpu"

    def __init__(self, choice: BackendChoice, timing: bool = True):
        self.choice = choice
        self.ctx = choice.context
        self.timing = timing
        self.uploader = Uploader(self.ctx)       # the classification's inputs
        self.uploader_rest = Uploader(self.ctx)  # the frame's other passes (_upload_rest)
        self.readback = Readback(self.ctx)
        self.start_frame(None)

    def start_frame(self, frame) -> None:
        """A new frame: its passes go up with the classification (classify_tiles); counters and
        the per-frame state reset. Work the last frame recorded and nothing read (its new history,
        where no composite ran) is submitted first, in order."""
        if getattr(self, "rec", None) is not None:
            self.rec.submit(block=False)
        self.ctx.pool.trim()  # buffers of a size no longer made go (runtime.BufferPool)
        self.ctx.bind_groups.purge()  # and the bind groups of buffers that died
        self.frame = frame
        self.views: dict = {}   # id -> (a view of the frame, its buffers): _frame_buffers
        self.traces: dict = {}  # id -> (a trace of this frame, its GpuTrace): trace_images
        self.bufs: dict = {}
        self.rest: dict = {}  # the frame's passes not yet packed: name -> array (_upload_rest)
        self.half = True
        self.debug = True  # cfg.debug_layers: the diagnostics' planes come back
        self.gc = None
        self.cls = None
        self.gt = None
        self.halves = None
        self.trace = None
        self.variance = None  # this frame's GpuVariance (its codes come back with the layers)
        self.rec = None       # the command buffer being recorded
        self.got: dict = {}   # results read ahead with the layers, served to the deferred reads
        self.keep: list = []  # their buffers (the keys are ids)
        self.gpu_ms: dict = {}
        self.transfer = {"upload_ms": 0.0, "upload_bytes": 0, "wait_ms": 0.0, "readback_ms": 0.0,
                         "readback_bytes": 0}
        self.by_stage = {"upload_bytes_by_stage": {}, "readback_bytes_by_stage": {}}
        self.inputs_as: dict = {}
        self.hist_up = None  # (a CPU TemporalHistory, its GPU copy)
        self.genvs: dict = {}  # id -> (frame, its captured map on the device or None): _environment

    # ---- transfers ---------------------------------------------------------------------------
    def _count(self, kind, stage, nbytes, t0=None):
        if t0 is not None:
            self.transfer[f"{kind}_ms"] += (time.perf_counter() - t0) * 1e3
        self.transfer[f"{kind}_bytes"] += int(nbytes)
        per = self.by_stage[f"{kind}_bytes_by_stage"]
        per[stage] = per.get(stage, 0) + int(nbytes)

    def _recorder(self) -> Recorder:
        if self.rec is None:
            self.rec = Recorder(self.ctx, self.timing)
        return self.rec

    def _upload(self, name, array, stage="frame"):
        t0 = time.perf_counter()
        a = np.ascontiguousarray(array, np.float32)
        self.bufs[name] = upload(self.ctx, a, name)
        self._count("upload", stage, a.nbytes, t0)
        return self.bufs[name]

    def _uploader(self, stage):
        """upload(array, label) -> buffer, counted under stage (a CPU history going up)."""
        def up(a, label):
            t0 = time.perf_counter()
            buf = upload(self.ctx, a, label)
            self._count("upload", stage, a.nbytes, t0)
            return buf
        return up

    def _history(self, history, stage):
        """history on the GPU: a CPU TemporalHistory (another backend ran last frame) goes up once
        (the spatial guide and the temporal resolve share the copy), counted under the first stage
        that needs it."""
        if history is None or isinstance(history, GpuTemporalHistory):
            return history
        if self.hist_up is None or self.hist_up[0] is not history:
            self.hist_up = (history, history_on_gpu(self.ctx, history, self._uploader(stage)))
        return self.hist_up[1]

    def _flush(self, items) -> list:
        """Submit what is recorded with copies of items into the readback buffer, wait once, and
        return the items' arrays; the stages' GPU times are read with them."""
        t0 = time.perf_counter()
        rec = self._recorder()
        self.rec = None
        ts = rec.timestamp_item()
        places = self.readback.record(rec, list(items) + ([ts] if ts else []))
        rec.submit(block=not places)
        t_rest = time.perf_counter()
        self._upload_rest()  # on the CPU while the GPU runs what was just submitted
        t_rest = time.perf_counter() - t_rest
        arrays, waited = self.readback.finish(places) if places else ([], 0.0)
        t0 += t_rest  # the packing counts as upload time, not readback
        self.transfer["wait_ms"] += waited  # the submitted passes and copies running
        self.transfer["readback_ms"] += (time.perf_counter() - t0) * 1e3 - waited  # the rest: copying out
        times = rec.times_ms(arrays.pop() if ts else None)
        for k, v in times.items():
            self.gpu_ms[k] = None if v is None else (self.gpu_ms.get(k) or 0.0) + v
        if not rec.timing:  # no timestamps: the wall time from the submit to the results
            self.gpu_ms[rec.names[-1] if rec.names else "copies"] = rec.wall_ms + waited
        return arrays

    def _read(self, items, stage="layers"):
        """items (buffer, dtype, shape) as arrays: read ahead with the layers, or now (the work
        recorded so far submitted with the copies)."""
        items = list(items)
        keys = [_key(*it) for it in items]
        if all(k in self.got for k in keys):
            return [self.got[k] for k in keys]
        out = self._flush(items)
        self._count("readback", stage, sum(a.nbytes for a in out))
        return out

    def _read_ahead(self, groups: dict) -> None:
        """Submit the frame's recorded passes with the readback of every group's items (stage ->
        items): one submit and one wait; the results serve the later reads (_read)."""
        flat = [(stage, it) for stage, items in groups.items() for it in items]
        out = self._flush([it for _, it in flat])
        for (stage, it), a in zip(flat, out):
            self.got[_key(*it)] = a
            self.keep.append(it[0])
            self._count("readback", stage, a.nbytes)

    def _reader(self, stage):
        return lambda items: self._read(items, stage)

    def _frame_buffers(self, frame, cfg: SSSRConfig | None = None):
        """The frame's passes on the GPU, uploaded into the frame's first command buffer. A view of
        the frame run_frame started (a user render traces a copy with other radiance and no
        world) shares its buffers but for the planes it replaces, which go up on their own."""
        if self.frame is None:
            self.start_frame(frame)
        if frame is not self.frame:
            return self._view_buffers(frame)
        if not self.bufs:
            if cfg is not None:
                self.half = bool(cfg.gpu_half_inputs)
            # the motion (8 B/px) goes up for the spatial guide and the temporal resolve
            planes = {k: getattr(frame, k) for k in INPUTS if getattr(frame, k) is not None}
            first = {k: a for k, a in planes.items() if k in CLASSIFY_INPUTS}
            t0 = time.perf_counter()
            self.bufs, sent = self.uploader.upload(self._recorder(), first, self.half)
            self._count("upload", "frame", sent, t0)
            self.inputs_as = dict(self.uploader.last)
            self.rest = {k: a for k, a in planes.items() if k not in first}
            if self.rest:
                self.uploader_rest.prepare(self.rest)  # mapped now: a map after the submit would wait for it
        elif cfg is None and self.rest:
            self._upload_rest()  # a stage before any wait (none reads the classification first)
        return self.bufs

    def _upload_rest(self) -> None:
        """The frame's passes that classify does not read (radiance, Glossy Color and Indirect,
        motion: 11 of the 15 float16 planes) packed into the second staging buffer and their copies
        recorded into the next command buffer: `_flush` calls it just after submitting the upload of
        depth, normal and roughness with the classification, so the packing runs while the GPU
        classifies, instead of before."""
        if not self.rest:
            return
        rest, self.rest = self.rest, {}
        t0 = time.perf_counter()
        bufs, sent = self.uploader_rest.upload(self._recorder(), rest, self.half)
        self.bufs.update(bufs)
        self._count("upload", "frame", sent, t0)
        self.inputs_as.update(self.uploader_rest.last)

    def _view_buffers(self, frame):
        """The buffers of a view of this frame (_frame_buffers): the started frame's, with each
        plane the view replaces uploaded (float32, counted under "view")."""
        if not self.bufs:
            self._frame_buffers(self.frame)
        self._upload_rest()
        if id(frame) not in self.views:
            bufs = dict(self.bufs)
            for k in INPUTS:
                a = getattr(frame, k)
                if a is getattr(self.frame, k):
                    continue
                if a is None:
                    bufs.pop(k, None)
                    continue
                t0 = time.perf_counter()
                a = np.ascontiguousarray(a, np.float32)
                bufs[k] = upload(self.ctx, a, f"{k} (view)")
                self._count("upload", "view", a.nbytes, t0)
            self.views[id(frame)] = (frame, bufs)  # the frame kept: its id stays its own
        return self.views[id(frame)][1]

    def _environment(self, frame):
        """The frame's captured map on the device (intersect.py environment_on_device: uploaded once
        per map, counted under "world map"), looked up once a frame (and view) for the intersect and
        the rough fill; None for a flat world."""
        self._frame_buffers(frame)
        if id(frame) not in self.genvs:
            t0 = time.perf_counter()
            genv, nbytes = gintersect.environment_on_device(self.ctx, frame)
            if nbytes:
                self._count("upload", "world map", nbytes, t0)
            self.genvs[id(frame)] = (frame, genv)
        return self.genvs[id(frame)][1]

    def _classification(self, classification, frame):
        if classification is self.cls:
            return self.gc
        return upload_classification(self.ctx, classification, frame.height, frame.width)

    def _image(self, radiance, name, stage):
        """The buffer of an image: a GpuImage's (still on the GPU), else uploaded."""
        if isinstance(radiance, GpuImage):
            return radiance.buffer
        return self._upload(name, radiance, stage)

    # ---- the passes ----------------------------------------------------------------------------
    def classify_tiles(self, frame, cfg: SSSRConfig, variance_history=None):
        bufs = self._frame_buffers(frame, cfg)
        self.debug = bool(cfg.debug_layers)
        rec = self._recorder()
        if variance_history is not None and not isinstance(variance_history, GpuVariance):
            self._count("upload", "classify", 4 * frame.height * frame.width)  # a CPU variance goes up
        self.gc = gclassify.encode_classify(rec, bufs["depth"], bufs["normal"], bufs["roughness"], frame.height,
                                            frame.width, cfg, variance_history)
        self.cls = gclassify.to_cpu(self.ctx, self.gc, reader=self._reader("classify"))
        return self.cls

    def build_depth_pyramid(self, frame):
        bufs = self._frame_buffers(frame)
        return gpyramid.encode_depth_pyramid(self._recorder(), bufs["depth"], frame.height, frame.width,
                                             frame.camera.is_orthographic)

    def intersect(self, frame, pyramid, classification, cfg: SSSRConfig, frame_index: int = 0) -> TraceResult:
        bufs = self._frame_buffers(frame)
        gc = self._classification(classification, frame)
        n = classification.ray_count
        genv = self._environment(frame)
        rec = self._recorder()
        # the noise frame as core/passes/intersect.py takes it: frame_index + cfg.seed
        self.gt = gintersect.encode_intersect(rec, frame, pyramid, gc, bufs["normal"], bufs["radiance"], cfg,
                                              int(frame_index) + int(cfg.seed), ray_capacity=n, genv=genv)
        self.halves = (gintersect.encode_halves(rec, self.gt, gintersect.LAYER_PLANES)  # for the debug layers
                       if cfg.debug_layers and half_readback_allowed(frame, cfg) else None)
        self.trace = gintersect.to_cpu(self.ctx, self.gt, n, reader=self._reader("intersect"), halves=self.halves)
        self.traces[id(self.trace)] = (self.trace, self.gt)
        return self.trace

    def regather(self, frame, trace, pyramid, classification, cfg: SSSRConfig, frame_index: int = 0):
        """The trace's rays fetched again from frame.radiance: the intersect run again (the same rays
        and hits: the trace is deterministic for a frame index and seed), which the CPU's
        intersect.regather does without the march."""
        return self.intersect(frame, pyramid, classification, cfg, frame_index)

    def trace_images(self, trace):
        """The trace's radiance and ray length as GpuImage where `trace` is this frame's GPU trace
        (the denoiser reads them where the intersect left them, float32); else its arrays."""
        if id(trace) in self.traces and self.traces[id(trace)][0] is trace:
            gt = self.traces[id(trace)][1]
            h, w = gt.height, gt.width
            return self._gpu_image(gt.rad, (h, w, 3)), self._gpu_image(gt.length, (h, w))
        return trace.radiance, trace.ray_length

    def _gpu_image(self, buffer, shape) -> GpuImage:
        """An image left on the GPU; read back (numpy()) after the work recorded so far."""
        return GpuImage(self.ctx, buffer, shape, reader=self._reader("image"))

    def resolve_spatial(self, radiance, ray_length, frame, classification, cfg: SSSRConfig, history=None):
        """The spatial resolve; its result stays on the GPU (GpuImage) for the temporal resolve."""
        bufs = self._frame_buffers(frame)
        h, w = frame.height, frame.width
        gc = self._classification(classification, frame)
        rad_buf = self._image(radiance, "trace", "spatial")
        history = self._history(history, "spatial")
        out = gspatial.encode_spatial(self._recorder(), frame, rad_buf, bufs, gc.flags, gc.flag_words, cfg, history)
        return self._gpu_image(out, (h, w, 3)), ray_length, {"readback": "none"}

    def resolve_temporal(self, radiance, ray_length, frame, classification, history, cfg: SSSRConfig):
        """The temporal resolve on the GPU: (radiance GpuImage, variance GpuVariance, new history
        GpuTemporalHistory, stats). A CPU TemporalHistory (another backend ran last frame) goes up
        first; the new history stays on the GPU."""
        bufs = self._frame_buffers(frame)
        h, w = frame.height, frame.width
        gc = self._classification(classification, frame)
        rad_buf = self._image(radiance, "temporal input", "temporal")
        len_buf = self._image(np.zeros((h, w)) if ray_length is None else ray_length, "ray length", "temporal")
        why_not = gtemporal.history_usable(history, h, w)
        prev = self._history(history, "temporal") if why_not is None else None
        new, _ = gtemporal.encode_temporal(self._recorder(), frame, cfg, rad_buf, len_buf, bufs, gc.flags,
                                           gc.flag_words, gc.alpha, prev)
        stats = {"history": "used" if why_not is None else why_not, "history_bytes": new.nbytes}
        self.variance = new.variance(reader=self._reader("variance layer"))
        return self._gpu_image(new.rad, (h, w, 3)), self.variance, new, stats

    def resolve_blur(self, radiance, frame, classification, cfg: SSSRConfig, history=None):
        bufs = self._frame_buffers(frame)
        h, w = frame.height, frame.width
        gc = self._classification(classification, frame)
        rad_buf = self._image(radiance, "temporal", "blur")
        planes = gblur.history_planes(self.ctx, history, h, w)
        if planes is not None and not isinstance(history, GpuTemporalHistory):
            self._count("upload", "blur", 4 * h * w)  # a CPU history's noise and sample counts
        out = gblur.encode_blur(self._recorder(), h, w, rad_buf, bufs["roughness"], gc.flags, gc.flag_words, cfg,
                                planes)
        return self._gpu_image(out, (h, w, 3)), {"pixels": int(np.count_nonzero(classification.needs_denoiser))}

    def rough_fill(self, frame, env, mask):
        """The rough pixels' world light: a flat world's colour as the CPU gives it; for a captured
        map a GpuRoughFill, which the composite looks up on the GPU from the levels the intersect
        left there (mask: reflective and not glossy, as the composite's flags have it)."""
        if env.constant:
            return environment.rough_fill(frame, env, mask)
        return GpuRoughFill(self.ctx, self._environment(frame), env, frame.camera, reader=self._reader("rough fill"))

    def reflection_and_composite(self, frame, traced, classification, environment):
        """The composite, then the frame's one wait: the layers come back with what the report and
        the debug layers read next (the trace's counters; with cfg.debug_layers its two layer planes
        and the variance's codes), so those reads find their arrays here."""
        bufs = self._frame_buffers(frame)
        h, w = frame.height, frame.width
        gc = self._classification(classification, frame)
        t_buf = None if traced is None else self._image(traced, "traced", "composite")
        has_comp = frame.glossy_color is not None and frame.glossy_indirect is not None
        env_buf = None
        if not isinstance(environment, GpuRoughFill) and np.asarray(environment).size > 3:
            env_buf = self._upload("rough fill", environment)  # a fill made on the CPU: 12 B/px
        rec = self._recorder()
        refl_buf, comp_buf = gcomposite.encode_composite(rec, h, w, bufs, gc.flags, t_buf, environment, has_comp,
                                                         frame.glossy_indirect is not None, env_buf=env_buf)
        codes = None  # the Variance layer's float16 codes
        if self.debug and self.variance is not None and self.variance.codes is None:
            codes = self.variance.encode_codes(rec)
        layers = [(refl_buf, np.float32, (h, w, 3))] + ([(comp_buf, np.float32, (h, w, 3))] if comp_buf else [])
        groups = {"layers": layers}
        if self.gt is not None:
            groups["intersect"] = gintersect.stats_items(self.gt)  # the report's counters
            if self.debug:  # the HitDistance and Confidence layers' planes
                groups["intersect"] += gintersect.layer_items(self.gt, self.halves)
        if codes is not None:
            groups["variance layer"] = [(codes, np.uint16, (h, w))]
        self._read_ahead(groups)
        if codes is not None:
            bits = self.got[_key(codes, np.uint16, (h, w))]
            self.variance.codes = bits.view(np.float16)
            self.variance.codes.setflags(write=False)
        refl = self.got[_key(*layers[0])]
        if comp_buf is None:
            from ..passes.composite import composite
            return refl, *composite(frame, refl)
        return refl, self.got[_key(*layers[1])], "ran"

    # ---- the report ------------------------------------------------------------------------------
    def describe(self, stages: dict) -> dict:
        for name, st in stages.items():
            st["device"] = "gpu" if name in GPU_STAGES else "cpu"
            if name in self.gpu_ms and st.get("ran"):
                st["gpu_ms"] = None if self.gpu_ms[name] is None else round(self.gpu_ms[name], 4)
        out = {"name": "gpu", "reason": self.choice.reason, **self.ctx.describe(),
               "stages_on_gpu": list(GPU_STAGES), "stages_on_cpu": list(CPU_STAGES),
               "gpu_ms": {k: (None if v is None else round(v, 4)) for k, v in self.gpu_ms.items()},
               "gpu_times_from": "timestamp queries" if self.timing and self.ctx.timestamps else "wall time around each submit",
               "inputs_as": dict(self.inputs_as)}
        out.update({k: round(v, 3) if isinstance(v, float) else v for k, v in self.transfer.items()})
        out.update({k: dict(v) for k, v in self.by_stage.items()})
        return out
