"""Blender SSSR core: FidelityFX-style stochastic screen-space reflections and reflection denoiser
in NumPy/Numba. Never imports bpy. Entry points: `core.pipeline` (run frames), `python -m core`."""
__version__ = "0.1.0"


import os

# The one prange kernel (passes/intersect.py's ray validation) runs on Numba's OpenMP threads, the
# rest on kernels/schedule.py's threads: OpenMP's workers would otherwise spin for a while after
# each parallel region, taking a core from the next stage. Set before OpenMP loads; a value the
# user set wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# The kernel cache is configured by core/kernels/jit.py, which every module with kernels imports
# first: importing the package itself loads no Numba (a command line starts, and can take a
# signal, in milliseconds).
