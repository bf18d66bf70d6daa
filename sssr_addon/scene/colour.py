"""Radiance as the scene's render shows it: Blender's own colour management (view transform, look,
exposure, gamma, display device: AgX by default), for the PNG previews.

A scratch scene carries a copy of the user's colour settings and a PNG output format, and
``Image.save_render(..., scene=scratch)`` writes the pixels through them: the user's scene is never
touched. The PNG is read back as the 8-bit values Blender wrote.
"""
from __future__ import annotations

import os
import tempfile

import bpy
import numpy as np

_VIEW = ("view_transform", "look", "exposure", "gamma", "use_curve_mapping")


def scene_display(scene):
    """A function (H, W, 3) linear radiance -> (H, W, 3) uint8 display values, as `scene` renders
    them; non-finite values count as 0."""
    def display(rgb: np.ndarray) -> np.ndarray:
        rgb = np.nan_to_num(np.asarray(rgb, np.float32)[..., :3], nan=0.0, posinf=0.0, neginf=0.0)
        h, w = rgb.shape[:2]
        scratch = bpy.data.scenes.new("SSSR preview (temporary)")
        img = bpy.data.images.new("SSSR preview (temporary)", w, h, alpha=False, float_buffer=True)
        try:
            scratch.display_settings.display_device = scene.display_settings.display_device
            for key in _VIEW:
                setattr(scratch.view_settings, key, getattr(scene.view_settings, key))
            fmt = scratch.render.image_settings
            fmt.file_format, fmt.color_mode, fmt.color_depth = "PNG", "RGB", "8"
            px = np.ones((h, w, 4), np.float32)
            px[..., :3] = rgb
            img.pixels.foreach_set(px[::-1].ravel())  # Blender's rows run bottom-up
            with tempfile.TemporaryDirectory(prefix="sssr-preview-") as d:
                path = os.path.join(d, "preview.png")
                img.save_render(path, scene=scratch)
                back = bpy.data.images.load(path, check_existing=False)
                try:
                    out = np.empty(w * h * back.channels, np.float32)
                    back.pixels.foreach_get(out)
                    out = out.reshape(h, w, back.channels)[::-1, :, :3]
                finally:
                    bpy.data.images.remove(back)
            return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)
        finally:
            bpy.data.images.remove(img)
            bpy.data.scenes.remove(scratch)
    return display
