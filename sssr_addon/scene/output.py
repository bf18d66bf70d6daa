"""The finished frame saved where the scene's Output properties say, as Render Animation saves it.

``finished_frame_path(scene, frame)`` is Blender's own ``RenderSettings.frame_path``: the Output
path with ``//`` resolved against the .blend, ``#`` runs replaced by the zero-padded frame (four
digits appended when there is none) and the format's extension when *File Extensions* is on.
``save_finished_frame(scene, frame, rgba)`` writes the SSSR Composite (linear scene-referred RGB or
RGBA, row 0 = top) through ``Image.save_render(path, scene=scene)``: the scene's file format, colour
depth, codec, colour mode and colour management (view transform and look for display formats,
linear for EXR), exactly what Blender applies to a rendered frame. The user's scene is only read.

*Overwrite* off and a file already there: the frame is not written (Render Animation's rule), and
the caller is told. The file appears under its final name by one rename (core.io.files).
"""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np


def finished_frame_path(scene, frame: int) -> Path:
    return Path(bpy.path.abspath(scene.render.frame_path(frame=int(frame))))


def save_finished_frame(scene, frame: int, rgba: np.ndarray) -> Path | None:
    """Write `rgba` ((H, W, 3) or (H, W, 4) float) for `frame` at finished_frame_path; returns the
    path, or None when the file exists and the scene's Overwrite is off."""
    path = finished_frame_path(scene, frame)
    if path.exists() and not scene.render.use_overwrite:
        return None
    rgba = np.asarray(rgba, np.float32)
    h, w = rgba.shape[:2]
    px = np.ones((h, w, 4), np.float32)
    px[..., :rgba.shape[2]] = np.nan_to_num(rgba[..., :4], nan=0.0, posinf=0.0, neginf=0.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = bpy.data.images.new(f"SSSR finished frame {frame} (temporary)", w, h, alpha=True, float_buffer=True)
    try:
        img.pixels.foreach_set(px[::-1].ravel())  # Blender's rows run bottom-up
        from ..core_bridge import core_module
        with core_module("io.files").atomic_output(path, suffix=path.suffix) as tmp:
            img.save_render(str(tmp), scene=scene)
    finally:
        bpy.data.images.remove(img)
    return path
