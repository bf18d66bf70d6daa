"""The GPU backend's passes as core/pipeline.py's run_frame calls them.

`GpuPasses` has the CPU passes' interfaces (classify_tiles, build_depth_pyramid, intersect,
reflection_and_composite); the frame's passes are uploaded once and the buffers stay on the GPU
from pass to pass: the pyramid is never read back, the intersect reads the classification's flags,
ray list and indirect dispatch size where classify left them, and the composite reads the trace
where the intersect left it when no denoiser stage changed it. What comes back to the CPU is what
the CPU still needs: the classification and the trace, the spatial result (float16) for the
temporal resolve (on the CPU: docs/gpu.md), the layers for the EXR; the temporal result goes up
for the GPU blur, whose result the composite reads on the GPU.

`describe(stages)` is the report's "backend" entry: the adapter, which stage ran where, the GPU
time of each pass (timestamp queries, where the adapter has them) and the upload and readback
times and bytes.
"""
from __future__ import annotations

import time

import numpy as np

from ..buffers import TraceResult
from ..config import SSSRConfig
from . import classify as gclassify
from . import blur as gblur
from . import spatial as gspatial
from . import composite as gcomposite
from . import depth_pyramid as gpyramid
from . import intersect as gintersect
from .device import BackendChoice, select_backend
from .runtime import Recorder, pack_half, read_many, upload

GPU_STAGES = ("classify", "depth_pyramid", "intersect", "spatial", "blur", "composite")  # blue noise in intersect
CPU_STAGES = ("temporal",)


class GpuImage:
    """An (H, W, 3) float32 image left on the GPU by a pass (the blur) for the next (the composite):
    run_frame hands the blur's result only to the composite, so it never comes back to the CPU.
    `numpy()` reads it back."""

    def __init__(self, ctx, buffer, shape):
        self.ctx, self.buffer, self.shape = ctx, buffer, tuple(shape)

    def numpy(self) -> np.ndarray:
        return read_many(self.ctx, [(self.buffer, np.float32, self.shape)])[0]


F16_MAX = 65504.0


def half_readback_allowed(frame, cfg: SSSRConfig) -> bool:
    """The trace's radiance, ray length and confidence come back as float16 (FFX keeps them in
    RGBA16F) when the radiance is bounded by it (radiance_clamp <= 65504; the environment is
    clamped to it too); a ray length beyond it is caught by pack_half.wgsl's overflow flag and read
    as float32."""
    return cfg.radiance_clamp <= F16_MAX


# The trace settings the GPU intersect implements (intersect.wgsl): the silhouette walk (mirror and
# glossy rays) and sub-pixel refinement with bilinear fetch are the CPU pass's alone so far.
GPU_TRACE = {"silhouette_steps": 0, "silhouette_glossy_steps": 0, "hit_refinement": False}


def unported_trace(cfg: SSSRConfig) -> str | None:
    """Why the GPU cannot trace with cfg (the settings it lacks), or None."""
    off = [f"{k}={getattr(cfg, k)}" for k, v in GPU_TRACE.items() if getattr(cfg, k) != v]
    if not off:
        return None
    want = " and ".join(f"{k}={str(v).lower()}" for k, v in GPU_TRACE.items())
    return (f"the GPU intersect has no silhouette walk or hit refinement yet ({', '.join(off)}; set {want} to "
            "trace on the GPU): Numba runs the frame")


def backend_line(cfg: SSSRConfig) -> str:
    """One line: which backend cfg runs, why, and which stages run where."""
    choice = select_backend(cfg.backend, cfg.gpu_allow_cpu_adapter)
    if choice.name != "gpu":
        return choice.reason
    if unported_trace(cfg):
        return f"{choice.reason}; but {unported_trace(cfg)}"
    return (f"{choice.reason}; on the GPU: {', '.join(GPU_STAGES)} (blue noise inside intersect); "
            f"on the CPU (not yet ported): {', '.join(CPU_STAGES)}")


class GpuPasses:
    name = "gpu"

    def __init__(self, choice: BackendChoice, timing: bool = True):
        self.choice = choice
        self.ctx = choice.context
        self.timing = timing
        self.bufs: dict = {}
        self.frame = None
        self.gc = None
        self.cls = None
        self.gt = None
        self.trace = None
        self.gpu_ms: dict = {}
        self.transfer = {"upload_ms": 0.0, "upload_bytes": 0, "readback_ms": 0.0, "readback_bytes": 0}

    # ---- transfers ---------------------------------------------------------------------------
    def _upload(self, name, array):
        t0 = time.perf_counter()
        a = np.ascontiguousarray(array, np.float32)
        self.bufs[name] = upload(self.ctx, a, name)
        self.transfer["upload_ms"] += (time.perf_counter() - t0) * 1e3
        self.transfer["upload_bytes"] += a.nbytes
        return self.bufs[name]

    def _read(self, items):
        t0 = time.perf_counter()
        out = read_many(self.ctx, items)
        self.transfer["readback_ms"] += (time.perf_counter() - t0) * 1e3
        self.transfer["readback_bytes"] += sum(a.nbytes for a in out)
        return out

    def _frame_buffers(self, frame):
        if self.frame is not frame:
            self.frame, self.bufs, self.gc, self.cls, self.gt, self.trace = frame, {}, None, None, None, None
            for name in ("depth", "normal", "roughness", "radiance", "glossy_color", "glossy_indirect"):
                a = getattr(frame, name)
                if a is not None:
                    self._upload(name, a)
        return self.bufs

    def _submit(self, rec: Recorder):
        rec.submit()
        for k, v in rec.times_ms().items():
            self.gpu_ms[k] = None if v is None else (self.gpu_ms.get(k) or 0.0) + v
        if not rec.timing:  # no timestamps: the wall time around the submitted work
            self.gpu_ms[rec.names[-1]] = rec.wall_ms

    # ---- the passes ----------------------------------------------------------------------------
    def classify_tiles(self, frame, cfg: SSSRConfig, variance_history=None):
        bufs = self._frame_buffers(frame)
        rec = Recorder(self.ctx, self.timing)
        self.gc = gclassify.encode_classify(rec, bufs["depth"], bufs["normal"], bufs["roughness"], frame.height,
                                            frame.width, cfg, variance_history)
        self._submit(rec)
        self.cls = gclassify.to_cpu(self.ctx, self.gc, reader=self._read)
        return self.cls

    def build_depth_pyramid(self, frame):
        bufs = self._frame_buffers(frame)
        rec = Recorder(self.ctx, self.timing)
        gp = gpyramid.encode_depth_pyramid(rec, bufs["depth"], frame.height, frame.width,
                                           frame.camera.is_orthographic)
        self._submit(rec)
        return gp

    def intersect(self, frame, pyramid, classification, cfg: SSSRConfig, frame_index: int = 0) -> TraceResult:
        bufs = self._frame_buffers(frame)
        gc = self.gc if classification is self.cls else gintersect.upload_classification(
            self.ctx, classification, frame.height, frame.width)
        rec = Recorder(self.ctx, self.timing)
        n = classification.ray_count
        # the noise frame as core/passes/intersect.py takes it: frame_index + cfg.seed
        self.gt = gintersect.encode_intersect(rec, frame, pyramid, gc, bufs["normal"], bufs["radiance"], cfg,
                                              int(frame_index) + int(cfg.seed), ray_capacity=n)
        halves = gintersect.encode_halves(rec, self.gt) if half_readback_allowed(frame, cfg) else None
        self._submit(rec)
        self.trace = gintersect.to_cpu(self.ctx, self.gt, n, reader=self._read, halves=halves)
        return self.trace

    def resolve_spatial(self, radiance, ray_length, frame, classification, cfg: SSSRConfig, history=None):
        bufs = self._frame_buffers(frame)
        h, w = frame.height, frame.width
        gc = self.gc if classification is self.cls else gintersect.upload_classification(self.ctx, classification, h, w)
        if self.trace is not None and radiance is self.trace.radiance:
            rad_buf = self.gt.rad  # the trace, still on the GPU (float32)
        else:
            rad_buf = self._upload("trace", radiance)
        rec = Recorder(self.ctx, self.timing)
        out = gspatial.encode_spatial(rec, frame, rad_buf, bufs, gc.flags, gc.flag_words, cfg, history)
        half = pack_half(rec, out, 3 * h * w, "pack_half") if half_readback_allowed(frame, cfg) else None
        self._submit(rec)
        if half is not None:  # the temporal resolve (CPU) reads it: float16 unless a value overflows
            res, flag = self._read([(half[0], np.float16, (h, w, 3)), (half[1], np.uint32, (1,))])
            if not flag[0]:
                return res.astype(np.float32), ray_length, {"readback": "float16"}
        res, = self._read([(out, np.float32, (h, w, 3))])
        return res, ray_length, {"readback": "float32"}

    def resolve_blur(self, radiance, frame, classification, cfg: SSSRConfig, history=None):
        bufs = self._frame_buffers(frame)
        h, w = frame.height, frame.width
        gc = self.gc if classification is self.cls else gintersect.upload_classification(self.ctx, classification, h, w)
        rad_buf = self._upload("temporal", radiance)
        t0 = time.perf_counter()
        planes = gblur.history_planes(self.ctx, history, h, w)
        if planes is not None:  # the history's noise and sample counts, 4 B/px
            self.transfer["upload_bytes"] += 4 * h * w
            self.transfer["upload_ms"] += (time.perf_counter() - t0) * 1e3
        rec = Recorder(self.ctx, self.timing)
        out = gblur.encode_blur(rec, h, w, rad_buf, bufs["roughness"], gc.flags, gc.flag_words, cfg, planes)
        self._submit(rec)
        return GpuImage(self.ctx, out, (h, w, 3)), {"pixels": int(np.count_nonzero(classification.needs_denoiser))}

    def reflection_and_composite(self, frame, traced, classification, environment):
        bufs = self._frame_buffers(frame)
        h, w = frame.height, frame.width
        gc = self.gc if classification is self.cls else gintersect.upload_classification(self.ctx, classification, h, w)
        if traced is None:
            t_buf = None
        elif isinstance(traced, GpuImage):
            t_buf = traced.buffer  # the blur's result, still on the GPU
        elif self.trace is not None and traced is self.trace.radiance:
            t_buf = self.gt.rad  # no denoiser stage changed it: still on the GPU
        else:
            t_buf = self._upload("traced", traced)
        has_comp = frame.glossy_color is not None and frame.glossy_indirect is not None
        rec = Recorder(self.ctx, self.timing)
        refl_buf, comp_buf = gcomposite.encode_composite(rec, h, w, bufs, gc.flags, t_buf, environment, has_comp,
                                                         frame.glossy_indirect is not None)
        self._submit(rec)
        if comp_buf is None:
            from ..passes.composite import composite
            refl, = self._read([(refl_buf, np.float32, (h, w, 3))])
            return refl, *composite(frame, refl)
        refl, comp = self._read([(refl_buf, np.float32, (h, w, 3)), (comp_buf, np.float32, (h, w, 3))])
        return refl, comp, "ran"

    # ---- the report ------------------------------------------------------------------------------
    def describe(self, stages: dict) -> dict:
        for name, st in stages.items():
            st["device"] = "gpu" if name in GPU_STAGES else "cpu"
            if name in self.gpu_ms and st.get("ran"):
                st["gpu_ms"] = None if self.gpu_ms[name] is None else round(self.gpu_ms[name], 4)
        out = {"name": "gpu", "reason": self.choice.reason, **self.ctx.describe(),
               "stages_on_gpu": list(GPU_STAGES), "stages_on_cpu": list(CPU_STAGES),
               "gpu_ms": {k: (None if v is None else round(v, 4)) for k, v in self.gpu_ms.items()},
               "gpu_times_from": "timestamp queries" if self.timing and self.ctx.timestamps else "wall time around each submit"}
        out.update({k: round(v, 3) if isinstance(v, float) else v for k, v in self.transfer.items()})
        return out
