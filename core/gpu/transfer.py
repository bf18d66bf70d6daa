"""The frame's transfers between host and GPU through persistent staging buffers (docs/gpu.md,
Transfers). wgpu's queue.write_buffer and create_buffer_with_data stage a fresh copy on every call,
and read_buffer maps a fresh buffer; here each direction has one buffer, made once per size and
reused frame after frame, written and read through its mapped memory by parallel kernels
(core/kernels/staging.py), and the copies are recorded into the frame's own command buffer.

`Uploader.upload(rec, planes, half)`: the frame's passes into their float32 storage buffers (the
layout every pass reads). With `half` (setting gpu_half_inputs) every plane but depth crosses as
float16 (FFX and NRD take these inputs as half floats), widened on the GPU (unpack_half.wgsl),
so a frame of float16-exact passes (an EXR saved as half) reaches the passes unchanged; a plane
with a value float16 cannot hold (beyond +-65504, not finite: the off-screen motion sentinel, a
radiance_clamp above 65504) crosses as float32.

`Readback`: items (buffer, dtype, shape) copied into one MAP_READ buffer at the end of the frame's
command buffer, mapped once after the submit (the map waits for the work), copied out in parallel."""
from __future__ import annotations

import time

import numpy as np

from ..kernels.staging import copy_words, pack_f16
from .device import GpuContext
from .runtime import Recorder, bind, dispatch_1d, pipeline, uniform

HALF_PLANES = ("normal", "roughness", "radiance", "glossy_color", "glossy_indirect", "motion")
ALIGN = 256  # each plane's place in the staging buffer


def _round_up(n: int, k: int = ALIGN) -> int:
    return -(-int(n) // k) * k


def _mapped(buf, size: int) -> np.ndarray:
    """The mapped range [0, size) of buf as a writable uint8 array (valid until unmap)."""
    return np.frombuffer(buf._experimental_get_mapped_range(0, size), np.uint8)


class Uploader:
    """The frame's inputs through one persistent MAP_WRITE staging buffer (module doc)."""

    def __init__(self, ctx: GpuContext):
        self.ctx = ctx
        self.size = 0
        self.staging = None
        self.mapped = False  # the staging buffer is mapped for writing (made so, or by prepare)
        self.packed = None   # the float16 planes on the device, before unpack_half widens them
        self.planes: dict = {}  # (name, floats) -> float32 storage buffer, reused frame after frame
        self.params: dict = {}
        self.last: dict = {}    # the last upload: name -> "float16" | "float32"

    def _ensure(self, total: int):
        import wgpu
        if total > self.size:
            dev = self.ctx.device
            if self.mapped:
                self.staging.unmap()
            self.staging = dev.create_buffer(size=total, usage=wgpu.BufferUsage.MAP_WRITE | wgpu.BufferUsage.COPY_SRC,
                                             mapped_at_creation=True, label="upload staging")
            self.packed = dev.create_buffer(size=total, usage=wgpu.BufferUsage.STORAGE | wgpu.BufferUsage.COPY_DST,
                                            label="upload float16")
            self.size = total
        elif not self.mapped:
            self.staging.map_sync(wgpu.MapMode.WRITE)
        self.mapped = True

    @staticmethod
    def _layout(planes: dict) -> tuple[dict, int]:
        """Each plane's byte offset in the staging buffer (room for it as float32), and the total."""
        offsets, total = {}, 0
        for k, a in planes.items():
            offsets[k] = total
            total += _round_up(4 * np.size(a))
        return offsets, max(total, ALIGN)

    def prepare(self, planes: dict) -> None:
        """Map the staging buffer for planes now, while the GPU is idle: a map waits for all the
        work submitted so far (wgpu polls the device until it is done), so an upload packed while
        the GPU runs (chain.py _upload_rest) maps its buffer before that work is submitted."""
        self._ensure(self._layout(planes)[1])

    def _plane(self, name: str, floats: int):
        import wgpu
        key = (name, floats)
        if key not in self.planes:
            self.planes[key] = self.ctx.device.create_buffer(
                size=max(4, 4 * floats), usage=wgpu.BufferUsage.STORAGE | wgpu.BufferUsage.COPY_SRC
                | wgpu.BufferUsage.COPY_DST, label=name)
        return self.planes[key]

    def upload(self, rec: Recorder, planes: dict, half: bool) -> tuple[dict, int]:
        """Record the upload of planes (name -> float32 array) into rec (the copies, then stage
        "upload": the float16 planes widened); returns ({name: float32 storage buffer}, bytes that
        cross the bus)."""
        arrays = {k: np.ascontiguousarray(a, np.float32).reshape(-1) for k, a in planes.items()}
        offsets, total = self._layout(arrays)
        self._ensure(total)
        mem = _mapped(self.staging, total)
        kinds = {}
        try:
            for k, a in arrays.items():
                o, n = offsets[k], a.size
                bits = a.view(np.uint32)
                if half and k in HALF_PLANES and pack_f16(bits, mem[o:o + 2 * n].view(np.uint16)):
                    kinds[k] = "float16"
                else:
                    copy_words(bits, mem[o:o + 4 * n].view(np.uint32))
                    kinds[k] = "float32"
        finally:
            del mem
            self.staging.unmap()
            self.mapped = False
        out, sent, halves = {}, 0, []
        for k, a in arrays.items():
            buf = self._plane(k, a.size)
            out[k] = buf
            if kinds[k] == "float32":
                rec.copy(self.staging, buf, 4 * a.size, src_offset=offsets[k])
                sent += 4 * a.size
            else:
                nbytes = _round_up(2 * a.size, 4)
                rec.copy(self.staging, self.packed, nbytes, src_offset=offsets[k], dst_offset=offsets[k])
                sent += nbytes
                halves.append((k, a.size, buf))
        if halves:
            pipe = pipeline(self.ctx, "unpack_half.wgsl", "unpack")
            with rec.stage("upload") as p:
                p.set_pipeline(pipe)
                for k, n, buf in halves:
                    key = (n, offsets[k] // 4)
                    if key not in self.params:
                        self.params[key] = uniform(self.ctx, "unpack_half.wgsl", {"count": n, "first": offsets[k] // 4})
                    p.set_bind_group(0, bind(self.ctx, pipe, p=self.params[key], packed=self.packed, out=buf))
                    dispatch_1d(p, -(-n // 2))
        self.last = kinds
        return out, sent


class Readback:
    """Readback through one persistent MAP_READ buffer (module doc)."""

    def __init__(self, ctx: GpuContext):
        self.ctx = ctx
        self.size = 0
        self.buffer = None

    def record(self, rec: Recorder, items) -> list:
        """Record copies of items (buffer, dtype, shape) into rec; returns their places, for
        `finish` after rec is submitted."""
        import wgpu
        places, total = [], 0
        for buf, dtype, shape in items:
            n = int(np.prod(shape)) * np.dtype(dtype).itemsize
            places.append((total, n, dtype, shape))
            total += _round_up(n, 8)
        if total > self.size:
            self.buffer = self.ctx.device.create_buffer(
                size=total, usage=wgpu.BufferUsage.MAP_READ | wgpu.BufferUsage.COPY_DST, label="readback")
            self.size = total
        for (buf, _, _), (o, n, _, _) in zip(items, places):
            if n:
                rec.copy(buf, self.buffer, n, dst_offset=o)
        return places

    def finish(self, places) -> tuple[list, float]:
        """The arrays of the recorded items (after the submit), and the ms the map waited (the
        submitted work and the copies finishing)."""
        import wgpu
        total = max((o + _round_up(n, 8) for o, n, _, _ in places), default=0)
        if total == 0:
            return [np.zeros(shape, dtype) for _, _, dtype, shape in places], 0.0
        t0 = time.perf_counter()
        self.buffer.map_sync(wgpu.MapMode.READ, 0, total)
        waited = (time.perf_counter() - t0) * 1e3
        out = []
        try:
            mem = np.frombuffer(self.buffer.read_mapped(0, total, copy=False), np.uint8)
            for o, n, dtype, shape in places:
                a = np.empty(shape, dtype)
                if n % 4 == 0:
                    copy_words(mem[o:o + n].view(np.uint32), a.reshape(-1).view(np.uint8).view(np.uint32))
                else:
                    a.reshape(-1).view(np.uint8)[:] = mem[o:o + n]
                out.append(a)
            del mem
        finally:
            self.buffer.unmap()
        return out, waited
