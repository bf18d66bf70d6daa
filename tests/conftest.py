"""Test-session set-up: backend=auto (the default setting) resolves to the Numba chain in this
process, so the CPU tests compare CPU results on machines with a GPU too; tests/gpu asks for the
GPU backend by name."""
import core.gpu.device

core.gpu.device.AUTO_LOOKS_FOR_GPU = False
