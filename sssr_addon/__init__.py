"""Blender SSSR: FidelityFX-style stochastic screen-space reflections for Cycles renders.

The add-on is thin: ``properties`` (settings on the scene), ``panels`` (Render properties),
``operators`` (render the passes, run the core, show the result), ``compositor`` (the SSSR node
group). The work itself is in ``scene`` (bpy: plan the passes, render them) and the core
(NumPy/Numba, no bpy), reached through ``core_bridge``; ``job`` runs the two for a frame range and
``batch`` is the command line.
"""
import os

from . import operators, panels, properties

_modules = (properties, operators, panels)


def _kernel_cache_in_user_folder():
    """Installed as an extension: the core's compiled kernels go to the extension's user folder
    (core/kernel_cache.py reads SSSR_KERNEL_CACHE when the core is first imported, which is after
    this); the repository's add-on keeps the command line's cache."""
    if not __package__.startswith("bl_ext.") or os.environ.get("SSSR_KERNEL_CACHE"):
        return
    import bpy
    try:
        os.environ["SSSR_KERNEL_CACHE"] = bpy.utils.extension_path_user(__package__, path="numba", create=True)
    except (ValueError, OSError):
        pass


def register():
    _kernel_cache_in_user_folder()
    for module in _modules:
        module.register()


def unregister():
    for module in reversed(_modules):
        module.unregister()
