"""Tiny bpy scenes for the export tests (built in code; each starts from an empty factory scene)."""

from __future__ import annotations

import math

import bpy


def reset_scene(width=64, height=36, samples=4, denoise=False):
    """Empty factory scene set up for a tiny Cycles render; returns the scene. Cycles' denoiser is
    off unless `denoise` (the factory default is on): the tests compare raw renders."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = bool(denoise)
    scene.render.resolution_x = width
    scene.render.resolution_y = height
    scene.render.resolution_percentage = 100
    scene.frame_start = scene.frame_end = scene.frame_current = 1
    return scene


def set_world(scene, color=(0.0, 0.0, 0.0), strength=1.0):
    world = bpy.data.worlds.new("World")
    background = world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = (*color, 1.0)
    background.inputs["Strength"].default_value = strength
    scene.world = world
    return world


def add_camera(scene, location, rotation_deg=(0.0, 0.0, 0.0), lens=50.0):
    data = bpy.data.cameras.new("Camera")
    data.lens = lens
    data.sensor_fit = "HORIZONTAL"
    data.sensor_width = 36.0
    camera = bpy.data.objects.new("Camera", data)
    camera.location = location
    camera.rotation_euler = tuple(math.radians(a) for a in rotation_deg)
    scene.collection.objects.link(camera)
    scene.camera = camera
    return camera


def principled(name, color=(0.8, 0.8, 0.8), roughness=0.5, metallic=0.0, specular=0.5):
    mat = bpy.data.materials.new(name)
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Metallic"].default_value = metallic
    bsdf.inputs["Specular IOR Level"].default_value = specular
    return mat


def gradient_roughness(name, color=(0.8, 0.8, 0.8)):
    """Principled whose roughness = the object's Generated X (0 at min x, 1 at max x)."""
    mat = principled(name, color)
    tree = mat.node_tree
    coords = tree.nodes.new("ShaderNodeTexCoord")
    split = tree.nodes.new("ShaderNodeSeparateXYZ")
    tree.links.new(coords.outputs["Generated"], split.inputs[0])
    tree.links.new(split.outputs["X"], tree.nodes["Principled BSDF"].inputs["Roughness"])
    return mat


def diffuse(name, color=(0.8, 0.8, 0.8)):
    mat = bpy.data.materials.new(name)
    tree = mat.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    bsdf = tree.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (*color, 1.0)
    tree.links.new(bsdf.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    return mat


def emission(name, color=(1.0, 1.0, 1.0), strength=1.0):
    mat = bpy.data.materials.new(name)
    tree = mat.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    node = tree.nodes.new("ShaderNodeEmission")
    node.inputs["Color"].default_value = (*color, 1.0)
    node.inputs["Strength"].default_value = strength
    tree.links.new(node.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    return mat


def add_plane(scene, name, size, location=(0.0, 0.0, 0.0), rotation_deg=(0.0, 0.0, 0.0),
              material=None):
    """A size x size plane (normal +Z before rotation), built from raw mesh data (no operators)."""
    h = size / 2.0
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)], [], [(0, 1, 2, 3)])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    obj.rotation_euler = tuple(math.radians(a) for a in rotation_deg)
    if material is not None:
        mesh.materials.append(material)
    scene.collection.objects.link(obj)
    return obj


def add_sphere(scene, name, radius, location, material=None):
    mesh = bpy.data.meshes.new(name)
    import bmesh
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=24, v_segments=12, radius=radius)
    bm.to_mesh(mesh)
    bm.free()
    for poly in mesh.polygons:
        poly.use_smooth = True
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    if material is not None:
        mesh.materials.append(material)
    scene.collection.objects.link(obj)
    return obj


def add_point_light(scene, location, power=200.0):
    data = bpy.data.lights.new("Lamp", "POINT")
    data.energy = power
    lamp = bpy.data.objects.new("Lamp", data)
    lamp.location = location
    scene.collection.objects.link(lamp)
    return lamp


def keyframe_location(obj, frames_locations):
    """Linear keys so the motion between frames is exactly the difference of locations."""
    for frame, location in frames_locations:
        obj.location = location
        obj.keyframe_insert("location", frame=frame)
    for fcurve in _fcurves(obj):
        for key in fcurve.keyframe_points:
            key.interpolation = "LINEAR"


def _fcurves(obj):
    action = obj.animation_data.action
    if hasattr(action, "fcurves"):
        try:
            return list(action.fcurves)
        except Exception:
            pass
    # Blender 5.0 layered actions: layers > strips > channelbags > fcurves.
    curves = []
    for layer in action.layers:
        for strip in layer.strips:
            for bag in strip.channelbags:
                curves.extend(bag.fcurves)
    return curves
