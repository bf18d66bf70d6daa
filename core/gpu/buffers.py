"""The GPU backend's buffer types, the twin of core/buffers.py: what a pass leaves on the GPU for
the next (docs/gpu.md, Layout). Each holds wgpu buffers in the CPU pass's layout, so the parity tests
compare them directly, and says how it comes back to the CPU where it can (`numpy()`, or the pass's
`to_cpu`). One module, imported by every driver, so no driver imports another for a type:
- GpuPyramid: the depth pyramid, core/passes/depth_pyramid.py's stacked buffer;
- GpuClassification: the flags (a byte a pixel), alpha, tiles, ray list and indirect dispatch size;
  `upload_classification` makes one of a CPU Classification;
- GpuTrace: the intersect's radiance, ray length, confidence, hit pixels and ray ends;
- GpuImage: an image a denoiser stage hands to the next;
- GpuTemporalHistory and GpuVariance: the temporal history (24 B/px, the CPU's codes) and its
  variance plane where the next frame's classification reads it;
- GpuEnvironment: a captured world map's prefiltered levels; GpuRoughFill: the composite's rough
  fill looked up from them."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..denoiser.history import TemporalHistory
from ..passes import environment
from .constants import COPY_D, COPY_H, COPY_V, GLOSSY, MIRROR, NEEDS_DEN, NEEDS_RAY
from .device import GpuContext
from .runtime import Recorder, bind, dispatch_1d, pipeline, read_many, struct_fields, uniform, upload, zeros

# flag bits of a pixel's byte (classify.wgsl; defined in constants.py, which the shaders read too)
FLAG_BITS = (  # in bit order: the k-th entry is bit k
    ("glossy", GLOSSY), ("mirror", MIRROR), ("needs_ray", NEEDS_RAY), ("needs_denoiser", NEEDS_DEN),
    ("copy_h", COPY_H), ("copy_v", COPY_V), ("copy_d", COPY_D))
MAX_GROUPS_X = 32768  # runtime.MAX_GROUPS_X: the intersect's indirect dispatch along x


def _reader(ctx, reader):
    return reader or (lambda items: read_many(ctx, items))


@dataclass
class GpuPyramid:
    """The pyramid as it stays on the GPU, with the CPU pass's layout (DepthPyramid's fields)."""
    buffer: object        # flat float32 storage buffer, mips stacked (DepthPyramid.data)
    offsets: np.ndarray   # (levels,) int64
    widths: np.ndarray
    heights: np.ndarray
    orthographic: bool
    sky_zm: float
    sky_test_zm: float
    row_stride: int
    stack_rows: int
    size: int             # floats in the buffer

    @property
    def levels(self) -> int:
        return int(self.offsets.shape[0])


@dataclass
class GpuClassification:
    flags: object      # u32 words, 4 pixels a word (a byte each), flag_words words a row
    alpha: object      # (H, W) float32
    tiles: object      # (TH, TW) u32: a glossy pixel in the tile
    rays: object       # (H W,) u32 (row << 16) | col, the first `count` used
    counters: object   # u32 [rays, variance rays, 0, 0]
    args: object       # u32 [x, y, z, rays]: the intersect's indirect dispatch
    height: int
    width: int
    flag_words: int
    spq: int


def upload_indirect(ctx: GpuContext, args: np.ndarray):
    import wgpu
    return ctx.device.create_buffer_with_data(data=args, usage=wgpu.BufferUsage.STORAGE | wgpu.BufferUsage.INDIRECT
                                              | wgpu.BufferUsage.COPY_SRC | wgpu.BufferUsage.COPY_DST)


def upload_classification(ctx: GpuContext, cls, h: int, w: int) -> GpuClassification:
    """A CPU Classification as the GPU pass leaves it (flags packed, ray list in its order)."""
    words = -(-w // 4)
    f = np.zeros((h, 4 * words), np.uint8)
    for name, bit in FLAG_BITS:
        f[:, :w] |= np.where(getattr(cls, name), np.uint8(bit), np.uint8(0))
    rl = np.asarray(cls.ray_list, np.int64)
    n = int(rl.shape[0])
    g = max(1, -(-n // 64))
    gx = min(g, MAX_GROUPS_X)
    return GpuClassification(
        upload(ctx, f.view(np.uint32), "flags"), upload(ctx, np.ascontiguousarray(cls.alpha, np.float32), "alpha"),
        upload(ctx, cls.tile_needs_denoiser.astype(np.uint32), "tiles"),
        upload(ctx, ((rl[:, 0] << 16) | rl[:, 1]).astype(np.uint32), "rays"),
        upload(ctx, np.array([n, cls.variance_rays, 0, 0], np.uint32), "counters"),
        upload_indirect(ctx, np.array([gx, -(-g // gx), 1, n], np.uint32)), h, w, words,
        int(cls.stats.get("samples_per_quad", 1)))


@dataclass
class GpuTrace:
    rad: object     # (H, W, 3) float32
    length: object  # (H, W) float32
    conf: object    # (H, W) float32
    hit: object     # (H, W, 2) float32 (col, row) where conf > 0
    ray: object     # (N, 4) float32 raw traversal end px, py, zm and the iteration count
    stats: object   # (STATS,) u32: intersect.wgsl's out_stats (the report's counters)
    height: int
    width: int


class GpuImage:
    """An (H, W, 3) or (H, W) float32 image left on the GPU by a pass (the trace's radiance and ray
    length, spatial, temporal, blur) for the next GpuPasses stage. `numpy()` reads it back through
    `reader` (the chain's: it submits the work recorded so far first; default read_many)."""

    def __init__(self, ctx, buffer, shape, reader=None):
        self.ctx, self.buffer, self.shape, self.reader = ctx, buffer, tuple(shape), reader

    def numpy(self) -> np.ndarray:
        return _reader(self.ctx, self.reader)([(self.buffer, np.float32, self.shape)])[0]


@dataclass
class GpuVariance:
    """The temporal variance of a GpuTemporalHistory (the high halves of its geo words), where
    classify.wgsl reads it (VAR_PACKED). numpy() -> (H, W) float16, 2 B/px read back; `codes` (set
    where the chain recorded encode_codes into the frame's command buffer and read them with the
    layers) is returned instead of reading again."""
    ctx: GpuContext
    geo: object
    height: int
    width: int
    reader: object = None  # reader(items) -> arrays (chain.py counts the bytes); default read_many
    codes: object = None   # the float16 codes already read back

    shape = property(lambda self: (self.height, self.width))
    dtype = np.dtype(np.float16)

    def encode_codes(self, rec: Recorder):
        """Record temporal.wgsl variance_codes (two float16 codes a word) into rec; returns the
        buffer of the (H, W) float16 codes."""
        ctx, h, w = self.ctx, self.height, self.width
        n = h * w
        codes = zeros(ctx, 2 * n + 2, "variance codes", rec=rec)
        names = [f[0] for f in struct_fields("temporal.wgsl")]  # only the size is read here
        par = uniform(ctx, "temporal.wgsl", {**dict.fromkeys(names, 0), "width": w, "height": h}, "variance codes")
        pipe = pipeline(ctx, "temporal.wgsl", "variance_codes", {"CODES": 1})
        with rec.stage("variance_codes") as p:
            p.set_pipeline(pipe)
            p.set_bind_group(0, bind(ctx, pipe, p=par, geo_in=self.geo, codes=codes))
            dispatch_1d(p, -(-n // 2))
        return codes

    def numpy(self) -> np.ndarray:
        if self.codes is None:
            rec = Recorder(self.ctx, timing=False)
            buf = self.encode_codes(rec)
            rec.submit()
            bits, = _reader(self.ctx, self.reader)([(buf, np.uint16, (self.height, self.width))])
            self.codes = bits.view(np.float16)
            self.codes.setflags(write=False)
        return self.codes


@dataclass
class GpuTemporalHistory:
    """A TemporalHistory on the GPU, 24 B/px: radiance (H, W, 3) float32; geo (H, W, 2) u32:
    [packed normal and roughness (history.pack_nr), bfloat16 depth | float16 variance << 16]; ns
    (H, W) u32: float16 noise | samples x 64 << 16, the layout the spatial guide and the blur read.
    Never written after the pass that made it (ping-pong, as the CPU's)."""
    ctx: GpuContext
    rad: object
    geo: object
    ns: object
    height: int
    width: int
    camera: object
    frame_number: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def nbytes(self) -> int:
        return 24 * self.height * self.width

    def variance(self, reader=None) -> GpuVariance:
        return GpuVariance(self.ctx, self.geo, self.height, self.width, reader)

    def numpy(self, reader=None) -> TemporalHistory:
        """Read back as a TemporalHistory (arrays read-only, as the CPU pass returns them)."""
        h, w = self.shape
        rad, geo, ns = _reader(self.ctx, reader)([(self.rad, np.float32, (h, w, 3)), (self.geo, np.uint32, (h, w, 2)),
                                                 (self.ns, np.uint32, (h, w))])
        arrays = (rad, np.ascontiguousarray(geo[..., 0]), (geo[..., 1] & 0xFFFF).astype(np.uint16),
                  (ns >> 16).astype(np.uint16), (geo[..., 1] >> 16).astype(np.uint16).view(np.float16),
                  (ns & 0xFFFF).astype(np.uint16).view(np.float16))
        for a in arrays:
            a.setflags(write=False)
        return TemporalHistory(*arrays, self.camera, int(self.frame_number))

    @classmethod
    def from_cpu(cls, ctx: GpuContext, history: TemporalHistory, upload_=None) -> "GpuTemporalHistory":
        """history's arrays uploaded (24 B/px). upload_(array, label) -> buffer (default runtime.upload)."""
        up = upload_ or (lambda a, label: upload(ctx, a, label))
        h, w = history.shape
        geo = np.empty((h, w, 2), np.uint32)
        geo[..., 0] = history.normal_roughness
        geo[..., 1] = history.depth.astype(np.uint32) | (history.variance.view(np.uint16).astype(np.uint32) << 16)
        ns = history.noise.view(np.uint16).astype(np.uint32) | (history.sample_count.astype(np.uint32) << 16)
        return cls(ctx, up(np.ascontiguousarray(history.radiance, np.float32), "history radiance"),
                   up(geo, "history geo"), up(ns, "history noise and samples"), h, w, history.camera,
                   int(history.frame_number))


def history_on_gpu(ctx: GpuContext, history, upload_=None):
    """history as a GpuTemporalHistory (uploaded when it is a CPU one); None stays None."""
    if history is None or isinstance(history, GpuTemporalHistory):
        return history
    return GpuTemporalHistory.from_cpu(ctx, history, upload_)


def on_cpu(obj):
    """A GPU history or variance read back for the CPU passes; anything else as it is."""
    return obj.numpy() if isinstance(obj, (GpuTemporalHistory, GpuVariance)) else obj


MAX_ENV_LEVELS = 8  # prefiltered levels of a captured map the parameter blocks hold (environment.LEVELS: 6)


class GpuEnvironment:
    """A captured map's prefiltered levels on the device (environment.pack's layout): the texels as
    one float32 storage buffer, the level table and pole values for the parameter block."""

    def __init__(self, ctx, env: environment.EnvironmentMap):
        if env.offs.shape[0] > MAX_ENV_LEVELS:
            raise ValueError(f"{env.offs.shape[0]} environment levels; the GPU intersect holds {MAX_ENV_LEVELS}")
        self.buffer = upload(ctx, np.ascontiguousarray(env.data, np.float32), "environment levels")
        self.nbytes = int(env.data.nbytes)
        self.levels = int(env.offs.shape[0])
        self.table = np.zeros((MAX_ENV_LEVELS, 4), np.uint32)
        self.table[:self.levels, 0] = env.offs
        self.table[:self.levels, 1] = env.widths
        self.table[:self.levels, 2] = env.heights
        self.poles = np.zeros((2 * MAX_ENV_LEVELS, 4), np.float32)
        self.poles[:2 * self.levels, :3] = np.asarray(env.poles, np.float32).reshape(-1, 3)


class GpuRoughFill:
    """The rough reflective pixels' share of a captured world map (environment.py mirror_fill: the
    prefiltered map along each pixel's mirror direction at its roughness), to be looked up by
    composite.py encode_composite on the GPU (composite.wgsl WORLD_MAP) from genv, the map's levels
    on the device (GpuEnvironment); `env` is the EnvironmentMap it stands for (its scale and clamp).
    encode_composite sets `buffer`; numpy() then reads the fill back ((H, W, 3) float32, 12 B/px),
    for the CPU's light denoiser."""

    def __init__(self, ctx: GpuContext, genv, env, camera, reader=None):
        self.ctx, self.genv, self.env, self.camera, self.reader = ctx, genv, env, camera, reader
        self.shape = (camera.height, camera.width, 3)
        self.buffer = None

    def numpy(self) -> np.ndarray:
        if self.buffer is None:
            raise RuntimeError("the rough fill is written by the composite: encode it first")
        return _reader(self.ctx, self.reader)([(self.buffer, np.float32, self.shape)])[0]
