"""What the render shows: the view layer SSSR renders and the objects visible in it.

Planning and scene setup must look at the same objects, so both ask here. ``RENDERABLE_TYPES`` are
the object types with a surface, hence with materials and with motion that shows on screen (lamps
and empties are not among them).
"""
from __future__ import annotations

import bpy

RENDERABLE_TYPES = {"MESH", "CURVE", "SURFACE", "META", "FONT", "CURVES", "POINTCLOUD"}


def render_view_layer(scene) -> "bpy.types.ViewLayer":
    """The view layer SSSR renders: the context's if it belongs to this scene, else the first used."""
    context_layer = getattr(bpy.context, "view_layer", None)
    if context_layer is not None and bpy.context.scene == scene:
        return context_layer
    for layer in scene.view_layers:
        if layer.use:
            return layer
    return scene.view_layers[0]


def rendered_view_layers(scene) -> list:
    """Every view layer the scene's render renders (Use for Rendering on; only the one SSSR would
    render with Render Single Layer on, as Blender does), in the scene's order; at least one."""
    if scene.render.use_single_layer:
        return [render_view_layer(scene)]
    used = [layer for layer in scene.view_layers if layer.use]
    return used or [render_view_layer(scene)]


def rendered_objects(scene, view_layer) -> list:
    """Objects the render will show: not hidden for render, in a non-excluded collection, plus
    members of instanced collections (an estimate of what Cycles sees; sorted by name)."""
    found: dict[str, object] = {}

    def add_object(obj, depth=0):
        if obj.hide_render or obj.name in found:
            return
        found[obj.name] = obj
        if obj.instance_type == "COLLECTION" and obj.instance_collection and depth < 8:
            for inner in obj.instance_collection.all_objects:
                add_object(inner, depth + 1)

    def walk(layer_collection):
        if layer_collection.exclude or layer_collection.collection.hide_render:
            return
        for obj in layer_collection.collection.objects:
            add_object(obj)
        for child in layer_collection.children:
            walk(child)

    walk(view_layer.layer_collection)
    return [found[n] for n in sorted(found)]
