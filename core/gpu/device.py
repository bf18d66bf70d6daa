"""GPU adapter and device selection through wgpu (Vulkan, D3D12, Metal).

`select_backend(choice, allow_cpu_adapter)` turns the `backend` setting into what runs:
- "cpu": the Numba chain, always;
- "gpu": a wgpu device, or an SSSRConfigError saying why there is none;
- "auto": a real GPU adapter (discrete, integrated or virtual) when wgpu finds one, else the Numba
  chain with one line saying why. A CPU adapter (Mesa's lavapipe, a software rasteriser, slower
  than Numba here) counts only with `allow_cpu_adapter` (the tests and CI use it).

`GpuContext` holds the device and what the shaders may use: subgroup operations (wave ops) where
the adapter has the `subgroup` feature, timestamp queries where it has `timestamp-query`.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from typing import Optional

from ..errors import SSSRConfigError

BACKENDS = ("auto", "cpu", "gpu")
# False: backend=auto resolves to the Numba chain without looking for an adapter (tests/conftest.py
# sets it, so the CPU tests compare CPU results on machines with a GPU too; tests/gpu asks for it).
AUTO_LOOKS_FOR_GPU = True


@dataclass
class GpuContext:
    device: object                # wgpu.GPUDevice
    adapter_name: str             # e.g. "NVIDIA H100 80GB HBM3 (Vulkan, DiscreteGPU)"
    adapter_type: str             # DiscreteGPU, IntegratedGPU, VirtualGPU, CPU, Unknown
    subgroups: bool               # the `subgroup` feature is enabled: the shaders may use wave ops
    timestamps: bool              # timestamp queries are enabled
    features: tuple = ()
    pipelines: dict = field(default_factory=dict)  # (shader file, entry, defines) -> pipeline
    pool: object = None           # runtime.BufferPool: the chain's buffers, reused frame after frame
    uniforms: dict = field(default_factory=dict)  # runtime.uniform's blocks by contents, least recent first
    bind_groups: object = None    # runtime.BindGroupCache

    def __post_init__(self):
        from .runtime import BindGroupCache, BufferPool
        if self.pool is None:
            self.pool = BufferPool()
        if self.bind_groups is None:
            self.bind_groups = BindGroupCache()

    def describe(self) -> dict:
        return {"adapter": self.adapter_name, "adapter_type": self.adapter_type,
                "subgroups": self.subgroups, "timestamp_queries": self.timestamps}


@dataclass(frozen=True)
class BackendChoice:
    name: str                     # "cpu" or "gpu": what runs
    reason: str                   # one line: why this backend
    context: Optional[GpuContext] = None


def _wgpu():
    """The wgpu module, or None with the reason (package missing or no native library)."""
    try:
        import wgpu  # noqa: F401
        return wgpu, ""
    except Exception as e:  # ImportError, or the bundled library failing to load
        return None, f"the wgpu package cannot be loaded ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"


def _adapter_type(info) -> str:
    return str(info.get("adapter_type", "Unknown") or "Unknown")


@functools.lru_cache(maxsize=4)
def _open(allow_cpu: bool, want_subgroups: bool) -> tuple[Optional[GpuContext], str]:
    """The best adapter's device (high-performance preference; a CPU adapter only if allowed)."""
    wgpu, why = _wgpu()
    if wgpu is None:
        return None, why
    os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")  # Mesa's Vulkan loader warns without it (harmless)
    try:
        adapters = wgpu.gpu.enumerate_adapters_sync()
    except Exception as e:
        return None, f"wgpu found no Vulkan, D3D12 or Metal driver ({type(e).__name__})"
    rank = {"DiscreteGPU": 0, "IntegratedGPU": 1, "VirtualGPU": 2, "Unknown": 3, "CPU": 4}
    backend_rank = {"Vulkan": 0, "D3D12": 0, "Metal": 0}
    usable = [a for a in adapters if backend_rank.get(str(a.info.get("backend_type")), 1) == 0]
    usable.sort(key=lambda a: rank.get(_adapter_type(a.info), 3))
    found = ", ".join(f"{a.info.get('device')} ({_adapter_type(a.info)})" for a in usable) or "none"
    chosen = None
    for a in usable:
        if _adapter_type(a.info) != "CPU" or allow_cpu:
            chosen = a
            break
    if chosen is None:
        if usable:
            return None, (f"wgpu found only a CPU adapter ({found}), slower than the Numba chain; "
                          "set gpu_allow_cpu_adapter=true to use it anyway")
        return None, "wgpu found no Vulkan, D3D12 or Metal adapter (install or update the GPU driver)"
    feats = set(chosen.features)
    need = [f for f in ("timestamp-query",) if f in feats]
    if want_subgroups and "subgroup" in feats:
        need.append("subgroup")
    try:
        lim = chosen.limits  # the largest buffers the adapter allows (4K frames), 16 buffers a shader
        want = {"max-storage-buffers-per-shader-stage": min(16, lim["max-storage-buffers-per-shader-stage"]),
                "max-storage-buffer-binding-size": lim["max-storage-buffer-binding-size"],
                "max-buffer-size": lim["max-buffer-size"]}
        dev = chosen.request_device_sync(required_features=need, required_limits=want)
    except Exception as e:
        return None, f"the adapter {chosen.info.get('device')} refused a device ({type(e).__name__}: {e})"
    info = chosen.info
    name = f"{info.get('device')} ({info.get('backend_type')}, {_adapter_type(info)})"
    return GpuContext(dev, name, _adapter_type(info), "subgroup" in need, "timestamp-query" in need,
                      tuple(sorted(feats))), ""


def open_device(allow_cpu_adapter: bool = True, subgroups: bool = True) -> GpuContext:
    """A device for the tests and tools (a CPU adapter allowed by default); SSSRConfigError if none."""
    ctx, why = _open(bool(allow_cpu_adapter), bool(subgroups))
    if ctx is None:
        raise SSSRConfigError(f"no GPU backend: {why}.")
    return ctx


def gpu_unavailable_reason(allow_cpu_adapter: bool = True) -> str:
    """'' when a device opens, else why not (for test skips)."""
    return _open(bool(allow_cpu_adapter), True)[1]


def select_backend(choice: str, allow_cpu_adapter: bool = False, subgroups: bool = True) -> BackendChoice:
    """What `backend` = choice runs (module doc)."""
    if choice not in BACKENDS:
        raise SSSRConfigError(f"backend must be one of {', '.join(BACKENDS)}, got '{choice}'.")
    if choice == "cpu":
        return BackendChoice("cpu", "backend=cpu: the Numba chain")
    if choice == "auto" and not AUTO_LOOKS_FOR_GPU:
        return BackendChoice("cpu", "backend=auto: the Numba chain (this process does not look for a GPU)")
    ctx, why = _open(bool(allow_cpu_adapter), bool(subgroups))
    if ctx is not None:
        return BackendChoice("gpu", f"backend={choice}: GPU adapter {ctx.adapter_name}", ctx)
    if choice == "gpu":
        raise SSSRConfigError(f"backend=gpu but {why}; use backend=auto or backend=cpu.")
    return BackendChoice("cpu", f"backend=auto: the Numba chain, because {why}")
