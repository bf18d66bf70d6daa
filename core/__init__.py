"""Blender SSSR core: FidelityFX-style stochastic screen-space reflections and reflection denoiser
in NumPy/Numba. Never imports bpy. Entry points: `core.pipeline` (run frames), `python -m core`."""
__version__ = "0.1.0"


from . import kernel_cache

kernel_cache.configure()  # before any kernel module is imported: Numba fixes a kernel's cache folder then
