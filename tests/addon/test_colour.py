"""Previews through the scene's colour management (sssr_addon/scene/colour.py): with the Standard
view they equal the sRGB curve computed here independently (previews.tonemap); with the default AgX
they differ from it; the user's scene and data are left as they were."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from sssr_addon.previews import tonemap  # noqa: E402
from sssr_addon.scene.colour import scene_display  # noqa: E402

pytestmark = pytest.mark.blender


def _ramp():
    x, y = np.meshgrid(np.linspace(0.0, 4.0, 16), np.linspace(0.0, 1.0, 8))
    rgb = np.stack([x, y, 0.5 * x], -1).astype(np.float32)
    rgb[0, 0] = (np.nan, np.inf, -1.0)  # non-finite and negative input: 0, never garbage
    return rgb


def test_previews_follow_the_scenes_view_transform():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    assert sc.view_settings.view_transform == "AgX"  # Blender 5.0's default
    scenes, images = len(bpy.data.scenes), len(bpy.data.images)
    sc.render.image_settings.file_format = "OPEN_EXR"  # the user's own output format
    agx = scene_display(sc)(_ramp())
    sc.view_settings.view_transform = "Standard"
    standard = scene_display(sc)(_ramp())
    assert agx.shape == standard.shape == (8, 16, 3) and agx.dtype == np.uint8
    np.testing.assert_array_equal(standard, tonemap(np.nan_to_num(_ramp(), nan=0.0, posinf=0.0)))
    assert np.abs(agx.astype(int) - standard).mean() > 10  # AgX is not the plain sRGB curve
    sc.view_settings.exposure = 1.0
    brighter = scene_display(sc)(_ramp())
    assert (brighter.astype(int) >= standard).all() and (brighter > standard).any()
    assert (len(bpy.data.scenes), len(bpy.data.images)) == (scenes, images)  # nothing left behind
    assert sc.render.image_settings.file_format == "OPEN_EXR"  # the previews did not change it
