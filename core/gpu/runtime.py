"""The small layer between the pass drivers and wgpu: shader modules, buffers, parameter blocks
filled by field name (`uniform`: the layout read from the shader's struct), command recording with
per-stage timestamps.

Shaders live beside their drivers as <pass>.wgsl. Three directives select variants and share code
at load time (WGSL has no preprocessor): a block between `//#if NAME` and `//#endif` (optionally
`//#else`) is kept when NAME is defined, `{{NAME}}` is replaced by a defined value, and
`//#include FILE.wgsl` inserts that file of SHADER_DIR (preprocessed with the same defines; the
included file's header says which names the including shader must declare). The subgroup variant of
a shader is the module with SUBGROUPS defined (Naga takes the subgroup built-ins once the device
has the `subgroup` feature; it rejects WGSL's `enable subgroups;` directive, so none is written).
"""
from __future__ import annotations

import re
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import numpy as np

from .constants import SHADER_CONSTANTS
from .device import GpuContext

SHADER_DIR = Path(__file__).resolve().parent


def preprocess(source: str, defines: dict, _including: tuple = ()) -> str:
    """The `//#if` / `//#else` / `//#endif`, `//#include` and `{{NAME}}` directives of the module doc."""
    out, stack = [], []
    for line in source.splitlines():
        s = line.strip()
        if s.startswith("//#include "):
            if all(stack):
                name = s[11:].strip()
                if name in _including:
                    raise ValueError(f"{name} includes itself")
                out.append(preprocess((SHADER_DIR / name).read_text(), defines, _including + (name,)))
            continue
        if s.startswith("//#if "):
            stack.append(s[6:].strip() in defines)
            continue
        if s == "//#else":
            stack[-1] = not stack[-1]
            continue
        if s == "//#endif":
            stack.pop()
            continue
        if all(stack):
            out.append(line)
    if stack:
        raise ValueError("unterminated //#if in a shader")
    text = "\n".join(out)
    return re.sub(r"\{\{(\w+)\}\}", lambda m: str(defines[m.group(1)]), text)


def pipeline(ctx: GpuContext, shader: str, entry: str = "main", defines: Optional[dict] = None):
    """The compute pipeline of `entry` in SHADER_DIR/shader (cached per context), with the shared
    constants (constants.py SHADER_CONSTANTS) defined beside the variant's `defines`."""
    defines = dict(defines or {})
    if ctx.subgroups and defines.get("SUBGROUPS", True) is not False:
        defines.setdefault("SUBGROUPS", 1)
    else:
        defines.pop("SUBGROUPS", None)
    key = (shader, entry, tuple(sorted(defines.items())))
    if key not in ctx.pipelines:
        src = preprocess((SHADER_DIR / shader).read_text(), {**SHADER_CONSTANTS, **defines})
        module = ctx.device.create_shader_module(code=src, label=shader)
        pipe = ctx.device.create_compute_pipeline(
            layout="auto", compute={"module": module, "entry_point": entry}, label=f"{shader}:{entry}")
        pipe.sssr_bindings = {name: int(n) for n, name in _BINDING.findall(src)}  # this variant's, by name
        pipe.sssr_shader = shader
        ctx.pipelines[key] = pipe
    return ctx.pipelines[key]


_BINDING = re.compile(r"@group\(0\)\s*@binding\((\d+)\)\s*var(?:<[^>]*>)?\s+(\w+)")


def bind(ctx: GpuContext, pipe, **buffers):
    """Bind group 0 of pipe with each buffer at the binding its name has in the shader variant's
    source (`@binding(N) var ... name`); a name the variant does not declare is an error, a None
    buffer is left out (a binding the entry point does not use: the "auto" layout holds only the
    bindings used, and wgpu refuses a group that misses one of those)."""
    slots = pipe.sssr_bindings
    unknown = sorted(k for k in buffers if k not in slots)
    if unknown:
        raise ValueError(f"{pipe.sssr_shader} declares no binding {unknown} (it has {sorted(slots)})")
    used = [(slots[k], b) for k, b in buffers.items() if b is not None]
    group = ctx.bind_groups.get(pipe, used)
    if group is None:
        if not hasattr(pipe, "sssr_layout"):
            pipe.sssr_layout = pipe.get_bind_group_layout(0)
        group = ctx.device.create_bind_group(layout=pipe.sssr_layout, entries=[
            {"binding": n, "resource": {"buffer": b}} for n, b in used])
        ctx.bind_groups.put(pipe, used, group)
    return group


class BindGroupCache:
    """Bind groups by pipeline and the buffers at their slots, reused while those buffers live (with
    the BufferPool the chain binds the same buffers frame after frame; making a group costs about
    130 us on the H100's driver, 300 us on lavapipe, 14 a frame). An entry holds weak references to
    its buffers: one whose buffer has died (its id may be another buffer's now) is a miss, and
    `purge()` (once a frame) drops those, since a group keeps its buffers' GPU memory alive."""

    KEPT = 256

    def __init__(self):
        self.groups: dict = {}  # (id(pipe), ((slot, id(buffer)), ...)) -> (group, weak references)

    @staticmethod
    def _key(pipe, used) -> tuple:
        return id(pipe), tuple((n, id(b)) for n, b in used)

    def get(self, pipe, used):
        key = self._key(pipe, used)
        hit = self.groups.get(key)
        if hit is None or any(r() is None for r in hit[1]):
            return None
        self.groups[key] = self.groups.pop(key)  # most recently used last
        return hit[0]

    def put(self, pipe, used, group) -> None:
        import weakref
        self.groups[self._key(pipe, used)] = (group, [weakref.ref(pipe)] + [weakref.ref(b) for _, b in used])
        while len(self.groups) > self.KEPT:
            self.groups.pop(next(iter(self.groups)))

    def purge(self) -> None:
        self.groups = {k: v for k, v in self.groups.items() if all(r() is not None for r in v[1])}


def _usage():
    import wgpu
    return wgpu.BufferUsage.STORAGE | wgpu.BufferUsage.COPY_SRC | wgpu.BufferUsage.COPY_DST


def upload(ctx: GpuContext, array: np.ndarray, label: str = ""):
    """A storage buffer holding array's bytes (at least 4 bytes, rounded up to a multiple of 4)."""
    data = np.ascontiguousarray(array).view(np.uint8).ravel()
    pad = (-data.size) % 4 or (4 if data.size == 0 else 0)
    if pad:
        data = np.concatenate([data, np.zeros(pad, np.uint8)])
    return ctx.device.create_buffer_with_data(data=data, usage=_usage(), label=label)


def zeros(ctx: GpuContext, nbytes: int, label: str = "", indirect: bool = False, rec: "Recorder | None" = None):
    """A zero-filled storage buffer of nbytes (rounded up to 4; wgpu zero-initialises buffers).
    With rec (a Recorder between passes), a buffer of the same size and usage that nothing holds any
    more is taken from the context's BufferPool and cleared in rec first, instead of a new one."""
    import wgpu
    usage = _usage() | (wgpu.BufferUsage.INDIRECT if indirect else 0)
    size = max(4, -(-int(nbytes) // 4) * 4)
    if rec is None or rec.in_pass:
        return ctx.device.create_buffer(size=size, usage=usage, label=label)
    buf = ctx.pool.take(size, usage)
    if buf is not None:
        rec.encoder.clear_buffer(buf)
        return buf
    return ctx.pool.keep(ctx.device.create_buffer(size=size, usage=usage, label=label), size, usage)


class BufferPool:
    """The chain's storage buffers, reused frame after frame (runtime.zeros with a recorder): making a
    buffer costs the driver an allocation and wgpu a first-use clear, about 2 ms a frame at 1920x1080
    and 11 ms at 3840x2160 for the chain's 32 buffers on an H100 (the device tool's machine).

    A pooled buffer is free when nothing but the pool refers to it (its Python reference count): a
    GpuTemporalHistory that a SequenceState holds, a trace a deferred read will fetch, a result
    still in use keep theirs. Reusing a free buffer is safe by the queue's order: commands recorded
    later run after every earlier command that read it, and the clear recorded at the reuse comes
    before any later use. `trim()` (once a frame) lets go of free buffers not taken since the last
    trim, so a change of frame size does not keep the old size's buffers."""

    def __init__(self):
        self.free: dict = {}   # (size, usage) -> [buffer, ...]
        self.taken: set = set()  # ids of buffers taken or made since the last trim
        probe = [object()]
        self._idle_refs = self._refs(probe, 0)  # what a buffer only the pool holds counts here

    @staticmethod
    def _refs(items: list, i: int) -> int:
        import sys
        return sys.getrefcount(items[i])

    def take(self, size: int, usage: int):
        items = self.free.get((size, usage), [])
        for i in range(len(items)):
            if self._refs(items, i) <= self._idle_refs:
                self.taken.add(id(items[i]))
                return items[i]
        return None

    def keep(self, buf, size: int, usage: int):
        self.free.setdefault((size, usage), []).append(buf)
        self.taken.add(id(buf))
        return buf

    def trim(self) -> None:
        for key, items in list(self.free.items()):
            kept = [items[i] for i in range(len(items))
                    if id(items[i]) in self.taken or self._refs(items, i) > self._idle_refs]
            if kept:
                self.free[key] = kept
            else:
                del self.free[key]
        self.taken = set()


def read(ctx: GpuContext, buf, dtype, shape, offset: int = 0) -> np.ndarray:
    """The first prod(shape) elements of dtype of buf (from byte offset), as a new array."""
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if n == 0:
        return np.zeros(shape, dtype)
    raw = ctx.device.queue.read_buffer(buf, buffer_offset=offset, size=-(-n // 4) * 4)
    return np.frombuffer(raw, np.uint8)[:n].view(dtype).reshape(shape).copy()


def read_many(ctx: GpuContext, items) -> list:
    """Several buffers read back through one staging copy and one map: items are (buffer, dtype,
    shape); returns the arrays in order (each read_buffer waits for the queue and maps once)."""
    sizes = [int(np.prod(shape)) * np.dtype(dtype).itemsize for _, dtype, shape in items]
    padded = [-(-n // 4) * 4 for n in sizes]
    total = sum(padded)
    if total == 0:
        return [np.zeros(shape, dtype) for _, dtype, shape in items]
    staging = zeros(ctx, total, "readback")
    enc = ctx.device.create_command_encoder()
    off = 0
    for (buf, _, _), n in zip(items, padded):
        if n:
            enc.copy_buffer_to_buffer(buf, 0, staging, off, n)
        off += n
    ctx.device.queue.submit([enc.finish()])
    raw = np.frombuffer(ctx.device.queue.read_buffer(staging), np.uint8)
    out, off = [], 0
    for (_, dtype, shape), n, pn in zip(items, sizes, padded):
        out.append(raw[off:off + n].view(dtype).reshape(shape).copy())
        off += pn
    return out


class Deferred:
    """An attribute read back from the GPU the first time something reads it (readback sized to
    what is needed: run_frame's report needs counts, the debug layers two float16 planes, a test
    may want every array). The owner (a DeferredFields) reads a group's buffers in one batch; the
    values are kept, so each crosses at most once. Assigning sets the value."""

    def __init__(self, group: str):
        self.group = group

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        got = obj.__dict__.setdefault("_fetched", {})
        if self.name not in got:
            got.update(obj._fetch_group(obj, self.group))
        return got[self.name]

    def __set__(self, obj, value):
        obj.__dict__.setdefault("_fetched", {})[self.name] = value


class DeferredFields:
    """Base of a GPU pass's result in a CPU result dataclass's shape (mixed in before it), whose
    Deferred attributes come back when first read: fetch(obj, group) -> {name: array}; the other
    fields are given as keywords. fetch None: every field is given (dataclasses.replace builds a
    copy this way)."""

    def __init__(self, fetch=None, **fields):
        self.__dict__["_fetch_group"] = fetch
        for k, v in fields.items():
            setattr(self, k, v)


def pack_half(rec: "Recorder", src, count: int, stage: str):
    """Record float32 -> float16 of the first `count` floats of src (pack_half.wgsl) into stage;
    returns (packed buffer, overflow flag buffer): read the first as (count,) float16 unless the
    flag (one u32) is set."""
    ctx = rec.ctx
    dst = zeros(ctx, 2 * count + 4, "half", rec=rec)
    flag = zeros(ctx, 4, "half overflow", rec=rec)
    par = uniform(ctx, "pack_half.wgsl", {"count": count}, "pack half")
    pipe = pipeline(ctx, "pack_half.wgsl", "pack")
    with rec.stage(stage) as p:
        p.set_pipeline(pipe)
        p.set_bind_group(0, bind(ctx, pipe, p=par, src=src, dst=dst, overflow=flag))
        dispatch_1d(p, -(-int(count) // 2))
    return dst, flag


_FIELD = re.compile(r"(\w+)\s*:\s*(array<\s*vec4<(f32|u32|i32)>\s*,\s*(\d+)\s*>|vec4<(f32|u32|i32)>|f32|u32|i32)")
_FIELDS: dict = {}
_NUMPY = {"f32": np.float32, "u32": np.uint32, "i32": np.int32}


def struct_fields(shader: str, struct: str = "Params") -> list[tuple[str, str, int, int]]:
    """The fields of `struct` in SHADER_DIR/shader as (name, scalar type, rows of vec4 or 0 for a
    scalar, byte offset), laid out by WGSL's uniform rules (a vec4 or an array of vec4 on 16
    bytes, a scalar on 4); comments stripped. Cached."""
    key = (shader, struct)
    if key not in _FIELDS:
        text = re.sub(r"//[^\n]*", "", (SHADER_DIR / shader).read_text())
        m = re.search(r"struct\s+%s\s*\{(.*?)\}" % struct, text, re.S)
        if m is None:
            raise ValueError(f"{shader} has no struct {struct}")
        out, off = [], 0
        for name, full, a_type, a_rows, v_type in _FIELD.findall(m.group(1)):
            if a_type or v_type:
                off = -(-off // 16) * 16
                rows = int(a_rows) if a_type else 1
                out.append((name, a_type or v_type, rows, off))
                off += 16 * rows
            else:
                out.append((name, full, 0, off))
                off += 4
        _FIELDS[key] = out
    return _FIELDS[key]


def uniform(ctx: GpuContext, shader: str, values: dict, label: str = "", struct: str = "Params"):
    """A uniform buffer of the shader's `struct` filled by field name (struct_fields): a scalar
    field takes a number (f32, u32 or i32 as the shader declares it), a vec4 row up to 4 numbers
    (zero-padded), an array of vec4 up to its rows of up to 4 (None: zeros). Every field must be
    given and no other name: a renamed or added field fails here, not as a silently shifted block."""
    import wgpu
    fields = struct_fields(shader, struct)
    names = {f[0] for f in fields}
    missing, extra = names - set(values), set(values) - names
    if missing or extra:
        raise ValueError(f"{shader} {struct}: missing {sorted(missing)}, unknown {sorted(extra)}")
    size = -(-max(off + (16 * rows if rows else 4) for _, _, rows, off in fields) // 16) * 16
    words = np.zeros(size // 4, np.uint32)
    for name, kind, rows, off in fields:
        v = values[name]
        dt = _NUMPY[kind]
        if rows:
            r = np.zeros((rows, 4)) if v is None else np.asarray(v)
            r = r.reshape(1, -1) if r.ndim < 2 else r
            if r.shape[0] > rows or r.shape[1] > 4:
                raise ValueError(f"{shader} {struct}.{name}: shape {r.shape} does not fit {rows} rows of vec4")
            block = np.zeros((rows, 4), dt)
            block[:r.shape[0], :r.shape[1]] = r
            words[off // 4:off // 4 + 4 * rows] = block.view(np.uint32).ravel()
        else:
            words[off // 4] = np.array([v if dt is np.float32 else int(v)], dt).view(np.uint32)[0]
    # a block with the same contents is shared: nothing writes a uniform buffer after it is made
    key = (shader, struct, words.tobytes())
    cache = ctx.uniforms
    if key in cache:
        cache[key] = cache.pop(key)  # most recently used last
        return cache[key]
    buf = ctx.device.create_buffer_with_data(data=words, usage=wgpu.BufferUsage.UNIFORM, label=label or shader)
    cache[key] = buf
    while len(cache) > UNIFORMS_KEPT:
        cache.pop(next(iter(cache)))
    return buf


UNIFORMS_KEPT = 64  # parameter blocks kept for reuse (a frame makes about ten)


class Recorder:
    """One command buffer: each `stage(name)` is one compute pass (timestamps around it where the
    device has them), `copy` a buffer copy between them; `submit()` runs it and waits, or with
    block=False leaves the wait to whatever maps a buffer the work writes (transfer.Readback);
    `times_ms()` then gives each stage's GPU time (timestamps) or None per stage (no timestamps:
    the caller times the submit). `timestamp_item()` resolves the timestamps into a buffer to be
    read with the frame's other results (times_ms(values) takes them)."""

    MAX_STAGES = 16

    def __init__(self, ctx: GpuContext, timing: bool = True):
        self.ctx = ctx
        self.encoder = ctx.device.create_command_encoder()
        self.names: list[str] = []
        self.timing = bool(timing and ctx.timestamps)
        self._query = None
        self._resolved = None
        self.wall_ms = 0.0
        self.in_pass = False  # a compute pass is open: no clear can be recorded (zeros)
        if self.timing:
            self._query = ctx.device.create_query_set(type="timestamp", count=2 * self.MAX_STAGES)

    @contextmanager
    def stage(self, name: str):
        kw = {}
        if self.timing and len(self.names) < self.MAX_STAGES:
            i = len(self.names)
            kw["timestamp_writes"] = {"query_set": self._query, "beginning_of_pass_write_index": 2 * i,
                                      "end_of_pass_write_index": 2 * i + 1}
        self.names.append(name)
        p = self.encoder.begin_compute_pass(**kw)
        self.in_pass = True
        try:
            yield p
        finally:
            p.end()
            self.in_pass = False

    def copy(self, src, dst, nbytes: int, src_offset: int = 0, dst_offset: int = 0):
        self.encoder.copy_buffer_to_buffer(src, src_offset, dst, dst_offset, -(-int(nbytes) // 4) * 4)

    def timestamp_item(self):
        """(buffer, np.uint64, (stages, 2)) holding the stages' timestamps once the work ran, or
        None without timestamps; resolved now, so record nothing timed after it."""
        n = min(len(self.names), self.MAX_STAGES)
        if not self.timing or not n:
            return None
        if self._resolved is None:
            import wgpu
            self._resolved = self.ctx.device.create_buffer(
                size=16 * n, usage=wgpu.BufferUsage.QUERY_RESOLVE | wgpu.BufferUsage.COPY_SRC)
            self.encoder.resolve_query_set(self._query, 0, 2 * n, self._resolved, 0)
        return self._resolved, np.uint64, (n, 2)

    def submit(self, block: bool = True):
        self.timestamp_item()
        t0 = time.perf_counter()
        self.ctx.device.queue.submit([self.encoder.finish()])
        if block:
            wait(self.ctx)
        self.wall_ms = (time.perf_counter() - t0) * 1e3

    def times_ms(self, values: Optional[np.ndarray] = None) -> dict:
        """Stage name -> GPU milliseconds (timestamps: `values` as read with timestamp_item, else
        read now), or None per stage without them."""
        if not self.timing or self._resolved is None:
            return {k: None for k in self.names}
        n = min(len(self.names), self.MAX_STAGES)
        ts = (read(self.ctx, self._resolved, np.uint64, (n, 2)) if values is None else values).astype(np.float64)
        out = {}
        for i, name in enumerate(self.names[:n]):
            out[name] = out.get(name, 0.0) + max(0.0, ts[i, 1] - ts[i, 0]) * 1e-6
        return out


def wait(ctx: GpuContext) -> None:
    """Block until the queue's work is done: a 4-byte read is mapped only after it (wgpu 0.32's
    on_submitted_work_done_sync fails on wgpu-native's callback signature)."""
    key = "runtime.fence"
    if key not in ctx.pipelines:
        ctx.pipelines[key] = zeros(ctx, 4, "fence")
    ctx.device.queue.read_buffer(ctx.pipelines[key], size=4)


MAX_GROUPS_X = 32768  # workgroups along x of a 1-D pass (the per-dimension limit is 65535)


def dispatch_1d(p, n: int) -> None:
    """Dispatch a 1-D pass of n invocations in workgroups of 64, as (x, y) workgroups when n needs
    more than MAX_GROUPS_X along x; the shader's index is id.y * num_workgroups.x * 64 + id.x."""
    g = max(1, -(-int(n) // 64))
    gx = min(g, MAX_GROUPS_X)
    p.dispatch_workgroups(gx, -(-g // gx))


def groups(n: int, size: int) -> int:
    return max(1, -(-int(n) // int(size)))
