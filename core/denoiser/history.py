"""The reflection denoiser's temporal history: what one frame hands the next, and its packing.

24 bytes per pixel: radiance float32 RGB (12); normal and roughness packed in one uint32 (4:
octahedral normal 11 + 11 bits (Cigolle 2014), at most 1.9e-3 rad off, n.n' > 0.999998; roughness
10 bits, +-5e-4); view depth as bfloat16 (2, kernels/float_codecs); the sample count as uint16
fixed point x SAMPLE_SCALE (2); temporal variance and noise estimate as float16 (2 + 2).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..io.camera import Camera
from ..kernels.fast_math import F32_ONE, F32_ZERO, hi, lo
from ..kernels.float_codecs import decode_bf16
from ..kernels.jit import inlined
from .constants import SAMPLE_SCALE

_UNIT11 = np.float32(2.0 / 2047.0)
_UNIT10 = np.float32(1.0 / 1023.0)
_M11 = np.uint32(0x7FF)
_M10 = np.uint32(0x3FF)
_S11 = np.uint32(11)
_S22 = np.uint32(22)


@dataclass(frozen=True)
class TemporalHistory:
    """What the temporal resolve carries from one frame to the next (ping-pong: never mutated)."""
    radiance: np.ndarray          # (H, W, 3) float32 temporal output (pre-blur, as FFX)
    normal_roughness: np.ndarray  # (H, W) uint32: octahedral normal 11+11 bits, roughness 10 bits
    depth: np.ndarray             # (H, W) uint16: view depth as bfloat16 bits (depths() decodes)
    sample_count: np.ndarray      # (H, W) uint16, samples * SAMPLE_SCALE; 0 = no history
    variance: np.ndarray          # (H, W) float16 temporal variance (fed to classification)
    noise: np.ndarray             # (H, W) float16 relative noise variance of the input (step 7)
    camera: Camera
    frame_number: int

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.depth.shape)

    def depths(self) -> np.ndarray:
        return decode_bf16(self.depth)

    def samples(self) -> np.ndarray:
        return self.sample_count.astype(np.float32) / SAMPLE_SCALE

    def normals(self) -> np.ndarray:
        return decode_normal_roughness(self.normal_roughness)[0]

    def roughness_values(self) -> np.ndarray:
        return decode_normal_roughness(self.normal_roughness)[1]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.radiance, self.normal_roughness, self.depth, self.sample_count,
                                      self.variance, self.noise))


def history_usable(history: Optional[TemporalHistory], h: int, w: int) -> Optional[str]:
    """None when the history can be reprojected into an (h, w) frame, else why not."""
    if history is None:
        return "no history (first frame)"
    if history.shape != (h, w) or history.camera.width != w or history.camera.height != h:
        return f"history is {history.shape[1]}x{history.shape[0]}, frame is {w}x{h}"
    return None


@inlined()
def unpack_nr(b):
    """uint32 -> (nx, ny, nz, roughness) in float32 (pack_nr; NumPy twin:
    decode_normal_roughness). The octahedral fold is selected, not branched to, so the
    fetch lanes vectorise."""
    u = np.float32(b & _M11) * _UNIT11 - F32_ONE
    v = np.float32((b >> _S11) & _M11) * _UNIT11 - F32_ONE
    r = np.float32((b >> _S22) & _M10) * _UNIT10
    z = F32_ONE - abs(u) - abs(v)
    fold = z < F32_ZERO
    uu = (F32_ONE - abs(v)) * (F32_ONE if u >= F32_ZERO else -F32_ONE)
    vv = (F32_ONE - abs(u)) * (F32_ONE if v >= F32_ZERO else -F32_ONE)
    u = uu if fold else u
    v = vv if fold else v
    # |(u, v, z)| >= 1/sqrt(3) on the octahedron; relative error ~1e-7, far below the 11-bit steps
    inv = F32_ONE / np.sqrt(u * u + v * v + z * z)
    return u * inv, v * inv, z * inv, r


@inlined()
def pack_nr(nx, ny, nz, r):
    """(normal, roughness) -> uint32: octahedral normal 11 + 11 bits, roughness 10 bits (unpack_nr).
    Branch-free (selects), so the guide pass vectorises; no normal (sky, sanitised) stores +z."""
    l1 = abs(nx) + abs(ny) + abs(nz)
    none = not (l1 > 1e-20)
    il = 1.0 / (1.0 if none else l1)
    u = 0.0 if none else nx * il
    v = 0.0 if none else ny * il
    fold = (nz < 0.0) & (not none)
    uu = (1.0 - abs(v)) * (1.0 if u >= 0.0 else -1.0)
    vv = (1.0 - abs(u)) * (1.0 if v >= 0.0 else -1.0)
    u = uu if fold else u
    v = vv if fold else v
    ui = np.uint32(lo(hi(u * 0.5 + 0.5, 0.0), 1.0) * 2047.0 + 0.5)
    vi = np.uint32(lo(hi(v * 0.5 + 0.5, 0.0), 1.0) * 2047.0 + 0.5)
    ri = np.uint32(lo(hi(r, 0.0), 1.0) * 1023.0 + 0.5)  # NaN roughness: _hi gives 0.0
    return ui | (vi << np.uint32(11)) | (ri << np.uint32(22))


def decode_normal_roughness(packed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(normals (H, W, 3) float32, roughness (H, W) float32) from the packed uint32 history channel
    (the NumPy twin of core/denoiser/temporal.py's unpack_nr)."""
    b = packed.astype(np.uint32)
    u = (b & 0x7FF).astype(np.float64) * (2.0 / 2047.0) - 1.0
    v = ((b >> 11) & 0x7FF).astype(np.float64) * (2.0 / 2047.0) - 1.0
    r = ((b >> 22) & 0x3FF).astype(np.float64) / 1023.0
    z = 1.0 - np.abs(u) - np.abs(v)
    fold = z < 0
    su = np.where(u >= 0, 1.0, -1.0)
    sv = np.where(v >= 0, 1.0, -1.0)
    u2 = np.where(fold, (1.0 - np.abs(v)) * su, u)
    v2 = np.where(fold, (1.0 - np.abs(u)) * sv, v)
    n = np.stack([u2, v2, z], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32), r.astype(np.float32)
