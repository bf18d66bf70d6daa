"""The world as SSSR sees it: its colour (the environment fallback) and how much sky the camera sees.

* ``world_color(world)`` is the Background colour x strength of the active world output: what a
  reflection ray that leaves the screen falls back to (header ``sssrWorldColor``) when the world is
  flat; any other world is captured (below) and its colour is only the header's summary.
* ``capture_world(scene, frame, path, ...)`` renders the world alone as an equirect EXR (a Cycles
  panoramic equirectangular camera at the scene camera's position in a temporary scene that holds
  no object, so every object is hidden and nothing of the user's scene changes); ``capture_for_frame``
  decides whether a frame needs one (a flat world, one Background colour, stays a colour), writes
  it once per job for a static world or per frame for an animated one, and names it in the frame's
  sidecar ``frame_NNNN.world.json`` (core/io/frame.py reads it; ``python -m core info`` shows it).
  Equirect convention: core/passes/environment.py (row 0 = +Z, u = 0.5 looks along +X).
* ``sky_fraction`` casts 16 x 9 camera rays against the scene and returns the share that misses all
  geometry; plan.inspect_scene samples it at the first, middle and last frame and reports the
  largest (0 with film_transparent or a world invisible to the camera).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

from .errors import RenderSetupError
from .nodes import active_output, linked_from, shader_nodes

# The capture: equirect size, Cycles samples (a world-only render: anti-aliasing only)
CAPTURE_RESOLUTION = (1024, 512)
CAPTURE_SAMPLES = 16
STATIC_MAP = "world.exr"
# A Cycles panoramic camera with this rotation renders Cycles' Environment Texture convention
# (tests/addon/test_world_capture.py checks it against a world coloured by direction)
_CAPTURE_ROTATION = (math.pi / 2, 0.0, -math.pi / 2)


def world_color(world) -> tuple[float, float, float]:
    """Background colour x strength of the world's active output; (0, 0, 0) without a world."""
    if world is None or world.node_tree is None:
        return (0.0, 0.0, 0.0)
    output = active_output(world.node_tree, "ShaderNodeOutputWorld")
    if output is None:
        return (0.0, 0.0, 0.0)
    for node, _ in shader_nodes(world.node_tree, output.inputs["Surface"]):
        if node.bl_idname == "ShaderNodeBackground":
            colour = node.inputs["Color"].default_value
            strength = node.inputs["Strength"].default_value
            return tuple(float(colour[i]) * float(strength) for i in range(3))
    return (0.0, 0.0, 0.0)


def _camera_rays(scene, camera, nx=16, ny=9):
    """World-space (origin, direction) rays through an nx x ny grid of the camera frame."""
    from mathutils import Vector
    cam = camera.data
    frame = cam.view_frame(scene=scene)  # 4 corners in camera space
    xs = [v.x for v in frame]
    ys = [v.y for v in frame]
    z = frame[0].z
    mw = camera.matrix_world
    rays = []
    for j in range(ny):
        for i in range(nx):
            x = min(xs) + (i + 0.5) / nx * (max(xs) - min(xs))
            y = min(ys) + (j + 0.5) / ny * (max(ys) - min(ys))
            if cam.type == "ORTHO":
                origin = mw @ Vector((x, y, 0.0))
                direction = mw.to_3x3() @ Vector((0.0, 0.0, -1.0))
            else:
                origin = mw.translation.copy()
                direction = mw.to_3x3() @ Vector((x, y, z))
            rays.append((origin, direction.normalized()))
    return rays


def sky_fraction(scene, camera, depsgraph) -> float:
    rays = _camera_rays(scene, camera)
    misses = 0
    for origin, direction in rays:
        hit = scene.ray_cast(depsgraph, origin, direction, distance=camera.data.clip_end)[0]
        misses += not hit
    return misses / len(rays)


# ---- the world as an image -----------------------------------------------------------------
def world_is_flat(world) -> bool:
    """True when the world is one colour in every direction: its active output's Surface is a
    single Background with nothing linked into Color or Strength (or there is no world)."""
    if world is None or world.node_tree is None:
        return True
    output = active_output(world.node_tree, "ShaderNodeOutputWorld")
    if output is None:
        return True
    shaders = shader_nodes(world.node_tree, output.inputs["Surface"])
    if not shaders:
        return linked_from(output.inputs["Surface"]) is None
    if len(shaders) != 1 or shaders[0][0].bl_idname != "ShaderNodeBackground" or shaders[0][1]:
        return False
    node = shaders[0][0]
    through_mix = linked_from(output.inputs["Surface"])[0] != node  # bpy wrappers: compare, never "is"
    return not through_mix and all(linked_from(node.inputs[n]) is None for n in ("Color", "Strength"))


def world_is_animated(world) -> bool:
    """True when the world or its node tree has an action or drivers (it may differ per frame)."""
    for owner in (world, getattr(world, "node_tree", None)):
        ad = getattr(owner, "animation_data", None) if owner is not None else None
        if ad is not None and (ad.action is not None or len(ad.drivers) > 0):
            return True
    return False


def capture_world(scene, frame, path, resolution=CAPTURE_RESOLUTION, samples=CAPTURE_SAMPLES) -> float:
    """Render scene's world at `frame` into the equirect EXR `path` (float RGB, linear); returns
    seconds. Only temporary datablocks are made (and removed again): the user's scene, its render
    settings and its world are not touched."""
    import bpy
    from ..core_bridge import core_module
    t0 = time.perf_counter()
    width, height = (int(v) for v in resolution)
    if width < 2 or height < 1:
        raise RenderSetupError(f"World capture resolution {width}x{height} is too small (at least 2x1).")
    cam_data = bpy.data.cameras.new(".sssr_world_capture")
    cam = bpy.data.objects.new(".sssr_world_capture", cam_data)
    cap = bpy.data.scenes.new(".sssr_world_capture")
    path = Path(path)
    # an animated world takes its values from the scene being evaluated: the user's scene goes to
    # the frame for the capture and back (as the pass render does)
    original_frame, original_sub = scene.frame_current, scene.frame_subframe
    try:
        scene.frame_set(int(frame))
        cam_data.type = "PANO"
        cam_data.panorama_type = "EQUIRECTANGULAR"
        cam.rotation_euler = _CAPTURE_ROTATION
        if scene.camera is not None:
            cam.location = scene.camera.matrix_world.translation
        cap.collection.objects.link(cam)
        cap.camera = cam
        cap.world = scene.world
        cap.frame_start, cap.frame_end = scene.frame_start, scene.frame_end
        cap.frame_set(int(frame))
        _capture_settings(scene, cap, width, height, samples)
        with core_module("io.files").atomic_output(path, suffix=".tmp.exr") as tmp:
            from .still import render_still
            render_still(cap, tmp, f"the world capture of frame {frame}")
    finally:
        scene.frame_set(original_frame, subframe=original_sub)
        bpy.data.scenes.remove(cap)
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)
    return time.perf_counter() - t0


def _capture_settings(scene, cap, width, height, samples):
    r = cap.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
    r.film_transparent = False
    r.use_compositing = False
    r.use_sequencer = False
    r.use_stamp = False
    r.use_border = False
    r.use_motion_blur = False
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    r.image_settings.color_mode = "RGB"
    r.image_settings.exr_codec = "ZIP"
    c = cap.cycles
    c.device = scene.cycles.device if scene.render.engine == "CYCLES" else "CPU"  # the user's choice of device
    c.samples = int(samples)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    cap.view_settings.view_transform = "Standard"
    cap.view_settings.look = "None"
    cap.view_settings.exposure = 0.0
    cap.view_settings.gamma = 1.0


def capture_for_frame(scene, frame, passes_dir, done: set, resolution=CAPTURE_RESOLUTION,
                      samples=CAPTURE_SAMPLES, log=None):
    """Capture the world for pass frame `frame` if it needs one and name it in the frame's sidecar
    (passes_dir/frame_NNNN.world.json); a flat world removes a stale sidecar. `done` holds the
    map names this job has written (a static world is captured once per job). Returns the sidecar
    content or None (flat world)."""
    from ..core_bridge import core_module
    passes_dir = Path(passes_dir)
    sidecar = passes_dir / f"frame_{int(frame):04d}.world.json"
    world = scene.world
    if world_is_flat(world):
        sidecar.unlink(missing_ok=True)
        return None
    animated = world_is_animated(world)
    name = f"world_{int(frame):04d}.exr" if animated else STATIC_MAP
    seconds = 0.0
    if name not in done or not (passes_dir / name).is_file():
        seconds = capture_world(scene, frame, passes_dir / name, resolution, samples)
        done.add(name)
        if log is not None:
            log(f"captured the world ({'frame %d' % frame if animated else 'static'}) as {name} "
                f"({resolution[0]}x{resolution[1]}) in {seconds:.1f} s")
    content = {"map": name, "resolution": [int(resolution[0]), int(resolution[1])], "animated": animated,
               "frame": int(frame), "world": world.name}
    core_module("io.files").write_json(sidecar, content)
    return content
