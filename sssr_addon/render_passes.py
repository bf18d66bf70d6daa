"""Blender side of SSSR: plan a scene's passes and render them to multilayer EXRs.

Used by both the batch command and the add-on operator. It imports bpy (and OpenEXR, lazily, for the
header rewrite) but never `core`: the batch glues the two halves. The contract with the core, the pass
list, header attributes and glossy split, is docs/conventions.md.

Public API
----------
``inspect_scene(scene, frame_start=None, frame_end=None, roughness_threshold=DEFAULT_ROUGHNESS_THRESHOLD)
-> ScenePlan``
    Decide, without rendering, what the scene calls for: which materials can reflect within the
    threshold, whether anything moves in the frame range, whether the world is used/visible, and
    from that the passes to request, each with a reason. ``plan.to_dict()`` is JSON-ready.

``render_frames(scene, frames, out_dir, *, plan=None, roughness_threshold=..., resolution=None,
samples=None, progress=None, cancelled=None) -> list[Path]``
    Render one multilayer EXR per frame (``out_dir/frame_NNNN.exr``) holding exactly
    ``plan.passes``, then add the conventions' header attributes. Every scene setting it touches is
    restored afterwards and the .blend on disk is never written. ``resolution`` is None (the scene's),
    ``(width, height)`` or a percentage (int). ``progress(frame, index, count, seconds)`` is called
    after each frame; ``cancelled()`` is polled between frames and, when true, rendering stops and the
    frames finished so far are returned. Raises ``NothingToReflect`` (a ``RenderSetupError``) when no
    material can reflect: nothing extra is rendered.

``open_blend(path) -> bpy.types.Scene``
    Open a .blend for batch use (it is only read; nothing here saves it) with a one-sentence error
    for a missing or non-.blend file.

``frame_header(scene, depsgraph, frame, width, height, scene_moves) -> dict``
    The EXR header attributes of docs/conventions.md for the camera at the current frame.

``world_color(world) -> (r, g, b)``
    Background colour x strength of the active world output (the environment fallback).

``expected_resolution(scene, resolution=None) -> (width, height)``
    The pixel size render_frames will produce for the same ``resolution`` argument.

Also: ``analyse_material(material, threshold) -> MaterialInfo``, ``rendered_objects(scene, layer)``,
``render_view_layer(scene)``; exceptions ``RenderSetupError`` and its subclass ``NothingToReflect``.

Decisions (documented here because the operator/batch report them)
------------------------------------------------------------------
* A material "may reflect" when a Principled, Glossy (ShaderNodeBsdfAnisotropic), Metallic or Glass
  BSDF reachable from its active output has roughness < threshold (strict, as the core), or a
  *linked* roughness (a texture may reach 0). A Principled BSDF only reflects when Specular IOR Level, Metallic or Coat
  is non-zero or linked (IOR level 0 and metallic 0 is pure diffuse).
* Roughness AOV: fed from the socket that drives the glossiest reflective BSDF's Roughness input
  (linked roughness ranks first, then the lowest value), else that input's value. Materials with no
  reflective BSDF, and objects with no material (Blender's default surface), write 1.0 = "not
  reflective". A BSDF inside a node group cannot be linked from outside: its inner default value is
  used and a warning is added to the plan. A Principled BSDF that only reflects through its clear
  coat (base rougher than the threshold) feeds the AOV from Coat Roughness instead.
* Motion: the camera (world matrix and projection) and every rendered object's evaluated world
  matrix are compared on every frame of the range against the first (scene.frame_set, frame
  restored). Deforming modifiers, animated shape keys or object data count as moving (conservative).
* World visibility: 16 x 9 camera rays are ray-cast at the first, middle and last frame; the plan
  reports the largest share that misses all geometry (0 with film_transparent or a camera-invisible
  world). The world colour is the environment fallback whenever any material can reflect.
* Glossy split (conventions "Who supplies which reflected light"): objects with an emissive material
  and the world are invisible to glossy rays during the render; lamps stay visible.
* Cycles' own denoiser is off during the SSSR render: a denoised Combined would not match the noisy
  Glossy passes the composite subtracts. Motion blur is off when Vector is requested (Cycles needs
  that). Stamp burn-in, border crop, compositing and sequencer are off so the file holds the raw
  passes at the full frame. If the engine is not Cycles it is switched to Cycles for the render and
  switched back; the plan says so.
* Parts Blender writes that are not in the plan (user AOVs, light groups) are dropped when the header
  is rewritten, so each EXR holds exactly the planned passes.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import bpy

# Same default and strict test (r < threshold) as core.config.SSSRConfig.roughness_threshold;
# the batch passes the core's value, this only serves callers that give none.
DEFAULT_ROUGHNESS_THRESHOLD = 0.45
GLOSSY_SPLIT = "emitters-world-glossy-invisible"
ROUGHNESS_AOV = "Roughness"
NOT_REFLECTIVE_ROUGHNESS = 1.0
FALLBACK_MATERIAL_NAME = "SSSR default surface"

# Pass name in the EXR -> view-layer switch that enables it.
PASS_SWITCHES = {
    "Combined": "use_pass_combined",
    "Depth": "use_pass_z",
    "Normal": "use_pass_normal",
    "Glossy Color": "use_pass_glossy_color",
    "Glossy Indirect": "use_pass_glossy_indirect",
    "Glossy Direct": "use_pass_glossy_direct",
    "Vector": "use_pass_vector",
}
SSSR_PASSES = ("Combined", "Depth", "Normal", ROUGHNESS_AOV,
               "Glossy Color", "Glossy Indirect", "Glossy Direct")

GLOSSY_BSDFS = {"ShaderNodeBsdfPrincipled", "ShaderNodeBsdfAnisotropic",
                "ShaderNodeBsdfMetallic", "ShaderNodeBsdfGlass"}
RENDERABLE_TYPES = {"MESH", "CURVE", "SURFACE", "META", "FONT", "CURVES", "POINTCLOUD"}
# Modifiers whose result can change over time without the object moving.
DEFORMING_MODIFIERS = {"ARMATURE", "CLOTH", "SOFT_BODY", "FLUID", "DYNAMIC_PAINT", "OCEAN", "WAVE",
                       "PARTICLE_SYSTEM", "NODES", "MESH_CACHE", "MESH_SEQUENCE_CACHE", "EXPLODE",
                       "HOOK", "LATTICE", "CURVE", "SURFACE_DEFORM", "MESH_DEFORM"}
MATRIX_TOLERANCE = 1e-6


class RenderSetupError(Exception):
    """The scene cannot be rendered for SSSR; the message is one sentence for the user."""


class NothingToReflect(RenderSetupError):
    """No material can reflect within the roughness threshold: SSSR has nothing to do."""


# --------------------------------------------------------------------------------------------------
# Scene inspection
# --------------------------------------------------------------------------------------------------

@dataclass
class MaterialInfo:
    name: str
    reflective: bool
    reasons: list[str]
    emissive: bool
    # Node and input whose value drives the AOV; node None = the 1.0 fallback.
    roughness_node_name: str | None = None
    roughness_socket: str = "Roughness"
    roughness_in_group: bool = False


@dataclass
class ScenePlan:
    frame_start: int
    frame_end: int
    roughness_threshold: float
    needs_sssr: bool
    passes: list[str]
    pass_reasons: dict[str, str]
    materials: dict[str, MaterialInfo]
    objects_without_material: list[str]
    emissive_objects: list[str]
    camera_moves: bool
    moving_objects: list[str]
    deforming_objects: dict[str, str]
    world_color: tuple[float, float, float]
    world_used: bool
    world_reason: str
    world_visible_fraction: float | None
    engine_note: str
    warnings: list[str] = field(default_factory=list)

    @property
    def scene_moves(self) -> bool:
        return self.camera_moves or bool(self.moving_objects) or bool(self.deforming_objects)

    @property
    def glossy_materials(self) -> list[str]:
        return sorted(n for n, m in self.materials.items() if m.reflective)

    def to_dict(self) -> dict:
        return {
            "frame_range": [self.frame_start, self.frame_end],
            "roughness_threshold": self.roughness_threshold,
            "needs_sssr": self.needs_sssr,
            "passes": list(self.passes),
            "pass_reasons": dict(self.pass_reasons),
            "glossy_materials": {n: m.reasons for n, m in sorted(self.materials.items()) if m.reflective},
            "non_glossy_materials": {n: m.reasons for n, m in sorted(self.materials.items())
                                     if not m.reflective},
            "objects_without_material": list(self.objects_without_material),
            "emissive_objects": list(self.emissive_objects),
            "scene_moves": self.scene_moves,
            "camera_moves": self.camera_moves,
            "moving_objects": list(self.moving_objects),
            "deforming_objects": dict(self.deforming_objects),
            "world": {"color": list(self.world_color), "used": self.world_used,
                      "reason": self.world_reason,
                      "visible_to_camera_fraction": self.world_visible_fraction},
            "engine": self.engine_note,
            "glossy_split": GLOSSY_SPLIT,
            "warnings": list(self.warnings),
        }


def render_view_layer(scene) -> "bpy.types.ViewLayer":
    """The view layer SSSR renders: the context's if it belongs to this scene, else the first used."""
    context_layer = getattr(bpy.context, "view_layer", None)
    if context_layer is not None and bpy.context.scene == scene:
        return context_layer
    for layer in scene.view_layers:
        if layer.use:
            return layer
    return scene.view_layers[0]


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


def _linked_from(socket):
    """The (node, socket) feeding `socket` through enabled links, skipping reroutes; None if unlinked."""
    for _ in range(64):
        links = [l for l in socket.links if not l.is_muted and l.is_valid]
        if not links:
            return None
        link = links[0]
        if link.from_node.bl_idname == "NodeReroute":
            socket = link.from_node.inputs[0]
            continue
        return link.from_node, link.from_socket
    return None


def _active_output(tree, output_type):
    outputs = [n for n in tree.nodes if n.bl_idname == output_type and not n.mute]
    for wanted in (("CYCLES",), ("ALL",)):
        for node in outputs:
            if getattr(node, "target", "ALL") in wanted and getattr(node, "is_active_output", True):
                return node
    for node in outputs:
        if getattr(node, "target", "ALL") in ("ALL", "CYCLES"):
            return node
    return None


def _shader_nodes(tree, socket, in_group=False, depth=0):
    """BSDF-like nodes reachable from a shader socket, depth first: [(node, in_group)]."""
    found = []
    feed = _linked_from(socket)
    if feed is None or depth > 32:
        return found
    node, from_socket = feed
    if node.mute:
        return found
    if node.bl_idname in ("ShaderNodeMixShader", "ShaderNodeAddShader"):
        for inp in node.inputs:
            if inp.type == "SHADER":
                found += _shader_nodes(tree, inp, in_group, depth + 1)
    elif node.bl_idname == "ShaderNodeGroup" and node.node_tree is not None:
        group_out = next((n for n in node.node_tree.nodes
                          if n.bl_idname == "NodeGroupOutput" and n.is_active_output), None)
        if group_out is not None:
            for inp in group_out.inputs:
                if inp.type == "SHADER" and inp.identifier == from_socket.identifier:
                    found += _shader_nodes(node.node_tree, inp, True, depth + 1)
    else:
        found.append((node, in_group))
    return found


def _input(node, name):
    return node.inputs.get(name)


def _value_or_linked(node, name):
    """(value, linked) of an input; value is the scalar default (colours: max component)."""
    socket = _input(node, name)
    if socket is None:
        return None, False
    linked = _linked_from(socket) is not None
    value = socket.default_value
    try:
        value = max(float(v) for v in value[:3])
    except TypeError:
        value = float(value)
    return value, linked


def analyse_material(material, roughness_threshold) -> MaterialInfo:
    """Can this material reflect within the threshold, is it emissive, what drives its roughness."""
    tree = material.node_tree
    if tree is None:
        return MaterialInfo(material.name, False, ["no node tree: Blender renders it diffuse"], False)
    output = _active_output(tree, "ShaderNodeOutputMaterial")
    if output is None or output.inputs.get("Surface") is None:
        return MaterialInfo(material.name, False, ["no active material output"], False)
    shaders = _shader_nodes(tree, output.inputs["Surface"])

    reasons: list[str] = []
    candidates = []  # (rank, order, node, in_group, roughness input)
    emissive = False
    for order, (node, in_group) in enumerate(shaders):
        kind = node.bl_idname
        if kind == "ShaderNodeEmission":
            strength, s_linked = _value_or_linked(node, "Strength")
            colour, c_linked = _value_or_linked(node, "Color")
            emissive |= (s_linked or strength > 0) and (c_linked or colour > 0)
            continue
        if kind == "ShaderNodeBsdfPrincipled":
            strength, s_linked = _value_or_linked(node, "Emission Strength")
            colour, c_linked = _value_or_linked(node, "Emission Color")
            emissive |= (s_linked or strength > 0) and (c_linked or colour > 0)
        if kind not in GLOSSY_BSDFS:
            continue
        label = f"{node.name} ({kind.removeprefix('ShaderNode')})"
        roughness, r_linked = _value_or_linked(node, "Roughness")
        if kind == "ShaderNodeBsdfPrincipled":
            specular, sp_linked = _value_or_linked(node, "Specular IOR Level")
            metallic, m_linked = _value_or_linked(node, "Metallic")
            coat, co_linked = _value_or_linked(node, "Coat Weight")
            coat_rough, cr_linked = _value_or_linked(node, "Coat Roughness")
            lobes = []
            if sp_linked or specular > 0:
                lobes.append("specular" + (" (textured)" if sp_linked else f" {specular:.2f}"))
            if m_linked or metallic > 0:
                lobes.append("metallic" + (" (textured)" if m_linked else f" {metallic:.2f}"))
            if not lobes and not (co_linked or coat > 0):
                reasons.append(f"{label}: Specular IOR Level and Metallic are 0, diffuse only")
                continue
            if (co_linked or coat > 0) and (cr_linked or coat_rough < roughness_threshold) \
                    and not (r_linked or roughness < roughness_threshold):
                # The clear coat reflects even where the base is rough: the AOV carries the coat's
                # roughness, the sharp lobe SSSR can trace.
                reasons.append(f"{label}: coat may reflect (coat roughness "
                               f"{'textured' if cr_linked else f'{coat_rough:.2f}'})")
                candidates.append(((0 if cr_linked else 1, coat_rough), order, node, in_group,
                                   "Coat Roughness"))
                continue
            lobe_text = ", ".join(lobes) if lobes else "coat"
        else:
            lobe_text = "glossy lobe"
        if r_linked:
            reasons.append(f"{label}: textured roughness may reach 0 ({lobe_text})")
            candidates.append(((0, 0.0), order, node, in_group, "Roughness"))
        elif roughness < roughness_threshold:
            reasons.append(f"{label}: roughness {roughness:.2f} < threshold "
                           f"{roughness_threshold:.2f} ({lobe_text})")
            candidates.append(((1, roughness), order, node, in_group, "Roughness"))
        else:
            reasons.append(f"{label}: roughness {roughness:.2f} >= threshold {roughness_threshold:.2f}")
    if not shaders:
        reasons.append("nothing connected to the Surface output")
    elif not candidates and not any(n.bl_idname in GLOSSY_BSDFS for n, _ in shaders):
        reasons.append("no Principled/Glossy/Metallic/Glass BSDF: diffuse or emission only")
    info = MaterialInfo(material.name, bool(candidates), reasons, emissive)
    if candidates:
        _, _, node, in_group, socket = min(candidates, key=lambda c: (c[0], c[1]))
        info.roughness_node_name = node.name
        info.roughness_in_group = in_group
        info.roughness_socket = socket
    if emissive:
        info.reasons.append("emissive: made invisible to glossy rays (SSSR reflects it from screen)")
    return info


def world_color(world) -> tuple[float, float, float]:
    """Background colour x strength of the world's active output; (0, 0, 0) without a world."""
    if world is None or world.node_tree is None:
        return (0.0, 0.0, 0.0)
    output = _active_output(world.node_tree, "ShaderNodeOutputWorld")
    if output is None:
        return (0.0, 0.0, 0.0)
    for node, _ in _shader_nodes(world.node_tree, output.inputs["Surface"]):
        if node.bl_idname == "ShaderNodeBackground":
            colour = node.inputs["Color"].default_value
            strength = node.inputs["Strength"].default_value
            return tuple(float(colour[i]) * float(strength) for i in range(3))
    return (0.0, 0.0, 0.0)


def _world_color_textured(world) -> bool:
    if world is None or world.node_tree is None:
        return False
    output = _active_output(world.node_tree, "ShaderNodeOutputWorld")
    if output is None:
        return False
    return any(n.bl_idname == "ShaderNodeBackground" and _linked_from(n.inputs["Color"]) is not None
               for n, _ in _shader_nodes(world.node_tree, output.inputs["Surface"]))


def _camera_state(scene, camera, depsgraph):
    """Everything about the camera that changes its image: world matrix and projection."""
    cam_eval = camera.evaluated_get(depsgraph)
    projection = cam_eval.calc_matrix_camera(depsgraph, x=scene.render.resolution_x,
                                             y=scene.render.resolution_y)
    return [v for row in cam_eval.matrix_world for v in row] + [v for row in projection for v in row]


def _matrix_values(obj, depsgraph):
    return [v for row in obj.evaluated_get(depsgraph).matrix_world for v in row]


def _differs(a, b):
    return any(abs(x - y) > MATRIX_TOLERANCE for x, y in zip(a, b))


def _deform_reason(obj) -> str | None:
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


def _sky_fraction(scene, camera, depsgraph) -> float:
    rays = _camera_rays(scene, camera)
    misses = 0
    for origin, direction in rays:
        hit = scene.ray_cast(depsgraph, origin, direction, distance=camera.data.clip_end)[0]
        misses += not hit
    return misses / len(rays)


def inspect_scene(scene, frame_start=None, frame_end=None,
                  roughness_threshold=DEFAULT_ROUGHNESS_THRESHOLD) -> ScenePlan:
    """Plan what to render for SSSR (issue 8 part 1). Steps through the frames (restored after)."""
    frame_start = scene.frame_start if frame_start is None else int(frame_start)
    frame_end = scene.frame_end if frame_end is None else int(frame_end)
    if frame_end < frame_start:
        raise RenderSetupError(f"Frame range {frame_start}..{frame_end} is empty.")
    camera = scene.camera
    if camera is None:
        raise RenderSetupError(f"Scene '{scene.name}' has no active camera: set one "
                               "(Scene properties > Camera) and try again.")
    if camera.type != "CAMERA":
        raise RenderSetupError(f"The active camera '{camera.name}' is not a camera object.")
    if camera.data.type == "PANO":
        raise RenderSetupError("SSSR needs a perspective or orthographic camera; "
                               f"'{camera.name}' is panoramic.")
    view_layer = render_view_layer(scene)
    objects = rendered_objects(scene, view_layer)
    warnings: list[str] = []

    materials: dict[str, MaterialInfo] = {}
    without_material: list[str] = []
    emissive_objects: list[str] = []
    for obj in objects:
        if obj.type not in RENDERABLE_TYPES:
            continue
        slots = [s.material for s in obj.material_slots]
        if not slots or any(m is None for m in slots):
            without_material.append(obj.name)
        emissive = False
        for mat in slots:
            if mat is None:
                continue
            if mat.name not in materials:
                materials[mat.name] = analyse_material(mat, roughness_threshold)
                if materials[mat.name].roughness_in_group:
                    warnings.append(f"Material '{mat.name}': its glossy BSDF is inside a node group, "
                                    "the Roughness AOV uses the BSDF's own roughness value.")
                if mat.node_tree is None:
                    warnings.append(f"Material '{mat.name}' has no node tree; its pixels get "
                                    "no Roughness AOV.")
            emissive |= materials[mat.name].emissive
        if emissive:
            emissive_objects.append(obj.name)
    glossy = sorted(n for n, m in materials.items() if m.reflective)

    # Motion: compare every frame with the first (evaluated matrices, camera projection).
    original_frame, original_sub = scene.frame_current, scene.frame_subframe
    movers = [o for o in objects if o.type in RENDERABLE_TYPES]  # lamps moving need no Vector
    camera_moves = False
    moving: set[str] = set()
    sky_samples: list[float] = []
    sample_frames = {frame_start, (frame_start + frame_end) // 2, frame_end}
    try:
        first_cam = first = None
        for frame in range(frame_start, frame_end + 1):
            scene.frame_set(frame)
            depsgraph = view_layer.depsgraph
            cam_state = _camera_state(scene, camera, depsgraph)
            states = {o.name: _matrix_values(o, depsgraph) for o in movers}
            if first is None:
                first_cam, first = cam_state, states
            else:
                camera_moves |= _differs(cam_state, first_cam)
                moving.update(n for n, s in states.items() if _differs(s, first[n]))
            if frame in sample_frames:
                sky_samples.append(_sky_fraction(scene, camera.evaluated_get(depsgraph), depsgraph))
    finally:
        scene.frame_set(original_frame, subframe=original_sub)
    deforming = {o.name: r for o in objects if o.type in RENDERABLE_TYPES
                 for r in [_deform_reason(o)] if r}

    # World: the environment fallback whenever anything can reflect.
    world = scene.world
    colour = world_color(world)
    if world is None:
        visible = 0.0
    elif scene.render.film_transparent or not world.cycles_visibility.camera:
        visible = 0.0
    else:
        visible = max(sky_samples) if sky_samples else None
    if not glossy:
        world_used, world_reason = False, "no glossy material, so no reflection can miss into the sky"
    elif world is None:
        world_used, world_reason = True, "no world: reflections that miss fall back to black"
    else:
        world_used = True
        world_reason = (f"glossy materials exist: rays that leave the screen fall back to the world "
                        f"colour; camera sees the sky in ~{100 * (visible or 0):.0f}% of sample rays")
        if _world_color_textured(world):
            warnings.append("The world Background colour is textured; the environment fallback uses "
                            "its unlinked colour value as an approximation.")

    engine = scene.render.engine
    engine_note = ("Cycles" if engine == "CYCLES" else
                   f"engine is {engine}: switched to Cycles for the SSSR render, then back")

    moves = camera_moves or bool(moving) or bool(deforming)
    if not glossy:
        passes = []
        pass_reasons = {"(none)": "no material can reflect within roughness threshold "
                                  f"{roughness_threshold:.2f}: SSSR has nothing to do, nothing is rendered"}
    else:
        passes = list(SSSR_PASSES)
        pass_reasons = {
            "Combined": "the radiance SSSR reflects, and the base of the composite",
            "Depth": "ray marching against the depth buffer",
            "Normal": "reflection directions",
            ROUGHNESS_AOV: "which pixels reflect and their GGX lobe (value AOV)",
            "Glossy Color": "weights the reflection in the composite",
            "Glossy Indirect": "the part of Cycles' reflection that SSSR replaces",
            "Glossy Direct": "lamp highlights, kept from Cycles",
        }
        if moves:
            what = (["camera"] if camera_moves else []) + sorted(moving) + sorted(deforming)
            passes.append("Vector")
            pass_reasons["Vector"] = "temporal reprojection: moves in frame range: " + ", ".join(what)
        else:
            pass_reasons["Vector"] = "not requested: nothing moves in the frame range"
    return ScenePlan(frame_start, frame_end, float(roughness_threshold), bool(glossy), passes,
                     pass_reasons, materials, without_material, emissive_objects, camera_moves,
                     sorted(moving), deforming, colour, world_used, world_reason, visible,
                     engine_note, warnings)


# --------------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------------

class SceneRestorer:
    """Records every change made to the scene and undoes them in reverse order."""

    def __init__(self):
        self._undo: list[Callable[[], None]] = []

    def set(self, owner, attr, value):
        old = getattr(owner, attr)
        if old == value:
            return
        setattr(owner, attr, value)
        self._undo.append(lambda: setattr(owner, attr, old))

    def on_restore(self, undo: Callable[[], None]):
        self._undo.append(undo)

    def restore(self):
        errors = []
        while self._undo:
            try:
                self._undo.pop()()
            except Exception as exc:  # keep restoring the rest
                errors.append(exc)
        if errors:
            raise RenderSetupError(f"Could not restore {len(errors)} scene setting(s): {errors[0]}")


def open_blend(path) -> "bpy.types.Scene":
    """Open a .blend for batch rendering; it is only read (this module never saves)."""
    path = Path(path)
    if not path.is_file():
        raise RenderSetupError(f"{path}: no such .blend file.")
    with open(path, "rb") as fh:
        magic = fh.read(7)
    # Plain, zstd (Blender >= 3.0) or gzip (older) compressed .blend.
    if not (magic.startswith(b"BLENDER") or magic.startswith(b"\x28\xb5\x2f\xfd")
            or magic.startswith(b"\x1f\x8b")):
        raise RenderSetupError(f"{path} is not a .blend file.")
    try:
        result = bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    except RuntimeError as exc:
        reason = str(exc).strip().splitlines()[-1].split("failed: ", 1)[-1]
        raise RenderSetupError(f"{path} could not be opened by Blender ({reason}).") from None
    if "FINISHED" not in result:
        raise RenderSetupError(f"{path} could not be opened by Blender.")
    return bpy.context.scene


def _matrix_rows(matrix):
    return [[float(matrix[r][c]) for c in range(4)] for r in range(4)]


def frame_header(scene, depsgraph, frame, width, height, scene_moves) -> dict:
    """Header attributes of docs/conventions.md for the camera as evaluated in `depsgraph`.

    Matrices are Imath row-vector form (transpose of Blender's column form), float32 4x4, which the
    OpenEXR binding writes as M44f."""
    import numpy as np
    camera = scene.camera.evaluated_get(depsgraph)
    view = camera.matrix_world.inverted()
    projection = camera.calc_matrix_camera(depsgraph, x=width, y=height,
                                           scale_x=scene.render.pixel_aspect_x,
                                           scale_y=scene.render.pixel_aspect_y)
    world_to_camera = np.array(_matrix_rows(view), dtype=np.float64)
    world_to_ndc = np.array(_matrix_rows(projection), dtype=np.float64) @ world_to_camera
    return {
        "worldToCamera": np.ascontiguousarray(world_to_camera.T, dtype=np.float32),
        "worldToNDC": np.ascontiguousarray(world_to_ndc.T, dtype=np.float32),
        "sssrClipRange": (float(camera.data.clip_start), float(camera.data.clip_end)),
        "sssrFrame": int(frame),
        "sssrResolution": (int(width), int(height)),
        "sssrWorldColor": tuple(float(c) for c in world_color(scene.world)),
        "sssrGlossySplit": GLOSSY_SPLIT,
        "sssrCameraType": str(camera.data.type),
        "sssrSceneMoves": int(bool(scene_moves)),
    }


def _pass_of_part(part_name, layer_name):
    prefix = layer_name + "."
    return part_name[len(prefix):] if part_name.startswith(prefix) else part_name


def _rewrite_exr(blender_path: Path, final_path: Path, header: dict, keep_passes, layer_name):
    """Add header attributes, drop unplanned parts, publish atomically (temp name + os.replace)."""
    try:
        import OpenEXR
    except ImportError:
        raise RenderSetupError("The OpenEXR Python module is missing; the extension must bundle it "
                               "(blender_manifest.toml 'wheels').") from None
    tmp_path = final_path.with_name(f".{final_path.stem}.header.tmp.exr")
    try:
        with OpenEXR.File(str(blender_path), separate_channels=True) as exr:
            parts = [p for p in exr.parts if _pass_of_part(p.name(), layer_name) in keep_passes]
            found = {_pass_of_part(p.name(), layer_name) for p in parts}
            missing = [p for p in keep_passes if p not in found]
            if missing:
                raise RenderSetupError(f"Blender's EXR {blender_path.name} lacks pass(es) "
                                       f"{', '.join(missing)}.")
            for part in parts:
                part.header.update(header)
            OpenEXR.File(parts).write(str(tmp_path))
        os.replace(tmp_path, final_path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _set_resolution(stash, render, resolution):
    if resolution is None:
        return
    if isinstance(resolution, (int, float)) and not isinstance(resolution, bool):
        percent = int(round(resolution))
        if not 1 <= percent <= 10000:
            raise RenderSetupError(f"Resolution percentage {resolution} is outside 1..10000.")
        stash.set(render, "resolution_percentage", percent)
        return
    width, height = (int(v) for v in resolution)
    if width < 4 or height < 4:
        raise RenderSetupError(f"Resolution {width}x{height} is too small (at least 4x4).")
    stash.set(render, "resolution_x", width)
    stash.set(render, "resolution_y", height)
    stash.set(render, "resolution_percentage", 100)


def set_float_exr_output(stash, settings):
    """Multilayer EXR, float32, lossless; restored by `stash` (also used by the study's renders)."""
    old = (settings.media_type, settings.file_format, settings.color_depth, settings.exr_codec)

    def undo():
        # media_type first: a file_format outside the current media type is rejected.
        settings.media_type = old[0]
        settings.file_format = old[1]
        settings.color_depth = old[2]
        if settings.file_format in ("OPEN_EXR", "OPEN_EXR_MULTILAYER"):
            settings.exr_codec = old[3]

    stash.on_restore(undo)
    settings.media_type = "MULTI_LAYER_IMAGE"
    settings.file_format = "OPEN_EXR_MULTILAYER"
    settings.color_depth = "32"  # float32 data passes
    settings.exr_codec = "ZIP"  # lossless; a lossy codec would corrupt depth and normals


def _fallback_material(stash):
    """Diffuse grey like Blender's default surface, writing Roughness = 1 (not reflective)."""
    mat = bpy.data.materials.new(FALLBACK_MATERIAL_NAME)
    stash.on_restore(lambda: bpy.data.materials.remove(mat))
    tree = mat.node_tree
    bsdf = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.5
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    aov = tree.nodes.new("ShaderNodeOutputAOV")
    aov.aov_name = ROUGHNESS_AOV
    aov.inputs["Value"].default_value = NOT_REFLECTIVE_ROUGHNESS
    return mat


def _add_roughness_aov(stash, material, info: MaterialInfo):
    """AOV Output fed by what drives the material's glossiest BSDF roughness (removed afterwards)."""
    tree = material.node_tree
    if tree is None:
        return
    if not material.is_editable:
        # Linked from a library: its nodes cannot take the AOV, and its pixels would read 0 (mirror).
        raise RenderSetupError(f"Material '{material.name}' is linked from a library and cannot get "
                               "the Roughness AOV: make it local (Object > Relations > Make Local).")
    node = tree.nodes.new("ShaderNodeOutputAOV")
    node.name = node.label = "SSSR Roughness AOV"
    node.aov_name = ROUGHNESS_AOV
    stash.on_restore(lambda: tree.nodes.remove(node))
    value = node.inputs["Value"]
    value.default_value = NOT_REFLECTIVE_ROUGHNESS
    if info.roughness_node_name is None:
        return
    bsdf = None if info.roughness_in_group else tree.nodes.get(info.roughness_node_name)
    if bsdf is None:  # inside a node group: read its value there
        for group in (n for n in tree.nodes if n.bl_idname == "ShaderNodeGroup" and n.node_tree):
            inner = group.node_tree.nodes.get(info.roughness_node_name)
            if inner is not None and inner.inputs.get(info.roughness_socket) is not None:
                value.default_value = float(inner.inputs[info.roughness_socket].default_value)
                return
        return
    roughness = bsdf.inputs[info.roughness_socket]
    feed = _linked_from(roughness)
    if feed is None:
        value.default_value = float(roughness.default_value)
    else:
        tree.links.new(feed[1], value)


def _prepare_scene(stash, scene, view_layer, plan: ScenePlan, samples):
    render = scene.render
    stash.set(render, "engine", "CYCLES")
    stash.set(render, "use_border", False)
    stash.set(render, "use_stamp", False)
    stash.set(render, "use_compositing", False)
    stash.set(render, "use_sequencer", False)
    stash.set(render, "use_file_extension", True)
    stash.set(scene.cycles, "use_denoising", False)
    if samples is not None:
        stash.set(scene.cycles, "samples", int(samples))
    if "Vector" in plan.passes:
        stash.set(render, "use_motion_blur", False)  # Cycles writes no Vector pass with blur on
    set_float_exr_output(stash, render.image_settings)

    for layer in scene.view_layers:
        stash.set(layer, "use", layer == view_layer)
    wanted = {PASS_SWITCHES[p] for p in plan.passes if p in PASS_SWITCHES}
    for owner in (view_layer, view_layer.cycles):
        for prop in owner.bl_rna.properties:
            name = prop.identifier
            if name.startswith("use_pass_") and not prop.is_readonly:
                stash.set(owner, name, name in wanted)
    stash.set(view_layer.cycles, "denoising_store_passes", False)

    aov = view_layer.aovs.get(ROUGHNESS_AOV)
    if aov is None:
        aov = view_layer.aovs.add()
        aov.name = ROUGHNESS_AOV
        aov_name = aov.name

        def remove_aov():
            found = view_layer.aovs.get(aov_name)
            if found is not None:
                view_layer.aovs.remove(found)
        stash.on_restore(remove_aov)
    stash.set(aov, "type", "VALUE")

    # Glossy split: emitters and the world are reflected by SSSR, not by Cycles' glossy rays.
    if scene.world is not None:
        stash.set(scene.world.cycles_visibility, "glossy", False)
    objects = rendered_objects(scene, view_layer)
    for name in plan.emissive_objects:
        obj = scene.objects.get(name) or bpy.data.objects.get(name)
        if obj is not None:
            stash.set(obj, "visible_glossy", False)

    for name, info in plan.materials.items():
        mat = bpy.data.materials.get(name)
        if mat is not None:
            _add_roughness_aov(stash, mat, info)
    fallback = None
    for obj in objects:
        if obj.type not in RENDERABLE_TYPES or obj.data is None:
            continue
        slots = obj.material_slots
        if len(slots) and all(s.material is not None for s in slots):
            continue
        fallback = fallback or _fallback_material(stash)
        if not len(slots):
            mats = obj.data.materials
            mats.append(fallback)
            # clear(), not pop(): pop leaves an empty slot on the object (checked in 5.0).
            stash.on_restore(lambda mats=mats: mats.clear())
        else:
            for slot in slots:
                if slot.material is None:
                    stash.set(slot, "material", fallback)


def _planned_frames(frames: Iterable[int]) -> list[int]:
    frames = [int(f) for f in frames]
    if not frames:
        raise RenderSetupError("No frames to render.")
    return frames


def render_frames(scene, frames, out_dir, *, plan: ScenePlan | None = None,
                  roughness_threshold=DEFAULT_ROUGHNESS_THRESHOLD, resolution=None, samples=None,
                  progress: Callable[[int, int, int, float], None] | None = None,
                  cancelled: Callable[[], bool] | None = None) -> list[Path]:
    """Render `frames` to out_dir/frame_NNNN.exr with exactly the planned passes (see module doc)."""
    frames = _planned_frames(frames)
    if plan is None:
        plan = inspect_scene(scene, min(frames), max(frames), roughness_threshold)
    if not plan.needs_sssr:
        raise NothingToReflect(f"No material in scene '{scene.name}' can reflect within roughness "
                               f"threshold {plan.roughness_threshold:.2f}: nothing to render for SSSR.")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    view_layer = render_view_layer(scene)
    layer_name = view_layer.name
    original_frame, original_sub = scene.frame_current, scene.frame_subframe
    stash = SceneRestorer()
    written: list[Path] = []
    blender_tmp = None
    try:
        _prepare_scene(stash, scene, view_layer, plan, samples)
        _set_resolution(stash, scene.render, resolution)
        old_filepath = scene.render.filepath
        stash.on_restore(lambda: setattr(scene.render, "filepath", old_filepath))
        for index, frame in enumerate(frames):
            if cancelled is not None and cancelled():
                break
            started = time.perf_counter()
            final = out_dir / f"frame_{frame:04d}.exr"
            blender_tmp = out_dir / f".frame_{frame:04d}.render.tmp.exr"
            scene.frame_set(frame)
            scene.render.filepath = str(blender_tmp)
            try:
                result = bpy.ops.render.render(write_still=True, scene=scene.name)
            except RuntimeError as exc:
                raise RenderSetupError(f"Cycles failed on frame {frame}: "
                                       f"{str(exc).strip().splitlines()[-1]}") from None
            if "FINISHED" not in result or not blender_tmp.exists():
                raise RenderSetupError(f"Cycles did not write frame {frame} (render cancelled or failed).")
            width, height = _exr_size(blender_tmp)
            header = frame_header(scene, view_layer.depsgraph, frame, width, height, plan.scene_moves)
            _rewrite_exr(blender_tmp, final, header, plan.passes, layer_name)
            blender_tmp.unlink()
            written.append(final)
            if progress is not None:
                progress(frame, index, len(frames), time.perf_counter() - started)
    finally:
        if blender_tmp is not None and blender_tmp.exists():
            blender_tmp.unlink()
        try:
            stash.restore()
        finally:
            scene.frame_set(original_frame, subframe=original_sub)
    return written


def _exr_size(path: Path) -> tuple[int, int]:
    import OpenEXR
    with OpenEXR.File(str(path), header_only=True) as exr:
        (x0, y0), (x1, y1) = exr.parts[0].header["dataWindow"]
    return int(x1 - x0 + 1), int(y1 - y0 + 1)


def expected_resolution(scene, resolution=None) -> tuple[int, int]:
    """Pixel size render_frames will produce for `resolution` (see render_frames)."""
    r = scene.render
    if resolution is None:
        pct = r.resolution_percentage
        return r.resolution_x * pct // 100, r.resolution_y * pct // 100
    if isinstance(resolution, (int, float)):
        pct = int(round(resolution))
        return r.resolution_x * pct // 100, r.resolution_y * pct // 100
    return int(resolution[0]), int(resolution[1])
