"""Does anything move in the frame range: the test that decides whether the Vector pass is needed.

plan.inspect_scene steps through every frame of the range (scene.frame_set, frame restored after)
and compares each with the first, within ``MATRIX_TOLERANCE``: the camera's world matrix and
projection (``camera_state``) and every rendered object's evaluated world matrix
(``matrix_values``). A shape that can change while the object stays put counts as moving
(``deform_reason``: animated object data or shape keys, or a modifier in ``DEFORMING_MODIFIERS``);
that test is conservative, it does not check that the shape really changes.
"""
from __future__ import annotations

# Modifiers whose result can change over time without the object moving.
DEFORMING_MODIFIERS = {"ARMATURE", "CLOTH", "SOFT_BODY", "FLUID", "DYNAMIC_PAINT", "OCEAN", "WAVE",
                       "PARTICLE_SYSTEM", "NODES", "MESH_CACHE", "MESH_SEQUENCE_CACHE", "EXPLODE",
                       "HOOK", "LATTICE", "CURVE", "SURFACE_DEFORM", "MESH_DEFORM"}
MATRIX_TOLERANCE = 1e-6


def camera_state(scene, camera, depsgraph):
    """Everything about the camera that changes its image: world matrix and projection."""
    cam_eval = camera.evaluated_get(depsgraph)
    projection = cam_eval.calc_matrix_camera(depsgraph, x=scene.render.resolution_x,
                                             y=scene.render.resolution_y)
    return [v for row in cam_eval.matrix_world for v in row] + [v for row in projection for v in row]


def matrix_values(obj, depsgraph):
    return [v for row in obj.evaluated_get(depsgraph).matrix_world for v in row]


def differs(a, b):
    return any(abs(x - y) > MATRIX_TOLERANCE for x, y in zip(a, b))


def deform_reason(obj) -> str | None:
    """Why an object's shape may change over time (conservative: animation or time-driven modifiers)."""
    data = obj.data
    if data is not None and getattr(data, "animation_data", None) and data.animation_data.action:
        return "object data is animated"
    keys = getattr(data, "shape_keys", None)
    if keys is not None and keys.animation_data and (keys.animation_data.action
                                                      or keys.animation_data.drivers):
        return "animated shape keys"
    for mod in getattr(obj, "modifiers", ()):
        if mod.show_render and mod.type in DEFORMING_MODIFIERS:
            return f"{mod.type.lower()} modifier '{mod.name}'"
    return None
