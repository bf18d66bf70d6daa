"""The finished frame where the scene's Output properties say (sssr_addon/scene/output.py): the
path ('//' relative, '#' padding), the file format and the colour management, as Render Animation
saves a frame; Overwrite off keeps what is there; the scene itself is only read."""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import tests.support.blender_scenes as bs  # noqa: E402
from core.io.exr import read_channels  # noqa: E402
from sssr_addon import job as jobmod  # noqa: E402
from sssr_addon.scene.colour import scene_display  # noqa: E402

pytestmark = pytest.mark.blender


def _scene(tmp_path):
    scene = bs.reset_scene(48, 27, samples=4)
    bs.set_world(scene, (0.2, 0.3, 0.5), 1.0)
    bs.add_camera(scene, (0.0, -6.0, 1.5), (80.0, 0.0, 0.0))
    bs.add_plane(scene, "Floor", 20, material=bs.principled("Mirrorish", roughness=0.05, metallic=1.0))
    bs.add_sphere(scene, "Ball", 0.8, (0.0, 0.0, 0.8), material=bs.emission("Glow", (1.0, 0.5, 0.2), 3.0))
    scene.frame_start, scene.frame_end = 1, 2
    blend = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    scene.render.filepath = "//render/shot_##"
    return scene


def _composite(result_exr):
    ch, _ = read_channels(str(result_exr))
    return np.stack([ch[f"Composite.{c}"] for c in "RGB"], -1)


def _run(scene, out, **kw):
    job = jobmod.Job(scene, jobmod.JobSettings(frames=[1, 2], out_dir=out, scene_output=True, force=True, **kw),
                     log=lambda m: None)
    return job, job.run_all()


def _read_image(path):
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = img.size
        px = np.empty(w * h * img.channels, np.float32)
        img.pixels.foreach_get(px)
        return px.reshape(h, w, img.channels)[::-1]
    finally:
        bpy.data.images.remove(img)


def test_frames_are_saved_where_and_how_the_output_properties_say(tmp_path):
    scene = _scene(tmp_path)
    fmt = scene.render.image_settings
    fmt.file_format, fmt.color_mode, fmt.color_depth = "PNG", "RGB", "8"
    before = (scene.render.filepath, fmt.file_format, fmt.color_depth, scene.view_settings.view_transform)
    job, summary = _run(scene, tmp_path / "sssr")
    saved = [tmp_path / "render" / f"shot_0{f}.png" for f in (1, 2)]
    assert [r["finished_frame"] for r in summary["frames"]] == [str(p) for p in saved]
    assert all(p.is_file() for p in saved)
    # the pixels are the Composite through the scene's own view transform (AgX by default)
    comp = _composite(job.result_paths(1)[0])
    expected = scene_display(scene)(comp).astype(np.float32) / 255.0
    got = _read_image(saved[0])[..., :3]
    assert np.abs(got - expected).max() <= 1.5 / 255.0
    assert scene.view_settings.view_transform == "AgX" and comp.max() > 0.05
    assert (scene.render.filepath, fmt.file_format, fmt.color_depth, scene.view_settings.view_transform) == before
    assert not [p.name for p in (tmp_path / "render").iterdir() if p.name.startswith(".")]  # no temporaries


def test_a_float_exr_output_holds_the_linear_composite(tmp_path):
    scene = _scene(tmp_path)
    fmt = scene.render.image_settings
    fmt.file_format, fmt.color_depth, fmt.exr_codec = "OPEN_EXR", "32", "ZIP"
    scene.render.filepath = "//render/exr/f_####"
    job, _ = _run(scene, tmp_path / "sssr")
    path = tmp_path / "render" / "exr" / "f_0002.exr"
    got = _read_image(path)[..., :3]
    np.testing.assert_allclose(got, _composite(job.result_paths(2)[0]), rtol=1e-6, atol=1e-7)


def test_overwrite_off_keeps_an_existing_frame(tmp_path):
    scene = _scene(tmp_path)
    scene.render.image_settings.file_format = "PNG"
    (tmp_path / "render").mkdir()
    keep = tmp_path / "render" / "shot_01.png"
    keep.write_bytes(b"the user's own render")
    scene.render.use_overwrite = False
    _, summary = _run(scene, tmp_path / "sssr")
    assert keep.read_bytes() == b"the user's own render"
    first, second = summary["frames"]
    assert first["finished_frame"] is None and "Overwrite is off" in first["note"]
    assert second["finished_frame"] and (tmp_path / "render" / "shot_02.png").is_file()
