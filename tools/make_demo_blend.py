"""Generate demo.blend: the scene that exercises the whole SSSR pipeline (`make demo` renders it).

    .venv/bin/python tools/make_demo_blend.py [OUTPUT.blend]     (default: demo.blend at the repo root)

Everything is built from code (mesh data through bmesh, no operators, no random numbers, no packed
images), so rerunning reproduces the same scene; see REPRODUCIBILITY below for the bytes.

Scene (frames 1..12, Cycles, 320x180, 16 samples):
- Floor, 14 x 14 m: dark grey tiles; Principled roughness from a texture, 0 at the left edge rising to
  0.6 at the right (Generated X through Map Range), halved on alternate 1 m checker tiles, so the
  roughness varies both smoothly and across sharp edges (textured, not per-object).
- Mirror: a standing 2.4 x 3 m panel, metallic 1, roughness 0, turned to reflect the objects.
- Rough metal: a gold sphere, metallic 1, roughness 0.35.
- Things to reflect: red and green diffuse cubes, an orange emissive panel, a blue diffuse ball that
  moves on its own (x from -2.5 to 1.0 over the 12 frames).
- World: flat sky colour (Background node, strength 1), visible above the horizon in the top of frame.
- One point lamp (its highlight stays Cycles').
- The camera dollies 1.6 m sideways and 0.6 m in while panning 6 degrees over frames 1..12
  (linear keys).

REPRODUCIBILITY: the scene content is identical on every run (checked: object matrices on all 12
frames, mesh vertices, material nodes, inputs and links, render settings dump to the same hash).
The .blend bytes are NOT identical between runs: Blender 5.0 writes each block's old memory address
as its identifier (and zstd-compresses the file), and the bpy module offers no deterministic-write
switch; no test compares demo.blend bytes.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import bpy
import bmesh  # only importable once bpy is loaded

ROOT = Path(__file__).resolve().parents[1]
FRAME_START, FRAME_END = 1, 12


def principled(name, color, roughness, metallic=0.0, specular=0.5):
    mat = bpy.data.materials.new(name)
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Metallic"].default_value = metallic
    bsdf.inputs["Specular IOR Level"].default_value = specular
    return mat


def diffuse(name, color):
    """Matte: Principled with no specular lobe, so the planner sees it as non-reflective."""
    return principled(name, color, roughness=1.0, specular=0.0)


def emission(name, color, strength):
    mat = bpy.data.materials.new(name)
    tree = mat.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    node = tree.nodes.new("ShaderNodeEmission")
    node.inputs["Color"].default_value = (*color, 1.0)
    node.inputs["Strength"].default_value = strength
    tree.links.new(node.outputs["Emission"], tree.nodes["Material Output"].inputs["Surface"])
    return mat


def floor_material():
    """Roughness = map_range(Generated X, 0..1 -> 0..0.6) x (1 or 0.5 on alternate checker tiles)."""
    mat = principled("Floor", (0.05, 0.05, 0.05), 0.3)
    tree = mat.node_tree
    nodes, links = tree.nodes, tree.links
    bsdf = nodes["Principled BSDF"]
    coords = nodes.new("ShaderNodeTexCoord")
    split = nodes.new("ShaderNodeSeparateXYZ")
    ramp = nodes.new("ShaderNodeMapRange")
    ramp.inputs["To Min"].default_value = 0.0
    ramp.inputs["To Max"].default_value = 0.6
    checker = nodes.new("ShaderNodeTexChecker")
    checker.inputs["Scale"].default_value = 14.0  # 1 m tiles on the 14 m floor (Generated 0..1)
    checker.inputs["Color1"].default_value = (1.0, 1.0, 1.0, 1.0)
    checker.inputs["Color2"].default_value = (0.5, 0.5, 0.5, 1.0)
    multiply = nodes.new("ShaderNodeMath")
    multiply.operation = "MULTIPLY"
    links.new(coords.outputs["Generated"], split.inputs["Vector"])
    links.new(split.outputs["X"], ramp.inputs["Value"])
    links.new(coords.outputs["Generated"], checker.inputs["Vector"])
    links.new(ramp.outputs["Result"], multiply.inputs[0])
    links.new(checker.outputs["Fac"], multiply.inputs[1])
    links.new(multiply.outputs["Value"], bsdf.inputs["Roughness"])
    # Tiles: dark grey with slightly lighter alternate tiles (same checker, colour output).
    tiles = nodes.new("ShaderNodeTexChecker")
    tiles.inputs["Scale"].default_value = 14.0
    tiles.inputs["Color1"].default_value = (0.06, 0.06, 0.065, 1.0)
    tiles.inputs["Color2"].default_value = (0.12, 0.12, 0.12, 1.0)
    links.new(coords.outputs["Generated"], tiles.inputs["Vector"])
    links.new(tiles.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def mesh_object(name, build, location, rotation_deg=(0.0, 0.0, 0.0), material=None, smooth=False):
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    build(bm)
    bm.to_mesh(mesh)
    bm.free()
    if smooth:
        for poly in mesh.polygons:
            poly.use_smooth = True
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    obj.rotation_euler = tuple(math.radians(a) for a in rotation_deg)
    if material is not None:
        mesh.materials.append(material)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def grid(size_x, size_y):
    def build(bm):
        bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=0.5)
        bmesh.ops.scale(bm, vec=(size_x, size_y, 1.0), verts=bm.verts)
    return build


def cube(size):
    return lambda bm: bmesh.ops.create_cube(bm, size=size)


def sphere(radius):
    return lambda bm: bmesh.ops.create_uvsphere(bm, u_segments=48, v_segments=24, radius=radius)


def linear_keys(obj, path, keys):
    for frame, value in keys:
        setattr(obj, path, value)
        obj.keyframe_insert(path, frame=frame)
    action = obj.animation_data.action
    for layer in action.layers:  # 5.0 layered actions
        for strip in layer.strips:
            for bag in strip.channelbags:
                for fcurve in bag.fcurves:
                    for key in fcurve.keyframe_points:
                        key.interpolation = "LINEAR"


def build_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.name = "SSSR Demo"
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 16
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.seed = 0
    scene.cycles.max_bounces = 4
    # Fewer fireflies at 16 samples (the lamp's caustics off the low-roughness floor).
    scene.cycles.caustics_reflective = False
    scene.cycles.caustics_refractive = False
    scene.cycles.blur_glossy = 1.0
    scene.cycles.sample_clamp_indirect = 10.0
    scene.render.resolution_x, scene.render.resolution_y = 320, 180
    scene.render.resolution_percentage = 100
    scene.frame_start, scene.frame_end = FRAME_START, FRAME_END
    scene.frame_current = FRAME_START
    scene.render.fps = 24

    world = bpy.data.worlds.new("Sky")
    background = world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = (0.30, 0.45, 0.75, 1.0)
    background.inputs["Strength"].default_value = 1.0
    scene.world = world

    mesh_object("Floor", grid(14.0, 14.0), (0.0, 0.0, 0.0), material=floor_material())
    # Turned to face the objects (normal (0.82, -0.57, 0)): it reflects what is on screen.
    mesh_object("Mirror", grid(2.4, 3.0), (-2.4, 2.4, 1.5), (90.0, 0.0, 55.0),
                material=principled("Mirror", (0.95, 0.95, 0.95), 0.0, metallic=1.0))
    mesh_object("RoughMetal", sphere(0.7), (1.6, 1.4, 0.7), smooth=True,
                material=principled("Rough gold", (1.0, 0.72, 0.32), 0.35, metallic=1.0))
    mesh_object("RedCube", cube(1.0), (-0.4, 3.6, 0.5), (0.0, 0.0, 25.0),
                material=diffuse("Red", (0.8, 0.08, 0.05)))
    mesh_object("GreenCube", cube(0.8), (3.2, 3.4, 0.4), (0.0, 0.0, -15.0),
                material=diffuse("Green", (0.1, 0.7, 0.15)))
    mesh_object("Glow", grid(1.6, 0.9), (0.6, 4.6, 1.4), (90.0, 0.0, 0.0),
                material=emission("Glow", (1.0, 0.45, 0.1), 6.0))
    ball = mesh_object("MovingBall", sphere(0.35), (-2.5, 0.6, 0.35), smooth=True,
                       material=diffuse("Blue", (0.1, 0.2, 0.85)))
    linear_keys(ball, "location", [(FRAME_START, (-2.5, 0.6, 0.35)), (FRAME_END, (1.0, 0.2, 0.35))])

    lamp_data = bpy.data.lights.new("Lamp", "POINT")
    lamp_data.energy = 600.0
    lamp_data.shadow_soft_size = 0.3
    lamp = bpy.data.objects.new("Lamp", lamp_data)
    lamp.location = (2.5, -1.0, 4.0)
    scene.collection.objects.link(lamp)

    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = 30.0
    cam_data.clip_start, cam_data.clip_end = 0.1, 100.0
    camera = bpy.data.objects.new("Camera", cam_data)
    scene.collection.objects.link(camera)
    scene.camera = camera
    # Looking along +Y, 12 degrees down: the horizon (and the sky above the back row) sits in the top
    # of the frame, the floor fills the rest.
    linear_keys(camera, "location", [(FRAME_START, (-0.8, -6.0, 1.8)), (FRAME_END, (0.8, -5.4, 1.8))])
    linear_keys(camera, "rotation_euler",
                [(FRAME_START, (math.radians(78.0), 0.0, math.radians(3.0))),
                 (FRAME_END, (math.radians(78.0), 0.0, math.radians(-3.0)))])
    scene.frame_set(FRAME_START)
    return scene


def main(argv):
    out = Path(argv[0]) if argv else ROOT / "demo.blend"
    build_scene()
    out.unlink(missing_ok=True)  # else Blender keeps the old file as OUTPUT.blend1
    # compress: a small file to commit; relative paths: nothing machine-specific inside.
    bpy.ops.wm.save_as_mainfile(filepath=str(out), compress=True, relative_remap=True, copy=True)
    print(f"wrote {out} ({out.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main(sys.argv[1:])
