"""GPU backend: the SSSR passes as WGSL compute shaders driven through wgpu (Vulkan, D3D12, Metal).

One shader module per pass beside a small driver with the CPU pass's inputs and outputs
(docs/gpu.md has the pass-by-pass description and which CPU behaviour each shader mirrors):
device.py picks the adapter, runtime.py wraps wgpu, chain.py runs a frame. Nothing here is a Numba
kernel, so core/kernel_cache.py leaves this folder out of the kernel-cache hash.
"""
