"""One Cycles render of a scene's current frame written to a file, or a one-sentence error: the pass
render (export.py) and the world capture (world.py) both render through it."""
from __future__ import annotations

from pathlib import Path

import bpy

from .errors import RenderSetupError


def render_still(scene, path, what: str) -> None:
    """Render `scene`'s current frame to `path` (its render settings as they are); RenderSetupError
    naming `what` ("frame 3", "the world capture of frame 3") when Cycles fails or writes nothing."""
    scene.render.filepath = str(path)
    try:
        result = bpy.ops.render.render(write_still=True, scene=scene.name)
    except RuntimeError as exc:
        raise RenderSetupError(f"Cycles failed on {what}: {str(exc).strip().splitlines()[-1]}") from None
    if "FINISHED" not in result or not Path(path).exists():
        raise RenderSetupError(f"Cycles did not write {what} (render cancelled or failed).")
