"""The world capture (sssr_addon/scene/world.py): a Cycles panoramic render of the world alone.

- its directions are core/passes/environment.py's (a world coloured by its own direction, captured,
  reads back the direction of every texel);
- the user's scene is exactly as before (datablocks, settings, frame);
- a flat world is no capture, a static one is captured once per job, an animated one per frame;
- the pass frames read through core/io/frame.py carry the capture (and `core info` names it).
Tiny renders (32x16..64x32 at 4 samples).
"""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import tests.support.blender_scenes as bs  # noqa: E402
from tests.support.hdri import hdri_world, procedural_hdri, write_hdri  # noqa: E402
from sssr_addon.scene import world as sw  # noqa: E402

pytestmark = pytest.mark.blender


def direction_world(scene):
    """A world whose colour is its direction x 0.5 + 0.5 (Texture Coordinate > Generated)."""
    world = bpy.data.worlds.new("Directions")
    tree = world.node_tree
    coords = tree.nodes.new("ShaderNodeTexCoord")
    fma = tree.nodes.new("ShaderNodeVectorMath")
    fma.operation = "MULTIPLY_ADD"
    fma.inputs[1].default_value = (0.5, 0.5, 0.5)
    fma.inputs[2].default_value = (0.5, 0.5, 0.5)
    tree.links.new(coords.outputs["Generated"], fma.inputs[0])
    tree.links.new(fma.outputs[0], tree.nodes["Background"].inputs["Color"])
    scene.world = world
    return world


def read_map(path):
    from core.io.frame import read_world_map
    return read_world_map(path)[0]


def test_capture_directions_are_the_cores(tmp_path):
    from core.passes.environment import uv_to_direction
    scene = bs.reset_scene()
    direction_world(scene)
    bs.add_camera(scene, (1.0, -3.0, 1.0), (80.0, 0.0, 20.0))
    sw.capture_world(scene, 1, tmp_path / "w.exr", resolution=(64, 32), samples=4)
    got = read_map(tmp_path / "w.exr") * 2.0 - 1.0
    h, w = got.shape[:2]
    want = uv_to_direction(((np.arange(w) + 0.5) / w)[None, :], ((np.arange(h) + 0.5) / h)[:, None])
    cos = np.sum(got * want, -1) / np.maximum(np.linalg.norm(got, axis=-1), 1e-9)
    # the pixel filter blurs over ~1.5 texels (5.6 degrees each): rows away from the poles
    assert np.degrees(np.arccos(np.clip(cos[2:-2], -1, 1))).max() < 4.0
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).mean() < 2.0


def _state(scene):
    r = scene.render
    return {"scenes": sorted(s.name for s in bpy.data.scenes), "objects": sorted(o.name for o in bpy.data.objects),
            "cameras": sorted(c.name for c in bpy.data.cameras), "worlds": sorted(w.name for w in bpy.data.worlds),
            # "Render Result" is Blender's render buffer (every render, the pass render too, makes it)
            "images": sorted(i.name for i in bpy.data.images if i.type != "RENDER_RESULT"),
            "frame": scene.frame_current,
            "camera": scene.camera.name, "world": scene.world.name, "engine": r.engine,
            "res": (r.resolution_x, r.resolution_y, r.resolution_percentage), "filepath": r.filepath,
            "samples": scene.cycles.samples, "format": r.image_settings.file_format,
            "view": scene.view_settings.view_transform, "users": scene.world.users,
            "hidden": [(o.name, o.hide_render) for o in scene.objects]}


def test_capture_leaves_the_scene_as_it_was(tmp_path):
    scene = bs.reset_scene()
    hdri_world(scene, write_hdri(tmp_path / "sky.exr", procedural_hdri(32, 16)))
    bs.add_camera(scene, (0.0, -4.0, 1.0), (85.0, 0.0, 0.0))
    bs.add_plane(scene, "Floor", 6.0, material=bs.principled("Metal", roughness=0.1, metallic=1.0))
    scene.frame_current = 3
    scene.render.filepath = "//keep_me_"
    before = _state(scene)
    sw.capture_world(scene, 5, tmp_path / "w.exr", resolution=(32, 16), samples=4)
    assert _state(scene) == before
    assert (tmp_path / "w.exr").is_file()
    assert not [p for p in tmp_path.iterdir() if "tmp" in p.name]


def test_capture_reproduces_an_hdri(tmp_path):
    """The capture of an Environment Texture world is that texture (its area means per region)."""
    from core.passes.environment import downsample
    sky = procedural_hdri(64, 32, sun_radiance=10.0)
    scene = bs.reset_scene()
    hdri_world(scene, write_hdri(tmp_path / "sky.exr", sky))
    bs.add_camera(scene, (0.0, 0.0, 0.0))
    sw.capture_world(scene, 1, tmp_path / "w.exr", resolution=(64, 32), samples=16)
    got = read_map(tmp_path / "w.exr")
    a, b = downsample(downsample(got)), downsample(downsample(sky))  # 16 x 8: the pixel filter's blur averages out
    assert np.abs(a - b).mean() / b.mean() < 0.05


def test_flat_static_and_animated_worlds(tmp_path):
    scene = bs.reset_scene()
    bs.set_world(scene, (0.2, 0.3, 0.4))
    bs.add_camera(scene, (0.0, -4.0, 1.0), (85.0, 0.0, 0.0))
    done = set()
    assert sw.world_is_flat(scene.world)
    assert sw.capture_for_frame(scene, 1, tmp_path, done, resolution=(16, 8)) is None
    assert not list(tmp_path.iterdir())
    # a gradient: static, captured once for two frames
    direction_world(scene)
    assert not sw.world_is_flat(scene.world) and not sw.world_is_animated(scene.world)
    one = sw.capture_for_frame(scene, 1, tmp_path, done, resolution=(16, 8), samples=4)
    stamp = (tmp_path / one["map"]).stat().st_mtime_ns
    two = sw.capture_for_frame(scene, 2, tmp_path, done, resolution=(16, 8), samples=4)
    assert one["map"] == two["map"] == sw.STATIC_MAP and (tmp_path / sw.STATIC_MAP).stat().st_mtime_ns == stamp
    assert {p.name for p in tmp_path.iterdir()} == {sw.STATIC_MAP, "frame_0001.world.json", "frame_0002.world.json"}
    # animated strength: one capture per frame, each at its frame's strength
    bg = scene.world.node_tree.nodes["Background"]
    for frame, strength in ((1, 1.0), (2, 3.0)):
        bg.inputs["Strength"].default_value = strength
        bg.inputs["Strength"].keyframe_insert("default_value", frame=frame)
    assert sw.world_is_animated(scene.world)
    maps = [sw.capture_for_frame(scene, f, tmp_path, done, resolution=(16, 8), samples=4)["map"] for f in (1, 2)]
    assert maps == ["world_0001.exr", "world_0002.exr"]
    m1, m2 = (read_map(tmp_path / m) for m in maps)
    assert np.isclose(m2.mean() / m1.mean(), 3.0, rtol=0.02)
    # flat again: the stale sidecar goes
    scene.world = bpy.data.worlds.new("Flat")
    assert sw.capture_for_frame(scene, 1, tmp_path, done) is None
    assert not (tmp_path / "frame_0001.world.json").exists()


def test_pass_frames_carry_the_capture(tmp_path):
    """Capture, then the frame's passes (as Job.render_frame does): read_frame has the map."""
    from core.io.frame import info, read_frame
    from sssr_addon.scene.export import render_frames
    scene = bs.reset_scene(width=48, height=27)
    hdri_world(scene, write_hdri(tmp_path / "sky.exr", procedural_hdri(32, 16)))
    bs.add_camera(scene, (0.0, -4.0, 1.0), (80.0, 0.0, 0.0))
    bs.add_plane(scene, "Floor", 6.0, material=bs.principled("Metal", roughness=0.1, metallic=1.0))
    sw.capture_for_frame(scene, 1, tmp_path, set(), resolution=(32, 16), samples=4)
    [path] = render_frames(scene, [1], tmp_path)
    frame = read_frame(path)
    assert frame.environment_map is not None and frame.environment_map.shape == (16, 32, 3)
    assert frame.environment_source.endswith(sw.STATIC_MAP)
    assert info(path)["world_map"]["map"] == sw.STATIC_MAP


def test_batch_captures_an_hdri_world_once_and_the_core_uses_it(tmp_path):
    """The command-line batch on a saved .blend with an HDRI world: one static capture at
    --world-map's size, a sidecar per frame, and every frame's report names the map."""
    import json
    from tests.support.batch_runs import batch
    scene = bs.reset_scene(width=64, height=36)
    hdri_world(scene, write_hdri(tmp_path / "sky.exr", procedural_hdri(32, 16)))
    bs.add_camera(scene, (0.0, -4.0, 1.0), (80.0, 0.0, 0.0))
    bs.add_plane(scene, "Floor", 6.0, material=bs.principled("Metal", roughness=0.0, metallic=1.0))
    blend = tmp_path / "hdri.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out"
    run = batch(blend, out, "--world-map", "32x16", args=["--frames", "1-2", "--resolution", "64x36",
                                                             "--samples", "4", "--preset", "fast"])
    assert run.returncode == 0, run.stderr
    passes = out / "passes"
    assert sorted(p.name for p in passes.glob("world*.exr")) == [sw.STATIC_MAP]
    assert read_map(passes / sw.STATIC_MAP).shape == (16, 32, 3)
    for f in (1, 2):
        side = json.loads((passes / f"frame_{f:04d}.world.json").read_text())
        assert side["map"] == sw.STATIC_MAP and side["resolution"] == [32, 16]
        report = json.loads((out / f"frame_{f:04d}.sssr.json").read_text())
        assert report["environment"]["map"] == sw.STATIC_MAP and report["environment"]["size"] == [32, 16]
    bad = batch(blend, tmp_path / "bad", "--world-map", "big")
    assert bad.returncode == 2 and "--world-map" in bad.stderr
