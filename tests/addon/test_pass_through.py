"""The scene's own passes reach the results (the view layer's AOVs and light groups, copied
unchanged), and motion blur is offered as the compositor's Vector Blur on the Composite: the results
carry Vector and Depth, Add SSSR to Compositor wires a Vector Blur with the scene's shutter."""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
OpenEXR = pytest.importorskip("OpenEXR")

import tests.support.blender_scenes as bs  # noqa: E402
from sssr_addon import compositor  # noqa: E402
from sssr_addon import job as jobmod  # noqa: E402

pytestmark = pytest.mark.blender


def _layers(path):
    """{layer: (letters, (H, W, C))} of a multi-part EXR (the view layer prefix dropped)."""
    out = {}
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        for part in exr.parts:
            for full, ch in part.channels.items():
                bits = full.split(".")
                out.setdefault(bits[-2], {})[bits[-1]] = ch.pixels
    return out


def _scene():
    scene = bs.reset_scene(48, 27, samples=4)
    bs.set_world(scene, (0.2, 0.3, 0.5), 1.0)
    bs.add_camera(scene, (0.0, -6.0, 1.5), (80.0, 0.0, 0.0))
    floor = bs.principled("Floor", roughness=0.05, metallic=1.0)
    bs.add_plane(scene, "Floor", 20, material=floor)
    ball = bs.add_sphere(scene, "Ball", 0.7, (-1.0, 0.0, 0.8), material=bs.principled("Ball", (0.9, 0.2, 0.1), 0.6))
    lamp = bs.add_point_light(scene, (0.0, -2.0, 4.0))
    return scene, floor, ball, lamp


def _aov_node(material, name, value):
    tree = material.node_tree
    node = tree.nodes.new("ShaderNodeOutputAOV")
    node.aov_name = name
    node.inputs["Value"].default_value = value
    if "Color" in node.inputs:
        node.inputs["Color"].default_value = (value, 0.5, 0.25, 1.0)


def test_aovs_and_light_groups_are_copied_unchanged(tmp_path):
    scene, floor, _, lamp = _scene()
    vl = scene.view_layers[0]
    for name, kind in (("Mask", "VALUE"), ("Tint", "COLOR")):
        a = vl.aovs.add()
        a.name, a.type = name, kind
    _aov_node(floor, "Mask", 0.25)
    _aov_node(floor, "Tint", 0.75)
    vl.lightgroups.add(name="Key")
    lamp.lightgroup = "Key"
    job = jobmod.Job(scene, jobmod.JobSettings(frames=[1], out_dir=tmp_path, force=True), log=lambda m: None)
    summary = job.run_all()
    assert job.plan.pass_through == {"ViewLayer": ["Mask", "Tint", "Combined_Key"]}
    src, out = _layers(job.pass_path(1)), _layers(job.result_paths(1)[0])
    for name in job.plan.pass_through["ViewLayer"]:
        assert sorted(out[name]) == sorted(src[name]), name
        for c in src[name]:
            np.testing.assert_array_equal(out[name][c], src[name][c])
    # the data are the scene's: the floor's Mask AOV is 0.25 where the floor is seen
    assert np.isclose(np.median(out["Mask"]["X"][-5:]), 0.25)
    assert out["Combined_Key"]["R"].max() > 0  # the lamp's light
    import json
    report = json.loads(job.result_paths(1)[1].read_text())
    assert sorted(report["pass_through"]) == ["Combined_Key", "Mask", "Tint"]
    assert summary["frames"][0]["status"] == "rendered+ran"
    assert [a.name for a in vl.aovs] == ["Mask", "Tint"]  # the add-on's Roughness AOV is gone again


def _dilate(mask, r):
    """mask grown by r pixels (a square neighbourhood)."""
    h, w = mask.shape
    pad = np.pad(mask, r)
    out = np.zeros_like(mask)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out |= pad[dy:dy + h, dx:dx + w]
    return out


def _f12(scene, path):
    scene.render.filepath = str(path)
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(path) + ".exr" if not str(path).endswith(".exr") else str(path))
    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)[::-1, :, :3]


def test_motion_blur_is_offered_as_a_vector_blur_on_the_composite(tmp_path):
    scene, _, ball, _ = _scene()
    scene.frame_start, scene.frame_end = 1, 2
    ball.location = (-1.0, 0.0, 0.8)
    ball.keyframe_insert("location", frame=1)
    ball.location = (-0.5, 0.0, 0.8)  # about 6 pixels a frame
    ball.keyframe_insert("location", frame=2)
    scene.render.use_motion_blur = True
    scene.render.motion_blur_shutter = 0.8
    job = jobmod.Job(scene, jobmod.JobSettings(frames=[1, 2], out_dir=tmp_path / "sssr", force=True),
                     log=lambda m: None)
    job.run_all()
    assert scene.render.use_motion_blur  # restored after the pass render
    assert job.plan.pass_through == {"ViewLayer": ["Vector", "Depth"]}
    assert any("Vector Blur" in w for w in job.plan.warnings)
    out = _layers(job.result_paths(2)[0])
    assert sorted(out["Vector"]) == ["W", "X", "Y", "Z"] and np.abs(out["Vector"]["X"]).max() > 1.0

    tree = compositor.add(scene, job.result_paths(1)[0])
    blur = next(n for n in tree.nodes if n.bl_idname == "CompositorNodeVecBlur")
    assert blur.get(compositor.TAG) and abs(blur.inputs["Shutter"].default_value - 0.8) < 1e-6
    linked = {link.to_socket.name: link.from_socket.name for link in tree.links if link.to_node == blur}
    assert linked == {"Image": "Composite", "Speed": "Vector", "Z": "Depth"}
    scene.frame_set(2)
    blurred = _f12(scene, tmp_path / "f12_frame2.exr")
    comp = np.stack([out["Composite"][c] for c in "RGB"], -1)
    diff = np.abs(blurred - comp).max(axis=-1)
    moving = (np.abs(out["Vector"]["X"]) + np.abs(out["Vector"]["Y"])) > 0.5
    assert diff[moving].max() > 0.05  # the moving ball is smeared ...
    # ... what lies farther from it than twice its motion is not (the blur gathers along the
    # neighbourhood's largest motion, so a still pixel just beside a moving one may take some)
    reach = 2 * int(np.ceil(np.hypot(out["Vector"]["X"], out["Vector"]["Y"]).max()))
    far = ~_dilate(moving, reach)
    assert far.sum() > 100 and diff[far].max() < 1e-3

    scene.render.use_motion_blur = False  # switched off: the next Add takes the blur out again
    tree = compositor.add(scene, job.result_paths(1)[0])
    assert not [n for n in tree.nodes if n.bl_idname == "CompositorNodeVecBlur"]
