"""A small procedural HDRI (equirect, core/passes/environment.py's convention) with a bright sun.

``procedural_hdri(width, height)`` -> (height, width, 3) float32: a blue-to-warm sky, a horizon band
of coloured blocks (so a mirror's reflection of the world has structure to compare), a checkered
ground and a sun disc of ``sun_radiance`` (2e4 by default: HDRIs hold their sun at 1e4-1e6).
``write_hdri(path, texels)`` writes it as a plain RGB EXR that Blender's Environment Texture reads;
``hdri_world(scene, path)`` makes it the scene's world.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

SUN_DIRECTION = (-0.55, 0.62, 0.56)   # behind and to the left of a camera looking along +Y


def procedural_hdri(width=512, height=256, sun_direction=SUN_DIRECTION, sun_radiance=2.0e4,
                    sun_radius_deg=1.5) -> np.ndarray:
    from core.passes.environment import uv_to_direction
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    d = uv_to_direction(u[None, :], v[:, None])
    z = d[..., 2]
    az = np.arctan2(d[..., 1], d[..., 0])
    up = np.clip(z, 0.0, 1.0)[..., None]
    sky = (1.0 - np.sqrt(up)) * np.array([1.6, 1.3, 1.0]) + np.sqrt(up) * np.array([0.25, 0.45, 1.2])
    sectors = np.floor((az + np.pi) / (2 * np.pi) * 24).astype(int)
    block_top = 0.05 + 0.12 * ((sectors * 7) % 5) / 4.0
    palette = np.array([[2.5, 0.4, 0.3], [0.3, 2.0, 0.5], [0.4, 0.6, 2.6], [2.2, 2.0, 0.4]])
    blocks = (z >= 0.0) & (z < block_top)
    img = np.where(blocks[..., None], palette[sectors % 4], sky)
    checker = ((sectors + np.floor(-z * 12).astype(int)) % 2)[..., None]
    ground = np.where(checker == 1, np.array([0.35, 0.3, 0.25]), np.array([0.12, 0.1, 0.08]))
    img = np.where((z < 0.0)[..., None], ground, img)
    s = np.asarray(sun_direction, np.float64)
    s = s / np.linalg.norm(s)
    sun = (d @ s) > np.cos(np.radians(sun_radius_deg))
    img = np.where(sun[..., None], sun_radiance * np.array([1.0, 0.95, 0.85]), img)
    return img.astype(np.float32)


def write_hdri(path, texels: np.ndarray) -> Path:
    import OpenEXR
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    chans = {c: np.ascontiguousarray(texels[..., i], np.float32) for i, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, chans).write(str(path))
    return path


def hdri_world(scene, path):
    """A world whose Background colour is the Environment Texture of equirect EXR `path` (bpy)."""
    import bpy
    world = bpy.data.worlds.new("HDRI")
    tree = world.node_tree
    tex = tree.nodes.new("ShaderNodeTexEnvironment")
    tex.image = bpy.data.images.load(str(path))
    tree.links.new(tex.outputs["Color"], tree.nodes["Background"].inputs["Color"])
    scene.world = world
    return world
