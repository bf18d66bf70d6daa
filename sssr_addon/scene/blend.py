"""Opening a .blend for batch use, with a one-sentence error for a missing or non-.blend file.

The file is only read: nothing in this package saves it.
"""
from __future__ import annotations

from pathlib import Path

import bpy

from .errors import RenderSetupError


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
