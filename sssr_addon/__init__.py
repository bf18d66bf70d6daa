"""Blender SSSR: FidelityFX-style stochastic screen-space reflections for Cycles renders.

The add-on is thin: ``properties`` (settings on the scene), ``panels`` (Render properties),
``operators`` (render the passes, run the core, show the result), ``compositor`` (the SSSR node
group). The work itself is in ``scene`` (bpy: plan the passes, render them) and the core
(NumPy/Numba, no bpy), reached through ``core_bridge``; ``job`` runs the two for a frame range and
``batch`` is the command line.
"""
from . import operators, panels, properties

_modules = (properties, operators, panels)


def register():
    for module in _modules:
        module.register()


def unregister():
    for module in reversed(_modules):
        module.unregister()
